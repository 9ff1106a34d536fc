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


def test_shift_split_holds_out_whole_shape_clusters_disjoint_and_deterministic():
    """val_shift (vfe.splits.shift_holdout_models): in each class, a shape family that k-means separates
    is held out whole, within [fraction, 1.5 × fraction] of the class; disjoint by object from
    train_shift, which with it makes the train split; deterministic in (fraction, seed)."""
    from vfe.dataset import pack_grids
    from vfe.splits import shift_holdout_models

    ds = make_synthetic_dataset(n_classes=3, models_per_class=10, test_per_class=1, views=4)
    train = ds.indices("train")
    g = ds.grid
    pole = np.zeros((g, g, g), bool)
    pole[:, :, : g // 2] = True  # a slab filling the grid's lower half: far from every box in the pooled features
    odd = []
    for c in range(3):
        ms = np.unique(ds.model_index[train][ds.label_class[train] == c])
        odd.extend(ms[[1, 4, 7]])  # 3 of the class's 10 models
    for m in odd:
        rows = np.unique(ds.full_index[(ds.model_index == m) & (ds.label_viewpoint == 0)])
        ds.full_shape[rows] = pack_grids(pole[None])[0]
    # 2 clusters per class (slabs, boxes); the slabs' 3 ≤ 1.5 × round(0.2 · 10) = 3 fit, the boxes' 7 do
    # not: whichever cluster a seed's order tries first, the slabs are held out
    for seed in range(5):
        np.testing.assert_array_equal(shift_holdout_models(ds, 0.2, seed=seed, clusters=2), np.sort(odd))
    # every cluster too large (target 1, at most 1.5): the smallest one, the slabs
    np.testing.assert_array_equal(shift_holdout_models(ds, 0.1, seed=0, clusters=2), np.sort(odd))
    # target 9: the slabs fit; the boxes would empty the class and are skipped
    np.testing.assert_array_equal(shift_holdout_models(ds, 0.9, seed=0, clusters=2), np.sort(odd))
    # another seed draws other clusters with the default 10
    assert not np.array_equal(shift_holdout_models(ds, 0.2, seed=0), shift_holdout_models(ds, 0.2, seed=1))
    va, tr = split_indices(ds, "val_shift", 0.2, 0), split_indices(ds, "train_shift", 0.2, 0)
    assert not set(ds.model_index[va]) & set(ds.model_index[tr])
    assert np.array_equal(np.sort(np.concatenate([va, tr])), train)
    for m in np.unique(ds.model_index[va]):  # every view and noisy copy of a held-out model
        assert set(np.flatnonzero(ds.model_index == m)) <= set(va)
    # deterministic; with the default 10 clusters the share per class stays within the bounds
    again = shift_holdout_models(make_synthetic_dataset(n_classes=3, models_per_class=10, test_per_class=1, views=4),
                                 0.2, seed=0)
    assert np.array_equal(again, shift_holdout_models(
        make_synthetic_dataset(n_classes=3, models_per_class=10, test_per_class=1, views=4), 0.2, seed=0))
    for c in range(3):
        n_held = int(np.isin(np.unique(ds.model_index[train][ds.label_class[train] == c]), again).sum())
        assert 1 <= n_held <= 3
    with pytest.raises(ValueError, match="fraction"):
        shift_holdout_models(ds, 0.0)
    with pytest.raises(ValueError, match="clusters"):
        shift_holdout_models(ds, 0.2, clusters=1)


def test_training_split_of_val_shift_and_resume_refuses_another_split():
    """vfe.train.split_indices: data.val: val_shift trains on train_shift and validates on val_shift's
    clean views; vfe.splits.split_names maps every data.val; a resume with another split is refused."""
    from types import SimpleNamespace

    from vfe.checkpoint import CheckpointError
    from vfe.splits import split_names
    from vfe.train import _Trainer
    from vfe.train import split_indices as train_split

    ds = make_synthetic_dataset(n_classes=3, models_per_class=10, test_per_class=1, views=4)
    tr, va = train_split(ds, {"val": "val_shift", "val_fraction": 0.2, "val_seed": 0}, seed=0)
    np.testing.assert_array_equal(tr, split_indices(ds, "train_shift", 0.2, 0))
    shift = split_indices(ds, "val_shift", 0.2, 0)
    np.testing.assert_array_equal(va, shift[~ds.noisy[shift]])
    assert split_names({"val": "val_shift"}) == ("train_shift", "val_shift")
    assert split_names({"val": "holdout"}) == split_names({}) == split_names(None) == ("train", "val")
    assert split_names({"val": "test"}) == ("train", "val")  # never the test split for a choice
    check = _Trainer._check_resumed_split
    me = SimpleNamespace(dc={"val": "val", "val_fraction": 0.1, "val_seed": 0})
    check(me, "last.pt", {"val": "holdout", "val_fraction": 0.1, "val_seed": 0})  # the same split
    check(me, "last.pt", {})  # an old checkpoint without a data section: nothing to compare
    with pytest.raises(CheckpointError, match="last.pt was trained with another validation split.*data.val"):
        check(me, "last.pt", {"val": "val_shift", "val_fraction": 0.1, "val_seed": 0})
    with pytest.raises(CheckpointError, match="data.val: 'test' there, 'val' here"):
        check(me, "last.pt", {"val": "test", "val_fraction": 0.1, "val_seed": 0})
    with pytest.raises(CheckpointError, match="data.val_seed: 1 there, 0 here"):
        check(me, "last.pt", {"val": "val", "val_fraction": 0.1, "val_seed": 1})
