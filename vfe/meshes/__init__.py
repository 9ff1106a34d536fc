"""Mesh sources. Both give :class:`MeshItem` records with the same interface.

* :mod:`vfe.meshes.modelnet` reads a ModelNet10/40 root in the official layout;
* :mod:`vfe.meshes.procedural` builds seeded furniture from primitives (the embedded default).

``item.load()`` always returns a :class:`trimesh.Trimesh` in the object frame of
:mod:`vfe.catalogue` (metres, z up, standing on z = 0, footprint centred).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import trimesh


@dataclass(frozen=True)
class MeshItem:
    """One object model of a mesh source.

    Attributes:
        source: ``"modelnet"`` or ``"procedural"``.
        class_name: catalogue class, e.g. ``"chair"``.
        split: ``"train"`` or ``"test"`` (the official split for ModelNet, a seeded instance split
            for procedural shapes).
        name: unique model name, e.g. ``"chair_0001"`` or ``"chair_p0042"``.
        path: the OFF file (ModelNet) or ``None``.
        seed: the generator seed (procedural) or ``None``.
    """

    source: str
    class_name: str
    split: str
    name: str
    path: Path | None = None
    seed: int | None = None

    def load(self) -> trimesh.Trimesh:
        """The mesh in the object frame (metres, z up, on z = 0, footprint centred)."""
        if self.source == "modelnet":
            from vfe.meshes.modelnet import load_item

            return load_item(self)
        if self.source == "procedural":
            from vfe.meshes.procedural import load_item

            return load_item(self)
        raise ValueError(f"MeshItem {self.name!r}: unknown source {self.source!r}")

    def cache_key(self) -> str:
        """A string that changes whenever the mesh this item loads could change.

        For a file this is the SHA-256 of its bytes (with the class and name, which set the object
        frame's scale and the sample seeds), not its size and mtime: an edit that keeps both must not
        reuse stale samples, and a moved root keeps its cache. Raises ``OSError`` for an unreadable file.
        """
        if self.path is not None:
            with open(self.path, "rb") as fh:
                digest = hashlib.file_digest(fh, "sha256").hexdigest()
            return f"{self.source}:{self.class_name}:{self.name}:sha256:{digest}"
        if self.source == "procedural":
            from vfe.meshes.procedural import GENERATOR_VERSION

            return f"{self.source}:v{GENERATOR_VERSION}:{self.class_name}:{self.name}:{self.seed}"
        return f"{self.source}:{self.class_name}:{self.name}:{self.seed}"


__all__ = ["MeshItem"]
