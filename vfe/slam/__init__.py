r"""Probabilistic semantic SLAM with variational semantic features (paper Sec. IV, Appendix I).

The semantic observation model p(s^f | l^c) is replaced by the Gaussian prior of the variational
latent variables, p_ψ(μ^{sC} | l^c = c) = N(μ^{sC}; μ^c_ψ, I), evaluated at the encoded feature of
the single view, inside the EM data association of Bowman et al. (ICRA 2017):

    E-step  w^t_{kj} = Σ_{D∈𝔻_t(k,j)} Π p(s^p | x, l^p) p_ψ(μ^{sC} | l^c) / Σ_{D∈𝔻_t} (same)
    M-step  𝒳, l^p = argmin Σ −w^t_{kj} log p(s^p_k | x_t, l^p_j)
            l^c_j  = argmin_c Σ −w^t_{kj} log p_ψ(μ^{sC}_k | c)

This package consumes arrays (positions, covariances, class log-likelihoods, features); it does
not depend on the encoder.

Modules: :mod:`.landmarks` (Detection, Landmark, gaussian_class_loglik), :mod:`.config`
(EMConfig), :mod:`.mapper` (SemanticEMMapper, MapperBase: the EM loop) and its stages over
:mod:`.state` (tracks, window, poses): :mod:`.estep` (which frames to associate, their weights),
:mod:`.association` (E-step weights: permanents, subset DP, Murty k-best, belief propagation,
brute force), :mod:`.evidence` (class evidence, cavity beliefs, feature means),
:mod:`.lifecycle` (birth, merging, pruning of landmarks), :mod:`.mstep` and :mod:`.optimise`
(M-step: sliding-window least squares, marginalisation); helpers :mod:`.geometry` (SE(2)) and
:mod:`.covariance` (2×2 algebra); :mod:`.baselines` (nearest neighbour, Hungarian, geometry-only
EM), :mod:`.simulate` (seeded synthetic sequences).
"""

from .association import (
    AssociationResult,
    association_weights,
    brute_force_weights,
    frame_log_likelihoods,
    murty_k_best,
    ryser_permanent,
)
from .baselines import GeometricEMMapper, HungarianMapper, NearestNeighbourMapper
from .config import EMConfig
from .landmarks import Detection, Landmark, gaussian_class_loglik
from .mapper import MapperBase, SemanticEMMapper
from .optimise import WindowProblem, solve_window
from .simulate import Sequence, SimConfig, SyntheticFeatureProvider, simulate_sequence

__all__ = [
    "AssociationResult", "association_weights", "brute_force_weights", "frame_log_likelihoods",
    "murty_k_best", "ryser_permanent", "GeometricEMMapper", "HungarianMapper",
    "NearestNeighbourMapper", "Detection", "Landmark", "gaussian_class_loglik", "EMConfig",
    "MapperBase", "SemanticEMMapper", "WindowProblem", "solve_window", "Sequence", "SimConfig",
    "SyntheticFeatureProvider", "simulate_sequence",
]
