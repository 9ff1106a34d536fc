"""Train the VFE on a dataset file (section IV): ``python -m vfe.train --config configs/vae/NAME.yaml``.

Usage::

    python -m vfe.train --config configs/vae/procedural.yaml data.path=data/procedural_12v.npz
    python -m vfe.train --config configs/vae/tiny.yaml train.epochs=3 train.out_dir=runs/x --resume
    python -m vfe.train --config configs/vae/tiny.yaml train.out_dir=runs/x --overwrite
    torchrun --nproc_per_node=2 -m vfe.train --config configs/vae/procedural.yaml

The config has four sections, ``model`` (:class:`vfe.model.VFEConfig`; the label counts and the grid
come from the dataset file), ``loss`` (:class:`vfe.losses.LossConfig`), ``train`` and ``data`` (the
tables :data:`TRAIN_KEYS` and :data:`DATA_KEYS`: default, type, range and meaning of every key;
:data:`DEFAULTS` holds their defaults). ``key=value`` overrides follow the config file
(:mod:`vfe.config`: values are YAML 1.2, so ``train.lr=2e-3`` is a number). The resolved config is
checked as a whole before anything is read or written: an unknown key, a value of the wrong type or
out of range is a :class:`vfe.config.ConfigError` naming the key and what it takes.

What one run writes to ``train.out_dir``: ``config.yaml`` (the resolved config), ``last.pt`` (every
epoch and when stopping; atomic), ``best.pt`` (best validation MLE accuracy), ``metrics.csv`` (every
loss term every ``log_every`` steps, validation rows every epoch) and ``tb/`` (TensorBoard). A folder
that already holds a run is refused unless the call continues it (``--resume``) or replaces it
(``--overwrite``: the old run's files are removed first), so two runs' files never mix. With
``train.ema`` > 0 a checkpoint's ``model`` is the moving average of the weights (validated, bundled,
read by ``vfe.evaluate`` and ``train.init_from``) and ``train_model`` the trained weights ``--resume``
continues from.

Non-finite values: a step whose loss terms or gradients are NaN or inf stops the run with
:class:`NonFiniteError` (naming the step and the terms) before the optimizer applies it, and a
checkpoint is only written with finite weights, so ``last.pt``/``best.pt`` keep the last finite state.

Determinism and resume: ``torch.manual_seed(seed + rank)`` once at start (dropout and the
reparameterisation noise draw from it); the order of the training samples in epoch e is
:func:`epoch_order` drawn from ``numpy.random.default_rng([seed, e])`` (the plain permutation unless
``train.class_balance`` > 0), so no sampler state is needed. A
checkpoint stores the epoch, the batches done in it, the global step, the optimizer and every rank's
torch RNG state; ``--resume`` restores them and continues with the same subsequent losses as an
uninterrupted run.

Distributed (``torchrun``, gloo on CPU): each step, rank r takes the r-th block of ``batch_size``
samples of the next ``batch_size × world_size`` of the epoch permutation, so the **total batch is
batch_size × world_size**; BatchNorm statistics are per rank (no SyncBatchNorm). Only rank 0 writes
logs and checkpoints; logged training terms are averaged over ranks; validation is sharded and summed.
"""

from __future__ import annotations

import argparse
import copy
import csv
import hashlib
import io
import math
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import yaml
from torch import nn

from vfe.checkpoint import CheckpointError, load_checkpoint, load_init_weights, save_checkpoint
from vfe.config import ConfigError, Key, apply_overrides, check_values, defaults_of, load_yaml, merge
from vfe.dataset import VoxelDataset
from vfe.fileio import atomic_write_text
from vfe.losses import LossConfig, gaussian_class_loglik, vfe_loss, voxel_iou
from vfe.model import FACTORS, VFE, VFEConfig, count_parameters
from vfe.protocol import centre_translation
from vfe.runtime import (
    BF16_GRAD_RTOL,
    bf16_supported,
    bf16_supported_on,
    guard_bf16_convs,
    resolve_bool,
    resolve_device,
)
from vfe.splits import VAL_FRACTION, VAL_SEED, split_names
from vfe.splits import split_indices as split_samples
from vfe.voxel import translation_label, translation_offset

_AUTO = ("auto",)
#: The ``train`` section: every key with its default, type, range and meaning (add new keys here).
TRAIN_KEYS: dict[str, Key] = {
    "epochs": Key(10, int, "epochs to train; with --resume the total, counting those done", lo=1),
    "batch_size": Key(32, int, "samples per rank and step; total batch = batch_size × world size", lo=1),
    "lr": Key(1e-3, float, "learning rate of Adam (AdamW when weight_decay > 0)", lo=0),
    "lr_schedule": Key("constant", str, "'cosine': lr -> lr_min over epochs × steps/epoch, a function of "
                       "the global step (so --resume continues it exactly)", choices=("constant", "cosine")),
    "lr_min": Key(0.0, float, "final learning rate of the cosine schedule", lo=0),
    "init_from": Key(None, str, "checkpoint whose model weights start a fresh run (not a resume: the "
                     "optimizer, step and epoch start anew); ignored with --resume. A checkpoint with "
                     "fewer viewpoints that divide the data's (12 -> 24) has its viewpoint prior "
                     "resampled (vfe.checkpoint.load_init_weights)"),
    "betas": Key([0.9, 0.999], list, "Adam betas", length=2, item=Key(0.9, float, lo=0, hi=1, hi_open=True)),
    "weight_decay": Key(0.0, float, "decoupled (AdamW) weight decay when > 0", lo=0),
    "augment_translation": Key(False, bool, "draw a fresh translation label l^t (and shift s° and s^f "
                               "by it) for every training sample in every epoch, as the paper does; "
                               "false: the label drawn when the dataset was built"),
    "augment_mirror": Key(0.0, float, "probability of mirroring a training sample left-right "
                          "(mirror_samples); 0 = off, as the paper", lo=0, hi=1),
    "augment_stretch": Key(1.0, float, "m >= 1: stretch each training sample's s° and s^f per axis by "
                           "factors log-uniform in [1/m, m], rescaled so that the view's largest extent "
                           "stays (vfe.voxel.stretch_factors: objects of other proportions in the same "
                           "grid frame; an axis moves by at most m² against another); 1 = off, as the paper",
                           lo=1, hi=1.4),
    "augment_cutout": Key(0.0, float, "f in [0, 1): remove one image-space patch from each training sample's "
                          "single view s° (not from s^f), its sides up to f of the view's extent along y and z, "
                          "through every depth (vfe.voxel.cutout_grids: approximates what an occluder in front "
                          "hides; the view's frame is kept); 0 = off, as the paper", lo=0, hi=1, hi_open=True),
    "class_balance": Key(0.0, float, "alpha of the epoch's class mix: class c fills a share ∝ n_c^(1-alpha) "
                         "of the epoch (n_c: its training samples), each class's samples tiled by repeated "
                         "permutations (epoch_order); 0 = every sample once (the plain permutation), 1 = equal "
                         "classes, as the nearly balanced ModelNet10 test split", lo=0, hi=1),
    "ema": Key(0.0, float, "decay d in [0, 1) of an exponential moving average of the weights and BatchNorm "
               "statistics, updated every step (torch.optim.swa_utils.AveragedModel): validation, best.pt and "
               "the checkpoints' 'model' are the average, the trained weights are kept as 'train_model' "
               "for --resume; 0 = off (the trained weights, as the paper)", lo=0, hi=1, hi_open=True),
    "seed": Key(0, int, "seeds the weights, the noise and the epoch permutations", lo=0),
    "time_budget_s": Key(None, float, "wall clock of this process; stop after the step that exceeds it, "
                         "saving a checkpoint (continue with --resume)", lo=0),
    "max_steps": Key(None, int, "stop after this many global steps (tests, smoke runs)", lo=1),
    "device": Key("cpu", str, "cpu | cuda | auto (cuda where available); under torchrun each rank uses "
                  "cuda:LOCAL_RANK and nccl", choices=("cpu", "cuda", "auto")),
    "bf16": Key("auto", bool, "bf16 autocast; 'auto': on where the CPU has native bf16 (on CUDA: where the "
                "GPU supports bf16)", also=_AUTO, optional=True),
    "channels_last": Key("auto", bool, "channels_last_3d memory format; 'auto': on (CPU)", also=_AUTO,
                         optional=True),
    "num_threads": Key(None, int, "torch threads; null: $VFE_NUM_THREADS, else cores / local ranks", lo=1),
    "log_every": Key(10, int, "steps between metrics.csv rows", lo=1),
    "progress": Key(True, bool, "tqdm bar (rank 0)"),
    "out_dir": Key("runs/vae/default", str, "the run's folder (config.yaml, last.pt, best.pt, metrics.csv, tb/)"),
}
#: The ``data`` section.
DATA_KEYS: dict[str, Key] = {
    "path": Key(None, str, "dataset file (.npz of vfe.data build)"),
    "val": Key("val", str, "'val': the validation split of vfe.splits (a seeded, class-stratified "
               "fraction of the train models, held out by object; 'holdout' is a former name of it); "
               "'val_shift': held-out shape clusters (vfe.splits.shift_holdout_models), trained on the rest; "
               "'test': the file's test split (for reproducing old runs only: choices are made on val)",
               choices=("val", "holdout", "val_shift", "test")),
    "val_fraction": Key(VAL_FRACTION, float, "fraction of each class's train models held out for val",
                        lo=0, hi=1, lo_open=True, hi_open=True),
    "val_seed": Key(VAL_SEED, int, "seed of the validation split (not the training seed: every run, "
                    "vfe.evaluate --split val and vfe.classifier see the same held-out models)", lo=0),
    "val_max_samples": Key(2000, int, "seeded subset of the validation samples (null: all)", lo=1,
                           optional=True),
    "train_max_samples": Key(None, int, "seeded subset of the training samples (null: all), for smoke runs",
                             lo=1),
    "val_batch_size": Key(128, int, "validation batch size", lo=1),
    "use_noisy": Key(True, bool, "train on the noisy copies too (the paper: two copies)"),
}
#: What each section is checked against (see :mod:`vfe.config`).
SCHEMA: dict = {"model": VFEConfig, "loss": LossConfig, "train": TRAIN_KEYS, "data": DATA_KEYS}
DEFAULTS: dict = {"model": {}, "loss": {}, "train": defaults_of(TRAIN_KEYS), "data": defaults_of(DATA_KEYS)}

TERMS = (["loss", "kl"] + [f"kl_{f}" for f in FACTORS] + ["rc", "rg"] + [f"rg_{f}" for f in FACTORS]
         + ["bce"])
CSV_FIELDS = (["kind", "epoch", "step", "wall_s", "samples_per_s"] + TERMS
              + ["iou", "val_acc", "val_bce", "val_iou", "val_samples"])
#: The files and folders one run writes to ``train.out_dir`` (what ``--overwrite`` removes).
RUN_FILES = ("config.yaml", "metrics.csv", "last.pt", "best.pt", "tb")
# model fields filled from the dataset file
_FROM_DATA = ("grid", "n_classes", "n_instances", "n_viewpoints", "n_translations")


class NonFiniteError(RuntimeError):
    """Training produced NaN or inf (loss terms, gradients or weights); ``step`` is the global step
    (1-based, as in metrics.csv) and ``terms`` the names that went non-finite."""

    def __init__(self, message: str, step: int, terms: list[str]):
        super().__init__(message)
        self.step = step
        self.terms = list(terms)


class RunExistsError(ConfigError):
    """``train.out_dir`` already holds a run, and neither ``--resume`` nor ``--overwrite`` was given."""


# -- config -----------------------------------------------------------------------------------------
def load_config(path: str | os.PathLike | None, overrides: list[str] = ()) -> dict:
    """DEFAULTS, then the YAML file, then ``section.key=value`` overrides -> the resolved config,
    checked by :func:`validate_config`. Errors: ``FileNotFoundError`` for a missing file,
    :class:`ConfigError` (a ``ValueError``) for anything malformed, unknown or out of range."""
    cfg = copy.deepcopy(DEFAULTS)
    if path is not None:
        cfg = merge(cfg, load_yaml(path), SCHEMA, where=f"config file {path}: ")
        try:
            cfg = validate_config(cfg)
        except ConfigError as err:
            raise ConfigError(f"config file {path}: {err}") from None
    cfg = apply_overrides(cfg, list(overrides), SCHEMA)
    return validate_config(cfg)


def validate_config(cfg: dict) -> dict:
    """The config checked and normalised: every train/data key against its :class:`Key` (missing
    ones get their default), the model and loss sections through their dataclasses. Nothing is read
    or written; a config that passes here fails later only on its files (data, checkpoints)."""
    cfg = dict(cfg)
    cfg["model"] = {k: v for k, v in (cfg.get("model") or {}).items() if not (k in _FROM_DATA and v is None)}
    cfg["loss"] = cfg.get("loss") or {}
    out = check_values(cfg, SCHEMA)
    if not out["train"]["out_dir"]:
        raise ConfigError("train.out_dir must be a folder name, got ''")
    for name, cls in (("model", VFEConfig), ("loss", LossConfig)):
        try:
            cls.from_dict(out[name])
        except (TypeError, ValueError) as err:
            raise ConfigError(f"{name} section: {err}") from err
    return out


def model_config_for(cfg: dict, ds: VoxelDataset) -> VFEConfig:
    """The model section completed with the dataset's grid and label counts (a set value must agree)."""
    from_data = {"grid": ds.grid, "n_classes": len(ds.classes), "n_instances": max(1, ds.n_instances),
                 "n_viewpoints": ds.views, "n_translations": ds.n_translations}
    m = dict(cfg["model"])
    for k, v in from_data.items():
        if m.get(k) is not None and int(m[k]) != v:
            raise ValueError(f"config model.{k}={m[k]} disagrees with the dataset file ({v}); remove it "
                             f"from the config (it is read from the data)")
        m[k] = v
    return VFEConfig.from_dict(m)


def dataset_summary(ds: VoxelDataset) -> dict:
    return {"classes": ds.classes, "grid": ds.grid, "views": ds.views, "n_instances": ds.n_instances,
            "n_translations": ds.n_translations, "source": ds.meta.get("source"),
            "frame_scale": ds.frame_scale, "instances": list(ds.meta.get("instances", []))}


# -- runtime ----------------------------------------------------------------------------------------
class _Dist:
    """The process group: gloo on CPU, nccl when the ranks train on CUDA (one GPU each)."""

    def __init__(self, device_key: str | None = "cpu"):
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        self.local_world = int(os.environ.get("LOCAL_WORLD_SIZE", str(self.world)))
        self.enabled = self.world > 1
        self.device = resolve_device(device_key, self.local_rank)
        if self.device.type == "cuda":
            torch.cuda.set_device(self.device)
        if self.enabled and not dist.is_initialized():
            dist.init_process_group("nccl" if self.device.type == "cuda" else "gloo")

    def _collective(self, t: torch.Tensor) -> torch.Tensor:
        return t.to(self.device) if self.device.type == "cuda" else t

    @property
    def main(self) -> bool:
        return self.rank == 0

    def all_sum(self, t: torch.Tensor) -> torch.Tensor:
        if self.enabled:
            d = self._collective(t)
            dist.all_reduce(d, op=dist.ReduceOp.SUM)
            t.copy_(d)
        return t

    def any(self, flag: bool) -> bool:
        if not self.enabled:
            return flag
        t = self._collective(torch.tensor([1.0 if flag else 0.0]))
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return bool(t.item() > 0)

    def _gather(self, obj) -> list:
        if not self.enabled:
            return [obj]
        out: list = [None] * self.world
        dist.all_gather_object(out, obj)
        return out

    def gather_rng(self) -> dict[str, list[torch.Tensor]]:
        """Every rank's torch RNG state (and its CUDA generator's, on CUDA), for an exact --resume."""
        rng = {"torch": self._gather(torch.get_rng_state())}
        if self.device.type == "cuda":
            rng["cuda"] = self._gather(torch.cuda.get_rng_state(self.device).cpu())
        return rng

    def close(self, barrier: bool = True):
        if self.enabled and dist.is_initialized():
            try:
                if barrier:
                    dist.barrier()  # no rank tears gloo down while a peer still talks to it
            finally:
                dist.destroy_process_group()


class TrainModule(nn.Module):
    """Model forward + loss in one ``forward`` (so that DDP sees every parameter use): the module a
    training step calls, also used by benchmarks and scripts that time or probe a step."""

    def __init__(self, model: VFE, loss_cfg: LossConfig):
        super().__init__()
        self.model = model
        self.loss_cfg = loss_cfg

    def forward(self, x, target, labels):
        decode = None
        if self.loss_cfg.rc_fraction < 1.0 and self.model.training:
            # a uniform random subset from torch's RNG (restored on --resume); at least 2 samples, as
            # the decoder's BatchNorm needs more than one in training mode
            n = x.shape[0]
            k = min(n, max(2, math.ceil(self.loss_cfg.rc_fraction * n)))
            decode = torch.randperm(n)[:k].to(x.device)
            target = target[decode]
        out = self.model(x, detach=tuple(self.loss_cfg.rc_detach), decode=decode)  # mu/sigma/z/logits
        with torch.autocast(x.device.type, enabled=False):    # prior means in fp32
            out["prior_mu"] = {f: self.model.priors(f, labels[f]) for f in FACTORS}
            tables = {}
            for f in FACTORS:
                if f == "instance" and self.loss_cfg.rg_instance == "batch":
                    tables[f] = self.model.prior_means(f, torch.unique(labels[f]))
                else:
                    tables[f] = self.model.prior_means(f)
            terms = vfe_loss(out, target, tables, self.loss_cfg)
            terms["iou"] = voxel_iou(out["logits"].detach(), target)
        return terms


_TrainModule = TrainModule  # the former private name (scripts/, benchmarks/)


def mirror_samples(views: np.ndarray, shapes: np.ndarray, labels: dict, flip: np.ndarray,
                   n_views: int, translation_max: int):
    """Mirror the samples ``flip`` (bool (n,)) left–right, in place: the grid's y axis reversed
    (:mod:`vfe.voxel`: y is horizontal, across the viewing direction) in s° and s^f together, the
    viewpoint label v → (V − v) mod V and the translation's dy → −dy. The result is the view of
    the object's mirror image from the mirrored azimuth (camera at −2πv/V), a sample of the same
    class. The instance label is kept: the mirror image of a ModelNet instance is, for the
    (mostly left–right symmetric) furniture classes, close to the instance itself."""
    if not flip.any():
        return views, shapes, labels
    views[flip] = views[flip][:, :, ::-1, :]
    shapes[flip] = shapes[flip][:, :, ::-1, :]
    labels = dict(labels)
    v = labels["viewpoint"].copy()
    v[flip] = (n_views - v[flip]) % n_views
    labels["viewpoint"] = v
    if translation_max > 0:
        k = translation_max
        t = labels["translation"].copy()
        dx, dy = translation_offset(t[flip], k)
        t[flip] = translation_label(dx, -dy, k)
        labels["translation"] = t
    return views, shapes, labels


def to_batch(ds: VoxelDataset, idx: np.ndarray, channels_last: bool, mirror: float = 0.0,
             rng_key=None, translate: bool = False, translation=None, device=None, stretch: float = 1.0,
             cutout: float = 0.0):
    """Tensors of samples ``idx``.

    With ``translate``, each sample gets a fresh translation label l^t drawn uniformly from
    ``default_rng(rng_key)`` (seed, epoch, batch, rank: the same on --resume), and s° and s^f are
    shifted by its offset (the stored grids are untranslated); ``translation`` (n,) gives the labels
    instead (validation: the centre). With ``stretch`` m > 1 each sample's s° and s^f are stretched
    per axis (:meth:`VoxelDataset.stretched`, factors drawn from the same generator after the
    translation) before their translation. With ``mirror`` > 0 each sample is then mirrored
    (:func:`mirror_samples`) with that probability, drawn from the same generator. With ``cutout`` f > 0
    each single view s° (not s^f) then loses one image-space patch (:func:`vfe.voxel.cutout_grids`, sides up
    to f of the view's extent), drawn from the same generator after the mirror. ``device``: a
    CUDA device gets the tensors through pinned memory, asynchronously."""
    idx = np.sort(idx)  # contiguous reads; the set, not the order, matters within a batch
    rng = np.random.default_rng(rng_key)
    if translate and translation is None:
        translation = rng.integers(0, ds.n_translations, len(idx))
    labels = ds.labels(idx)
    if translation is not None:
        translation = np.broadcast_to(np.asarray(translation, dtype=np.int64), (len(idx),)).copy()
        labels["translation"] = translation
    if stretch > 1.0:
        views, shapes = ds.stretched(idx, rng, stretch, translation)
    else:
        views, shapes = ds.single_views(idx, translation), ds.full_shapes(idx, translation)
    if mirror > 0:
        flip = rng.random(len(idx)) < mirror
        views, shapes, labels = mirror_samples(views, shapes, labels, flip, ds.views,
                                               ds.translation_max)
    if cutout > 0:
        from vfe.voxel import cutout_grids

        views = cutout_grids(views, rng, cutout)
    x = torch.from_numpy(np.ascontiguousarray(views)).unsqueeze(1).float()  # (n, 1, G, G, G)
    target = torch.from_numpy(np.ascontiguousarray(shapes)).unsqueeze(1)    # (n, 1, G, G, G) bool
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last_3d)
    labels = {k: torch.from_numpy(v) for k, v in labels.items()}
    if device is not None and torch.device(device).type != "cpu":  # pinned, copied while the GPU works
        x, target = x.pin_memory().to(device, non_blocking=True), target.pin_memory().to(device, non_blocking=True)
        labels = {k: v.to(device, non_blocking=True) for k, v in labels.items()}
    return x, target, labels


_to_batch = to_batch  # the former private name (scripts/)


def epoch_order(train_idx: np.ndarray, classes: np.ndarray, alpha: float, rng: np.random.Generator) -> np.ndarray:
    """The order of one epoch's training samples (as many as ``train_idx``).

    ``alpha`` = 0: ``rng.permutation(train_idx)``, every sample once. ``alpha`` > 0 (class-balanced
    sampling, e.g. Kang et al., ICLR 2020, "Decoupling representation and classifier"): class c gets
    a quota q_c ∝ n_c^(1-alpha) of the epoch's slots (largest remainders, so the quotas sum to the
    epoch's length), filled by concatenated permutations of its own samples, so that within an epoch
    the counts of a class's samples differ by at most one (rather than drawing with replacement,
    whose repeats are uneven); the quota-filled epoch is then shuffled.
    Written here because torch's ``WeightedRandomSampler`` draws with replacement and keeps state
    outside the (seed, epoch) key that makes ``--resume`` exact.
    """
    train_idx = np.asarray(train_idx)
    if alpha <= 0.0:
        return rng.permutation(train_idx)
    cls = np.asarray(classes)[train_idx]
    names, counts = np.unique(cls, return_counts=True)
    share = counts.astype(np.float64) ** (1.0 - float(alpha))
    exact = len(train_idx) * share / share.sum()
    quota = np.floor(exact).astype(np.int64)
    quota[np.argsort(-(exact - quota), kind="stable")[: len(train_idx) - int(quota.sum())]] += 1
    parts = []
    for c, q in zip(names, quota):
        own = train_idx[cls == c]
        reps = -(-int(q) // len(own))
        parts.append(np.concatenate([rng.permutation(own) for _ in range(reps)])[: int(q)])
    return rng.permutation(np.concatenate(parts))


def weight_average(model: nn.Module, decay: float, use_buffers: bool = True):
    """The exponential moving average of ``model``'s weights (decay per step,
    :class:`torch.optim.swa_utils.AveragedModel`; call ``update_parameters(model)`` after each optimizer
    step), or None for ``decay`` 0. Used by ``train.ema`` and ``vfe.classifier --ema``; make it before a
    bf16 check wraps layers (:func:`vfe.runtime.guard_bf16_convs`), so that it copies the plain model.
    ``use_buffers``: average the BatchNorm statistics too (``vfe.classifier --ema``, as its screens were
    measured); ``train.ema`` passes False and gives the average statistics of its own
    (:func:`refresh_batch_norm`) before each validation and save."""
    if decay <= 0:
        return None
    from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

    return AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(decay), use_buffers=use_buffers)


#: batches of the training split on which ``train.ema``'s average gets its own BatchNorm statistics
EMA_BN_BATCHES = 32


def ema_bn_batches(ds: VoxelDataset, train_idx: np.ndarray, batch: int, tc: dict, seed: int,
                   channels_last: bool = False, device=None) -> list:
    """The :data:`EMA_BN_BATCHES` input batches on which ``train.ema``'s average gets its BatchNorm
    statistics: training-split samples drawn with a fixed key (the same on every rank, on ``--resume``
    and for :func:`refresh_checkpoint_batch_norm`), augmented as the ``train`` section ``tc`` augments
    training batches."""
    rng = np.random.default_rng([seed, 29])
    idx = rng.choice(train_idx, min(len(train_idx), EMA_BN_BATCHES * batch), replace=False)
    return [to_batch(ds, idx[lo:lo + batch], channels_last, float(tc.get("augment_mirror") or 0.0), [seed, 29, lo],
                     translate=bool(tc.get("augment_translation")), device=device,
                     stretch=float(tc.get("augment_stretch") or 1.0), cutout=float(tc.get("augment_cutout") or 0.0))[0]
            for lo in range(0, len(idx) - batch + 1, batch)]


def refresh_batch_norm(model: nn.Module, batches, seed: int = 0) -> None:
    """Recompute every BatchNorm layer's running statistics of ``model`` (an average of weights) from
    ``batches`` (input tensors), as SWA prescribes (:func:`torch.optim.swa_utils.update_bn`: a
    cumulative average over the batches, train mode, no gradients). An average of the BatchNorm
    *statistics* along the trajectory is not the statistics of the averaged weights: with lr 1e-3 the
    VAE's weights move far within the average's ~1,000-step horizon, and its averaged statistics turned
    the averaged model into one that predicts a single class (session 29: 23 % MLE on ``val_shift`` at
    epoch 2 against 81 % once refreshed). Train mode samples z and dropout masks: they are drawn from
    ``seed`` (on CPU the same statistics in a run and from its saved checkpoint; a CUDA run draws from the
    GPU's generator, so there they agree in distribution only), and torch's RNG is restored afterwards
    (the model's device's; one device per rank), so a run's training stream is unchanged."""
    from torch.optim.swa_utils import update_bn

    cuda = [p.device for p in model.parameters() if p.device.type == "cuda"][:1]
    with torch.random.fork_rng(devices=cuda):  # fp32: a few seconds, and no bf16 kernel to guard
        torch.manual_seed(seed)
        update_bn(batches, model)


def refresh_checkpoint_batch_norm(src: str | os.PathLike, dst: str | os.PathLike,
                                  data: str | os.PathLike | None = None) -> Path:
    """Write to ``dst`` a copy of the ``train.ema`` checkpoint ``src`` whose average has BatchNorm
    statistics of its own weights, on the batches a run of this version uses (:func:`ema_bn_batches`);
    for checkpoints written before session 29, whose averages carry averaged statistics. ``data``: the
    dataset file (default: the checkpoint config's ``data.path``). Returns ``dst``."""
    state = load_checkpoint(src)
    cfg = state.get("config") or {}
    tc, dc = cfg.get("train") or {}, cfg.get("data") or {}
    if "train_model" not in state or not float(tc.get("ema") or 0.0) > 0:
        raise CheckpointError(f"checkpoint {src} is not a train.ema run's (train.ema {tc.get('ema')!r}, "
                              f"'train_model' {'present' if 'train_model' in state else 'absent'}): nothing to refresh")
    if Path(src).resolve() == Path(dst).resolve():
        raise ValueError(f"refresh_checkpoint_batch_norm: dst {dst} is the source checkpoint; write a new file")
    if not (data or dc.get("path")):
        raise ValueError(f"checkpoint {src} names no data.path; pass the dataset file (--data)")
    ds = VoxelDataset.load(data or dc["path"])
    seed = int(tc.get("seed", 0))
    train_idx, val_idx = split_indices(ds, dc, seed)
    found, fp = state.get("split_fingerprint"), split_fingerprint(ds, train_idx, val_idx)
    if found is not None and found != fp:
        raise CheckpointError(f"dataset {data or dc['path']} does not give the samples checkpoint {src} was trained "
                              f"on (split fingerprint {found} there, {fp} here): pass the run's own data file")
    model = VFE(VFEConfig.from_dict(state["model_config"]))
    model.load_state_dict(state["model"])
    per_rank = int(state.get("total_batch", tc.get("batch_size", 32))) // int(state.get("world_size", 1))
    refresh_batch_norm(model, ema_bn_batches(ds, train_idx, per_rank, tc, seed), seed)
    out = {k: v for k, v in state.items() if k not in ("format", "model", "model_sha256")}
    out["model"] = model.state_dict()
    out["bn_refreshed"] = f"BatchNorm statistics of the average recomputed from {src} (vfe.train.refresh_batch_norm)"
    return save_checkpoint(dst, out)


def lr_schedule(tc: dict, total_steps: int):
    """The learning rate as a function of the global step (0-based) for ``train.lr_schedule``."""
    lr, lr_min, kind = float(tc["lr"]), float(tc.get("lr_min") or 0.0), tc.get("lr_schedule") or "constant"
    if kind == "constant":
        return lambda step: lr
    if kind == "cosine":
        total = max(1, int(total_steps))
        return lambda step: lr_min + 0.5 * (lr - lr_min) * (1.0 + math.cos(math.pi * min(step, total) / total))
    raise ValueError(f"train.lr_schedule must be 'constant' or 'cosine', got {kind!r}")


def split_indices(ds: VoxelDataset, data_cfg: dict, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train sample indices, validation sample indices). The validation samples are the clean views
    (no noisy copies) of ``data.val``: the protocol :mod:`vfe.evaluate` scores, so the number a run
    selects on is the number reported on that split."""
    if data_cfg["val"] == "test":
        train, val = ds.indices("train"), ds.indices("test")
    else:  # "val" (and its former name "holdout"), or "val_shift"
        frac = float(data_cfg.get("val_fraction", VAL_FRACTION))
        vseed = int(data_cfg.get("val_seed", VAL_SEED))
        rest, held = split_names(data_cfg)
        train, val = split_samples(ds, rest, frac, vseed), split_samples(ds, held, frac, vseed)
    val = val[~ds.noisy[val]]
    if not data_cfg.get("use_noisy", True):
        train = train[~ds.noisy[train]]
    tmax = data_cfg.get("train_max_samples")
    if tmax is not None and len(train) > int(tmax):
        train = np.sort(np.random.default_rng([seed, 13]).choice(train, size=int(tmax), replace=False))
    vmax = data_cfg.get("val_max_samples")
    if vmax is not None and len(val) > int(vmax):
        val = np.sort(np.random.default_rng([seed, 11]).choice(val, size=int(vmax), replace=False))
    if len(train) == 0:
        raise ValueError("no training samples (is the train split empty?)")
    return train, val


def split_fingerprint(ds: VoxelDataset, train_idx: np.ndarray, val_idx: np.ndarray) -> str:
    """A digest of which samples a run trains and validates on, in index order: each sample's model
    name (``meta["models"]``), view, translation label and noisy flag. Stored in every checkpoint, so that
    ``--resume`` on a dataset rebuilt or changed in between (another session, another machine) is refused
    unless it gives the very same samples at the same indices: the epoch order is a permutation of
    these indices, and the position in the epoch would otherwise point into other samples."""
    names = np.asarray(ds.meta["models"], dtype=object)
    h = hashlib.sha256()
    for part, idx in (("train", train_idx), ("val", val_idx)):
        idx = np.asarray(idx)
        h.update(f"{part}:{len(idx)}\n".encode())
        h.update("\n".join(names[ds.model_index[idx]].tolist()).encode())
        for arr in (ds.label_viewpoint, ds.label_translation, ds.noisy):
            h.update(np.ascontiguousarray(np.asarray(arr)[idx]).astype(np.int64).tobytes())
    return h.hexdigest()[:16]


@torch.no_grad()
def validate(model: VFE, ds: VoxelDataset, val_idx: np.ndarray, batch: int, bf16: bool, cl: bool,
             dd: _Dist) -> dict:
    """MLE class accuracy argmax_l log N(μ^{sc}; μ^c_ψ(l), I), BCE and IoU of the reconstruction from
    z = μ, on the validation samples (sharded over ranks, summed)."""
    was = model.training
    model.eval()
    mine = val_idx[dd.rank::dd.world]
    sums = torch.zeros(4, dtype=torch.float64)  # correct, bce·n, iou·n, n
    prior_c = model.prior_means("class").float()  # on the model's device
    centre = centre_translation(ds) if ds.translation_max > 0 else None  # untranslated, as vfe.evaluate
    for s in range(0, len(mine), batch):
        x, target, labels = to_batch(ds, mine[s:s + batch], cl, translation=centre, device=dd.device)
        with torch.autocast(dd.device.type, dtype=torch.bfloat16, enabled=bf16):
            out = model(x, sample=False)
        pred = gaussian_class_loglik(out["mu"]["class"], prior_c).argmax(1)
        n = len(x)
        sums[0] += (pred == labels["class"]).sum().item()
        t = target.float()
        bce = nn.functional.binary_cross_entropy_with_logits(out["logits"].float(), t, reduction="sum")
        sums[1] += bce.item()
        sums[2] += voxel_iou(out["logits"], target).item() * n
        sums[3] += n
    dd.all_sum(sums)
    model.train(was)
    n = max(1.0, sums[3].item())
    return {"val_acc": sums[0].item() / n, "val_bce": sums[1].item() / n, "val_iou": sums[2].item() / n,
            "val_samples": int(sums[3].item())}


# -- the run's folder -------------------------------------------------------------------------------
def existing_run_files(out_dir: Path) -> list[str]:
    """The names of :data:`RUN_FILES` (and leftover temporary files of them) present in ``out_dir``."""
    if not out_dir.is_dir():
        return []
    return sorted(p.name for p in out_dir.iterdir()
                  if p.name in RUN_FILES or any(p.name.startswith(f".{f}.") for f in RUN_FILES))


def _check_out_dir(out_dir: Path, resume_path: Path | None, overwrite: bool, dd: _Dist) -> None:
    """Refuse (:class:`RunExistsError`, on every rank) to start a run in a folder holding another one:
    a fresh run needs an empty (or new) folder or ``overwrite``; a resume from a checkpoint outside
    ``out_dir`` needs a folder without a run."""
    message = ""
    if dd.main:
        if out_dir.exists() and not out_dir.is_dir():
            message = f"train.out_dir {out_dir} exists and is not a folder"
        found = existing_run_files(out_dir)
        continues = resume_path is not None and resume_path.resolve().parent == out_dir.resolve()
        if found and not overwrite and not continues:
            what = (f"resuming from {resume_path} (outside it) would mix two runs' files; give an empty "
                    f"train.out_dir" if resume_path is not None else
                    "use --resume to continue it or --overwrite to replace it (its files are removed first)")
            message = f"train.out_dir {out_dir} already holds a run ({', '.join(found)}): {what}"
    if dd.any(bool(message)):
        raise RunExistsError(message or f"train.out_dir {out_dir} was refused on rank 0")


def _remove_run_files(out_dir: Path) -> None:
    """Remove the files of an earlier run from ``out_dir`` (``--overwrite``); other files stay."""
    for name in existing_run_files(out_dir):
        p = out_dir / name
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        else:
            p.unlink()


def _csv_prepare(path: Path, resume_step: int | None) -> None:
    """Start a fresh metrics file, or on resume drop rows written after the checkpoint's step
    (atomically: a reader or a crash never sees a truncated file)."""
    rows = []
    if resume_step is not None and path.is_file():
        with open(path, newline="") as fh:
            rows = [r for r in csv.DictReader(fh) if int(r["step"]) <= resume_step]
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, CSV_FIELDS, restval="")
    w.writeheader()
    w.writerows(rows)
    atomic_write_text(path, buf.getvalue())


class _RunLog:
    """metrics.csv rows and TensorBoard scalars of rank 0 (other ranks: no-ops)."""

    def __init__(self, out_dir: Path, main: bool, resume_step: int | None):
        self.path = out_dir / "metrics.csv"
        self.main = main
        self.writer = None
        if not main:
            return
        _csv_prepare(self.path, resume_step)
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.writer = SummaryWriter(str(out_dir / "tb"), purge_step=resume_step)
        except Exception as err:  # tensorboard missing: CSV only
            print(f"vfe.train: TensorBoard disabled ({err})", file=sys.stderr)

    def row(self, row: dict) -> None:
        if not self.main:
            return
        with open(self.path, "a", newline="") as fh:
            csv.DictWriter(fh, CSV_FIELDS, restval="").writerow(row)
        if self.writer is not None:
            for k, v in row.items():
                if k not in ("kind", "epoch", "step") and v != "" and v is not None:
                    self.writer.add_scalar(f"{row['kind']}/{k}", float(v), row["step"])

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


def nonfinite_tensors(tensors: dict[str, torch.Tensor]) -> list[str]:
    """Names of the floating-point tensors holding NaN or inf."""
    return [k for k, t in tensors.items() if t.is_floating_point() and not bool(torch.isfinite(t).all())]


# -- main loop --------------------------------------------------------------------------------------
def train(cfg: dict, resume: str | os.PathLike | bool | None = None, overwrite: bool = False) -> dict:
    """Run training with a config (see :func:`load_config`; checked again by :func:`validate_config`
    before anything is written). ``resume``: True for ``out_dir/last.pt``, or a checkpoint path.
    ``overwrite``: replace a run already in ``out_dir`` (without it such a folder is refused with
    :class:`RunExistsError`). Returns a summary dict (last metrics, paths)."""
    if resume and overwrite:
        raise ConfigError("resume and overwrite exclude each other: continue the run in train.out_dir, "
                          "or replace it")
    cfg = validate_config(cfg)
    dd = _Dist(cfg["train"].get("device", "cpu"))
    try:
        result = _Trainer(cfg, resume, overwrite, dd).run()
    except BaseException:
        dd.close(barrier=False)
        raise
    dd.close()
    return result


class _Trainer:
    """One training run, in the order its steps happen (the order of the seeded RNG draws is part of
    what makes ``--resume`` exact: seed, model init, then the restored RNG state)."""

    def __init__(self, cfg: dict, resume, overwrite: bool, dd: _Dist):
        self.cfg, self.tc, self.dc, self.dd = cfg, cfg["train"], cfg["data"], dd
        self.t_start = time.perf_counter()
        self.out_dir = Path(self.tc["out_dir"])
        self.resume_path = (self.out_dir / "last.pt" if resume is True else Path(resume)) if resume else None
        _check_out_dir(self.out_dir, self.resume_path, overwrite, dd)
        self.overwrite = overwrite
        self.epoch, self.batch_done, self.step, self.best_acc = 0, 0, 0, -1.0
        self.saved_step: int | None = None  # step of the last checkpoint this process wrote
        self.last_metrics: dict = {}
        self._set_threads()
        self.seed = int(self.tc["seed"])
        torch.manual_seed(self.seed + dd.rank)
        self._load_data()
        self._choose_precision()
        self._build_model()
        state = self._restore()
        self._plan_batches(state)

    # -- setup ------------------------------------------------------------------------------------
    def _set_threads(self) -> None:
        threads = self.tc.get("num_threads") or os.environ.get("VFE_NUM_THREADS")
        if threads:
            torch.set_num_threads(int(threads))
        elif self.dd.enabled:
            torch.set_num_threads(max(1, (os.cpu_count() or 1) // self.dd.local_world))

    def _load_data(self) -> None:
        if not self.dc.get("path"):
            raise ConfigError("data.path is not set (give it in the config or as data.path=FILE)")
        self.ds = VoxelDataset.load(self.dc["path"])
        if self.tc.get("augment_translation") and self.ds.translation_max == 0:
            raise ConfigError(f"train.augment_translation needs grids stored untranslated with a translation "
                              f"range (meta translation_max > 0); {self.dc['path']} has none")
        self.mcfg = model_config_for(self.cfg, self.ds)
        self.loss_cfg = LossConfig.from_dict(self.cfg["loss"])

    def _choose_precision(self) -> None:
        if self.dd.device.type == "cuda":  # mixed precision on the GPU: bf16 autocast where it has bf16
            self.bf16 = resolve_bool(self.tc["bf16"], bf16_supported_on(self.dd.device), "train.bf16")
            self.cl = resolve_bool(self.tc["channels_last"], True, "train.channels_last")
            return
        bf16 = resolve_bool(self.tc["bf16"], bf16_supported(), "train.bf16")
        if bf16 and not bf16_supported():
            print("vfe.train: bf16 requested but this CPU has no native bf16 (amx_bf16 / avx512_bf16); "
                  "using fp32", file=sys.stderr)
            bf16 = False
        self.bf16 = bf16
        self.cl = resolve_bool(self.tc["channels_last"], True, "train.channels_last")

    def _build_model(self) -> None:
        self.model = VFE(self.mcfg).to(self.dd.device)
        if self.cl:
            self.model = self.model.to(memory_format=torch.channels_last_3d)
        wd = float(self.tc["weight_decay"])
        opt_cls = torch.optim.AdamW if wd > 0 else torch.optim.Adam  # equal at wd = 0
        self.opt = opt_cls(self.model.parameters(), lr=float(self.tc["lr"]), betas=tuple(self.tc["betas"]),
                           weight_decay=wd)
        # train.ema; None when off. Its BatchNorm statistics are its own (_averaged), not averaged
        self.ema = weight_average(self.model, float(self.tc.get("ema") or 0.0), use_buffers=False)
        self._ema_bn_step = None

    def _check_resumed_split(self, path, old: dict) -> None:
        """Refuse to resume with another validation split (``data.val``, ``val_fraction``, ``val_seed``)
        than the checkpoint's: its ``best_val_acc`` was measured there, and the training samples differ."""
        def key(d):
            val = {"holdout": "val"}.get(d.get("val", "val"), d.get("val", "val"))  # the former name
            return (val, float(d.get("val_fraction", VAL_FRACTION)), int(d.get("val_seed", VAL_SEED)))

        if old and key(old) != key(self.dc):
            names = ("data.val", "data.val_fraction", "data.val_seed")
            diff = [f"{n}: {a!r} there, {b!r} here" for n, a, b in zip(names, key(old), key(self.dc)) if a != b]
            raise CheckpointError(f"checkpoint {path} was trained with another validation split ({'; '.join(diff)}); "
                                  f"resume with its data settings or start a new run")

    def _check_resumed_order(self, path, old: dict) -> None:
        """The epoch order is a function of (train.seed, train.class_balance, epoch): a resume with
        another value would skip the first ``batch_in_epoch`` batches of a different order, dropping
        some samples and repeating others without a word. (Checkpoints from before ``class_balance``
        have none: 0.0, the plain permutation.)"""
        if not old:
            return
        pairs = [("train.seed", int(old.get("seed", 0)), self.seed),
                 ("train.class_balance", float(old.get("class_balance", 0.0)), float(self.tc["class_balance"]))]
        diff = [f"{n}: {a!r} there, {b!r} here" for n, a, b in pairs if a != b]
        if diff:
            raise CheckpointError(f"checkpoint {path} was trained with another sample order ({'; '.join(diff)}); "
                                  f"resume with its settings or start a new run")

    def _check_resumed_average(self, path, old: dict) -> None:
        """With ``train.ema`` the checkpoint's ``model`` is the average, not the trained weights: a resume
        with another decay (or none) would continue from the wrong weights or average."""
        ema_old, ema_new = float(old.get("ema") or 0.0), float(self.tc.get("ema") or 0.0)
        if ema_old != ema_new:
            raise CheckpointError(f"checkpoint {path} was trained with another weight average (train.ema: "
                                  f"{ema_old!r} there, {ema_new!r} here); resume with its setting or start a new run")

    def _restore(self) -> dict | None:
        """Load the resume checkpoint (weights, optimizer, position, RNG) or the ``init_from``
        weights; returns the resume checkpoint (None for a fresh run)."""
        dd, path = self.dd, self.resume_path
        if path is not None:
            state = load_checkpoint(path, expected_model_config=self.mcfg)
            old_loss = state.get("config", {}).get("loss")
            if old_loss is not None and LossConfig.from_dict(old_loss) != self.loss_cfg:
                raise CheckpointError(f"checkpoint {path} was trained with loss config {old_loss}, "
                                      f"not {self.cfg['loss']}")
            self._check_resumed_split(path, (state.get("config") or {}).get("data") or {})
            self._check_resumed_order(path, (state.get("config") or {}).get("train") or {})
            self._check_resumed_average(path, (state.get("config") or {}).get("train") or {})
            if self.ema is not None:  # 'model' is the average, 'train_model' the trained weights
                if "train_model" not in state:
                    raise CheckpointError(f"checkpoint {path} has no trained weights ('train_model') beside its "
                                          f"average; cannot resume")
                self.model.load_state_dict(state["train_model"])
                self.ema.module.load_state_dict(state["model"])
                self.ema.n_averaged.fill_(int(state.get("ema_steps", self.step)))
            else:
                self.model.load_state_dict(state["model"])
            if "optimizer" not in state:
                raise CheckpointError(f"checkpoint {path} has no optimizer state; cannot resume")
            self.opt.load_state_dict(state["optimizer"])
            self.epoch, self.batch_done = int(state["epoch"]), int(state["batch_in_epoch"])
            self.step = int(state["step"])
            self.best_acc = float(state.get("best_val_acc", -1.0))
            rngs = state.get("rng", {}).get("torch", [])
            cuda_rngs = state.get("rng", {}).get("cuda", [])
            if dd.device.type == "cuda" and len(cuda_rngs) == dd.world:
                torch.cuda.set_rng_state(cuda_rngs[dd.rank], dd.device)
            if len(rngs) == dd.world:
                torch.set_rng_state(rngs[dd.rank])
            elif dd.main:
                print(f"vfe.train: checkpoint has {len(rngs)} RNG states for world size {dd.world}; "
                      f"continuing with fresh seeds (not bit-identical)", file=sys.stderr)
            return state
        if self.tc.get("init_from"):
            weights, note, step = load_init_weights(self.tc["init_from"], self.mcfg)
            self.model.load_state_dict(weights)
            if dd.main:
                print(f"vfe.train: model weights from {self.tc['init_from']} (step {step})"
                      + (f"; {note}" if note else ""), file=sys.stderr)
        return None

    def _plan_batches(self, state: dict | None) -> None:
        dd, tc = self.dd, self.tc
        self.train_idx, self.val_idx = split_indices(self.ds, self.dc, self.seed)
        if len(self.train_idx) < 2 * dd.world:
            raise ValueError(f"{len(self.train_idx)} training samples are too few for {dd.world} rank(s)")
        self.per_rank = min(int(tc["batch_size"]), len(self.train_idx) // dd.world)
        self.total_batch = self.per_rank * dd.world
        self.steps_per_epoch = len(self.train_idx) // self.total_batch  # drop_last: equal batches per rank
        if state is not None and int(state.get("total_batch", self.total_batch)) != self.total_batch:
            raise CheckpointError(f"checkpoint {self.resume_path} was trained with a total batch of "
                                  f"{state['total_batch']} (batch_size × world size), this run has "
                                  f"{self.total_batch}: the position in the epoch would not carry over")
        self.fingerprint = split_fingerprint(self.ds, self.train_idx, self.val_idx)
        old_fp = (state or {}).get("split_fingerprint")
        if old_fp is not None and old_fp != self.fingerprint:
            raise CheckpointError(f"checkpoint {self.resume_path} was trained on other samples than "
                                  f"{self.dc['path']} gives with this config (split fingerprint {old_fp} "
                                  f"there, {self.fingerprint} here): was the dataset rebuilt with other "
                                  f"models or build options? Resume on the same data or start a new run")
        self.lr_at = lr_schedule(tc, int(tc["epochs"]) * self.steps_per_epoch)
        self.net: nn.Module = TrainModule(self.model, self.loss_cfg)
        if dd.enabled:
            ids = [dd.device.index] if dd.device.type == "cuda" else None
            self.net = nn.parallel.DistributedDataParallel(self.net, device_ids=ids)

    def _open_run_dir(self) -> _RunLog:
        """The first writes (rank 0): the old run removed (``--overwrite``), ``config.yaml``, the
        metrics file (continued on resume) and TensorBoard."""
        resume_step = self.step if self.resume_path is not None else None
        if self.dd.main:
            if self.overwrite:
                _remove_run_files(self.out_dir)
            self.out_dir.mkdir(parents=True, exist_ok=True)
            atomic_write_text(self.out_dir / "config.yaml",
                              yaml.safe_dump({**self.cfg, "model": self.mcfg.to_dict()}, sort_keys=False))
            print(f"vfe.train: {count_parameters(self.model):,} parameters, {len(self.train_idx)} train / "
                  f"{len(self.val_idx)} val samples, batch {self.per_rank}×{self.dd.world}, "
                  f"{self.steps_per_epoch} steps/epoch, bf16={self.bf16}, channels_last={self.cl}, "
                  f"threads={torch.get_num_threads()}", file=sys.stderr)
        return _RunLog(self.out_dir, self.dd.main, resume_step)

    # -- the loop ---------------------------------------------------------------------------------
    def run(self) -> dict:
        self.log = self._open_run_dir()
        self.acc = torch.zeros(len(TERMS) + 1, dtype=torch.float64)
        self.acc_n, self.t_log = 0, time.perf_counter()
        stopped = None
        self.model.train()
        try:
            while self.epoch < int(self.tc["epochs"]) and stopped is None:
                stopped = self._train_epoch()
                if stopped is None or self.batch_done == 0:  # the epoch finished
                    self._end_epoch()
        finally:
            self.log.close()
        last = self.out_dir / "last.pt"
        return {"epoch": self.epoch, "step": self.step, "stopped": stopped, "metrics": self.last_metrics,
                "checkpoint": str(last) if last.is_file() else None, "best_val_acc": self.best_acc,
                "bf16": self.bf16, "bf16_fp32_layers": getattr(self, "bf16_fp32_layers", []),
                "channels_last": self.cl, "world_size": self.dd.world, "wall_s": time.perf_counter() - self.t_start}

    def _train_epoch(self) -> str | None:
        """The remaining batches of ``self.epoch``; returns why it stopped early (None: finished).
        A stop mid-epoch saves a checkpoint there; a stop at the epoch's end leaves ``batch_done``
        at 0 so that :meth:`_end_epoch` validates and saves."""
        tc, dd = self.tc, self.dd
        perm = epoch_order(self.train_idx, self.ds.label_class, float(tc["class_balance"]),
                           np.random.default_rng([self.seed, self.epoch]))
        bar = None
        if dd.main and tc.get("progress", True):
            from tqdm import tqdm

            bar = tqdm(total=self.steps_per_epoch, initial=self.batch_done,
                       desc=f"epoch {self.epoch + 1}/{tc['epochs']}", leave=False, dynamic_ncols=True,
                       file=sys.stderr)
        budget, max_steps = tc.get("time_budget_s"), tc.get("max_steps")
        try:
            for b in range(self.batch_done, self.steps_per_epoch):
                x, target, labels = self._batch(perm, b)
                values = self._step(x, target, labels)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{values[0]:.1f}", iou=f"{values[-1]:.2f}")
                if self.step % int(tc["log_every"]) == 0 or b == self.steps_per_epoch - 1:
                    self._log_train()
                over_budget = dd.any(budget is not None and time.perf_counter() - self.t_start > float(budget))
                if over_budget or (max_steps is not None and self.step >= int(max_steps)):
                    if b < self.steps_per_epoch - 1:  # mid-epoch: save where we are
                        self.batch_done = b + 1
                        self._save(self.epoch, b + 1)
                    else:
                        self.batch_done = 0
                    return "time_budget_s" if over_budget else "max_steps"
        finally:
            if bar is not None:
                bar.close()
        self.batch_done = 0
        return None

    def _batch(self, perm: np.ndarray, b: int):
        """Batch ``b`` of this epoch's permutation for this rank. On CUDA the next batch is built in a
        background thread while the GPU runs this one (NumPy unpacking releases the GIL), so the data
        path does not stall the device; on CPU it is built in place (the cores are busy computing)."""
        def build(k):
            lo = k * self.total_batch + self.dd.rank * self.per_rank
            return to_batch(self.ds, perm[lo:lo + self.per_rank], self.cl, float(self.tc.get("augment_mirror") or 0.0),
                            [self.seed, self.epoch, k, self.dd.rank, 17],
                            translate=bool(self.tc.get("augment_translation")), device=self.dd.device,
                            stretch=float(self.tc.get("augment_stretch") or 1.0),
                            cutout=float(self.tc.get("augment_cutout") or 0.0))

        if self.dd.device.type != "cuda":
            return build(b)
        pending = getattr(self, "_prefetch", None)
        out = pending[1].result() if pending is not None and pending[0] == (self.epoch, b) else build(b)
        if b + 1 < self.steps_per_epoch:
            if not hasattr(self, "_pool"):
                from concurrent.futures import ThreadPoolExecutor

                self._pool = ThreadPoolExecutor(max_workers=1)
            self._prefetch = ((self.epoch, b + 1), self._pool.submit(build, b + 1))
        else:
            self._prefetch = None
        return out

    def _step(self, x: torch.Tensor, target: torch.Tensor, labels: dict) -> list[float]:
        """One optimizer step; refuses (:class:`NonFiniteError`) to apply non-finite loss terms or
        gradients. Returns the step's term values (TERMS, then IoU)."""
        if self.bf16 and x.device.type == "cpu" and not getattr(self, "_bf16_checked", False):
            self._check_bf16_layers(x, target, labels)
        with torch.autocast(x.device.type, dtype=torch.bfloat16, enabled=self.bf16):
            terms = self.net(x, target, labels)
        values = [float(terms[k].detach()) for k in TERMS] + [float(terms["iou"])]
        self.opt.zero_grad(set_to_none=True)
        terms["loss"].backward()
        bad = [k for k, v in zip(TERMS, values) if not math.isfinite(v)]
        bad.sort(key=lambda k: k == "loss")  # the culprit terms first, then their sum
        grads = [p.grad for p in self.model.parameters() if p.grad is not None]
        if not bad and grads and not math.isfinite(float(torch.nn.utils.get_total_norm(grads))):
            bad = ["gradient"]
        if self.dd.any(bool(bad)):
            self._non_finite(self.step + 1, bad or ["(on another rank)"], f" (epoch {self.epoch + 1})",
                             "stopped without applying the step")
        for group in self.opt.param_groups:
            group["lr"] = self.lr_at(self.step)
        self.opt.step()
        if self.ema is not None:
            self.ema.update_parameters(self.model)
        self.step += 1
        self.acc += torch.tensor(values, dtype=torch.float64)
        self.acc_n += 1
        return values

    def _check_bf16_layers(self, x: torch.Tensor, target: torch.Tensor, labels: dict) -> None:
        """Once per run, before the first bf16 step on a CPU: every convolution's bf16 output and
        gradients against fp32 on the shapes of this batch (:func:`vfe.runtime.guard_bf16_convs`); the
        layers this CPU's bf16 kernels get wrong run in fp32 from then on (logged)."""
        bad = guard_bf16_convs(self.model, lambda: self.net(x, target, labels), self.cl)
        self._bf16_checked = True
        self.bf16_fp32_layers = bad
        if bad and self.dd.rank == 0:
            print(f"vfe.train: this CPU's bf16 kernels get {len(bad)} layer(s) wrong (output or gradient off "
                  f"fp32 by > {BF16_GRAD_RTOL:g}): {', '.join(bad)} run in fp32, the rest in bf16",
                  file=sys.stderr)

    def _non_finite(self, step: int, terms: list[str], where: str, done: str) -> None:
        if self.saved_step is not None:
            kept = f"the last finite checkpoint is {self.out_dir / 'last.pt'} (step {self.saved_step})"
        elif self.resume_path is not None:
            kept = f"the last finite checkpoint is {self.resume_path} (resumed from)"
        else:
            kept = "no checkpoint was written by this run"
        hint = ("bf16 autocast was on: try train.bf16=false, or a lower train.lr" if self.bf16 else
                "try a lower train.lr or loss weights")
        raise NonFiniteError(f"non-finite {', '.join(terms)} at step {step}{where}; {done}, {kept}; {hint}",
                             step, terms)

    def _log_train(self) -> None:
        mean = self.dd.all_sum(self.acc.clone()) / (self.acc_n * self.dd.world)
        now = time.perf_counter()
        row = {"kind": "train", "epoch": self.epoch, "step": self.step, "wall_s": round(now - self.t_start, 3),
               "samples_per_s": round(self.acc_n * self.total_batch / max(now - self.t_log, 1e-9), 2),
               **{k: float(mean[i]) for i, k in enumerate(TERMS)}, "iou": float(mean[-1])}
        self.log.row(row)
        self.last_metrics.update(row)
        self.acc.zero_()
        self.acc_n, self.t_log = 0, now

    def _end_epoch(self) -> None:
        """Validate, count the epoch done, checkpoint (``best.pt`` too when the accuracy improved)."""
        v = {}
        if len(self.val_idx):
            v = validate(self.model if self.ema is None else self._averaged(), self.ds, self.val_idx,
                         int(self.dc["val_batch_size"]), self.bf16, self.cl, self.dd)
        self.epoch += 1
        self.batch_done = 0
        if v:
            self.log.row({"kind": "val", "epoch": self.epoch - 1, "step": self.step,
                          "wall_s": round(time.perf_counter() - self.t_start, 3), **v})
            self.last_metrics.update(v)
            if self.dd.main:
                print(f"vfe.train: epoch {self.epoch}/{self.tc['epochs']} step {self.step} loss "
                      f"{self.last_metrics.get('loss', 0):.1f} val MLE acc {v['val_acc']:.3f} IoU "
                      f"{v['val_iou']:.3f}", file=sys.stderr)
        is_best = bool(v) and v["val_acc"] > self.best_acc
        if is_best:
            self.best_acc = v["val_acc"]
        self._save(self.epoch, 0, best=is_best)

    def _averaged(self) -> nn.Module:
        """``train.ema``'s average with BatchNorm statistics of its own weights (:func:`refresh_batch_norm`
        on :func:`ema_bn_batches`), once per step."""
        if self._ema_bn_step != self.step:
            refresh_batch_norm(self.ema.module, ema_bn_batches(self.ds, self.train_idx, self.per_rank, self.tc,
                                                               self.seed, self.cl, self.dd.device), self.seed)
            self._ema_bn_step = self.step
        return self.ema.module

    def _save(self, epoch: int, batch: int, best: bool = False) -> None:
        """``last.pt`` (and ``best.pt``) of rank 0; refused with :class:`NonFiniteError` when a weight
        is not finite (the files keep the last finite state)."""
        rngs = self.dd.gather_rng()
        weights = self.model.state_dict()  # save_checkpoint stores CPU tensors (loads on any device)
        extra = {}
        if self.ema is not None:  # what evaluation, bundling and init_from read is the average
            extra = {"train_model": weights, "ema_steps": int(self.ema.n_averaged)}
            weights = self._averaged().state_dict()
        bad = nonfinite_tensors(weights) + nonfinite_tensors(extra.get("train_model", {}))
        if self.dd.any(bool(bad)):
            shown = ", ".join(bad[:5]) + (f", ... ({len(bad)} in all)" if len(bad) > 5 else "")
            self._non_finite(self.step, [f"weights ({shown})"] if bad else ["weights (on another rank)"], "",
                             "not saved")
        if not self.dd.main:
            return
        st = {"model": weights, "model_config": self.mcfg.to_dict(), "config": self.cfg,
              "optimizer": self.opt.state_dict(), "epoch": epoch, "batch_in_epoch": batch, "step": self.step,
              "rng": rngs, "meta": dataset_summary(self.ds), "metrics": dict(self.last_metrics),
              "best_val_acc": self.best_acc, "world_size": self.dd.world, "total_batch": self.total_batch,
              "split_fingerprint": self.fingerprint, **extra}
        save_checkpoint(self.out_dir / "last.pt", st)
        if best:
            save_checkpoint(self.out_dir / "best.pt", st)
        self.saved_step = self.step


def main(argv: list[str] | None = None) -> int:
    """The CLI; expected errors (config, files, checkpoints, a non-finite run) are one line on stderr
    in argparse style (``python -m vfe.train: error: ...``), exit code 2 (1 for a non-finite run)."""
    ap = argparse.ArgumentParser(prog="python -m vfe.train", description=__doc__.split("\n")[0])
    ap.add_argument("--config", required=True, help="YAML config (configs/vae/*.yaml)")
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--resume", nargs="?", const=True, default=None,
                      help="continue from train.out_dir/last.pt, or from the given checkpoint")
    mode.add_argument("--overwrite", action="store_true",
                      help="replace a run already in train.out_dir (its files are removed first)")
    ap.add_argument("overrides", nargs="*", help="section.key=value (value parsed as YAML 1.2)")
    args = ap.parse_args(argv)
    try:
        cfg = load_config(args.config, args.overrides)
        summary = train(cfg, resume=args.resume, overwrite=args.overwrite)
    except NonFiniteError as err:
        print(f"{ap.prog}: error: {err}", file=sys.stderr)
        return 1
    except (OSError, ValueError) as err:  # ConfigError, CheckpointError, missing files
        print(f"{ap.prog}: error: {err}", file=sys.stderr)
        return 2
    if int(os.environ.get("RANK", "0")) == 0:
        m = summary["metrics"]
        print(f"vfe.train: done: epoch {summary['epoch']} step {summary['step']} "
              f"stopped={summary['stopped']} val_acc={m.get('val_acc', math.nan):.3f} -> "
              f"{summary['checkpoint'] or 'no checkpoint written'}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    code = main()
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        # Under torchrun, leave without interpreter finalisation: the process group is already
        # destroyed and every file is closed, but gloo's C++ worker threads can still be torn down
        # during finalisation and abort the process ("terminate called without an active exception",
        # SIGABRT; seen here in roughly one run in ten on a loaded machine, cf. pytorch/pytorch#179291).
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)
