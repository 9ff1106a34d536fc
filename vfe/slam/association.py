r"""E-step: probabilistic data association of one keyframe (Bowman et al., ICRA 2017; paper Eq. 9).

For keyframe t with detections k = 1..K and landmarks j = 1..M the weight of "k is landmark j" is

    w^t_{kj} = Σ_{D ∈ 𝔻_t(k, j)} Π_{k'} p(s^p_{k'} | x_t, l^p_{β_{k'}}) p_ψ(μ^{sC}_{k'} | l^c_{β_{k'}})
               / Σ_{D ∈ 𝔻_t}      Π_{k'} (same),

where 𝔻_t is the set of joint associations in which every landmark takes at most one detection
and every detection takes one landmark, or the *birth* hypothesis (a new landmark), or the
*clutter* hypothesis. Birth and clutter are not exclusive (several detections can be born or be
clutter in one frame). The per-pair likelihood is

    L_{kj} = N(s^p_k; h(x_t, l^p_j), R_k + H P_j Hᵀ) · p_ψ(μ_k | l_j),
    p_ψ(μ_k | l_j) = Σ_c b_j(c) N(μ_k; μ^c_ψ, I)        (semantic_mode="belief", default), or
                   = N(μ_k; μ^{l^c_j}_ψ, I)              (semantic_mode="label", l^c_j = argmax b_j),

and for the two non-landmark hypotheses ``λ_birth · p̄(μ_k)`` and ``λ_clutter · p̄(μ_k)`` with the
class-marginal ``p̄(μ) = Σ_c π(c) N(μ; μ^c, I)`` (uniform π unless given) and densities λ in
1/m² of the robot frame, so that the semantic factor has the same units in every column. We use
the belief by default because a young landmark's label is unreliable: a hard label would veto a
correct association after one wrong single-view classification, the belief degrades gracefully
and tends to the label as evidence accumulates.

Exact marginals via the matrix permanent. Because birth and clutter are non-exclusive they are
merged into one per-detection "dummy" option with weight ``b_k = λ_b p̄ + λ_c p̄`` and split
proportionally afterwards. The augmented square matrix of size n = M + K is

    A = [ L (K×M)      diag(b) (K×K) ]
        [ 1 (M×M)      1       (M×K) ]

whose permanent is M! · Σ_{D ∈ 𝔻_t} Π_k L_{k β_k}: the M all-ones rows fill the columns left
unused (M! ways, independently of D). Since perm is multilinear in each row,

    w_{kj} = A_{kj} ∂perm(A)/∂A_{kj} / perm(A),

and every partial derivative comes out of the same Ryser sum: with the Gray-code order of the
column subsets S, consecutive subsets differ by one column, so the row sums r_i(S) are one
cumulative sum (vectorised Gray code), and ``∂perm/∂A_{kc} = (−1)^n Σ_{S∋c} (−1)^{|S|}
Π_{i≠k} r_i(S)``. Log-space-safe scaling: each detection row is divided by its maximum (the
factors cancel in w), so entries lie in [0, 1] and nothing overflows.

Before any of this, pairs outside the χ² gate are removed (L = 0), landmarks far from every
detection drop out, and the bipartite gate graph is split into connected components, each solved
on its own (the joint sum factorises over components). A component with ``M_c + K_c >
exact_max_size`` is solved exactly by the subset DP below when it has at most
``exact_max_detections`` detections (its cost grows with 2^K_c, not 2^(K_c+M_c): a few detections
gated to many landmarks, as in clutter, stay exact), else approximated by its k best joint
assignments (Murty's algorithm over ``scipy.optimize.linear_sum_assignment``), the weights being
the normalised likelihoods of those assignments. A component of more than
``kbest_max_detections`` detections (a crowd of mutually gated detections: Murty's cost grows as
k · K_c assignment problems of size K_c × (M_c + K_c), seconds a frame at K_c = 200) is handed to
loopy belief propagation instead (:func:`_bp_component`, O(K_c M_c) a sweep; in dense clusters its
marginals are also much closer to the exact ones than the 50 best assignments, which hold a small
share of the mass there). :func:`brute_force_weights` enumerates 𝔻_t directly (tests only).

Fast paths (exact): a one-detection component is a softmax over its options; several frames are
associated in one call by :func:`association_weights_grouped` (exclusivity within a frame only),
which solves every one-detection component of every frame in one vectorised pass and batches the
small multi-detection components, by number of detections K_c, through a dynamic programme over
the subsets of assigned detections (:func:`_dp_marginals`, O(M_c K_c 2^K_c) instead of Ryser's
O(2^(K_c+M_c))); :func:`window_log_likelihoods` is :func:`frame_log_likelihoods` for the
detections of several frames at once.

Weights are returned as an array (K, M + 2): columns 0..M-1 the landmarks, column M birth
(:data:`BIRTH`), column M + 1 clutter (:data:`CLUTTER`); each row sums to 1.
"""

from __future__ import annotations

import functools
import heapq
import itertools
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from . import _kernels

BIRTH = -2  # column index (from the end) of the birth hypothesis
#: Default largest component (detections) approximated by Murty's k-best; larger ones use belief
#: propagation (bounded cost; also closer to the exact marginals than 50-best in dense clusters).
KBEST_MAX_DETECTIONS = 16
#: Largest component (detections) whose failed Ryser permanent is redone by the exact subset DP
#: (O(M 2^K) memory) before falling back to k-best.
DP_FALLBACK_MAX_DETECTIONS = 14
CLUTTER = -1  # column index (from the end) of the clutter hypothesis


# ---------------------------------------------------------------------------------------------
# Permanents
# ---------------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=32)
def _gray_tables(n: int):
    """Gray-code tables of size n (read-only, cached): changed column ``bit``, its ``sign``
    (+1 added / −1 removed), the ``gray`` codes, the ``parity`` (−1)^{|S|} and the membership
    matrix ``member[i, c] = [c ∈ S_i]``."""
    idx = np.arange(1, 1 << n, dtype=np.int64)
    low = idx & -idx
    bit = np.zeros_like(idx)
    # bit index of the lowest set bit (exact integer log2 of a power of two)
    for b in range(n):
        bit[low == (1 << b)] = b
    gray = idx ^ (idx >> 1)
    sign = np.where((gray >> bit) & 1, 1.0, -1.0)  # column added (+) or removed (−)
    parity = np.where(idx & 1, -1.0, 1.0)  # popcount(gray_i) ≡ i (mod 2)
    member = ((gray[:, None] >> np.arange(n)) & 1).astype(float)
    for arr in (bit, gray, sign, parity, member):
        arr.flags.writeable = False
    return bit, gray, sign, parity, member


def _gray_code_rowsums(a: np.ndarray):
    """Row sums r_i(S) of ``a`` (n×n) for the 2^n − 1 non-empty column subsets in Gray-code order.

    Returns (rowsums (2^n−1, n), gray codes (2^n−1,), parity signs (−1)^{|S|} (2^n−1,))."""
    n = a.shape[0]
    bit, gray, sign, parity, _ = _gray_tables(n)
    rowsums = np.cumsum(sign[:, None] * a.T[bit], axis=0)
    return rowsums, gray, parity


def ryser_permanent(a) -> float:
    """Permanent of a square matrix by Ryser's formula in Gray-code order, O(2^n n)."""
    a = np.asarray(a, dtype=float)
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        raise ValueError(f"permanent needs a square matrix, got shape {a.shape}")
    n = a.shape[0]
    if n == 0:
        return 1.0
    rowsums, _, parity = _gray_code_rowsums(a)
    return float((-1) ** n * np.sum(parity * np.prod(rowsums, axis=1)))


def permanent_with_gradient(a, rows: int):
    """perm(a) and ∂perm/∂a[i, :] for the first ``rows`` rows, from one Ryser pass."""
    a = np.asarray(a, dtype=float)
    n = a.shape[0]
    rowsums, gray, parity = _gray_code_rowsums(a)
    coef = (-1) ** n * parity
    perm = float(np.sum(coef * np.prod(rowsums, axis=1)))
    # products of all row sums except row i, via prefix/suffix products (no division by zero)
    ones = np.ones((rowsums.shape[0], 1))
    prefix = np.cumprod(np.hstack([ones, rowsums[:, :-1]]), axis=1)
    suffix = np.cumprod(np.hstack([ones, rowsums[:, :0:-1]]), axis=1)[:, ::-1]
    except_i = prefix[:, :rows] * suffix[:, :rows]
    member = _gray_tables(n)[4]  # c ∈ S
    grad = (coef[:, None] * except_i).T @ member
    return perm, grad


def _exact_component(loglik: np.ndarray, log_dummy: np.ndarray):
    """Exact marginals (K, M+1) [landmarks…, dummy] of one component via the augmented permanent.
    Returns None if the result fails the sanity checks (numerical cancellation)."""
    k, m = loglik.shape
    n = m + k
    s = np.maximum(np.max(loglik, axis=1, initial=-np.inf), log_dummy)  # row scale
    a = np.ones((n, n))
    a[:k, :m] = np.exp(loglik - s[:, None])
    a[:k, m:] = np.diag(np.exp(log_dummy - s))
    perm, grad = permanent_with_gradient(a, k)
    if not (perm > 0 and np.isfinite(perm)):
        return None
    w_full = a[:k] * grad / perm
    w = np.empty((k, m + 1))
    w[:, :m] = w_full[:, :m]
    w[:, m] = w_full[np.arange(k), m + np.arange(k)]
    if w.min() < -1e-7 or np.abs(w.sum(1) - 1.0).max() > 1e-6:
        return None
    w = np.clip(w, 0.0, None)
    return w / w.sum(1, keepdims=True)


# ---------------------------------------------------------------------------------------------
# k-best joint assignments (Murty)
# ---------------------------------------------------------------------------------------------
def _solve_constrained(cost, forced, excluded):
    c = cost.copy()
    for r, col in excluded:
        c[r, col] = np.inf
    for r, col in forced:
        keep = c[r, col]
        c[r, :] = np.inf
        c[:, col] = np.inf
        c[r, col] = keep
    try:
        rows, cols = linear_sum_assignment(c)
    except ValueError:  # infeasible
        return None
    total = c[rows, cols].sum()
    if not np.isfinite(total):
        return None
    out = np.empty(cost.shape[0], dtype=np.int64)
    out[rows] = cols
    return float(cost[rows, cols].sum()), out


def murty_k_best(cost, k: int):
    """The ``k`` lowest-cost assignments of rows to distinct columns of ``cost`` (R×N, R ≤ N,
    ``np.inf`` = forbidden), by Murty's partitioning over ``linear_sum_assignment``.
    Returns a list of (total cost, column of each row), best first."""
    cost = np.asarray(cost, dtype=float)
    first = _solve_constrained(cost, [], [])
    if first is None or k < 1:
        return []
    tie = itertools.count()
    heap = [(first[0], next(tie), first[1], (), frozenset())]
    out = []
    while heap and len(out) < k:
        total, _, assign, forced, excluded = heapq.heappop(heap)
        out.append((total, assign))
        forced_rows = {r for r, _ in forced}
        cur = list(forced)
        for r in range(cost.shape[0]):
            if r in forced_rows:
                continue
            pair = (r, int(assign[r]))
            sub_excl = excluded | {pair}
            sol = _solve_constrained(cost, cur, sub_excl)
            if sol is not None:
                heapq.heappush(heap, (sol[0], next(tie), sol[1], tuple(cur), sub_excl))
            cur.append(pair)
    return out


def _kbest_component(loglik: np.ndarray, log_dummy: np.ndarray, k_best: int):
    k, m = loglik.shape
    cost = np.full((k, m + k), np.inf)
    cost[:, :m] = -loglik
    cost[np.arange(k), m + np.arange(k)] = -log_dummy
    sols = murty_k_best(cost, k_best)
    totals = np.array([s[0] for s in sols])
    p = np.exp(-(totals - totals.min()))
    p /= p.sum()
    w = np.zeros((k, m + 1))
    for pi, (_, assign) in zip(p, sols):
        cols = np.minimum(assign, m)  # every dummy column -> index m
        w[np.arange(k), cols] += pi
    return w


# ---------------------------------------------------------------------------------------------
# Belief propagation (large components)
# ---------------------------------------------------------------------------------------------
def _loo_logsumexp(x: np.ndarray, axis: int) -> np.ndarray:
    """``log(1 + Σ_{i' ≠ i} exp(x_{i'}))`` along ``axis`` for every i (leave-one-out, with the
    constant 1 of the "no association" option), without cancellation: the full sum minus term i
    is exact to rounding wherever x_i is not the largest term (the difference is at least half
    the sum); the largest entry gets the sum of the others directly."""
    x = np.moveaxis(x, axis, -1)
    top = np.argmax(x, axis=-1)[..., None]
    xmax = np.take_along_axis(x, top, axis=-1)
    shift = np.maximum(xmax, 0.0)  # the constant term exp(0) is part of every sum
    e = np.exp(x - shift)
    one = np.exp(-shift)
    total = one + e.sum(-1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):  # the largest entry: replaced below
        out = shift + np.log(total - e)  # total − e ≥ total / 2 off the largest entry: no cancellation
        np.put_along_axis(e, top, 0.0, axis=-1)
        np.put_along_axis(out, top, shift + np.log(one + e.sum(-1, keepdims=True)), axis=-1)
    return np.moveaxis(out, -1, axis)


def _bp_component(loglik: np.ndarray, log_dummy: np.ndarray, max_iterations: int = 200,
                  tol: float = 1e-7):
    """Approximate marginals (K, M+1) [landmarks…, dummy] of one component by loopy belief
    propagation on the bipartite association graph (Williams & Lau, "Approximate evaluation of
    marginal association probabilities with belief propagation", IEEE TAES 2014), in log space.

    With the likelihood ratios ``L_kj = exp(loglik_kj − log_dummy_k)`` (0 when gated out) the
    messages detection k → landmark j and landmark j → detection k are

        μ_kj = L_kj / (1 + Σ_{j'≠j} L_kj' ν_j'k),   ν_jk = 1 / (1 + Σ_{k'≠k} μ_k'j),

    and ``w_kj ∝ L_kj ν_jk``, ``w_k,dummy ∝ 1``. The iteration converges for this graph (ibid.);
    each sweep costs O(K M), where Murty's k-best costs O(k K) assignment problems of size
    K × (M + K): the E-step stays bounded for a frame of hundreds of mutually gated detections.
    Stops when no log-message changes by more than ``tol`` or after ``max_iterations`` sweeps."""
    ll = loglik - log_dummy[:, None]  # log L, -inf where gated out
    gated = np.isfinite(ll)
    lnu = np.zeros_like(ll)
    for _ in range(max_iterations):
        lmu = ll - _loo_logsumexp(ll + lnu, axis=1)
        new = -_loo_logsumexp(lmu, axis=0)
        change = float(np.max(np.abs(new - lnu)[gated], initial=0.0))
        lnu = new
        if change <= tol:
            break
    s = ll + lnu
    with np.errstate(divide="ignore"):  # a row gated to nothing (not in a real component): dummy
        lse = np.logaddexp(_logsumexp(s, 1), 0.0)
    out = np.empty((ll.shape[0], ll.shape[1] + 1))
    out[:, :-1] = np.exp(s - lse[:, None])
    out[:, -1] = np.exp(-lse)
    return out / out.sum(1, keepdims=True)


# ---------------------------------------------------------------------------------------------
# Brute force (tests)
# ---------------------------------------------------------------------------------------------
def brute_force_weights(loglik, log_birth, log_clutter) -> np.ndarray:
    """Marginal weights (K, M+2) by enumerating every joint association (landmarks exclusive,
    birth/clutter not). Exponential; for tests on tiny frames."""
    loglik = np.asarray(loglik, dtype=float)
    k, m = loglik.shape
    opts = np.concatenate([loglik, np.asarray(log_birth, float)[:, None],
                           np.asarray(log_clutter, float)[:, None]], axis=1)
    acc = np.zeros((k, m + 2))
    logs, assigns = [], []
    for assign in itertools.product(range(m + 2), repeat=k):
        used = [a for a in assign if a < m]
        if len(used) != len(set(used)):
            continue
        lp = sum(opts[i, a] for i, a in enumerate(assign))
        if np.isfinite(lp):
            logs.append(lp)
            assigns.append(assign)
    logs = np.array(logs)
    p = np.exp(logs - logs.max())
    p /= p.sum()
    for pi, assign in zip(p, assigns):
        acc[np.arange(k), list(assign)] += pi
    return acc


# ---------------------------------------------------------------------------------------------
# Front door
# ---------------------------------------------------------------------------------------------
@dataclass
class AssociationResult:
    weights: np.ndarray  # (K, M+2): landmarks, birth, clutter
    methods: dict  # how many components were solved "exact" / "kbest" / "trivial"
    sizes: list  # (K_c, M_c) of each component with at least one landmark


def association_weights(loglik, log_birth, log_clutter, *, method: str = "auto",
                        exact_max_size: int = 12, k_best: int = 50,
                        exact_max_detections: int = 0,
                        kbest_max_detections: int | None = KBEST_MAX_DETECTIONS) -> AssociationResult:
    """Marginal association weights of one frame.

    loglik:      (K, M) log L_{kj}; ``-inf`` for gated-out pairs.
    log_birth:   (K,) log of the birth hypothesis likelihood (finite).
    log_clutter: (K,) log of the clutter hypothesis likelihood (finite).
    method:      "auto" (exact when M_c + K_c ≤ exact_max_size or K_c ≤ exact_max_detections,
                 else k-best, per component), "exact", "kbest" or "brute".
    exact_max_detections: "auto" solves components of up to this many detections exactly by the
                 subset DP whatever their number of landmarks (0: off, the size rule alone).
    kbest_max_detections: "auto" and "kbest" hand a component of more detections than this to
                 belief propagation (:func:`_bp_component`, O(K_c M_c) a sweep) instead of
                 Murty's k-best (O(k_best K_c) assignment problems: seconds for a hundred mutually
                 gated detections); None: no limit. ``methods["bp"]`` counts those components.
    """
    loglik = np.asarray(loglik, dtype=float)
    if loglik.ndim != 2:
        raise ValueError(f"loglik must have shape (K, M), got {loglik.shape}")
    k, m = loglik.shape
    log_birth = np.asarray(log_birth, dtype=float).reshape(-1)
    log_clutter = np.asarray(log_clutter, dtype=float).reshape(-1)
    if log_birth.shape != (k,) or log_clutter.shape != (k,):
        raise ValueError(f"log_birth and log_clutter must have shape ({k},), got "
                         f"{log_birth.shape} and {log_clutter.shape}")
    if not (np.all(np.isfinite(log_birth)) and np.all(np.isfinite(log_clutter))):
        raise ValueError("log_birth and log_clutter must be finite (densities > 0)")
    if np.any(np.isnan(loglik)) or np.any(loglik == np.inf):
        raise ValueError("loglik must not contain NaN or +inf")
    if method not in ("auto", "exact", "kbest", "brute"):
        raise ValueError(f"method must be auto/exact/kbest/brute, got {method!r}")
    if kbest_max_detections is not None and int(kbest_max_detections) < 1:
        raise ValueError(f"kbest_max_detections must be >= 1 or None, got {kbest_max_detections}")

    w = np.zeros((k, m + 2))
    log_dummy = np.logaddexp(log_birth, log_clutter)
    birth_share = np.exp(log_birth - log_dummy)
    methods = {"exact": 0, "kbest": 0, "bp": 0, "trivial": 0}
    sizes = []
    if method == "brute":
        w = brute_force_weights(loglik, log_birth, log_clutter)
        return AssociationResult(w, {"brute": 1}, [(k, m)])
    if k == 0:
        return AssociationResult(w, methods, sizes)

    adj = np.isfinite(loglik)
    dummy = np.zeros(k)
    for det, lms in _components(adj):
        if len(lms) == 0:
            dummy[det] = 1.0
            methods["trivial"] += 1
            continue
        sizes.append((len(det), len(lms)))
        if len(det) == 1 and _closed_form_ok(len(lms), method, exact_max_size, k_best,
                                             exact_max_detections):
            # one detection: the permanent reduces to a softmax over its options
            row = loglik[det[0], lms]
            lse = np.logaddexp(_logsumexp(row, 0), log_dummy[det[0]])
            w[det[0], lms] = np.exp(row - lse)
            dummy[det[0]] = np.exp(log_dummy[det[0]] - lse)
            methods["exact"] += 1
            continue
        sub = loglik[np.ix_(det, lms)]
        res = None
        if _solved_exactly(len(det), len(lms), method, exact_max_size, exact_max_detections):
            # Ryser within the size rule (and always for "exact"), else the subset DP
            small = method == "exact" or len(det) + len(lms) <= exact_max_size
            res = (_exact_component if small else _dp_component)(sub, log_dummy[det])
            if res is None and small and len(det) <= DP_FALLBACK_MAX_DETECTIONS:
                # Ryser's alternating sum cancels on dense frames: the subset DP sums positive terms
                res = _dp_component(sub, log_dummy[det])
        if res is not None:
            methods["exact"] += 1
        if res is None and kbest_max_detections is not None and len(det) > kbest_max_detections:
            res = _bp_component(sub, log_dummy[det])
            methods["bp"] += 1
        if res is None:
            res = _kbest_component(sub, log_dummy[det], k_best)
            methods["kbest"] += 1
        w[np.ix_(det, lms)] = res[:, :-1]
        dummy[det] = res[:, -1]
    w[:, m] = dummy * birth_share
    w[:, m + 1] = dummy * (1.0 - birth_share)
    return AssociationResult(w, methods, sizes)


def _components(adj: np.ndarray):
    """Connected components of the bipartite gate graph ``adj`` (K×M bool) that contain a
    detection: list of (detection indices, landmark indices), ordered by smallest detection.
    Small K: transitive closure of the detection–detection graph by boolean squaring; large K:
    ``scipy.sparse.csgraph.connected_components``."""
    k, m = adj.shape
    if k == 0:
        return []
    if k <= 64:
        a = adj.astype(np.float64)
        reach = (a @ a.T) > 0
        reach[np.diag_indices(k)] = True
        while True:
            nxt = (reach.astype(np.float64) @ reach) > 0
            if np.array_equal(nxt, reach):
                break
            reach = nxt
        label = np.argmax(reach, axis=1)  # smallest detection index of the component
        out = []
        for c in np.unique(label):
            det = np.flatnonzero(label == c)
            out.append((det, np.flatnonzero(adj[det].any(axis=0))))
        return out
    rows, cols = np.nonzero(adj)
    graph = coo_matrix((np.ones(len(rows)), (rows, k + cols)), shape=(k + m, k + m))
    _, comp = connected_components(graph, directed=False)
    return [(np.flatnonzero(comp[:k] == c), np.flatnonzero(comp[k:] == c))
            for c in np.unique(comp[:k])]  # gated-out landmarks never share a component


@functools.lru_cache(maxsize=8)
def _subset_tables(k: int):
    """Tables of the subset DP over k detections: for every (S, d ∈ S) pair, S and S ∖ d; for
    every d, the subsets without d and the same subsets with d; and the dummy product masks."""
    n = 1 << k
    sets = np.arange(n)
    pair_s, pair_d = [], []
    for d in range(k):
        has = sets[(sets >> d) & 1 == 1]
        pair_s.append(has)
        pair_d.append(np.full(len(has), d))
    pair_s = np.concatenate(pair_s)
    pair_d = np.concatenate(pair_d)
    pair_src = pair_s ^ (1 << pair_d)
    scatter = np.zeros((len(pair_s), n))
    scatter[np.arange(len(pair_s)), pair_s] = 1.0
    without = np.stack([sets[(sets >> d) & 1 == 0] for d in range(k)])  # (k, n/2)
    with_d = without | (1 << np.arange(k))[:, None]
    unassigned = ((sets[:, None] >> np.arange(k)) & 1) == 0  # (n, k): d ∉ S
    return pair_src, pair_d, scatter, without, with_d, unassigned


def _dp_marginals(a: np.ndarray, b: np.ndarray):
    """Exact association marginals of a batch of components by dynamic programming over the
    subsets of assigned detections (the permanent of :func:`_exact_component`, organised
    landmark by landmark): a (B, K, M) scaled likelihoods (0 = gated out / padding), b (B, K)
    scaled dummy likelihoods. O(M · K · 2^K) per component instead of Ryser's O(2^(K+M) (K+M)).

        F_j(S) = F_{j−1}(S) + Σ_{d∈S} F_{j−1}(S∖d) a_{dj}      (landmarks 1..j used by S)
        G_j(S) = G_{j+1}(S) + Σ_{d∉S} a_{dj} G_{j+1}(S ∪ d),  G_{M+1}(S) = Π_{d∉S} b_d
        Z = G_1(∅),  w_{dj} = a_{dj} Σ_{S∌d} F_{j−1}(S) G_{j+1}(S ∪ d) / Z.

    Returns (w (B, K, M), dummy (B, K), Z (B,))."""
    nb, k, m = a.shape
    pair_src, pair_d, scatter, without, with_d, unassigned = _subset_tables(k)
    n = 1 << k
    fwd = np.zeros((m + 1, nb, n))
    fwd[0, :, 0] = 1.0
    for j in range(m):
        f = fwd[j]
        fwd[j + 1] = f + (f[:, pair_src] * a[:, pair_d, j]) @ scatter
    bwd = np.empty((m + 1, nb, n))
    bwd[m] = np.prod(np.where(unassigned[None], b[:, None, :], 1.0), axis=2)
    for j in range(m - 1, -1, -1):
        g = bwd[j + 1]
        # G_j(S) = G_{j+1}(S) + Σ_{d∉S} a_dj G_{j+1}(S ∪ d): transpose of the forward scatter
        bwd[j] = g + ((g @ scatter.T) * a[:, pair_d, j]) @ _gather_back(k)
    z = bwd[0][:, 0]
    # marginals: Σ_{S∌d} F_{j}(S) G_{j+1}(S ∪ d), j = 0..M-1 (F after j landmarks)
    fs = fwd[:m][:, :, without]  # (M, B, K, n/2)
    gs = bwd[1:][:, :, with_d]
    w = a * np.transpose((fs * gs).sum(-1), (1, 2, 0)) / z[:, None, None]
    dummy = 1.0 - w.sum(2)
    return w, dummy, z


def _dp_component(loglik: np.ndarray, log_dummy: np.ndarray):
    """Exact marginals (K, M+1) [landmarks…, dummy] of one component by the subset DP (the same
    result as :func:`_exact_component`, cost O(M K 2^K)); None if the sanity checks fail."""
    sc = np.maximum(np.max(loglik, axis=1, initial=-np.inf), log_dummy)
    w, d, z = _dp_marginals(np.exp(loglik - sc[:, None])[None], np.exp(log_dummy - sc)[None])
    if not (z[0] > 0 and np.isfinite(z[0])) or w.min() < -1e-7 or d.min() < -1e-7:
        return None
    out = np.clip(np.concatenate([w[0], d[0][:, None]], axis=1), 0.0, None)
    return out / out.sum(1, keepdims=True)


@functools.lru_cache(maxsize=8)
def _gather_back(k: int) -> np.ndarray:
    """(pairs, 2^k) map of pair (S, d) to the subset S ∖ d (the backward DP's target)."""
    pair_src, _, scatter, _, _, _ = _subset_tables(k)
    out = np.zeros_like(scatter)
    out[np.arange(len(pair_src)), pair_src] = 1.0
    return out


def _solved_exactly(kc: int, mc: int, method: str, exact_max_size: int,
                    exact_max_detections: int) -> bool:
    """Whether a component of kc detections and mc landmarks is solved exactly (the rule of
    ``method``; ``_kernels.grouped_weights`` applies the same rule in compiled code)."""
    return method == "exact" or (method == "auto" and (kc + mc <= exact_max_size
                                                       or kc <= exact_max_detections))


def _closed_form_ok(n_lms: int, method: str, exact_max_size: int, k_best: int,
                    exact_max_detections: int = 0) -> bool:
    """Whether a one-detection component may use the closed form (it is exact; ``"kbest"`` and
    ``"auto"`` above the exact size keep their k-best semantics when k is too small to be exact)."""
    if method == "exact":
        return True
    if method == "auto":
        return n_lms + 1 <= exact_max_size or k_best >= n_lms + 1 or exact_max_detections >= 1
    return k_best >= n_lms + 1  # kbest: the k best of n_lms + 1 options are all of them


def association_weights_grouped(loglik, log_birth, log_clutter, group, *, method: str = "auto",
                                exact_max_size: int = 12, k_best: int = 50,
                                dp_max_detections: int = 6, kernels: str = "numpy",
                                exact_max_detections: int = 0,
                                kbest_max_detections: int | None = KBEST_MAX_DETECTIONS) -> np.ndarray:
    """Weights (N, M+2) of the detections of several frames at once: ``group[n]`` is the frame of
    row n, and the one-detection-per-landmark constraint holds within a frame only. Identical to
    calling :func:`association_weights` per frame. Rows that share none of their gated landmarks
    with another row of their frame (the usual case) are one-detection components, solved in
    closed form for all frames in one vectorised pass. The other components that the per-frame
    call would solve exactly (and have at most ``dp_max_detections`` detections) are batched by
    their number of detections through the exact subset DP :func:`_dp_marginals`; the rest
    (k-best / belief propagation, larger components) go to :func:`association_weights` one
    component at a time, with ``kbest_max_detections``.

    ``kernels``: "numpy" (the code below, the reference), "numba" / "auto": the closed forms and
    the subset DP of every component compiled (:func:`._kernels.grouped_weights`; rows of one
    frame must then be contiguous, as the mapper stacks them), the rest back here."""
    loglik = np.asarray(loglik, dtype=float)
    n, m = loglik.shape
    group = np.asarray(group, dtype=np.int64)
    log_birth = np.asarray(log_birth, dtype=float)
    log_clutter = np.asarray(log_clutter, dtype=float)
    w = np.zeros((n, m + 2))
    if n == 0:
        return w
    if method != "brute" and _kernels.resolve(kernels) and (n < 2 or np.all(np.diff(group) >= 0)):
        w, todo = _kernels.grouped_weights(
            np.ascontiguousarray(loglik), log_birth, log_clutter, group,
            {"auto": 0, "exact": 1, "kbest": 2}[method], int(exact_max_size), int(k_best),
            int(dp_max_detections), int(exact_max_detections))
        if todo.any():  # k-best / large components: whole components, so the subset is closed
            rows = np.flatnonzero(todo)
            w[rows] = association_weights_grouped(
                loglik[rows], log_birth[rows], log_clutter[rows], group[rows], method=method,
                exact_max_size=exact_max_size, k_best=k_best,
                dp_max_detections=dp_max_detections, exact_max_detections=exact_max_detections,
                kbest_max_detections=kbest_max_detections)
        return w
    if method == "brute":
        single = np.zeros(n, dtype=bool)
    else:
        adj = np.isfinite(loglik)
        _, g = np.unique(group, return_inverse=True)
        onehot = np.zeros((g.max() + 1, n))
        onehot[g, np.arange(n)] = 1.0
        count = (onehot @ adj)[g]  # (N, M): rows of the same frame gated to landmark j
        single = ~np.any(adj & (count > 1.5), axis=1)
        n_lms = adj.sum(1)
        if method == "auto":
            single &= (n_lms + 1 <= exact_max_size) | (k_best >= n_lms + 1) | (exact_max_detections >= 1)
        elif method == "kbest":  # the k best of n_lms + 1 options are all of them: exact
            single &= k_best >= n_lms + 1
    if single.any():
        ll = loglik[single]
        ld = np.logaddexp(log_birth[single], log_clutter[single])
        if m == 0:
            lse = ld
        else:
            with np.errstate(divide="ignore"):
                lse = np.logaddexp(_logsumexp(ll, 1), ld)
        ws = np.zeros((len(ll), m + 2))
        ws[:, :m] = np.exp(ll - lse[:, None])
        dummy = np.exp(ld - lse)
        share = np.exp(log_birth[single] - ld)
        ws[:, m] = dummy * share
        ws[:, m + 1] = dummy * (1.0 - share)
        w[single] = ws
    rest = np.flatnonzero(~single)
    if len(rest) == 0:
        return w
    if method == "brute":
        for gid in np.unique(group[rest]):
            rows = rest[group[rest] == gid]
            w[rows] = association_weights(loglik[rows], log_birth[rows], log_clutter[rows],
                                          method=method).weights
        return w
    # multi-detection components: exact ones batched by size through the subset DP
    log_dummy = np.logaddexp(log_birth, log_clutter)
    batches: dict[int, list] = {}
    # components of all remaining rows at once: the gate graph of each frame (rows linked through
    # the landmark nodes (frame, j)), by sparse connected components: O(edges), where a boolean
    # transitive closure costs O(N³) for N rows (seconds for a window of crowded frames)
    label = _grouped_component_labels(adj[rest], group[rest])
    for c in np.unique(label):
        det = rest[label == c]
        lms = np.flatnonzero(adj[det].any(axis=0))
        kc, mc = len(det), len(lms)
        if kc <= dp_max_detections and _solved_exactly(kc, mc, method, exact_max_size,
                                                       exact_max_detections):
            batches.setdefault(kc, []).append((det, lms))
            continue
        w[det] = association_weights(loglik[det], log_birth[det], log_clutter[det],
                                     method=method, exact_max_size=exact_max_size,
                                     k_best=k_best, exact_max_detections=exact_max_detections,
                                     kbest_max_detections=kbest_max_detections).weights
    dummy = np.zeros(n)
    done = np.zeros(n, dtype=bool)
    for kc, comps in batches.items():
        mmax = max(len(lms) for _, lms in comps)
        ll = np.full((len(comps), kc, mmax), -np.inf)
        for i, (det, lms) in enumerate(comps):
            ll[i, :, :len(lms)] = loglik[np.ix_(det, lms)]
        dets = np.stack([det for det, _ in comps])
        ld = log_dummy[dets]
        sc = np.maximum(ll.max(axis=2), ld)  # row scale: entries in [0, 1]
        wc, dc, z = _dp_marginals(np.exp(ll - sc[:, :, None]), np.exp(ld - sc))
        ok = (z > 0) & np.isfinite(z) & (wc.min(axis=(1, 2)) >= -1e-7) & (dc.min(1) >= -1e-7)
        for i, (det, lms) in enumerate(comps):
            if not ok[i]:  # numerical trouble: the per-component path (Ryser, k-best fallback)
                w[det] = association_weights(loglik[det], log_birth[det], log_clutter[det],
                                             method=method, exact_max_size=exact_max_size,
                                             k_best=k_best,
                                             exact_max_detections=exact_max_detections,
                                             kbest_max_detections=kbest_max_detections).weights
                continue
            w[np.ix_(det, lms)] = np.clip(wc[i, :, :len(lms)], 0.0, None)
            dummy[det] = np.clip(dc[i], 0.0, None)
            done[det] = True
    if done.any():
        share = np.exp(log_birth[done] - log_dummy[done])
        w[done, m] = dummy[done] * share
        w[done, m + 1] = dummy[done] * (1.0 - share)
        w[done] /= w[done].sum(1, keepdims=True)
    return w


def _grouped_component_labels(adj: np.ndarray, group: np.ndarray) -> np.ndarray:
    """Component label of every row of ``adj`` (N×M bool), rows of one ``group`` (frame) linked
    when they share a gated landmark: the smallest row index of its component."""
    n, m = adj.shape
    rows, cols = np.nonzero(adj)
    _, g = np.unique(group, return_inverse=True)
    graph = coo_matrix((np.ones(len(rows)), (rows, n + g[rows] * m + cols)),
                       shape=(n + (g.max() + 1) * m, n + (g.max() + 1) * m))
    _, comp = connected_components(graph, directed=False)
    comp = comp[:n]
    first = np.full(comp.max() + 1, n)
    np.minimum.at(first, comp, np.arange(n))
    return first[comp]


# ---------------------------------------------------------------------------------------------
# Likelihoods of one frame
# ---------------------------------------------------------------------------------------------
def _logsumexp(a, axis):
    mx = np.max(a, axis=axis, keepdims=True)
    mx = np.where(np.isfinite(mx), mx, 0.0)
    return np.squeeze(mx, axis) + np.log(np.sum(np.exp(a - mx), axis=axis))


def innovation_mahalanobis(pose, det_pos, det_cov, lm_pos, lm_cov):
    """Squared Mahalanobis distances d²_{kj} = νᵀ S⁻¹ ν (K, M) of the innovations
    ν = s^p_k − h(x, l^p_j), S = R_k + H P_j Hᵀ, and det S (K, M)."""
    det_pos = np.asarray(det_pos, float).reshape(-1, 2)
    det_cov = np.asarray(det_cov, float).reshape(-1, 2, 2)
    lm_pos = np.asarray(lm_pos, float).reshape(-1, 2)
    lm_cov = np.asarray(lm_cov, float).reshape(-1, 2, 2)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    rt = np.array([[c, s], [-s, c]])  # H = R(θ)ᵀ
    pred = (lm_pos - np.asarray(pose[:2], float)) @ rt.T  # h(x, l^p) (M, 2)
    hp = np.einsum("ab,mbc,dc->mad", rt, lm_cov, rt)  # H P Hᵀ
    sc = det_cov[:, None] + hp[None]  # (K, M, 2, 2)
    r = det_pos[:, None, :] - pred[None]  # (K, M, 2)
    det = sc[..., 0, 0] * sc[..., 1, 1] - sc[..., 0, 1] * sc[..., 1, 0]
    d2 = (sc[..., 1, 1] * r[..., 0] ** 2 - 2 * sc[..., 0, 1] * r[..., 0] * r[..., 1]
          + sc[..., 0, 0] * r[..., 1] ** 2) / det
    return d2, det


def _detection_semantics(det_class_loglik, k: int, temperature: float, class_log_prior):
    """The semantic part shared by the per-frame and the batched likelihoods: (has (K,) bool,
    tempered log-likelihoods with NaN rows -> 0 (K, C), log class prior (C,), the class-marginal
    semantic factor of a birth / clutter hypothesis (K,))."""
    ll = np.asarray(det_class_loglik, float).reshape(k, -1) * temperature
    ncls = ll.shape[1]
    has = ~np.any(np.isnan(ll), axis=1)
    ll0 = np.where(has[:, None], ll, 0.0)
    prior = np.full(ncls, -np.log(ncls)) if class_log_prior is None else np.asarray(class_log_prior, float)
    sem_new = np.where(has, _logsumexp(ll0 + prior[None], axis=1), 0.0)
    return has, ll0, prior, sem_new


def frame_log_likelihoods(pose, det_pos, det_cov, lm_pos, lm_cov, *, det_class_loglik=None,
                          lm_class_logbelief=None, birth_density: float, clutter_density: float,
                          gate_chi2: float = 13.82, use_semantics: bool = True,
                          semantic_mode: str = "belief", semantic_temperature: float = 1.0,
                          class_log_prior=None):
    """log L (K, M), log birth (K,), log clutter (K,) of one frame (see the module docstring).

    pose (3,); det_pos (K, 2) robot frame; det_cov (K, 2, 2); lm_pos (M, 2) world; lm_cov (M, 2, 2);
    det_class_loglik (K, C) with NaN rows for detections without semantics; lm_class_logbelief
    (M, C) normalised log-probabilities. Pairs with Mahalanobis distance² > ``gate_chi2`` get −inf.
    """
    det_pos = np.asarray(det_pos, float).reshape(-1, 2)
    k, m = len(det_pos), len(np.asarray(lm_pos).reshape(-1, 2))
    d2, det = innovation_mahalanobis(pose, det_pos, det_cov, lm_pos, lm_cov)
    loglik = -0.5 * d2 - 0.5 * np.log(det) - np.log(2 * np.pi)
    loglik = np.where(d2 <= gate_chi2, loglik, -np.inf)
    log_b = np.full(k, np.log(birth_density))
    log_c = np.full(k, np.log(clutter_density))
    if use_semantics and det_class_loglik is not None and k > 0:
        has, ll0, prior, sem_new = _detection_semantics(det_class_loglik, k, semantic_temperature,
                                                        class_log_prior)
        ncls = ll0.shape[1]
        log_b = log_b + sem_new
        log_c = log_c + sem_new
        if m > 0:
            if lm_class_logbelief is None:
                lb = np.tile(prior, (m, 1))
            else:
                lb = np.asarray(lm_class_logbelief, float).reshape(m, ncls)
            if semantic_mode == "belief":
                sem = _logsumexp(ll0[:, None, :] + lb[None], axis=2)  # (K, M)
            elif semantic_mode == "label":
                sem = ll0[:, np.argmax(lb, axis=1)]
            else:
                raise ValueError(f"semantic_mode must be 'belief' or 'label', got {semantic_mode!r}")
            sem = np.where(has[:, None], sem, 0.0)
            loglik = loglik + sem
    return loglik, log_b, log_c



def window_log_likelihoods(poses, det_pos, det_cov, lm_pos, lm_cov, *, lm_var=None,
                           det_class_loglik=None, lm_class_logbelief=None,
                           birth_density: float, clutter_density: float,
                           gate_chi2: float = 13.82, use_semantics: bool = True,
                           semantic_mode: str = "belief", semantic_temperature: float = 1.0,
                           class_log_prior=None, kernels: str = "numpy"):
    """:func:`frame_log_likelihoods` of the detections of several frames in one pass.

    poses (N, 3): the pose of each detection's frame; det_pos (N, 2); det_cov (N, 2, 2); lm_pos
    (M, 2); lm_cov (M, 2, 2); lm_var (N, M) or None: isotropic variance added to P_j for row n
    (drift inflation, per frame); det_class_loglik (N, C) with NaN rows; lm_class_logbelief
    (N, M, C) (the belief each row sees: per-frame cavity beliefs) or None (class prior).
    Row n equals ``frame_log_likelihoods`` of its frame with covariances ``P_j + lm_var[n, j] I``
    (2×2 algebra in closed form, no per-frame loop). ``kernels`` "numba" / "auto": the geometric
    term and the "belief" semantic term compiled (:mod:`._kernels`), the same values."""
    poses = np.asarray(poses, float).reshape(-1, 3)
    det_pos = np.asarray(det_pos, float).reshape(-1, 2)
    det_cov = np.asarray(det_cov, float).reshape(-1, 2, 2)
    lm_pos = np.asarray(lm_pos, float).reshape(-1, 2)
    lm_cov = np.asarray(lm_cov, float).reshape(-1, 2, 2)
    k, m = len(det_pos), len(lm_pos)
    if _kernels.resolve(kernels):
        lv = np.zeros((k, m)) if lm_var is None else np.ascontiguousarray(lm_var, dtype=float)
        loglik = _kernels.window_geometry(poses, det_pos, det_cov, lm_pos, lm_cov, lv,
                                          float(gate_chi2))
        return _window_semantics(loglik, k, m, det_class_loglik, lm_class_logbelief,
                                 birth_density, clutter_density, use_semantics, semantic_mode,
                                 semantic_temperature, class_log_prior, compiled=True)
    c = np.cos(poses[:, 2])[:, None]
    s = np.sin(poses[:, 2])[:, None]
    dx = lm_pos[None, :, 0] - poses[:, 0:1]
    dy = lm_pos[None, :, 1] - poses[:, 1:2]
    r0 = det_pos[:, 0:1] - (c * dx + s * dy)  # innovation ν = s^p − R(θ)ᵀ(l − p)
    r1 = det_pos[:, 1:2] - (c * dy - s * dx)
    pa, pb, pd = lm_cov[None, :, 0, 0], lm_cov[None, :, 0, 1], lm_cov[None, :, 1, 1]
    cc, ss, cs = c * c, s * s, c * s
    s00 = cc * pa + 2 * cs * pb + ss * pd + det_cov[:, 0:1, 0]  # S = R_k + R(θ)ᵀ P R(θ)
    s11 = ss * pa - 2 * cs * pb + cc * pd + det_cov[:, 1:2, 1]
    s01 = (cc - ss) * pb + cs * (pd - pa) + det_cov[:, 0:1, 1]
    if lm_var is not None:
        s00 = s00 + lm_var
        s11 = s11 + lm_var
    det = s00 * s11 - s01 * s01
    d2 = (s11 * r0 * r0 - 2 * s01 * r0 * r1 + s00 * r1 * r1) / det
    loglik = -0.5 * d2 - 0.5 * np.log(det) - np.log(2 * np.pi)
    loglik = np.where(d2 <= gate_chi2, loglik, -np.inf)
    return _window_semantics(loglik, k, m, det_class_loglik, lm_class_logbelief, birth_density,
                             clutter_density, use_semantics, semantic_mode, semantic_temperature,
                             class_log_prior, compiled=False)


def _window_semantics(loglik, k, m, det_class_loglik, lm_class_logbelief, birth_density,
                      clutter_density, use_semantics, semantic_mode, semantic_temperature,
                      class_log_prior, compiled):
    """The semantic terms of :func:`window_log_likelihoods` added to the geometric ``loglik``."""
    log_b = np.full(k, np.log(birth_density))
    log_c = np.full(k, np.log(clutter_density))
    if use_semantics and det_class_loglik is not None and k > 0:
        has, ll0, prior, sem_new = _detection_semantics(det_class_loglik, k, semantic_temperature,
                                                        class_log_prior)
        ncls = ll0.shape[1]
        log_b = log_b + sem_new
        log_c = log_c + sem_new
        if m > 0:
            if lm_class_logbelief is None:
                lb = np.broadcast_to(prior, (k, m, ncls))
            else:
                lb = np.asarray(lm_class_logbelief, float).reshape(k, m, ncls)
            if compiled and semantic_mode == "belief":
                _kernels.add_belief_semantics(loglik, np.ascontiguousarray(ll0), has,
                                              np.ascontiguousarray(lb))
                return loglik, log_b, log_c
            if semantic_mode == "belief":
                sem = _logsumexp(ll0[:, None, :] + lb, axis=2)  # (N, M)
            elif semantic_mode == "label":
                sem = np.take_along_axis(ll0, np.argmax(lb, axis=2), axis=1)
            else:
                raise ValueError(f"semantic_mode must be 'belief' or 'label', got {semantic_mode!r}")
            loglik = loglik + np.where(has[:, None], sem, 0.0)
    return loglik, log_b, log_c
