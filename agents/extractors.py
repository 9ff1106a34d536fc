"""Features extractor for the ``VFEObjectSearch-v0`` Dict observation (a set of landmarks).

Shaped like Stable-Baselines3's ``common/torch_layers.py`` extractors: a small ``nn.Module`` built from
the observation space, returning a ``(B, features_dim)`` tensor.

    per slot k:   x_k = [position/scale, range/scale, logbelief/clip, b_k(target), feature/scale,
                         confidence, target one-hot]                         # (B, K, D_in)
    φ:            x_k -> h_k (MLP, shared by all slots)                      # (B, K, D_in) -> (B, K, H)
    pooling:      masked mean, masked max, belief-weighted mean over slots   # (B, K, H) -> (B, 3H)
    context:      MLP([target, pose (, last_action, collided) (, time_left)])  # (B, C + 4 (+ 5) (+ 1)) -> (B, E)
    depth (opt.): small CNN                                                  # (B, 1, h, w) -> (B, G)
    map (opt.):   CNN of the egocentric map memory, spatial layout kept     # (B, 3, M, M) -> (B, Q)
    head:         Linear + ReLU of the concatenation                         # -> (B, features_dim)
    slot codes (opt.): ψ(h_k)·m_k for every slot, in slot order              # (B, K, H) -> (B, K·S)

The slot codes (``slot_codes`` = S > 0) are for policies whose actions name a slot (the options of
:mod:`agents.options`: APPROACH k, VIEW k): the pooled code is permutation invariant and so cannot
say *which* slot holds the likely target; ψ is shared by all slots (the same score for the same
landmark in any slot) and its outputs are appended, slot by slot, after the head's output.

The pooled set code is invariant to permutations of the slots, and slots with ``landmark_mask`` 0 never
contribute: an empty map (all masks 0) gives pooled zeros, never NaN. The belief-weighted mean
weights slot k by m_k · b_k(target) (/ their sum), so the landmark most likely to be the target
dominates it; with uniform beliefs (``features="geometry"``) it is the plain mean.

No ``VecNormalize`` is needed: every input is bounded and rescaled here by fixed constants, so masks
and one-hots are never touched by running statistics.
"""

from __future__ import annotations

import torch
from gymnasium import spaces
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from torch import nn

SET_KEYS = ("landmark_position", "landmark_logbelief", "landmark_target", "landmark_feature",
            "landmark_confidence", "landmark_mask")


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b), nn.ReLU()]
    return nn.Sequential(*layers)


def masked_pool(h: torch.Tensor, mask: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
    """Masked mean and max (and optionally a weighted mean) over slots.

    h: (B, K, H), mask: (B, K) in {0, 1}, weight: (B, K) >= 0 or None  ->  (B, 2H) or (B, 3H).
    Rows with no valid slot give zeros.
    """
    m = mask.unsqueeze(-1)  # (B, K, 1)
    count = m.sum(dim=1)  # (B, 1)
    mean = (h * m).sum(dim=1) / count.clamp(min=1.0)  # (B, H)
    neg = torch.finfo(h.dtype).min
    mx = h.masked_fill(m <= 0, neg).amax(dim=1)  # (B, H)
    mx = torch.where(count > 0, mx, torch.zeros_like(mx))
    out = [mean, mx]
    if weight is not None:
        w = (weight.clamp(min=0.0) * mask).unsqueeze(-1)  # (B, K, 1)
        wsum = w.sum(dim=1)  # (B, 1)
        wmean = (h * w).sum(dim=1) / wsum.clamp(min=1e-6)
        out.append(torch.where(wsum > 1e-6, wmean, mean))
    return torch.cat(out, dim=-1)


class LandmarkSetExtractor(BaseFeaturesExtractor):
    """Permutation-invariant extractor of the landmark map (+ target, pose and optional depth).

    Args:
        observation_space: the env's ``Dict`` space (keys of :data:`SET_KEYS`, ``target``, ``pose``,
            optionally ``depth`` (1, h, w) and ``map`` (3, M, M), the env's map memory).
        features_dim: output size.
        phi_hidden: hidden sizes of the per-slot MLP φ; its last entry is the slot code size H.
        context_hidden: hidden sizes of the [target, pose] MLP; last entry is its output size E.
        cnn_channels: channels of the two depth conv layers (used only when ``depth`` is observed).
        cnn_dim: depth code size G.
        map_channels: channels of the three map conv layers (used only when ``map`` is observed).
        map_dim: map code size Q.
        target_pool: add the belief-weighted mean to the masked mean/max pooling.
        position_scale, feature_scale: fixed divisors of metres and of the latent features.
    """

    def __init__(self, observation_space: spaces.Dict, features_dim: int = 128,
                 phi_hidden: tuple[int, ...] = (64, 64), context_hidden: tuple[int, ...] = (32,),
                 cnn_channels: tuple[int, int] = (8, 16), cnn_dim: int = 32, target_pool: bool = True,
                 position_scale: float = 3.0, feature_scale: float = 5.0,
                 map_channels: tuple[int, int, int] = (16, 32, 32), map_dim: int = 64, slot_codes: int = 0):
        n_slots = observation_space.spaces["landmark_position"].shape[0] if "landmark_position" in \
            observation_space.spaces else 0
        super().__init__(observation_space, features_dim + n_slots * int(slot_codes))
        missing = [k for k in (*SET_KEYS, "target", "pose") if k not in observation_space.spaces]
        if missing:
            raise ValueError(f"LandmarkSetExtractor: observation space lacks keys {missing}; "
                             f"has {sorted(observation_space.spaces)}")
        sp = observation_space.spaces
        self.n_slots, _ = sp["landmark_position"].shape
        self.n_classes = sp["target"].shape[0]
        self.feature_dim = sp["landmark_feature"].shape[1]
        self.loglik_clip = float(max(1.0, -float(sp["landmark_logbelief"].low.min())))
        self.position_scale = float(position_scale)
        self.feature_scale = float(feature_scale)
        self.target_pool = bool(target_pool)
        # per-slot input: position (2) + range (1) + logbelief (C) + b(target) (1) + feature (Z)
        #                 + confidence (1) + target one-hot (C)
        d_in = 2 + 1 + self.n_classes + 1 + self.feature_dim + 1 + self.n_classes
        self.phi = _mlp([d_in, *phi_hidden])  # (B, K, d_in) -> (B, K, H)
        h = phi_hidden[-1]
        # the previous action, the collision flag and the time left join the context when the env
        # provides them
        self.history_keys = tuple(k for k in ("last_action", "collided", "time_left") if k in sp)
        n_hist = sum(int(sp[k].shape[0]) for k in self.history_keys)
        self.context = _mlp([self.n_classes + 4 + n_hist, *context_hidden])  # (B, C + 4 (+ 5) (+ 1)) -> (B, E)
        n_cat = (3 if self.target_pool else 2) * h + context_hidden[-1]
        self.cnn = None
        if "depth" in sp:
            c1, c2 = cnn_channels
            self.cnn = nn.Sequential(  # (B, 1, h, w) -> (B, G)
                nn.Conv2d(sp["depth"].shape[0], c1, 5, stride=2, padding=2), nn.ReLU(),
                nn.Conv2d(c1, c2, 3, stride=2, padding=1), nn.ReLU(),
                nn.AdaptiveAvgPool2d((2, 2)), nn.Flatten(), nn.Linear(4 * c2, cnn_dim), nn.ReLU())
            n_cat += cnn_dim
        self.map_cnn = None
        if "map" in sp:
            m1, m2, m3 = map_channels
            # strided convs, then a 4 × 4 pooled grid that keeps *where* (ahead, left, behind) free space,
            # walls and the trail are; a global pool would keep only how much of each there is
            self.map_cnn = nn.Sequential(  # (B, 3, M, M) -> (B, Q)
                nn.Conv2d(sp["map"].shape[0], m1, 5, stride=2, padding=2), nn.ReLU(),
                nn.Conv2d(m1, m2, 3, stride=2, padding=1), nn.ReLU(),
                nn.Conv2d(m2, m3, 3, stride=2, padding=1), nn.ReLU(),
                nn.AdaptiveAvgPool2d((4, 4)), nn.Flatten(), nn.Linear(16 * m3, map_dim), nn.ReLU())
            n_cat += map_dim
        self.head = nn.Sequential(nn.Linear(n_cat, features_dim), nn.ReLU())
        self.slot_codes = nn.Linear(h, int(slot_codes)) if int(slot_codes) > 0 else None

    def slot_inputs(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """The per-slot input x_k: (B, K, d_in)."""
        pos = obs["landmark_position"] / self.position_scale  # (B, K, 2)
        rng = pos.norm(dim=-1, keepdim=True)  # (B, K, 1)
        logb = obs["landmark_logbelief"] / self.loglik_clip  # (B, K, C) in [-1, 0]
        bt = obs["landmark_target"].unsqueeze(-1)  # (B, K, 1)
        feat = obs["landmark_feature"] / self.feature_scale  # (B, K, Z)
        conf = obs["landmark_confidence"].unsqueeze(-1)  # (B, K, 1)
        tgt = obs["target"].unsqueeze(1).expand(-1, pos.shape[1], -1)  # (B, C) -> (B, K, C)
        return torch.cat([pos, rng, logb, bt, feat, conf, tgt], dim=-1)

    def forward(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        mask = (obs["landmark_mask"] > 0.5).to(obs["landmark_position"].dtype)  # (B, K)
        h = self.phi(self.slot_inputs(obs))  # (B, K, H)
        pooled = masked_pool(h, mask, obs["landmark_target"] if self.target_pool else None)  # (B, 3H)
        pose = obs["pose"] * torch.tensor([1 / self.position_scale, 1 / self.position_scale, 1.0, 1.0],
                                          dtype=obs["pose"].dtype, device=obs["pose"].device)
        ctx = [obs["target"], pose, *(obs[k] for k in self.history_keys)]
        parts = [pooled, self.context(torch.cat(ctx, dim=-1))]  # (B, C + 4 (+ 5) (+ 1)) -> (B, E)
        if self.cnn is not None:
            parts.append(self.cnn(obs["depth"]))  # (B, 1, h, w) -> (B, G)
        if self.map_cnn is not None:
            parts.append(self.map_cnn(obs["map"]))  # (B, 3, M, M) -> (B, Q)
        out = self.head(torch.cat(parts, dim=-1))  # (B, features_dim)
        if self.slot_codes is not None:
            codes = self.slot_codes(h) * mask.unsqueeze(-1)  # (B, K, S), empty slots 0
            out = torch.cat([out, codes.flatten(1)], dim=-1)  # (B, features_dim + K·S)
        return out
