"""The validation split: a seeded, class-stratified fraction of the *train* models, held out by object.

Every choice (loss weights, schedule, epochs, the checkpoint kept, the grid frame) is made on this
split; the test split is read once per reported run. The split depends only on the dataset's train
models, ``fraction`` and ``seed`` (not on the training seed), so a training run, ``vfe.evaluate
--split val`` and ``vfe.classifier`` all see the same held-out objects:

* models are grouped by class; in each class of n models, ``round(fraction · n)`` are held out (at
  least 1 where n ≥ 2, never all of them), drawn by ``numpy.random.default_rng([seed, c])`` for class
  index c, so adding a class does not reshuffle the others;
* a model's samples (all its views and their noisy copies) go to the same side.
"""

from __future__ import annotations

import numpy as np

#: The defaults every CLI uses (``data.val_fraction`` / ``data.val_seed`` in the training config).
VAL_FRACTION = 0.1
VAL_SEED = 0
#: The names :func:`split_indices` accepts: the file's splits, and the train split cut in two.
SPLIT_NAMES = ("train", "val", "train_all", "test")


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
        k = min(n - 1, max(1, int(round(float(fraction) * n))))
        rng = np.random.default_rng([int(seed), int(c)])
        held.append(rng.choice(group, size=k, replace=False))
    return np.sort(np.concatenate(held)) if held else np.array([], dtype=models.dtype)


def split_indices(ds, split: str, fraction: float = VAL_FRACTION, seed: int = VAL_SEED) -> np.ndarray:
    """Sample indices of ``split`` of a :class:`vfe.dataset.VoxelDataset`: "train" (the train split minus
    the held-out models), "val" (the held-out train models), "train_all" (the whole train split) or
    "test"."""
    if split not in SPLIT_NAMES:
        raise ValueError(f"split must be one of {SPLIT_NAMES}, got {split!r}")
    if split == "test":
        return ds.indices("test")
    train = ds.indices("train")
    if split == "train_all":
        return train
    held = holdout_models(ds.model_index[train], ds.label_class[train], fraction, seed)
    mask = np.isin(ds.model_index[train], held)
    return train[mask] if split == "val" else train[~mask]
