"""A decision policy that starts as the frontier rule and learns where to deviate from it.

Behaviour cloning of the frontier rule at the decision level (session 11, ``docs/results/agents.md``)
gave a clone at half its teacher's success: 505 decisions do not teach which of 8 slots holds the
likely target, and every cloning error is a wrong STOP. The rule itself is a one-line function of the
observation, so it need not be learnt at all. :class:`TeacherPriorPolicy` adds it to the policy's
logits as a fixed prior,

    logits(o) = action_net(latent(o)) + β · onehot(rule(o)),

where ``rule`` is the frontier baseline's decision (APPROACH the most likely target landmark when its
``landmark_target`` exceeds ``belief_threshold``, else EXPLORE; :func:`frontier_rule`, the same rule as
:class:`agents.options.FrontierOptionTeacher` without its VIEW extension). SB3 initialises the action
head near zero (orthogonal, gain 0.01), so the untrained policy *is* the rule, deterministically (the
argmax), and samples it with probability e^β / (e^β + n − 1) during PPO; what PPO learns is the
residual: where another option (approach a less likely landmark, a VIEW first, EXPLORE instead of a
doubtful landmark) earns more reward. This is the residual-policy / KL-to-prior idea of Silver et al.
2018 (*Residual Policy Learning*) and Johannink et al. 2019, here with the prior in logit space.

``β`` (``prior_logit``) is a hyperparameter: the larger, the less PPO explores away from the rule and
the more evidence a deviation needs. The prior has no parameters, so it cannot be unlearnt by
gradient steps on it, only outweighed by the learned head.

**The pointer head** (``pointer=True``, :class:`PointerHead`). SB3's action head is one linear map of
the policy latent to the 2 + 2K logits, so "APPROACH slot k" is learnt K times over, once per slot
position, from the slot codes that the extractor appends in slot order (``slot_codes``). The pointer
head scores every slot with one shared MLP of [latent, code_k] (the APPROACH and VIEW logits of slot k),
and STOP / EXPLORE with a linear map of the latent: a landmark gets the same score in any slot
(permutation-equivariant), and every slot's data trains the same weights. This is the pointer network of
Vinyals et al. 2015 (*Pointer Networks*) as an action head over a set, as in attention-based action
heads over entities (e.g. AlphaStar's target selection). Its output layers start at gain 0.01 like
SB3's, so the untrained policy is again the rule.
"""

from __future__ import annotations

import numpy as np
import torch
from stable_baselines3.common.distributions import CategoricalDistribution
from stable_baselines3.common.policies import BaseModel, MultiInputActorCriticPolicy
from stable_baselines3.common.torch_layers import MlpExtractor

from agents.options import OPT_EXPLORE, n_options


class PointerHead(torch.nn.Module):
    """Logits of the 2 + 2K options from the policy latent and the K slot codes (see the module doc).

    ``forward(latent (B, L), codes (B, K, S)) -> (B, 2 + 2K)``, in the option order of
    :mod:`agents.options`: STOP, EXPLORE, APPROACH 0..K-1, VIEW 0..K-1."""

    def __init__(self, latent_dim: int, code_dim: int, n_slots: int, hidden: int = 32):
        super().__init__()
        self.n_slots, self.code_dim = int(n_slots), int(code_dim)
        self.glob = torch.nn.Linear(latent_dim, 2)  # STOP, EXPLORE
        self.slot_hidden = torch.nn.Sequential(torch.nn.Linear(latent_dim + code_dim, hidden), torch.nn.Tanh())
        self.slot_out = torch.nn.Linear(hidden, 2)  # APPROACH k, VIEW k: one scorer shared by the slots

    def forward(self, latent: torch.Tensor, codes: torch.Tensor) -> torch.Tensor:
        k = codes.shape[1]
        x = torch.cat([latent.unsqueeze(1).expand(-1, k, -1), codes], dim=-1)  # (B, K, L + S)
        s = self.slot_out(self.slot_hidden(x))  # (B, K, 2)
        return torch.cat([self.glob(latent), s[..., 0], s[..., 1]], dim=-1)  # (B, 2 + 2K)


def frontier_rule(obs: dict[str, torch.Tensor], belief_threshold: float = 0.5) -> torch.Tensor:
    """The frontier rule's option per row of a batch: ``2 + argmax_k b_k`` (APPROACH slot k) when the
    highest target belief of a valid slot exceeds ``belief_threshold``, else EXPLORE. (B,) int64.

    Ties go to the first slot, as ``np.argmax`` in :class:`agents.options.FrontierOptionTeacher`."""
    valid = obs["landmark_mask"] > 0.5  # (B, K)
    belief = torch.where(valid, obs["landmark_target"], torch.full_like(obs["landmark_target"], -1.0))
    best, k = belief.max(dim=1)  # (B,), (B,): the first of equal maxima
    return torch.where(best > belief_threshold, 2 + k, torch.full_like(k, OPT_EXPLORE))


class TeacherPriorPolicy(MultiInputActorCriticPolicy):
    """SB3's ``MultiInputPolicy`` over the options of :mod:`agents.options`, with the frontier rule's
    choice added to the logits (``prior_logit`` β; see the module doc). Everything else (features
    extractor, MLPs, value head, saving and loading by ``PPO.load``) is SB3's."""

    def __init__(self, observation_space, action_space, lr_schedule, prior_logit: float = 4.0,
                 belief_threshold: float = 0.5, pointer: bool = False, pointer_hidden: int = 32, **kwargs):
        if not float(prior_logit) >= 0.0:
            raise ValueError(f"TeacherPriorPolicy: prior_logit must be >= 0, got {prior_logit!r}")
        k = observation_space.spaces["landmark_mask"].shape[0]
        if getattr(action_space, "n", None) != n_options(k):
            raise ValueError(f"TeacherPriorPolicy picks one of the {n_options(k)} options of {k} landmark slots "
                             f"(agents/options.py), got the action space {action_space}")
        self.prior_logit = float(prior_logit)
        self.belief_threshold = float(belief_threshold)
        self.pointer = bool(pointer)
        self.pointer_hidden = int(pointer_hidden)
        self.n_slots = k
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)
        if not isinstance(self.action_dist, CategoricalDistribution):
            raise ValueError("TeacherPriorPolicy needs a Discrete action space")

    def _get_constructor_parameters(self) -> dict:
        return {**super()._get_constructor_parameters(), "prior_logit": self.prior_logit,
                "belief_threshold": self.belief_threshold, "pointer": self.pointer,
                "pointer_hidden": self.pointer_hidden}

    def _code_dim(self) -> int:
        """S, the size of each slot code at the end of the actor extractor's output (pointer head only)."""
        ext = self.features_extractor if self.share_features_extractor else self.pi_features_extractor
        codes = getattr(ext, "slot_codes", None)
        if not isinstance(codes, torch.nn.Linear):
            raise ValueError("TeacherPriorPolicy(pointer=True) scores the slot codes of the extractor: use "
                             "agents.extractors.LandmarkSetExtractor with slot_codes > 0")
        return int(codes.out_features)

    def _build_mlp_extractor(self) -> None:
        # with the pointer head the MLPs see only the extractor's slot-order-invariant part (the pooled
        # set code and the context); the ordered slot codes go to the pointer head alone
        if not self.pointer:
            return super()._build_mlp_extractor()
        self.mlp_extractor = MlpExtractor(self.features_dim - self.n_slots * self._code_dim(), net_arch=self.net_arch,
                                          activation_fn=self.activation_fn, device=self.device)

    def _build(self, lr_schedule) -> None:
        super()._build(lr_schedule)
        if not self.pointer:
            return
        self.action_net = PointerHead(self.mlp_extractor.latent_dim_pi, self._code_dim(), self.n_slots,
                                      hidden=self.pointer_hidden)
        if self.ortho_init:  # SB3's gains: sqrt(2) inside, 0.01 on the logits (the untrained policy is the rule)
            self.action_net.apply(lambda m: self.init_weights(m, gain=np.sqrt(2)))
            for m in (self.action_net.glob, self.action_net.slot_out):
                self.init_weights(m, gain=0.01)
        # the optimizer of super()._build holds the replaced head's parameters: build it again
        self.optimizer = self.optimizer_class(self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)

    def _split(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(what the MLPs see, the slot codes (B, K, S) or None): the pointer head's split of an
        extractor output; without it the MLPs see everything."""
        if not self.pointer:
            return features, None
        k, s = self.action_net.n_slots, self.action_net.code_dim
        n = features.shape[1] - k * s
        return features[:, :n], features[:, n:].reshape(len(features), k, s)

    def head_logits(self, latent_pi: torch.Tensor, codes: torch.Tensor | None) -> torch.Tensor:
        """The learned head's logits (before the prior): (B, n_options)."""
        return self.action_net(latent_pi) if codes is None else self.action_net(latent_pi, codes)

    def prior(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """β · onehot(rule(obs)): (B, n_options)."""
        rule = frontier_rule(obs, self.belief_threshold)
        return self.prior_logit * torch.nn.functional.one_hot(rule, int(self.action_space.n)).to(
            obs["landmark_target"].dtype)

    def _dist(self, latent_pi: torch.Tensor, obs, codes: torch.Tensor | None) -> CategoricalDistribution:
        return self.action_dist.proba_distribution(action_logits=self.head_logits(latent_pi, codes) + self.prior(obs))

    # SB3's three entry points to the action distribution (ActorCriticPolicy.forward, evaluate_actions,
    # get_distribution), each with the prior added; _get_action_dist_from_latent sees only the latent.
    def forward(self, obs, deterministic: bool = False):
        latent_pi, latent_vf, codes = self._latents(obs)
        dist = self._dist(latent_pi, obs, codes)
        actions = dist.get_actions(deterministic=deterministic)
        return actions.reshape((-1, *self.action_space.shape)), self.value_net(latent_vf), dist.log_prob(actions)

    def evaluate_actions(self, obs, actions: torch.Tensor):
        latent_pi, latent_vf, codes = self._latents(obs)
        dist = self._dist(latent_pi, obs, codes)
        return self.value_net(latent_vf), dist.log_prob(actions), dist.entropy()

    def get_distribution(self, obs) -> CategoricalDistribution:
        # BaseModel's extract_features with the actor's extractor, as ActorCriticPolicy.get_distribution does
        features, codes = self._split(BaseModel.extract_features(self, obs, self.pi_features_extractor))
        return self._dist(self.mlp_extractor.forward_actor(features), obs, codes)

    def predict_values(self, obs) -> torch.Tensor:
        features = BaseModel.extract_features(self, obs, self.vf_features_extractor)
        return self.value_net(self.mlp_extractor.forward_critic(self._split(features)[0]))

    def _latents(self, obs):
        """(latent_pi, latent_vf, the actor's slot codes or None)."""
        features = self.extract_features(obs)
        if self.share_features_extractor:
            features, codes = self._split(features)
            latent_pi, latent_vf = self.mlp_extractor(features)
            return latent_pi, latent_vf, codes
        (pi_features, codes), (vf_features, _) = self._split(features[0]), self._split(features[1])
        return self.mlp_extractor.forward_actor(pi_features), self.mlp_extractor.forward_critic(vf_features), codes


def strip_residual(model) -> None:
    """Zero the learned action head of a :class:`TeacherPriorPolicy` model in place: its logits are
    then the prior alone and its deterministic decisions the rule's, whatever PPO learnt (the value
    head is kept). What the residual adds is the trained model minus this one on the same episodes
    (``train_ppo.py`` saves the untrained policy as ``prior_model.zip``; this rebuilds it from any
    checkpoint)."""
    if not isinstance(model.policy, TeacherPriorPolicy):
        raise TypeError(f"strip_residual needs a TeacherPriorPolicy model, got {type(model.policy).__name__}")
    with torch.no_grad():
        for p in model.policy.action_net.parameters():
            p.zero_()
