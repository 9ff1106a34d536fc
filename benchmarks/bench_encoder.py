"""Speed of the VFE encoder and of a training step on this machine; prints one JSON object.

    python benchmarks/bench_encoder.py [--checkpoint runs/vae/procedural/last.pt] [--threads 2]
    python benchmarks/bench_encoder.py --model "{enc_channels: [16, 32, 64, 64, 64, 128, 128, 128, 256]}"

Reports encodings/s of single views at batch 1, 8 and 64 (eval mode, ``torch.no_grad``, fp32 and
bf16 autocast, channels_last_3d), training samples/s (bf16 and fp32, batch ``--train-batch``, the full
loss of :func:`vfe.losses.vfe_loss`), parameter counts and the checkpoint size. Without a checkpoint
the model is the default :class:`vfe.model.VFEConfig` at random init (10 classes, 1000 instances, 12
views, 5 translations), with ``--model`` (a YAML/JSON dict of :class:`VFEConfig` fields, as
``python -m vfe.classifier --model``) applied on top, and the checkpoint size is that of a saved
training checkpoint (weights + Adam state; ``weights_only_bytes`` is the same without the optimizer,
what a bundled checkpoint needs).
``--layers`` times every conv layer alone (forward, forward + backward, GFLOP/s): where a step goes.
``--reference-convt`` also times the step with the decoder's last layer as the plain
``nn.ConvTranspose3d`` it replaces (:class:`vfe.model.SubpixelConvTranspose3d`), interleaved, and
reports the ratio. ``--loss`` (a YAML/JSON dict of :class:`vfe.losses.LossConfig` fields, e.g.
``"{rc_fraction: 0.25}"``) sets the training step's loss; ``--versus-default`` times the step of the
default model and loss interleaved with the one of ``--model``/``--loss`` and reports the ratio.
``gemm_fp32_gflop_per_s`` is a 1024³ fp32 matmul at the same threads: the rate the convolutions'
GFLOP/s compare against. Each number is the best of ``--repeats`` timed runs: on a shared machine the best is the
least disturbed one. Compare variants within one run.

What earlier runs of it measured (the architecture choice, bf16 against fp32): docs/results/model.md.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import torch

from vfe.checkpoint import load_model, save_checkpoint
from vfe.losses import LossConfig
from vfe.model import FACTORS, VFE, SubpixelConvTranspose3d, VFEConfig, count_parameters
from vfe.runtime import bf16_supported, guard_bf16_convs
from vfe.train import _TrainModule


def _best(fn, repeats: int, inner: int) -> float:
    """Seconds per call of fn, best of ``repeats`` runs of ``inner`` calls (after a warm-up)."""
    fn()
    fn()
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(inner):
            fn()
        best = min(best, (time.perf_counter() - t) / inner)
    return best


def bench_encode(model: VFE, batch: int, bf16: bool, repeats: int) -> float:
    g = model.cfg.grid
    gen = torch.Generator().manual_seed(batch)
    x = (torch.rand(batch, 1, g, g, g, generator=gen) < 0.05).float()
    x = x.contiguous(memory_format=torch.channels_last_3d)
    enc = model.encoder.eval()

    def run():
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            enc(x)

    inner = max(1, 64 // batch)
    return batch / _best(run, repeats, inner)


def reference_convt(model: VFE) -> VFE:
    """``model`` with the decoder's :class:`vfe.model.SubpixelConvTranspose3d` layers replaced by plain
    ``nn.ConvTranspose3d`` of the same weights (the computation before the sub-pixel form)."""
    convs = model.decoder.convs
    for i, layer in enumerate(convs):
        if isinstance(layer, SubpixelConvTranspose3d):
            convs[i] = _plain_convt(layer)
    return model


def _plain_convt(layer: SubpixelConvTranspose3d) -> torch.nn.ConvTranspose3d:
    ref = torch.nn.ConvTranspose3d(layer.in_channels, layer.out_channels, 4, stride=2, padding=1,
                                   bias=layer.bias is not None)
    ref.load_state_dict(layer.state_dict())
    return ref


def train_step(cfg: VFEConfig, batch: int, bf16: bool, reference: bool = False,
               loss_cfg: LossConfig | None = None):
    """A training step of a fresh model on a fixed random batch (a closure): forward, full loss,
    backward, Adam step."""
    torch.manual_seed(0)
    model = VFE(cfg)
    if reference:
        model = reference_convt(model)
    model = model.to(memory_format=torch.channels_last_3d).train()
    net = _TrainModule(model, loss_cfg or LossConfig())
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    g = cfg.grid
    gen = torch.Generator().manual_seed(1)
    x = (torch.rand(batch, 1, g, g, g, generator=gen) < 0.05).float()
    x = x.contiguous(memory_format=torch.channels_last_3d)
    target = torch.rand(batch, 1, g, g, g, generator=gen) < 0.1
    labels = {f: torch.randint(0, cfg.n_labels[f], (batch,), generator=gen) for f in FACTORS}
    if bf16:  # as vfe.train does: the layers this CPU's bf16 kernels get wrong run in fp32
        guard_bf16_convs(model, lambda: net(x, target, labels), channels_last=True)

    def step():
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            terms = net(x, target, labels)
        opt.zero_grad(set_to_none=True)
        terms["loss"].backward()
        opt.step()

    return step


def bench_train(cfg: VFEConfig, batch: int, bf16: bool, repeats: int, loss_cfg: LossConfig | None = None) -> float:
    return batch / _best(train_step(cfg, batch, bf16, loss_cfg=loss_cfg), repeats, 2)


def bench_train_pair(steps: list, batch: int, repeats: int, inner: int = 3) -> tuple[float, float]:
    """Samples/s of two training steps (closures of :func:`train_step`), timed in alternating blocks of
    ``inner`` steps (best block of each): the machine's load drifts, so the two see the same load."""
    for step in steps:  # warm-up: oneDNN builds its primitives on the first calls
        step()
        step()
    best = [float("inf"), float("inf")]
    for _ in range(repeats):
        for k, step in enumerate(steps):
            t = time.perf_counter()
            for _ in range(inner):
                step()
            best[k] = min(best[k], (time.perf_counter() - t) / inner)
    return batch / best[0], batch / best[1]


def gemm_rate(repeats: int, n: int = 1024) -> float:
    """GFLOP/s of an n³ fp32 matmul at the current threads: the roofline a convolution's rate meets."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    return 2 * n ** 3 / _best(lambda: a @ b, repeats, 4) / 1e9


def _conv_macs(layer: torch.nn.Module, x_shape, y_shape) -> float:
    """Multiply-accumulates of one conv layer on one sample (a transposed one counted over its input)."""
    k = math.prod(layer.kernel_size)
    if isinstance(layer, torch.nn.ConvTranspose3d):
        return math.prod(x_shape[2:]) * k * layer.in_channels * layer.out_channels
    return math.prod(y_shape[2:]) * k * layer.in_channels * layer.out_channels


def bench_layers(model: VFE, batch: int, repeats: int) -> list[dict]:
    """Every conv layer of the encoder and decoder timed alone (fp32, channels_last_3d, the shapes it
    sees in the model): forward, and forward + backward to its input and weights (the first encoder
    layer to its weights only, as in training), with the forward's GFLOP/s. The decoder's sub-pixel
    layers are also timed as the plain ConvTranspose3d they replace. GFLOP/s counts a layer's multiply-adds
as computed directly (a transposed convolution's over its input), so a sub-pixel layer's figure is
that of the transposed convolution it stands for."""
    rows = []
    g = model.cfg.grid
    for part, convs, shape in (("encoder", model.encoder.convs, (batch, 1, g, g, g)),
                               ("decoder", model.decoder.convs,
                                (batch, model.decoder.c0, *(3 * [model.cfg.dec_in_spatial])))):
        first = part == "encoder"  # the input needs no gradient only at the network's input
        for i, layer in enumerate(convs):
            if not isinstance(layer, (torch.nn.Conv3d, torch.nn.ConvTranspose3d)):
                continue
            variants = [(type(layer).__name__, layer)]
            if isinstance(layer, SubpixelConvTranspose3d):
                variants.append(("ConvTranspose3d (reference)",
                                 _plain_convt(layer).to(memory_format=torch.channels_last_3d)))
            x = torch.randn(shape).contiguous(memory_format=torch.channels_last_3d).requires_grad_(not first)
            for name, mod in variants:
                with torch.no_grad():
                    y = mod(x)
                grad = torch.randn_like(y)
                wrt = [*mod.parameters()] + ([x] if not first else [])
                fwd = _best(lambda mod=mod, x=x: mod(x), repeats, 2)
                both = _best(lambda mod=mod, x=x, wrt=wrt, grad=grad: torch.autograd.grad(mod(x), wrt, grad),
                             repeats, 2)
                macs = _conv_macs(mod, x.shape, y.shape) * batch
                rows.append({"layer": f"{part}.convs.{i}", "type": name, "in": list(x.shape[1:]),
                             "out": list(y.shape[1:]), "fwd_ms": round(1000 * fwd, 2),
                             "fwd_bwd_ms": round(1000 * both, 2), "fwd_gflop_per_s": round(2 * macs / fwd / 1e9, 1)})
            shape = tuple(y.shape)
            first = False
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--train-batch", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--skip-train", action="store_true")
    ap.add_argument("--layers", action="store_true",
                    help="also time every conv layer alone (fp32, batch --train-batch): where a step goes")
    ap.add_argument("--reference-convt", action="store_true",
                    help="also time the training step with the decoder's last layer as a plain ConvTranspose3d "
                         "(the computation before SubpixelConvTranspose3d), interleaved with the default")
    ap.add_argument("--model", default=None,
                    help="YAML/JSON dict of VFEConfig overrides for the random-init model (not with --checkpoint)")
    ap.add_argument("--loss", default=None,
                    help="YAML/JSON dict of LossConfig fields for the training step, e.g. \"{rc_fraction: 0.25}\"")
    ap.add_argument("--versus-default", action="store_true",
                    help="also time the step of the default VFEConfig and LossConfig, interleaved with this "
                         "one's, and report the ratio")
    args = ap.parse_args(argv)
    for flag in ("reference_convt", "versus_default", "loss"):
        if getattr(args, flag) and args.skip_train:
            ap.error(f"--{flag.replace('_', '-')} applies to the training step; not with --skip-train")
    if args.reference_convt and args.versus_default:
        ap.error("--reference-convt and --versus-default each time a second step; give one of them")
    from vfe.config import ConfigError, parse_value

    def _dict_arg(name: str, text: str | None, what: str) -> dict:
        if not text:
            return {}
        try:
            d = parse_value(text)
        except ConfigError as err:
            ap.error(f"--{name}: {err}")
        if not isinstance(d, dict):
            ap.error(f"--{name} must be a YAML/JSON dict of {what} fields, got {text!r}")
        return d

    overrides = _dict_arg("model", args.model, "VFEConfig")
    if overrides and args.checkpoint:
        ap.error("--model applies to the random-init model; it cannot be combined with --checkpoint")
    try:
        loss_cfg = LossConfig.from_dict(_dict_arg("loss", args.loss, "LossConfig"))
    except (TypeError, ValueError) as exc:
        ap.error(f"--loss: {exc}")
    if args.versus_default and args.checkpoint:
        ap.error("--versus-default compares random-init models; it cannot be combined with --checkpoint")
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    if args.checkpoint:
        model, _ = load_model(args.checkpoint)
        ckpt_bytes = os.path.getsize(args.checkpoint)
        source = str(args.checkpoint)
        cfg = model.cfg
    else:
        base = {"n_classes": 10, "n_instances": 1000, "n_viewpoints": 12, "n_translations": 5}
        try:
            cfg = VFEConfig.from_dict({**base, **overrides})
        except (TypeError, ValueError) as exc:
            ap.error(f"--model: {exc}")
        model = VFE(cfg).eval()
        opt = torch.optim.Adam(model.parameters())
        for p in model.parameters():  # materialise Adam state as a real training checkpoint has it
            p.grad = torch.zeros_like(p)
        opt.step()
        with tempfile.TemporaryDirectory() as d:
            path = Path(d) / "c.pt"
            save_checkpoint(path, {"model": model.state_dict(), "model_config": cfg.to_dict(),
                                   "optimizer": opt.state_dict()})
            ckpt_bytes = path.stat().st_size
        source = "random init, default VFEConfig" + (f" + {overrides}" if overrides else "")
    if args.loss:
        source += f"; loss {args.loss}"
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "w.pt"
        save_checkpoint(path, {"model": model.state_dict(), "model_config": cfg.to_dict()})
        weights_bytes = path.stat().st_size
    model = model.to(memory_format=torch.channels_last_3d)
    bf16 = bf16_supported()
    out = {
        "source": source,
        "threads": torch.get_num_threads(),
        "gemm_fp32_gflop_per_s": round(gemm_rate(args.repeats), 1),
        "bf16_supported": bf16,
        "params": {"total": count_parameters(model), "encoder": count_parameters(model.encoder),
                   "decoder": count_parameters(model.decoder), "priors": count_parameters(model.priors)},
        "checkpoint_bytes": ckpt_bytes,          # the file / a training checkpoint (weights + Adam)
        "weights_only_bytes": weights_bytes,     # model state + config, no optimizer
        "encodings_per_s": {},
        "encode_ms": {},
    }
    for prec in (["fp32", "bf16"] if bf16 else ["fp32"]):
        for b in (1, 8, 64):
            r = bench_encode(model, b, prec == "bf16", args.repeats)
            out["encodings_per_s"][f"{prec}_b{b}"] = round(r, 1)
            out["encode_ms"][f"{prec}_b{b}"] = round(1000 * b / r, 2)
    if not args.skip_train:
        out["train_samples_per_s"] = {}
        for prec in (["bf16", "fp32"] if bf16 else ["fp32"]):
            key, b16 = f"{prec}_b{args.train_batch}", prec == "bf16"
            if not (args.reference_convt or args.versus_default):
                out["train_samples_per_s"][key] = round(bench_train(cfg, args.train_batch, b16,
                                                                    args.repeats, loss_cfg), 1)
                continue
            mine = train_step(cfg, args.train_batch, b16, loss_cfg=loss_cfg)
            if args.reference_convt:
                other = train_step(cfg, args.train_batch, b16, reference=True, loss_cfg=loss_cfg)
                name = "reference_convt"
            else:
                other = train_step(VFEConfig.from_dict(base), args.train_batch, b16)
                name = "default"
            new, ref = bench_train_pair([mine, other], args.train_batch, args.repeats)
            out["train_samples_per_s"][key] = round(new, 1)
            out["train_samples_per_s"][f"{key}_{name}"] = round(ref, 1)
            out["train_samples_per_s"][f"{key}_speedup"] = round(new / ref, 3)
    if args.layers:
        out["layers_fp32"] = bench_layers(model, args.train_batch, args.repeats)
    json.dump(out, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
