"""The paper's discriminative baseline: the VFE encoder trained as a plain softmax classifier.

"The structure of the classifier is the same as the encoder of the VAE except for the last layer,
which consists of an additional dense layer with softmax activation." :class:`SoftmaxClassifier` is
:class:`vfe.model.Encoder` (same config, same size) whose μ output (all factors, Z values) feeds one
more dense layer to C logits. Trained with cross-entropy on single views or on full shapes::

    python -m vfe.classifier --data data/modelnet10_12v.npz --input single --out runs/clf_single
    python -m vfe.classifier --data data/modelnet10_12v.npz --input full --out runs/clf_full

``--arch voxnet`` trains VoxNet (Maturana & Scherer, IROS 2015; 92.0 % on ModelNet10 in the paper's
table) in the same loop instead: an independent reference architecture, *not* the paper's
equal-size baseline, to tell whether test objects that defeat the VFE encoder defeat a published
voxel classifier too. Its layers are the original's; the optimiser here is Adam (the original used
SGD with momentum) and there is no test-time voting over rotations.

This loop is separate from :mod:`vfe.train` on purpose: it has one loss, no priors and no decoder, and
needs neither DDP nor resume to be a fair baseline (it trains in minutes here). It keeps the same
data order rule (epoch permutation from ``default_rng([seed, epoch])``), bf16 autocast and atomic
checkpoints (:func:`vfe.checkpoint.save_checkpoint`).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from vfe.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from vfe.dataset import VoxelDataset
from vfe.fileio import write_json
from vfe.model import FACTORS, Encoder, VFEConfig
from vfe.protocol import centre_translation, test_samples
from vfe.splits import VAL_FRACTION, VAL_SEED, split_indices, split_names

INPUTS = ("single", "full")
ARCHS = ("vfe", "voxnet")


class SoftmaxClassifier(nn.Module):
    """Encoder q_φ + one dense layer: (N, 1, G, G, G) -> (N, C) logits."""

    def __init__(self, cfg: VFEConfig):
        super().__init__()
        self.cfg = cfg
        self.grid = cfg.grid
        self.encoder = Encoder(cfg)
        self.head = nn.Linear(cfg.z_dim, cfg.n_classes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        mu = self.encoder(x)["mu"]
        return self.head(torch.cat([mu[f] for f in FACTORS], dim=1).float())


class VoxNet(nn.Module):
    """VoxNet: (N, 1, G, G, G) -> (N, C) logits. For G = 32: Conv3d(32, 5, stride 2) -> 14³,
    Conv3d(32, 3) -> 12³, max-pool 2 -> 6³, dense 128, dense C; leaky ReLU (0.1) after the
    convolutions, dropout 0.2 / 0.3 / 0.4 after conv 1, the pool and the hidden dense layer."""

    def __init__(self, grid: int, n_classes: int):
        super().__init__()
        s = ((grid - 5) // 2 + 1 - 2) // 2
        if s < 1:
            raise ValueError(f"VoxNet needs a grid of at least 10 voxels, got {grid}")
        self.grid = grid
        self.net = nn.Sequential(
            nn.Conv3d(1, 32, 5, stride=2), nn.LeakyReLU(0.1), nn.Dropout(0.2),
            nn.Conv3d(32, 32, 3), nn.LeakyReLU(0.1), nn.MaxPool3d(2), nn.Dropout(0.3),
            nn.Flatten(), nn.Linear(32 * s ** 3, 128), nn.ReLU(), nn.Dropout(0.4), nn.Linear(128, n_classes))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x).float()


def build_classifier(arch: str, cfg: VFEConfig) -> nn.Module:
    """The classifier network of ``arch`` ("vfe": :class:`SoftmaxClassifier`, "voxnet": :class:`VoxNet`)."""
    if arch == "vfe":
        return SoftmaxClassifier(cfg)
    if arch == "voxnet":
        return VoxNet(cfg.grid, cfg.n_classes)
    raise ValueError(f"arch must be one of {ARCHS}, got {arch!r}")


class LoadedClassifier:
    """A trained baseline behind ``predict(grids) -> labels``."""

    def __init__(self, model: SoftmaxClassifier, input_kind: str, classes: list[str], device="cpu"):
        self.model = model.to(device).eval()
        self.input = input_kind
        self.classes = classes
        self.device = torch.device(device)

    @torch.inference_mode()
    def probabilities(self, grids, batch: int = 256) -> np.ndarray:
        """(N, C) softmax class probabilities of (N, G, G, G) grids."""
        g = self.model.grid
        arr = np.asarray(grids)
        if arr.ndim != 4 or arr.shape[1:] != (g, g, g):
            raise ValueError(f"grids must have shape (N, {g}, {g}, {g}), got {arr.shape}")
        out = []
        for i in range(0, len(arr), batch):
            x = torch.from_numpy(arr[i:i + batch]).float()[:, None].to(self.device)
            out.append(torch.softmax(self.model(x).float(), 1).cpu().numpy())
        return np.concatenate(out) if out else np.zeros((0, len(self.classes)), np.float32)

    def predict(self, grids, batch: int = 256) -> np.ndarray:
        """(N,) the most probable class of each grid."""
        return self.probabilities(grids, batch).argmax(1)


def _inputs(ds: VoxelDataset, idx: np.ndarray, kind: str) -> torch.Tensor:
    grids = ds.single_views(idx) if kind == "single" else ds.full_shapes(idx)
    return torch.from_numpy(grids).float()[:, None]


def train_classifier(data: str, input_kind: str, out: str, epochs: int = 8, batch_size: int = 64,
                     lr: float = 1e-3, seed: int = 0, model_overrides: dict | None = None,
                     time_budget_s: float | None = None, progress: bool = True, arch: str = "vfe",
                     val_fraction: float | None = VAL_FRACTION, val_seed: int = VAL_SEED,
                     val_split: str = "val", augment_stretch: float = 1.0, ema: float = 0.0,
                     augment_cutout: float = 0.0) -> dict:
    """Train the baseline; writes ``out/model.pt`` and ``out/metrics.json``; returns the metrics.
    ``val_split``: "val" (vfe.splits' random draw) or "val_shift" (held-out shape clusters) is held
    out and scored as ``val_accuracy``; training uses the train split without it. ``augment_stretch``
    m > 1 stretches each training sample per axis (:meth:`VoxelDataset.stretched`; 1 = off);
    ``augment_cutout`` f > 0 removes one image-space patch from each training single view
    (:func:`vfe.voxel.cutout_grids`; single-view input only; 0 = off). ``ema`` d in
    (0, 1) also keeps an exponential moving average of the weights and BatchNorm statistics (decay d per
    step, :class:`torch.optim.swa_utils.AveragedModel`), written to ``out/model_ema.pt`` and scored under
    ``metrics["ema"]``; it is a shadow copy, so the trained weights (``model.pt``, ``val_accuracy``) are
    the same as without it, and one run gives the paired comparison of the two."""
    from tqdm import tqdm

    from vfe.runtime import bf16_supported, guard_bf16_convs
    from vfe.train import weight_average

    if input_kind not in INPUTS:
        raise ValueError(f"input must be one of {INPUTS}, got {input_kind!r}")
    if val_split not in ("val", "val_shift"):
        raise ValueError(f"val_split must be 'val' or 'val_shift', got {val_split!r}")
    if arch not in ARCHS:
        raise ValueError(f"arch must be one of {ARCHS}, got {arch!r}")
    if not 1.0 <= augment_stretch <= 1.4:
        raise ValueError(f"augment_stretch must be in [1, 1.4] (1 = off), got {augment_stretch!r}")
    if not 0.0 <= augment_cutout < 1.0:
        raise ValueError(f"augment_cutout must be in [0, 1) (0 = off), got {augment_cutout!r}")
    if augment_cutout > 0 and input_kind != "single":
        raise ValueError(f"augment_cutout removes a patch of a single view; input {input_kind!r} has none")
    if not 0.0 <= ema < 1.0:
        raise ValueError(f"ema must be a decay in [0, 1) (0 = off), got {ema!r}")
    if arch != "vfe" and model_overrides:
        raise ValueError(f"model overrides (VFEConfig fields) apply to arch 'vfe' only, not {arch!r}")
    ds = VoxelDataset.load(data)
    torch.manual_seed(seed)
    cfg = VFEConfig.from_dict({**(model_overrides or {}), "grid": ds.grid, "n_classes": len(ds.classes)})
    model = build_classifier(arch, cfg)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    averaged = weight_average(model, ema)  # before the first step's bf16 check may wrap layers
    bf16 = bf16_supported()
    bf16_fp32_layers = None
    # train on the train split without the validation models (vfe.splits); val_fraction None: on all of it
    held_out = val_fraction is not None and val_fraction > 0
    rest = split_names({"val": val_split})[0]  # the train split without the held-out one
    train_idx = split_indices(ds, rest, val_fraction, val_seed) if held_out else ds.indices("train")
    if input_kind == "full":  # one full shape per (model, view): the noisy copies share it
        train_idx = train_idx[~ds.noisy[train_idx]]
    test_idx = test_samples(ds, "test")  # the samples vfe.evaluate scores the MLE on
    val_idx = test_samples(ds, val_split, val_fraction=val_fraction, val_seed=val_seed) if held_out else None
    t0 = time.perf_counter()
    history = []
    for epoch in range(epochs):
        model.train()
        perm = np.random.default_rng([seed, epoch]).permutation(train_idx)
        bar = tqdm(range(0, len(perm), batch_size), desc=f"epoch {epoch}", disable=not progress, leave=False)
        losses = []
        for s in bar:
            idx = np.sort(perm[s:s + batch_size])
            if len(idx) < 2:
                continue
            if augment_stretch > 1.0:  # the stored translation labels, as _inputs
                rng = np.random.default_rng([seed, epoch, s, 29])
                v, f = ds.stretched(idx, rng, augment_stretch, shapes=input_kind == "full")
                x = torch.from_numpy(v if input_kind == "single" else f).float()[:, None]
            else:
                x = _inputs(ds, idx, input_kind)
            if augment_cutout > 0:  # its own generator: the stretch's draws stay those of a run without it
                from vfe.voxel import cutout_grids

                v = cutout_grids(x[:, 0].numpy() > 0.5, np.random.default_rng([seed, epoch, s, 31]), augment_cutout)
                x = torch.from_numpy(v).float()[:, None]
            y = torch.from_numpy(ds.label_class[idx].astype(np.int64))
            if bf16 and bf16_fp32_layers is None:  # once: the layers this CPU's bf16 kernels get wrong
                bf16_fp32_layers = guard_bf16_convs(model, lambda x=x: model(x))
                if bf16_fp32_layers:
                    print(f"vfe.classifier: bf16 kernels wrong on this CPU for {', '.join(bf16_fp32_layers)}: "
                          f"those run in fp32", file=sys.stderr)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                logits = model(x)
            loss = nn.functional.cross_entropy(logits.float(), y)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if averaged is not None:
                averaged.update_parameters(model)
            losses.append(loss.item())
            bar.set_postfix(loss=f"{np.mean(losses[-50:]):.3f}")
        history.append({"epoch": epoch, "loss": float(np.mean(losses))})
        if time_budget_s is not None and time.perf_counter() - t0 > time_budget_s:
            break
    def accuracy(idx, net=model):
        if idx is None or not len(idx):
            return None
        clf = LoadedClassifier(net, input_kind, ds.classes)
        centre = np.full(len(idx), centre_translation(ds))
        grids = ds.single_views(idx, centre) if input_kind == "single" else ds.full_shapes(idx, centre)
        return float((clf.predict(grids) == ds.label_class[idx]).mean())

    metrics = {"input": input_kind, "arch": arch, "model_overrides": dict(model_overrides or {}),
               "augment_stretch": augment_stretch, "augment_cutout": augment_cutout,
               "val_accuracy": accuracy(val_idx),
               "test_accuracy": accuracy(test_idx), "epochs": len(history), "history": history,
               "seconds": round(time.perf_counter() - t0, 1), "data": str(data), "train_samples": int(len(train_idx)),
               "val_split": val_split if held_out else None,
               "val_fraction": val_fraction if held_out else None, "val_seed": val_seed if held_out else None,
               "val_samples": int(len(val_idx)) if val_idx is not None else 0,
               "bf16": bf16, "bf16_fp32_layers": bf16_fp32_layers or [],
               "ema": None if averaged is None else {
                   "decay": ema, "steps": int(averaged.n_averaged), "val_accuracy": accuracy(val_idx, averaged.module),
                   "test_accuracy": accuracy(test_idx, averaged.module)}}
    outp = Path(out)
    head = {"model_config": cfg.to_dict(), "kind": "softmax_classifier", "arch": arch, "input": input_kind,
            "meta": {"classes": ds.classes, "grid": ds.grid}}
    save_checkpoint(outp / "model.pt", {**head, "model": model.state_dict(), "metrics": metrics})
    if averaged is not None:  # its own scores at the top level of its metrics
        save_checkpoint(outp / "model_ema.pt", {**head, "model": averaged.module.state_dict(),
                                                "metrics": {**metrics, **metrics["ema"], "weights": "ema"}})
    else:  # an average from an earlier run in this folder would not belong to this metrics.json
        (outp / "model_ema.pt").unlink(missing_ok=True)
    write_json(outp / "metrics.json", metrics)
    return metrics


def load_classifier(path, device="cpu") -> LoadedClassifier:
    state = load_checkpoint(path)
    if state.get("kind") != "softmax_classifier":
        raise CheckpointError(f"checkpoint {path} is not a softmax classifier (kind={state.get('kind')!r})")
    arch = state.get("arch", "vfe")  # checkpoints from before --arch are all "vfe"
    try:
        model = build_classifier(arch, VFEConfig.from_dict(state["model_config"]))
        model.load_state_dict(state["model"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise CheckpointError(f"checkpoint {path}: cannot build its {arch!r} classifier ({exc})") from exc
    return LoadedClassifier(model, state["input"], state["meta"]["classes"], device)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m vfe.classifier", description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--input", choices=INPUTS, required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--epochs", type=int, default=8)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--time-budget-s", type=float, default=None)
    ap.add_argument("--model", default=None, help="YAML/JSON dict of VFEConfig overrides (same as the VAE's)")
    ap.add_argument("--arch", choices=ARCHS, default="vfe",
                    help="vfe: the VFE encoder + a dense layer (the paper's baseline); voxnet: VoxNet (a reference)")
    ap.add_argument("--val-fraction", type=float, default=VAL_FRACTION,
                    help="fraction of each class's train models held out for val_accuracy (vfe.splits); 0: train "
                         f"on the whole train split (default {VAL_FRACTION})")
    ap.add_argument("--val-seed", type=int, default=VAL_SEED)
    ap.add_argument("--val-split", choices=("val", "val_shift"), default="val",
                    help="the held-out split: vfe.splits' random draw (default) or the held-out shape clusters")
    ap.add_argument("--threads", type=int, default=None,
                    help="torch CPU threads (default: torch's, every core); give 1 when several runs share the "
                         "machine, whose threads would otherwise oversubscribe the cores")
    ap.add_argument("--augment-stretch", type=float, default=1.0, metavar="M",
                    help="stretch each training sample per axis by factors log-uniform in [1/M, M], the view's "
                         "largest extent kept (vfe.voxel.stretch_factors); 1 = off (default)")
    ap.add_argument("--augment-cutout", type=float, default=0.0, metavar="F",
                    help="remove one image-space patch from each training single view, its sides up to F of the "
                         "view's extent (vfe.voxel.cutout_grids: approximates what an occluder hides); 0 = off "
                         "(default); single-view input only")
    ap.add_argument("--ema", type=float, default=0.0, metavar="D",
                    help="also keep an exponential moving average of the weights (decay D per step, e.g. 0.999), "
                         "saved as model_ema.pt and scored as metrics['ema']; 0 = off (default)")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    if not 0.0 <= args.ema < 1.0:
        ap.error(f"--ema must be a decay in [0, 1) (0 = off), got {args.ema}")
    if not 1.0 <= args.augment_stretch <= 1.4:
        ap.error(f"--augment-stretch must be in [1, 1.4] (1 = off), got {args.augment_stretch}")
    if not 0.0 <= args.augment_cutout < 1.0:
        ap.error(f"--augment-cutout must be in [0, 1) (0 = off), got {args.augment_cutout}")
    if args.augment_cutout > 0 and args.input != "single":
        ap.error(f"--augment-cutout removes a patch of a single view; --input {args.input} has none")
    if args.threads is not None:
        if args.threads < 1:
            ap.error(f"--threads must be >= 1, got {args.threads}")
        torch.set_num_threads(args.threads)
    from vfe.config import ConfigError, check_values, parse_value

    overrides = None
    if args.model:
        try:
            overrides = parse_value(args.model)
            if not isinstance(overrides, dict):
                raise ConfigError(f"must be a YAML/JSON mapping of VFEConfig fields, got {args.model!r}")
            overrides = check_values({"model": overrides}, {"model": VFEConfig})["model"]
        except ConfigError as err:
            ap.error(f"--model: {err}")
    m = train_classifier(args.data, args.input, args.out, args.epochs, args.batch_size, args.lr, args.seed,
                         overrides, args.time_budget_s, progress=not args.no_progress, arch=args.arch,
                         val_fraction=args.val_fraction, val_seed=args.val_seed, val_split=args.val_split,
                         augment_stretch=args.augment_stretch, ema=args.ema, augment_cutout=args.augment_cutout)
    print(json.dumps({k: v for k, v in m.items() if k != "history"}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
