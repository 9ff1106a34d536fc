"""Tests of the procedural furniture generator (vfe.meshes.procedural)."""

from __future__ import annotations

import hashlib
import random
import time

import numpy as np
import pytest
import trimesh

from vfe.catalogue import MODELNET10_CLASSES, SIZE_RANGES
from vfe.meshes import MeshItem
from vfe.meshes import procedural as proc

N_PER_CLASS = 120
TOL = 1e-6


@pytest.fixture(scope="module")
def all_items() -> list[MeshItem]:
    return proc.items(n_per_class=N_PER_CLASS, test_per_class=20, seed=0)


@pytest.fixture(scope="module")
def meshes(all_items) -> dict[str, list[trimesh.Trimesh]]:
    out: dict[str, list[trimesh.Trimesh]] = {c: [] for c in MODELNET10_CLASSES}
    for it in all_items:
        out[it.class_name].append(proc.load_item(it))
    return out


def _shape_hash(mesh: trimesh.Trimesh) -> str:
    """Hash of the geometry normalised to the unit box: equal for meshes that differ only in scale."""
    lo, hi = mesh.bounds
    v = np.round((mesh.vertices - lo) / (hi - lo), 3)
    v = v[np.lexsort(v.T[::-1])]
    h = hashlib.sha1(v.tobytes())
    h.update(str(len(mesh.faces)).encode())
    return h.hexdigest()


# ------------------------------------------------------------------ determinism


@pytest.mark.parametrize("cls", MODELNET10_CLASSES)
def test_same_seed_same_mesh(cls):
    a, b = proc.generate(cls, 1234), proc.generate(cls, 1234)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)
    assert a.metadata["variant"] == b.metadata["variant"]


@pytest.mark.parametrize("cls", MODELNET10_CLASSES)
def test_different_seeds_differ(cls):
    a, b = proc.generate(cls, 1), proc.generate(cls, 2)
    assert a.vertices.shape != b.vertices.shape or not np.allclose(a.vertices, b.vertices)


def test_global_rng_untouched():
    np.random.seed(987)
    random.seed(987)
    np_state = np.random.get_state()
    py_state = random.getstate()
    for cls in MODELNET10_CLASSES:
        proc.generate(cls, 5)
    its = proc.items(n_per_class=8, test_per_class=2, seed=3)
    proc.load_item(its[0])
    after = np.random.get_state()
    assert np_state[0] == after[0]
    np.testing.assert_array_equal(np_state[1], after[1])
    assert np_state[2:] == after[2:]
    assert random.getstate() == py_state


# ------------------------------------------------------------------ geometry in the object frame


@pytest.mark.parametrize("cls", MODELNET10_CLASSES)
def test_object_frame_and_size(cls, meshes):
    ranges = SIZE_RANGES[cls]
    for m in meshes[cls]:
        assert isinstance(m, trimesh.Trimesh)
        assert np.all(np.isfinite(m.vertices))
        assert 0 < len(m.faces) < 5000
        lo, hi = m.bounds
        assert lo[2] == 0.0
        assert abs(lo[0] + hi[0]) < 1e-9 and abs(lo[1] + hi[1]) < 1e-9
        for (a, b), e in zip(ranges, hi - lo):
            assert a - TOL <= e <= b + TOL, (cls, m.metadata["variant"], hi - lo)
        assert m.volume > 0  # triangles (mostly) outward
        assert m.metadata["class_name"] == cls


@pytest.mark.parametrize("cls", MODELNET10_CLASSES)
def test_variety(cls, meshes):
    ms = meshes[cls]
    distinct = {_shape_hash(m) for m in ms}
    assert len(distinct) >= 100, (cls, len(distinct))
    variants = {m.metadata["variant"] for m in ms}
    assert len(variants) >= 15, (cls, len(variants))  # structural variety, not only proportions
    # proportions (not just scale) vary too
    ratios = np.array([m.extents / np.linalg.norm(m.extents) for m in ms])
    assert np.all(ratios.std(axis=0) > 1e-3)


def test_speed():
    t = time.perf_counter()
    n = 0
    for cls in MODELNET10_CLASSES:
        for s in range(10):
            proc.generate(cls, s)
            n += 1
    per_mesh = (time.perf_counter() - t) / n
    assert per_mesh < 0.05, per_mesh  # typical ~1-2 ms; generous bound for loaded machines


# ------------------------------------------------------------------ items / splits


def test_items_counts_names_and_splits(all_items):
    assert len(all_items) == N_PER_CLASS * len(MODELNET10_CLASSES)
    assert len({it.name for it in all_items}) == len(all_items)
    for cls in MODELNET10_CLASSES:
        mine = [it for it in all_items if it.class_name == cls]
        assert len(mine) == N_PER_CLASS
        train = {it.name for it in mine if it.split == "train"}
        test = {it.name for it in mine if it.split == "test"}
        assert len(test) == 20 and len(train) == N_PER_CLASS - 20
        assert not train & test
        assert {it.name for it in mine} == {f"{cls}_p{i:04d}" for i in range(N_PER_CLASS)}
        assert len({it.seed for it in mine}) == N_PER_CLASS
    for it in all_items:
        assert it.source == "procedural" and it.path is None
        assert isinstance(it.seed, int) and 0 <= it.seed < 2**63


def test_items_deterministic_and_subset_stable(all_items):
    again = proc.items(n_per_class=N_PER_CLASS, test_per_class=20, seed=0)
    assert again == all_items
    chairs = proc.items(n_per_class=N_PER_CLASS, test_per_class=20, seed=0, classes=("chair",))
    assert chairs == [it for it in all_items if it.class_name == "chair"]
    other = proc.items(n_per_class=N_PER_CLASS, test_per_class=20, seed=1)
    assert {it.seed for it in other}.isdisjoint({it.seed for it in all_items})


def test_load_item_matches_generate(all_items):
    it = all_items[5]
    m = it.load()
    ref = proc.generate(it.class_name, it.seed)
    np.testing.assert_array_equal(m.vertices, ref.vertices)
    np.testing.assert_array_equal(m.faces, ref.faces)


def test_cache_key_has_generator_version(all_items):
    key = all_items[0].cache_key()
    assert f"v{proc.GENERATOR_VERSION}" in key and all_items[0].name in key


# ------------------------------------------------------------------ errors


def test_unknown_class_generate():
    with pytest.raises(KeyError, match="spaceship") as e:
        proc.generate("spaceship", 0)
    assert "chair" in str(e.value)


@pytest.mark.parametrize(
    "kwargs, exc, pattern",
    [
        ({"n_per_class": 0}, ValueError, "n_per_class"),
        ({"n_per_class": -3}, ValueError, "n_per_class"),
        ({"n_per_class": 2.5}, ValueError, "n_per_class"),
        ({"n_per_class": 10, "test_per_class": 10}, ValueError, "test_per_class"),
        ({"n_per_class": 10, "test_per_class": 12}, ValueError, "test_per_class"),
        ({"n_per_class": 10, "test_per_class": -1}, ValueError, "test_per_class"),
        ({"seed": -1}, ValueError, "seed"),
        ({"classes": ()}, ValueError, "classes"),
        ({"classes": ("chair", "chair")}, ValueError, "duplicates"),
        ({"classes": ("chair", "spaceship")}, KeyError, "spaceship"),
    ],
)
def test_items_bad_arguments(kwargs, exc, pattern):
    with pytest.raises(exc, match=pattern):
        proc.items(**kwargs)


def test_load_item_without_seed():
    with pytest.raises(ValueError, match="seed"):
        proc.load_item(MeshItem("procedural", "chair", "train", "chair_p0000"))
