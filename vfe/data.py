"""Dataset builder: meshes -> (single view s°, full shape s^f, labels) samples, and its CLI.

::

    python -m vfe.data build --source procedural --views 12 --out data/procedural_12v.npz
    python -m vfe.data build --source modelnet --root ModelNet10 --views 12 --out data/modelnet10_12v.npz
    python -m vfe.data summary data/procedural_12v.npz
    python -m vfe.data picture --source procedural --out docs/views.png

For every model and each of V viewpoints (camera azimuth 2πv/V around the object, fixed elevation),
the object is rendered to a depth image with PyBullet (:mod:`vfe.render`), its pixels are turned into
s° by :func:`vfe.voxel.single_view` (the function the environment calls too) and the mesh's dense
surface samples into s^f in the same grid frame. Augmentation as the paper: a random translation
label l^t per sample (applied when grids are unpacked, see :mod:`vfe.dataset`), and a noisy copy of
every sample (:func:`vfe.voxel.add_voxel_noise`); no flipping, which would change instance and
viewpoint.

Work is spread over worker processes (one PyBullet client each); each model's samples are cached
in ``--cache-dir`` under a key of everything that determines them (the SHA-256 of the mesh file,
every build option, the code version), so a rebuild only does what changed; an unusable cache entry
(truncated, bad CRC, other arrays) is logged with its path and rebuilt. Meshes of any size render:
one above PyBullet's per-shape cap is drawn in pieces (:func:`vfe.render.create_visual_mesh`), the
same triangles. ``--split`` builds one official split (a root with only ``test/`` folders).

Errors: build options are checked before any mesh is read (:class:`BuildConfigError` naming the
option); a bad mesh stops the build naming the file, or is logged and skipped with ``--skip-bad``.
The output is written atomically; temporary files of a killed write are removed by the next build
of the same output, and SIGTERM / SIGHUP of the CLI clean up like Ctrl-C.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import logging
import math
import multiprocessing as mp
import os
import signal
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from vfe.camera import Camera, backproject, look_at
from vfe.catalogue import MODELNET10_CLASSES
from vfe.dataset import VoxelDataset, atomic_save_npz, pack_grids, remove_stale_temps
from vfe.meshes import MeshItem
from vfe.voxel import (
    DEFAULT_GRID,
    DEFAULT_PAD,
    DEFAULT_SCALE,
    EmptyViewError,
    SingleView,
    add_voxel_noise,
    canonical_frame,
    footprint_diameter,
    full_shape,
    n_translations,
    occupancy,
    parse_scale,
    sample_surface,
    single_view,
)

log = logging.getLogger("vfe.data")

#: Bump when the samples a given configuration produces change (invalidates the cache).
BUILD_VERSION = 2  # 2: sub-pixel back-projection of sparse views (vfe.voxel, "The sampling density")


class BuildConfigError(ValueError):
    """A build option is out of range; ``field`` names the :class:`BuildConfig` field."""

    def __init__(self, field: str, message: str):
        super().__init__(message)
        self.field = field


@dataclass(frozen=True)
class BuildConfig:
    """Everything that determines the samples of a model (all of it goes into the cache key)."""

    views: int = 12
    grid: int = DEFAULT_GRID
    pad: int = DEFAULT_PAD
    elevation_deg: float = 15.0  # camera elevation above the object's bounding-box centre
    image_size: int = 64  # square depth image, pixels
    fov_deg: float = 60.0
    fit: float = 1.1  # camera distance = fit * bounding radius / tan(fov / 2)
    translation_max: int = 2  # l^t: shifts of -k..k voxels in x and y
    noisy_copy: bool = True
    noise_drop: float = 0.15
    noise_spawn: float = 0.05
    surface_samples: int = 100_000
    seed: int = 0
    # the grid frame's voxel size rule (vfe.voxel: extent, footprint[:A]); "canonical" places s° and s^f
    # in the whole object's frame (vfe.voxel.canonical_frame): a privileged frame for the
    # representation study only (a single view does not give it; the env cannot use it)
    frame_scale: str = DEFAULT_SCALE

    def __post_init__(self):
        def bad(field: str, expected: str):
            raise BuildConfigError(field, f"{field} must be {expected}, got {getattr(self, field)!r}")

        for name in ("views", "grid", "pad", "image_size", "translation_max", "surface_samples", "seed"):
            if isinstance(getattr(self, name), bool) or not isinstance(getattr(self, name), (int, np.integer)):
                bad(name, "an integer")
        if self.views not in (12, 24) and not 1 <= self.views <= 360:
            bad("views", "12 or 24 (or 1..360)")
        if self.grid < 8 or self.grid % 8 or self.grid > 256:
            bad("grid", "a multiple of 8 in [8, 256]")
        if not 0 <= self.pad < self.grid // 2:
            bad("pad", f"in [0, grid/2 = {self.grid // 2})")
        if not 8 <= self.image_size <= 2048:
            bad("image_size", "in [8, 2048] pixels")
        if not -90.0 < self.elevation_deg < 90.0:  # math.isfinite is implied
            bad("elevation_deg", "in (-90, 90) degrees")
        if not 0.0 < self.fov_deg < 180.0:
            bad("fov_deg", "in (0, 180) degrees")
        if not (math.isfinite(self.fit) and self.fit > 0):
            bad("fit", "a finite number > 0")
        if not 0 <= self.translation_max <= self.pad:
            bad("translation_max", f"in [0, pad = {self.pad}] voxels")
        for name in ("noise_drop", "noise_spawn"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                bad(name, "a probability in [0, 1]")
        if self.surface_samples < 1:
            bad("surface_samples", ">= 1")
        if self.seed < 0:
            bad("seed", ">= 0")
        try:
            if self.frame_scale != "canonical":
                parse_scale(self.frame_scale)
        except ValueError as err:
            raise BuildConfigError("frame_scale", str(err)) from None

    @property
    def camera(self) -> Camera:
        return Camera(self.image_size, self.image_size, self.fov_deg, near=0.02, far=50.0)


def view_poses(mesh, cfg: BuildConfig) -> list[np.ndarray]:
    """OpenCV camera poses of the V viewpoints around ``mesh`` (object frame, at the origin).

    View v puts the camera at azimuth 2πv/V (counter-clockwise from +x), at ``elevation_deg`` above
    the bounding-box centre, far enough that the bounding sphere fits the field of view.
    """
    lo, hi = mesh.bounds
    centre = 0.5 * (lo + hi)
    radius = 0.5 * float(np.linalg.norm(hi - lo))
    dist = cfg.fit * radius / math.tan(math.radians(cfg.fov_deg) / 2)
    el = math.radians(cfg.elevation_deg)
    poses = []
    for v in range(cfg.views):
        az = 2 * math.pi * v / cfg.views
        eye = centre + dist * np.array([math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el)])
        poses.append(look_at(eye, centre))
    return poses


def model_seed(cfg_seed: int, name: str) -> np.random.SeedSequence:
    digest = hashlib.sha256(name.encode()).digest()
    return np.random.SeedSequence([cfg_seed, int.from_bytes(digest[:8], "little")])


def render_model(item: MeshItem, cfg: BuildConfig, renderer) -> dict:
    """All samples of one model: the V views, each with its noisy copy (if enabled).

    Returns packed arrays: ``single_view`` (S, B), ``full_shape`` (V, B), per-sample ``viewpoint``,
    ``translation``, ``noisy``, ``full_row`` (row in this model's full_shape), and the depth
    images are not kept.
    """
    rng = np.random.default_rng(model_seed(cfg.seed, f"{item.source}/{item.class_name}/{item.name}"))
    mesh = item.load()
    surface = sample_surface(mesh, cfg.surface_samples, seed=int(rng.integers(2**31)))
    camera = cfg.camera
    canonical = cfg.frame_scale == "canonical"
    if canonical:  # E of the canonical frame: the same in every view
        extent = max(float(np.ptp(surface[:, 2])), footprint_diameter(surface[:, :2]))
    scale = DEFAULT_SCALE if canonical else cfg.frame_scale
    body = renderer.add(mesh)
    sv, fs, vp, noisy, full_row = [], [], [], [], []
    try:
        for v, pose in enumerate(view_poses(mesh, cfg)):
            depth, seg = renderer.render(camera, pose)
            try:
                view = single_view(depth, seg == body, camera, pose, grid=cfg.grid, pad=cfg.pad, scale=scale)
            except EmptyViewError as err:
                log.warning("%s view %d skipped: %s", item.name, v, err)
                continue
            if canonical:  # the study's privileged frame: s° and s^f placed in the whole object's frame
                frame = canonical_frame(surface, pose[:3, 3], grid=cfg.grid, pad=cfg.pad, extent=extent)
                pts = backproject(depth, camera, pose, seg == body)
                view = SingleView(grid=occupancy(frame.world_to_grid(pts), cfg.grid), frame=frame,
                                  n_points=view.n_points, centroid=view.centroid)
            fs.append(full_shape(surface, view.frame))
            copies = [(view.grid, False)]
            if cfg.noisy_copy:
                copies.append((add_voxel_noise(view.grid, rng, cfg.noise_drop, cfg.noise_spawn), True))
            for grid, is_noisy in copies:
                sv.append(grid)
                vp.append(v)
                noisy.append(is_noisy)
                full_row.append(len(fs) - 1)
    finally:
        renderer.remove(body)
    if not sv:
        raise EmptyViewError(f"{item.path or item.name}: no view of the model had enough pixels")
    n = len(sv)
    return {
        "single_view": pack_grids(np.stack(sv)),
        "full_shape": pack_grids(np.stack(fs)),
        "viewpoint": np.asarray(vp, np.int16),
        "noisy": np.asarray(noisy, bool),
        "full_row": np.asarray(full_row, np.int32),
        "translation": rng.integers(0, n_translations(cfg.translation_max), n).astype(np.int16),
    }


# -- worker processes and cache ----------------------------------------------------------------------
_RENDERER = None
#: Models a worker process renders before it is replaced by a fresh one (see :func:`build_dataset`).
MODELS_PER_WORKER = 64


#: Thread-count variables a worker's BLAS / OpenMP read when they load (one worker per core).
_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@contextlib.contextmanager
def _single_threaded_children():
    """Processes started inside get single-threaded BLAS (unless the user set the variables): a
    threaded OpenBLAS on the (100k, 3) @ (3, 3) products of :func:`vfe.voxel.full_shape` is tens of
    times slower than one thread when the cores are busy, as they are with one worker per core."""
    added = [k for k in _THREAD_VARS if k not in os.environ]
    for k in added:
        os.environ[k] = "1"
    try:
        yield
    finally:
        for k in added:
            os.environ.pop(k, None)


def _init_worker():
    """The process's one renderer (created once: a second build in the same process reuses it)."""
    global _RENDERER
    from vfe.render import DepthRenderer

    if _RENDERER is not None and _RENDERER.client is not None:
        return

    _RENDERER = DepthRenderer()


def cache_key(item: MeshItem, cfg: BuildConfig) -> str:
    """The cache entry name of ``item``'s samples under ``cfg``: a hash of the mesh's content (see
    :meth:`MeshItem.cache_key`), every build option and :data:`BUILD_VERSION`. Raises ``OSError`` for
    a mesh file that cannot be read (missing, a dangling symbolic link, a link loop)."""
    blob = json.dumps({"item": item.cache_key(), "cfg": asdict(cfg), "v": BUILD_VERSION}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:32]


#: The arrays of one cache entry (:func:`render_model`'s output).
CACHE_ARRAYS = ("single_view", "full_shape", "viewpoint", "noisy", "full_row", "translation")


def check_entry(out: dict, cfg: BuildConfig) -> None:
    """Raise ``ValueError`` unless ``out`` holds exactly what :func:`render_model` returns for ``cfg``
    (keys, dtypes, shapes, row references), so a damaged or foreign cache entry is never used."""
    keys = sorted(out)
    if keys != sorted(CACHE_ARRAYS):
        raise ValueError(f"has the arrays {keys}, expected {sorted(CACHE_ARRAYS)}")
    nbytes = cfg.grid**3 // 8
    n, m = len(out["single_view"]), len(out["full_shape"])
    for k in ("single_view", "full_shape"):
        a = out[k]
        if a.dtype != np.uint8 or a.ndim != 2 or a.shape[1] != nbytes:
            raise ValueError(f"{k} is {a.dtype} {a.shape}, expected uint8 (*, {nbytes})")
    for k in ("viewpoint", "noisy", "full_row", "translation"):
        if out[k].shape != (n,):
            raise ValueError(f"{k} has shape {out[k].shape}, expected ({n},)")
    if n == 0 or out["full_row"].min() < 0 or out["full_row"].max() >= m:
        raise ValueError(f"full_row outside [0, {m}) or no samples")


def read_cache_entry(path: Path, cfg: BuildConfig) -> tuple[dict | None, str | None]:
    """``(samples, None)`` from a usable cache entry; ``(None, why)`` for a missing one, or for an
    unusable one (truncated, bad CRC, wrong arrays), which is then deleted so that it is rebuilt."""
    if not path.is_file():
        return None, None
    try:
        with np.load(path, allow_pickle=False) as z:
            out = {k: z[k] for k in z.files}
        check_entry(out, cfg)
    except Exception as err:  # noqa: BLE001 - whatever is wrong with the entry, the cure is a rebuild
        path.unlink(missing_ok=True)
        return None, f"cache entry {path} is unusable ({type(err).__name__}: {err}); rebuilt it"
    return out, None


def _unreadable(item: MeshItem, err: OSError) -> str:
    if item.path is None:
        return f"{item.name}: {type(err).__name__}: {err}"
    from vfe.meshes.modelnet import unreadable

    return unreadable(item.path, err)


def _work(args):
    """One model in a worker: ``(index, samples or None, cache hit, error or None, notes to log)``."""
    index, item, cfg, cache_dir = args
    notes: list[str] = []
    path = None
    if cache_dir:
        try:
            path = Path(cache_dir) / f"{cache_key(item, cfg)}.npz"  # reads (hashes) the mesh file
        except OSError as err:
            return index, None, False, _unreadable(item, err), notes
        out, why = read_cache_entry(path, cfg)
        if why:
            notes.append(why)
        if out is not None:
            return index, out, True, None, notes
    try:
        out = render_model(item, cfg, _RENDERER)
    except OSError as err:
        return index, None, False, _unreadable(item, err), notes
    except Exception as err:  # noqa: BLE001 - reported with the file name by the parent
        where = str(item.path or item.name)
        what = str(err) if str(err).startswith(where) else f"{where}: {type(err).__name__}: {err}"
        return index, None, False, what, notes
    if path is not None:
        atomic_save_npz(path, **out)
    return index, out, False, None, notes


def default_cache_dir() -> Path:
    return Path(os.environ.get("VFE_CACHE", Path.home() / ".cache" / "vfe" / "samples"))


def build_dataset(items: list[MeshItem], cfg: BuildConfig, workers: int | None = None,
                  cache_dir: str | Path | None = None, on_error: str = "raise", progress: bool = True,
                  source: str = "", extra_meta: dict | None = None) -> VoxelDataset:
    """Render, voxelize and assemble the samples of ``items`` into a :class:`VoxelDataset`.

    Args:
        items: the models (any mix of splits); train models get instance labels in this order.
        workers: processes (default: all cores); 0 renders in this process.
        cache_dir: per-model cache (None = no cache).
        on_error: "raise" stops at the first bad file (named in the error); "skip" logs and skips it.
    """
    from tqdm import tqdm

    if on_error not in ("raise", "skip"):
        raise ValueError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
    if not items:
        raise ValueError("build_dataset: no models given")
    workers = (os.cpu_count() or 1) if workers is None else workers
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 0:
        raise ValueError(f"workers must be an integer >= 0 (0 = render in this process), got {workers!r}")
    cache_dir = str(cache_dir) if cache_dir else None
    if cache_dir:
        for stale in remove_stale_temps(cache_dir):
            log.warning("removed %s, a cache entry left half-written by an interrupted build", stale)
    jobs = [(i, it, cfg, cache_dir) for i, it in enumerate(items)]
    results: dict[int, dict] = {}
    hits = 0
    bar = tqdm(total=len(jobs), desc="models", unit="model", disable=not progress, file=sys.stderr)

    def take(res):
        nonlocal hits
        index, out, hit, err, notes = res
        for note in notes:
            log.warning("%s", note)
        if err is not None:
            if on_error == "raise":
                raise RuntimeError(f"building the dataset failed on {err}")
            log.warning("skipping %s", err)
        else:
            results[index] = out
            hits += hit
        bar.update(1)

    try:
        if workers == 0:
            _init_worker()
            for job in jobs:
                take(_work(job))
        else:
            ctx = mp.get_context("spawn")  # a fresh interpreter per worker: PyBullet and torch dislike fork
            # PyBullet keeps every visual shape until its process ends (disconnecting frees nothing),
            # so workers are replaced after a bounded number of models: memory stays flat on a full ModelNet.
            with _single_threaded_children(), \
                    ctx.Pool(workers, initializer=_init_worker, maxtasksperchild=MODELS_PER_WORKER) as pool:
                for res in pool.imap_unordered(_work, jobs, chunksize=1):
                    take(res)
    finally:
        bar.close()  # before any error message, so that the message is the last line
    if not results:
        raise RuntimeError("no model produced any sample")

    classes = sorted({it.class_name for it in items}, key=lambda c: (c not in MODELNET10_CLASSES,
                     MODELNET10_CLASSES.index(c) if c in MODELNET10_CLASSES else 0, c))
    kept = [i for i in range(len(items)) if i in results]
    train_models = [i for i in kept if items[i].split == "train"]
    instance_of = {i: n for n, i in enumerate(train_models)}
    cols = {k: [] for k in ("single_view", "full_shape", "full_index", "label_class", "label_instance",
                            "label_viewpoint", "label_translation", "noisy", "split", "model_index")}
    n_full = 0
    for m, i in enumerate(kept):
        out, it = results[i], items[i]
        s = len(out["viewpoint"])
        cols["single_view"].append(out["single_view"])
        cols["full_shape"].append(out["full_shape"])
        cols["full_index"].append(out["full_row"] + n_full)
        n_full += len(out["full_shape"])
        cols["label_class"].append(np.full(s, classes.index(it.class_name), np.int16))
        cols["label_instance"].append(np.full(s, instance_of.get(i, -1), np.int32))
        cols["label_viewpoint"].append(out["viewpoint"])
        cols["label_translation"].append(out["translation"])
        cols["noisy"].append(out["noisy"])
        cols["split"].append(np.full(s, 0 if it.split == "train" else 1, np.uint8))
        cols["model_index"].append(np.full(s, m, np.int32))
    arrays = {k: np.concatenate(v) for k, v in cols.items()}
    meta = {
        "source": source,
        "grid": cfg.grid,
        "views": cfg.views,
        "translation_max": cfg.translation_max,
        "n_translations": n_translations(cfg.translation_max),
        "frame_scale": cfg.frame_scale,
        "classes": classes,
        "models": [f"{items[i].class_name}/{items[i].split}/{items[i].name}" for i in kept],
        "instances": [items[i].name for i in train_models],
        "build_config": asdict(cfg),
        "build_version": BUILD_VERSION,
        "skipped_models": len(items) - len(kept),
        "cache_hits": hits,
        **(extra_meta or {}),
    }
    return VoxelDataset(meta=meta, **arrays)


# -- mesh selection ----------------------------------------------------------------------------------
#: ``--split`` choices: one official split, or both.
SPLIT_CHOICES = {"train": ("train",), "test": ("test",), "all": ("train", "test")}


def select_items(source: str, root: str | None = None, select: dict | None = None, classes=None,
                 n_per_class: int = 120, test_per_class: int = 20, seed: int = 0,
                 on_error: str = "raise", split: str = "all") -> list[MeshItem]:
    """The models to build: every item of ``source`` in ``split`` ("train", "test" or "all").

    For ModelNet, ``split`` picks the ``<class>/<split>/`` folders that are read, so a root with only
    ``test/`` folders builds with ``split="test"``, with or without a MANIFEST.tsv ``select``ion.
    """
    if split not in SPLIT_CHOICES:
        raise ValueError(f"split must be one of {sorted(SPLIT_CHOICES)}, got {split!r}")
    splits = SPLIT_CHOICES[split]
    if source == "procedural":
        from vfe.meshes.procedural import items as procedural_items

        kw = {} if classes is None else {"classes": tuple(classes)}
        out = procedural_items(n_per_class=n_per_class, test_per_class=test_per_class, seed=seed, **kw)
        out = [it for it in out if it.split in splits]
        if not out:
            raise ValueError(f"no procedural models in split {split!r} (test_per_class={test_per_class})")
        return out
    if source == "modelnet":
        if not root:
            raise ValueError("--source modelnet needs --root DIR (a ModelNet10/40 folder in the official layout)")
        from vfe.meshes.modelnet import modelnet_items

        return modelnet_items(root, classes=classes, splits=splits, select=select, on_error=on_error)
    raise ValueError(f"--source must be 'procedural' or 'modelnet', got {source!r}")


def _parse_select(values: list[str]) -> dict:
    out = {}
    for v in values or []:
        if "=" not in v:
            raise ValueError(f"--select expects COLUMN=VALUE (e.g. subset=dev), got {v!r}")
        k, val = v.split("=", 1)
        out[k] = val
    return out


# -- picture --------------------------------------------------------------------------------------
def save_picture(items: list[MeshItem], cfg: BuildConfig, out: str | Path, view: int = 1) -> Path:
    """PNG: for each item, the depth image, the single-view grid and the full-shape grid."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vfe.render import DepthRenderer

    fig = plt.figure(figsize=(9, 3 * len(items)))
    with DepthRenderer() as r:
        for row, item in enumerate(items):
            mesh = item.load()
            pose = view_poses(mesh, cfg)[view % cfg.views]
            body = r.add(mesh)
            depth, seg = r.render(cfg.camera, pose)
            r.remove(body)
            sv = single_view(depth, seg == body, cfg.camera, pose, grid=cfg.grid, pad=cfg.pad,
                             scale=cfg.frame_scale)
            fs = full_shape(sample_surface(mesh, cfg.surface_samples, seed=0), sv.frame)
            ax = fig.add_subplot(len(items), 3, 3 * row + 1)
            shown = np.where(np.isfinite(depth), depth, np.nan)
            im = ax.imshow(shown, cmap="viridis")
            fig.colorbar(im, ax=ax, fraction=0.046, label="depth (m)")
            ax.set_title(f"{item.name}\ndepth image, view {view}", fontsize=9)
            ax.axis("off")
            for col, (grid, title, colour) in enumerate(
                [(sv.grid, f"single view s° ({int(sv.grid.sum())} voxels)", "tab:orange"),
                 (fs, f"full shape s^f ({int(fs.sum())} voxels)", "tab:blue")]):
                ax3 = fig.add_subplot(len(items), 3, 3 * row + 2 + col, projection="3d")
                ax3.voxels(grid, facecolors=colour, edgecolor="k", linewidth=0.1)
                ax3.view_init(elev=20, azim=-160)  # roughly from the camera (grid x points away from it)
                ax3.set_title(title, fontsize=9)
                ax3.set_xlabel("x, away from camera", fontsize=7)
                ax3.set_ylabel("y", fontsize=7)
                ax3.set_zlabel("z, up", fontsize=7)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=70)
    plt.close(fig)
    return out


# -- CLI ------------------------------------------------------------------------------------------
class UsageError(ValueError):
    """A command-line argument is wrong; the CLI prints it as one line and exits with 2."""


#: The flag of each :class:`BuildConfig` field the CLI sets (for error messages).
_FLAGS = {"views": "--views", "grid": "--grid", "elevation_deg": "--elevation", "image_size": "--image-size",
          "translation_max": "--translation-max", "seed": "--seed", "frame_scale": "--frame-scale"}


def _config_from_args(args) -> BuildConfig:
    try:
        return BuildConfig(views=args.views, grid=args.grid, elevation_deg=args.elevation,
                           image_size=args.image_size, translation_max=args.translation_max,
                           noisy_copy=not args.no_noisy_copy, seed=args.seed, frame_scale=args.frame_scale)
    except BuildConfigError as err:
        raise UsageError(f"{_FLAGS.get(err.field, err.field)}: {err}") from None


def _check_args(args) -> None:
    """Refuse nonsensical CLI values up front, naming the flag (before any mesh is touched)."""
    checks = [("n_per_class", "--n-per-class", 1), ("test_per_class", "--test-per-class", 0),
              ("workers", "--workers", 0), ("n", "--n", 1)]
    for attr, flag, low in checks:
        value = getattr(args, attr, None)
        if value is not None and value < low:
            raise UsageError(f"{flag} must be >= {low}, got {value}")
    if args.source == "modelnet" and not args.root:
        raise UsageError("--source modelnet needs --root DIR (a ModelNet10/40 folder in the official layout)")
    if args.root and not Path(args.root).is_dir():
        raise UsageError(f"--root {args.root} does not exist or is not a folder; expected "
                         f"<root>/<class>/{{train,test}}/<class>_NNNN.off")
    if args.cmd == "build" and Path(args.out).is_dir():
        raise UsageError(f"--out {args.out} is a folder; expected a .npz file path")


@contextlib.contextmanager
def _terminate_as_exit():
    """Turn SIGTERM / SIGHUP into ``SystemExit(128 + signum)`` while the CLI runs, so the cleanup of
    an atomic write (its ``finally``) runs instead of the process dying with a temporary file left."""
    def handler(signum, frame):
        raise SystemExit(128 + signum)

    installed = {}
    for name in ("SIGTERM", "SIGHUP"):
        sig = getattr(signal, name, None)
        if sig is None:
            continue
        try:
            installed[sig] = signal.signal(sig, handler)
        except ValueError:  # not the main thread: leave the signals alone
            break
    try:
        yield
    finally:
        for sig, old in installed.items():
            signal.signal(sig, old)


def _add_common(p: argparse.ArgumentParser):
    p.add_argument("--source", choices=["procedural", "modelnet"], default="procedural")
    p.add_argument("--root", help="ModelNet root (official layout) for --source modelnet")
    p.add_argument("--split", choices=sorted(SPLIT_CHOICES), default="all",
                   help="official split(s) to build: a root with only test/ folders needs --split test")
    p.add_argument("--select", action="append", metavar="COLUMN=VALUE",
                   help="keep ModelNet files whose MANIFEST.tsv row matches (repeatable), e.g. subset=dev")
    p.add_argument("--classes", nargs="+", help="restrict to these classes")
    p.add_argument("--views", type=int, default=12, help="viewpoints per model (12 or 24)")
    p.add_argument("--grid", type=int, default=DEFAULT_GRID)
    p.add_argument("--elevation", type=float, default=15.0, help="camera elevation in degrees")
    p.add_argument("--image-size", type=int, default=64)
    p.add_argument("--translation-max", type=int, default=2)
    p.add_argument("--no-noisy-copy", action="store_true")
    p.add_argument("--n-per-class", type=int, default=120, help="procedural: models per class")
    p.add_argument("--test-per-class", type=int, default=20, help="procedural: test models per class")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--frame-scale", default=DEFAULT_SCALE, metavar="SCALE",
                   help="grid frame voxel size rule (vfe.voxel): extent (default, the bundled checkpoints'), "
                        "footprint or footprint:A; canonical: the whole object's frame (a study of what the "
                        "single-view frame costs; no environment can use it)")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m vfe.data", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build", help="build a dataset file")
    _add_common(b)
    b.add_argument("--out", required=True, help="output .npz file (written atomically)")
    b.add_argument("--workers", type=int, default=None, help="worker processes (default: all cores; 0 = none)")
    b.add_argument("--cache-dir", default=None, help=f"per-model cache (default {default_cache_dir()})")
    b.add_argument("--no-cache", action="store_true")
    b.add_argument("--skip-bad", action="store_true",
                   help="log and skip unreadable meshes (and empty class folders) instead of failing")
    s = sub.add_parser("summary", help="print a dataset file's summary as JSON")
    s.add_argument("path")
    pic = sub.add_parser("picture", help="PNG of depth image, single view and full shape for a few models")
    _add_common(pic)
    pic.add_argument("--out", required=True)
    pic.add_argument("--n", type=int, default=4, help="models to show (one per class, cycling)")
    pic.add_argument("--view", type=int, default=1)
    return parser


def main(argv=None) -> int:
    """The CLI. Expected errors are one line on stderr: exit 2 for a wrong argument (bad value,
    missing root or file, unknown class), 1 for a failure on the data (a bad mesh without
    ``--skip-bad``, a corrupt dataset file, a write error)."""
    from vfe.dataset import DatasetFileError
    from vfe.meshes.modelnet import MeshFileError

    parser = _parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        with _terminate_as_exit():
            return _run(args)
    except (UsageError, FileNotFoundError, KeyError) as err:
        msg = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"{parser.prog} {args.cmd}: error: {msg}", file=sys.stderr)
        return 2
    except (DatasetFileError, MeshFileError, EmptyViewError, RuntimeError, OSError, ValueError) as err:
        print(f"{parser.prog} {args.cmd}: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{parser.prog} {args.cmd}: interrupted; the output was not written", file=sys.stderr)
        return 130


def _run(args) -> int:
    if args.cmd == "summary":
        print(json.dumps(VoxelDataset.load(args.path).summary(), indent=2))
        return 0
    _check_args(args)
    cfg = _config_from_args(args)
    on_error = "skip" if getattr(args, "skip_bad", False) else "raise"
    try:
        select = _parse_select(args.select)
        items = select_items(args.source, args.root, select, args.classes, args.n_per_class,
                             args.test_per_class, args.seed, on_error=on_error, split=args.split)
    except ValueError as err:
        raise UsageError(str(err)) from None
    if args.cmd == "picture":
        seen, chosen = set(), []
        for it in items:
            if it.split == "test" and it.class_name not in seen:
                seen.add(it.class_name)
                chosen.append(it)
        print(save_picture(chosen[: args.n], cfg, args.out, view=args.view))
        return 0
    out = Path(args.out)
    for stale in remove_stale_temps(out.parent, out.name):
        log.warning("removed %s, left behind by an interrupted write of %s", stale, out)
    cache = None if args.no_cache else (args.cache_dir or default_cache_dir())
    t0 = time.perf_counter()
    ds = build_dataset(items, cfg, workers=args.workers, cache_dir=cache, on_error=on_error,
                       source=args.source, extra_meta={"root": str(args.root) if args.root else None,
                                                       "select": select, "split": args.split})
    elapsed = time.perf_counter() - t0
    ds.save(out)
    summary = dict(ds.summary(), out=str(out), seconds=round(elapsed, 1),
                   cache_hits=ds.meta["cache_hits"], skipped_models=ds.meta["skipped_models"])
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
