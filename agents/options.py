"""A learned goal-selection policy over planner-executed options: the modular ObjectNav agent.

The frontier baseline (:mod:`agents.frontier`) decides with fixed rules *which* goal to pursue (the
most likely target landmark above a belief threshold, else the nearest frontier) and then plans and
steers to it. Here a policy makes that decision instead, from the landmark set (class beliefs, VFE
features, positions) and, optionally, the map memory, while the same depth-built occupancy map and
planner execute it: the "global policy picks a long-term goal, a local planner reaches it" design of
modular ObjectNav agents (Chaplot et al., *Object Goal Navigation using Goal-Oriented Semantic
Exploration*, NeurIPS 2020). A policy that outputs primitive actions must learn to plan through a
12 m map crop; this one learns only what the rules get wrong, e.g. which landmark to trust and when
an object seen only in part is worth a second look.

The options (``Discrete(2 + 2K)``, K = the env's ``n_slots``), each run by :class:`OptionExecutor` for
at most ``max_option_steps`` env steps:

* ``0`` STOP (one step: the episode ends);
* ``1`` EXPLORE: towards the nearest frontier of the occupancy map (after the initial full turn);
* ``2 + k`` APPROACH slot k: towards the landmark in observation slot k (its map position is fixed
  when the option starts), and STOP where the frontier baseline would (within ``stop_distance``,
  or ``blocked_stop_distance`` when no nearer cell is reachable): choosing it commits to that
  landmark unless a later decision switches away;
* ``2 + K + k`` VIEW slot k: to a reachable cell ``view_distance`` m from the landmark, then turn to
  face it. The env gives class evidence only for complete views (not cut by the image border), so a
  large object seen from up close stays unclassified; this option fetches a whole view of it.

An option on an empty slot runs EXPLORE. An option that ends before its first step (APPROACH of an
unreachable landmark, VIEW from where the robot already looks at it) also runs EXPLORE, so every
decision moves the episode on.

:class:`OptionEnv` is the decision-level env PPO trains on (reward: the sum of the env rewards over
the option's steps); :class:`OptionPolicyAgent` runs a trained decision policy step by step with
SB3's ``predict``, so ``agents/evaluate.py`` evaluates it like any other agent, and
:class:`FrontierOptionTeacher` is the frontier baseline's rule at the decision level (the
behaviour-cloning teacher, and the baseline ``frontier_options``). The config section ``options``
of ``agents/train_ppo.py`` switches training to this env; its keys are :class:`OptionExecutor`'s.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np

from agents.frontier import FrontierAgent
from vfe.config import ConfigError
from vfe_env.robot import STOP, TURN_LEFT

#: option ids below the per-slot ones
OPT_STOP, OPT_EXPLORE = 0, 1


def n_options(n_slots: int) -> int:
    """STOP, EXPLORE, APPROACH and VIEW of each of ``n_slots`` landmark slots."""
    return 2 + 2 * int(n_slots)


def option_name(option: int, n_slots: int) -> str:
    """``"stop"``, ``"explore"``, ``"approach[k]"`` or ``"view[k]"``."""
    option = int(option)
    if option == OPT_STOP:
        return "stop"
    if option == OPT_EXPLORE:
        return "explore"
    k = option - 2
    return f"approach[{k}]" if k < n_slots else f"view[{k - n_slots}]"


class OptionExecutor:
    """Runs options with the frontier baseline's occupancy map and planner.

    Args:
        n_slots: the env's landmark slots (K).
        max_option_steps: env steps after which an option hands back to the policy.
        view_distance: (min, max) distance (m) from the landmark of the cells VIEW goes to; the camera
            (0.9 m high, 60° × 75° field of view) sees a 2 m object whole from about 2.5 m.
        interrupt_delta: if set, a running option (not STOP) also hands back to the policy when new
            semantic evidence arrives: more filled landmark slots than when it began, the highest
            target belief ``landmark_target`` over the slots changed by at least this much, or crossed
            the frontier rule's ``belief_threshold``. The slots hold the ``n_slots`` nearest
            landmarks, so beyond ``n_slots`` landmarks a new one shows only through the beliefs, and
            moving can change the nearest set. Decisions then come where the evidence changes (the
            frontier agent, re-deciding every step, turns to a landmark the step its belief crosses the
            threshold), not only every ``max_option_steps``. None: options end only by themselves.
        robot, **frontier: :class:`agents.frontier.FrontierAgent` arguments (its defaults: the
            baseline's map, planner and stopping rule).

    Per-episode state lives in the ``mem`` dict of :meth:`new_memory`; call :meth:`observe` exactly
    once per env observation, then :meth:`begin` an option and :meth:`act` until it returns None.
    """

    def __init__(self, n_slots: int = 8, max_option_steps: int = 20, view_distance: tuple = (2.0, 3.2),
                 interrupt_delta: float | None = None, robot=None, **frontier):
        if int(n_slots) < 1:
            raise ConfigError(f"options: n_slots must be >= 1, got {n_slots!r}")
        if int(max_option_steps) < 1:
            raise ConfigError(f"options.max_option_steps must be >= 1, got {max_option_steps!r}")
        if len(view_distance) != 2:
            raise ConfigError(f"options.view_distance must be [min, max], got {view_distance!r}")
        lo, hi = (float(v) for v in view_distance)
        if not 0.0 < lo < hi:
            raise ConfigError(f"options.view_distance must be [min, max] with 0 < min < max, got {view_distance!r}")
        if interrupt_delta is not None and not float(interrupt_delta) > 0.0:
            raise ConfigError(f"options.interrupt_delta must be > 0 (or null: no interrupts), got {interrupt_delta!r}")
        self.n_slots = int(n_slots)
        self.max_option_steps = int(max_option_steps)
        self.interrupt_delta = None if interrupt_delta is None else float(interrupt_delta)
        self.view_distance = (lo, hi)
        self.fa = FrontierAgent(robot=robot, **frontier)

    @property
    def n_options(self) -> int:
        return n_options(self.n_slots)

    def reset(self, seed: int | None = None) -> None:
        self.fa.reset(seed=seed)

    def new_memory(self) -> dict:
        mem = self.fa._new_memory()
        mem.update(option=None, opt_target=None, opt_steps=0, opt_evidence=None, pose=None, blocked=False, plan=None,
                   relaxed=None)
        return mem

    # -- per observation -----------------------------------------------------------------------------
    def observe(self, o: dict, mem: dict) -> None:
        """Update the map from a new observation (depth, pose, collision), as the frontier agent does."""
        if "depth" not in o:
            raise ConfigError("the option executor builds its occupancy map from the depth observation: make the "
                              "env with include_depth=True")
        mem["pose"], mem["blocked"] = self.fa._observe(o, mem)
        mem["plan"] = None  # planned at most once per observation, however many options start on it
        # the relaxed grid's plan (None unless relaxed_inflation is set): lazy, so made only if an option
        # needs it, and then once for this observation
        mem["relaxed"] = self.fa._relaxed_plan(mem, self.fa._to_cell(mem["pose"][:2]))

    def _plan(self, mem: dict):
        if mem["plan"] is None:
            mem["plan"] = self.fa._plan(mem, self.fa._to_cell(mem["pose"][:2]))
        return mem["plan"]


    def record(self, mem: dict, action: int) -> None:
        """The primitive action sent to the env (the collision test of the next :meth:`observe` reads it)."""
        mem["last_action"], mem["last_pose"] = int(action), mem["pose"]
        mem["opt_steps"] += 1

    # -- options -------------------------------------------------------------------------------------
    def slot_position(self, o: dict, k: int, pose: np.ndarray) -> np.ndarray | None:
        """The map position of the landmark in slot k (robot frame in the observation), None if empty."""
        if k >= len(o["landmark_mask"]) or float(o["landmark_mask"][k]) < 0.5:
            return None
        x, y = (float(v) for v in o["landmark_position"][k])
        c, s = math.cos(pose[2]), math.sin(pose[2])
        return pose[:2] + np.array([c * x - s * y, s * x + c * y])

    def begin(self, option: int, o: dict, mem: dict) -> int:
        """Start ``option`` (an int of ``Discrete(n_options)``); returns the option run (EXPLORE for an
        option on an empty slot)."""
        option = int(option)
        if not 0 <= option < self.n_options:
            raise ValueError(f"option must be in [0, {self.n_options}), got {option}")
        target = None
        if option >= 2:
            target = self.slot_position(o, (option - 2) % self.n_slots, mem["pose"])
            if target is None:
                option = OPT_EXPLORE
        mem.update(option=option, opt_target=target, opt_steps=0, opt_evidence=self._evidence(o))
        return option

    @staticmethod
    def _evidence(o: dict) -> tuple[int, float]:
        """(landmarks in the map, their highest target belief; 0 with none)."""
        valid = np.asarray(o["landmark_mask"]) > 0.5
        return int(valid.sum()), float(np.max(np.asarray(o["landmark_target"])[valid])) if valid.any() else 0.0

    def interrupted(self, o: dict, mem: dict) -> bool:
        """Whether new evidence ends the running option (``interrupt_delta``; see the class doc)."""
        if self.interrupt_delta is None or mem["opt_steps"] == 0:  # begin() set opt_evidence
            return False
        (n0, b0), (n1, b1) = mem["opt_evidence"], self._evidence(o)
        thr = self.fa.belief_threshold
        return n1 > n0 or abs(b1 - b0) >= self.interrupt_delta or (b0 > thr) != (b1 > thr)

    def act(self, o: dict, mem: dict) -> int | None:
        """The primitive action of the running option, or None when it has ended (arrived, facing the
        landmark, nothing reachable, or ``max_option_steps`` spent)."""
        option = mem["option"]
        if option is None or mem["opt_steps"] >= self.max_option_steps:
            return None
        if option == OPT_STOP:
            return STOP if mem["opt_steps"] == 0 else None
        if self.interrupted(o, mem):
            return None
        fa, pose, blocked = self.fa, mem["pose"], mem["blocked"]
        if option == OPT_EXPLORE and mem["scanned"] < fa.scan_turns:
            mem["scanned"] += 1
            return TURN_LEFT
        start = fa._to_cell(pose[:2])
        plan = self._plan(mem)
        relaxed = mem["relaxed"]
        if option == OPT_EXPLORE:
            return fa._explore(pose, mem, plan, blocked, relaxed)
        target = mem["opt_target"]
        if option - 2 < self.n_slots:  # APPROACH: STOP where the frontier agent would
            return fa._approach_relaxed(target, pose, mem, plan, relaxed, start, blocked)
        return self._view(target, pose, mem, plan, blocked)

    def _view(self, target: np.ndarray, pose: np.ndarray, mem: dict, plan, blocked: bool) -> int | None:
        lo, hi = self.view_distance
        fa = self.fa
        dist = float(np.hypot(*(target - pose[:2])))
        if lo <= dist <= hi:  # in the ring: face the landmark (None once facing it: done)
            return fa._turn_towards(pose, target)
        field, _, _, (i0, j0), _ = plan
        h, w = field.shape
        d_lm = fa._cell_distances(plan, target)
        # known-free cells only: an optimistic path into unknown space is no viewpoint
        free = mem["free"][i0:i0 + h, j0:j0 + w] & ~mem["occ"][i0:i0 + h, j0:j0 + w]
        goal = np.argwhere(np.isfinite(field) & free & (d_lm >= lo + 0.1) & (d_lm <= hi - 0.1))
        return fa._steer(pose, mem, plan, goal, blocked)

    def first_action(self, option: int, o: dict, mem: dict) -> tuple[int, int]:
        """Begin ``option`` and return (its first primitive action, the option run): an option that
        ends before its first step runs EXPLORE instead (EXPLORE always has an action)."""
        run = self.begin(option, o, mem)
        a = self.act(o, mem)
        if a is None:
            run = self.begin(OPT_EXPLORE, o, mem)
            a = self.act(o, mem)
        return int(a), run


class OptionEnv(gym.Wrapper):
    """A ``VFEObjectSearch-v0`` (with ``include_depth=True``) at the decision level: an action is an
    option (``Discrete(2 + 2 n_slots)``), run until it ends or the episode does.

    The reward is the sum of the env's rewards over the option's steps (a semi-MDP; PPO discounts per
    decision). ``info`` is the env's last one plus ``option`` (the option run), ``option_steps`` and
    ``env_steps`` (the episode's env steps so far)."""

    def __init__(self, env: gym.Env, **options):
        super().__init__(env)
        cfg = env.unwrapped.cfg
        if not cfg.include_depth:
            raise ConfigError("the option env maps from the depth observation: make the env with include_depth=True")
        options.setdefault("robot", cfg.robot)
        self.executor = OptionExecutor(n_slots=cfg.n_slots, **options)
        self.action_space = gym.spaces.Discrete(self.executor.n_options)
        self._obs = None
        self._mem = None
        self._steps = 0

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.executor.reset(seed=seed)
        self._mem = self.executor.new_memory()
        self.executor.observe(obs, self._mem)
        self._obs, self._steps = obs, 0
        return obs, info

    def step(self, action):
        ex, mem = self.executor, self._mem
        if mem is None:
            raise RuntimeError("OptionEnv.step() before reset()")
        a, run = ex.first_action(int(action), self._obs, mem)
        total, n = 0.0, 0
        while True:
            obs, r, term, trunc, info = self.env.step(a)
            ex.record(mem, a)
            total += float(r)
            n += 1
            self._steps += 1
            self._obs = obs
            if term or trunc:
                break
            ex.observe(obs, mem)
            a = ex.act(obs, mem)
            if a is None:
                break
        info = dict(info, option=run, option_steps=n, env_steps=self._steps)
        return obs, total, term, trunc, info


class OptionPolicyAgent:
    """A decision policy (an SB3 model trained on :class:`OptionEnv`, or any object with SB3's
    ``predict`` that returns option ids) played one env step at a time with SB3's ``predict``
    interface, for ``agents/evaluate.py``. One env at a time (``obs`` unbatched or a batch of one)."""

    def __init__(self, decider, executor: OptionExecutor, obs_keys: tuple | None = None, adapt_slots: bool = False):
        self.decider = decider
        self.executor = executor
        self.obs_keys = obs_keys
        self.adapt_slots = bool(adapt_slots)  # a scripted decider reads any slot count; a trained one does not
        self._mem = None

    def reset(self, seed: int | None = None):
        self.executor.reset(seed=seed)
        if hasattr(self.decider, "reset"):
            self.decider.reset(seed=seed)
        self._mem = None

    def predict(self, obs, state=None, episode_start=None, deterministic: bool = True):
        batched = np.asarray(obs["target"]).ndim == 2
        if batched and len(obs["target"]) != 1:
            raise ValueError(f"OptionPolicyAgent plays one env at a time, got a batch of {len(obs['target'])}")
        o = {k: (np.asarray(v)[0] if batched else np.asarray(v)) for k, v in obs.items()}
        ex = self.executor
        if len(o["landmark_mask"]) != ex.n_slots and self.adapt_slots:
            ex.n_slots = len(o["landmark_mask"])
        if len(o["landmark_mask"]) != ex.n_slots:
            raise ValueError(f"the env gives {len(o['landmark_mask'])} landmark slots, the option executor "
                             f"was built for {ex.n_slots} (n_slots)")
        start = episode_start is not None and bool(np.asarray(episode_start).reshape(-1)[0])
        if self._mem is None or start:
            self._mem = ex.new_memory()
        mem = self._mem
        ex.observe(o, mem)
        a = ex.act(o, mem) if mem["option"] is not None else None
        if a is None:
            po = o if self.obs_keys is None else {k: o[k] for k in self.obs_keys}
            option, _ = self.decider.predict(po, episode_start=np.array([start]), deterministic=deterministic)
            a, _ = ex.first_action(int(np.asarray(option).reshape(-1)[0]), o, mem)
        ex.record(mem, a)
        return (np.array([a]) if batched else np.int64(a)), state


class FrontierOptionTeacher:
    """The frontier baseline's rule at the decision level: APPROACH (and so STOP at) the most likely
    target landmark when its ``landmark_target`` exceeds ``belief_threshold``, else EXPLORE. It never
    uses the bare STOP. SB3's ``predict`` on :class:`OptionEnv` observations, returning option ids.

    ``view_unclassified``: before exploring, VIEW the nearest landmark within ``view_range`` m that
    has no class evidence yet (a uniform belief: seen only in part) and was not viewed before in the
    episode (one VIEW per landmark; the memory is reset at an episode start). With it the rule keeps
    state, so it plays one env at a time. ``view_probability`` < 1 takes each such VIEW only with that
    probability (seeded; otherwise it explores): demonstrations that show both choices in the same
    states, for a clone that RL can then sharpen either way."""

    def __init__(self, belief_threshold: float = 0.5, view_unclassified: bool = False, view_range: float = 5.0,
                 view_probability: float = 1.0, seed: int | None = 0):
        if not 0.0 <= float(view_probability) <= 1.0:
            raise ConfigError(f"view_probability must be in [0, 1], got {view_probability!r}")
        self.belief_threshold = float(belief_threshold)
        self.view_unclassified = bool(view_unclassified)
        self.view_range = float(view_range)
        self.view_probability = float(view_probability)
        self.rng = np.random.default_rng(seed)
        self._viewed: list[np.ndarray] = []

    def reset(self, seed=None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self._viewed = []

    def predict(self, obs, state=None, episode_start=None, deterministic: bool = True):
        batched = np.asarray(obs["target"]).ndim == 2
        b = {k: (np.asarray(v) if batched else np.asarray(v)[None]) for k, v in obs.items()}
        n = len(b["target"])
        if self.view_unclassified and n != 1:
            raise ValueError(f"FrontierOptionTeacher(view_unclassified=True) plays one env at a time, got {n}")
        if episode_start is not None and bool(np.asarray(episode_start).reshape(-1)[0]):
            self._viewed = []
        out = np.array([self._decide({k: v[i] for k, v in b.items()}) for i in range(n)])
        return (out if batched else out[0]), state

    def _decide(self, o: dict) -> int:
        valid = np.asarray(o["landmark_mask"]) > 0.5
        if not valid.any():
            return OPT_EXPLORE
        belief = np.where(valid, o["landmark_target"], -1.0)
        j = int(np.argmax(belief))
        if belief[j] > self.belief_threshold:
            return 2 + j
        if self.view_unclassified:
            k_slots = len(valid)
            pose = np.asarray(o["pose"], np.float64)
            yaw = math.atan2(pose[3], pose[2])
            c, s = math.cos(yaw), math.sin(yaw)
            lb = np.asarray(o["landmark_logbelief"])
            for k in np.argsort(np.hypot(*np.asarray(o["landmark_position"]).T), kind="stable"):
                if not valid[k] or np.ptp(lb[k]) > 1e-4:  # empty, or has class evidence
                    continue
                x, y = (float(v) for v in o["landmark_position"][k])
                if math.hypot(x, y) > self.view_range:
                    break
                world = pose[:2] + np.array([c * x - s * y, s * x + c * y])
                if any(np.hypot(*(world - w)) < 0.75 for w in self._viewed):
                    continue
                self._viewed.append(world)
                if self.view_probability >= 1.0 or self.rng.random() < self.view_probability:
                    return 2 + k_slots + int(k)
                break
        return OPT_EXPLORE


def frontier_options_agent(seed: int = 0, view_unclassified: bool = False, n_slots: int = 8) -> OptionPolicyAgent:
    """The scripted baselines ``frontier_options`` (the frontier rule, decided every option) and
    ``frontier_view`` (and a VIEW of each unclassified landmark nearby first), for the env's default
    robot (as ``frontier``); the slot count follows the env's observation."""
    return OptionPolicyAgent(FrontierOptionTeacher(view_unclassified=view_unclassified, seed=seed),
                             OptionExecutor(n_slots=n_slots, seed=seed), adapt_slots=True)


def wrap_option_env(env: gym.Env, options: dict | None) -> gym.Env:
    """``OptionEnv(env, **options)``; for SB3's ``make_vec_env(wrapper_class=...)``."""
    return OptionEnv(env, **(options or {}))
