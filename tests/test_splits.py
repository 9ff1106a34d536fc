"""The validation split (vfe.splits): disjoint by object, stratified per class, deterministic."""

from __future__ import annotations

import numpy as np
import pytest

from tests._synthetic import make_synthetic_dataset
from vfe.splits import holdout_models, split_indices


def test_validation_split_disjoint_by_object_stratified_and_deterministic():
    ds = make_synthetic_dataset(n_classes=3, models_per_class=10, test_per_class=1, views=4)
    tr, va, te = (split_indices(ds, s, 0.2, seed=0) for s in ("train", "val", "test"))
    # disjoint by object, and together the whole train split
    assert not set(ds.model_index[tr]) & set(ds.model_index[va])
    assert np.array_equal(np.sort(np.concatenate([tr, va])), ds.indices("train"))
    assert np.array_equal(te, ds.indices("test"))
    # every view and noisy copy of a held-out model is held out
    for m in np.unique(ds.model_index[va]):
        assert set(np.flatnonzero(ds.model_index == m)) <= set(va)
    # stratified: round(0.2 * 10) = 2 models of each class
    held = holdout_models(ds.model_index[ds.indices("train")], ds.label_class[ds.indices("train")], 0.2, 0)
    per_class = [len(np.unique(ds.model_index[va][ds.label_class[va] == c])) for c in range(3)]
    assert per_class == [2, 2, 2] and len(held) == 6
    # deterministic, and independent of anything but (fraction, seed)
    assert np.array_equal(split_indices(ds, "val", 0.2, seed=0), va)
    other = split_indices(ds, "val", 0.2, seed=1)
    assert not np.array_equal(other, va)


def test_validation_split_edge_cases():
    model = np.repeat(np.arange(5), 3)
    cls = np.array([0, 0, 0, 1, 1] * 1).repeat(3)
    held = holdout_models(model, cls, 0.1, 0)
    # class 0 (3 models): at least one held out; class 1 (2 models): one, never both
    assert len(held) == 2 and len(set(held) & {3, 4}) == 1
    assert len(holdout_models(model, cls, 0.0, 0)) == 0
    with pytest.raises(ValueError, match="fraction"):
        holdout_models(model, cls, 1.0, 0)
    with pytest.raises(ValueError, match="more than one class"):
        holdout_models(np.array([0, 0]), np.array([0, 1]), 0.5, 0)
    ds = make_synthetic_dataset(n_classes=2, models_per_class=3, test_per_class=1, views=2)
    with pytest.raises(ValueError, match="split must be one of"):
        split_indices(ds, "validation")
