"""The object catalogue: class list and metric size per class, shared by both mesh sources.

Every mesh that reaches the voxelizer or the environment is expressed in the **object frame**:

* metres, z up (gravity), the object standing on the plane z = 0;
* its footprint centred on the origin in x and y;
* for procedural shapes, the long horizontal side along x and the "front" (the side a person faces:
  a sofa's seat, a monitor's screen, a dresser's drawers) towards -y.

ModelNet meshes come in arbitrary units (upright along +z, aligned per class, but with their own yaw
convention, e.g. bathtubs long along y); :func:`to_object_frame` scales them so that their largest
extent equals the class's nominal size and keeps their yaw. Procedural meshes are built
in this frame directly, with sizes drawn from :data:`SIZE_RANGES`.
"""

from __future__ import annotations

import numpy as np
import trimesh

#: The ten ModelNet10 classes, in the official (alphabetical) order. Index = class label l^c.
MODELNET10_CLASSES: tuple[str, ...] = (
    "bathtub",
    "bed",
    "chair",
    "desk",
    "dresser",
    "monitor",
    "night_stand",
    "sofa",
    "table",
    "toilet",
)

#: Ranges of (length along x, depth along y, height along z) in metres, per class. Real furniture
#: sizes: a bed is about 2 m long, a monitor about 0.5 m wide. Procedural shapes draw from these;
#: the environment uses :data:`NOMINAL_SIZE` to scale ModelNet meshes.
SIZE_RANGES: dict[str, tuple[tuple[float, float], tuple[float, float], tuple[float, float]]] = {
    "bathtub": ((1.40, 1.80), (0.70, 0.85), (0.45, 0.65)),
    "bed": ((1.90, 2.20), (0.90, 1.80), (0.45, 1.10)),
    "chair": ((0.42, 0.60), (0.45, 0.60), (0.80, 1.05)),
    "desk": ((1.00, 1.60), (0.55, 0.80), (0.72, 0.78)),
    "dresser": ((0.80, 1.50), (0.40, 0.55), (0.70, 1.20)),
    "monitor": ((0.40, 0.70), (0.15, 0.25), (0.35, 0.55)),
    "night_stand": ((0.40, 0.60), (0.35, 0.50), (0.45, 0.70)),
    "sofa": ((1.60, 2.40), (0.80, 1.00), (0.75, 0.95)),
    "table": ((0.80, 1.80), (0.60, 1.00), (0.70, 0.78)),
    "toilet": ((0.36, 0.45), (0.60, 0.75), (0.70, 0.85)),
}

#: Nominal largest extent (m) per class: the middle of its largest size range.
NOMINAL_SIZE: dict[str, float] = {
    name: max(0.5 * (lo + hi) for lo, hi in ranges) for name, ranges in SIZE_RANGES.items()
}


def class_index(name: str, classes: tuple[str, ...] = MODELNET10_CLASSES) -> int:
    """Label of class ``name``; a clear error for an unknown one."""
    try:
        return classes.index(name)
    except ValueError:
        raise KeyError(f"unknown class {name!r}; expected one of {', '.join(classes)}") from None


def metric_size(name: str) -> float:
    """Nominal largest extent in metres of class ``name``; 1 m for classes outside the catalogue
    (ModelNet40 classes without an entry are placed at 1 m)."""
    return NOMINAL_SIZE.get(name, 1.0)


def to_object_frame(mesh: trimesh.Trimesh, class_name: str, size: float | None = None) -> trimesh.Trimesh:
    """Return a copy of ``mesh`` in the object frame: largest extent = ``size`` (default the
    class's nominal size), bottom on z = 0, footprint centred on the origin."""
    out = mesh.copy()
    lo, hi = out.bounds
    extent = float(np.max(hi - lo))
    if not np.isfinite(extent) or extent <= 0:
        raise ValueError(f"mesh of class {class_name!r} has a degenerate bounding box {lo}..{hi}")
    scale = (metric_size(class_name) if size is None else float(size)) / extent
    centre = np.array([0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), lo[2]])
    out.apply_translation(-centre)
    out.apply_scale(scale)
    return out
