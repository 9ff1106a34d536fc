"""Short runs that compare loss weights by early MLE accuracy (the measurement behind configs/vae/*.yaml).

    python scripts/loss_weight_sweep.py --data data/procedural_12v.npz --rc-weight 0.01 --steps 450

Trains the default VFE for ``--steps`` batches of 32 from the config's settings with ``loss.rc_weight``
(and ``--kl-weight``) replaced, then prints the MLE accuracy on a seeded random subset of 800 test
single views (all classes). One thread; compare runs made side by side.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from vfe.dataset import VoxelDataset
from vfe.losses import LossConfig, gaussian_class_loglik
from vfe.model import VFE
from vfe.runtime import bf16_supported, guard_bf16_convs
from vfe.train import _to_batch, _TrainModule, load_config, model_config_for, split_indices


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="configs/vae/procedural.yaml")
    ap.add_argument("--data", default="data/procedural_12v.npz")
    ap.add_argument("--rc-weight", type=float, required=True)
    ap.add_argument("--kl-weight", type=float, default=1.0)
    ap.add_argument("--steps", type=int, default=450)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = load_config(args.config, [f"data.path={args.data}"])
    ds = VoxelDataset.load(args.data)
    torch.manual_seed(args.seed)
    model = VFE(model_config_for(cfg, ds)).to(memory_format=torch.channels_last_3d)
    loss = LossConfig.from_dict({**cfg["loss"], "rc_weight": args.rc_weight, "kl_weight": args.kl_weight})
    net = _TrainModule(model, loss)
    opt = torch.optim.Adam(model.parameters(), lr=float(cfg["train"]["lr"]))
    train_idx, _ = split_indices(ds, cfg["data"], args.seed)
    test = ds.indices("test")
    val = np.sort(np.random.default_rng(1).choice(test, 800, replace=False))
    perm = np.random.default_rng(args.seed).permutation(train_idx)
    bf16 = bf16_supported()  # bf16 only where native, its wrong layers in fp32 (vfe.runtime), as vfe.train
    for i in range(args.steps):
        x, t, lab = _to_batch(ds, perm[i * 32:(i + 1) * 32], True)
        if bf16 and i == 0:
            guard_bf16_convs(model, lambda x=x, t=t, lab=lab: net(x, t, lab), channels_last=True)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            terms = net(x, t, lab)
        opt.zero_grad()
        terms["loss"].backward()
        opt.step()
    model.eval()
    correct = 0
    with torch.no_grad():
        for s in range(0, len(val), 200):
            x, _, lab = _to_batch(ds, val[s:s + 200], True)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                out = model(x, sample=False)
            pred = gaussian_class_loglik(out["mu"]["class"], model.prior_means("class").float()).argmax(1)
            correct += int((pred == lab["class"]).sum())
    print(json.dumps({"rc_weight": args.rc_weight, "kl_weight": args.kl_weight, "steps": args.steps,
                      "mle_accuracy": correct / len(val), "val_samples": len(val)}))


if __name__ == "__main__":
    main()
