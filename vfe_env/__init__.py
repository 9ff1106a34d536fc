"""The VFE object-search environment; importing this package registers ``VFEObjectSearch-v0``.

>>> import gymnasium as gym, vfe_env
>>> env = gym.make("VFEObjectSearch-v0")
"""

from gymnasium.envs.registration import register, registry

from vfe_env.env import EnvConfig, VFEObjectSearchEnv
from vfe_env.tasks import load_task, task_names

ENV_ID = "VFEObjectSearch-v0"

# the step limit is the env's ``max_steps`` (default 500): the entry point wraps the env in a
# TimeLimit of it, so ``gym.make(ENV_ID, max_steps=N).spec.max_episode_steps == N`` (see
# vfe_env.env.make_env for why it is not a fixed ``max_episode_steps`` here)
if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="vfe_env.env:make_env")

__all__ = ["ENV_ID", "EnvConfig", "VFEObjectSearchEnv", "load_task", "task_names"]
