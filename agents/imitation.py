"""Behaviour-cloning warm start for PPO: demonstrations of a scripted teacher, then supervised
pre-training of the SB3 policy (actor and critic) before ``PPO.learn``.

Why: on this 2-core machine PPO gets ~10⁵ env steps an hour, and from a random initialisation it
spends most of them learning to approach landmarks and to STOP near one. Starting from a clone of
the scripted heuristic and fine-tuning with RL is the recipe of PIRLNav (Ramrakhya et al., CVPR
2023, "Pretraining with Imitation and RL Finetuning for ObjectNav"): the RL phase starts from the
teacher's behaviour instead of rediscovering it (measured here, configs/ppo/search.yaml: 90k RL steps
after the clone raised eval success by 4.5 points, not significant, and left SPL level; README
"Agents"). As there, the critic is
pre-trained too (regression on the demonstrations' discounted returns), so the first PPO updates
do not follow the advantages of an untrained value function and wreck the cloned actor.

The teacher sees exactly the observations the student gets (no privileged state): the
``HeuristicAgent`` of :mod:`agents.baselines`, run on the training split.

``imitation`` (the library) has BC and DAgger, but it pulls its own dependency pins and does not
pre-train the critic; the loop below is ~40 lines over SB3's ``policy.evaluate_actions``.
"""

from __future__ import annotations

import time

import numpy as np


def collect_demonstrations(env, teacher, seeds: list[int], gamma: float) -> dict:
    """Run ``teacher`` for one episode per seed on ``env`` (reset(seed=s)).

    Returns {"obs": {key: (N, ...) float32}, "actions": (N,) int64, "returns": (N,) float32
    (discounted return from each step to the episode's end), "episodes": [per-episode metrics]}.
    """
    obs_buf: dict[str, list] = {}
    actions, returns, episodes = [], [], []
    for s in seeds:
        if hasattr(teacher, "reset"):
            teacher.reset(seed=int(s))
        obs, info = env.reset(seed=int(s))
        start, rewards = True, []
        while True:
            a, _ = teacher.predict(obs, episode_start=np.array([start]), deterministic=True)
            a = int(np.asarray(a).reshape(-1)[0])
            for k, v in obs.items():
                obs_buf.setdefault(k, []).append(np.asarray(v, dtype=np.float32))
            actions.append(a)
            obs, r, term, trunc, info = env.step(a)
            rewards.append(float(r))
            start = False
            if term or trunc:
                break
        g, ret = 0.0, np.zeros(len(rewards), np.float32)
        for i in range(len(rewards) - 1, -1, -1):
            g = rewards[i] + gamma * g
            ret[i] = g
        returns.append(ret)
        episodes.append({"seed": int(s), "success": float(info["is_success"]), "spl": float(info["spl"]),
                         "length": len(rewards), "return": float(sum(rewards))})
    if not actions:
        raise ValueError("collect_demonstrations: no seeds given")
    return {"obs": {k: np.stack(v) for k, v in obs_buf.items()},
            "actions": np.asarray(actions, np.int64), "returns": np.concatenate(returns),
            "episodes": episodes}


def pretrain_policy(policy, demos: dict, epochs: int = 10, batch_size: int = 256, lr: float = 1e-3,
                    vf_coef: float = 0.5, seed: int = 0, log=print) -> list[dict]:
    """Supervised pre-training of an SB3 ``ActorCriticPolicy`` on ``demos``: minimise
    −log π(a_teacher | o) + vf_coef · (V(o) − G)² over shuffled minibatches (Adam, its own
    optimiser; the PPO optimiser is untouched). Returns one dict per epoch (nll, accuracy, value
    MSE)."""
    import torch
    import torch.nn.functional as F

    obs = {k: torch.as_tensor(v) for k, v in demos["obs"].items()}
    acts = torch.as_tensor(demos["actions"])
    rets = torch.as_tensor(demos["returns"])
    n = len(acts)
    if n == 0:
        raise ValueError("pretrain_policy: empty demonstrations")
    opt = torch.optim.Adam(policy.parameters(), lr=lr)
    gen = torch.Generator().manual_seed(int(seed))
    policy.set_training_mode(True)
    history = []
    for ep in range(int(epochs)):
        t0 = time.perf_counter()
        perm = torch.randperm(n, generator=gen)
        tot = {"nll": 0.0, "acc": 0.0, "value_mse": 0.0}
        for lo in range(0, n, batch_size):
            idx = perm[lo:lo + batch_size]
            o = {k: v[idx] for k, v in obs.items()}
            values, logp, _ = policy.evaluate_actions(o, acts[idx])
            v_loss = F.mse_loss(values.flatten(), rets[idx])
            loss = -logp.mean() + vf_coef * v_loss
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), 0.5)
            opt.step()
            with torch.no_grad():
                pred = policy.get_distribution(o).distribution.probs.argmax(-1)
            m = len(idx)
            tot["nll"] += float(-logp.detach().mean()) * m
            tot["acc"] += float((pred == acts[idx]).float().mean()) * m
            tot["value_mse"] += float(v_loss.detach()) * m
        row = {"epoch": ep + 1, **{k: v / n for k, v in tot.items()}, "wall_s": time.perf_counter() - t0}
        history.append(row)
        log(f"[bc] epoch {ep + 1}/{epochs}: nll {row['nll']:.3f} action acc {row['acc']:.3f} "
            f"value mse {row['value_mse']:.2f}")
    policy.set_training_mode(False)
    return history
