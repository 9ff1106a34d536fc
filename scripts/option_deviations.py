"""Where a teacher-prior option policy (agents/prior_policy.py) leaves its rule: plays seeded episodes
of the policy's own run env (train split by default) and counts the decisions whose argmax differs
from ``frontier_rule``, by (rule option, chosen option) kind, with the chosen slot's evidence.
It also reports how near the policy is to leaving the rule: the margin max_{a ≠ rule} h_a − h_rule of
the learned head's logits h (``action_net``, before the prior), which must exceed the prior logit β
for the argmax to leave the rule.

    python scripts/option_deviations.py --policy agents/policies/small_prior/model.zip --episodes 40 --seed 72000
"""

from __future__ import annotations

import argparse
import collections
import json

import numpy as np
import torch

from agents.options import OptionEnv, option_name
from agents.prior_policy import TeacherPriorPolicy, frontier_rule
from agents.rollout import env_kwargs, episode_seeds, make_env, run_config_of


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", required=True, help="model.zip of a run with policy.teacher_prior")
    ap.add_argument("--episodes", type=int, default=40)
    ap.add_argument("--seed", type=int, default=72000)
    ap.add_argument("--split", default="train", choices=("train", "eval"))
    args = ap.parse_args(argv)
    if args.episodes < 1:
        ap.error(f"--episodes must be >= 1, got {args.episodes}")
    from stable_baselines3 import PPO

    model = PPO.load(args.policy)
    if not isinstance(model.policy, TeacherPriorPolicy):
        ap.error(f"--policy {args.policy}: not a TeacherPriorPolicy model (train with policy.teacher_prior)")
    cfg = run_config_of(args.policy)
    env = OptionEnv(make_env(env_kwargs(cfg["env"], split=args.split)), **cfg["options"])
    k_slots = env.unwrapped.cfg.n_slots
    kinds, rows, total, margins = collections.Counter(), [], 0, []
    for seed in episode_seeds(args.episodes, args.seed):
        obs, _ = env.reset(seed=seed)
        for i in range(10_000):
            a = int(model.predict(obs, deterministic=True)[0])
            o = model.policy.obs_to_tensor(obs)[0]
            rule = int(frontier_rule(o, model.policy.belief_threshold)[0])
            # the learned head's logits up to a constant (log-softmax), which the margin does not see
            learned = (model.policy.get_distribution(o).distribution.logits - model.policy.prior(o))[0]
            margins.append(float(torch.cat([learned[:rule], learned[rule + 1:]]).max() - learned[rule]))
            total += 1
            if a != rule:
                kinds[f"{option_name(rule, k_slots).split('[')[0]} -> {option_name(a, k_slots).split('[')[0]}"] += 1
                if a >= 2:
                    k = (a - 2) % k_slots
                    filled = bool(obs["landmark_mask"][k] > 0.5)
                    rows.append({"episode_seed": seed, "decision": i, "slot_filled": filled,
                                 "b_target": round(float(obs["landmark_target"][k]), 3),
                                 "classified": filled and bool(np.ptp(obs["landmark_logbelief"][k]) > 1e-4),
                                 "range_m": round(float(np.hypot(*obs["landmark_position"][k])), 2)})
            obs, _, term, trunc, _ = env.step(a)
            if term or trunc:
                break
    env.close()
    named = [r for r in rows if r["slot_filled"]]
    print(json.dumps({"policy": args.policy, "split": args.split, "episodes": args.episodes, "seed": args.seed,
                      "decisions": total, "deviations": sum(kinds.values()), "by_kind": dict(kinds),
                      "to_empty_slot": len(rows) - len(named),
                      "to_unclassified_landmark": sum(not r["classified"] for r in named),
                      "to_classified_landmark": sum(r["classified"] for r in named),
                      "prior_logit": model.policy.prior_logit,
                      "learned_margin": {"mean": round(float(np.mean(margins)), 3),
                                         "p90": round(float(np.percentile(margins, 90)), 3),
                                         "max": round(float(np.max(margins)), 3),
                                         "above_prior": int(np.sum(np.array(margins) > model.policy.prior_logit))}},
                     indent=1))
    return 0


if __name__ == "__main__":
    with torch.no_grad():
        raise SystemExit(main())
