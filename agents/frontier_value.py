"""A learned frontier value: where to explore next, imitated from a privileged expert.

The frontier baseline (:class:`agents.frontier.FrontierAgent`) goes to the *nearest* frontier. On
train-split multiroom episodes an oracle that chooses the frontier on the shortest way to the target
(path length + the env's true geodesic distance from the frontier to the target) adds +0.08 SPL
(``scripts/frontier_headroom.py``); the classical information-gain choice recovers part of it. The
oracle's knowledge is not in the map, but its *expectation* given the map is: this module learns

    ĝ(f) ≈ E[ geodesic distance from frontier cell f to the target | what the agent's map shows ]

by regression on the oracle's labels, and the agent then goes to argmin_f path(f) + ĝ(f)
(``FrontierAgent(frontier_value=PATH)``). Learning from a teacher that sees what the student cannot
(the privileged expert of "Learning by cheating", Chen et al. 2019) with the student's own roll-ins
(DAgger, Ross et al. 2011): ``scripts/fit_frontier_value.py``. Learned frontier potentials for
ObjectNav are PONI's idea (Ramakrishnan et al. 2022); here the potential is a function of a few map and
landmark features per frontier cell (:func:`frontier_features`), not of a predicted semantic map.

The model is a small MLP (two hidden layers), fitted with torch and evaluated in numpy at play time
(one matrix product per choice, no torch threads inside the env workers), saved as JSON (atomic write).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from vfe.config import ConfigError

FORMAT = "vfe-frontier-value-1"

#: one row per candidate frontier cell; every feature is computed from the agent's own map and the
#: observation, nothing from the env's ground truth
FEATURE_NAMES = (
    "path_m",                 # path length from the robot on the planning grid
    "path_minus_nearest_m",   # path length minus the nearest candidate's
    "euclid_m",               # straight-line distance from the robot
    "bearing_cos", "bearing_sin",  # direction relative to the robot's heading
    "from_start_m",           # distance from the episode's start (the map frame's origin)
    "unknown_0.5m", "unknown_1m", "unknown_2m",  # unknown share of the map around the cell
    "occupied_1m",            # obstacle share around the cell
    "frontier_1m",            # share of the cells around it that are frontier cells (cluster size)
    "explored_100m2",         # known map area (free or occupied), 100 m² units (same for all candidates)
    "time_frac",              # steps taken / 500 (same for all candidates)
    "landmark_belief_1.5m",   # largest target belief of a landmark within 1.5 m of the cell
    "landmark_dist_m",        # distance to the landmark with the largest target belief (capped at 10 m)
    "landmark_best_belief",   # that landmark's belief (same for all candidates)
)


def frontier_features(agent, mem: dict, cells: np.ndarray, path: np.ndarray, pose: np.ndarray,
                      obs: dict | None) -> np.ndarray:
    """(n, len(FEATURE_NAMES)) features of the candidate frontier cells ``cells`` (grid indices,
    (n, 2)) with path lengths ``path`` (n,), for a :class:`agents.frontier.FrontierAgent` ``agent``
    whose episode memory is ``mem``, at ``pose`` (x, y, yaw in the map frame), with the (unbatched)
    observation ``obs`` of this step (its landmark slots; None: no landmarks)."""
    cells = np.asarray(cells, np.int64).reshape(-1, 2)
    path = np.asarray(path, np.float64).reshape(-1)
    if len(cells) != len(path):
        raise ValueError(f"frontier_features: {len(cells)} cells but {len(path)} path lengths")
    n = len(cells)
    xy = agent._to_xy(cells)
    rel = xy - pose[:2]
    euclid = np.hypot(rel[:, 0], rel[:, 1])
    bearing = np.arctan2(rel[:, 1], rel[:, 0]) - pose[2]
    known = mem["free"] | mem["occ"]
    unknown = ~known

    def around(grid: np.ndarray, metres: float) -> np.ndarray:
        return agent._window_share(grid, cells, metres)

    front = np.zeros_like(unknown)
    front[cells[:, 0], cells[:, 1]] = True
    lm_near = np.zeros(n)
    lm_dist = np.full(n, 10.0)
    lm_best = 0.0
    if obs is not None and "landmark_mask" in obs:
        valid = np.asarray(obs["landmark_mask"]) > 0.5
        if valid.any():
            b = np.asarray(obs["landmark_target"], np.float64)[valid]
            p = np.asarray(obs["landmark_position"], np.float64)[valid]
            c, s = math.cos(pose[2]), math.sin(pose[2])
            world = pose[:2] + np.stack([c * p[:, 0] - s * p[:, 1], s * p[:, 0] + c * p[:, 1]], 1)
            d = np.hypot(xy[:, None, 0] - world[None, :, 0], xy[:, None, 1] - world[None, :, 1])  # (n, k)
            lm_near = np.where(d <= 1.5, b[None, :], 0.0).max(1)
            k = int(np.argmax(b))
            if b[k] > 0:  # else no landmark is a candidate: the no-landmark values stay
                lm_dist = np.minimum(d[:, k], 10.0)
                lm_best = float(b[k])
    cols = [
        path, path - path.min(), euclid, np.cos(bearing), np.sin(bearing), np.hypot(xy[:, 0], xy[:, 1]),
        around(unknown, 0.5), around(unknown, 1.0), around(unknown, 2.0),
        around(mem["occ"], 1.0), around(front, 1.0),
        np.full(n, float(known.sum()) * agent.cell ** 2 / 100.0), np.full(n, mem.get("steps", 0) / 500.0),
        lm_near, lm_dist, np.full(n, lm_best),
    ]
    return np.stack(cols, axis=1)


class PositionCost:
    """A frontier value from a function of the candidates' map positions alone, ``fn(xy (n, 2)) -> (n,)``
    metres (inf: never chosen): the privileged oracle of ``scripts/frontier_headroom.py``
    (:func:`agents.rollout.oracle_goal_distance`), through the agent's one ``frontier_value`` hook."""

    def __init__(self, fn):
        self.fn = fn

    def cost(self, features: np.ndarray, xy: np.ndarray) -> np.ndarray:
        return np.asarray(self.fn(xy), np.float64)


class FrontierValue:
    """ĝ: features (n, d) -> the expected geodesic distance (m) from each frontier cell to the target.

    A ReLU MLP on standardised features: ``layers`` is a list of (W, b) pairs, the last one to a
    single output, added to ``offset`` (the training targets' mean). ``meta``: how it was fitted.
    """

    def __init__(self, layers, mean, std, offset: float = 0.0, feature_names=FEATURE_NAMES,
                 meta: dict | None = None):
        self.layers = [(np.asarray(w, np.float64), np.asarray(b, np.float64)) for w, b in layers]
        self.mean = np.asarray(mean, np.float64)
        self.std = np.asarray(std, np.float64)
        self.offset = float(offset)
        self.feature_names = list(feature_names)
        self.meta = dict(meta or {})
        d = len(self.feature_names)
        if self.mean.shape != (d,) or self.std.shape != (d,) or not self.layers:
            raise ValueError(f"frontier value: mean and std must be ({d},) for {d} features, with >= 1 layer")
        if not (np.isfinite(self.mean).all() and np.isfinite(self.std).all() and (self.std > 0).all()
                and all(np.isfinite(w).all() and np.isfinite(b).all() for w, b in self.layers)):
            raise ValueError("frontier value: non-finite weights or a std that is not positive")
        width = d
        for i, (w, b) in enumerate(self.layers):
            if w.ndim != 2 or w.shape[0] != width or b.shape != (w.shape[1],):
                raise ValueError(f"frontier value layer {i}: weights {w.shape} and bias {b.shape} do not "
                                 f"follow a width of {width}")
            width = w.shape[1]
        if width != 1:
            raise ValueError(f"the frontier value's last layer must have one output, has {width}")

    @property
    def n_features(self) -> int:
        return len(self.feature_names)

    def predict(self, x: np.ndarray) -> np.ndarray:
        """(n,) predicted distance (m) for features ``x`` (n, d)."""
        x = np.asarray(x, np.float64)
        if x.ndim != 2 or x.shape[1] != self.n_features:
            raise ValueError(f"the frontier value takes (n, {self.n_features}) features "
                             f"({', '.join(self.feature_names)}), got {x.shape}")
        h = (x - self.mean) / self.std
        for i, (w, b) in enumerate(self.layers):
            h = h @ w + b
            if i < len(self.layers) - 1:
                h = np.maximum(h, 0.0)
        return h[:, 0] + self.offset

    def cost(self, features: np.ndarray, xy: np.ndarray | None = None) -> np.ndarray:
        """The agent's hook (:class:`agents.frontier.FrontierAgent`): the extra cost (m) of each
        candidate, added to its path length. ``xy`` (the cells' map positions) is not used here; a
        recorder (``scripts/fit_frontier_value.py``) needs it for the oracle's labels."""
        return self.predict(features)

    # -- files ---------------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {"format": FORMAT, "feature_names": self.feature_names, "mean": self.mean.tolist(),
                "std": self.std.tolist(), "offset": self.offset,
                "layers": [[w.tolist(), b.tolist()] for w, b in self.layers], "meta": self.meta}

    def save(self, path: str | Path) -> Path:
        from vfe.fileio import write_json

        write_json(path, self.to_dict())
        return Path(path)

    @classmethod
    def load(cls, path: str | Path) -> FrontierValue:
        from vfe.fileio import read_json_artifact

        path = Path(path)
        d = read_json_artifact(path, FORMAT, "frontier value", "scripts/fit_frontier_value.py")
        if list(d.get("feature_names", [])) != list(FEATURE_NAMES):
            raise ConfigError(f"frontier value {path} was fitted on the features {d.get('feature_names')}; this "
                              f"version computes {list(FEATURE_NAMES)}: fit it again")
        try:
            return cls(d["layers"], d["mean"], d["std"], d.get("offset", 0.0), d["feature_names"], d.get("meta"))
        except (KeyError, TypeError, ValueError) as e:
            raise ConfigError(f"frontier value {path}: {e!r}") from e


def fit_frontier_value(x: np.ndarray, y: np.ndarray, groups: np.ndarray | None = None, hidden=(64, 64),
                       epochs: int = 60, batch: int = 512, lr: float = 3e-3, weight_decay: float = 1e-4,
                       huber: float = 1.0, seed: int = 0, meta: dict | None = None) -> FrontierValue:
    """Fit :class:`FrontierValue` on features ``x`` (n, d) and oracle distances ``y`` (n,) (m, finite)
    with a Huber loss (``huber`` m) and AdamW; deterministic for a seed on one thread.

    ``groups`` (n,) ints: the choice each row belongs to. Then the loss compares the predictions with the
    targets *within* each choice, both minus their choice's mean: only the ranking of the candidates of
    one choice matters to the agent, while the level of the distances (how far the target is in that
    episode) is most of their variance and is not in the map. The value is then defined up to a constant
    per choice (its ``offset`` is 0). Minibatches are whole choices (about ``batch`` rows)."""
    import torch

    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64).reshape(-1)
    if x.ndim != 2 or x.shape[1] != len(FEATURE_NAMES) or len(x) != len(y) or len(x) == 0:
        raise ValueError(f"fit_frontier_value needs (n, {len(FEATURE_NAMES)}) features and (n,) targets with "
                         f"n > 0, got {x.shape} and {y.shape}")
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        raise ValueError("fit_frontier_value: non-finite features or targets (drop unreachable cells first)")
    if groups is not None:
        groups = np.asarray(groups).reshape(-1)
        if len(groups) != len(x):
            raise ValueError(f"fit_frontier_value: {len(groups)} group ids for {len(x)} rows")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a net this small only loses to thread start-up (7x slower on 2 threads)
    try:
        return _fit(torch, x, y, groups, hidden, epochs, batch, lr, weight_decay, huber, seed, meta)
    finally:
        torch.set_num_threads(threads)


def _fit(torch, x, y, groups, hidden, epochs, batch, lr, weight_decay, huber, seed, meta) -> FrontierValue:
    mean, std = x.mean(0), x.std(0)
    std = np.where(std > 1e-8, std, 1.0)
    offset = float(y.mean()) if groups is None else 0.0
    g = torch.Generator().manual_seed(int(seed))
    torch.manual_seed(int(seed))
    widths = [x.shape[1], *[int(h) for h in hidden], 1]
    mods = []
    for i in range(len(widths) - 1):
        mods.append(torch.nn.Linear(widths[i], widths[i + 1]))
        if i < len(widths) - 2:
            mods.append(torch.nn.ReLU())
    net = torch.nn.Sequential(*mods).double()
    xt = torch.from_numpy((x - mean) / std)
    yt = torch.from_numpy(y - offset)
    if groups is None:
        units = None  # minibatches of rows
        n_units, per_batch = len(x), max(1, int(batch))
    else:
        _, inverse = np.unique(groups, return_inverse=True)
        order = np.argsort(inverse, kind="stable")
        units = np.split(order, np.flatnonzero(np.diff(inverse[order])) + 1)  # the rows of each choice
        n_units, per_batch = len(units), max(1, round(int(batch) * len(units) / len(x)))
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=weight_decay)
    steps = epochs * max(1, math.ceil(n_units / per_batch))
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=steps)
    loss_fn = torch.nn.HuberLoss(delta=huber)
    last = math.nan
    for _ in range(epochs):
        perm = torch.randperm(n_units, generator=g).numpy()
        for k in range(0, n_units, per_batch):
            if units is None:
                idx = torch.from_numpy(perm[k:k + per_batch])
            else:
                chosen = [units[u] for u in perm[k:k + per_batch]]
                idx = torch.from_numpy(np.concatenate(chosen))
            pred, target = net(xt[idx])[:, 0], yt[idx]
            if units is not None:  # within-choice deviations
                gid = torch.from_numpy(np.repeat(np.arange(len(chosen)), [len(c) for c in chosen]))
                count = torch.bincount(gid).double()
                pred = pred - (torch.zeros(len(chosen), dtype=pred.dtype).index_add(0, gid, pred) / count)[gid]
                target = target - (torch.zeros(len(chosen), dtype=target.dtype).index_add(0, gid, target) / count)[gid]
            loss = loss_fn(pred, target)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            last = float(loss.detach())
    if not math.isfinite(last):
        raise RuntimeError("fit_frontier_value: the loss is not finite")
    layers = [(m.weight.detach().numpy().T.copy(), m.bias.detach().numpy().copy())
              for m in net if isinstance(m, torch.nn.Linear)]
    m = {**(meta or {}), "train_huber": last, "n_rows": int(len(x)), "hidden": list(widths[1:-1]),
         "epochs": int(epochs), "lr": lr, "weight_decay": weight_decay, "seed": int(seed),
         "target": "absolute" if groups is None else "within-choice"}
    return FrontierValue(layers, mean, std, offset, FEATURE_NAMES, m)
