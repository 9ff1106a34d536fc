"""The grid frame's scale rule travels with the data: builder -> dataset -> checkpoint -> encoder -> env."""

from __future__ import annotations

import numpy as np
import pytest

from vfe.data import BuildConfig, BuildConfigError, build_dataset, select_items
from vfe.dataset import VoxelDataset


def test_frame_scale_recorded_and_used(tmp_path, tiny_checkpoint):
    items = select_items("procedural", classes=["desk"], n_per_class=2, test_per_class=1)
    cfg = dict(views=4, surface_samples=5_000)
    ext = build_dataset(items, BuildConfig(**cfg), workers=0, cache_dir=tmp_path / "c", progress=False)
    foot = build_dataset(items, BuildConfig(frame_scale="footprint:1.414", **cfg), workers=0,
                         cache_dir=tmp_path / "c", progress=False)
    can = build_dataset(items, BuildConfig(frame_scale="canonical", **cfg), workers=0,
                        cache_dir=tmp_path / "c", progress=False)
    assert (ext.frame_scale, foot.frame_scale, can.frame_scale) == ("extent", "footprint:1.414", "canonical")
    foot.save(tmp_path / "f.npz")
    assert VoxelDataset.load(tmp_path / "f.npz").frame_scale == "footprint:1.414"
    # a coarser grid (E ≥ the visible extent) holds fewer occupied voxels of the same views
    assert foot.single_view.shape == ext.single_view.shape
    occ = [np.unpackbits(d.single_view, axis=1).sum() for d in (ext, foot)]
    assert occ[1] < occ[0]
    # old files (no key) are "extent"
    ext.meta.pop("frame_scale")
    assert ext.frame_scale == "extent"
    with pytest.raises(BuildConfigError, match="height factor A must be finite and > 0") as err:
        BuildConfig(frame_scale="footprint:-1")
    assert err.value.field == "frame_scale"

    # the checkpoint records the rule, the encoder API and the env's perception use it
    from vfe.api import load_encoder
    from vfe.checkpoint import load_checkpoint, save_checkpoint
    from vfe.train import dataset_summary

    assert dataset_summary(foot)["frame_scale"] == "footprint:1.414"
    state = load_checkpoint(tiny_checkpoint)
    state["meta"] = {**state["meta"], "frame_scale": "footprint:1.414"}
    save_checkpoint(tmp_path / "fs.pt", state)
    enc = load_encoder(tmp_path / "fs.pt", precision="fp32")
    assert enc.frame_scale == "footprint:1.414"
    assert load_encoder(tiny_checkpoint, precision="fp32").frame_scale == "extent"

    from vfe.camera import Camera
    from vfe_env.perception import Perception

    p = Perception(enc, Camera(64, 64, 60.0))
    assert p.frame_scale == "footprint:1.414"
