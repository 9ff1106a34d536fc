"""ModelNet10 / ModelNet40 in the official layout: ``<root>/<class>/{train,test}/<class>_NNNN.off``.

The class list comes from the folders (sorted, as in the official release), the split from the
subfolders. :func:`read_off` is the project's one OFF reader; it accepts the malformed header of some
ModelNet files where ``OFF`` is glued to the counts (``OFF490 518 0``).
"""

from __future__ import annotations

import csv
import errno
import logging
import os
import re
from pathlib import Path

import numpy as np
import trimesh

from vfe.catalogue import to_object_frame
from vfe.meshes.item import MeshItem, register_source

log = logging.getLogger(__name__)

SPLITS = ("train", "test")
_COUNTS = re.compile(r"^\s*(\d+)\s+(\d+)(?:\s+(\d+))?\s*$")


class MeshFileError(ValueError):
    """A mesh file is missing, empty or malformed; the message names the file."""


def unreadable(path: str | Path, err: OSError) -> str:
    """Why ``path`` cannot be opened, naming it: no such file, a dangling symbolic link, a link loop..."""
    path = Path(path)
    if path.is_symlink() and not path.exists():
        try:
            target = os.readlink(path)
        except OSError:
            target = "?"
        kind = "a symbolic link loop" if err.errno == errno.ELOOP else "a dangling symbolic link"
        return f"{path}: cannot read the mesh file: {kind} (to {target})"
    if isinstance(err, FileNotFoundError):
        return f"{path}: cannot read the mesh file: no such file"
    return f"{path}: cannot read the mesh file: {err.strerror or err}"


def _data_lines(text: str):
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            yield line


def read_off(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read an OFF file -> (vertices (V, 3) float64, triangles (F, 3) int64).

    Polygons with more than three corners are split into triangle fans. Raises
    :class:`MeshFileError` naming the file for anything malformed.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="strict")
    except OSError as err:
        raise MeshFileError(unreadable(path, err)) from None
    except UnicodeDecodeError as err:
        raise MeshFileError(f"{path}: cannot read as text OFF ({err})") from None
    lines = _data_lines(text)
    head = next(lines, None)
    if head is None or not head.startswith("OFF"):
        raise MeshFileError(f"{path}: expected an 'OFF' header, got {head!r}")
    rest = head[3:].strip()  # "OFF490 518 0" -> "490 518 0"
    counts = rest if rest else next(lines, "")
    m = _COUNTS.match(counts)
    if not m:
        raise MeshFileError(f"{path}: expected 'n_vertices n_faces [n_edges]' after OFF, got {counts!r}")
    nv, nf = int(m.group(1)), int(m.group(2))
    body = list(lines)
    if len(body) < nv + nf:
        raise MeshFileError(f"{path}: header promises {nv} vertices and {nf} faces, file has "
                            f"{len(body)} data lines")
    try:
        verts = np.array([ln.split()[:3] for ln in body[:nv]], dtype=np.float64)
    except ValueError as err:
        raise MeshFileError(f"{path}: bad vertex line ({err})") from None
    if verts.shape != (nv, 3) or not np.all(np.isfinite(verts)):
        raise MeshFileError(f"{path}: vertices must be {nv} finite (x, y, z) rows")
    tris = []
    try:
        for ln in body[nv:nv + nf]:
            vals = [int(t) for t in ln.split()]
            n = vals[0]
            idx = vals[1:1 + n]
            if n < 3 or len(idx) != n:
                raise MeshFileError(f"{path}: bad face line {ln!r}")
            tris.extend((idx[0], idx[i], idx[i + 1]) for i in range(1, n - 1))
    except ValueError as err:
        if isinstance(err, MeshFileError):
            raise
        raise MeshFileError(f"{path}: bad face line ({err})") from None
    faces = np.asarray(tris, dtype=np.int64).reshape(-1, 3)
    if len(faces) == 0:
        raise MeshFileError(f"{path}: no faces")
    if faces.min() < 0 or faces.max() >= nv:
        raise MeshFileError(f"{path}: face index out of range [0, {nv})")
    return verts, faces


def load_off_mesh(path: str | Path) -> trimesh.Trimesh:
    verts, faces = read_off(path)
    mesh = trimesh.Trimesh(vertices=verts, faces=faces, process=False)
    lo, hi = mesh.bounds
    if not np.max(hi - lo) > 0:
        raise MeshFileError(f"{path}: degenerate mesh (zero extent)")
    return mesh


def load_item(item: MeshItem) -> trimesh.Trimesh:
    """ModelNet mesh of ``item`` in the object frame (metric scale of its class)."""
    return to_object_frame(load_off_mesh(item.path), item.class_name)


def list_classes(root: str | Path) -> list[str]:
    """Class folders of a ModelNet root, sorted; clear errors for a missing or empty root."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"ModelNet root {root} does not exist or is not a folder; expected "
                                f"<root>/<class>/{{train,test}}/<class>_NNNN.off")
    classes = sorted(d.name for d in root.iterdir() if d.is_dir() and any((d / s).is_dir() for s in SPLITS))
    if not classes:
        raise FileNotFoundError(f"ModelNet root {root} has no class folders with train/ or test/ inside")
    return classes


def read_manifest(root: Path) -> list[dict]:
    path = Path(root) / "MANIFEST.tsv"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: a selection by manifest columns needs MANIFEST.tsv")
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh, delimiter="\t"))


def modelnet_items(root: str | Path, classes: list[str] | None = None, splits=SPLITS,
                   select: dict[str, str] | None = None, on_error: str = "raise") -> list[MeshItem]:
    """Every model of a ModelNet root as :class:`MeshItem` records, in class / split / name order.

    Args:
        root: the ModelNet10 or ModelNet40 folder.
        classes: restrict to these classes (default: all folders).
        splits: which official splits (a root with only ``test/`` folders needs ``("test",)``).
        select: keep only files whose MANIFEST.tsv row matches every ``column: value`` (e.g.
            ``{"mini": "1"}`` or ``{"subset": "dev"}``); needs ``<root>/MANIFEST.tsv``.
        on_error: ``"raise"`` (default) for an empty class/split folder, or ``"skip"`` to log it and go on.
    """
    if on_error not in ("raise", "skip"):
        raise ValueError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
    root = Path(root)
    splits = (splits,) if isinstance(splits, str) else tuple(splits)
    all_classes = list_classes(root)
    if classes is None:
        classes = all_classes
    unknown = [c for c in classes if c not in all_classes]
    if unknown:
        raise KeyError(f"classes {unknown} not found under {root}; it has {all_classes}")
    keep = None
    if select:
        rows = read_manifest(root)
        keep = {r["path"] for r in rows if all(str(r.get(k)) == str(v) for k, v in select.items())}
    items = []
    for cls in classes:
        for split in splits:
            if split not in SPLITS:
                raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
            folder = root / cls / split
            files = sorted(folder.glob("*.off")) if folder.is_dir() else []
            if keep is not None:
                files = [f for f in files if f"{cls}/{split}/{f.name}" in keep]
            if not files and keep is None:
                msg = f"ModelNet class folder {folder} holds no .off files"
                if on_error == "raise":
                    other = [o for o in SPLITS if o != split and (root / cls / o).is_dir()]
                    hint = (f"build only the {other[0]} split with --split {other[0]} "
                            f"(splits=('{other[0]}',)), " if other else "")
                    raise FileNotFoundError(f"{msg}; {hint}or skip empty folders with --skip-bad "
                                            f"(on_error='skip')")
                log.warning("skipping: %s", msg)
                continue
            items.extend(MeshItem("modelnet", cls, split, f.stem, path=f) for f in files)
    if not items:
        raise FileNotFoundError(f"no ModelNet models selected under {root} (select={select})")
    return items


register_source("modelnet", load_item)
