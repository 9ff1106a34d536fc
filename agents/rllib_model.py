"""The landmark-set policy as an RLlib ``RLModule`` (new API stack), its episode metrics, and an RLlib
checkpoint as an agent of :mod:`agents.rollout` (needs the ``scale`` extra: ``pip install -e ".[scale]"``).

:class:`LandmarkSetPPOModule` is the SB3 ``MultiInputPolicy`` of ``agents/train_ppo.py`` rebuilt on
RLlib's ``TorchRLModule`` + ``ValueFunctionAPI``, with the **same torch module** as encoder: an
:class:`agents.extractors.LandmarkSetExtractor` built from the env's Dict observation space (RLlib
passes a Dict observation through to the module as a dict of tensors, no flattening), shared by the
actor and the critic as with SB3's default ``share_features_extractor=True``; then the heads of
``policy.net_arch`` (``{pi: [64], vf: [64]}``, activation ``policy.activation``) and SB3's orthogonal
initialisation (gain sqrt(2) in the extractor and hidden layers, 0.01 on the logits, 1 on the value).

What differs from the SB3 run (besides the engine): RLlib standardises advantages over the whole
train batch (SB3 per minibatch); the KL penalty and value clipping are RLlib options that the
configs switch off (``use_kl_loss: false``, a large ``vf_clip_param``) to match SB3's loss; the
rollout length is ``train_batch_size_per_learner`` in total across env runners, not ``n_steps`` per
env; an episode cut by the rollout is continued in the next one (as SB3 does).

:class:`SearchMetricsCallback` logs the env's end-of-episode ``is_success``, ``spl``, ``soft_spl``
and ``distance_to_goal`` (means over the last 100 training episodes) into RLlib's metrics under
``env_runners``, like ``EpisodeStatsCallback`` does for SB3.

:class:`RLlibPolicy` wraps an RLModule (a live one or one loaded from a checkpoint folder written by
``agents/train_rllib.py``) with the ``predict`` of an SB3 model,
so :func:`agents.rollout.evaluate_agents` plays it on the same seeded episodes as SB3 policies.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

try:  # the optional ``scale`` extra
    import torch
    from ray.rllib.callbacks.callbacks import RLlibCallback
    from ray.rllib.core.columns import Columns
    from ray.rllib.core.rl_module.apis import ValueFunctionAPI
    from ray.rllib.core.rl_module.torch import TorchRLModule
    from torch import nn

    HAVE_RLLIB = True
except ImportError:  # pragma: no cover - exercised only without the extra
    HAVE_RLLIB = False

#: the sub-path of an Algorithm checkpoint that holds the single-agent RLModule
MODULE_SUBDIR = Path("learner_group") / "learner" / "rl_module" / "default_policy"
#: the env-info keys the metrics callback averages (the env's names; ``is_success`` -> ``success``)
EPISODE_METRICS = {"is_success": "success", "spl": "spl", "soft_spl": "soft_spl",
                   "distance_to_goal": "distance_to_goal"}
METRICS_WINDOW = 100


def require_rllib() -> None:
    """Raise an ImportError that says how to install RLlib when it is missing."""
    if not HAVE_RLLIB:
        raise ImportError("Ray RLlib is not installed: pip install -e \".[scale]\" (ray[rllib] and its pins)")


def is_rllib_checkpoint(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a folder written by RLlib: an Algorithm checkpoint (``rllib_checkpoint.json``
    and ``learner_group/``) or an RLModule folder (``class_and_ctor_args.pkl`` + ``module_state*``)."""
    p = Path(path)
    if not p.is_dir():
        return False
    if (p / "rllib_checkpoint.json").is_file() and (p / MODULE_SUBDIR).is_dir():
        return True
    return (p / "class_and_ctor_args.pkl").is_file()


if HAVE_RLLIB:

    def _mlp(sizes: list[int], act: type[nn.Module]) -> nn.Sequential:
        layers: list[nn.Module] = []
        for a, b in zip(sizes[:-1], sizes[1:]):
            layers += [nn.Linear(a, b), act()]
        return nn.Sequential(*layers)

    def _ortho(module: nn.Module, gain: float) -> None:
        """SB3's ``ActorCriticPolicy.init_weights``: orthogonal weights, zero biases."""
        for m in module.modules():
            if isinstance(m, (nn.Linear, nn.Conv2d)):
                nn.init.orthogonal_(m.weight, gain=gain)
                if m.bias is not None:
                    m.bias.data.fill_(0.0)

    class LandmarkSetPPOModule(TorchRLModule, ValueFunctionAPI):
        """PPO actor-critic on the landmark-set extractor (see the module docstring).

        ``model_config`` keys: ``extractor`` (:class:`~agents.extractors.LandmarkSetExtractor`
        arguments), ``net_arch`` (``{"pi": [...], "vf": [...]}`` or one list for both), ``activation``
        (a ``torch.nn`` class name), ``ortho_init`` (bool, default True).
        """

        def setup(self) -> None:
            from agents.extractors import LandmarkSetExtractor

            cfg = dict(self.model_config or {})
            ext = dict(cfg.get("extractor") or {})
            for k in ("phi_hidden", "context_hidden", "cnn_channels"):
                if k in ext:
                    ext[k] = tuple(ext[k])
            if not isinstance(self.observation_space, gym.spaces.Dict):
                raise ValueError(f"LandmarkSetPPOModule needs the Dict observation of VFEObjectSearch-v0, "
                                 f"got {self.observation_space}")
            if not isinstance(self.action_space, gym.spaces.Discrete):
                raise ValueError(f"LandmarkSetPPOModule needs a Discrete action space, got {self.action_space}")
            self.encoder = LandmarkSetExtractor(self.observation_space, **ext)
            arch = cfg.get("net_arch") or {"pi": [64], "vf": [64]}
            pi_arch, vf_arch = (arch.get("pi", []), arch.get("vf", [])) if isinstance(arch, dict) else (arch, arch)
            act = getattr(nn, cfg.get("activation", "Tanh"))
            d = self.encoder.features_dim
            self.pi_net = _mlp([d, *pi_arch], act)
            self.vf_net = _mlp([d, *vf_arch], act)
            self.logits = nn.Linear(pi_arch[-1] if pi_arch else d, int(self.action_space.n))
            self.value = nn.Linear(vf_arch[-1] if vf_arch else d, 1)
            if cfg.get("ortho_init", True):
                for m, g in ((self.encoder, math.sqrt(2)), (self.pi_net, math.sqrt(2)),
                             (self.vf_net, math.sqrt(2)), (self.logits, 0.01), (self.value, 1.0)):
                    _ortho(m, g)

        def _embed(self, batch: dict) -> torch.Tensor:
            return self.encoder(batch[Columns.OBS])  # dict of (B, ...) -> (B, features_dim)

        def _forward(self, batch: dict, **kwargs) -> dict:
            return {Columns.ACTION_DIST_INPUTS: self.logits(self.pi_net(self._embed(batch)))}

        def _forward_train(self, batch: dict, **kwargs) -> dict:
            emb = self._embed(batch)
            return {Columns.ACTION_DIST_INPUTS: self.logits(self.pi_net(emb)), Columns.EMBEDDINGS: emb}

        def compute_values(self, batch: dict, embeddings: Any = None) -> torch.Tensor:
            emb = self._embed(batch) if embeddings is None else embeddings
            return self.value(self.vf_net(emb)).squeeze(-1)  # (B,)

    class SearchMetricsCallback(RLlibCallback):
        """Logs success, SPL, SoftSPL and the final geodesic distance of every finished training episode
        (from the env's last ``info``) as means over the last :data:`METRICS_WINDOW` episodes."""

        def on_episode_end(self, *, episode, metrics_logger=None, **kwargs) -> None:
            if metrics_logger is None:
                return
            info = episode.get_infos(-1) or {}
            for src, name in EPISODE_METRICS.items():
                if src in info:
                    metrics_logger.log_value(name, float(info[src]), reduce="mean", window=METRICS_WINDOW)


class RLlibPolicy:
    """An RLModule with the ``predict`` of an SB3 model, for :mod:`agents.rollout`.

    ``policy`` (the module) and ``observation_space`` / ``action_space`` make rollout's checks and
    its per-episode seeding of stochastic policies (``torch.manual_seed`` inside ``fork_rng``) apply
    as to an SB3 policy; sampled actions use torch's global generator for that reason.
    """

    def __init__(self, module, source: str = "<module>"):
        self.policy = module
        self.observation_space = module.observation_space
        self.action_space = module.action_space
        self.source = source

    @classmethod
    def load(cls, path: str | os.PathLike) -> RLlibPolicy:
        """The RLModule of an RLlib checkpoint folder (an Algorithm checkpoint or its module folder);
        errors name the folder and what was expected."""
        require_rllib()
        from agents.rollout import PolicyFileError, check_policy_spaces

        p = Path(path)
        if not p.is_dir():
            raise FileNotFoundError(f"RLlib checkpoint {str(p)!r}: no such folder")
        mod_dir = p / MODULE_SUBDIR if (p / "rllib_checkpoint.json").is_file() else p
        if not (mod_dir / "class_and_ctor_args.pkl").is_file():
            raise PolicyFileError(f"RLlib checkpoint {str(p)!r} has no RLModule at {str(mod_dir)!r} "
                                  f"(expected a folder written by agents/train_rllib.py)")
        from ray.rllib.core.rl_module.rl_module import RLModule

        try:
            module = RLModule.from_checkpoint(str(mod_dir.resolve()))
        except Exception as err:  # RLlib raises assorted errors on a broken folder
            raise PolicyFileError(f"RLlib checkpoint {str(p)!r} could not be loaded "
                                  f"({type(err).__name__}: {err})") from err
        module.eval()
        agent = cls(module, str(p))
        check_policy_spaces(p, agent)
        return agent

    def predict(self, obs: dict, state=None, episode_start=None, deterministic: bool = True):
        """``obs`` (one observation dict, or batched arrays) -> (actions (B,), None), as SB3's predict."""
        single = obs["landmark_mask"].ndim == 1
        batch = {k: torch.as_tensor(np.asarray(v, dtype=np.float32)[None] if single else np.asarray(v, np.float32))
                 for k, v in obs.items()}
        with torch.no_grad():
            logits = self.policy.forward_inference({Columns.OBS: batch})[Columns.ACTION_DIST_INPUTS]
            if deterministic:
                act = logits.argmax(dim=-1)
            else:
                act = torch.distributions.Categorical(logits=logits).sample()
        act = act.cpu().numpy()
        return (act[0] if single else act), None

