"""The compiled (Numba) kernels of vfe.slam against their NumPy reference code."""

import dataclasses

import numpy as np
import pytest
from test_slam import _random_window

from vfe.slam import EMConfig, SemanticEMMapper, SimConfig, _kernels, simulate_sequence
from vfe.slam.association import association_weights_grouped, window_log_likelihoods
from vfe.slam.mapper import MapperBase, _rotate_cov
from vfe.slam.optimise import solve_window_gn

pytestmark = pytest.mark.skipif(not _kernels.HAVE_NUMBA, reason="numba not importable")


@pytest.mark.parametrize("method", ["auto", "exact", "kbest"])
def test_compiled_grouped_weights_equal_numpy(method):
    rng = np.random.default_rng(21)
    fallbacks = 0
    for _ in range(120):
        n_frames = int(rng.integers(1, 5))
        ks = rng.integers(1, 9, n_frames)  # up to 8 detections a frame: some components > dp max
        m = int(rng.integers(0, 9))
        n = int(ks.sum())
        ll = rng.normal(0, 2, (n, m))
        ll[rng.random((n, m)) < rng.uniform(0.1, 0.8)] = -np.inf
        lb, lc = rng.normal(-1, 1, n), rng.normal(-1.5, 1, n)
        group = np.repeat(np.arange(n_frames), ks)
        emd = int(rng.choice([0, 3]))
        kw = dict(method=method, k_best=5, exact_max_size=8, dp_max_detections=4,
                  exact_max_detections=emd)
        ref = association_weights_grouped(ll, lb, lc, group, **kw, kernels="numpy")
        got = association_weights_grouped(ll, lb, lc, group, **kw, kernels="numba")
        np.testing.assert_allclose(got, ref, atol=1e-10)
        _, todo = _kernels.grouped_weights(ll, lb, lc, group, {"auto": 0, "exact": 1, "kbest": 2}[method],
                                           8, 5, 4, emd)
        fallbacks += int(todo.any())
    assert fallbacks > 0  # the NumPy fallback of k-best / large components was exercised


def test_compiled_grouped_weights_need_sorted_groups():
    """Unsorted frame ids are not split into runs by the kernel: they take the NumPy path."""
    rng = np.random.default_rng(3)
    ll = rng.normal(0, 1, (6, 3))
    lb, lc = np.zeros(6), np.zeros(6)
    group = np.array([1, 0, 1, 0, 2, 2])
    np.testing.assert_allclose(association_weights_grouped(ll, lb, lc, group, kernels="numba"),
                               association_weights_grouped(ll, lb, lc, group), atol=1e-12)


def test_compiled_gauss_newton_equals_numpy():
    rng = np.random.default_rng(22)
    for _ in range(30):
        pr = _random_window(rng, int(rng.integers(1, 12)), int(rng.integers(0, 10)))
        for kw in (dict(max_iterations=100, tol=1e-12), dict(max_iterations=3, step_tol_abs=1e-3)):
            p0, l0, r0 = solve_window_gn(pr, **kw, kernels="numpy")
            p1, l1, r1 = solve_window_gn(pr, **kw, kernels="numba")
            assert (r1.iterations, r1.converged, r1.n_variables, r1.n_residuals) == (
                r0.iterations, r0.converged, r0.n_variables, r0.n_residuals)
            np.testing.assert_allclose(p1, p0, atol=1e-9)
            np.testing.assert_allclose(l1, l0, atol=1e-9)
            assert abs(r1.cost - r0.cost) <= 1e-9 * (1 + r0.cost)


def test_compiled_window_likelihoods_equal_numpy():
    rng = np.random.default_rng(23)
    for _ in range(40):
        n, m, c = int(rng.integers(0, 12)), int(rng.integers(0, 9)), 4
        poses = rng.normal(0, 1, (n, 3))
        z = rng.normal(0, 1, (n, 2))
        a = rng.normal(0, 0.2, (n, 2, 2))
        dcov = a @ a.transpose(0, 2, 1) + 0.05 * np.eye(2)
        lm = rng.normal(0, 1.5, (m, 2))
        b = rng.normal(0, 0.2, (m, 2, 2))
        lcov = b @ b.transpose(0, 2, 1) + 0.01 * np.eye(2)
        ll = rng.normal(-5, 2, (n, c))
        ll[rng.random(n) < 0.3] = np.nan
        bel = rng.normal(0, 1, (n, m, c))
        bel -= np.logaddexp.reduce(bel, axis=2, keepdims=True)
        for mode in ("belief", "label"):
            for belief, lv in ((None, None), (bel, rng.uniform(0, 0.1, (n, m)))):
                kw = dict(lm_var=lv, det_class_loglik=ll, lm_class_logbelief=belief,
                          birth_density=0.1, clutter_density=0.05, semantic_mode=mode)
                ref = window_log_likelihoods(poses, z, dcov, lm, lcov, **kw, kernels="numpy")
                got = window_log_likelihoods(poses, z, dcov, lm, lcov, **kw, kernels="numba")
                for x, y in zip(got, ref):
                    np.testing.assert_allclose(x, y, atol=1e-10)


def test_compiled_geometry_helpers():
    rng = np.random.default_rng(24)
    poses, pts = rng.normal(0, 1, (7, 3)), rng.normal(0, 2, (7, 2))
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    d = pts - poses[:, :2]
    np.testing.assert_allclose(MapperBase._to_robot(poses, pts),
                               np.stack([c * d[:, 0] + s * d[:, 1], c * d[:, 1] - s * d[:, 0]], 1))
    a = rng.normal(0, 1, (7, 2, 2))
    r = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    np.testing.assert_allclose(_rotate_cov(poses[:, 2], a), r @ a @ np.swapaxes(r, 1, 2), atol=1e-12)
    np.testing.assert_allclose(_rotate_cov(0.3, a[:2]), _rotate_cov(np.full(2, 0.3), a[:2]))


def test_mapper_with_compiled_kernels_equals_numpy_kernels():
    sim = SimConfig(steps=40, clutter_rate=2.0)
    seq = simulate_sequence(5, sim)
    base = EMConfig(sensor_range=sim.sensor_range, sensor_fov=sim.sensor_fov)
    runs = {}
    for kernels in ("numpy", "numba"):
        m = SemanticEMMapper(dataclasses.replace(base, kernels=kernels))
        m.reset(seq.poses[0])
        assign = []
        for u, d in zip(seq.odometry, seq.detections):
            m.step(u, d)
            assign.append(m.last_assignment)
        runs[kernels] = (m, assign)
    (a, aa), (b, ab) = runs["numpy"], runs["numba"]
    assert aa == ab
    np.testing.assert_allclose(b.poses, a.poses, atol=1e-9)
    for x, y in zip(sorted(b.landmarks, key=lambda lm: lm.id), sorted(a.landmarks, key=lambda lm: lm.id)):
        assert x.id == y.id
        np.testing.assert_allclose(x.position, y.position, atol=1e-9)
        np.testing.assert_allclose(x.class_logbelief, y.class_logbelief, atol=1e-9)


def test_kernels_option_errors(monkeypatch):
    with pytest.raises(ValueError, match="EMConfig.kernels"):
        EMConfig(kernels="cuda")
    monkeypatch.setattr(_kernels, "HAVE_NUMBA", False)
    with pytest.raises(RuntimeError, match="numba is not importable"):
        _kernels.resolve("numba")
    assert _kernels.resolve("auto") is False and _kernels.resolve("numpy") is False


def test_disable_numba_env_runs_the_numpy_code(tmp_path):
    """VFE_DISABLE_NUMBA=1: no compiled code at all (helpers included); same map as with it."""
    import json
    import os
    import subprocess
    import sys

    script = (
        "import json, numpy as np\n"
        "from vfe.slam import EMConfig, SemanticEMMapper, SimConfig, simulate_sequence, _kernels\n"
        "sim = SimConfig(steps=25, clutter_rate=1.0)\n"
        "seq = simulate_sequence(2, sim)\n"
        "m = SemanticEMMapper(EMConfig(sensor_range=sim.sensor_range, sensor_fov=sim.sensor_fov))\n"
        "m.reset(seq.poses[0])\n"
        "for u, d in zip(seq.odometry, seq.detections):\n"
        "    m.step(u, d)\n"
        "print(json.dumps({'numba': _kernels.HAVE_NUMBA, 'poses': m.poses.tolist()}))\n")
    env = dict(os.environ, VFE_DISABLE_NUMBA="1")
    out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True,
                         check=True, timeout=120)
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["numba"] is False
    sim = SimConfig(steps=25, clutter_rate=1.0)
    seq = simulate_sequence(2, sim)
    m = SemanticEMMapper(EMConfig(sensor_range=sim.sensor_range, sensor_fov=sim.sensor_fov))
    m.reset(seq.poses[0])
    for u, d in zip(seq.odometry, seq.detections):
        m.step(u, d)
    np.testing.assert_allclose(np.array(got["poses"]), m.poses, atol=1e-9)
