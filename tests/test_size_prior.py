"""vfe.size_prior (the class-conditional size likelihood), vfe.voxel.visible_size, and the env option."""

import json
import math

import gymnasium as gym
import numpy as np
import pytest

import vfe_env
from vfe.catalogue import MODELNET10_CLASSES
from vfe.size_prior import BUNDLED, SizeLikelihood, load_size_likelihood
from vfe.voxel import visible_size
from vfe_env.perception import Perception


def _synthetic(n=200, seed=0):
    """Three classes of distinct (height, span): small, tall, long."""
    rng = np.random.default_rng(seed)
    centres = np.array([[0.5, 0.5], [1.2, 0.9], [0.6, 2.0]])
    y = rng.integers(0, 3, n)
    sizes = centres[y] * np.exp(rng.normal(0, 0.08, (n, 2)))
    return sizes, y


def test_fit_recovers_the_class_sizes_and_classifies_held_out_views():
    s, y = _synthetic()
    m = SizeLikelihood.fit(s, y, ("small", "tall", "long"))
    assert np.allclose(np.exp(m.mean), [[0.5, 0.5], [1.2, 0.9], [0.6, 2.0]], rtol=0.05)
    assert m.counts.tolist() == np.bincount(y, minlength=3).tolist()
    s2, y2 = _synthetic(seed=1)
    ll = m.log_likelihood(s2)
    assert ll.shape == (200, 3) and np.all(np.isfinite(ll))
    assert (ll.argmax(1) == y2).mean() > 0.97


def test_log_likelihood_is_the_gaussian_mixture_with_the_outlier_floor():
    from scipy.stats import multivariate_normal

    mean = np.array([[-0.5, 0.2], [0.1, 0.7]])
    cov = np.array([[[0.04, 0.03], [0.03, 0.09]], [[0.02, -0.01], [-0.01, 0.05]]])
    m = SizeLikelihood(classes=("a", "b"), mean=mean, cov=cov, outlier=0.1)
    sizes = np.exp(np.random.default_rng(0).normal(0, 0.5, (50, 2)))
    area = (math.log(4.0) - math.log(0.02)) ** 2
    for k in range(2):
        g = multivariate_normal(mean[k], cov[k]).pdf(np.log(np.clip(sizes, 0.02, 4.0)))
        assert np.allclose(m.log_likelihood(sizes)[:, k], np.log(0.9 * g + 0.1 / area))
    with pytest.raises(ValueError, match="symmetric"):
        SizeLikelihood(classes=("a",), mean=[[0.0, 0.0]], cov=[[[1.0, 0.5], [0.1, 1.0]]])
    with pytest.raises(ValueError, match="> 0"):
        m.log_likelihood(np.array([[0.0, 1.0]]))


def test_the_outlier_floor_bounds_what_one_odd_view_costs():
    s, y = _synthetic()
    m = SizeLikelihood.fit(s, y, ("small", "tall", "long"), outlier=0.05)
    far = m.log_likelihood(np.array([[3.9, 0.02]]))[0]  # no class is like this
    area = (math.log(4.0) - math.log(0.02)) ** 2
    assert np.allclose(far, math.log(0.05 / area), atol=1e-6)
    # a typical "small" view: the Gaussian term dominates, far above the floor
    assert m.log_likelihood(np.array([[0.5, 0.5]]))[0, 0] > far[0] + 5


def test_save_load_roundtrip_and_bad_files(tmp_path):
    s, y = _synthetic()
    m = SizeLikelihood.fit(s, y, ("small", "tall", "long"), meta={"note": "test"})
    path = tmp_path / "sub" / "m.json"
    m.save(path)
    assert not list(path.parent.glob("*.tmp"))
    m2 = load_size_likelihood(str(path))
    assert m2.classes == m.classes and m2.meta == {"note": "test"}
    assert np.allclose(m2.log_likelihood(s), m.log_likelihood(s))
    with pytest.raises(FileNotFoundError, match="no such file"):
        load_size_likelihood(str(tmp_path / "missing.json"))
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_size_likelihood(str(bad))
    bad.write_text(json.dumps({"format": "other"}))
    with pytest.raises(ValueError, match="format"):
        load_size_likelihood(str(bad))


def test_bad_arguments_are_named():
    s, y = _synthetic()
    with pytest.raises(ValueError, match=r"sizes must be \(N, 2\)"):
        SizeLikelihood.fit(s[:, :1], y, ("a", "b", "c"))
    with pytest.raises(ValueError, match="fewer than 5 views of d"):
        SizeLikelihood.fit(s, y, ("a", "b", "c", "d"))
    with pytest.raises(ValueError, match="labels must lie"):
        SizeLikelihood.fit(s, y + 1, ("a", "b", "c"))
    with pytest.raises(ValueError, match="finite"):
        SizeLikelihood.fit(np.full((10, 2), np.nan), np.zeros(10, int), ("a",))
    with pytest.raises(ValueError, match="positive definite"):
        SizeLikelihood(classes=("a",), mean=[[0.0, 0.0]], cov=[[[1.0, 2.0], [2.0, 1.0]]])
    with pytest.raises(ValueError, match="outlier"):
        SizeLikelihood(classes=("a",), mean=[[0.0, 0.0]], cov=[np.eye(2)], outlier=0.0)


def test_visible_size_of_a_box():
    rng = np.random.default_rng(0)
    # a 0.8 m high box with a 1.2 x 0.5 m footprint, rotated 30° about z
    corners = np.array([[x, y, z] for x in (-0.6, 0.6) for y in (-0.25, 0.25) for z in (0.0, 0.8)])
    pts = np.concatenate([corners, rng.uniform([-0.6, -0.25, 0.0], [0.6, 0.25, 0.8], (500, 3))])
    c, s = math.cos(0.5236), math.sin(0.5236)
    pts[:, :2] = pts[:, :2] @ np.array([[c, -s], [s, c]]).T
    h, w = visible_size(pts)
    assert h == pytest.approx(0.8)
    diag = math.hypot(1.2, 0.5)  # the footprint's diagonal, measured over directions 15° apart
    assert diag * math.cos(math.radians(7.5)) - 1e-9 <= w <= diag + 1e-9
    with pytest.raises(ValueError, match="non-empty"):
        visible_size(np.zeros((0, 3)))


def test_perception_adds_the_size_term_to_the_encoder_evidence(tiny_checkpoint):
    from vfe.api import load_encoder
    from vfe.camera import Camera

    enc = load_encoder(tiny_checkpoint)
    rng = np.random.default_rng(0)
    sizes = np.exp(rng.normal(0, 0.3, (100, 2)))
    model = SizeLikelihood.fit(sizes, np.arange(100) % 10, MODELNET10_CLASSES)
    cam = Camera(64, 48)
    depth = np.full((48, 64), 2.0, np.float32)
    seg = -np.ones((48, 64), np.int32)
    seg[15:35, 20:40] = 7
    pose = np.eye(4)
    pose[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # looking along world +x
    pose[2, 3] = 0.9
    plain = Perception(enc, cam, min_pixels=30)
    sized = Perception(enc, cam, min_pixels=30, size_likelihood=model)
    d0, _ = plain.detect(depth, seg, pose, [7], {7: 0})
    d1, _ = sized.detect(depth, seg, pose, [7], {7: 0})
    view = sized.last_views[0]
    assert view.size[0] > 0.5 and view.size[1] > 0.2  # a wall-like patch 2 m ahead, around camera height
    expect = d0[0].class_loglik + model.log_likelihood(np.array([view.size]))[0]
    assert np.allclose(d1[0].class_loglik, expect)
    with pytest.raises(ValueError, match="knows classes"):
        Perception(enc, cam, size_likelihood=SizeLikelihood.fit(sizes[:10], np.arange(10) % 2, ("a", "b")))


def test_env_option_loads_the_bundled_model_and_refuses_bad_values(tiny_checkpoint):
    assert set(BUNDLED) == {"procedural"}
    env = gym.make(vfe_env.ENV_ID, checkpoint=str(tiny_checkpoint), size_likelihood="procedural", max_steps=3)
    env.reset(seed=0)
    env.step(1)
    assert env.unwrapped.perception.size_likelihood is not None
    env.close()
    env = gym.make(vfe_env.ENV_ID, features="geometry", size_likelihood="procedural", max_steps=3)
    assert env.unwrapped.perception.size_likelihood is None  # no class evidence to add to
    env.close()
    with pytest.raises(ValueError, match="give the class away"):
        gym.make(vfe_env.ENV_ID, features="geometry", size_likelihood="procedural", modelnet_root="/nowhere")
    with pytest.raises(ValueError, match="size_likelihood must be None"):
        gym.make(vfe_env.ENV_ID, features="geometry", size_likelihood=3)
    with pytest.raises(ValueError, match="nope.json"):  # at construction, before any worker would load it
        gym.make(vfe_env.ENV_ID, features="geometry", size_likelihood="nope.json")


def test_belief_calibration_temperature_scaling_by_hand():
    """scripts/belief_calibration.py: τ scales the log-belief before renormalising; precision / recall of
    b(target) > threshold counted by hand on three landmark snapshots."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "belief_calibration.py"
    spec = importlib.util.spec_from_file_location("belief_calibration", path)
    bc = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bc)
    # two classes; snapshot 0: confident and right, 1: confident and wrong, 2: unsure and right
    lb = np.log(np.array([[0.99, 0.01], [0.99, 0.01], [0.4, 0.6]]))
    cls, tgt = np.array([0, 1, 1]), np.array([0, 0, 1])
    rows = bc.calibration(lb, cls, tgt, [1.0, 0.5], threshold=0.5)
    r1, r05 = rows
    assert r1["passed"] == 3 and r1["precision"] == pytest.approx(2 / 3) and r1["recall"] == 1.0
    assert r1["nll"] == pytest.approx(-(math.log(0.99) + math.log(0.01) + math.log(0.6)) / 3)
    assert r1["accuracy"] == pytest.approx(2 / 3)
    p = np.sqrt([0.99, 0.01]) / np.sqrt([0.99, 0.01]).sum()  # τ = 0.5: b^τ renormalised
    assert r05["nll"] > 0 and r05["nll"] < r1["nll"]  # the wrong confident snapshot costs less
    assert r05["nll"] == pytest.approx(-(math.log(p[0]) + math.log(p[1]) + math.log(
        np.sqrt(0.6) / (np.sqrt(0.4) + np.sqrt(0.6)))) / 3)
