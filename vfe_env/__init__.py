"""The VFE object-search environment; importing this package registers ``VFEObjectSearch-v0``.

>>> import gymnasium as gym, vfe_env
>>> env = gym.make("VFEObjectSearch-v0")
"""

from gymnasium.envs.registration import register, registry

from vfe_env.env import EnvConfig, VFEObjectSearchEnv

ENV_ID = "VFEObjectSearch-v0"

if ENV_ID not in registry:
    register(id=ENV_ID, entry_point="vfe_env.env:VFEObjectSearchEnv", max_episode_steps=None)

__all__ = ["ENV_ID", "EnvConfig", "VFEObjectSearchEnv"]
