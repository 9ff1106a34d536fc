"""The encoder API on the bundled checkpoints (shipped in vfe/checkpoints/)."""

import numpy as np
import pytest
import torch

import vfe
from vfe.api import bundled_checkpoints, load_encoder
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


def test_lazy_top_level_entry_point():
    assert vfe.load_encoder is load_encoder
