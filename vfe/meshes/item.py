"""The :class:`MeshItem` record and the table of mesh sources that load it.

Each source module (:mod:`vfe.meshes.modelnet`, :mod:`vfe.meshes.procedural`) registers its loader here
when it is imported (the package ``__init__`` imports both), so this module imports neither of them
and no import circle runs through the sources.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import trimesh

#: source name -> (loader of a MeshItem, extra cache-key text of a generated item or None)
_SOURCES: dict[str, tuple[Callable[[MeshItem], trimesh.Trimesh], Callable[[MeshItem], str] | None]] = {}


def register_source(name: str, load: Callable[[MeshItem], trimesh.Trimesh],
                    key: Callable[[MeshItem], str] | None = None) -> None:
    """Register the loader of mesh source ``name`` (and, for a generator, the version text its
    items' cache keys carry)."""
    _SOURCES[name] = (load, key)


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
        if self.source not in _SOURCES:
            raise ValueError(f"MeshItem {self.name!r}: unknown source {self.source!r}; known: {sorted(_SOURCES)}")
        return _SOURCES[self.source][0](self)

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
        key = _SOURCES.get(self.source, (None, None))[1]
        if key is not None:
            return key(self)
        return f"{self.source}:{self.class_name}:{self.name}:{self.seed}"

