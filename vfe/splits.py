"""The validation split: a seeded, class-stratified fraction of the *train* models, held out by object.

Every choice (loss weights, schedule, epochs, the checkpoint kept, the grid frame) is made on this
split; the test split is read once per reported run. The split depends only on the dataset's train
models, ``fraction`` and ``seed`` (not on the training seed), so a training run, ``vfe.evaluate
--split val`` and ``vfe.classifier`` all see the same held-out objects:

* models are grouped by class; in each class of n models, ``round(fraction · n)`` are held out (at
  least 1 where n ≥ 2, never all of them), drawn by ``numpy.random.default_rng([seed, c])`` for class
  index c, so adding a class does not reshuffle the others;
* a model's samples (all its views and their noisy copies) go to the same side.

A second held-out split, ``val_shift`` (:func:`shift_holdout_models`), holds out whole *shape
clusters* instead of a random draw: in each class, the models' full shapes are clustered by k-means
and clusters are held out until they hold ``fraction`` of the class. Almost none of its objects keeps
a near-copy in training (fewer than the test split's), and their nearest training shapes are of
another class about as often as the test objects' (docs/results/modelnet10_study.md, "Session 20");
``train_shift`` is the train split without them. The random ``val`` stays the default of every CLI.
"""

from __future__ import annotations

import warnings

import numpy as np

#: The defaults every CLI uses (``data.val_fraction`` / ``data.val_seed`` in the training config).
VAL_FRACTION = 0.1
VAL_SEED = 0
#: The names :func:`split_indices` accepts: the file's splits, and the train split cut in two.
SPLIT_NAMES = ("train", "val", "train_all", "test", "val_shift", "train_shift")
#: k-means clusters per class of the ``val_shift`` split
SHIFT_CLUSTERS = 10
#: a cluster is skipped if it would bring the held-out share above this multiple of the fraction
SHIFT_OVERSHOOT = 1.5
#: the full shapes are average-pooled by this factor per axis before clustering (32³ -> 8³)
SHIFT_POOL = 4


def holdout_count(n: int, fraction: float) -> int:
    """How many of a class's n ≥ 2 models a holdout of ``fraction`` takes: round(fraction · n), at
    least 1, never all n."""
    return min(n - 1, max(1, int(round(float(fraction) * n))))


def held_out_side(ds, held: np.ndarray, side: str) -> np.ndarray:
    """Train-split sample indices of the models in ``held`` (``side`` "held") or of the others
    ("rest"): every view and noisy copy of a model goes to the same side."""
    train = ds.indices("train")
    mask = np.isin(ds.model_index[train], held)
    return train[mask] if side == "held" else train[~mask]


def holdout_models(model_index: np.ndarray, label_class: np.ndarray, fraction: float = VAL_FRACTION,
                   seed: int = VAL_SEED) -> np.ndarray:
    """Sorted ids of the held-out models, from per-sample ``model_index`` and ``label_class`` (n,) of
    the train samples (several samples per model; a model must have one class)."""
    model_index = np.asarray(model_index)
    label_class = np.asarray(label_class)
    if model_index.shape != label_class.shape or model_index.ndim != 1:
        raise ValueError(f"model_index and label_class must be 1-d arrays of one length, got shapes "
                         f"{model_index.shape} and {label_class.shape}")
    if not (isinstance(fraction, (int, float)) and 0.0 <= float(fraction) < 1.0):
        raise ValueError(f"the validation fraction must be a number in [0, 1), got {fraction!r}")
    models, first = np.unique(model_index, return_index=True)
    cls = label_class[first]
    mixed = np.unique(np.stack([model_index, label_class], 1), axis=0)
    if len(mixed) != len(models):
        raise ValueError("a model's samples carry more than one class label; the dataset is inconsistent")
    held = []
    if fraction == 0:
        return np.array([], dtype=models.dtype)
    for c in np.unique(cls):
        group = models[cls == c]
        n = len(group)
        if n < 2:
            continue
        k = holdout_count(n, fraction)
        rng = np.random.default_rng([int(seed), int(c)])
        held.append(rng.choice(group, size=k, replace=False))
    return np.sort(np.concatenate(held)) if held else np.array([], dtype=models.dtype)


def shift_holdout_models(ds, fraction: float = VAL_FRACTION, seed: int = VAL_SEED,
                         clusters: int = SHIFT_CLUSTERS) -> np.ndarray:
    """Sorted ids of the ``val_shift`` models of a :class:`vfe.dataset.VoxelDataset`: per class c,
    the train models' full shapes (viewpoint 0, average-pooled ``SHIFT_POOL``× per axis)
    are clustered by ``scipy.cluster.vq.kmeans2`` (k-means++ seeded by ``default_rng([seed, c])``,
    ``min(clusters, the class's distinct shapes)`` clusters); the clusters are then held out whole, in an order drawn by
    ``default_rng([seed, c, 1])``, until they hold at least ``round(fraction · n)`` models; a cluster
    that would bring the count above ``SHIFT_OVERSHOOT`` × that, or empty the class, is skipped. The
    pass is greedy: a class can end below its target when the clusters left are all too large (sizes
    [5, 11, 11] for a target of 10: only the 5), and where every cluster is too large the smallest one
    is held out, whatever its size (never the whole class). On the 12-view ModelNet10 file every class
    lands within [target, 1.5 × target] (docs/results/modelnet10_study.md). The full shapes are those
    of the file: untranslated where it stores grids for on-the-fly translation (``translation_max`` >
    0), else as stored. Computed once per (dataset object, fraction, seed, clusters)."""
    if not (isinstance(fraction, (int, float)) and 0.0 < float(fraction) < 1.0):
        raise ValueError(f"the validation fraction must be a number in (0, 1), got {fraction!r}")
    if not (isinstance(clusters, int) and clusters >= 2):
        raise ValueError(f"clusters must be an integer >= 2, got {clusters!r}")
    key = (float(fraction), int(seed), clusters)
    cache = ds.__dict__.setdefault("_shift_holdout_cache", {})
    if key not in cache:
        cache[key] = _shift_holdout_models(ds, fraction, seed, clusters)
    return cache[key].copy()


def _shift_holdout_models(ds, fraction, seed, clusters) -> np.ndarray:
    from scipy.cluster.vq import kmeans2

    from vfe.dataset import unpack_grids

    g = int(ds.grid)
    if g % SHIFT_POOL:
        raise ValueError(f"the shift split pools the grid by {SHIFT_POOL}: grid {g} is not a multiple of it")
    train = ds.indices("train")
    first = train[(ds.label_viewpoint[train] == 0) & ~ds.noisy[train]]
    models, pos = np.unique(ds.model_index[first], return_index=True)
    if len(models) != len(np.unique(ds.model_index[train])):
        lacking = np.setdiff1d(np.unique(ds.model_index[train]), models)
        names = [str(ds.meta.get("models", {})[m]) if "models" in ds.meta else str(m) for m in lacking[:3]]
        raise ValueError(f"the shift split needs every train model's clean viewpoint-0 sample; {len(lacking)} "
                         f"lack one (e.g. {', '.join(names)})")
    first = first[pos]
    cls = ds.label_class[first]
    # a model's full shape, in its view-0 frame: the shape is the same object in every view's frame
    grids = unpack_grids(ds.full_shape[ds.full_index[first]], g)  # bool: 1 byte a voxel, not 4
    m = g // SHIFT_POOL
    feats = grids.reshape(len(grids), m, SHIFT_POOL, m, SHIFT_POOL, m, SHIFT_POOL).sum((2, 4, 6), dtype=np.float32)
    feats = feats.reshape(len(grids), -1) / np.float32(SHIFT_POOL**3)
    held = []
    for c in np.unique(cls):
        group = np.flatnonzero(cls == c)
        n = len(group)
        if n < 2:
            continue
        x = feats[group].astype(np.float64)
        k = min(int(clusters), len(np.unique(x, axis=0)))  # k-means++ needs k distinct shapes
        target = holdout_count(n, fraction)
        if k < 2:  # every shape of the class is the same: nothing to cluster, a seeded draw instead
            pick = np.random.default_rng([int(seed), int(c), 1]).choice(group, size=min(target, n - 1), replace=False)
            held.append(models[pick])
            continue
        with warnings.catch_warnings():  # an empty cluster is handled below (size 0: never taken)
            warnings.filterwarnings("ignore", message="One of the clusters is empty")
            _, lab = kmeans2(x, k, seed=np.random.default_rng([int(seed), int(c)]), minit="++")
        taken: list[np.ndarray] = []
        count = 0
        sizes = np.bincount(lab, minlength=k)
        for j in np.random.default_rng([int(seed), int(c), 1]).permutation(k):
            if sizes[j] == 0 or count + sizes[j] > SHIFT_OVERSHOOT * target or count + sizes[j] >= n:
                continue  # a cluster that would overshoot the share, or empty the class
            taken.append(group[lab == j])
            count += int(sizes[j])
            if count >= target:
                break
        if not taken:  # every cluster is too large: the smallest one that leaves the class non-empty
            fits = [j for j in np.argsort(sizes, kind="stable") if 0 < sizes[j] < n]
            taken = [group[lab == fits[0]]] if fits else []
        if taken:
            held.append(models[np.concatenate(taken)])
    return np.sort(np.concatenate(held)) if held else np.array([], dtype=models.dtype)


def split_names(data_cfg: dict | None) -> tuple[str, str]:
    """(the split a run trained on, the split it held out) for a run's ``data`` config section:
    ("train_shift", "val_shift") for ``data.val: val_shift``, else ("train", "val") (the default, and
    its former name "holdout"). A run of the old ``data.val: test`` held nothing out of train; it gets
    ("train", "val") too, as before this function, so that no choice made for it reads the test split."""
    if (data_cfg or {}).get("val", "val") == "val_shift":
        return "train_shift", "val_shift"
    return "train", "val"


def split_settings(data_cfg: dict | None) -> dict:
    """``{"val_fraction", "val_seed"}`` of a run's ``data`` config section, the defaults where it has
    none (an older checkpoint): the keywords of :func:`split_indices` and
    :func:`vfe.protocol.test_samples` that redraw the run's own validation split."""
    d = data_cfg or {}
    return {"val_fraction": float(d.get("val_fraction", VAL_FRACTION)), "val_seed": int(d.get("val_seed", VAL_SEED))}


def split_indices(ds, split: str, fraction: float = VAL_FRACTION, seed: int = VAL_SEED) -> np.ndarray:
    """Sample indices of ``split`` of a :class:`vfe.dataset.VoxelDataset`: "train" (the train split minus
    the held-out models), "val" (the held-out train models), "train_all" (the whole train split),
    "test", or "val_shift" / "train_shift" (the held-out shape clusters of :func:`shift_holdout_models`
    and the train split without them)."""
    if split not in SPLIT_NAMES:
        raise ValueError(f"split must be one of {SPLIT_NAMES}, got {split!r}")
    if split == "test":
        return ds.indices("test")
    train = ds.indices("train")
    if split == "train_all":
        return train
    if split in ("val_shift", "train_shift"):
        held = shift_holdout_models(ds, fraction, seed)
    else:
        held = holdout_models(ds.model_index[train], ds.label_class[train], fraction, seed)
    return held_out_side(ds, held, "held" if split in ("val", "val_shift") else "rest")
