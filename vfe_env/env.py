"""VFEObjectSearch-v0: find an object of a target class in a room, seeing it through VFE features."""

from __future__ import annotations

import logging
import math
import time
import warnings
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import gymnasium as gym
import numpy as np
import pybullet as p
from gymnasium import spaces

from vfe.catalogue import MODELNET10_CLASSES
from vfe.render import render_rgbd
from vfe.slam import EMConfig, SemanticEMMapper
from vfe.slam.geometry import world_to_robot
from vfe_env.occupancy import MAP_CHANNELS, OccupancyMapper
from vfe_env.perception import FEATURE_MODES, Perception
from vfe_env.robot import (
    ACTION_NAMES,
    STOP,
    RobotConfig,
    camera_pose,
    check_int,
    check_real,
    motion,
    noisy_odometry,
    wrap,
)
from vfe_env.scene import Room, grid_walls

log = logging.getLogger(__name__)

#: the valid room side range (m): below 2 m no furniture fits beside the robot; above 20 m the
#: observation boxes (positions and pose within ±20 m) would clip
ROOM_SIDE_RANGE = (2.0, 20.0)
#: hard cap of ``n_objects`` whatever the room (a bound for placement time)
MAX_OBJECTS = 200
#: room layouts drawn per reset before giving up ("all": every object placed; "best_effort": as before)
MAX_LAYOUTS = {"all": 100, "best_effort": 20}
PLACEMENTS = tuple(MAX_LAYOUTS)
MESH_CHECKS = ("header", "full")
#: "open": one room (the default); "grid": the footprint divided into ``room_grid`` rooms by
#: interior walls with a doorway between every two neighbouring rooms (:func:`vfe_env.scene.grid_walls`)
LAYOUTS = ("open", "grid")
#: classes that look alike (a near class of each): with ``near_distractors`` > 0 a layout holds that
#: many objects of the target's near class (a desk when the target is a table, a dresser when it is a
#: night stand), placed away from the target; targets without a near class get none
NEAR_CLASSES: dict[str, tuple[str, ...]] = {"table": ("desk",), "desk": ("table",),
                                            "dresser": ("night_stand",), "night_stand": ("dresser",)}
#: start poses tried per layout for ``target_hidden`` before the layout is redrawn
HIDDEN_START_TRIES = 200


def object_capacity(room_size, clearance: float) -> int:
    """An upper bound on the objects a room can hold with ``placement_clearance`` = ``clearance``.

    Placement keeps every footprint ``clearance`` away from the walls and from the other
    footprints, so the footprints grown by ``clearance``/2 are disjoint discs-or-larger inside the
    room shrunk by ``clearance``/2: at most (W − c)(D − c) / (π c² / 4) of them (capped at
    :data:`MAX_OBJECTS`). It ignores the footprints' own area, so real rooms hold far fewer
    (a 6 × 6 m room with c = 0.45 m: bound 193, about 15-20 fit); :meth:`VFEObjectSearchEnv.reset`
    reports the number that did fit when a layout fails.
    """
    w, d = room_size
    c = float(clearance)
    if c <= 0:
        return MAX_OBJECTS
    return max(1, min(MAX_OBJECTS, int((w - c) * (d - c) / (math.pi * c * c / 4.0))))


def check_off_header(path: str | Path) -> None:
    """A cheap check of an OFF file (about 0.3 ms per ModelNet file against 9 ms for a full load):
    readable UTF-8 text, an ``OFF`` header with ``n_vertices n_faces`` counts > 0, and at least as
    many data lines as the counts promise. Raises :class:`vfe.meshes.modelnet.MeshFileError` naming
    the file. Bad numbers inside the lines are only found by a full load (``mesh_check="full"``)."""
    from vfe.meshes.modelnet import _COUNTS, MeshFileError, _data_lines

    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8", errors="strict")
    except (OSError, UnicodeDecodeError) as err:
        raise MeshFileError(f"{path}: cannot read as text OFF ({err})") from None
    if "#" in text:  # comments: the exact (slower) reading of vfe.meshes.modelnet
        lines = _data_lines(text)
    else:  # no comments: C-speed splitting; whitespace-only lines count as data (lenient, never a false refusal)
        raw = text.split("\n")
        n_data = len(raw) - raw.count("") - raw.count("\r")
        lines = iter(ln.strip() for ln in raw[:4] if ln.strip())
    head = next(lines, None)
    if head is None or not head.startswith("OFF"):
        raise MeshFileError(f"{path}: expected an 'OFF' header, got {head!r}")
    counts = head[3:].strip() or next(lines, "")
    m = _COUNTS.match(counts)
    if not m:
        raise MeshFileError(f"{path}: expected 'n_vertices n_faces [n_edges]' after OFF, got {counts!r}")
    nv, nf = int(m.group(1)), int(m.group(2))
    if nv < 3 or nf < 1:
        raise MeshFileError(f"{path}: header promises {nv} vertices and {nf} faces (need >= 3 and >= 1)")
    if "#" in text:
        n_body = sum(1 for _ in lines)
    else:
        n_body = n_data - (1 if head[3:].strip() else 2)  # minus the header line(s)
    if n_body < nv + nf:
        raise MeshFileError(f"{path}: header promises {nv} vertices and {nf} faces, file has {n_body} data lines")

_ENCODERS: dict = {}  # one encoder per process and checkpoint: loaded once, not per reset


def _encoder(checkpoint, device="cpu"):
    key = (str(checkpoint), str(device))
    if key not in _ENCODERS:
        from vfe.api import load_encoder

        _ENCODERS[key] = load_encoder(checkpoint, device=device)
    return _ENCODERS[key]


@dataclass
class EnvConfig:
    """Every parameter of the environment (``gym.make("VFEObjectSearch-v0", **overrides)``)."""

    room_size: tuple[float, float] = (6.0, 6.0)
    n_objects: int = 5
    classes: tuple[str, ...] = MODELNET10_CLASSES
    split: str = "train"  # "train" or "eval": disjoint object instances
    modelnet_root: str | None = None  # None = procedural shapes (the embedded default)
    procedural_per_class: int = 120
    procedural_test_per_class: int = 20
    features: str = "vfe"  # "vfe" | "oracle" | "geometry"
    checkpoint: str | None = None  # encoder checkpoint (None = bundled default for the source)
    device: str = "cpu"
    torch_threads: int | None = 1  # torch.set_num_threads in this process (None: leave it); the env's
    # small encoder batches run fastest on one thread (docs/results/environment.md)
    n_slots: int = 8
    max_steps: int = 500
    success_distance: float = 1.0
    success_reward: float = 10.0
    step_penalty: float = 0.01
    shaping_weight: float = 1.0  # reward += w · (previous − current geodesic distance); 0 = off
    collision_penalty: float = 0.0
    include_depth: bool = False
    # the previous action (one-hot, zeros after reset) and whether its move was blocked: the
    # prev-action input of Habitat's ObjectNav baselines, so a memoryless policy can tell a blocked
    # MOVE_FORWARD (which the scripted heuristic detects from its own memory) from a free one
    include_action_history: bool = True
    # the fraction of the step budget left, 1 − steps / max_steps: the episode ends at a time limit, so
    # without it the best action is not a function of the observation (Pardo et al., "Time Limits in
    # Reinforcement Learning", ICML 2018); e.g. a guess that pays only when time is about to run out
    include_time: bool = False
    depth_obs_size: tuple[int, int] = (24, 32)
    # the map memory (vfe_env.occupancy): a robot-centred, heading-up occupancy crop of map_size ×
    # map_size cells of map_cell m (obstacle / free / trail), built from the depth_obs_size depth and
    # the pose estimate, as obs["map"]; what a feed-forward policy cannot remember itself
    include_map: bool = False
    map_size: int = 48
    map_cell: float = 0.25
    min_pixels: int = 60
    semantic_views: str = "complete"  # "complete": class evidence only from whole, unoccluded views; "all"
    loglik_clip: float = 30.0
    # a class-conditional size likelihood p(size | c) (vfe.size_prior): a bundled name ("procedural")
    # or a JSON path; with features="vfe" each complete view's log p(visible size | c) is added to the
    # encoder's class log-likelihood (its grid is scale-normalised: it never sees size). None = off
    # (every result before session 17); ignored by "oracle" and "geometry"; refused with modelnet_root
    # (meshes there are scaled to one nominal size per class: size would leak the label)
    size_likelihood: str | None = None
    placement_clearance: float = 0.45
    # "best_effort" (default): n_objects is a maximum: an object that does not fit in 50 tries is left
    # out (info["n_objects_placed"] counts those placed; a warning says so once per env). The rule
    # every shipped policy and result was made with: in the Quickstart's 3.5 m room only 27 % of
    # layouts hold all 3 objects. "all": exactly n_objects (a layout where one does not fit is redrawn,
    # keeping the target class; reset raises, naming n_objects and how many fitted, after
    # MAX_LAYOUTS["all"] failed layouts; infeasible for 15 % of the Quickstart's seeds: bed or sofa
    # targets leave no room for two more objects and a start 1 m away)
    placement: str = "best_effort"
    # meshes under modelnet_root are checked at construction: "header" (the OFF header and line
    # count of every file, ~2 s for the 3,928 train files of modelnet10-dev) or "full" (load each
    # once: ~35 s for them); a file that fails a later full load at reset is treated the same way
    mesh_check: str = "header"
    skip_bad_meshes: bool = False  # True: log bad meshes and leave them out instead of raising
    # the floor plan (LAYOUTS): "open" = one room; "grid" = room_grid (nx, ny) rooms separated by
    # interior walls of wall_thickness m with a door_width m doorway (positions drawn per reset);
    # in "grid" furniture stands square to the walls (yaw a multiple of 90 degrees) and gets 200
    # placement tries instead of 50 (10 objects fit a 10 x 8 m four-room plan with placement="all")
    layout: str = "open"
    room_grid: tuple[int, int] = (2, 2)
    door_width: float = 1.0
    wall_thickness: float = 0.1
    # objects (among n_objects) of the target's near class (NEAR_CLASSES), at least
    # 2 * success_distance from every target footprint
    near_distractors: int = 0
    # True: the start pose sees no target-class object at any heading (every line of sight to their
    # footprints crosses an interior wall; needs layout="grid")
    target_hidden: bool = False
    robot: RobotConfig = field(default_factory=RobotConfig)
    mapper: EMConfig = field(default_factory=EMConfig)

    def __post_init__(self):
        """Refuse bad arguments at construction with an error naming the argument and its valid range."""
        if self.features not in FEATURE_MODES:
            raise ValueError(f"features must be one of {FEATURE_MODES}, got {self.features!r}")
        if self.split not in ("train", "eval"):
            raise ValueError(f"split must be 'train' or 'eval', got {self.split!r}")
        if self.semantic_views not in ("complete", "all"):
            raise ValueError(f"semantic_views must be 'complete' or 'all', got {self.semantic_views!r}")
        if self.size_likelihood is not None and not (isinstance(self.size_likelihood, str) and self.size_likelihood):
            raise ValueError("size_likelihood must be None, a bundled name ('procedural') or a JSON path, got "
                             f"{self.size_likelihood!r}")
        if self.size_likelihood is not None:
            from vfe.size_prior import BUNDLED, size_likelihood_path

            path = size_likelihood_path(self.size_likelihood)
            if not path.is_file():
                raise ValueError(f"size_likelihood {self.size_likelihood!r}: no such file {path} (a bundled name is "
                                 f"one of {sorted(BUNDLED)}, or a JSON path from scripts/fit_size_likelihood.py)")
            if self.size_likelihood not in BUNDLED:  # a path: absolute, so that workers elsewhere find it
                self.size_likelihood = str(path.resolve())
        if self.size_likelihood is not None and self.modelnet_root is not None:
            # vfe.catalogue.to_object_frame scales every ModelNet mesh to its class's nominal size, so a
            # view's size would all but name its class: a label leak, not perception
            raise ValueError("size_likelihood needs procedural objects (modelnet_root=None): ModelNet meshes are "
                             "scaled to one nominal size per class (vfe.catalogue.NOMINAL_SIZE), so their size "
                             "would give the class away")
        if self.placement not in PLACEMENTS:
            raise ValueError(f"placement must be one of {PLACEMENTS}, got {self.placement!r}")
        if self.mesh_check not in MESH_CHECKS:
            raise ValueError(f"mesh_check must be one of {MESH_CHECKS}, got {self.mesh_check!r}")
        if self.layout not in LAYOUTS:
            raise ValueError(f"layout must be one of {LAYOUTS}, got {self.layout!r}")
        for name in ("include_depth", "include_action_history", "include_time", "include_map", "skip_bad_meshes",
                     "target_hidden"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(f"{name} must be true or false, got {getattr(self, name)!r}")
        if isinstance(self.classes, str) or not self.classes or len(set(self.classes)) != len(self.classes):
            raise ValueError(f"classes must be a non-empty sequence of distinct class names, got {self.classes!r}")
        self.classes = tuple(self.classes)
        self.room_size = self._pair("room_size", self.room_size, lambda n, v: check_real(n, v, *ROOM_SIDE_RANGE))
        self.depth_obs_size = self._pair("depth_obs_size", self.depth_obs_size, lambda n, v: check_int(n, v, 1, 1024))
        check_real("placement_clearance", self.placement_clearance, 0.0, 2.0)
        cap = object_capacity(self.room_size, self.placement_clearance)
        if isinstance(self.n_objects, int) and not isinstance(self.n_objects, bool) and self.n_objects > cap:
            w, d = self.room_size
            raise ValueError(f"n_objects={self.n_objects} cannot fit: a {w:g} x {d:g} m "
                             f"room with placement_clearance={self.placement_clearance:g} m holds at most {cap} "
                             f"objects (an upper bound; far fewer fit in practice); valid: 1..{cap}")
        check_int("n_objects", self.n_objects, 1, cap)
        self.room_grid = self._pair("room_grid", self.room_grid, lambda n, v: check_int(n, v, 1, 10))
        check_real("door_width", self.door_width, 0.0, 5.0, lo_open=True)
        check_real("wall_thickness", self.wall_thickness, 0.0, 1.0, lo_open=True)
        if self.layout == "grid":
            for i, (side, n) in enumerate(zip(self.room_size, self.room_grid)):
                if n > 1 and side / n < self.door_width + 0.6:
                    raise ValueError(f"room_grid[{i}]={n}: rooms {side / n:.2f} m wide cannot hold a "
                                     f"door_width={self.door_width:g} m doorway (need door_width + 0.6 m)")
        check_int("near_distractors", self.near_distractors, 0, self.n_objects - 1)
        if self.target_hidden and (self.layout != "grid" or self.room_grid == (1, 1)):
            raise ValueError("target_hidden=True needs interior walls (layout='grid' with room_grid other "
                             f"than (1, 1)), got layout={self.layout!r}, room_grid={self.room_grid}")
        check_int("procedural_per_class", self.procedural_per_class, 1, 100_000)
        check_int("procedural_test_per_class", self.procedural_test_per_class, 1, 100_000)
        if self.torch_threads is not None:
            check_int("torch_threads", self.torch_threads, 1, 1024)
        check_int("n_slots", self.n_slots, 1, 256)
        check_int("map_size", self.map_size, 4, 256)
        check_real("map_cell", self.map_cell, 0.0, 5.0, lo_open=True)
        check_int("max_steps", self.max_steps, 1, 10**7)
        check_int("min_pixels", self.min_pixels, 1, 10**7)
        check_real("success_distance", self.success_distance, 0.0, max(self.room_size), lo_open=True)
        for name in ("success_reward", "step_penalty", "shaping_weight", "collision_penalty"):
            check_real(name, getattr(self, name), 0.0, 1e6)
        check_real("loglik_clip", self.loglik_clip, 0.0, 1e4, lo_open=True)
        if isinstance(self.robot, dict):
            try:
                self.robot = RobotConfig(**self.robot)
            except TypeError as err:
                raise ValueError(f"robot: {err}; valid keys: {sorted(RobotConfig.__dataclass_fields__)}") from None
        if not isinstance(self.robot, RobotConfig):
            raise ValueError(f"robot must be a dict of RobotConfig fields, got {self.robot!r}")
        if isinstance(self.mapper, dict):
            try:
                self.mapper = EMConfig(**self.mapper)
            except TypeError as err:
                raise ValueError(f"mapper: {err}; valid keys: {sorted(EMConfig.__dataclass_fields__)}") from None
        if not isinstance(self.mapper, EMConfig):
            raise ValueError(f"mapper must be a dict of vfe.slam.EMConfig fields, got {self.mapper!r}")

    @staticmethod
    def _pair(name: str, value, check) -> tuple:
        if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 2:
            raise ValueError(f"{name} must be two numbers, got {value!r}")
        return tuple(check(f"{name}[{i}]", v) for i, v in enumerate(value))


class VFEObjectSearchEnv(gym.Env):
    """
    ## Description
    A robot with a depth camera stands in a room with furniture at real metric scale (procedural
    shapes by default, ModelNet meshes with ``modelnet_root=``) and must find an object of a target
    class (ObjectNav). Each step it renders depth and segmentation with PyBullet's TinyRenderer;
    every object seen by at least ``min_pixels`` valid pixels becomes a single-view voxel grid
    (:func:`vfe.voxel.single_view`, the function that made the VAE's training data) and is encoded
    by the VFE encoder into μ^{sc} and class log-likelihoods log p_ψ(μ^{sc} | c). An EM
    probabilistic data association (:class:`vfe.slam.SemanticEMMapper`) tracks landmarks across
    steps from those detections and the noisy odometry; the agent observes the landmark map.

    ## Action Space
    ``Discrete(4)``: 0 STOP, 1 MOVE_FORWARD (0.25 m), 2 TURN_LEFT (30°), 3 TURN_RIGHT (30°)
    (ObjectNav defaults, see :class:`vfe_env.robot.RobotConfig`). A move into a wall or an object
    leaves the robot where it is (``info["collided"]``).

    ## Observation Space
    A ``Dict`` of float32 boxes; K = ``n_slots`` (8), C = number of classes (10), Z = the encoder's
    class latent size (16). Landmarks fill the slots nearest first; unused slots are zero with mask 0.

    | key                   | shape      | range          | meaning                                                  |
    |-----------------------|------------|----------------|----------------------------------------------------------|
    | ``target``            | (C,)       | {0, 1}         | one-hot of the target class                              |
    | ``landmark_position`` | (K, 2)     | [-20, 20] m    | landmark position in the robot frame (x forward, y left) |
    | ``landmark_logbelief``| (K, C)     | [-clip, 0]     | log b_j(c), the landmark's normalised class belief       |
    | ``landmark_target``   | (K,)       | [0, 1]         | b_j(target): belief that the landmark is the target      |
    | ``landmark_feature``  | (K, Z)     | [-50, 50]      | running mean of the landmark's μ^{sc} (0 for "geometry") |
    | ``landmark_confidence``| (K,)      | [0, 1]         | 1 − exp(−n_obs / 3), n_obs = summed association weights   |
    | ``landmark_mask``     | (K,)       | {0, 1}         | 1 where the slot holds a landmark                        |
    | ``pose``              | (4,)       | [-20, 20]      | estimated (x, y, cos yaw, sin yaw) in the start frame     |
    | ``last_action``       | (4,)       | {0, 1}         | one-hot of the previous action (zeros after reset)        |
    | ``collided``          | (1,)       | {0, 1}         | 1 if the previous MOVE_FORWARD was blocked                |
    | ``time_left`` (opt.)  | (1,)       | [0, 1]         | 1 − steps / max_steps (``include_time=True``)             |
    | ``depth`` (optional)  | (1, h, w)  | [0, 1]         | depth / depth_max, downsampled (``include_depth=True``)  |
    | ``map`` (optional)    | (3, M, M)  | {0, 1}         | obstacle / free / trail around the robot, heading up     |
    |                       |            |                | (``include_map=True``; :mod:`vfe_env.occupancy`)          |

    By default (``semantic_views="complete"``) only views of a whole object — not cut by the image
    border, not hidden behind a nearer object — carry class evidence, because the VAE was trained on
    whole-object views (``benchmarks/bench_env_consistency.py`` compares the two; numbers in
    docs/results/environment.md); partial views still update landmark positions.

    ``size_likelihood="procedural"`` (or a JSON path; :mod:`vfe.size_prior`) adds log p(size | c) of each
    complete view's visible height and span to the encoder's class log-likelihood: the grid is
    scale-normalised, so the encoder never sees size. Procedural scenes only (refused with
    ``modelnet_root``: those meshes are scaled to one nominal size per class).

    ``features="oracle"`` replaces the encoded evidence by the true class of each detection
    (log-likelihood 0 for it, −20 for the others; feature = that class's prior mean), and
    ``features="geometry"`` drops semantics (beliefs uniform, features 0, mapper without the
    semantic term) — the ablations of ``benchmarks/bench_ablations.py``.

    ## Rewards
    ``success_reward`` (10) when the agent calls STOP within ``success_distance`` (1 m) of a target
    object; −``step_penalty`` (0.01) every step; with ``shaping_weight`` w > 0 (default 1),
    w · (d_{t−1} − d_t) where d is the geodesic distance to the goal region; −``collision_penalty``
    for a blocked move (0 by default). ``info`` carries every term (``reward_success``,
    ``reward_step``, ``reward_shaping``, ``reward_collision``).

    Distances are measured from the robot's centre to the target object's **footprint** (the
    rectangle of its mesh's bounding box on the floor), so "within 1 m" means within 1 m of the
    object's surface as seen from above. Geodesic distances come from an occupancy grid of the room
    (5 cm cells, objects' footprints inflated by the robot radius, 8-connected Dijkstra).
    SPL = S · L* / max(L*, L) with L* the geodesic start distance to the goal region and L the path
    length; SoftSPL = (1 − d_T / d_0) · L* / max(L*, L).

    ## Starting State
    ``reset(seed=...)`` draws, from ``self.np_random`` only: the target class, ``n_objects`` objects
    (one of the target class, the others uniformly from all classes) from the split's instances,
    their non-overlapping placements and yaws, and the robot's start pose (free, with the goal
    reachable and at least 1 m beyond the success distance).

    ``n_objects`` above :func:`object_capacity` (an area bound) is refused at construction. With
    ``placement="best_effort"`` (default) it is a maximum: an object that does not fit in 50 tries
    is left out, ``info["n_objects_placed"]`` counts those placed and a warning says so once per
    env. ``placement="all"`` places every one of them: a layout where one does not fit is redrawn
    with the same target class (so the other objects lean towards the smaller classes in a crowded
    room), and after 100 failed layouts ``reset`` raises an error naming ``n_objects`` and the most
    that fitted. Placement is bounded: at most 20 (100) layouts of n_objects × 50 tries.

    ``layout="grid"`` divides the footprint into ``room_grid`` rooms by interior walls (2.5 m tall,
    ``wall_thickness`` m) with a ``door_width`` m doorway between every two neighbouring rooms, at
    positions drawn per reset before the furniture; walls are rendered, block moves, enter the
    geodesic distance (shortest paths go through the doorways) and occlude views (a view cut by a
    wall carries no class evidence with ``semantic_views="complete"``). Furniture stands square to the
    walls (200 tries per object) and never in front of a doorway. ``near_distractors`` of the objects
    are of the target's near class (:data:`NEAR_CLASSES`) at least 2 × ``success_distance`` from the
    target; ``target_hidden=True`` draws the start among free cells from which every line of sight to
    every target-class footprint crosses a wall (at most :data:`HIDDEN_START_TRIES` per layout).
    Named task configurations (``configs/tasks/*.yaml``, :func:`vfe_env.load_task`) hold these settings.

    ## Episode End
    Terminated when the agent calls STOP (success or not); truncated after ``max_steps`` (500):
    ``truncated`` is True at step ``max_steps`` even if that step also terminates, as
    :class:`gymnasium.wrappers.TimeLimit` does. ``gym.make`` wraps the env in a ``TimeLimit`` of
    ``max_steps``, so ``env.spec.max_episode_steps`` is the step budget that applies and
    spec-reading wrappers (``TimeAwareObservation``) work; change the budget with
    ``gym.make(..., max_steps=N)`` (Gymnasium's ``max_episode_steps=M`` adds a second limit that can
    only shorten it).

    ## Closing
    ``close()`` releases the PyBullet client; a later ``reset()`` opens a new one (the env is then
    as good as new: the same seed gives the same episode), while ``step()`` or ``render()`` on a
    closed env raise ``RuntimeError("... is closed ...")``.

    ## Arguments
    Any field of :class:`EnvConfig`, e.g. ``features``, ``split``, ``modelnet_root``, ``n_objects``,
    ``room_size``, ``include_depth``, ``checkpoint``, ``robot`` (a dict of
    :class:`vfe_env.robot.RobotConfig` fields) and ``mapper`` (of :class:`vfe.slam.EMConfig`), plus
    ``render_mode="rgb_array"``.

    >>> import gymnasium as gym, vfe_env
    >>> env = gym.make("VFEObjectSearch-v0", features="oracle")
    >>> obs, info = env.reset(seed=0)
    >>> sorted(obs)[:3]
    ['landmark_confidence', 'landmark_feature', 'landmark_logbelief']
    >>> obs["landmark_position"].shape
    (8, 2)
    >>> env.close()
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, render_mode: str | None = None, **overrides):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        unknown = set(overrides) - set(EnvConfig.__dataclass_fields__)
        if unknown:
            raise TypeError(f"unknown VFEObjectSearch-v0 arguments {sorted(unknown)}; "
                            f"valid: {sorted(EnvConfig.__dataclass_fields__)}")
        self.cfg = EnvConfig(**overrides)
        self.render_mode = render_mode
        cfg = self.cfg
        self.classes = list(cfg.classes)
        self.n_classes = len(self.classes)
        self._meshes: dict[str, object] = {}
        self._items = self._mesh_items()

        if cfg.torch_threads is not None:
            import torch

            torch.set_num_threads(int(cfg.torch_threads))
        self.encoder = None
        if cfg.features != "geometry":
            ckpt = cfg.checkpoint if cfg.checkpoint is not None else (
                "procedural" if cfg.modelnet_root is None else "modelnet10")
            self.encoder = _encoder(ckpt, cfg.device)
            if list(self.encoder.classes) != self.classes:
                raise ValueError(f"encoder checkpoint {ckpt!r} knows classes {self.encoder.classes}, the env "
                                 f"uses {self.classes}")
        self.feature_dim = self.encoder.cfg.latent_sizes["class"] if self.encoder is not None else 16
        self.camera = cfg.robot.camera
        self.perception = Perception(self.encoder, self.camera, features=cfg.features,
                                     min_pixels=cfg.min_pixels, n_classes=self.n_classes,
                                     semantic_views=cfg.semantic_views,
                                     size_likelihood=self._size_likelihood())
        mapper_cfg = replace(cfg.mapper, use_semantics=cfg.features != "geometry",
                             sensor_range=cfg.mapper.sensor_range or cfg.robot.depth_max,
                             sensor_fov=cfg.mapper.sensor_fov or math.radians(self.camera.fov_x))
        self.mapper = SemanticEMMapper(mapper_cfg)
        # the map memory: cells of 0.1 m (the frontier baseline's), pooled into map_cell m cells; it lives
        # in the start frame, whose yaw is arbitrary, so it spans the room's diagonal in every direction
        self.occupancy = OccupancyMapper(cfg.robot, cell=min(0.1, cfg.map_cell),
                                         extent=math.hypot(*cfg.room_size) + 1.0) if cfg.include_map else None
        self._occ = None

        self.client = None
        self._open()

        k, c, z = cfg.n_slots, self.n_classes, self.feature_dim
        box = lambda lo, hi, shape: spaces.Box(lo, hi, shape=shape, dtype=np.float32)
        obs = {
            "target": box(0.0, 1.0, (c,)),
            "landmark_position": box(-20.0, 20.0, (k, 2)),
            "landmark_logbelief": box(-cfg.loglik_clip, 0.0, (k, c)),
            "landmark_target": box(0.0, 1.0, (k,)),
            "landmark_feature": box(-50.0, 50.0, (k, z)),
            "landmark_confidence": box(0.0, 1.0, (k,)),
            "landmark_mask": box(0.0, 1.0, (k,)),
            "pose": box(-20.0, 20.0, (4,)),
        }
        if cfg.include_action_history:
            obs["last_action"] = box(0.0, 1.0, (4,))
            obs["collided"] = box(0.0, 1.0, (1,))
        if cfg.include_time:
            obs["time_left"] = box(0.0, 1.0, (1,))
        if cfg.include_depth:
            obs["depth"] = box(0.0, 1.0, (1, *cfg.depth_obs_size))
        if cfg.include_map:
            obs["map"] = box(0.0, 1.0, (len(MAP_CHANNELS), cfg.map_size, cfg.map_size))
        self.observation_space = spaces.Dict(obs)
        self.action_space = spaces.Discrete(4)
        self._rgb = None
        self._last_action, self._collided = None, False
        self._steps = None  # None until the first reset
        self._warned_placement = False
        self.timings: dict[str, float] = {}

    def _open(self) -> None:
        """Connect a PyBullet client and build the room's shell in it (at construction, and at the
        first reset after ``close()``)."""
        self.client = p.connect(p.DIRECT)
        self.room = Room(self.client, self.cfg.room_size, robot_radius=self.cfg.robot.radius)

    def _check_open(self, what: str) -> None:
        if self.client is None:
            raise RuntimeError(f"VFEObjectSearch-v0 is closed: {what}() needs its PyBullet client; "
                               f"call reset() to reopen it")

    # -- objects ---------------------------------------------------------------------------------------
    def _mesh_items(self):
        cfg = self.cfg
        split = "train" if cfg.split == "train" else "test"
        if cfg.modelnet_root is None:
            from vfe.meshes.procedural import items

            all_items = items(n_per_class=cfg.procedural_per_class, test_per_class=cfg.procedural_test_per_class,
                              classes=tuple(self.classes))
        else:
            from vfe.meshes.modelnet import modelnet_items

            all_items = modelnet_items(cfg.modelnet_root, classes=list(self.classes), splits=(split,))
        by_class = {c: [it for it in all_items if it.class_name == c and it.split == split] for c in self.classes}
        if cfg.modelnet_root is not None:
            by_class = {c: [it for it in pool if self._validate(it)] for c, pool in by_class.items()}
        empty = [c for c, v in by_class.items() if not v]
        if empty:
            raise ValueError(f"no {split} models of classes {empty} in the mesh source"
                             + (" (after skipping bad meshes)" if cfg.modelnet_root is not None else ""))
        return by_class

    def _bad_mesh(self, item, err: Exception) -> None:
        """Log a bad mesh when ``skip_bad_meshes``; otherwise raise an error naming the file."""
        if not self.cfg.skip_bad_meshes:
            raise type(err)(f"{err} (mesh of VFEObjectSearch-v0's modelnet_root; pass skip_bad_meshes=True "
                            f"to leave bad meshes out)") from err
        log.warning("VFEObjectSearch-v0: skipping bad mesh %s: %s", item.path, err)

    def _validate(self, item) -> bool:
        """True if ``item``'s file passes ``mesh_check``; False (logged) for a bad one with
        ``skip_bad_meshes``, else the error naming the file."""
        from vfe.meshes.modelnet import MeshFileError

        try:
            if self.cfg.mesh_check == "full":
                self._meshes[item.name] = item.load()
            else:
                check_off_header(item.path)
        except (MeshFileError, ValueError) as err:
            self._bad_mesh(item, err)
            return False
        return True

    def _mesh(self, item):
        if item.name not in self._meshes:
            self._meshes[item.name] = item.load()
        return self._meshes[item.name]

    # -- gymnasium API ---------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if self.client is None:  # closed: reopen (a new PyBullet client; cached meshes are kept)
            self._open()
        cfg = self.cfg
        rng = self.np_random
        if cfg.layout == "grid":  # a new floor plan (door positions) per episode
            walls, doors, keep = grid_walls(cfg.room_size, cfg.room_grid, cfg.door_width, cfg.wall_thickness, rng)
            self.room.set_interior_walls(walls, doors, keep)
        keep_target = cfg.placement == "all"
        target, most, tries = None, 0, MAX_LAYOUTS[cfg.placement]
        for _ in range(tries):
            placed = self._populate(rng, target)
            if placed == cfg.n_objects or (placed > 0 and not keep_target):
                if self._place_robot(rng):
                    break
            most = max(most, placed)
            if keep_target:
                target = self.target
        else:
            w, d = cfg.room_size
            if most == 0 and keep_target:
                raise RuntimeError(f"the target class {self.classes[self.target]!r} did not fit in {tries} layouts "
                                   f"of the {w:g} x {d:g} m room (placement_clearance={cfg.placement_clearance:g} "
                                   f"m); use a larger room or a smaller placement_clearance")
            if most < cfg.n_objects and keep_target:
                raise RuntimeError(f"n_objects={cfg.n_objects} do not fit (placement='all'): in {tries} layouts of the "
                                   f"{w:g} x {d:g} m room (placement_clearance={cfg.placement_clearance:g} m) the "
                                   f"best placed {most} before one did not fit; use n_objects <= {max(most, 1)}, a "
                                   f"larger room or placement='best_effort'")
            raise RuntimeError(f"could not lay out the {w:g} x {d:g} m room with a reachable target in {tries} "
                               f"tries (n_objects={cfg.n_objects}, success_distance={cfg.success_distance:g}); "
                               f"use fewer objects or a larger room")
        placed = len(self.room.objects)
        if placed < cfg.n_objects and not self._warned_placement:
            self._warned_placement = True
            # one message per n_objects, so Python's default filter shows it once per process
            warnings.warn(f"VFEObjectSearch-v0: n_objects={cfg.n_objects} is a maximum with placement='best_effort': "
                          f"objects that do not fit are left out (info['n_objects_placed'] counts those placed); "
                          f"pass placement='all' to require every object", stacklevel=2)
        self._steps = 0
        self._path_length = 0.0
        self._path = [self._pose[:2].copy()]
        self._pose_start = self._pose.copy()
        self.mapper.reset((0.0, 0.0, 0.0))
        self._d0 = self._geodesic(self._pose)
        self._d_prev = self._d0
        self._last_detections = []
        self._last_action, self._collided = None, False
        self._occ = self.occupancy.new_memory() if self.occupancy is not None else None
        self._perceive(np.zeros(3))
        return self._observation(), self._info(reward_terms={}, collided=False)

    def _populate(self, rng, target: int | None = None) -> int:
        """Lay out the room's objects, the target class first (``target``, or drawn when None);
        returns how many were placed: 0 when the target itself does not fit, fewer than
        ``n_objects`` when one did not fit in 50 tries (``placement="all"`` stops there; with
        "best_effort" it goes on without that object). At most n_objects × 50 placement tries."""
        cfg = self.cfg
        self.room.clear_objects()
        self.target = int(rng.integers(self.n_classes)) if target is None else int(target)
        near = [self.classes.index(c) for c in NEAR_CLASSES.get(self.classes[self.target], ()) if c in self.classes]
        n_near = cfg.near_distractors if near else 0
        classes = [self.target] + [near[int(rng.integers(len(near)))] for _ in range(n_near)]
        classes += [int(rng.integers(self.n_classes)) for _ in range(cfg.n_objects - 1 - n_near)]
        w, d = self.room.size
        aligned = cfg.layout == "grid"
        tries = 200 if aligned else 50
        for n, cls in enumerate(classes):
            pool = self._items[self.classes[cls]]
            item = pool[int(rng.integers(len(pool)))]
            mesh = self._load_for_layout(item, pool)
            if mesh is None:  # a bad mesh, left out (skip_bad_meshes): redraw the layout
                self.room.refresh_free()
                return 0
            lo, hi = mesh.bounds
            half = 0.5 * (hi[:2] - lo[:2])
            for _ in range(tries):
                pos = rng.uniform([0.3, 0.3], [w - 0.3, d - 0.3])
                # furniture in a floor plan stands square to the walls (packs far better); open room: any yaw
                yaw = float(rng.integers(4)) * 0.5 * math.pi if aligned else float(rng.uniform(-math.pi, math.pi))
                c, s = math.cos(yaw), math.sin(yaw)
                corners = np.array([[half[0], half[1]], [-half[0], half[1]], [-half[0], -half[1]],
                                    [half[0], -half[1]]]) @ np.array([[c, -s], [s, c]]).T + pos
                if self.room.can_place(corners, cfg.placement_clearance) and (
                        not n_near or self._apart(cls, pos, yaw, half, n_near)):
                    self._add(item, mesh, cls, pos, yaw)
                    break
            else:
                if n == 0 or cfg.placement == "all":
                    self.room.refresh_free()
                    return n  # the target itself (n = 0) or object n does not fit
        self.room.refresh_free()
        return len(self.room.objects)

    def _apart(self, cls: int, pos, yaw: float, half, n_near: int) -> bool:
        """True unless a footprint of class ``cls`` at (pos, yaw, half) would stand within 2 success
        distances of its opposite: a near-class distractor (objects 1..n_near) of any target-class
        footprint, or a later target-class object of a distractor (it must not stand in a goal region)."""
        from vfe_env.scene import SceneObject

        n = len(self.room.objects)
        if 1 <= n <= n_near:
            others = [o for o in self.room.objects if o.class_id == self.target]
        elif cls == self.target:
            others = self.room.objects[1:n_near + 1]
        else:
            return True
        cand = SceneObject(body=-1, class_name="", class_id=cls, name="", position=np.asarray(pos, float),
                           yaw=float(yaw), half_extents=np.asarray(half, float), height=0.0)
        far = 2.0 * self.cfg.success_distance
        # the gap of two disjoint rectangles is reached at a corner of one of them
        return all(min(o.distance_to_footprint(cand.corners()).min(), cand.distance_to_footprint(o.corners()).min())
                   > far for o in others)

    def _load_for_layout(self, item, pool: list):
        """``item``'s mesh, or None for a bad one with ``skip_bad_meshes`` (then dropped from ``pool``)."""
        from vfe.meshes.modelnet import MeshFileError

        try:
            return self._mesh(item)
        except (MeshFileError, ValueError) as err:
            self._bad_mesh(item, err)
            pool.remove(item)
            if not pool:
                raise ValueError(f"no usable {item.split} models of class {item.class_name!r} left after "
                                 f"skipping bad meshes") from err
            return None

    def _add(self, item, mesh, cls: int, pos, yaw: float) -> None:
        try:
            self.room.add_object(mesh, self.classes[cls], cls, item.name, pos, yaw, colour_index=cls,
                                 update_free=False)
        except p.error as err:
            raise RuntimeError(f"PyBullet could not add the mesh of {item.path or item.name} "
                               f"({len(mesh.faces)} faces): {err}") from err

    def _place_robot(self, rng) -> bool:
        """Goal region, distance field and a start pose at least 1 m (geodesic) from the goal;
        False when no free start reaches the goal."""
        cfg = self.cfg
        targets = [o for o in self.room.objects if o.class_id == self.target]
        self._goal = self.room.goal_mask(targets, cfg.success_distance)
        self._dist = self.room.distance_field(self._goal)
        free = np.argwhere(self.room.free & np.isfinite(self._dist) &
                           (self._dist >= 1.0) & ~self._goal)
        if len(free) == 0:
            return False
        cell = self.room.cell
        if cfg.target_hidden:
            points = np.concatenate([_footprint_samples(o) for o in targets])
            for k in rng.permutation(len(free))[:HIDDEN_START_TRIES]:
                xy = (free[k] + 0.5) * cell
                if not self.room.line_of_sight(xy, points):
                    i, j = free[k]
                    break
            else:
                return False
        else:
            i, j = free[int(rng.integers(len(free)))]
        self._pose = np.array([(i + 0.5) * cell, (j + 0.5) * cell, float(rng.uniform(-math.pi, math.pi))])
        return True

    def target_visible_from(self, xy) -> bool:
        """True if a line of sight from ``xy`` reaches a target-class footprint past the interior walls."""
        points = np.concatenate([_footprint_samples(o) for o in self.room.objects if o.class_id == self.target])
        return self.room.line_of_sight(xy, points)

    def _geodesic(self, pose) -> float:
        return float(self._dist[self.room.to_cell(pose[:2])])

    def _target_distance(self, pose) -> float:
        """Euclidean distance from the robot's centre to the nearest target footprint."""
        return min(float(o.distance_to_footprint(pose[None, :2])[0]) for o in self.room.objects
                   if o.class_id == self.target)

    def step(self, action):
        self._check_open("step")
        if self._steps is None:
            raise RuntimeError("VFEObjectSearch-v0: call reset() before step()")
        if not self.action_space.contains(action):
            raise ValueError(f"invalid action {action!r}; expected an int in [0, 4): {ACTION_NAMES}")
        action = int(action)
        cfg = self.cfg
        t0 = time.perf_counter()
        self._steps += 1
        fwd, turn = motion(action, cfg.robot)
        old = self._pose.copy()
        collided = False
        if fwd:
            new_xy = old[:2] + fwd * np.array([math.cos(old[2]), math.sin(old[2])])
            if self.room.segment_free(old[:2], new_xy):
                self._pose[:2] = new_xy
                self._path_length += fwd
            else:
                collided = True
        self._pose[2] = wrap(old[2] + turn)
        self._path.append(self._pose[:2].copy())
        c, s = math.cos(old[2]), math.sin(old[2])
        dxy = self._pose[:2] - old[:2]
        true_delta = np.array([c * dxy[0] + s * dxy[1], -s * dxy[0] + c * dxy[1], wrap(self._pose[2] - old[2])])
        odom = noisy_odometry(true_delta, cfg.robot, self.np_random)
        self.timings = {}
        self._perceive(odom, blocked=collided)

        terms = {"reward_step": -cfg.step_penalty, "reward_success": 0.0, "reward_shaping": 0.0,
                 "reward_collision": -cfg.collision_penalty if collided else 0.0}
        d = self._geodesic(self._pose)
        if cfg.shaping_weight:
            terms["reward_shaping"] = cfg.shaping_weight * (self._d_prev - d)
        self._d_prev = d
        terminated = action == STOP
        self._success = terminated and self._target_distance(self._pose) <= cfg.success_distance
        if self._success:
            terms["reward_success"] = cfg.success_reward
        truncated = self._steps >= cfg.max_steps  # as gymnasium's TimeLimit: also on a terminating step
        reward = float(sum(terms.values()))
        info = self._info(terms, collided, done=terminated or truncated)
        self._last_action, self._collided = action, collided
        obs = self._observation()
        self.timings["total"] = time.perf_counter() - t0
        # per-stage wall times live in ``env.unwrapped.timings`` (not in info: info must be deterministic)
        self.timings["rest"] = self.timings["total"] - sum(
            self.timings.get(k, 0.0) for k in ("render", "voxelize", "encode", "associate", "map"))
        return obs, reward, terminated, truncated, info

    # -- perception and mapping ------------------------------------------------------------------------
    def _perceive(self, odom: np.ndarray, blocked: bool = False) -> None:
        cfg = self.cfg
        t0 = time.perf_counter()
        rgb, depth, seg = render_rgbd(self.client, self.camera, camera_pose(self._pose, cfg.robot))
        self._rgb = rgb
        if cfg.robot.depth_noise > 0:
            noise = self.np_random.standard_normal(depth.shape)
            depth = depth * (1.0 + cfg.robot.depth_noise * noise).astype(np.float32)
        self._depth = depth
        # the downsampled depth, once per step: the depth observation and the map memory both read it
        self._depth_obs = self._depth_small() if (cfg.include_depth or cfg.include_map) else None
        t1 = time.perf_counter()
        bodies = [o.body for o in self.room.objects]
        true_class = {o.body: o.class_id for o in self.room.objects}
        # the camera in the robot's own frame: perception never sees the true world pose
        dets, det_bodies = self.perception.detect(depth, seg, camera_pose((0.0, 0.0, 0.0), cfg.robot),
                                                  bodies, true_class, occluders=self.room.wall_bodies)
        t2 = time.perf_counter()
        self.mapper.step(odom, dets)
        t3 = time.perf_counter()
        self._last_detections = det_bodies
        self.timings.update(render=t1 - t0, voxelize=self.perception.timings["voxelize"],
                            encode=self.perception.timings["encode"], associate=t3 - t2)
        if self.occupancy is not None:  # the map memory, from what the agent could know: depth, pose estimate
            self.occupancy.update(self._occ, self._depth_obs, np.asarray(self.mapper.pose, float), blocked)
            self.timings["map"] = time.perf_counter() - t3

    def _size_likelihood(self):
        """The loaded ``size_likelihood`` for the vfe features (None when off or unused)."""
        cfg = self.cfg
        if cfg.size_likelihood is None or cfg.features != "vfe":
            return None
        from vfe.size_prior import load_size_likelihood

        return load_size_likelihood(cfg.size_likelihood)  # Perception checks its classes against the encoder's

    def _depth_small(self) -> np.ndarray:
        """(h, w) depth / depth_max of the camera image, nearest-pixel downsampled to depth_obs_size."""
        cfg = self.cfg
        h, w = cfg.depth_obs_size
        rows = ((np.arange(h) + 0.5) * self._depth.shape[0] / h).astype(int)
        cols = ((np.arange(w) + 0.5) * self._depth.shape[1] / w).astype(int)
        dep = self._depth[rows][:, cols]  # pick the pixels first, then normalise only those
        dep = np.where(np.isfinite(dep), dep, cfg.robot.depth_max) / cfg.robot.depth_max
        return dep.astype(np.float32).clip(0, 1)

    def slot_landmarks(self) -> np.ndarray:
        """The index in ``mapper.landmarks`` of the landmark in each observation slot: the ``n_slots``
        nearest to the robot, nearest first (ties in map order)."""
        lms = self.mapper.landmarks
        if not lms:
            return np.zeros(0, np.int64)
        return self._slot_order(world_to_robot(self.mapper.pose, np.array([lm.position for lm in lms])))

    def _slot_order(self, rel: np.ndarray) -> np.ndarray:
        """:meth:`slot_landmarks` from the landmarks' robot-frame positions ``rel`` (n, 2)."""
        return np.argsort(np.hypot(rel[:, 0], rel[:, 1]), kind="stable")[: self.cfg.n_slots]

    def _observation(self) -> dict:
        cfg = self.cfg
        k, c, z = cfg.n_slots, self.n_classes, self.feature_dim
        pose = self.mapper.pose
        lms = self.mapper.landmarks
        obs = {
            "target": np.zeros(c, np.float32),
            "landmark_position": np.zeros((k, 2), np.float32),
            "landmark_logbelief": np.zeros((k, c), np.float32),
            "landmark_target": np.zeros(k, np.float32),
            "landmark_feature": np.zeros((k, z), np.float32),
            "landmark_confidence": np.zeros(k, np.float32),
            "landmark_mask": np.zeros(k, np.float32),
            "pose": np.array([pose[0], pose[1], math.cos(pose[2]), math.sin(pose[2])], np.float32).clip(-20, 20),
        }
        obs["target"][self.target] = 1.0
        if lms:
            rel = world_to_robot(pose, np.array([lm.position for lm in lms]))
            for slot, j in enumerate(self._slot_order(rel)):  # rel once per step, not again in slot_landmarks
                lm = lms[j]
                obs["landmark_position"][slot] = np.clip(rel[j], -20, 20)
                if lm.class_logbelief is not None:
                    lb = np.clip(lm.class_logbelief, -cfg.loglik_clip, 0.0)
                    obs["landmark_logbelief"][slot] = lb
                    obs["landmark_target"][slot] = math.exp(lm.class_logbelief[self.target])
                else:
                    obs["landmark_logbelief"][slot] = -math.log(c)
                    obs["landmark_target"][slot] = 1.0 / c
                if lm.feature_mean is not None and len(lm.feature_mean) == z:
                    obs["landmark_feature"][slot] = np.clip(lm.feature_mean, -50, 50)
                obs["landmark_confidence"][slot] = 1.0 - math.exp(-lm.n_obs / 3.0)
                obs["landmark_mask"][slot] = 1.0
        if cfg.include_action_history:
            obs["last_action"] = np.zeros(4, np.float32)
            if self._last_action is not None:
                obs["last_action"][self._last_action] = 1.0
            obs["collided"] = np.array([float(self._collided)], np.float32)
        if cfg.include_time:
            # clipped: a caller may step on past the truncating step without a reset
            obs["time_left"] = np.array([max(0.0, 1.0 - self._steps / cfg.max_steps)], np.float32)
        if cfg.include_depth:
            obs["depth"] = self._depth_obs[None]
        if cfg.include_map:
            t0 = time.perf_counter()
            obs["map"] = self.occupancy.egocentric(self._occ, np.asarray(pose, float), cfg.map_size, cfg.map_cell)
            self.timings["map"] = self.timings.get("map", 0.0) + time.perf_counter() - t0
        return obs

    def _info(self, reward_terms: dict, collided: bool, done: bool = False) -> dict:
        d = self._geodesic(self._pose)
        success = bool(getattr(self, "_success", False)) if done else False
        l_opt = self._d0
        eff = l_opt / max(l_opt, self._path_length, 1e-9)
        info = {
            "is_success": success,
            "spl": float(success) * eff,
            "soft_spl": max(0.0, 1.0 - d / max(self._d0, 1e-9)) * eff,
            "distance_to_goal": d,
            "distance_to_target": self._target_distance(self._pose),
            "geodesic_start_distance": self._d0,
            "path_length": self._path_length,
            "collided": collided,
            "steps": self._steps,
            "target_class": self.classes[self.target],
            "n_landmarks": len(self.mapper.landmarks),
            "n_objects_placed": len(self.room.objects),
            "n_detections": len(self._last_detections),
            **reward_terms,
        }
        if not done:
            info["is_success"] = False
        return info

    # -- rendering -------------------------------------------------------------------------------------
    def render(self):
        if self.render_mode != "rgb_array":
            return None
        self._check_open("render")
        from vfe_env.render import compose_frame

        return compose_frame(self)

    def close(self):
        """Release the PyBullet client (idempotent); ``reset()`` reopens one, ``step()`` refuses."""
        if getattr(self, "client", None) is not None and p.isConnected(self.client):
            p.disconnect(self.client)
        self.client = None
        self._steps = None

    def world_from_map(self, points: np.ndarray) -> np.ndarray:
        """Mapper coordinates (start frame) -> world coordinates, for drawing."""
        from vfe.slam.geometry import robot_to_world

        return robot_to_world(self._pose_start, points)

    @property
    def config(self) -> dict:
        return asdict(self.cfg)


def _footprint_samples(obj, spacing: float = 0.05) -> np.ndarray:
    """Points on a footprint's edges, every ``spacing`` m or closer, and its centre (n, 2)."""
    c = obj.corners()
    pts = [obj.position[None]]
    for a, b in zip(c, np.roll(c, -1, axis=0)):
        n = max(2, int(math.ceil(np.linalg.norm(b - a) / spacing)) + 1)
        pts.append(a + (b - a) * np.linspace(0.0, 1.0, n)[:, None])
    return np.concatenate(pts)


def make_env(**kwargs) -> gym.Env:
    """The registered entry point of ``VFEObjectSearch-v0``: the env in a ``TimeLimit`` of its own
    ``max_steps``.

    Registering a fixed ``max_episode_steps`` would make ``gym.make`` add a ``TimeLimit`` of that
    value whatever ``max_steps`` says: ``gym.make(id, max_steps=1000)`` would be cut at 500 and
    ``max_steps=20`` would report ``spec.max_episode_steps == 500`` to spec-reading wrappers
    (``TimeAwareObservation`` would normalise time by the wrong budget). Wrapping here makes the
    spec of every made env carry the budget that applies, and both counters truncate on the same step.
    """
    env = VFEObjectSearchEnv(**kwargs)
    return gym.wrappers.TimeLimit(env, max_episode_steps=env.cfg.max_steps)


make_env.metadata = VFEObjectSearchEnv.metadata  # gym.make reads the render modes from the entry point
