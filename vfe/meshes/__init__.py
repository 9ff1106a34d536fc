"""Mesh sources. Both give :class:`MeshItem` records with the same interface.

* :mod:`vfe.meshes.modelnet` reads a ModelNet10/40 root in the official layout;
* :mod:`vfe.meshes.procedural` builds seeded furniture from primitives (the embedded default).

``item.load()`` always returns a :class:`trimesh.Trimesh` in the object frame of
:mod:`vfe.catalogue` (metres, z up, standing on z = 0, footprint centred).
"""

from __future__ import annotations

from vfe.meshes import modelnet, procedural  # noqa: F401  (importing them registers their loaders)
from vfe.meshes.item import MeshItem, register_source

__all__ = ["MeshItem", "register_source"]
