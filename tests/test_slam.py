"""Tests of vfe.slam: E-step (permanent / k-best / brute force), M-step, mappers, simulation."""

import dataclasses
import itertools
import math

import numpy as np
import pytest
from scipy.stats import multivariate_normal

from vfe.slam import (
    Detection,
    EMConfig,
    GeometricEMMapper,
    HungarianMapper,
    Landmark,
    NearestNeighbourMapper,
    SemanticEMMapper,
    SimConfig,
    WindowProblem,
    association_weights,
    brute_force_weights,
    frame_log_likelihoods,
    gaussian_class_loglik,
    murty_k_best,
    ryser_permanent,
    simulate_sequence,
    solve_window,
)
from vfe.slam.association import association_weights_grouped, window_log_likelihoods
from vfe.slam.geometry import se2_between, world_to_robot
from vfe.slam.optimise import solve_window_gn, sqrt_information


def _random_frame(rng, k, m, p_gate=0.25):
    ll = rng.normal(0.0, 2.0, (k, m))
    ll[rng.random((k, m)) < p_gate] = -np.inf
    return ll, rng.normal(-1.0, 1.0, k), rng.normal(-1.5, 1.0, k)


# ------------------------------------------------------------------------------------ E-step
def test_ryser_permanent_matches_definition():
    rng = np.random.default_rng(0)
    for n in (1, 2, 3, 5):
        a = rng.random((n, n))
        ref = sum(np.prod(a[np.arange(n), list(p)]) for p in itertools.permutations(range(n)))
        assert ryser_permanent(a) == pytest.approx(ref, rel=1e-12)
    assert ryser_permanent(np.ones((7, 7))) == pytest.approx(math.factorial(7), rel=1e-12)


@pytest.mark.parametrize("k,m", [(1, 0), (1, 1), (2, 1), (2, 3), (3, 3), (4, 2), (3, 4)])
def test_exact_estep_matches_brute_force(k, m):
    rng = np.random.default_rng(10 * k + m)
    for _ in range(3):
        ll, lb, lc = _random_frame(rng, k, m)
        ref = brute_force_weights(ll, lb, lc)
        res = association_weights(ll, lb, lc, method="exact", exact_max_size=99)
        np.testing.assert_allclose(res.weights, ref, atol=1e-10)
        np.testing.assert_allclose(res.weights.sum(1), 1.0, atol=1e-12)
        # birth / clutter split in the ratio of their likelihoods
        dummy = ref[:, -2] + ref[:, -1]
        np.testing.assert_allclose(ref[:, -2], dummy / (1 + np.exp(lc - lb)), atol=1e-12)


def test_weights_rows_sum_to_one_auto_with_gating_and_components():
    rng = np.random.default_rng(1)
    ll, lb, lc = _random_frame(rng, 6, 9, p_gate=0.7)
    ll[:, 8] = -np.inf  # a landmark gated out for every detection
    res = association_weights(ll, lb, lc, method="auto", exact_max_size=8, k_best=5)
    np.testing.assert_allclose(res.weights.sum(1), 1.0, atol=1e-12)
    assert np.all(res.weights >= 0)
    assert np.all(res.weights[:, 8] == 0)
    assert np.all(res.weights[:, :-2][~np.isfinite(ll)] == 0)


def test_no_landmark_can_take_two_detections():
    # two detections that both fit landmark 0 perfectly: the joint constraint shares it
    ll = np.array([[5.0], [5.0]])
    w = association_weights(ll, [-5.0, -5.0], [-5.0, -5.0]).weights
    assert w[0, 0] + w[1, 0] <= 1.0 + 1e-12
    assert w[0, 0] == pytest.approx(w[1, 0])


def test_kbest_equals_exact_when_k_covers_all_assignments():
    rng = np.random.default_rng(2)
    for k, m in [(2, 2), (3, 3), (3, 4)]:
        ll, lb, lc = _random_frame(rng, k, m, p_gate=0.0)
        n_assign = sum(math.comb(k, r) * math.comb(m, r) * math.factorial(r) for r in range(k + 1))
        ex = association_weights(ll, lb, lc, method="exact").weights
        kb = association_weights(ll, lb, lc, method="kbest", k_best=n_assign).weights
        np.testing.assert_allclose(kb, ex, atol=1e-12)
        few = association_weights(ll, lb, lc, method="kbest", k_best=1).weights
        assert np.abs(few - ex).max() > 1e-6  # and it is an approximation below that


def test_murty_returns_distinct_assignments_in_cost_order():
    rng = np.random.default_rng(3)
    cost = rng.random((3, 5))
    sols = murty_k_best(cost, 100)
    assert len(sols) == 5 * 4 * 3  # all injective maps of 3 rows into 5 columns
    totals = [s[0] for s in sols]
    assert totals == sorted(totals)
    assert len({tuple(s[1]) for s in sols}) == len(sols)


def test_exact_is_used_when_small_and_kbest_when_large():
    rng = np.random.default_rng(4)
    ll, lb, lc = _random_frame(rng, 5, 6, p_gate=0.0)
    assert association_weights(ll, lb, lc, exact_max_size=11).methods["exact"] == 1
    assert association_weights(ll, lb, lc, exact_max_size=10).methods["kbest"] == 1


def test_semantics_resolve_geometrically_ambiguous_association():
    """Two landmarks 0.3 m apart of different classes; the detection lies nearer the wrong one, but
    its feature says class 1: semantic EM picks landmark 1, geometry alone picks landmark 0."""
    means = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    lm = np.array([[2.0, 0.0], [2.0, 0.3]])
    lcov = np.tile(0.01 * np.eye(2), (2, 1, 1))
    belief = np.log(np.array([[0.97, 0.03], [0.03, 0.97]]))
    z = np.array([[2.0, 0.1]])
    ll = gaussian_class_loglik(means[1] + np.array([0.2, -0.1, 0.1]), means)[None]
    common = dict(det_class_loglik=ll, lm_class_logbelief=belief, birth_density=0.05,
                  clutter_density=0.05)
    sem = association_weights(*frame_log_likelihoods(np.zeros(3), z, [0.04 * np.eye(2)], lm, lcov,
                                                     use_semantics=True, **common)).weights
    geo = association_weights(*frame_log_likelihoods(np.zeros(3), z, [0.04 * np.eye(2)], lm, lcov,
                                                     use_semantics=False, **common)).weights
    assert np.argmax(sem[0]) == 1 and sem[0, 1] > 0.9
    assert np.argmax(geo[0]) == 0


def test_label_mode_uses_argmax_of_belief():
    means = np.array([[0.0, 0.0], [2.0, 0.0]])
    ll = gaussian_class_loglik(np.array([[1.5, 0.0]]), means)
    lb = np.log(np.array([[0.6, 0.4]]))
    out, _, _ = frame_log_likelihoods(np.zeros(3), [[1.0, 0.0]], [np.eye(2)], [[1.0, 0.0]],
                                      [np.eye(2)], det_class_loglik=ll, lm_class_logbelief=lb,
                                      birth_density=0.1, clutter_density=0.1, semantic_mode="label")
    geo, _, _ = frame_log_likelihoods(np.zeros(3), [[1.0, 0.0]], [np.eye(2)], [[1.0, 0.0]],
                                      [np.eye(2)], birth_density=0.1, clutter_density=0.1,
                                      use_semantics=False)
    assert out[0, 0] == pytest.approx(geo[0, 0] + ll[0, 0])


def test_gaussian_class_loglik_matches_scipy():
    rng = np.random.default_rng(5)
    means, mu = rng.normal(size=(4, 6)), rng.normal(size=(3, 6))
    ref = np.array([[multivariate_normal(m, np.eye(6)).logpdf(x) for m in means] for x in mu])
    np.testing.assert_allclose(gaussian_class_loglik(mu, means), ref, atol=1e-10)
    assert gaussian_class_loglik(mu[0], means).shape == (4,)
    with pytest.raises(ValueError, match="mu must have shape"):
        gaussian_class_loglik(rng.normal(size=(3, 5)), means)


# ------------------------------------------------------------------------------------ M-step
def _noiseless_window(rng, n_poses=6, n_lm=5):
    poses = np.zeros((n_poses, 3))
    for t in range(1, n_poses):
        poses[t] = poses[t - 1] + [0.4 * np.cos(poses[t - 1, 2]), 0.4 * np.sin(poses[t - 1, 2]), 0.15]
    lms = rng.uniform([-1, -1], [4, 4], (n_lm, 2))
    fp, fl, fz = [], [], []
    for t in range(n_poses):
        for j in range(n_lm):
            fp.append(t)
            fl.append(j)
            fz.append(world_to_robot(poses[t], lms[j:j + 1])[0])
    odo = np.array([se2_between(poses[t - 1], poses[t]) for t in range(1, n_poses)])
    w = rng.uniform(0.3, 1.0, len(fp))  # arbitrary weights: noiseless data fit at any weight
    si = np.sqrt(w)[:, None, None] * sqrt_information(np.tile(0.01 * np.eye(2), (len(fp), 1, 1)))
    pr = WindowProblem(
        poses=poses + rng.normal(0, 0.05, poses.shape) * [1, 1, 0.3], pose_prior_mean=poses[0],
        pose_prior_sqrt_info=np.eye(3) * 100, odometry=odo, odometry_sqrt_info=np.eye(3) * 20,
        landmarks=lms + rng.normal(0, 0.2, lms.shape), landmark_prior_mean=np.zeros((n_lm, 2)),
        landmark_prior_sqrt_info=np.zeros((n_lm, 2, 2)), factor_pose=np.array(fp),
        factor_landmark=np.array(fl), factor_z=np.array(fz), factor_sqrt_info=si)
    return pr, poses, lms


@pytest.mark.parametrize("jacobian", ["analytic", "sparse-fd"])
def test_mstep_recovers_noiseless_poses_and_landmarks(jacobian):
    pr, poses, lms = _noiseless_window(np.random.default_rng(6))
    p_est, l_est, res = solve_window(pr, max_nfev=50, jacobian=jacobian)
    np.testing.assert_allclose(p_est, poses, atol=1e-5)
    np.testing.assert_allclose(l_est, lms, atol=1e-5)
    assert res.cost < 1e-8


# ------------------------------------------------------------------------------------ mappers
def _static_frames(rng, objs, classes, means, n, sigma=0.1):
    frames = []
    for _ in range(n):
        z = objs + sigma * rng.standard_normal(objs.shape)
        mu = means[classes] + rng.standard_normal((len(objs), means.shape[1]))
        ll = gaussian_class_loglik(mu, means)
        frames.append([Detection(z[i], sigma**2 * np.eye(2), ll[i], mu[i]) for i in range(len(objs))])
    return frames


def test_labels_converge_to_true_class_with_informative_features():
    rng = np.random.default_rng(7)
    means = 2.0 * rng.standard_normal((4, 6))
    objs = np.array([[2.0, -1.0], [2.5, 1.0], [3.5, 0.0]])
    classes = np.array([2, 0, 3])
    m = SemanticEMMapper(EMConfig(window=5))
    for f in _static_frames(rng, objs, classes, means, 15):
        m.step(np.zeros(3), f)
    lms = m.landmarks
    assert len(lms) == 3
    for lm in lms:
        j = np.argmin(np.linalg.norm(objs - lm.position, axis=1))
        assert lm.label == classes[j]
        assert lm.class_belief[classes[j]] > 0.99
        assert lm.feature_mean.shape == (6,)
        assert lm.n_obs == pytest.approx(15, abs=0.5)


def test_semantic_em_associates_close_objects_of_different_classes():
    """Two objects 0.3 m apart with σ = 0.15 m detection noise: geometry is ambiguous, classes
    differ. Semantic EM keeps the two landmarks' detections apart far better than geometry only."""
    rng = np.random.default_rng(8)
    means = 2.5 * np.eye(2, 6)
    objs = np.array([[2.0, 0.0], [2.0, 0.3]])
    classes = np.array([0, 1])
    frames = _static_frames(rng, objs, classes, means, 25, sigma=0.15)
    cfg = EMConfig(window=5, birth_density=0.01, clutter_density=0.01, merge_chi2=None)

    def purity(mapper_cls):
        m = mapper_cls(cfg)
        m.reset()
        hits = {}
        for f in frames:
            m.step(np.zeros(3), f)
            for obj, lid in enumerate(m.last_assignment):
                hits.setdefault(lid, []).append(obj)
        # fraction of detections on a landmark whose majority is their own object
        return sum(max(v.count(0), v.count(1)) for v in hits.values()) / (2 * len(frames)), m

    p_sem, m_sem = purity(SemanticEMMapper)
    p_geo, _ = purity(GeometricEMMapper)
    assert p_sem > 0.9
    assert p_sem > p_geo
    assert sorted(lm.label for lm in m_sem.confirmed_landmarks)[:2] == [0, 1]


@pytest.mark.parametrize("cls", [SemanticEMMapper, GeometricEMMapper, NearestNeighbourMapper,
                                 HungarianMapper])
def test_all_mappers_share_interface_and_stay_bounded(cls):
    sim = SimConfig(steps=30, clutter_rate=1.0)
    seq = simulate_sequence(0, sim)
    m = cls(EMConfig(window=6, sensor_range=sim.sensor_range, sensor_fov=sim.sensor_fov))
    m.reset(seq.poses[0])
    for u, d in zip(seq.odometry, seq.detections):
        m.step(u, d)
        assert len(m._window) <= 6
        assert len(m.last_assignment) == len(d)
    assert m.pose.shape == (3,)
    assert m.poses.shape == (31, 3)
    assert all(isinstance(lm, Landmark) for lm in m.landmarks)
    assert len(m.timings) == 30 and {"e_step_ms", "m_step_ms", "total_ms"} <= set(m.timings[0])
    err = np.linalg.norm(m.poses[:, :2] - seq.poses[:, :2], axis=1)
    assert err.max() < 1.0


def test_determinism():
    sim = SimConfig(steps=20, clutter_rate=2.0)
    a, b = simulate_sequence(5, sim), simulate_sequence(5, sim)
    np.testing.assert_array_equal(a.odometry, b.odometry)
    for da, db in zip(a.detections, b.detections):
        assert len(da) == len(db)
        for x, y in zip(da, db):
            np.testing.assert_array_equal(x.position, y.position)
            np.testing.assert_array_equal(x.class_loglik, y.class_loglik)
    runs = []
    for _ in range(2):
        m = SemanticEMMapper(EMConfig(window=5))
        m.reset(a.poses[0])
        for u, d in zip(a.odometry, a.detections):
            m.step(u, d)
        runs.append((m.poses, [(lm.id, lm.position.tolist()) for lm in m.landmarks]))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    assert runs[0][1] == runs[1][1]


def test_simulation_ground_truth_and_features():
    sim = SimConfig(steps=15, clutter_rate=1.5, p_detect=1.0)
    seq = simulate_sequence(1, sim)
    assert seq.poses.shape == (16, 3) and seq.odometry.shape == (15, 3)
    for dets, ids in zip(seq.detections, seq.true_ids):
        assert len(dets) == len(ids)
        for d in dets:
            assert d.class_loglik.shape == (sim.n_classes,) and d.feature.shape == (sim.feature_dim,)
    # the feature provider is pluggable
    calls = []

    def provider(class_ids, rng):
        calls.append(len(class_ids))
        return np.zeros((len(class_ids), 3)), np.zeros((len(class_ids), sim.n_classes))

    seq2 = simulate_sequence(1, sim, provider)
    assert sum(calls) == sum(len(d) for d in seq2.detections)
    assert seq2.detections[0][0].feature.shape == (3,)


# ------------------------------------------------------------------------------------ errors
def test_malformed_input_gives_clear_errors():
    with pytest.raises(ValueError, match=r"Detection.position.*finite"):
        Detection([np.nan, 1.0], np.eye(2))
    with pytest.raises(ValueError, match=r"Detection.position must have shape \(2,\)"):
        Detection([1.0, 2.0, 3.0], np.eye(2))
    with pytest.raises(ValueError, match=r"Detection.covariance must have shape \(2, 2\)"):
        Detection([1.0, 2.0], np.eye(3))
    with pytest.raises(ValueError, match="positive definite"):
        Detection([1.0, 2.0], -np.eye(2))
    with pytest.raises(ValueError, match=r"Detection.class_loglik.*finite"):
        Detection([1.0, 2.0], np.eye(2), [0.0, np.inf])
    with pytest.raises(ValueError, match=r"Landmark.position"):
        Landmark(0, [np.inf, 0.0], np.eye(2))
    m = SemanticEMMapper()
    with pytest.raises(ValueError, match="odometry"):
        m.step([0.0, np.nan, 0.0], [])
    with pytest.raises(ValueError, match=r"Detection.feature sizes differ"):
        m.step(np.zeros(3), [Detection([1, 0], np.eye(2), [0, 0], [0, 0, 0]),
                             Detection([2, 0], np.eye(2), [0, 0], [0, 0])])
    m.step(np.zeros(3), [Detection([1, 0], np.eye(2), [0.0, 0.0], [0.0, 0.0, 0.0])])
    with pytest.raises(ValueError, match=r"Detection.feature must have shape \(3,\)"):
        m.step(np.zeros(3), [Detection([1, 0], np.eye(2), [0.0, 0.0], [0.0, 0.0])])
    with pytest.raises(ValueError, match=r"Detection.class_loglik must have shape \(2,\)"):
        m.step(np.zeros(3), [Detection([1, 0], np.eye(2), [0.0, 0.0, 0.0])])
    with pytest.raises(ValueError, match="loglik must not contain NaN"):
        association_weights([[np.nan]], [0.0], [0.0])
    with pytest.raises(ValueError, match="EMConfig.window"):
        EMConfig(window=0)


def test_drift_inflation_grows_with_steps_since_last_seen():
    m = SemanticEMMapper(EMConfig(odometry_sigma=(0.05, 0.05, 0.02)))
    m.step(np.zeros(3), [Detection([2.0, 0.0], 0.01 * np.eye(2), [0.0, 0.0])])
    for _ in range(5):
        m.step(np.zeros(3), [])
    (tid,) = m.landmark_positions()
    frame = m._window[-1]
    _, raw = m._track_arrays([tid])
    _, infl = m._track_arrays([tid], frame)
    n, d2 = 5, 4.0
    extra = n * (0.5 * (0.05**2 + 0.05**2) + d2 * 0.02**2)
    np.testing.assert_allclose(infl[0] - raw[0], extra * np.eye(2), atol=1e-6)


def test_benchmark_encoder_path_fails_clearly_without_encoder():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_association.py"
    spec = importlib.util.spec_from_file_location("bench_association", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    with pytest.raises(SystemExit, match="--data"):
        bench.main(["--features", "encoder"])


# ------------------------------------------------------------------------------------ fast paths
def _random_window(rng, n_poses, n_lm):
    """A noisy window like the mapper's: every landmark has a factor or a prior."""
    poses = np.zeros((n_poses, 3))
    poses[0] = rng.normal(0, 1, 3)
    for t in range(1, n_poses):
        th = poses[t - 1, 2]
        poses[t] = poses[t - 1] + [0.3 * np.cos(th), 0.3 * np.sin(th), rng.normal(0, 0.2)]
    lms = poses[:, :2].mean(0) + rng.uniform(-3, 3, (n_lm, 2))
    fp, fl, fz = [], [], []
    for t in range(n_poses):
        for j in range(n_lm):
            if rng.random() < 0.5 or t == j % n_poses:
                fp.append(t)
                fl.append(j)
                fz.append(world_to_robot(poses[t], lms[j:j + 1])[0] + rng.normal(0, 0.1, 2))
    odo = np.array([se2_between(poses[t - 1], poses[t]) for t in range(1, n_poses)]).reshape(-1, 3)
    odo = odo + rng.normal(0, 0.03, odo.shape)
    nf = len(fp)
    covs = np.array([np.diag(rng.uniform(0.01, 0.05, 2)) for _ in range(nf)]).reshape(nf, 2, 2)
    si = np.sqrt(rng.uniform(0.01, 1.0, nf))[:, None, None] * sqrt_information(covs)
    lpsi = np.array([np.diag(rng.uniform(1, 10, 2)) if rng.random() < 0.5 else np.zeros((2, 2))
                     for _ in range(n_lm)]).reshape(n_lm, 2, 2)
    return WindowProblem(
        poses=poses + rng.normal(0, 0.05, poses.shape),
        pose_prior_mean=poses[0] + rng.normal(0, 0.05, 3), pose_prior_sqrt_info=np.diag([20, 20, 50.]),
        odometry=odo, odometry_sqrt_info=np.diag([20, 20, 50.]),
        landmarks=lms + rng.normal(0, 0.2, lms.shape),
        landmark_prior_mean=lms + rng.normal(0, 0.1, lms.shape), landmark_prior_sqrt_info=lpsi,
        factor_pose=np.array(fp, dtype=np.int64), factor_landmark=np.array(fl, dtype=np.int64),
        factor_z=np.array(fz).reshape(-1, 2), factor_sqrt_info=si)


def test_gauss_newton_solver_matches_scipy_on_random_windows():
    rng = np.random.default_rng(11)
    for _ in range(25):
        pr = _random_window(rng, int(rng.integers(1, 12)), int(rng.integers(0, 10)))
        p_ref, l_ref, ref = solve_window(pr, max_nfev=200, tol=1e-12)
        p_gn, l_gn, res = solve_window_gn(pr, max_iterations=100, tol=1e-12)
        assert res.converged and res.n_variables == 3 * len(pr.poses) + 2 * len(pr.landmarks)
        # the same optimum: GN's cost is never above scipy's, estimates agree to ~1e-7
        assert res.cost <= ref.cost * (1 + 1e-9) + 1e-12
        np.testing.assert_allclose(p_gn, p_ref, atol=3e-6)
        np.testing.assert_allclose(l_gn, l_ref, atol=3e-6)
    # noiseless window: exact recovery as for scipy
    pr, poses, lms = _noiseless_window(np.random.default_rng(6))
    p_est, l_est, res = solve_window_gn(pr)
    np.testing.assert_allclose(p_est, poses, atol=1e-6)
    np.testing.assert_allclose(l_est, lms, atol=1e-6)
    assert res.cost < 1e-10 and res.iterations <= 10


@pytest.mark.parametrize("method", ["auto", "exact", "kbest", "brute"])
def test_grouped_association_equals_per_frame_association(method):
    rng = np.random.default_rng(12)
    for _ in range(80):
        n_frames = int(rng.integers(1, 5))
        ks = rng.integers(1, 6 if method != "brute" else 4, n_frames)
        m = int(rng.integers(0, 8 if method != "brute" else 5))
        n = int(ks.sum())
        ll = rng.normal(0, 2, (n, m))
        ll[rng.random((n, m)) < rng.uniform(0.2, 0.8)] = -np.inf
        lb, lc = rng.normal(-1, 1, n), rng.normal(-1.5, 1, n)
        group = np.repeat(np.arange(n_frames), ks)
        kw = dict(method=method, k_best=5, exact_max_size=8)
        w = association_weights_grouped(ll, lb, lc, group, **kw)
        for g in range(n_frames):
            sel = group == g
            ref = association_weights(ll[sel], lb[sel], lc[sel], **kw).weights
            np.testing.assert_allclose(w[sel], ref, atol=1e-9)
            if method == "exact" and ks[g] <= 4 and m <= 5:
                np.testing.assert_allclose(w[sel], brute_force_weights(ll[sel], lb[sel], lc[sel]),
                                           atol=1e-9)


def test_exact_max_detections_solves_wide_components_exactly():
    """A few detections gated to many landmarks (K_c + M_c > exact_max_size) are exact with
    exact_max_detections (subset DP), k-best without; per frame and batched agree."""
    rng = np.random.default_rng(31)
    for _ in range(10):
        k, m = int(rng.integers(2, 4)), int(rng.integers(11, 15))
        ll, lb, lc = _random_frame(rng, k, m, p_gate=0.0)
        exact = association_weights(ll, lb, lc, method="exact", exact_max_size=99).weights
        kw = dict(method="auto", exact_max_size=12, k_best=3)
        res = association_weights(ll, lb, lc, **kw, exact_max_detections=3)
        assert res.methods["kbest"] == 0
        np.testing.assert_allclose(res.weights, exact, atol=1e-9)
        assert association_weights(ll, lb, lc, **kw).methods["kbest"] == 1  # off: the size rule
        group = np.zeros(k, dtype=np.int64)
        np.testing.assert_allclose(association_weights_grouped(ll, lb, lc, group, **kw,
                                                               exact_max_detections=3),
                                   exact, atol=1e-9)


def test_window_log_likelihoods_equal_per_frame_likelihoods():
    rng = np.random.default_rng(13)
    m, c = 6, 4
    lm = rng.uniform(0, 3, (m, 2))
    a = rng.normal(0, 0.1, (m, 2, 2))
    lcov = a @ np.swapaxes(a, 1, 2) + 0.01 * np.eye(2)
    rows = []
    for f in range(3):
        pose = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-np.pi, np.pi)])
        k = int(rng.integers(1, 4))
        z = world_to_robot(pose, lm[rng.choice(m, k)]) + rng.normal(0, 0.2, (k, 2))
        dcov = np.array([np.diag(rng.uniform(0.01, 0.06, 2)) for _ in range(k)])
        ll = rng.normal(-3, 2, (k, c))
        ll[0] = np.nan if f == 1 else ll[0]  # a detection without semantics
        lb = rng.normal(0, 1, (m, c))
        lb -= np.logaddexp.reduce(lb, axis=1, keepdims=True)
        var = rng.uniform(0, 0.02, m)
        rows.append((pose, z, dcov, ll, lb, var))
    for mode in ("belief", "label"):
        kw = dict(birth_density=0.05, clutter_density=0.02, semantic_mode=mode)
        out = window_log_likelihoods(
            np.concatenate([np.tile(r[0], (len(r[1]), 1)) for r in rows]),
            np.concatenate([r[1] for r in rows]), np.concatenate([r[2] for r in rows]), lm, lcov,
            lm_var=np.concatenate([np.tile(r[5], (len(r[1]), 1)) for r in rows]),
            det_class_loglik=np.concatenate([r[3] for r in rows]),
            lm_class_logbelief=np.concatenate([np.tile(r[4], (len(r[1]), 1, 1)) for r in rows]), **kw)
        ref = [frame_log_likelihoods(r[0], r[1], r[2], lm, lcov + r[5][:, None, None] * np.eye(2),
                                     det_class_loglik=r[3], lm_class_logbelief=r[4], **kw)
               for r in rows]
        for got, want in zip(out, [np.concatenate(x) for x in zip(*ref)]):
            np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)


def _run(cfg, seq):
    m = SemanticEMMapper(cfg)
    m.reset(seq.poses[0])
    out = []
    for u, d in zip(seq.odometry, seq.detections):
        m.step(u, d)
        out.append(m.last_assignment)
    return m, out


def test_fast_paths_match_reference_mapper():
    """Batched E-step ≡ frame loop; GN M-step ≈ scipy M-step; same associations."""
    sim = SimConfig(steps=25, clutter_rate=1.5)
    seq = simulate_sequence(3, sim)
    # the exact fast paths only (the approximations have their own tests below)
    base = EMConfig(window=6, sensor_range=sim.sensor_range, sensor_fov=sim.sensor_fov,
                    skip_empty_frames=False, reassociate_tol=None, solver_step_tol_abs=0.0)
    ref, a_ref = _run(dataclasses.replace(base, solver="scipy", batch_estep=False), seq)
    for kw in (dict(solver="scipy"), dict(batch_estep=False), dict()):
        m, a = _run(dataclasses.replace(base, **kw), seq)
        assert a == a_ref
        np.testing.assert_allclose(m.poses, ref.poses, atol=1e-6 if kw.get("solver") else 1e-5)
        for x, y in zip(sorted(m.landmarks, key=lambda lm: lm.id),
                        sorted(ref.landmarks, key=lambda lm: lm.id)):
            assert x.id == y.id
            np.testing.assert_allclose(x.position, y.position, atol=1e-5)
            np.testing.assert_allclose(x.class_logbelief, y.class_logbelief, atol=1e-5)
            np.testing.assert_allclose(x.feature_mean, y.feature_mean, atol=1e-5)


def test_empty_frames_only_predict():
    m = SemanticEMMapper(EMConfig())
    m.step(np.zeros(3), [Detection([2.0, 0.0], 0.01 * np.eye(2), [0.0, 0.0])])
    pose = m.pose
    u = np.array([0.1, 0.02, 0.05])
    m.step(u, [])
    t = m.timings[-1]
    assert t["solves"] == 0 and t["associated_frames"] == 0
    c, s = np.cos(pose[2]), np.sin(pose[2])
    np.testing.assert_allclose(m.pose, [pose[0] + c * u[0] - s * u[1], pose[1] + s * u[0] + c * u[1],
                                        pose[2] + u[2]], atol=1e-12)
    full = SemanticEMMapper(EMConfig(skip_empty_frames=False))
    full.step(np.zeros(3), [Detection([2.0, 0.0], 0.01 * np.eye(2), [0.0, 0.0])])
    full.step(u, [])
    assert full.timings[-1]["solves"] == full.config.em_iterations


def test_problem_size_and_landmark_snapshots():
    sim = SimConfig(steps=80, loops=0.8, clutter_rate=1.0)
    seq = simulate_sequence(4, sim)
    cfg = EMConfig(window=6, sensor_range=sim.sensor_range, sensor_fov=sim.sensor_fov)
    m = SemanticEMMapper(cfg)
    m.reset(seq.poses[0])
    for u, d in zip(seq.odometry, seq.detections):
        m.step(u, d)
        t = m.timings[-1]
        # variables per solve: at most the window's poses and the landmarks seen in it
        assert t["solve_variables"] <= 3 * cfg.window + 2 * len(m._tracks) + 2 * len(d)
        assert t["solves"] <= cfg.em_iterations
    a, b = m.landmarks, m.landmarks
    assert [x.id for x in a] == [x.id for x in b] and a[0] is not b[0]
    a[0].position[:] = 1e6  # snapshots: mutating one does not touch the map
    assert np.all(b[0].position != 1e6)
    for lm in b:  # the unvalidated fast construction gives what the validated one would
        ref = Landmark(lm.id, lm.position, lm.covariance, lm.class_logbelief, lm.feature_mean,
                       lm.n_obs, lm.last_seen, lm.created)
        np.testing.assert_allclose(ref.class_logbelief, lm.class_logbelief, atol=1e-12)
        np.testing.assert_allclose(ref.covariance, lm.covariance, atol=1e-12)


def test_gn_absolute_step_tolerance_stays_near_the_optimum():
    """solver_step_tol_abs: fewer linearisations, estimates within a fraction of the noise."""
    rng = np.random.default_rng(21)
    for _ in range(15):
        pr = _random_window(rng, int(rng.integers(2, 12)), int(rng.integers(1, 10)))
        p_ref, l_ref, ref = solve_window_gn(pr, max_iterations=100, tol=1e-12)
        p_fast, l_fast, res = solve_window_gn(pr, max_iterations=100, tol=1e-8,
                                              step_tol_abs=1e-3)
        assert res.converged and res.iterations <= ref.iterations
        np.testing.assert_allclose(p_fast, p_ref, atol=2e-4)
        np.testing.assert_allclose(l_fast, l_ref, atol=2e-4)
        assert res.cost <= ref.cost * (1 + 1e-4) + 1e-9


def test_reassociate_tolerance_matches_full_reassociation():
    """reassociate_tol: cached weights of frames that did not move; tol = 0 re-associates every
    frame that moved at all (≡ the reference), the default skips frames yet keeps the result."""
    sim = SimConfig(steps=40, clutter_rate=1.5)
    seq = simulate_sequence(5, sim)
    # the two-iteration schedule (re-association in the second E-step of every step)
    base = EMConfig(window=6, sensor_range=sim.sensor_range, sensor_fov=sim.sensor_fov,
                    reassociate_tol=None, em_iterations=2, incremental_em=False)
    ref, a_ref = _run(base, seq)
    zero, a_zero = _run(dataclasses.replace(base, reassociate_tol=0.0), seq)
    assert a_zero == a_ref
    np.testing.assert_allclose(zero.poses, ref.poses, atol=1e-6)
    fast, a_fast = _run(dataclasses.replace(base, reassociate_tol=EMConfig().reassociate_tol), seq)
    n_ref = sum(t["associated_frames"] for t in ref.timings)
    n_fast = sum(t["associated_frames"] for t in fast.timings)
    assert n_fast < n_ref
    agree = np.mean([x == y for a, b in zip(a_fast, a_ref) for x, y in zip(a, b)])
    assert agree >= 0.97
    assert np.sqrt(np.mean(np.sum((fast.poses[:, :2] - ref.poses[:, :2]) ** 2, 1))) < 0.05
    # a landmark born in the gate of an old frame's detection makes that frame stale
    m = SemanticEMMapper(dataclasses.replace(base, reassociate_tol=10.0))
    m.step(np.zeros(3), [Detection([2.0, 0.0], 0.01 * np.eye(2), [0.0, 0.0])])
    m.step(np.zeros(3), [Detection([2.0, 0.0], 0.01 * np.eye(2), [0.0, 0.0])])
    old = m._window[-1]
    assert not m._stale_frames([old], 10.0)[0]
    tid = max(m._tracks) + 1
    m._tracks[tid] = dataclasses.replace(m._tracks[max(m._tracks)], id=tid, created=m._t + 1)
    assert m._stale_frames([old], 10.0)[0]
    m._tracks[tid].pos = np.array([50.0, 50.0])  # far from every detection: not stale
    assert not m._stale_frames([old], 10.0)[0]


def test_incremental_em_reassociates_the_window_in_one_iteration():
    """incremental_em: one EM iteration per step whose E-step also revisits stale window frames;
    without it a one-iteration step only associates the new frame."""
    sim = SimConfig(steps=30, clutter_rate=1.0)
    seq = simulate_sequence(2, sim)
    base = EMConfig(window=6, sensor_range=sim.sensor_range, sensor_fov=sim.sensor_fov, em_iterations=1)
    inc, _ = _run(base, seq)
    new_only, _ = _run(dataclasses.replace(base, incremental_em=False), seq)
    assert max(t["associated_frames"] for t in new_only.timings) == 1
    assert max(t["associated_frames"] for t in inc.timings) > 1
    assert all(t["solves"] <= 1 for t in inc.timings)


# ------------------------------------------------------------------ numerical / crowd bounds
def test_degenerate_covariances_are_refused_with_their_eigenvalues():
    """1e-200·I is positive definite but its determinant is 0.0 in float64: the mapper divided
    by zero. Covariances must have eigenvalues in [MIN_VARIANCE, MAX_VARIANCE], bounded condition."""
    with pytest.raises(ValueError, match=r"Detection.covariance has eigenvalues 1e-200, 1e-200 m²; each must lie in "
                                         r"\[1e-12, 1e\+12\]"):
        Detection([1.0, 0.0], 1e-200 * np.eye(2))
    with pytest.raises(ValueError, match=r"Detection.covariance has eigenvalues 1e\+200"):
        Detection([1.0, 0.0], 1e200 * np.eye(2))
    with pytest.raises(ValueError, match=r"Landmark.covariance is ill-conditioned: .*condition number 1e\+12"):
        Landmark(0, [1.0, 0.0], np.diag([1e-9, 1e3]))
    with pytest.raises(ValueError, match=r"EMConfig.odometry_sigma must lie in \[1e-9, 1e6\]"):
        EMConfig(odometry_sigma=(1e-200, 1e-200, 1e-200))
    # the extremes that pass run through the mapper without a floating-point warning
    with np.errstate(all="raise"):
        for cov in (1e-12 * np.eye(2), 1e12 * np.eye(2), np.diag([1e-8, 1e2])):
            m = SemanticEMMapper()
            for t in range(4):
                m.step((0.1, 0.0, 0.01), [Detection([2.0 - 0.1 * t, 0.0], cov, [-1.0, -2.0])])
            assert all(np.all(np.isfinite(lm.position)) for lm in m.landmarks)


def _crowd(rng, k, m, sigma2):
    """Detections and landmarks uniformly in a 0.3 m square (one dense gated component)."""
    pts, lms = rng.uniform(-0.15, 0.15, (k, 2)), rng.uniform(-0.15, 0.15, (m, 2))
    d2 = ((pts[:, None] - lms[None]) ** 2).sum(-1) / sigma2
    ll = -0.5 * d2 - np.log(2 * np.pi * sigma2)
    ll[d2 > 13.82] = -np.inf
    return ll, np.full(k, np.log(0.05)), np.full(k, np.log(0.02))


def test_belief_propagation_is_close_to_exact_in_dense_clusters():
    """BP (used above kbest_max_detections) against the exact permanent on crowded 8×8 frames,
    where the 50 best joint assignments hold a small share of the mass and k-best is far off."""
    rng = np.random.default_rng(5)
    for _ in range(10):
        ll, lb, lc = _crowd(rng, 8, 8, 0.01)
        ref = association_weights(ll, lb, lc, exact_max_size=2, exact_max_detections=8)  # subset DP
        assert ref.methods["exact"] == 1  # (Ryser's alternating sum cancels on such dense frames)
        exact = ref.weights
        bp = association_weights(ll, lb, lc, method="kbest", kbest_max_detections=4)
        kb = association_weights(ll, lb, lc, method="kbest", kbest_max_detections=None)
        assert bp.methods["bp"] == 1 and kb.methods["kbest"] == 1
        err_bp, err_kb = np.abs(bp.weights - exact).max(), np.abs(kb.weights - exact).max()
        assert err_bp < 0.1 and err_bp < err_kb, (err_bp, err_kb)
        np.testing.assert_allclose(bp.weights.sum(1), 1.0, atol=1e-12)
        assert bp.weights[:, :-2].sum(0).max() <= 1.0 + 1e-6  # a landmark takes ≤ one detection


def test_large_components_use_belief_propagation_per_frame_and_batched():
    rng = np.random.default_rng(6)
    ll, lb, lc = _crowd(rng, 60, 12, 0.01)
    res = association_weights(ll, lb, lc)  # "auto": one component of 60 detections
    assert res.sizes == [(60, 12)] and res.methods["bp"] == 1 and res.methods["kbest"] == 0
    group = np.zeros(60, dtype=np.int64)
    for kernels in ("numpy", "auto"):
        np.testing.assert_allclose(association_weights_grouped(ll, lb, lc, group, kernels=kernels),
                                   res.weights, atol=1e-12)
    with pytest.raises(ValueError, match="kbest_max_detections must be >= 1"):
        association_weights(ll, lb, lc, kbest_max_detections=0)
    with pytest.raises(ValueError, match="EMConfig.kbest_max_detections"):
        EMConfig(kbest_max_detections=0)


def test_crowded_frames_never_reach_murty_with_more_than_the_cap(monkeypatch):
    """200 detections within 0.3 m a frame took 2-22 s a step (Murty's k-best over one component
    of 200 detections, and an O(N³) closure over the window's rows). The work is now bounded by
    construction: no k-best problem above ``kbest_max_detections`` rows (timing-free check)."""
    from vfe.slam import association

    sizes = []
    real = association._kbest_component

    def spy(loglik, log_dummy, k_best):
        sizes.append(loglik.shape[0])
        return real(loglik, log_dummy, k_best)

    monkeypatch.setattr(association, "_kbest_component", spy)
    rng = np.random.default_rng(7)
    cfg = EMConfig()
    m = SemanticEMMapper(cfg)
    for _ in range(3):
        pts = np.array([2.0, 0.0]) + rng.uniform(-0.15, 0.15, (200, 2))
        m.step((0.0, 0.0, 0.0), [Detection(p, 0.01 * np.eye(2), rng.normal(size=5) - 5.0) for p in pts])
    assert max(sizes, default=0) <= cfg.kbest_max_detections
    assert m.landmarks and all(np.all(np.isfinite(lm.position)) for lm in m.landmarks)
    assert all(np.all(np.isfinite(f.w)) and np.allclose(f.w.sum(1), 1.0) for f in m._window if len(f.z))


def test_grouped_component_labels_equal_the_transitive_closure():
    from vfe.slam.association import _grouped_component_labels

    rng = np.random.default_rng(8)
    for _ in range(100):
        n, m = int(rng.integers(1, 40)), int(rng.integers(1, 8))
        adj = rng.random((n, m)) < rng.uniform(0.05, 0.5)
        group = np.sort(rng.integers(0, 4, n))
        a = adj.astype(float)
        reach = ((a @ a.T) > 0) & (group[:, None] == group[None])
        reach[np.diag_indices(n)] = True
        while not np.array_equal(nxt := (reach.astype(float) @ reach) > 0, reach):
            reach = nxt
        np.testing.assert_array_equal(_grouped_component_labels(adj, group), np.argmax(reach, axis=1))


def test_exact_method_stays_exact_where_ryser_cancels():
    """Ryser's alternating sum loses every digit on a dense 8×8 frame; "exact" used to fall back
    to k-best silently there. It now falls back to the subset DP (exact, positive terms only)."""
    rng = np.random.default_rng(5)
    for _ in range(10):
        ll, lb, lc = _crowd(rng, 8, 8, 0.01)
        dp = association_weights(ll, lb, lc, exact_max_size=2, exact_max_detections=8).weights
        res = association_weights(ll, lb, lc, method="exact", exact_max_size=99)
        assert res.methods == {"exact": 1, "kbest": 0, "bp": 0, "trivial": 0}
        np.testing.assert_allclose(res.weights, dp, atol=1e-6)  # where Ryser passes its checks: ~1e-8


def test_em_config_groups_cover_every_field_once():
    from vfe.slam.config import GROUPS, field_names

    grouped = [n for names in GROUPS.values() for n in names]
    assert sorted(grouped) == sorted(field_names())
    assert len(grouped) == len(set(grouped))


def test_em_config_from_dict_takes_flat_and_grouped_keys():
    flat = {"gate_chi2": 9.21, "window": 7, "odometry_sigma": (0.01, 0.01, 0.005), "kernels": "numpy",
            "merge_chi2": None, "birth_rule": "birth"}
    cfg = EMConfig.from_dict(flat)
    assert cfg == EMConfig(**flat)
    assert EMConfig.from_dict({"association": {"gate_chi2": 9.21}, "em": {"window": 7},
                               "noise": {"odometry_sigma": (0.01, 0.01, 0.005)}, "kernels": "numpy",
                               "lifecycle": {"merge_chi2": None, "birth_rule": "birth"}}) == cfg
    assert EMConfig.from_dict(cfg.to_dict()) == cfg
    assert EMConfig.from_dict(cfg.grouped()) == cfg
    assert cfg.grouped()["association"]["gate_chi2"] == 9.21
    with pytest.raises(ValueError, match=r"EMConfig.window must be >= 1, got 0"):
        EMConfig.from_dict({"em": {"window": 0}})  # values are still validated


def test_em_config_from_dict_refuses_unknown_keys_naming_the_valid_ones():
    with pytest.raises(ValueError, match=r"unknown key 'gate_chi'; valid keys: .*gate_chi2"):
        EMConfig.from_dict({"gate_chi": 9.0})
    with pytest.raises(ValueError, match=r"unknown key association\.window; valid keys in association: "
                                         r"gate_chi2, .*kbest_max_detections"):
        EMConfig.from_dict({"association": {"window": 5}})
    with pytest.raises(ValueError, match=r"key 'window' given twice \(flat and in its group em\)"):
        EMConfig.from_dict({"window": 5, "em": {"window": 6}})
    with pytest.raises(ValueError, match=r"expects a mapping, got list"):
        EMConfig.from_dict([("window", 5)])


def test_names_of_the_unsplit_mapper_module_still_import():
    """vfe.slam.mapper was split into stage modules; what it defined stays importable from it."""
    from vfe.slam import config, covariance, mapper, state

    assert mapper.EMConfig is config.EMConfig
    assert mapper._Track is state.Track and mapper._Frame is state.Frame
    assert mapper._rotate_cov is covariance.rotate_cov and mapper._inv2 is covariance.inv2
    assert mapper._sqrt_info2 is covariance.sqrt_info2
    assert mapper._prior_sqrt_info is covariance.prior_sqrt_info
    with pytest.raises(ValueError, match="pose0 must have shape"):
        mapper._validate_pose("pose0", [0.0, 1.0])
