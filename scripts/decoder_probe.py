"""Decoder-only probe: how much shape a finished run's latent holds.

    python scripts/decoder_probe.py --checkpoint runs/study/vae_rc0.002/last.pt \
        --data data/dev1000_extent.npz [--input mean|sample] [--steps 1500] [--val-samples 400]

The run's encoder is frozen (eval mode) and every train sample (noisy copies included, stored
translations) is encoded once; then only the decoder is trained, on (μ, s^f) (``--input mean``) or on
z = μ + σ·ε (``sample``, the ELBO's input), with the paper's L^rc (weight 1: no other term depends on
the decoder) and Adam (``--lr``, default 1e-3), batch 32. Every 250 steps it prints the validation IoU (clean views,
centred, ``--val-samples`` of them) at ``vfe.evaluate.RECON_THRESHOLDS`` (p ≥ t).
If IoU stays low while the decoder trains alone, the latent, not the decoder's training, limits reconstruction.
One thread; results: docs/results/modelnet10_study.md.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--data", required=True)
    ap.add_argument("--input", choices=("mean", "sample"), default="mean")
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--val-samples", type=int, default=400)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--fresh", action="store_true",
                    help="train a newly initialised decoder instead of the run's (same architecture unless "
                         "--dec-channels)")
    ap.add_argument("--dec-channels", default=None, metavar="C1,...,1",
                    help="a fresh decoder with these ConvTranspose3d output channels (the config's "
                         "dec_channels; the last must be 1): does a larger decoder read more from the latent?")
    ap.add_argument("--lr", type=float, default=1e-3,
                    help="Adam learning rate (the decoder starts from the run's weights; a finished run "
                         "ended near 1e-5, so 1e-3 first perturbs it)")
    args = ap.parse_args(argv)

    from vfe.checkpoint import load_model
    from vfe.dataset import VoxelDataset
    from vfe.evaluate import RECON_THRESHOLDS, iou
    from vfe.losses import reconstruction_loss
    from vfe.model import FACTORS
    from vfe.protocol import centre_translation, test_samples
    from vfe.splits import split_names

    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    ds = VoxelDataset.load(args.data)
    c = centre_translation(ds)
    model, state = load_model(args.checkpoint)
    # the checkpoint's own split: what it trained on, and what it held out
    rest, held = split_names((state.get("config") or {}).get("data"))
    tr = test_samples(ds, rest, include_noisy=True)
    va = test_samples(ds, held)
    va = np.sort(rng.choice(va, min(args.val_samples, len(va)), replace=False))
    model.eval()

    def encode(idx, translation):
        mus, sigmas = [], []
        with torch.no_grad():
            for i in range(0, len(idx), 256):
                x = torch.from_numpy(ds.single_views(idx[i:i + 256], translation=translation)).float()[:, None]
                e = model.encoder(x)
                mus.append(torch.cat([e["mu"][f] for f in FACTORS], 1))
                sigmas.append(torch.cat([e["sigma"][f] for f in FACTORS], 1))
        return torch.cat(mus), torch.cat(sigmas)

    t0 = time.perf_counter()
    mu_tr, s_tr = encode(tr, None)
    mu_va, _ = encode(va, c)
    print(f"encoded {len(tr)} train samples in {time.perf_counter() - t0:.0f} s; "
          f"mean posterior sigma {s_tr.mean().item():.3f}", flush=True)
    target_va = ds.full_shapes(va, translation=c)
    dec = model.decoder
    if args.fresh or args.dec_channels:
        import dataclasses

        from vfe.model import Decoder

        cfg = model.cfg
        if args.dec_channels:
            try:
                chans = tuple(int(c) for c in args.dec_channels.split(","))
            except ValueError:
                ap.error(f"--dec-channels expects comma-separated integers, got {args.dec_channels!r}")
            try:
                cfg = dataclasses.replace(cfg, dec_channels=chans)
            except ValueError as err:
                ap.error(f"--dec-channels {args.dec_channels}: {err}")
        dec = Decoder(cfg)
    print(f"decoder: {'fresh' if dec is not model.decoder else 'the run'}'s, channels {dec.cfg.dec_channels}, "
          f"{sum(p.numel() for p in dec.parameters()):,} parameters", flush=True)
    opt = torch.optim.Adam(dec.parameters(), lr=args.lr)

    def val_iou() -> dict:
        dec.eval()
        with torch.no_grad():
            p = torch.cat([dec(mu_va[i:i + 100]).sigmoid() for i in range(0, len(va), 100)])[:, 0].numpy()
        dec.train()
        return {t: round(float(iou(p >= t, target_va).mean()), 3) for t in RECON_THRESHOLDS}

    print("step 0", val_iou(), flush=True)
    dec.train()
    t0 = time.perf_counter()
    for step in range(1, args.steps + 1):
        b = rng.choice(len(tr), 32, replace=False)
        z = mu_tr[b] + (s_tr[b] * torch.randn_like(mu_tr[b]) if args.input == "sample" else 0.0)
        target = torch.from_numpy(ds.full_shapes(tr[b])).bool()[:, None]
        loss = reconstruction_loss(dec(z), target, 7.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if step % 250 == 0:
            print(f"step {step} ({time.perf_counter() - t0:.0f} s)", val_iou(), flush=True)


if __name__ == "__main__":
    main()
