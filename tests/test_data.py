import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

from vfe.data import BuildConfig, BuildConfigError, build_dataset, cache_key, main
from vfe.dataset import DatasetFileError, VoxelDataset, remove_stale_temps, unpack_grids
from vfe.meshes import MeshItem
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


def test_build_is_deterministic_across_worker_counts(mini_items, monkeypatch):
    import vfe.data

    cfg = BuildConfig(views=12, surface_samples=20_000)
    items = mini_items[:3]
    a = build_dataset(items, cfg, workers=0, progress=False)
    monkeypatch.setattr(vfe.data, "MODELS_PER_WORKER", 1)  # every model in a fresh worker process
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
    with pytest.raises(DatasetFileError, match="lacks the arrays.*rebuild"):
        VoxelDataset.load(tmp_path / "partial.npz")


def test_cli_build_and_summary(modelnet_root, tmp_path, capsys):
    out = tmp_path / "cli.npz"
    rc = main(["build", "--source", "modelnet", "--root", str(modelnet_root), "--select", "mini=1",
               "--classes", "sofa", "--views", "12", "--out", str(out), "--workers", "0", "--no-cache"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["models"] == 3 and summary["samples"] == 3 * 24 and summary["out"] == str(out)
    assert main(["summary", str(out)]) == 0
    capsys.readouterr()
    assert main(["build", "--source", "modelnet", "--out", str(out)]) == 2
    assert "--source modelnet needs --root" in capsys.readouterr().err


def test_cli_module_entry_point_help():
    res = subprocess.run([sys.executable, "-m", "vfe.data", "build", "--help"], capture_output=True, text=True)
    assert res.returncode == 0 and "--views" in res.stdout


# -- helpers ------------------------------------------------------------------------------------------
REPO = Path(__file__).resolve().parents[1]


def _write_off(path: Path, vertices: np.ndarray, faces: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as fh:
        fh.write(f"OFF\n{len(vertices)} {len(faces)} 0\n")
        np.savetxt(fh, vertices, fmt="%.6g")
        np.savetxt(fh, np.column_stack([np.full(len(faces), 3), faces]), fmt="%d")
    return path


def _one_line_error(err: str, *needles: str) -> None:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines and "Traceback" not in err, err
    assert "error:" in lines[-1] and all(n in lines[-1] for n in needles), lines[-1]


# -- item 5: meshes above PyBullet's visual-shape cap -------------------------------------------------
def test_split_faces_respects_both_caps():
    from vfe.render import split_faces

    rng = np.random.default_rng(0)
    faces = rng.integers(0, 500, size=(1000, 3))
    assert [len(g) for g in split_faces(faces, 500)] == [1000]  # within the caps: one piece, untouched
    groups = split_faces(faces, 500, max_vertices=100, max_faces=300)
    assert np.array_equal(np.concatenate(groups), faces)  # every face once, in order
    assert all(len(g) <= 300 and len(np.unique(g)) <= 100 for g in groups)


def test_pieces_render_the_same_pixels(mini_items):
    """A mesh split into pieces (links of one body) gives the depth and segmentation of one shape."""
    import pybullet as p

    from vfe.data import view_poses
    from vfe.render import add_visual_mesh, create_visual_mesh, render_depth

    cfg = BuildConfig(views=6)
    one, many = p.connect(p.DIRECT), p.connect(p.DIRECT)
    try:
        for item in mini_items[:3]:
            mesh = item.load()
            pos, yaw = (0.4, -0.3, 0.0), 0.7
            b1 = add_visual_mesh(one, mesh, pos, yaw)
            vis = create_visual_mesh(many, mesh, max_vertices=len(mesh.vertices) // 2,
                                     max_faces=len(mesh.faces) // 3 + 1)
            assert isinstance(vis, tuple) and len(vis) >= 3
            b2 = add_visual_mesh(many, mesh, pos, yaw, visual_shape=vis)
            for pose in view_poses(mesh, cfg):
                pose = pose.copy()
                pose[:3, 3] += pos
                d1, s1 = render_depth(one, cfg.camera, pose)
                d2, s2 = render_depth(many, cfg.camera, pose)
                assert (s1 == b1).sum() > 100
                assert np.array_equal(s1 == b1, s2 == b2) and np.array_equal(d1, d2)
            p.removeBody(b1, physicsClientId=one)
            p.removeBody(b2, physicsClientId=many)
    finally:
        p.disconnect(one)
        p.disconnect(many)


def test_visual_mesh_above_the_caps():
    """Above 87,381 faces (524,288 indices with both windings) or 131,072 vertices PyBullet refuses
    one shape; the mesh is then pieces, and it renders."""
    import pybullet as p
    import trimesh

    from vfe.render import MAX_SHAPE_INDICES, MAX_SHAPE_VERTICES, DepthRenderer, create_visual_mesh

    rng = np.random.default_rng(0)
    n = MAX_SHAPE_VERTICES // 3 + 10  # unshared triangles: > 131,072 vertices, few faces
    verts = rng.normal(size=(3 * n, 3)) * 0.01 + np.repeat(rng.uniform(-0.3, 0.3, (n, 3)), 3, axis=0)
    soup = trimesh.Trimesh(verts, np.arange(3 * n).reshape(n, 3), process=False)
    with DepthRenderer() as r:
        with pytest.raises((p.error, SystemError)):  # the cap this works around (vertices: SystemError)
            p.createVisualShape(p.GEOM_MESH, vertices=verts.tolist(), indices=list(range(3 * n)) * 2,
                                physicsClientId=r.client)
        assert MAX_SHAPE_INDICES // 6 == 87_381
        vis = create_visual_mesh(r.client, soup)
        assert isinstance(vis, tuple) and len(vis) == 2


def test_build_original_mesh_above_the_cap(tmp_path, capsys):
    """A 132,000-face mesh (the official bathtub_0150.off has 114,448) in a test-only root builds."""
    import trimesh

    torus = trimesh.creation.torus(major_radius=0.4, minor_radius=0.15, major_sections=300, minor_sections=220)
    assert len(torus.faces) == 132_000 > 87_381
    root = tmp_path / "ModelNet10"
    _write_off(root / "bathtub" / "test" / "bathtub_9999.off", torus.vertices, torus.faces)
    out = tmp_path / "big.npz"
    rc = main(["build", "--source", "modelnet", "--root", str(root), "--split", "test", "--workers", "0",
               "--cache-dir", str(tmp_path / "cache"), "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    summary = json.loads(capsys.readouterr().out)
    assert summary["models"] == summary["test_models"] == 1 and summary["skipped_models"] == 0
    ds = VoxelDataset.load(out)
    assert len(ds) == 24 and ds.summary()["test_mean_occupied_voxels_single_view"] > 50


# -- item 6: --split ----------------------------------------------------------------------------------
def test_split_flag_with_and_without_manifest(modelnet_root, mini_items, tmp_path, capsys):
    root = tmp_path / "testonly"
    for it in mini_items:
        if it.split == "test":
            (root / it.class_name / "test").mkdir(parents=True)
            shutil.copy(it.path, root / it.class_name / "test" / it.path.name)
    out = tmp_path / "t.npz"
    common = ["--views", "12", "--workers", "0", "--no-cache", "--out", str(out)]
    assert main(["build", "--source", "modelnet", "--root", str(root)] + common) == 2
    _one_line_error(capsys.readouterr().err, "train holds no .off files", "--split test")
    assert not out.exists()
    assert main(["build", "--source", "modelnet", "--root", str(root), "--split", "test"] + common) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["test_models"] == 2 and summary["train_models"] == 0
    assert VoxelDataset.load(out).meta["split"] == "test"
    # with MANIFEST.tsv: the selection and the split combine
    for split, n in (("train", 2), ("test", 1), ("all", 3)):
        assert main(["build", "--source", "modelnet", "--root", str(modelnet_root), "--select", "mini=1",
                     "--classes", "sofa", "--split", split] + common) == 0
        summary = json.loads(capsys.readouterr().out)
        assert summary["models"] == n and summary[f"{'test' if split == 'test' else 'train'}_models"] > 0


# -- item 7 + 4: cache entries and unreadable files --------------------------------------------------
@pytest.mark.parametrize("damage", ["truncate", "crc", "wrong_keys"])
def test_unusable_cache_entry_is_named_and_rebuilt(mini_items, tmp_path, caplog, damage):
    cfg = BuildConfig(views=12, surface_samples=10_000)
    items, cache = mini_items[:1], tmp_path / "cache"
    first = build_dataset(items, cfg, workers=0, cache_dir=cache, progress=False)
    (entry,) = cache.glob("*.npz")
    data = entry.read_bytes()
    if damage == "truncate":
        entry.write_bytes(data[: len(data) // 2])
    elif damage == "crc":  # flip bytes inside the single_view array: the zip CRC no longer matches
        with zipfile.ZipFile(entry) as z:
            info = z.getinfo("single_view.npy")
        at = info.header_offset + 30 + len(info.filename) + 200
        entry.write_bytes(data[:at] + bytes(255 - b for b in data[at:at + 64]) + data[at + 64:])
    else:
        np.savez(entry, something_else=np.zeros(3))
    with caplog.at_level("WARNING", logger="vfe.data"):
        again = build_dataset(items, cfg, workers=0, cache_dir=cache, progress=False)  # on_error="raise"
    assert f"cache entry {entry} is unusable" in caplog.text
    assert again.meta["cache_hits"] == 0 and np.array_equal(again.single_view, first.single_view)
    third = build_dataset(items, cfg, workers=0, cache_dir=cache, progress=False)  # the entry was rewritten
    assert third.meta["cache_hits"] == 1


@pytest.mark.parametrize("cached", [True, False])
def test_dangling_and_looping_links_are_named_or_skipped(mini_items, tmp_path, capsys, caplog, cached):
    folder = tmp_path / "mn" / "chair" / "train"
    folder.mkdir(parents=True)
    shutil.copy(mini_items[0].path, folder / "chair_0001.off")
    (folder / "chair_0002.off").symlink_to(folder / "gone.off")  # dangling
    (folder / "chair_0003.off").symlink_to(folder / "chair_0004.off")  # a loop of two links
    (folder / "chair_0004.off").symlink_to(folder / "chair_0003.off")
    cache = ["--cache-dir", str(tmp_path / "cache")] if cached else ["--no-cache"]
    args = ["build", "--source", "modelnet", "--root", str(tmp_path / "mn"), "--split", "train", "--views", "12",
            "--workers", "0", "--out", str(tmp_path / "o.npz")] + cache
    assert main(args) == 1
    _one_line_error(capsys.readouterr().err, "chair_0002.off: cannot read the mesh file: a dangling symbolic link")
    with caplog.at_level("WARNING", logger="vfe.data"):
        assert main(args + ["--skip-bad"]) == 0
    assert json.loads(capsys.readouterr().out)["skipped_models"] == 3
    for name, kind in (("chair_0002.off", "a dangling symbolic link (to "),
                       ("chair_0003.off", "a symbolic link loop (to "), ("chair_0004.off", "a symbolic link loop")):
        assert f"skipping {tmp_path}/mn/chair/train/{name}: cannot read the mesh file: {kind}" in caplog.text


def test_cache_key_follows_the_content(tmp_path):
    path = tmp_path / "chair_0001.off"
    path.write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    item = MeshItem("modelnet", "chair", "train", "chair_0001", path=path)
    cfg = BuildConfig()
    before, st = cache_key(item, cfg), path.stat()
    path.write_text("OFF\n3 1 0\n0 0 0\n2 0 0\n0 1 0\n3 0 1 2\n")  # same size
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))  # mtime kept
    assert path.stat().st_size == st.st_size and path.stat().st_mtime_ns == st.st_mtime_ns
    assert cache_key(item, cfg) != before
    moved = tmp_path / "elsewhere.off"
    shutil.copy(path, moved)  # the same content elsewhere keeps its samples
    assert cache_key(MeshItem("modelnet", "chair", "train", "chair_0001", path=moved), cfg) == cache_key(item, cfg)


# -- item 8: temporary files of interrupted writes ----------------------------------------------------
def test_stale_temporary_files_are_removed(tmp_path):
    from tests._synthetic import make_synthetic_dataset

    out = tmp_path / "ds.npz"
    old, fresh, other = (tmp_path / ".ds.npz.k1ll3d.tmp.npz", tmp_path / ".ds.npz.w0rk1n.tmp.npz",
                         tmp_path / ".other.npz.k1ll3d.tmp.npz")
    for f in (old, fresh, other):
        f.write_bytes(b"\0" * 1000)
    hour_ago = time.time() - 3600
    for f in (old, other):
        os.utime(f, (hour_ago, hour_ago))
    locked = tmp_path / ".ds.npz.l1v3wr.tmp.npz"  # old, but a live writer holds its lock
    locked.write_bytes(b"\0" * 1000)
    os.utime(locked, (hour_ago, hour_ago))
    with open(locked, "r+b") as fh:
        import fcntl

        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        removed = make_synthetic_dataset().save(out)
    assert removed == [old] and not old.exists() and fresh.exists() and other.exists() and locked.exists()
    assert VoxelDataset.load(out).meta["source"] == "synthetic"
    # any name (how the cache folder is cleaned); the writer's lock is gone now
    assert sorted(remove_stale_temps(tmp_path)) == sorted([other, locked])


def test_sigterm_during_the_final_save_leaves_no_temporary_file(tmp_path):
    """A build killed (SIGTERM) while it writes its output removes the half-written temporary file."""
    out, ready = tmp_path / "ds.npz", tmp_path / "ready"
    script = textwrap.dedent(f"""
        import sys, time
        import numpy as np
        from vfe import data

        def slow_savez(file, **arrays):  # the write has begun: part of the file is on disk
            file.write(b"PK" + b"\\0" * 100_000)
            file.flush()
            open({str(ready)!r}, "w").close()
            time.sleep(600)

        np.savez = slow_savez
        sys.exit(data.main(["build", "--source", "procedural", "--classes", "chair", "--n-per-class", "2",
                            "--test-per-class", "1", "--views", "12", "--workers", "0", "--no-cache",
                            "--out", {str(out)!r}]))
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 300  # generous: only bounds a hang, not a speed
        while not ready.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert ready.exists(), proc.communicate(timeout=60)
        assert list(tmp_path.glob(".ds.npz.*.tmp.npz"))  # the temporary file exists mid-write
        assert remove_stale_temps(tmp_path, "ds.npz", min_age_s=0) == []  # locked by its live writer
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert rc == 128 + signal.SIGTERM
    assert not list(tmp_path.glob(".ds.npz.*")) and not out.exists()


# -- item 9: corrupt dataset files and nonsensical arguments -----------------------------------------
@pytest.mark.parametrize("damage", ["truncate", "crc"])
def test_corrupt_dataset_file_is_a_clear_error(tmp_path, capsys, damage):
    from tests._synthetic import make_synthetic_dataset

    path = tmp_path / "ds.npz"
    make_synthetic_dataset().save(path)
    data = path.read_bytes()
    if damage == "truncate":
        path.write_bytes(data[: len(data) * 2 // 3])
    else:
        with zipfile.ZipFile(path) as z:
            info = z.getinfo("full_shape.npy")
        at = info.header_offset + 30 + len(info.filename) + 300
        path.write_bytes(data[:at] + bytes(255 - b for b in data[at:at + 64]) + data[at + 64:])
    with pytest.raises(DatasetFileError, match=r"ds\.npz is truncated or corrupt.*rebuild it") as err:
        VoxelDataset.load(path)
    assert isinstance(err.value, ValueError)
    assert main(["summary", str(path)]) == 1
    _one_line_error(capsys.readouterr().err, str(path), "truncated or corrupt")


@pytest.mark.parametrize("args, flag", [
    (["--image-size", "0"], "--image-size"),
    (["--views", "0"], "--views"),
    (["--grid", "4"], "--grid"),
    (["--grid", "36"], "--grid"),
    (["--elevation", "90"], "--elevation"),
    (["--translation-max", "9"], "--translation-max"),
    (["--workers", "-1"], "--workers"),
    (["--n-per-class", "0"], "--n-per-class"),
    (["--seed", "-1"], "--seed"),
])
def test_cli_refuses_nonsensical_arguments(tmp_path, capsys, args, flag):
    out = tmp_path / "never.npz"
    assert main(["build", "--source", "procedural", "--out", str(out), "--no-cache"] + args) == 2
    _one_line_error(capsys.readouterr().err, flag)
    assert not out.exists()


def test_build_config_names_the_field():
    with pytest.raises(BuildConfigError, match="image_size must be in") as err:
        BuildConfig(image_size=0)
    assert err.value.field == "image_size"
    with pytest.raises(ValueError, match="noise_drop"):
        BuildConfig(noise_drop=1.5)


def test_cli_errors_are_one_line_without_traceback(tmp_path):
    res = subprocess.run([sys.executable, "-m", "vfe.data", "build", "--source", "modelnet", "--root",
                          str(tmp_path / "nowhere"), "--out", str(tmp_path / "o.npz")],
                         capture_output=True, text=True, cwd=REPO)
    assert res.returncode == 2
    _one_line_error(res.stderr, "nowhere", "does not exist")
