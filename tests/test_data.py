import json
import subprocess
import sys

import numpy as np
import pytest

from vfe.data import BuildConfig, build_dataset, cache_key, main
from vfe.dataset import VoxelDataset, unpack_grids
from vfe.meshes.modelnet import modelnet_items
from vfe.voxel import translate


@pytest.fixture(scope="module")
def mini_items(modelnet_root):
    items = modelnet_items(modelnet_root, select={"mini": "1"})
    # two classes, both splits: 4 train + 2 test models
    return [i for i in items if i.class_name in ("chair", "monitor")]


def test_build_save_load_and_cache(mini_items, tmp_path):
    cfg = BuildConfig(views=12, surface_samples=30_000)
    cache = tmp_path / "cache"
    ds = build_dataset(mini_items, cfg, workers=0, cache_dir=cache, progress=False, source="modelnet")
    assert len(ds) == 6 * 12 * 2
    summary = ds.summary()
    assert summary["train_models"] == 4 and summary["test_models"] == 2 and summary["image_size"] == 64
    # occupancy statistics: the packed popcount equals the unpacked count (clean views only)
    test_clean = ds.indices("test")[~ds.noisy[ds.indices("test")]]
    views = unpack_grids(ds.single_view[test_clean], ds.grid)
    assert np.isclose(summary["test_mean_occupied_voxels_single_view"],
                      views.reshape(len(views), -1).sum(1).mean(), atol=0.05)
    full = unpack_grids(ds.full_shape, ds.grid)
    assert np.isclose(summary["mean_occupied_voxels_full_shape"], full.reshape(len(full), -1).sum(1).mean(), atol=0.05)
    assert summary["mean_occupied_voxels_full_shape"] > summary["test_mean_occupied_voxels_single_view"] > 0
    assert ds.classes == ["chair", "monitor"]
    assert ds.n_instances == 4 and set(ds.label_instance[ds.indices("test")]) == {-1}
    assert ds.noisy.sum() == len(ds) // 2
    # a noisy copy shares its twin's full shape and differs in its single view
    a, b = np.flatnonzero(~ds.noisy)[0], np.flatnonzero(ds.noisy)[0]
    assert ds.full_index[a] == ds.full_index[b]
    raw = ds.single_view
    assert not np.array_equal(raw[a], raw[b])
    out = tmp_path / "ds.npz"
    ds.save(out)
    assert not list(tmp_path.glob("*.tmp.npz"))
    back = VoxelDataset.load(out)
    assert np.array_equal(back.single_view, ds.single_view) and back.meta["models"] == ds.meta["models"]
    # stored grids are untranslated; access applies l^t
    idx = np.arange(8)
    moved = back.single_views(idx)
    plain = back.single_views(idx, translation=np.full(8, 12))
    assert np.array_equal(moved, translate(plain, back.label_translation[idx], back.translation_max))
    assert len(list(cache.glob("*.npz"))) == 6
    again = build_dataset(mini_items, cfg, workers=0, cache_dir=cache, progress=False)
    assert again.meta["cache_hits"] == 6
    assert np.array_equal(again.single_view, ds.single_view)
    assert cache_key(mini_items[0], cfg) != cache_key(mini_items[0], BuildConfig(views=24))


def test_build_is_deterministic_across_worker_counts(mini_items):
    cfg = BuildConfig(views=12, surface_samples=20_000)
    items = mini_items[:2]
    a = build_dataset(items, cfg, workers=0, progress=False)
    b = build_dataset(items, cfg, workers=2, progress=False)
    for k in ("single_view", "full_shape", "label_translation", "label_viewpoint"):
        assert np.array_equal(getattr(a, k), getattr(b, k)), k


def test_bad_file_is_named_or_skipped(mini_items, tmp_path):
    from vfe.meshes import MeshItem

    bad = tmp_path / "chair_9999.off"
    bad.write_text("OFF\n3 1 0\n0 0 0\n")
    items = mini_items[:1] + [MeshItem("modelnet", "chair", "train", "chair_9999", path=bad)]
    cfg = BuildConfig(views=12, surface_samples=10_000)
    with pytest.raises(RuntimeError, match="chair_9999.off"):
        build_dataset(items, cfg, workers=0, progress=False)
    ds = build_dataset(items, cfg, workers=0, progress=False, on_error="skip")
    assert ds.meta["skipped_models"] == 1 and len(ds.meta["models"]) == 1


def test_load_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="vfe.data build"):
        VoxelDataset.load(tmp_path / "missing.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match="junk.npz"):
        VoxelDataset.load(junk)
    np.savez(tmp_path / "partial.npz", single_view=np.zeros((1, 4096), np.uint8))
    with pytest.raises(ValueError, match="lacks the arrays"):
        VoxelDataset.load(tmp_path / "partial.npz")


def test_cli_build_and_summary(modelnet_root, tmp_path, capsys):
    out = tmp_path / "cli.npz"
    rc = main(["build", "--source", "modelnet", "--root", str(modelnet_root), "--select", "mini=1",
               "--classes", "sofa", "--views", "12", "--out", str(out), "--workers", "0", "--no-cache"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["models"] == 3 and summary["samples"] == 3 * 24 and summary["out"] == str(out)
    assert main(["summary", str(out)]) == 0
    with pytest.raises(ValueError, match="--root"):
        main(["build", "--source", "modelnet", "--out", str(out)])


def test_cli_module_entry_point_help():
    res = subprocess.run([sys.executable, "-m", "vfe.data", "build", "--help"], capture_output=True, text=True)
    assert res.returncode == 0 and "--views" in res.stdout
