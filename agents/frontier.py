"""Frontier-based exploration with a semantic map: the classical ObjectNav baseline.

:class:`FrontierAgent` keeps, per environment, a 2D occupancy grid in the frame of the pose
estimate (``obs["pose"]``, the start frame of the env's mapper), built from the **depth
observation** (``include_depth=True``) by :class:`vfe_env.occupancy.OccupancyMapper`: floor points
and the ground line to them are free, points between ``floor_height`` and ``obstacle_height`` are
obstacles (furniture, walls), and a blocked MOVE_FORWARD (``obs["collided"]`` or a pose that did not
move) marks the cells ahead as occupied. Then each step:

1. if a landmark's target belief ``landmark_target`` exceeds ``belief_threshold``, the goal is the
   most likely one: STOP within ``stop_distance`` of it (or within ``blocked_stop_distance`` once
   the nearest reachable cell is reached), else plan to the reachable cells nearest to it; when no
   step brings it nearer (blocked, the nearest such cell less than a step away), explore instead;
2. otherwise the goal is the nearest frontier (a known-free cell next to unknown space, in a
   cluster of at least 3 cells and not in a disc already reached), by geodesic distance on the grid;
3. no frontier left: move forward, turn on collisions (with ``relaxed_inflation`` set, the grid
   inflated by the robot radius alone is searched for a frontier first).

Plans are 8-connected Dijkstra paths (:func:`scipy.sparse.csgraph.dijkstra`) on the grid with
obstacles inflated by the robot radius plus a margin; unknown cells count as traversable (the usual
optimistic planner). The agent turns towards a waypoint ``lookahead`` m along the path when its
bearing exceeds half a turn, else moves forward. An episode starts with a full turn on the spot
(``scan_turns``; turning is free for SPL). Same SB3-style ``predict`` interface as
:mod:`agents.baselines`; deterministic for a given observation sequence.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from agents.frontier_value import FrontierValue, frontier_features
from vfe.config import ConfigError
from vfe_env.occupancy import OccupancyMapper
from vfe_env.robot import MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT, RobotConfig

_NEIGHBOURS = [(1, 0, 1.0), (0, 1, 1.0), (1, 1, math.sqrt(2)), (1, -1, math.sqrt(2))]


class FrontierAgent:
    """Frontier exploration on a depth-built occupancy grid, then the most likely target landmark.

    Args:
        robot: :class:`vfe_env.robot.RobotConfig` fields of the env's robot (camera model, radius,
            step); the defaults match the env's.
        cell: grid resolution (m). extent: the grid covers [-extent, extent]² m around the start.
        belief_threshold: ``landmark_target`` above which a landmark is taken as the goal.
        stop_distance: STOP when the goal landmark is this near (m).
        blocked_stop_distance: STOP when the nearest reachable cell is reached and the landmark is
            this near, or when a move is blocked this near to it.
        inflation: margin (m) added to the robot radius around obstacles for planning.
        floor_height, obstacle_height: points below the first are floor; between the two, obstacles.
        free_range: floor rays mark free space up to this distance (m).
        lookahead: distance (m) along the path of the waypoint steered to.
        min_frontier_distance: frontier cells nearer than this (m) are skipped (they are usually
            in the camera's blind zone around the robot).
        scan_turns: TURN_LEFT steps at the start of an episode (12 × 30° = a full look around).
        seed: the generator of the exploration fallback's turns.
        relaxed_inflation: None (the default): off. A margin (m), e.g. 0.0: when no frontier is
            reachable on the grid inflated by ``inflation``, plan again with obstacles inflated by the
            robot radius plus this margin (rounded up to cells) before falling back to wandering, and
            keep a frontier chosen there while it stays one on either grid; when the approach to the
            goal landmark gives up on the inflated grid and no cell within ``stop_distance`` of the
            landmark is reachable there, that step's approach is planned on the relaxed grid (one
            step at a time: the next step tries the inflated grid first again). The env's free space
            is the floor eroded by the radius alone, so passages
            it lets the robot through can be closed by the planning margin and the cell rounding
            (scripts/timeout_study.py: a robot boxed into a pocket wanders for the rest of the episode).
        goal_scorer: None (the default): a landmark's target belief is the env's ``landmark_target``.
            A :class:`agents.verifier.LandmarkVerifier` or the path of one (``scripts/fit_verifier.py``):
            its P(class = target) per slot replaces it, for the goal's choice and its threshold.
        veto_threshold: None (the default): with a ``goal_scorer``, its probability replaces the
            belief. A number v: the belief stays (and ``belief_threshold`` applies to it), and the
            scorer only vetoes: a landmark whose P(class = target) is below v cannot be the goal.
        info_gain_weight: None (the default): the nearest frontier. W (m): a new frontier is chosen by
            path length − W × the unknown share of the map within ``info_gain_radius`` m of it.
        frontier_value: None (the default). A :class:`agents.frontier_value.FrontierValue` or the path
            of one (``scripts/fit_frontier_value.py``): a new frontier is chosen by path length + its
            predicted distance from the frontier to the target (a value learned from a privileged
            expert, :mod:`agents.frontier_value`). Any object with ``cost(features, xy) -> (n,)`` works.
        switch_weight: None (the default): off. λ ≥ 0 (no unit): a new frontier's cost (of whichever rule
            above) also gets λ × its distance (m) from the frontier chosen before it in the episode, so
            that a choice that is not the nearest one is followed through rather than traded for
            another as soon as the one before is reached or seen (hysteresis). The nearest-frontier rule
            has that by itself: the next nearest frontier lies where the last one was.

    The frontiers chosen in the current episode are logged per env in its memory's ``choices`` (map
    metres, in order; :attr:`choices` for a single env). A choice the planner then finds no step towards
    (dropped at once, as visited) is logged too, and it is the one a ``switch_weight`` measures from.
    """

    def __init__(self, robot: dict | RobotConfig | None = None, cell: float = 0.1, extent: float = 21.0,
                 belief_threshold: float = 0.5, stop_distance: float = 0.8, blocked_stop_distance: float = 1.4,
                 inflation: float = 0.05, floor_height: float = 0.08, obstacle_height: float = 2.0,
                 free_range: float = 4.0, lookahead: float = 0.5, min_frontier_distance: float = 0.6,
                 scan_turns: int = 12, seed: int | None = 0, relaxed_inflation: float | None = None,
                 goal_scorer=None, veto_threshold: float | None = None, info_gain_weight: float | None = None,
                 info_gain_radius: float = 1.0, frontier_value=None, switch_weight: float | None = None):
        self.robot = robot if isinstance(robot, RobotConfig) else RobotConfig(**(robot or {}))
        self.mapper = OccupancyMapper(self.robot, cell=cell, extent=extent, floor_height=floor_height,
                                      obstacle_height=obstacle_height, free_range=free_range)
        self.belief_threshold = belief_threshold
        self.stop_distance = stop_distance
        self.blocked_stop_distance = blocked_stop_distance
        self.inflate_cells = int(math.ceil((self.robot.radius + inflation) / self.cell))  # as before the fallback
        if relaxed_inflation is not None and not (isinstance(relaxed_inflation, (int, float))
                                                  and 0.0 <= float(relaxed_inflation) <= inflation):
            raise ConfigError(f"relaxed_inflation must be None or a margin in [0, inflation={inflation}] m, "
                              f"got {relaxed_inflation!r}")
        self.relaxed_cells = None if relaxed_inflation is None else self._cells(self.robot.radius + relaxed_inflation)
        if self.relaxed_cells is not None and self.relaxed_cells >= self.inflate_cells:
            self.relaxed_cells = None  # the same grid: nothing to relax
        if goal_scorer is not None and not hasattr(goal_scorer, "target_probability"):
            from agents.verifier import LandmarkVerifier

            goal_scorer = LandmarkVerifier.load(goal_scorer)
        self.goal_scorer = goal_scorer
        if veto_threshold is not None:
            try:
                v = float(veto_threshold)
            except (TypeError, ValueError):
                v = math.nan
            if goal_scorer is None or not 0.0 <= v <= 1.0:
                raise ConfigError(f"veto_threshold needs a goal_scorer and a probability in [0, 1], got "
                                  f"{veto_threshold!r} with goal_scorer={goal_scorer!r}")
        self.veto_threshold = None if veto_threshold is None else float(veto_threshold)
        self.vetoes = 0  # calls of _target_landmark (one per step) in which the veto changed the goal
        for name, v in (("info_gain_weight", info_gain_weight), ("info_gain_radius", info_gain_radius)):
            number = isinstance(v, (int, float)) and not isinstance(v, bool)
            if v is not None and not (number and math.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be None or a positive number of metres, got {v!r}")
        self.info_gain_weight = None if info_gain_weight is None else float(info_gain_weight)
        self.info_gain_radius = float(info_gain_radius)
        if frontier_value is not None and not hasattr(frontier_value, "cost"):
            frontier_value = FrontierValue.load(frontier_value)
        # also the analysis scripts' hook: scripts/frontier_headroom.py sets a PositionCost of the env's
        # true distance to the target here, to measure what a better choice of frontier could be worth
        self.frontier_value = frontier_value
        number = isinstance(switch_weight, (int, float)) and not isinstance(switch_weight, bool)
        if switch_weight is not None and not (number and math.isfinite(switch_weight) and switch_weight >= 0):
            raise ConfigError(f"switch_weight must be None or a number >= 0, got {switch_weight!r}")
        self.switch_weight = None if switch_weight is None else float(switch_weight)
        self.lookahead = lookahead
        self.min_frontier_distance = min_frontier_distance
        self.scan_turns = int(scan_turns)
        self.half_turn = 0.5 * math.radians(self.robot.turn_angle)
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self._memory: list[dict] = []

    def _cells(self, metres: float) -> int:
        """Grid cells covering ``metres`` (ceil, tolerant of float error: 0.2 m at 0.1 m is 2 cells)."""
        return int(math.ceil(metres / self.cell - 1e-9))

    # the grid's geometry is the mapper's (one source of truth)
    cell = property(lambda self: self.mapper.cell)
    n = property(lambda self: self.mapper.n)
    origin = property(lambda self: self.mapper.origin)

    # -- SB3-style interface -------------------------------------------------------------------------
    def reset(self, seed: int | None = None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self._memory = []
        self.vetoes = 0

    def predict(self, obs, state=None, episode_start=None, deterministic: bool = False):
        single = np.asarray(obs["target"]).ndim == 1
        b = {k: (np.asarray(v)[None] if single else np.asarray(v)) for k, v in obs.items()}
        if "depth" not in b:
            # a ConfigError (a ValueError): agents/evaluate.py reports it in one line
            raise ConfigError("the frontier baseline needs the depth observation to build its occupancy map: make "
                              "the env with include_depth=True (agents/evaluate.py --env include_depth=true)")
        n = len(b["target"])
        if len(self._memory) != n:
            self._memory = [self._new_memory() for _ in range(n)]
        starts = np.zeros(n, bool) if episode_start is None else np.atleast_1d(np.asarray(episode_start, bool))
        actions = np.zeros(n, np.int64)
        for i in range(n):
            if starts[i]:
                self._memory[i] = self._new_memory()
            actions[i] = self._act({k: v[i] for k, v in b.items()}, self._memory[i])
        return (actions[0] if single else actions), state

    def _new_memory(self) -> dict:
        mem = self.mapper.new_memory()
        mem.update(scanned=0, goal=None, last_action=None, last_pose=None, steps=0, obs=None, choices=[])
        return mem

    @property
    def choices(self) -> list[tuple[float, float]]:
        """The frontiers chosen so far in the episode of a single env (map metres, in order)."""
        if len(self._memory) > 1:
            raise ValueError(f"choices is per env: this agent plays {len(self._memory)}; read _memory[i]['choices']")
        return list(self._memory[0]["choices"]) if self._memory else []

    def _to_cell(self, xy: np.ndarray) -> np.ndarray:
        return self.mapper.to_cell(xy)

    def _to_xy(self, ij: np.ndarray) -> np.ndarray:
        return self.mapper.to_xy(ij)

    # -- planning ------------------------------------------------------------------------------------
    def _plan(self, mem: dict, start: np.ndarray, inflate: int | None = None):
        """Dijkstra from the robot's cell over the non-inflated cells of a crop of the grid (obstacles
        inflated by ``inflate`` cells, default ``inflate_cells``): (distance (crop), predecessors
        (crop), crop offset, traversable crop)."""
        known = mem["free"] | mem["occ"]
        ii, jj = np.nonzero(known)
        margin = int(1.5 / self.cell)
        i0 = max(0, min(int(ii.min()) if len(ii) else start[0], start[0]) - margin)
        i1 = min(self.n, max(int(ii.max()) if len(ii) else start[0], start[0]) + margin + 1)
        j0 = max(0, min(int(jj.min()) if len(jj) else start[1], start[1]) - margin)
        j1 = min(self.n, max(int(jj.max()) if len(jj) else start[1], start[1]) + margin + 1)
        occ = mem["occ"][i0:i1, j0:j1]
        r = self.inflate_cells if inflate is None else int(inflate)
        yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
        blocked = ndimage.binary_dilation(occ, structure=xx**2 + yy**2 <= r * r) if occ.any() else occ.copy()
        si, sj = start[0] - i0, start[1] - j0
        k = max(1, r - 1)  # the robot's own neighbourhood stays traversable (pose drift near walls)
        blocked[max(0, si - k):si + k + 1, max(0, sj - k):sj + k + 1] &= occ[max(0, si - k):si + k + 1,
                                                                              max(0, sj - k):sj + k + 1]
        blocked[si, sj] = False
        trav = ~blocked
        shape = trav.shape
        idx = -np.ones(shape, np.int64)
        idx[trav] = np.arange(int(trav.sum()))
        rows, cols, wts = [], [], []
        n0, n1 = shape
        for di, dj, cost in _NEIGHBOURS:
            c0, c1 = max(0, -dj), n1 - max(0, dj)
            a = idx[0:n0 - di, c0:c1]
            b = idx[di:n0, c0 + dj:c1 + dj]
            ok = (a >= 0) & (b >= 0)
            rows.append(a[ok])
            cols.append(b[ok])
            wts.append(np.full(int(ok.sum()), cost * self.cell))
        m = int(trav.sum())
        graph = coo_matrix((np.concatenate(wts), (np.concatenate(rows), np.concatenate(cols))), shape=(m, m)).tocsr()
        dist, pred = dijkstra(graph, directed=False, indices=int(idx[si, sj]), return_predecessors=True)
        field = np.full(shape, np.inf)
        field[trav] = dist
        return field, pred, idx, (i0, j0), trav

    def _steer(self, pose, mem: dict, plan, goal_cells: np.ndarray, blocked: bool) -> int | None:
        """The action towards the nearest of ``goal_cells`` (crop indices, (n, 2)); None if none is reachable."""
        field, pred, idx, (i0, j0), _ = plan
        if len(goal_cells) == 0:
            return None
        d = field[goal_cells[:, 0], goal_cells[:, 1]]
        if not np.isfinite(d).any():
            return None
        g = goal_cells[int(np.argmin(d))]
        if field[g[0], g[1]] <= 0.0:
            # the robot already stands on the nearest goal cell: no step brings it nearer (it used to
            # steer at its own cell's centre and push into whatever blocked it until the time ran out)
            return None
        # walk back from the goal to the robot; the waypoint is the path cell ``lookahead`` m from the robot
        node = int(idx[g[0], g[1]])
        inv = np.argwhere(idx >= 0)
        path = [node]
        while pred[node] >= 0:
            node = int(pred[node])
            path.append(node)
        path = path[::-1]  # robot -> goal
        cells = inv[np.asarray(path)] if len(path) > 1 else inv[np.asarray(path)]
        along = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(cells, axis=0).T))]) * self.cell
        k = int(np.searchsorted(along, self.lookahead))
        k = min(max(k, 1), len(cells) - 1) if len(cells) > 1 else 0
        wp = self._to_xy(cells[k] + np.array([i0, j0]))
        if math.hypot(*(wp - pose[:2])) < 1e-6:
            return None
        turn = self._turn_towards(pose, wp)
        return MOVE_FORWARD if turn is None else turn

    def _frontiers(self, mem: dict, plan) -> np.ndarray:
        """Crop indices (n, 2) of reachable frontier cells in clusters of >= 3, not yet visited,
        at least ``min_frontier_distance`` away."""
        field, _, _, (i0, j0), trav = plan
        h, w = field.shape
        free = mem["free"][i0:i0 + h, j0:j0 + w] & ~mem["occ"][i0:i0 + h, j0:j0 + w]
        unknown = ~(mem["free"][i0:i0 + h, j0:j0 + w] | mem["occ"][i0:i0 + h, j0:j0 + w])
        nb = ndimage.binary_dilation(unknown, structure=ndimage.generate_binary_structure(2, 1))
        front = free & nb & trav & ~mem["visited"][i0:i0 + h, j0:j0 + w]
        if front.any():
            front &= ndimage.convolve(front.astype(np.int32), np.ones((3, 3), np.int32), mode="constant") >= 3
        front &= np.isfinite(field) & (field >= self.min_frontier_distance)
        return np.argwhere(front)

    # -- decision ------------------------------------------------------------------------------------
    def _observe(self, o: dict, mem: dict) -> tuple[np.ndarray, bool]:
        """Map one observation: (pose (x, y, yaw), whether the last MOVE_FORWARD was blocked)."""
        pose = np.array([o["pose"][0], o["pose"][1], math.atan2(o["pose"][3], o["pose"][2])], np.float64)
        moved = mem["last_pose"] is None or np.hypot(*(pose[:2] - mem["last_pose"][:2])) >= 0.05
        blocked = mem["last_action"] == MOVE_FORWARD and (
            bool(np.asarray(o["collided"]).reshape(-1)[0] > 0.5) if "collided" in o else not moved)
        self.mapper.update(mem, np.asarray(o["depth"])[0], pose, blocked)
        return pose, blocked

    def _act(self, o: dict, mem: dict) -> int:
        pose, blocked = self._observe(o, mem)
        mem["obs"] = o  # this step's landmark slots, for the frontier value's features
        action = self._choose(o, pose, mem, blocked)
        mem["last_action"], mem["last_pose"] = action, pose
        mem["steps"] += 1
        return action

    def _choose(self, o: dict, pose: np.ndarray, mem: dict, blocked: bool) -> int:
        start = self._to_cell(pose[:2])
        target = self._target_landmark(o, pose)
        if target is None and mem["scanned"] < self.scan_turns:
            mem["scanned"] += 1
            return TURN_LEFT
        plan = self._plan(mem, start)
        relaxed = self._relaxed_plan(mem, start)
        if target is not None:
            a = self._approach_relaxed(target, pose, mem, plan, relaxed, start, blocked)
            if a is not None:
                return a
        return self._explore(pose, mem, plan, blocked, relaxed)

    def _relaxed_plan(self, mem: dict, start: np.ndarray):
        """The plan on the grid inflated by ``relaxed_cells``, computed on first use (None when off)."""
        if self.relaxed_cells is None:
            return None
        return _Lazy(lambda: self._plan(mem, start, self.relaxed_cells))

    def _approach_relaxed(self, target: np.ndarray, pose: np.ndarray, mem: dict, plan, relaxed, start: np.ndarray,
                          blocked: bool) -> int | None:
        """:meth:`_approach` on ``plan``; where it gives up and no cell near the landmark is reachable
        there, the same on the ``relaxed`` plan (when there is one)."""
        a = self._approach(target, pose, mem, plan, start, blocked)
        if a is None and relaxed is not None and not np.isfinite(self._goal_field(plan, target)):
            a = self._approach(target, pose, mem, relaxed(), start, blocked)
        return a

    def _approach(self, target: np.ndarray, pose: np.ndarray, mem: dict, plan, start: np.ndarray,
                  blocked: bool) -> int | None:
        """Towards the map point ``target``: STOP once there (within ``stop_distance``, or within
        ``blocked_stop_distance`` when blocked or at the nearest reachable cell), else the step along
        the path to the reachable cells nearest to it. None (the caller explores) when no cell is
        reachable, when blocked with the nearest such cell less than a step away, or when the robot
        already stands on it."""
        field, _, _, (i0, j0), _ = plan
        dist = float(np.hypot(*(target - pose[:2])))
        if dist <= self.stop_distance or (blocked and dist <= self.blocked_stop_distance):
            return STOP
        d_lm = self._cell_distances(plan, target)
        reach = np.isfinite(field)
        if not reach.any():
            return None
        best = float(d_lm[reach].min())
        goal = np.argwhere(reach & (d_lm <= max(self.stop_distance - 0.1, best + 0.1)))
        si, sj = start[0] - i0, start[1] - j0
        if any((gi == si and gj == sj) for gi, gj in goal) and dist <= self.blocked_stop_distance:
            return STOP
        if blocked and float(field[goal[:, 0], goal[:, 1]].min()) < self.robot.forward_step:
            # pushed against something with the nearest reachable cell less than a step away: no move
            # brings it nearer (steering on would repeat the blocked move until the time ran out)
            return None
        return self._steer(pose, mem, plan, goal, blocked)

    def _goal_field(self, plan, target: np.ndarray) -> float:
        """The shortest path length (m) on ``plan`` to a cell within ``stop_distance`` of ``target``
        (inf when no such cell is reachable)."""
        field = plan[0]
        near = self._cell_distances(plan, target) <= self.stop_distance
        return float(field[near].min()) if near.any() else math.inf

    def _cell_distances(self, plan, target: np.ndarray) -> np.ndarray:
        """Distance (m) from every cell centre of the plan's crop to the map point ``target``."""
        field, _, _, (i0, j0), _ = plan
        h, w = field.shape
        xy = self._to_xy(np.stack(np.meshgrid(np.arange(h) + i0, np.arange(w) + j0, indexing="ij"), -1))
        return np.hypot(xy[..., 0] - target[0], xy[..., 1] - target[1])

    def _turn_towards(self, pose: np.ndarray, xy: np.ndarray) -> int | None:
        """TURN_LEFT / TURN_RIGHT towards the map point ``xy`` when its bearing exceeds half a turn, else None."""
        dx, dy = xy - pose[:2]
        bearing = (math.atan2(dy, dx) - pose[2] + math.pi) % (2 * math.pi) - math.pi
        if abs(bearing) > self.half_turn:
            return TURN_LEFT if bearing > 0 else TURN_RIGHT
        return None

    def _explore(self, pose: np.ndarray, mem: dict, plan, blocked: bool, relaxed=None) -> int:
        """The step towards the current (else the nearest) frontier, on ``plan`` or, where it reaches
        none, on the ``relaxed`` one (a :class:`_Lazy` plan, or None); with none left (or no path),
        move forward and turn on collisions."""
        plans = [plan] if relaxed is None else [plan, relaxed]
        goal, use = mem["goal"], plan
        if goal is not None:  # keep the current frontier while it is one (on either plan) and not reached
            use = next((p for p in plans if self._is_frontier(mem, _get(p), goal)), None)
            if np.hypot(*(self._to_xy(goal) - pose[:2])) < 0.4 or use is None:
                self._visit(mem, goal)
                goal, use = None, plan
        if goal is None:
            for p in plans:
                pl = _get(p)
                fronts = self._frontiers(mem, pl)
                if len(fronts):
                    field, _, _, (i0, j0), _ = pl
                    path = field[fronts[:, 0], fronts[:, 1]]
                    d = path.copy()
                    cells = fronts + np.array([i0, j0])  # crop -> grid indices
                    xy = self._to_xy(cells)
                    if self.info_gain_weight is not None:
                        d = d - self.info_gain_weight * self._unknown_share(mem, cells)
                    if self.frontier_value is not None:
                        feats = frontier_features(self, mem, cells, path, pose, mem.get("obs"))
                        extra = np.asarray(self.frontier_value.cost(feats, xy), float)
                        d = d + np.where(np.isfinite(extra), extra, 1e6)  # inf or NaN must not win argmin
                    if self.switch_weight is not None and mem["choices"]:
                        d = d + self.switch_weight * np.hypot(*(xy - np.asarray(mem["choices"][-1])).T)
                    best = int(np.argmin(d))
                    goal, use = cells[best], p
                    mem["choices"].append(tuple(float(v) for v in xy[best]))
                    break
        mem["goal"] = goal
        use = _get(use)
        if goal is not None:
            i0, j0 = use[3]
            a = self._steer(pose, mem, use, np.array([goal - np.array([i0, j0])]), blocked)
            if a is not None:
                return a
            self._visit(mem, goal)
            mem["goal"] = None
        # nothing left to explore (or no path): wander
        if blocked:
            return int(self.rng.choice([TURN_LEFT, TURN_RIGHT]))
        return MOVE_FORWARD

    def _unknown_share(self, mem: dict, cells: np.ndarray) -> np.ndarray:
        """The share of the square of side 2·``info_gain_radius`` + 1 cell around each grid cell (n, 2)
        that is neither free nor occupied on the map (beyond the grid's edge counts as known): the
        information a frontier opens, as in information-gain frontier exploration (Bourgault et al. 2002)."""
        return self._window_share(~(mem["free"] | mem["occ"]), cells, self.info_gain_radius)

    def _window_share(self, grid: np.ndarray, cells: np.ndarray, metres: float) -> np.ndarray:
        """(n,) share of the cells of the boolean / 0-1 ``grid`` set within the square of side 2·``metres``
        + 1 cell around each grid cell of ``cells`` (n, 2); beyond the grid's edge counts as unset. Only the
        candidates' bounding box (plus the window's reach) is filtered: the same values as filtering the
        whole grid (uniform_filter's constant padding), at a fraction of the cost."""
        r = self._cells(metres)
        i0, j0 = max(0, int(cells[:, 0].min()) - r), max(0, int(cells[:, 1].min()) - r)
        i1, j1 = min(self.n, int(cells[:, 0].max()) + r + 1), min(self.n, int(cells[:, 1].max()) + r + 1)
        f = ndimage.uniform_filter(np.asarray(grid[i0:i1, j0:j1], np.float32), size=2 * r + 1, mode="constant")
        return f[cells[:, 0] - i0, cells[:, 1] - j0].astype(np.float64)

    def _is_frontier(self, mem: dict, plan, goal: np.ndarray) -> bool:
        """Whether the grid cell ``goal`` is one of ``plan``'s reachable frontier cells."""
        i0, j0 = plan[3]
        fronts = self._frontiers(mem, plan)
        return bool(len(fronts)) and bool(np.any((fronts[:, 0] == goal[0] - i0) & (fronts[:, 1] == goal[1] - j0)))

    def _visit(self, mem: dict, goal: np.ndarray) -> None:
        r = int(0.6 / self.cell)
        i, j = int(goal[0]), int(goal[1])
        yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
        disc = xx**2 + yy**2 <= r * r
        i0, j0 = max(0, i - r), max(0, j - r)
        i1, j1 = min(self.n, i + r + 1), min(self.n, j + r + 1)
        mem["visited"][i0:i1, j0:j1] |= disc[i0 - (i - r):i1 - (i - r), j0 - (j - r):j1 - (j - r)]

    def _target_landmark(self, o: dict, pose: np.ndarray) -> np.ndarray | None:
        """The map position of the landmark most likely to be the target, if its belief passes the threshold."""
        valid = np.asarray(o["landmark_mask"]) > 0.5
        if not valid.any():
            return None
        if self.goal_scorer is None:
            score = o["landmark_target"]
        elif self.veto_threshold is None:
            score = self.goal_scorer.target_probability(o)
        else:  # the belief, where the scorer does not veto it
            kept = self.goal_scorer.target_probability(o) >= self.veto_threshold
            plain = np.where(valid, o["landmark_target"], -1.0)
            score = np.where(kept, o["landmark_target"], -1.0)
            j0 = int(np.argmax(plain))
            self.vetoes += int(plain[j0] > self.belief_threshold and not kept[j0])
        belief = np.where(valid, score, -1.0)
        j = int(np.argmax(belief))
        if belief[j] <= self.belief_threshold:
            return None
        x, y = (float(v) for v in o["landmark_position"][j])
        c, s = math.cos(pose[2]), math.sin(pose[2])
        return pose[:2] + np.array([c * x - s * y, s * x + c * y])


class _Lazy:
    """A value computed on the first call and kept (the relaxed plan: one more Dijkstra, only on the
    steps that need it)."""

    def __init__(self, make):
        self._make, self._value, self._done = make, None, False

    def __call__(self):
        if not self._done:
            self._value, self._done = self._make(), True
        return self._value


def _get(plan):
    return plan() if isinstance(plan, _Lazy) else plan
