"""A tiny synthetic :class:`vfe.dataset.VoxelDataset` of boxes for the model / training tests.

Class k is a box with its own proportions (flat, tall, cube, ...), each model jitters the size; the
full shape s^f is the filled box, a single view s° keeps the half of the box facing viewpoint v (one
of four horizontal directions), translation t shifts the object by t − 1 voxels along x, and the noisy
copy flips 1 % of the single-view voxels. Everything is seeded.
"""

from __future__ import annotations

import numpy as np

from vfe.dataset import VoxelDataset, pack_grids

# (x, y, z) half-extents in voxels of each class's box, before jitter
_PROPORTIONS = [(10, 6, 3), (4, 4, 11), (7, 7, 7), (12, 3, 6), (3, 10, 5)]


def make_synthetic_dataset(n_classes: int = 3, models_per_class: int = 4, test_per_class: int = 1,
                           views: int = 4, n_translations: int = 3, grid: int = 32, seed: int = 0,
                           noisy: bool = True) -> VoxelDataset:
    if n_classes > len(_PROPORTIONS):
        raise ValueError(f"at most {len(_PROPORTIONS)} synthetic classes")
    rng = np.random.default_rng(seed)
    c = grid // 2
    singles, fulls, rows = [], [], []
    models, instances = [], []
    ax = np.arange(grid)
    X, Y, Z = np.meshgrid(ax, ax, ax, indexing="ij")
    for k in range(n_classes):
        for m in range(models_per_class + test_per_class):
            split = 0 if m < models_per_class else 1
            hx, hy, hz = (max(1, p + int(rng.integers(-1, 2))) for p in _PROPORTIONS[k])
            model_idx = len(models)
            models.append(f"class{k}/{'train' if split == 0 else 'test'}/box{m}")
            inst = -1
            if split == 0:
                inst = len(instances)
                instances.append(f"box{k}_{m}")
            for v in range(views):
                t = int(rng.integers(0, n_translations))
                cx = c + (t - (n_translations // 2))
                full = (abs(X - cx) < hx) & (abs(Y - c) < hy) & (Z < 2 * hz)
                d = v % 4
                half = [X >= cx, X < cx, Y >= c, Y < c][d]
                single = full & half
                full_row = len(fulls)
                fulls.append(full)
                for nz in ([False, True] if noisy else [False]):
                    s = single.copy()
                    if nz:
                        flip = rng.random(s.shape) < 0.01
                        s ^= flip
                    singles.append(s)
                    rows.append((full_row, k, inst, v, t, nz, split, model_idx))
    r = np.array(rows)
    meta = {"source": "synthetic", "grid": grid, "views": views, "n_translations": n_translations,
            "classes": [f"class{k}" for k in range(n_classes)], "models": models, "instances": instances}
    return VoxelDataset(
        single_view=pack_grids(np.stack(singles)), full_shape=pack_grids(np.stack(fulls)),
        full_index=r[:, 0].astype(np.int32), label_class=r[:, 1].astype(np.int16),
        label_instance=r[:, 2].astype(np.int32), label_viewpoint=r[:, 3].astype(np.int16),
        label_translation=r[:, 4].astype(np.int16), noisy=r[:, 5].astype(bool),
        split=r[:, 6].astype(np.uint8), model_index=r[:, 7].astype(np.int32), meta=meta)
