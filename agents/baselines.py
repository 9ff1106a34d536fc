"""Reference agents for ``VFEObjectSearch-v0`` that use the observation only (no privileged state).

Both follow the SB3 interface ``predict(obs, state=None, episode_start=None, deterministic=False)
-> (actions, state)`` for a single observation (dict of unbatched arrays -> int array ()) or a batch
from a VecEnv (dict of (N, ...) arrays -> (N,) actions).

* :class:`RandomAgent`: uniform over the 4 actions (STOP included), seeded.
* :class:`HeuristicAgent`: head to the landmark with the highest target belief ``landmark_target``
  when it exceeds ``belief_threshold``; STOP within ``stop_distance`` of it (or when a forward move
  towards it is blocked and it is near); otherwise explore: move forward, turn on collisions
  (detected from the pose estimate not moving after MOVE_FORWARD) and now and then at random.
* ``heuristic_scan`` (:func:`ScanHeuristicAgent`): the same with a full turn on the spot first.
* ``frontier`` (:class:`agents.frontier.FrontierAgent`): frontier exploration on an occupancy grid
  built from the depth observation (needs ``include_depth=True``), then the most likely target landmark.
* ``frontier_relaxed`` (:func:`RelaxedFrontierAgent`): the same, replanning on the grid inflated by the
  robot radius alone where its own grid reaches no frontier, before it wanders (docs/results/agents.md).
* ``frontier_options`` / ``frontier_view`` (:mod:`agents.options`): the frontier rule decided once per
  option (explore, approach landmark k) on the same map and planner; ``frontier_view`` first takes a
  whole view of each unclassified landmark within 5 m. Single env (one episode at a time).
"""

from __future__ import annotations

import math

import numpy as np

from vfe_env.robot import MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT


def _batch(obs: dict) -> tuple[dict, bool]:
    """obs -> (batched obs, whether the input was a single observation)."""
    single = np.asarray(obs["target"]).ndim == 1
    if single:
        return {k: np.asarray(v)[None] for k, v in obs.items()}, True
    return {k: np.asarray(v) for k, v in obs.items()}, False


class RandomAgent:
    """Uniformly random actions from a seeded generator."""

    def __init__(self, n_actions: int = 4, seed: int | None = 0):
        self.n_actions = n_actions
        self.rng = np.random.default_rng(seed)

    def reset(self, seed: int | None = None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)

    def predict(self, obs, state=None, episode_start=None, deterministic: bool = False):
        b, single = _batch(obs)
        a = self.rng.integers(self.n_actions, size=len(b["target"]))
        return (a[0] if single else a), state


class HeuristicAgent:
    """Greedy scripted search on the landmark map (see the module docstring).

    Args:
        belief_threshold: b_j(target) above which landmark j is taken as the goal.
        stop_distance: STOP when the goal landmark's centre is within this distance (m).
        blocked_stop_distance: STOP when a move towards the goal is blocked within this distance.
        heading_tolerance: turn towards the goal while its bearing exceeds this (degrees).
        random_turn_prob: probability of a random turn per exploration step.
        collision_eps: a MOVE_FORWARD that moves the pose estimate less than this (m) was blocked.
        scan_turns: at the start of an episode, turn left this many times (until a goal is seen)
            before exploring; 0 (the default baseline) explores at once. Turning is free for SPL
            (path length counts metres only), so 12 × 30° = a full look around the start pose.
    """

    def __init__(self, belief_threshold: float = 0.5, stop_distance: float = 0.8,
                 blocked_stop_distance: float = 1.4, heading_tolerance: float = 15.0,
                 random_turn_prob: float = 0.1, collision_eps: float = 0.05, scan_turns: int = 0,
                 seed: int | None = 0):
        self.belief_threshold = belief_threshold
        self.stop_distance = stop_distance
        self.blocked_stop_distance = blocked_stop_distance
        self.heading_tolerance = math.radians(heading_tolerance)
        self.random_turn_prob = random_turn_prob
        self.collision_eps = collision_eps
        self.scan_turns = int(scan_turns)
        self.rng = np.random.default_rng(seed)
        self._memory: list[dict] = []  # per env: last action, last pose, pending turns

    def reset(self, seed: int | None = None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self._memory = []

    def predict(self, obs, state=None, episode_start=None, deterministic: bool = False):
        b, single = _batch(obs)
        n = len(b["target"])
        if len(self._memory) != n:
            self._memory = [{} for _ in range(n)]
        starts = np.ones(n, bool) if episode_start is None else np.atleast_1d(np.asarray(episode_start, bool))
        actions = np.zeros(n, np.int64)
        for i in range(n):
            if starts[i] and episode_start is not None:
                self._memory[i] = {}
            actions[i] = self._act({k: v[i] for k, v in b.items()}, self._memory[i])
        return (actions[0] if single else actions), state

    def _act(self, o: dict, mem: dict) -> int:
        pose = o["pose"][:2].astype(np.float64)
        blocked = (mem.get("last_action") == MOVE_FORWARD and
                   np.hypot(*(pose - mem.get("last_pose", pose + 1.0))) < self.collision_eps)
        action = self._choose(o, mem, blocked)
        mem["last_action"], mem["last_pose"] = action, pose
        return action

    def _choose(self, o: dict, mem: dict, blocked: bool) -> int:
        valid = o["landmark_mask"] > 0.5
        if valid.any():
            belief = np.where(valid, o["landmark_target"], -1.0)
            j = int(np.argmax(belief))
            if belief[j] > self.belief_threshold:
                x, y = (float(v) for v in o["landmark_position"][j])
                dist, bearing = math.hypot(x, y), math.atan2(y, x)
                if dist <= self.stop_distance or (blocked and dist <= self.blocked_stop_distance):
                    return STOP
                if abs(bearing) > self.heading_tolerance:
                    return TURN_LEFT if bearing > 0 else TURN_RIGHT
                if not blocked:
                    return MOVE_FORWARD
                mem["turns"] = [int(self.rng.choice([TURN_LEFT, TURN_RIGHT]))] * 2  # sidestep the obstacle
        scanned = mem.get("scanned", 0)
        if scanned < self.scan_turns:
            mem["scanned"] = scanned + 1
            return TURN_LEFT
        pending = mem.get("turns", [])
        if pending:
            return pending.pop()
        if blocked:
            mem["turns"] = [int(self.rng.choice([TURN_LEFT, TURN_RIGHT]))] * int(self.rng.integers(1, 4))
            return mem["turns"].pop()
        if self.rng.random() < self.random_turn_prob:
            return int(self.rng.choice([TURN_LEFT, TURN_RIGHT]))
        return MOVE_FORWARD


def ScanHeuristicAgent(seed: int | None = 0, **kw) -> HeuristicAgent:
    """The heuristic with a full look around first (``scan_turns=12``): the BC teacher of
    configs/ppo/search.yaml, reported next to the plain heuristic."""
    return HeuristicAgent(seed=seed, **{"scan_turns": 12, **kw})


ScanHeuristicAgent.builds = HeuristicAgent  # its keywords are HeuristicAgent's (agents.rollout.make_agent checks them)


from agents.frontier import FrontierAgent  # noqa: E402 (after the helpers it shares nothing with)
from agents.options import frontier_options_agent  # noqa: E402


def FrontierViewAgent(seed: int = 0):  # noqa: N802 (a factory named like the classes beside it)
    """``frontier_view``: the frontier rule decided option by option (:mod:`agents.options`), viewing
    every unclassified landmark nearby once before exploring on."""
    return frontier_options_agent(seed=seed, view_unclassified=True)


def RelaxedFrontierAgent(seed: int = 0, **kwargs):  # noqa: N802
    """``frontier_relaxed``: the frontier baseline that, where no frontier or goal cell is reachable on
    its inflated grid, plans again with obstacles inflated by the robot radius alone
    (``relaxed_inflation=0``) before it wanders; ``kwargs`` go to :class:`agents.frontier.FrontierAgent`."""
    return FrontierAgent(seed=seed, **{"relaxed_inflation": 0.0, **kwargs})


RelaxedFrontierAgent.builds = FrontierAgent  # its keywords are FrontierAgent's


BASELINES = {"random": RandomAgent, "heuristic": HeuristicAgent, "heuristic_scan": ScanHeuristicAgent,
             "frontier": FrontierAgent, "frontier_relaxed": RelaxedFrontierAgent,
             "frontier_options": frontier_options_agent, "frontier_view": FrontierViewAgent}
