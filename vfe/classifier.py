"""The paper's discriminative baseline: the VFE encoder trained as a plain softmax classifier.

"The structure of the classifier is the same as the encoder of the VAE except for the last layer,
which consists of an additional dense layer with softmax activation." :class:`SoftmaxClassifier` is
:class:`vfe.model.Encoder` (same config, same size) whose μ output (all factors, Z values) feeds one
more dense layer to C logits. Trained with cross-entropy on single views or on full shapes::

    python -m vfe.classifier --data data/modelnet10_12v.npz --input single --out runs/clf_single
    python -m vfe.classifier --data data/modelnet10_12v.npz --input full --out runs/clf_full

This loop is separate from :mod:`vfe.train` on purpose: it has one loss, no priors and no decoder, and
needs neither DDP nor resume to be a fair baseline (it trains in minutes here). It keeps the same
data order rule (epoch permutation from ``default_rng([seed, epoch])``), bf16 autocast and atomic
checkpoints (:func:`vfe.checkpoint.save_checkpoint`).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from vfe.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from vfe.dataset import VoxelDataset
from vfe.model import FACTORS, Encoder, VFEConfig

INPUTS = ("single", "full")


class SoftmaxClassifier(nn.Module):
    """Encoder q_φ + one dense layer: (N, 1, G, G, G) -> (N, C) logits."""

    def __init__(self, cfg: VFEConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder(cfg)
        self.head = nn.Linear(cfg.z_dim, cfg.n_classes)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        mu = self.encoder(x)["mu"]
        return self.head(torch.cat([mu[f] for f in FACTORS], dim=1).float())


class LoadedClassifier:
    """A trained baseline behind ``predict(grids) -> labels``."""

    def __init__(self, model: SoftmaxClassifier, input_kind: str, classes: list[str], device="cpu"):
        self.model = model.to(device).eval()
        self.input = input_kind
        self.classes = classes
        self.device = torch.device(device)

    @torch.inference_mode()
    def predict(self, grids, batch: int = 256) -> np.ndarray:
        g = self.model.cfg.grid
        arr = np.asarray(grids)
        if arr.ndim != 4 or arr.shape[1:] != (g, g, g):
            raise ValueError(f"grids must have shape (N, {g}, {g}, {g}), got {arr.shape}")
        out = []
        for i in range(0, len(arr), batch):
            x = torch.from_numpy(arr[i:i + batch]).float()[:, None].to(self.device)
            out.append(self.model(x).argmax(1).cpu().numpy())
        return np.concatenate(out) if out else np.zeros(0, np.int64)


def _inputs(ds: VoxelDataset, idx: np.ndarray, kind: str) -> torch.Tensor:
    grids = ds.single_views(idx) if kind == "single" else ds.full_shapes(idx)
    return torch.from_numpy(grids).float()[:, None]


def train_classifier(data: str, input_kind: str, out: str, epochs: int = 8, batch_size: int = 64,
                     lr: float = 1e-3, seed: int = 0, model_overrides: dict | None = None,
                     time_budget_s: float | None = None, progress: bool = True) -> dict:
    """Train the baseline; writes ``out/model.pt`` and ``out/metrics.json``; returns the metrics."""
    from tqdm import tqdm

    from vfe.train import bf16_supported

    if input_kind not in INPUTS:
        raise ValueError(f"input must be one of {INPUTS}, got {input_kind!r}")
    ds = VoxelDataset.load(data)
    torch.manual_seed(seed)
    cfg = VFEConfig.from_dict({**(model_overrides or {}), "grid": ds.grid, "n_classes": len(ds.classes)})
    model = SoftmaxClassifier(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    bf16 = bf16_supported()
    train_idx = ds.indices("train")
    if input_kind == "full":  # one full shape per (model, view): the noisy copies share it
        train_idx = train_idx[~ds.noisy[train_idx]]
    test_idx = ds.indices("test")
    test_idx = test_idx[~ds.noisy[test_idx]]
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
            x = _inputs(ds, idx, input_kind)
            y = torch.from_numpy(ds.label_class[idx].astype(np.int64))
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                logits = model(x)
            loss = nn.functional.cross_entropy(logits.float(), y)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(loss.item())
            bar.set_postfix(loss=f"{np.mean(losses[-50:]):.3f}")
        history.append({"epoch": epoch, "loss": float(np.mean(losses))})
        if time_budget_s is not None and time.perf_counter() - t0 > time_budget_s:
            break
    clf = LoadedClassifier(model, input_kind, ds.classes)
    from vfe.evaluate import centre_translation

    centre = np.full(len(test_idx), centre_translation(ds))
    grids = ds.single_views(test_idx, centre) if input_kind == "single" else ds.full_shapes(test_idx, centre)
    acc = float((clf.predict(grids) == ds.label_class[test_idx]).mean())
    metrics = {"input": input_kind, "test_accuracy": acc, "epochs": len(history), "history": history,
               "seconds": round(time.perf_counter() - t0, 1), "data": str(data), "train_samples": int(len(train_idx))}
    outp = Path(out)
    save_checkpoint(outp / "model.pt", {"model": model.state_dict(), "model_config": cfg.to_dict(),
                                        "kind": "softmax_classifier", "input": input_kind,
                                        "meta": {"classes": ds.classes, "grid": ds.grid}, "metrics": metrics})
    from vfe.evaluate import write_json

    write_json(outp / "metrics.json", metrics)
    return metrics


def load_classifier(path, device="cpu") -> LoadedClassifier:
    state = load_checkpoint(path)
    if state.get("kind") != "softmax_classifier":
        raise CheckpointError(f"checkpoint {path} is not a softmax classifier (kind={state.get('kind')!r})")
    model = SoftmaxClassifier(VFEConfig.from_dict(state["model_config"]))
    model.load_state_dict(state["model"])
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
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    import yaml

    overrides = yaml.safe_load(args.model) if args.model else None
    m = train_classifier(args.data, args.input, args.out, args.epochs, args.batch_size, args.lr, args.seed,
                         overrides, args.time_budget_s, progress=not args.no_progress)
    print(json.dumps({k: v for k, v in m.items() if k != "history"}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
