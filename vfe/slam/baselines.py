r"""Baseline data association behind the same interface as :class:`SemanticEMMapper`.

All baselines share :class:`vfe.slam.mapper.MapperBase` (prediction, sliding-window M-step with
their hard weights w ∈ {0, 1}, births, label accumulation, pruning): only the association rule
differs, so the comparison isolates the data association.

* :class:`NearestNeighbourMapper`: each detection takes the landmark of smallest Mahalanobis
  distance d²_{kj} = νᵀ (R_k + H P_j Hᵀ)⁻¹ ν if d² ≤ χ²-gate (several detections may take the same
  landmark), else starts a new landmark.
* :class:`HungarianMapper`: one-to-one assignment minimising Σ d² (``linear_sum_assignment``) on
  the cost matrix augmented with one "new landmark" column per detection at cost ``gate_chi2``;
  pairs beyond the gate are forbidden.
* :class:`GeometricEMMapper`: :class:`SemanticEMMapper` with ``use_semantics=False``.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.optimize import linear_sum_assignment

from .association import innovation_mahalanobis
from .config import EMConfig
from .mapper import MapperBase, SemanticEMMapper


def _mahalanobis2(mapper: MapperBase, frame, ids) -> np.ndarray:
    """d²_{kj} (K, M) of the frame's detections against the tracks ``ids``."""
    pos, cov = mapper._track_arrays(ids, frame)
    d2, _ = innovation_mahalanobis(mapper.state.poses[frame.t], frame.z, frame.cov, pos, cov)
    return d2


def _hard(k, m, assign) -> np.ndarray:
    """One-hot weights (K, M+2) from assign[k] ∈ {landmark index, -1 = new landmark}."""
    w = np.zeros((k, m + 2))
    for i, a in enumerate(assign):
        w[i, a if a >= 0 else m] = 1.0
    return w


class NearestNeighbourMapper(MapperBase):
    """Nearest neighbour with a χ² gate."""

    def _associate(self, frame, ids, class_ev):
        k, m = len(frame.z), len(ids)
        if m == 0:
            return _hard(k, 0, [-1] * k)
        d2 = _mahalanobis2(self, frame, ids)
        j = np.argmin(d2, axis=1)
        assign = [int(jj) if d2[i, jj] <= self.config.gate_chi2 else -1 for i, jj in enumerate(j)]
        return _hard(k, m, assign)


class HungarianMapper(MapperBase):
    """Global nearest neighbour: Hungarian assignment on the gated Mahalanobis cost."""

    def _associate(self, frame, ids, class_ev):
        k, m = len(frame.z), len(ids)
        if m == 0:
            return _hard(k, 0, [-1] * k)
        d2 = _mahalanobis2(self, frame, ids)
        gate = self.config.gate_chi2
        big = 1e6
        cost = np.full((k, m + k), big)
        cost[:, :m] = np.where(d2 <= gate, d2, big)
        cost[np.arange(k), m + np.arange(k)] = gate
        rows, cols = linear_sum_assignment(cost)
        assign = [-1] * k
        for r, c in zip(rows, cols):
            if c < m and d2[r, c] <= gate:
                assign[r] = int(c)
        return _hard(k, m, assign)


class GeometricEMMapper(SemanticEMMapper):
    """Geometry-only EM: :class:`SemanticEMMapper` with ``use_semantics=False``."""

    def __init__(self, config: EMConfig | None = None):
        config = config if config is not None else EMConfig()
        super().__init__(dataclasses.replace(config, use_semantics=False))
