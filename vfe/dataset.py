"""The voxel dataset container: what ``python -m vfe.data build`` writes and training reads.

One ``.npz`` file (uncompressed, so it loads fast) holds every sample of both splits:

=====================  ============  ==========================================================
key                    dtype, shape  meaning
=====================  ============  ==========================================================
``single_view``        u1 (N, B)     s°, bit-packed (``np.packbits`` of the C-order (G, G, G) grid)
``full_shape``         u1 (M, B)     s^f, bit-packed; the noisy copy of a sample shares its s^f
``full_index``         i4 (N,)       row of ``full_shape`` for each sample
``label_class``        i2 (N,)       l^c, index into ``meta["classes"]``
``label_instance``     i4 (N,)       l^i, index into ``meta["instances"]`` (train models), -1 for test
``label_viewpoint``    i2 (N,)       l^v in [0, views)
``label_translation``  i2 (N,)       l^t in [0, n_translations), see :func:`vfe.voxel.translation_offset`
``noisy``              ?  (N,)       True for the noisy copy of a sample
``split``              u1 (N,)       0 = train, 1 = test
``model_index``        i4 (N,)       index into ``meta["models"]``
``meta``               str ()        JSON: grid, views, classes, models, instances, source, config
=====================  ============  ==========================================================

B = G³ / 8. Grid axes are (x, y, z) of the grid frame documented in :mod:`vfe.voxel`.

Grids are stored *untranslated*; :meth:`VoxelDataset.single_views` and :meth:`VoxelDataset.full_shapes`
apply each sample's translation label l^t (``meta["translation_max"]`` = k voxels) when they unpack,
so a noisy copy and its clean twin share one stored s^f, and a training loop may redraw l^t.
"""

from __future__ import annotations

import glob
import json
import os
import time
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vfe.fileio import atomic_path

try:
    import fcntl
except ImportError:  # Windows: stale temporary files are told by age alone
    fcntl = None

FORMAT_VERSION = 1
SPLITS = ("train", "test")

_ARRAYS = {
    "single_view": np.uint8,
    "full_shape": np.uint8,
    "full_index": np.int32,
    "label_class": np.int16,
    "label_instance": np.int32,
    "label_viewpoint": np.int16,
    "label_translation": np.int16,
    "noisy": np.bool_,
    "split": np.uint8,
    "model_index": np.int32,
}
_PER_SAMPLE = [k for k in _ARRAYS if k not in ("full_shape",)]


def pack_grids(grids: np.ndarray) -> np.ndarray:
    """(N, G, G, G) bool -> (N, G³/8) uint8."""
    grids = np.asarray(grids, dtype=bool)
    return np.packbits(grids.reshape(len(grids), -1), axis=1)


def unpack_grids(packed: np.ndarray, grid: int) -> np.ndarray:
    """(N, G³/8) uint8 -> (N, G, G, G) bool."""
    n = len(packed)
    return np.unpackbits(packed, axis=1, count=grid**3).reshape(n, grid, grid, grid).view(bool)


_POPCOUNT = np.array([bin(i).count("1") for i in range(256)], np.int64)  # np.bitwise_count needs numpy 2


def _mean_occupied(packed: np.ndarray, rows: np.ndarray, chunk: int = 4096) -> float:
    """Mean number of occupied voxels of the packed grids ``packed[rows]`` (in chunks: bounded memory)."""
    total = 0
    for i in range(0, len(rows), chunk):
        total += int(_POPCOUNT[packed[rows[i:i + chunk]]].sum())
    return round(total / max(1, len(rows)), 1)


#: Suffix of the temporary file :func:`atomic_save_npz` writes beside its target.
TEMP_SUFFIX = ".tmp.npz"
#: A writer holds an advisory lock (``flock``) on its temporary file; one that is unlocked and this
#: old (seconds) is a leftover of a killed writer. Without ``fcntl`` (Windows) age alone decides.
STALE_TEMP_AGE_S = 5.0 if fcntl is not None else 60.0


class DatasetFileError(ValueError):
    """A dataset file is missing arrays, truncated or corrupt; the message names it and says to rebuild."""


def _try_lock(fh, blocking: bool = False) -> bool:
    if fcntl is None:
        return True
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
    except OSError:
        return False
    return True


def atomic_save_npz(path: str | os.PathLike, **arrays) -> None:
    """Write ``arrays`` to ``path`` atomically (:func:`vfe.fileio.atomic_path`): an exception,
    KeyboardInterrupt included, removes the temporary file; one left by a SIGKILL is removed by
    :func:`remove_stale_temps` at the next write of the same target. The temporary file is locked
    while it is written, so that a cleaner never takes a live writer's file for a leftover."""
    with atomic_path(path, suffix=TEMP_SUFFIX) as tmp:
        with open(tmp, "r+b") as fh:
            _try_lock(fh, blocking=True)
            np.savez(fh, **arrays)


def remove_stale_temps(folder: str | os.PathLike, name: str | None = None,
                       min_age_s: float = STALE_TEMP_AGE_S) -> list[Path]:
    """Delete the hidden temporary files ``.NAME.*.tmp.npz`` that an interrupted
    :func:`atomic_save_npz` of ``folder/NAME`` (any name if ``name`` is None) left behind: those no
    writer holds locked and not modified for ``min_age_s`` seconds. Returns them."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    pattern = f".{glob.escape(name) if name is not None else '*'}.*{TEMP_SUFFIX}"
    now = time.time()
    removed = []
    for tmp in folder.glob(pattern):
        try:
            if not tmp.is_file() or tmp.is_symlink() or now - tmp.stat().st_mtime < min_age_s:
                continue
            with open(tmp, "rb") as fh:
                if not _try_lock(fh):
                    continue  # a live writer has it
                tmp.unlink()
            removed.append(tmp)
        except OSError:  # vanished meanwhile (its writer finished) or not ours to delete
            continue
    return removed


@dataclass
class VoxelDataset:
    """Samples (s°, s^f, labels) of one dataset file. See the module docstring for the fields."""

    single_view: np.ndarray
    full_shape: np.ndarray
    full_index: np.ndarray
    label_class: np.ndarray
    label_instance: np.ndarray
    label_viewpoint: np.ndarray
    label_translation: np.ndarray
    noisy: np.ndarray
    split: np.ndarray
    model_index: np.ndarray
    meta: dict = field(default_factory=dict)

    # -- properties -------------------------------------------------------------------------------
    @property
    def grid(self) -> int:
        return int(self.meta["grid"])

    @property
    def classes(self) -> list[str]:
        return list(self.meta["classes"])

    @property
    def views(self) -> int:
        return int(self.meta["views"])

    @property
    def n_translations(self) -> int:
        return int(self.meta["n_translations"])

    @property
    def frame_scale(self) -> str:
        """The grid frame's voxel size rule the file was built with (:mod:`vfe.voxel`; files from before
        the option are "extent")."""
        return str(self.meta.get("frame_scale") or "extent")

    @property
    def pad(self) -> int:
        """The grid frame's margin in voxels the file was built with (its ``build_config``; files without
        one: :data:`vfe.voxel.DEFAULT_PAD`)."""
        from vfe.voxel import DEFAULT_PAD

        return int((self.meta.get("build_config") or {}).get("pad", DEFAULT_PAD))

    @property
    def translation_max(self) -> int:
        return int(self.meta.get("translation_max", 0))

    @property
    def n_instances(self) -> int:
        return len(self.meta["instances"])

    def __len__(self) -> int:
        return len(self.label_class)

    # -- access -----------------------------------------------------------------------------------
    def indices(self, split: str) -> np.ndarray:
        """Sample indices of ``split`` ("train" or "test")."""
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        return np.flatnonzero(self.split == SPLITS.index(split))

    def single_views(self, idx, translation=None) -> np.ndarray:
        """(n, G, G, G) bool single views s° of samples ``idx``, shifted by their translation labels
        (or by ``translation``, an (n,) array of labels that replaces the stored ones)."""
        idx = np.atleast_1d(np.asarray(idx))
        return self._translated(unpack_grids(self.single_view[idx], self.grid), idx, translation)

    def full_shapes(self, idx, translation=None) -> np.ndarray:
        """(n, G, G, G) bool full shapes s^f of samples ``idx``, shifted like :meth:`single_views`."""
        idx = np.atleast_1d(np.asarray(idx))
        return self._translated(unpack_grids(self.full_shape[self.full_index[idx]], self.grid), idx, translation)

    def stretched(self, idx, rng: np.random.Generator, max_stretch: float, translation=None,
                  shapes: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
        """Single views and (``shapes``) full shapes of samples ``idx``, each sample stretched by
        per-axis factors from :func:`vfe.voxel.stretch_factors` (``max_stretch``, drawn from ``rng``;
        s° and s^f by the same factors) before its translation (as :meth:`single_views`): training
        augmentation for objects of other proportions. Returns (views, shapes or None). Only for
        files in the ``extent`` frame, the one whose largest extent the stretch keeps and whose front
        face (x = pad) it anchors to."""
        from vfe.voxel import stretch_factors, stretch_grids

        if self.frame_scale != "extent":
            raise ValueError(f"stretched samples need a dataset in the 'extent' frame (the view's largest extent "
                             f"fills the grid); this one was built with frame_scale {self.frame_scale!r}")
        idx = np.atleast_1d(np.asarray(idx))
        pad = self.pad
        views = unpack_grids(self.single_view[idx], self.grid)
        factors = stretch_factors(views, rng, max_stretch)
        views = self._translated(stretch_grids(views, factors, pad), idx, translation)
        if not shapes:
            return views, None
        full = stretch_grids(unpack_grids(self.full_shape[self.full_index[idx]], self.grid), factors, pad)
        return views, self._translated(full, idx, translation)

    def _translated(self, grids, idx, translation):
        from vfe.voxel import translate

        k = self.translation_max
        if k == 0:
            return grids
        labels = self.label_translation[idx] if translation is None else np.asarray(translation)
        return translate(grids, labels, k)

    def labels(self, idx) -> dict[str, np.ndarray]:
        """Labels of samples ``idx``: class, instance, viewpoint, translation."""
        return {
            "class": self.label_class[idx].astype(np.int64),
            "instance": self.label_instance[idx].astype(np.int64),
            "viewpoint": self.label_viewpoint[idx].astype(np.int64),
            "translation": self.label_translation[idx].astype(np.int64),
        }

    def summary(self) -> dict:
        out = {
            "source": self.meta.get("source"),
            "grid": self.grid,
            "views": self.views,
            "classes": len(self.classes),
            "models": len(self.meta["models"]),
            "samples": len(self),
        }
        image = (self.meta.get("build_config") or {}).get("image_size")
        if image is not None:
            out["image_size"] = image
        for s in SPLITS:
            idx = self.indices(s)
            out[f"{s}_samples"] = int(len(idx))
            out[f"{s}_models"] = int(len(np.unique(self.model_index[idx])))
            clean = idx[~self.noisy[idx]]
            if len(clean):  # how dense the single views are (e.g. the depth image size's effect)
                out[f"{s}_mean_occupied_voxels_single_view"] = _mean_occupied(self.single_view, clean)
        if len(self.full_shape):
            out["mean_occupied_voxels_full_shape"] = _mean_occupied(self.full_shape, np.arange(len(self.full_shape)))
        return out

    # -- I/O --------------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike) -> list[Path]:
        """Atomic write of the whole dataset to ``path`` (.npz). Leftover temporary files of an
        earlier, killed write of ``path`` are removed first; returns them."""
        self.validate("<in memory>")
        path = Path(path)
        stale = remove_stale_temps(path.parent, path.name)
        meta = dict(self.meta, format_version=FORMAT_VERSION)
        arrays = {k: np.asarray(getattr(self, k), dtype=t) for k, t in _ARRAYS.items()}
        atomic_save_npz(path, meta=np.array(json.dumps(meta)), **arrays)
        return stale

    @classmethod
    def load(cls, path: str | os.PathLike) -> VoxelDataset:
        """Read a dataset file. A missing file is ``FileNotFoundError``; a truncated or corrupt one,
        or one that lacks arrays, is :class:`DatasetFileError` (a ``ValueError``); both name the file."""
        path = Path(path)
        rebuild = f"rebuild it with `python -m vfe.data build --out {path}`"
        if not path.is_file():
            raise FileNotFoundError(f"dataset file {path} does not exist; build one with "
                                    f"`python -m vfe.data build --out {path}`")
        try:
            with np.load(path, allow_pickle=False) as z:
                missing = [k for k in list(_ARRAYS) + ["meta"] if k not in z.files]
                if missing:
                    raise DatasetFileError(f"dataset file {path} lacks the arrays {missing}: it is not a "
                                           f"complete VFE dataset; {rebuild}")
                meta = json.loads(str(z["meta"]))
                arrays = {k: z[k] for k in _ARRAYS}
        except DatasetFileError:
            raise
        except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as err:
            raise DatasetFileError(f"dataset file {path} is truncated or corrupt, not a readable VFE "
                                   f"dataset (.npz) ({type(err).__name__}: {err}); {rebuild}") from err
        if not isinstance(meta, dict):
            raise DatasetFileError(f"dataset file {path}: its meta is not a JSON object; {rebuild}")
        if meta.get("format_version") != FORMAT_VERSION:
            raise DatasetFileError(f"dataset file {path} has format_version {meta.get('format_version')!r}, "
                                   f"expected {FORMAT_VERSION}; {rebuild}")
        ds = cls(meta=meta, **arrays)
        ds.validate(str(path))
        return ds

    def validate(self, where: str) -> None:
        """Raise :class:`DatasetFileError` naming ``where`` unless meta and arrays are consistent."""
        for key in ("grid", "views", "n_translations", "classes", "models", "instances"):
            if key not in self.meta:
                raise DatasetFileError(f"dataset {where}: meta lacks {key!r}")
        n = len(self.label_class)
        for k in _PER_SAMPLE:
            if len(getattr(self, k)) != n:
                raise DatasetFileError(f"dataset {where}: {k} has {len(getattr(self, k))} rows, expected {n}")
        nbytes = self.grid**3 // 8
        for k in ("single_view", "full_shape"):
            a = getattr(self, k)
            if a.ndim != 2 or a.shape[1] != nbytes:
                raise DatasetFileError(f"dataset {where}: {k} has shape {a.shape}, expected (*, {nbytes}) "
                                       f"for a {self.grid}³ grid")
        if n and (self.full_index.min() < 0 or self.full_index.max() >= len(self.full_shape)):
            raise DatasetFileError(f"dataset {where}: full_index out of range [0, {len(self.full_shape)})")
