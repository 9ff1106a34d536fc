"""Train the VFE on a dataset file (section IV): ``python -m vfe.train --config configs/vae/NAME.yaml``.

Usage::

    python -m vfe.train --config configs/vae/procedural.yaml data.path=data/procedural_12v.npz
    python -m vfe.train --config configs/vae/tiny.yaml train.epochs=3 train.out_dir=runs/x --resume
    torchrun --nproc_per_node=2 -m vfe.train --config configs/vae/procedural.yaml

The config has four sections, ``model`` (:class:`vfe.model.VFEConfig`; the label counts and the grid
come from the dataset file), ``loss`` (:class:`vfe.losses.LossConfig`), ``train`` and ``data`` (see
:data:`DEFAULTS`). ``key=value`` overrides (value parsed as YAML) follow the config file; an unknown key
is an error.

What one run writes to ``train.out_dir``: ``config.yaml`` (the resolved config), ``last.pt`` (every
epoch and when stopping; atomic), ``best.pt`` (best validation MLE accuracy), ``metrics.csv`` (every
loss term every ``log_every`` steps, validation rows every epoch) and ``tb/`` (TensorBoard).

Determinism and resume: ``torch.manual_seed(seed + rank)`` once at start (dropout and the
reparameterisation noise draw from it); the order of the training samples in epoch e is the
permutation drawn by ``numpy.random.default_rng([seed, e])``, so no sampler state is needed. A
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
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
import yaml
from torch import nn

from vfe.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from vfe.dataset import VoxelDataset
from vfe.losses import LossConfig, gaussian_class_loglik, vfe_loss, voxel_iou
from vfe.model import FACTORS, VFE, VFEConfig, count_parameters
from vfe.runtime import bf16_supported, resolve_bool

DEFAULTS: dict = {
    "model": {},
    "loss": {},
    "train": {
        "epochs": 10,
        "batch_size": 32,           # per rank; total batch = batch_size × world size
        "lr": 1e-3,
        "lr_schedule": "constant",  # "constant" or "cosine": lr → lr_min over epochs × steps/epoch,
        "lr_min": 0.0,              #  a function of the global step, so --resume continues it exactly
        "init_from": None,          # checkpoint whose model weights start a fresh run (not a resume:
                                    # optimizer, step and epoch start anew); ignored with --resume
        "betas": [0.9, 0.999],
        "weight_decay": 0.0,        # decoupled (AdamW) when > 0
        "augment_mirror": 0.0,      # probability of mirroring a training sample left-right
                                    # (mirror_samples); 0 = off, as the paper
        "seed": 0,
        "time_budget_s": None,      # wall clock of this process; stop after the step that exceeds
                                    # it, saving a checkpoint (resume with --resume)
        "max_steps": None,          # stop after this many global steps (for tests / smoke runs)
        "bf16": "auto",             # true / false / "auto" (on where the CPU supports bf16)
        "channels_last": "auto",    # channels_last_3d memory format; "auto" = on for CPU
        "num_threads": None,        # torch threads; None: $VFE_NUM_THREADS, else cores / local ranks
        "log_every": 10,
        "progress": True,           # tqdm bar (rank 0)
        "out_dir": "runs/vae/default",
    },
    "data": {
        "path": None,
        "val": "test",              # "test": the file's test split; "holdout": a fraction of train models
        "val_fraction": 0.1,        # of train models, for val = "holdout" (seeded)
        "val_max_samples": 2000,    # seeded subset of the validation samples (None: all)
        "train_max_samples": None,  # seeded subset of the training samples (None: all), for smoke runs
        "val_batch_size": 128,
        "use_noisy": True,          # train on the noisy copies too (the paper: two copies)
    },
}

TERMS = (["loss", "kl"] + [f"kl_{f}" for f in FACTORS] + ["rc", "rg"] + [f"rg_{f}" for f in FACTORS]
         + ["bce"])
CSV_FIELDS = (["kind", "epoch", "step", "wall_s", "samples_per_s"] + TERMS
              + ["iou", "val_acc", "val_bce", "val_iou", "val_samples"])
# model fields filled from the dataset file
_FROM_DATA = ("grid", "n_classes", "n_instances", "n_viewpoints", "n_translations")


# -- config -----------------------------------------------------------------------------------------
def _merge(base: dict, over: dict, where: str, strict: bool) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if strict and k not in base:
            raise ValueError(f"unknown config key {where}{k!r}; valid keys: {sorted(base)}")
        if isinstance(v, dict) and isinstance(out.get(k), dict) and out[k]:
            out[k] = _merge(out[k], v, f"{where}{k}.", strict)
        else:
            out[k] = copy.deepcopy(v)
    return out


def load_config(path: str | os.PathLike | None, overrides: list[str] = ()) -> dict:
    """DEFAULTS, then the YAML file, then ``section.key=value`` overrides -> resolved config dict."""
    cfg = copy.deepcopy(DEFAULTS)
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"config file {path} does not exist")
        with open(path) as fh:
            user = yaml.safe_load(fh) or {}
        if not isinstance(user, dict):
            raise ValueError(f"config file {path} must hold a mapping, got {type(user).__name__}")
        cfg = _merge_sections(cfg, user, str(path))
    for ov in overrides:
        if "=" not in ov:
            raise ValueError(f"override {ov!r} must look like section.key=value")
        key, val = ov.split("=", 1)
        parts = key.split(".")
        if len(parts) < 2 or parts[0] not in DEFAULTS:
            raise ValueError(f"override {ov!r}: key must be <section>.<key> with section in {list(DEFAULTS)}")
        nested: dict = yaml.safe_load(val) if val != "" else None
        for p in reversed(parts):
            nested = {p: nested}
        cfg = _merge_sections(cfg, nested, f"override {ov!r}")
    # validate the model and loss sections early
    model = {k: v for k, v in cfg["model"].items()}
    VFEConfig.from_dict(model)  # unknown keys / bad values -> ValueError
    LossConfig.from_dict(cfg["loss"])
    if cfg["data"]["val"] not in ("test", "holdout"):
        raise ValueError(f"data.val must be 'test' or 'holdout', got {cfg['data']['val']!r}")
    return cfg


def _merge_sections(cfg: dict, user: dict, where: str) -> dict:
    unknown = sorted(set(user) - set(DEFAULTS))
    if unknown:
        raise ValueError(f"{where}: unknown config sections {unknown}; valid: {list(DEFAULTS)}")
    out = copy.deepcopy(cfg)
    for sec, vals in user.items():
        if vals is None:
            continue
        if not isinstance(vals, dict):
            raise ValueError(f"{where}: section {sec!r} must be a mapping")
        if sec in ("train", "data"):
            out[sec] = _merge(out[sec], vals, f"{where}: {sec}.", strict=True)
        else:  # model / loss: validated by their dataclasses
            out[sec] = _merge(out[sec], vals, f"{where}: {sec}.", strict=False)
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
            "instances": list(ds.meta.get("instances", []))}


# -- runtime ----------------------------------------------------------------------------------------
class _Dist:
    def __init__(self):
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local_world = int(os.environ.get("LOCAL_WORLD_SIZE", str(self.world)))
        self.enabled = self.world > 1
        if self.enabled and not dist.is_initialized():
            dist.init_process_group("gloo")

    @property
    def main(self) -> bool:
        return self.rank == 0

    def all_sum(self, t: torch.Tensor) -> torch.Tensor:
        if self.enabled:
            dist.all_reduce(t, op=dist.ReduceOp.SUM)
        return t

    def any(self, flag: bool) -> bool:
        if not self.enabled:
            return flag
        t = torch.tensor([1.0 if flag else 0.0])
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return bool(t.item() > 0)

    def gather_rng(self) -> list[torch.Tensor]:
        state = torch.get_rng_state()
        if not self.enabled:
            return [state]
        out: list = [None] * self.world
        dist.all_gather_object(out, state)
        return out

    def close(self, barrier: bool = True):
        if self.enabled and dist.is_initialized():
            try:
                if barrier:
                    dist.barrier()  # no rank tears gloo down while a peer still talks to it
            finally:
                dist.destroy_process_group()


class _TrainModule(nn.Module):
    """Model forward + loss in one ``forward`` (so that DDP sees every parameter use)."""

    def __init__(self, model: VFE, loss_cfg: LossConfig):
        super().__init__()
        self.model = model
        self.loss_cfg = loss_cfg

    def forward(self, x, target, labels):
        out = self.model(x)                                  # (N, 1, G, G, G) -> mu/sigma/z/logits
        with torch.autocast("cpu", enabled=False):           # prior means in fp32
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
        dx, dy = t[flip] // (2 * k + 1) - k, t[flip] % (2 * k + 1) - k
        t[flip] = (dx + k) * (2 * k + 1) + (-dy + k)
        labels["translation"] = t
    return views, shapes, labels


def _to_batch(ds: VoxelDataset, idx: np.ndarray, channels_last: bool, mirror: float = 0.0,
              rng_key=None):
    """Tensors of samples ``idx``; with ``mirror`` > 0 each is mirrored (:func:`mirror_samples`)
    with that probability, drawn from ``default_rng(rng_key)`` (seed, epoch, batch, rank: the same
    on --resume)."""
    idx = np.sort(idx)  # contiguous reads; the set, not the order, matters within a batch
    views, shapes, labels = ds.single_views(idx), ds.full_shapes(idx), ds.labels(idx)
    if mirror > 0:
        flip = np.random.default_rng(rng_key).random(len(idx)) < mirror
        views, shapes, labels = mirror_samples(views, shapes, labels, flip, ds.views,
                                               ds.translation_max)
    x = torch.from_numpy(np.ascontiguousarray(views)).unsqueeze(1).float()  # (n, 1, G, G, G)
    target = torch.from_numpy(np.ascontiguousarray(shapes)).unsqueeze(1)    # (n, 1, G, G, G) bool
    if channels_last:
        x = x.contiguous(memory_format=torch.channels_last_3d)
    labels = {k: torch.from_numpy(v) for k, v in labels.items()}
    return x, target, labels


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
    """(train sample indices, validation sample indices)."""
    train = ds.indices("train")
    if not data_cfg.get("use_noisy", True):
        train = train[~ds.noisy[train]]
    if data_cfg["val"] == "test":
        val = ds.indices("test")
    else:
        models = np.unique(ds.model_index[train])
        rng = np.random.default_rng([seed, 7])
        n_val = max(1, int(round(float(data_cfg["val_fraction"]) * len(models))))
        held = rng.choice(models, size=min(n_val, len(models) - 1), replace=False) if len(models) > 1 \
            else np.array([], dtype=models.dtype)
        mask = np.isin(ds.model_index[train], held)
        val = train[mask]
        train = train[~mask]
    tmax = data_cfg.get("train_max_samples")
    if tmax is not None and len(train) > int(tmax):
        train = np.sort(np.random.default_rng([seed, 13]).choice(train, size=int(tmax), replace=False))
    vmax = data_cfg.get("val_max_samples")
    if vmax is not None and len(val) > int(vmax):
        val = np.sort(np.random.default_rng([seed, 11]).choice(val, size=int(vmax), replace=False))
    if len(train) == 0:
        raise ValueError("no training samples (is the train split empty?)")
    return train, val


@torch.no_grad()
def validate(model: VFE, ds: VoxelDataset, val_idx: np.ndarray, batch: int, bf16: bool, cl: bool,
             dd: _Dist) -> dict:
    """MLE class accuracy argmax_l log N(μ^{sc}; μ^c_ψ(l), I), BCE and IoU of the reconstruction from
    z = μ, on the validation samples (sharded over ranks, summed)."""
    was = model.training
    model.eval()
    mine = val_idx[dd.rank::dd.world]
    sums = torch.zeros(4, dtype=torch.float64)  # correct, bce·n, iou·n, n
    prior_c = model.prior_means("class").float()
    for s in range(0, len(mine), batch):
        x, target, labels = _to_batch(ds, mine[s:s + batch], cl)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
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


def _csv_prepare(path: Path, resume_step: int | None) -> None:
    """Start a fresh metrics file, or on resume drop rows written after the checkpoint's step."""
    if resume_step is None or not path.is_file():
        with open(path, "w", newline="") as fh:
            csv.DictWriter(fh, CSV_FIELDS).writeheader()
        return
    with open(path, newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if int(r["step"]) <= resume_step]
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, CSV_FIELDS, restval="")
        w.writeheader()
        w.writerows(rows)


# -- main loop --------------------------------------------------------------------------------------
def train(cfg: dict, resume: str | os.PathLike | bool | None = None) -> dict:
    """Run training with a resolved config (see :func:`load_config`). ``resume``: True for
    ``out_dir/last.pt``, or a checkpoint path. Returns a summary dict (last metrics, paths)."""
    dd = _Dist()
    try:
        result = _train(cfg, resume, dd)
    except BaseException:
        dd.close(barrier=False)
        raise
    dd.close()
    return result


def _train(cfg: dict, resume, dd: _Dist) -> dict:
    tc, dc = cfg["train"], cfg["data"]
    t_start = time.perf_counter()
    threads = tc.get("num_threads") or os.environ.get("VFE_NUM_THREADS")
    if threads:
        torch.set_num_threads(int(threads))
    elif dd.enabled:
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // dd.local_world))
    seed = int(tc["seed"])
    torch.manual_seed(seed + dd.rank)

    if not dc.get("path"):
        raise ValueError("data.path is not set (give it in the config or as data.path=FILE)")
    ds = VoxelDataset.load(dc["path"])
    mcfg = model_config_for(cfg, ds)
    loss_cfg = LossConfig.from_dict(cfg["loss"])
    bf16 = resolve_bool(tc["bf16"], bf16_supported(), "train.bf16")
    if bf16 and not bf16_supported():
        print("vfe.train: bf16 requested but this CPU has no native bf16 (amx_bf16 / avx512_bf16); "
              "using fp32", file=sys.stderr)
        bf16 = False
    cl = resolve_bool(tc["channels_last"], True, "train.channels_last")

    model = VFE(mcfg)
    if cl:
        model = model.to(memory_format=torch.channels_last_3d)
    wd = float(tc["weight_decay"])
    if not 0.0 <= float(tc.get("augment_mirror") or 0.0) <= 1.0:
        raise ValueError(f"train.augment_mirror must be a probability in [0, 1], got {tc['augment_mirror']}")
    if not wd >= 0.0:
        raise ValueError(f"train.weight_decay must be >= 0, got {wd}")
    opt_cls = torch.optim.AdamW if wd > 0 else torch.optim.Adam  # equal at wd = 0
    opt = opt_cls(model.parameters(), lr=float(tc["lr"]), betas=tuple(tc["betas"]), weight_decay=wd)
    out_dir = Path(tc["out_dir"])
    epoch, batch_done, step, best_acc = 0, 0, 0, -1.0
    resume_path = None
    if resume:
        resume_path = out_dir / "last.pt" if resume is True else Path(resume)
        state = load_checkpoint(resume_path, expected_model_config=mcfg)
        old_loss = state.get("config", {}).get("loss")
        if old_loss is not None and LossConfig.from_dict(old_loss) != loss_cfg:
            raise CheckpointError(f"checkpoint {resume_path} was trained with loss config {old_loss}, "
                                  f"not {cfg['loss']}")
        model.load_state_dict(state["model"])
        if "optimizer" not in state:
            raise CheckpointError(f"checkpoint {resume_path} has no optimizer state; cannot resume")
        opt.load_state_dict(state["optimizer"])
        epoch, batch_done, step = int(state["epoch"]), int(state["batch_in_epoch"]), int(state["step"])
        best_acc = float(state.get("best_val_acc", -1.0))
        rngs = state.get("rng", {}).get("torch", [])
        if len(rngs) == dd.world:
            torch.set_rng_state(rngs[dd.rank])
        elif dd.main:
            print(f"vfe.train: checkpoint has {len(rngs)} RNG states for world size {dd.world}; "
                  f"continuing with fresh seeds (not bit-identical)", file=sys.stderr)

    elif tc.get("init_from"):
        init = load_checkpoint(tc["init_from"], expected_model_config=mcfg)
        model.load_state_dict(init["model"])
        if dd.main:
            print(f"vfe.train: model weights from {tc['init_from']} (step {init.get('step', '?')})",
                  file=sys.stderr)

    train_idx, val_idx = split_indices(ds, dc, seed)
    per_rank = int(tc["batch_size"])
    if len(train_idx) < 2 * dd.world:
        raise ValueError(f"{len(train_idx)} training samples are too few for {dd.world} rank(s)")
    per_rank = min(per_rank, len(train_idx) // dd.world)
    total_batch = per_rank * dd.world
    steps_per_epoch = len(train_idx) // total_batch  # drop_last: every rank the same batch size

    if resume_path is not None and int(state.get("total_batch", total_batch)) != total_batch:
        raise CheckpointError(f"checkpoint {resume_path} was trained with a total batch of "
                              f"{state['total_batch']} (batch_size × world size), this run has {total_batch}: "
                              f"the position in the epoch would not carry over")
    lr_at = lr_schedule(tc, int(tc["epochs"]) * steps_per_epoch)
    net = _TrainModule(model, loss_cfg)
    if dd.enabled:
        net = nn.parallel.DistributedDataParallel(net)

    writer = None
    if dd.main:
        out_dir.mkdir(parents=True, exist_ok=True)
        with open(out_dir / "config.yaml", "w") as fh:
            yaml.safe_dump({**cfg, "model": mcfg.to_dict()}, fh, sort_keys=False)
        _csv_prepare(out_dir / "metrics.csv", step if resume_path else None)
        try:
            from torch.utils.tensorboard import SummaryWriter

            writer = SummaryWriter(str(out_dir / "tb"), purge_step=step if resume_path else None)
        except Exception as err:  # tensorboard missing: CSV only
            print(f"vfe.train: TensorBoard disabled ({err})", file=sys.stderr)
        print(f"vfe.train: {count_parameters(model):,} parameters, {len(train_idx)} train / "
              f"{len(val_idx)} val samples, batch {per_rank}×{dd.world}, {steps_per_epoch} steps/epoch, "
              f"bf16={bf16}, channels_last={cl}, threads={torch.get_num_threads()}", file=sys.stderr)

    def log_row(row: dict) -> None:
        if not dd.main:
            return
        with open(out_dir / "metrics.csv", "a", newline="") as fh:
            csv.DictWriter(fh, CSV_FIELDS, restval="").writerow(row)
        if writer is not None:
            for k, v in row.items():
                if k not in ("kind", "epoch", "step") and v != "" and v is not None:
                    writer.add_scalar(f"{row['kind']}/{k}", float(v), row["step"])

    def checkpoint(epoch_: int, batch_: int, metrics: dict, best: bool = False) -> None:
        rngs = dd.gather_rng()
        if not dd.main:
            return
        st = {"model": model.state_dict(), "model_config": mcfg.to_dict(), "config": cfg,
              "optimizer": opt.state_dict(), "epoch": epoch_, "batch_in_epoch": batch_, "step": step,
              "rng": {"torch": rngs}, "meta": dataset_summary(ds), "metrics": metrics,
              "best_val_acc": best_acc, "world_size": dd.world, "total_batch": total_batch}
        save_checkpoint(out_dir / "last.pt", st)
        if best:
            save_checkpoint(out_dir / "best.pt", st)

    log_every = max(1, int(tc["log_every"]))
    budget = tc.get("time_budget_s")
    max_steps = tc.get("max_steps")
    epochs = int(tc["epochs"])
    last_metrics: dict = {}
    stopped = None
    acc = torch.zeros(len(TERMS) + 1, dtype=torch.float64)
    acc_n, t_log = 0, time.perf_counter()
    model.train()
    bar = None
    mid_epoch = False
    while epoch < epochs and stopped is None:
        perm = np.random.default_rng([seed, epoch]).permutation(train_idx)
        if dd.main and tc.get("progress", True):
            from tqdm import tqdm

            bar = tqdm(total=steps_per_epoch, initial=batch_done, desc=f"epoch {epoch + 1}/{epochs}",
                       leave=False, dynamic_ncols=True, file=sys.stderr)
        for b in range(batch_done, steps_per_epoch):
            lo = b * total_batch + dd.rank * per_rank
            x, target, labels = _to_batch(ds, perm[lo:lo + per_rank], cl,
                                          float(tc.get("augment_mirror") or 0.0),
                                          [seed, epoch, b, dd.rank, 17])
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                terms = net(x, target, labels)
            opt.zero_grad(set_to_none=True)
            terms["loss"].backward()
            for group in opt.param_groups:
                group["lr"] = lr_at(step)
            opt.step()
            step += 1
            acc += torch.tensor([float(terms[k].detach()) for k in TERMS] + [float(terms["iou"])],
                                dtype=torch.float64)
            acc_n += 1
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{float(terms['loss']):.1f}", iou=f"{float(terms['iou']):.2f}")
            if step % log_every == 0 or b == steps_per_epoch - 1:
                mean = dd.all_sum(acc.clone()) / (acc_n * dd.world)
                now = time.perf_counter()
                row = {"kind": "train", "epoch": epoch, "step": step,
                       "wall_s": round(now - t_start, 3),
                       "samples_per_s": round(acc_n * total_batch / max(now - t_log, 1e-9), 2),
                       **{k: float(mean[i]) for i, k in enumerate(TERMS)}, "iou": float(mean[-1])}
                log_row(row)
                last_metrics.update(row)
                acc.zero_()
                acc_n, t_log = 0, now
            over_budget = dd.any(budget is not None and time.perf_counter() - t_start > float(budget))
            over_steps = max_steps is not None and step >= int(max_steps)
            if over_budget or over_steps:
                stopped = "time_budget_s" if over_budget else "max_steps"
                if b < steps_per_epoch - 1:  # mid-epoch: save where we are and stop
                    checkpoint(epoch, b + 1, dict(last_metrics))
                    mid_epoch = True
                break
        if bar is not None:
            bar.close()
            bar = None
        if mid_epoch:
            break
        # epoch finished: validate, checkpoint
        v = validate(model, ds, val_idx, int(dc["val_batch_size"]), bf16, cl, dd) if len(val_idx) else {}
        epoch += 1
        batch_done = 0
        if v:
            vrow = {"kind": "val", "epoch": epoch - 1, "step": step,
                    "wall_s": round(time.perf_counter() - t_start, 3), **v}
            log_row(vrow)
            last_metrics.update(v)
            if dd.main:
                print(f"vfe.train: epoch {epoch}/{epochs} step {step} loss {last_metrics.get('loss', 0):.1f} "
                      f"val MLE acc {v['val_acc']:.3f} IoU {v['val_iou']:.3f}", file=sys.stderr)
        is_best = bool(v) and v["val_acc"] > best_acc
        if is_best:
            best_acc = v["val_acc"]
        checkpoint(epoch, 0, dict(last_metrics), best=is_best)
    if writer is not None:
        writer.close()
    return {"epoch": epoch, "step": step, "stopped": stopped, "metrics": last_metrics,
            "checkpoint": str(out_dir / "last.pt"), "best_val_acc": best_acc,
            "bf16": bf16, "channels_last": cl, "world_size": dd.world,
            "wall_s": time.perf_counter() - t_start}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m vfe.train", description=__doc__.split("\n")[0])
    ap.add_argument("--config", required=True, help="YAML config (configs/vae/*.yaml)")
    ap.add_argument("--resume", nargs="?", const=True, default=None,
                    help="continue from train.out_dir/last.pt, or from the given checkpoint")
    ap.add_argument("overrides", nargs="*", help="section.key=value (value parsed as YAML)")
    args = ap.parse_args(argv)
    try:
        cfg = load_config(args.config, args.overrides)
        summary = train(cfg, resume=args.resume)
    except (FileNotFoundError, ValueError) as err:
        print(f"vfe.train: error: {err}", file=sys.stderr)
        return 2
    if int(os.environ.get("RANK", "0")) == 0:
        m = summary["metrics"]
        print(f"vfe.train: done: epoch {summary['epoch']} step {summary['step']} "
              f"stopped={summary['stopped']} val_acc={m.get('val_acc', math.nan):.3f} -> "
              f"{summary['checkpoint']}", file=sys.stderr)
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
