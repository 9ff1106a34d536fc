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
"""

from __future__ import annotations

import torch
from stable_baselines3.common.distributions import CategoricalDistribution
from stable_baselines3.common.policies import BaseModel, MultiInputActorCriticPolicy

from agents.options import OPT_EXPLORE, n_options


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
                 belief_threshold: float = 0.5, **kwargs):
        if not float(prior_logit) >= 0.0:
            raise ValueError(f"TeacherPriorPolicy: prior_logit must be >= 0, got {prior_logit!r}")
        k = observation_space.spaces["landmark_mask"].shape[0]
        if getattr(action_space, "n", None) != n_options(k):
            raise ValueError(f"TeacherPriorPolicy picks one of the {n_options(k)} options of {k} landmark slots "
                             f"(agents/options.py), got the action space {action_space}")
        self.prior_logit = float(prior_logit)
        self.belief_threshold = float(belief_threshold)
        super().__init__(observation_space, action_space, lr_schedule, **kwargs)
        if not isinstance(self.action_dist, CategoricalDistribution):
            raise ValueError("TeacherPriorPolicy needs a Discrete action space")

    def _get_constructor_parameters(self) -> dict:
        return {**super()._get_constructor_parameters(), "prior_logit": self.prior_logit,
                "belief_threshold": self.belief_threshold}

    def prior(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """β · onehot(rule(obs)): (B, n_options)."""
        rule = frontier_rule(obs, self.belief_threshold)
        return self.prior_logit * torch.nn.functional.one_hot(rule, int(self.action_space.n)).to(
            obs["landmark_target"].dtype)

    def _dist(self, latent_pi: torch.Tensor, obs) -> CategoricalDistribution:
        return self.action_dist.proba_distribution(action_logits=self.action_net(latent_pi) + self.prior(obs))

    # SB3's three entry points to the action distribution (ActorCriticPolicy.forward, evaluate_actions,
    # get_distribution), each with the prior added; _get_action_dist_from_latent sees only the latent.
    def forward(self, obs, deterministic: bool = False):
        latent_pi, latent_vf = self._latents(obs)
        dist = self._dist(latent_pi, obs)
        actions = dist.get_actions(deterministic=deterministic)
        return actions.reshape((-1, *self.action_space.shape)), self.value_net(latent_vf), dist.log_prob(actions)

    def evaluate_actions(self, obs, actions: torch.Tensor):
        latent_pi, latent_vf = self._latents(obs)
        dist = self._dist(latent_pi, obs)
        return self.value_net(latent_vf), dist.log_prob(actions), dist.entropy()

    def get_distribution(self, obs) -> CategoricalDistribution:
        # BaseModel's extract_features with the actor's extractor, as ActorCriticPolicy.get_distribution does
        features = BaseModel.extract_features(self, obs, self.pi_features_extractor)
        return self._dist(self.mlp_extractor.forward_actor(features), obs)

    def _latents(self, obs):
        features = self.extract_features(obs)
        if self.share_features_extractor:
            return self.mlp_extractor(features)
        pi_features, vf_features = features
        return self.mlp_extractor.forward_actor(pi_features), self.mlp_extractor.forward_critic(vf_features)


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
