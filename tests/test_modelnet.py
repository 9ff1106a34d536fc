import logging

import numpy as np
import pytest

from vfe.catalogue import MODELNET10_CLASSES, NOMINAL_SIZE
from vfe.meshes.modelnet import MeshFileError, list_classes, modelnet_items, read_off


def test_mini_rows_load(modelnet_root):
    items = modelnet_items(modelnet_root, select={"mini": "1"})
    assert len(items) == 30
    assert sum(i.split == "train" for i in items) == 20
    assert {i.class_name for i in items} == set(MODELNET10_CLASSES)
    for it in items[::3]:
        mesh = it.load()
        lo, hi = mesh.bounds
        assert lo[2] == pytest.approx(0.0, abs=1e-9)
        assert np.allclose(0.5 * (lo[:2] + hi[:2]), 0.0, atol=1e-9)
        assert np.max(hi - lo) == pytest.approx(NOMINAL_SIZE[it.class_name])


def test_class_and_split_counts(modelnet_root):
    assert list_classes(modelnet_root) == list(MODELNET10_CLASSES)
    items = modelnet_items(modelnet_root)
    assert sum(i.split == "train" for i in items) == 3928  # subset dev + extra + extra2 (MANIFEST.tsv)
    assert sum(i.split == "test" for i in items) == 60
    dev = modelnet_items(modelnet_root, select={"subset": "dev"}, splits=("train",))
    assert len(dev) == 1000
    assert all(sum(i.class_name == c for i in dev) == 100 for c in MODELNET10_CLASSES)


def _tiny_root(tmp_path, header="OFF\n3 1 0\n"):
    folder = tmp_path / "mn" / "chair" / "train"
    folder.mkdir(parents=True)
    (tmp_path / "mn" / "chair" / "test").mkdir()
    (folder / "chair_0001.off").write_text(header + "0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    return tmp_path / "mn"


def test_malformed_header_glued_counts(tmp_path):
    path = tmp_path / "glued.off"
    path.write_text("OFF4 2 0\n0 0 0\n1 0 0\n1 1 0\n0 1 1\n4 0 1 2 3\n3 0 1 3\n")
    verts, faces = read_off(path)
    assert verts.shape == (4, 3)
    assert faces.tolist() == [[0, 1, 2], [0, 2, 3], [0, 1, 3]]  # the quad became a fan


def test_comments_and_blank_lines(tmp_path):
    path = tmp_path / "c.off"
    path.write_text("OFF\n# made by hand\n\n3 1 0\n0 0 0\n1 0 0 # v1\n0 1 0\n3 0 1 2\n")
    verts, faces = read_off(path)
    assert len(verts) == 3 and len(faces) == 1


@pytest.mark.parametrize("text, needle", [
    ("PLY\n", "expected an 'OFF' header"),
    ("OFF\n3 1\n0 0 0\n1 0 0\n", "header promises"),
    ("OFF\n3 1 0\n0 0 0\n1 0 x\n0 1 0\n3 0 1 2\n", "bad vertex line"),
    ("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 7\n", "out of range"),
    ("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1\n", "bad face line"),
    ("OFF\n3 1 0\n0 0 0\n1 0 nan\n0 1 0\n3 0 1 2\n", "finite"),
])
def test_corrupt_file_names_the_file(tmp_path, text, needle):
    path = tmp_path / "bad_0001.off"
    path.write_text(text)
    with pytest.raises(MeshFileError, match=needle) as err:
        read_off(path)
    assert str(path) in str(err.value)


def test_missing_root_and_empty_class(tmp_path, caplog):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        modelnet_items(tmp_path / "nowhere")
    root = _tiny_root(tmp_path)
    with pytest.raises(FileNotFoundError, match=r"chair/test holds no \.off files"):
        modelnet_items(root)
    with caplog.at_level(logging.WARNING):
        items = modelnet_items(root, on_error="skip")
    assert [i.name for i in items] == ["chair_0001"]
    assert "skipping" in caplog.text and "chair/test" in caplog.text
    with pytest.raises(KeyError, match="sofa"):
        modelnet_items(root, classes=["sofa"])


def test_manifest_selection_needs_manifest(tmp_path):
    root = _tiny_root(tmp_path)
    with pytest.raises(FileNotFoundError, match="MANIFEST.tsv"):
        modelnet_items(root, select={"mini": "1"})
