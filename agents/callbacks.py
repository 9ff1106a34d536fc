"""SB3 callbacks of ``agents/train_ppo.py``: training-episode statistics (TensorBoard + CSV), periodic
evaluation on fixed seeded eval-split episodes, atomic checkpoints, and a critic warm-up after
behaviour cloning."""

from __future__ import annotations

import csv
import io
import json
import os
import time
from collections import deque
from pathlib import Path

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback

from agents.rollout import evaluate_agent
from agents.stats import summarise
from vfe.fileio import atomic_write_text

__all__ = ["AtomicCheckpointCallback", "CriticWarmupCallback", "EpisodeStatsCallback", "SearchEvalCallback"]


class EpisodeStatsCallback(BaseCallback):
    """Success / SPL / SoftSPL of training episodes from ``info`` at episode ends -> TensorBoard + CSV."""

    def __init__(self, csv_path: Path, history: list[dict], window: int = 100):
        super().__init__()
        self.csv_path, self.history = csv_path, history
        self.recent = deque(history[-window:], maxlen=window)

    def _on_step(self) -> bool:
        for done, info in zip(self.locals["dones"], self.locals["infos"]):
            if not done:
                continue
            ep = info.get("episode", {})
            row = {"timestep": int(self.num_timesteps), "success": float(info.get("is_success", False)),
                   "spl": float(info.get("spl", 0.0)), "soft_spl": float(info.get("soft_spl", 0.0)),
                   "length": int(ep.get("l", info.get("steps", 0))), "return": float(ep.get("r", 0.0))}
            self.history.append(row)
            self.recent.append(row)
        return True

    def _on_rollout_end(self) -> None:
        if self.recent:
            for k in ("success", "spl", "soft_spl"):
                name = "success_rate" if k == "success" else k
                self.logger.record(f"train_episodes/{name}", float(np.mean([r[k] for r in self.recent])))
            self.logger.record("train_episodes/count", len(self.history))
        self.flush()

    def flush(self) -> None:
        """Write every training episode so far to the CSV (atomically)."""
        buf = io.StringIO()
        w = csv.DictWriter(buf, ["timestep", "success", "spl", "soft_spl", "length", "return"])
        w.writeheader()
        w.writerows(self.history)
        atomic_write_text(self.csv_path, buf.getvalue())

    def _on_training_end(self) -> None:
        self.flush()


class SearchEvalCallback(BaseCallback):
    """EvalCallback-like: the same seeded eval-split episodes every ``freq`` env steps."""

    def __init__(self, eval_env, seeds: list[int], freq: int, path: Path, evals: list[dict],
                 deterministic: bool = True):
        super().__init__()
        self.eval_env, self.seeds, self.freq = eval_env, seeds, int(freq)
        self.path, self.evals, self.deterministic = path, evals, deterministic
        last = max((e["timestep"] for e in evals if e["agent"] == "ppo"), default=-1)
        self.next_eval = 0 if last < 0 else last + self.freq

    def evaluate(self) -> None:
        """Run the eval episodes now: append to ``evals``, log to TensorBoard, write ``path``."""
        t0 = time.perf_counter()
        s = summarise(evaluate_agent(self.model, self.eval_env, self.seeds, self.deterministic))
        self.evals.append({"agent": "ppo", "timestep": int(self.num_timesteps), **s})
        for k in ("success", "spl", "soft_spl", "distance_to_goal", "episode_length", "return"):
            name = "success_rate" if k == "success" else k
            self.logger.record(f"eval/{name}", s[k]["mean"])
        self.logger.record("eval/wall_s", time.perf_counter() - t0)
        self.logger.dump(self.num_timesteps)
        atomic_write_text(self.path, json.dumps(self.evals, indent=2))
        print(f"[eval] step {self.num_timesteps}: success {s['success']['mean']:.2f} "
              f"spl {s['spl']['mean']:.3f} ({time.perf_counter() - t0:.0f} s)", flush=True)
        self.next_eval = self.num_timesteps + self.freq

    def _on_training_start(self) -> None:
        if self.num_timesteps >= self.next_eval:
            self.evaluate()

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.next_eval:
            self.evaluate()
        return True

    def _on_training_end(self) -> None:
        if not any(e["agent"] == "ppo" and e["timestep"] == self.num_timesteps for e in self.evals):
            self.evaluate()


class AtomicCheckpointCallback(CheckpointCallback):
    """SB3's CheckpointCallback, saving to a temp name and renaming (no half-written zips)."""

    def _on_step(self) -> bool:
        if self.n_calls % self.save_freq == 0:
            final = Path(self._checkpoint_path(extension="zip"))
            tmp = final.with_name(f".partial_{final.name}")
            self.model.save(tmp)
            os.replace(tmp, final)
            if self.verbose:
                print(f"Saving model checkpoint to {final}")
        return True


class CriticWarmupCallback(BaseCallback):
    """Freeze the actor (shared features extractor, policy MLP, action head) for the first
    ``steps`` env steps so PPO's first updates fit only the value head to the student's own
    returns; then train everything (PIRLNav's critic warm-up after behaviour cloning)."""

    def __init__(self, steps: int):
        super().__init__()
        self.steps, self.frozen = int(steps), False

    def _actor_params(self):
        pol = self.model.policy
        mods = [pol.features_extractor, pol.mlp_extractor.policy_net, pol.action_net]
        if not pol.share_features_extractor:
            mods = [pol.pi_features_extractor, pol.mlp_extractor.policy_net, pol.action_net]
        return [p for m in mods for p in m.parameters()]

    def _set(self, frozen: bool) -> None:
        for p in self._actor_params():
            p.requires_grad_(not frozen)
        self.frozen = frozen

    def _on_training_start(self) -> None:
        if self.num_timesteps < self.steps:
            self._set(True)
            print(f"[bc] critic warm-up: actor frozen until {self.steps} steps", flush=True)

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        if self.frozen and self.num_timesteps >= self.steps:
            self._set(False)
            print(f"[bc] critic warm-up over at {self.num_timesteps} steps: training the actor", flush=True)

    def _on_training_end(self) -> None:
        if self.frozen:
            self._set(False)
