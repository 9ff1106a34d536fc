"""The encoder API on the bundled checkpoints (shipped in vfe/checkpoints/)."""

import numpy as np
import pytest
import torch

import vfe
from vfe.api import bundled_checkpoints, load_encoder, resolve_checkpoint
from vfe.checkpoint import CheckpointError


@pytest.fixture(scope="module")
def enc():
    return load_encoder()


@pytest.fixture(scope="module")
def procedural_views():
    """Clean single views of 10 held-out procedural models (one per class), 12 views each."""
    from vfe.data import BuildConfig, build_dataset
    from vfe.meshes.procedural import items

    test = [it for it in items() if it.split == "test"]
    chosen = [next(it for it in test if it.class_name == c) for c in sorted({i.class_name for i in test})]
    ds = build_dataset(chosen, BuildConfig(views=12, surface_samples=30_000), workers=0, progress=False)
    idx = np.flatnonzero(~ds.noisy)
    return ds, idx


def test_bundled_checkpoints_exist():
    names = bundled_checkpoints()
    assert "procedural" in names and "modelnet10" in names
    for path in names.values():
        assert path.stat().st_size < 10_000_000  # a few MB: weights only


def test_default_encoder_classifies_held_out_views(enc, procedural_views):
    ds, idx = procedural_views
    assert enc.classes == ds.classes and enc.grid == 32 and enc.views == 12
    grids = ds.single_views(idx, translation=np.full(len(idx), 12))
    labels = ds.label_class[idx]
    ll = enc.class_log_likelihood(grids)
    assert ll.shape == (len(idx), 10) and np.all(ll <= 0)
    acc = (enc.classify(grids) == labels).mean()
    assert acc > 0.6, f"bundled encoder classifies only {acc:.2f} of held-out procedural views"
    # the same through the other entry points
    code = enc.encode(grids)
    assert code.mu["class"].shape == (len(idx), enc.cfg.latent_sizes["class"]) and code.mu_C.shape[1] == 32
    assert np.allclose(enc.class_log_likelihood(code.mu_class), ll, atol=1e-4)
    assert np.allclose(enc.class_log_likelihood(torch.from_numpy(grids)), ll, atol=1e-4)
    assert np.allclose(enc.class_log_likelihood(grids.astype(np.float32)), ll, atol=1e-4)
    rec = enc.reconstruct(grids[:4])
    assert rec.shape == (4, 32, 32, 32) and rec.dtype == np.float32 and 0 <= rec.min() and rec.max() <= 1
    vp = enc.viewpoint(grids)
    assert vp.shape == (len(idx),) and vp.min() >= 0 and vp.max() < 12


def test_encode_depth_matches_grid_path(enc):
    import trimesh

    from vfe.camera import Camera, look_at
    from vfe.render import DepthRenderer
    from vfe.voxel import single_view

    box = trimesh.creation.box((0.8, 0.5, 0.7))
    box.apply_translation([0, 0, 0.35])
    cam = Camera(64, 64)
    pose = look_at([2.0, 0.5, 1.0], [0.0, 0.0, 0.35])
    with DepthRenderer() as r:
        body = r.add(box)
        depth, seg = r.render(cam, pose)
    out = enc.encode_depth(depth, seg == body, cam, pose)
    sv = single_view(depth, seg == body, cam, pose)
    assert np.array_equal(out["single_view"].grid, sv.grid)
    assert np.allclose(out["class_log_likelihood"], enc.class_log_likelihood(sv.grid[None])[0], atol=1e-5)
    assert out["class_name"] in enc.classes


def test_bad_inputs_and_files(enc, tmp_path):
    with pytest.raises(ValueError, match=r"\(N, 32, 32, 32\)"):
        enc.encode(np.zeros((2, 16, 16, 16), bool))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        enc.encode(np.full((1, 32, 32, 32), 3.0, np.float32))
    with pytest.raises(ValueError, match="shape \\(N, 16\\)"):
        enc.class_log_likelihood(np.zeros((3, 7)))
    with pytest.raises(FileNotFoundError, match="bundled checkpoints"):
        load_encoder(tmp_path / "missing.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x00not a checkpoint")
    with pytest.raises(CheckpointError, match="junk.pt"):
        load_encoder(junk)
    # weights of one config under another config's name
    state = torch.load(bundled_checkpoints()["procedural"], weights_only=True)
    state["model_config"] = dict(state["model_config"], z_class=8)
    bad = tmp_path / "mismatch.pt"
    torch.save(state, bad)
    with pytest.raises(CheckpointError, match="do not fit"):
        load_encoder(bad)


@pytest.fixture(scope="module")
def box_grids():
    g = np.zeros((2, 32, 32, 32), bool)
    g[:, 10:20, 10:20, 5:25] = True
    g[1, 4:8, 20:30, 2:6] = True  # not symmetric, so a flip changes the grid
    return g


def test_integer_grids_get_the_range_check(enc, box_grids):
    """``uint8 * 255`` used to skip the [0, 1] check and give a wrong class."""
    with pytest.raises(ValueError, match=r"grids of integer dtype uint8 must hold occupancy values in \{0, 1\}, "
                                         r"found values in \[0, 255\]"):
        enc.classify(box_grids.astype(np.uint8) * 255)
    with pytest.raises(ValueError, match=r"int64 .*found values in \[-1, 0\]"):
        enc.encode(-box_grids.astype(np.int64))
    with pytest.raises(ValueError, match=r"grids must hold occupancy values in \[0, 1\], found values in \[0, 2\]"):
        enc.classify(box_grids.astype(np.float32) * 2)
    with pytest.raises(ValueError, match="found NaN or inf"):
        enc.classify(np.where(box_grids, np.nan, 0.0))
    with pytest.raises(ValueError, match="dtype <U1"):
        enc.classify(box_grids.astype("U1"))
    ll = enc.class_log_likelihood(box_grids)
    for ok in (box_grids.astype(np.uint8), torch.from_numpy(box_grids).to(torch.int32), box_grids.astype(np.float64)):
        assert np.allclose(enc.class_log_likelihood(ok), ll, atol=1e-4)


def test_flipped_grids_and_empty_batches(enc, box_grids):
    flipped = np.flip(box_grids, axis=2)  # negative strides: torch.from_numpy refuses those
    assert flipped.strides[2] < 0
    assert np.allclose(enc.class_log_likelihood(flipped), enc.class_log_likelihood(flipped.copy()), atol=1e-5)
    assert enc.reconstruct(flipped[::-1]).shape == (2, 32, 32, 32)
    zc = enc.cfg.latent_sizes["class"]
    for empty in (np.zeros((0, 32, 32, 32), np.float32), np.zeros((0, 32, 32, 32), bool),
                  torch.zeros(0, 1, 32, 32, 32)):
        assert enc.classify(empty).shape == (0,)
        assert enc.class_log_likelihood(empty).shape == (0, len(enc.classes))
        assert enc.encode(empty).mu_C.shape == (0, zc + enc.cfg.latent_sizes["instance"])
        assert enc.reconstruct(empty).shape == (0, 32, 32, 32)
        assert enc.viewpoint(empty).shape == (0,) and enc.viewpoint_yaw(empty).shape == (0,)
    assert enc.class_names([]) == []


def test_class_names_refuses_labels_out_of_range(enc):
    n = len(enc.classes)
    assert enc.class_names([0, n - 1]) == [enc.classes[0], enc.classes[-1]]
    assert enc.class_names(np.int64(1)) == [enc.classes[1]]
    with pytest.raises(ValueError, match=rf"labels must be class indices in \[0, {n}\) .*got -1"):
        enc.class_names([-1])  # used to wrap round to the last class
    with pytest.raises(ValueError, match=rf"got {n}"):
        enc.class_names(np.array([0, n]))
    with pytest.raises(ValueError, match="integer class indices"):
        enc.class_names([1.5])


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_encode_depth_refuses_non_finite_pose(enc, bad):
    """NaN / inf in ``world_from_camera`` used to warn and return a class."""
    from vfe.camera import Camera, look_at

    cam = Camera(64, 64)
    pose = look_at([2.0, 0.5, 1.0], [0.0, 0.0, 0.35])
    pose[1, 3] = bad
    depth = np.full((64, 64), 2.0, np.float32)
    with pytest.raises(ValueError, match="world_from_camera holds NaN or inf"):
        enc.encode_depth(depth, np.ones((64, 64), bool), cam, pose)
    with pytest.raises(ValueError, match=r"world_from_camera must be a \(4, 4\) numeric pose matrix, "
                                         r"got shape \(3, 4\)"):
        enc.encode_depth(depth, np.ones((64, 64), bool), cam, pose[:3])


def test_lazy_top_level_entry_point():
    assert vfe.load_encoder is load_encoder


def test_recon_threshold_comes_from_the_checkpoint_and_complete_applies_it(enc, box_grids, tmp_path):
    from vfe.checkpoint import load_checkpoint, save_checkpoint

    assert enc.recon_threshold == 0.5 and enc.recon_threshold_source == "default"
    probs = enc.reconstruct(box_grids)
    assert np.array_equal(enc.complete(box_grids), probs >= 0.5)
    assert np.array_equal(enc.complete(box_grids, threshold=0.2), probs >= 0.2)
    assert np.array_equal(enc.complete(box_grids, threshold=np.float32(0.2)), probs >= np.float32(0.2))
    for bad in (1.5, 0.0, True, "0.3"):
        with pytest.raises(ValueError, match="threshold"):
            enc.complete(box_grids, threshold=bad)
    state = load_checkpoint(resolve_checkpoint("procedural"))
    state["meta"] = dict(state.get("meta") or {}, recon_threshold=0.3, recon_threshold_source="val: test")
    save_checkpoint(tmp_path / "t.pt", state)
    e2 = load_encoder(tmp_path / "t.pt", precision=enc.precision)
    assert e2.recon_threshold == 0.3 and e2.recon_threshold_source == "val: test"
    assert np.array_equal(e2.complete(box_grids), probs >= 0.3)
    state["meta"]["recon_threshold"] = 2.0
    save_checkpoint(tmp_path / "bad.pt", state)
    with pytest.raises(ValueError, match="recon_threshold"):
        load_encoder(tmp_path / "bad.pt")
