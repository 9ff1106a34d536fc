"""The test protocol that the MLE evaluation and the softmax baselines share: which samples, which shift.

:mod:`vfe.evaluate` scores the VFE's MLE and every softmax baseline (:mod:`vfe.classifier`) on the
same samples: the clean (non-noisy) single views of a split, untranslated (the translation label whose
offset is (0, 0)). Both import these helpers from here, so neither imports the other for them and the
two cannot drift apart. Pure NumPy on a :class:`vfe.dataset.VoxelDataset`; no torch.
"""

from __future__ import annotations

import numpy as np

from vfe.dataset import VoxelDataset
from vfe.splits import VAL_FRACTION, VAL_SEED, split_indices

__all__ = ["centre_translation", "test_samples"]


def test_samples(ds: VoxelDataset, split: str = "test", include_noisy: bool = False,
                 val_fraction: float = VAL_FRACTION, val_seed: int = VAL_SEED) -> np.ndarray:
    """Sorted row indices of ``split``'s samples; the noisy copies are left out unless ``include_noisy``.

    ``split`` is one of :data:`vfe.splits.SPLIT_NAMES`: "test", "val" (the held-out train models of
    :mod:`vfe.splits`, ``val_fraction`` / ``val_seed``), "train" (the train split without them) or
    "train_all" (the file's whole train split)."""
    idx = split_indices(ds, split, val_fraction, val_seed)
    return idx if include_noisy else idx[~ds.noisy[idx]]


def centre_translation(ds: VoxelDataset) -> int:
    """The translation label l^t of no shift, (dx, dy) = (0, 0) in :func:`vfe.voxel.translation_offset`'s
    row-major labelling of [-k, k]² (k = ``ds.translation_max``)."""
    from vfe.voxel import translation_label

    return int(translation_label(0, 0, ds.translation_max))


# pytest would otherwise collect `test_samples` as a test when a test module imports it by name
test_samples.__test__ = False  # type: ignore[attr-defined]
