"""Named task configurations (configs/tasks), the multi-room floor plan and the frontier baseline."""

import math
import warnings

import gymnasium as gym
import numpy as np
import pybullet as p
import pytest
import yaml
from gymnasium.utils.env_checker import check_env

import vfe_env
from vfe.camera import backproject
from vfe.render import render_rgbd
from vfe_env.env import NEAR_CLASSES, EnvConfig
from vfe_env.robot import RobotConfig, camera_pose
from vfe_env.scene import Room
from vfe_env.tasks import TASKS_DIR

REPO = TASKS_DIR.parent.parent


@pytest.fixture
def make(tiny_checkpoint):
    envs = []

    def _make(task, render_mode=None, **kw):
        kw.setdefault("checkpoint", str(tiny_checkpoint))
        env = gym.make(vfe_env.ENV_ID, render_mode=render_mode, **vfe_env.load_task(task, **kw))
        envs.append(env)
        return env

    yield _make
    for e in envs:
        e.close()


@pytest.fixture
def client():
    c = p.connect(p.DIRECT)
    yield c
    p.disconnect(c)


# -- configurations ------------------------------------------------------------------------------------
def test_named_tasks_are_the_env_defaults_the_small_room_and_multiroom():
    assert {"default", "small_room", "multiroom"} <= set(vfe_env.task_names())
    default = vfe_env.load_task("default")
    ref = EnvConfig()
    for key, value in default.items():
        if key == "robot":
            for k, v in value.items():
                assert getattr(ref.robot, k) == v, f"robot.{k}"
        else:
            assert getattr(ref, key) == value, key
    ppo_env = yaml.safe_load((REPO / "configs" / "ppo" / "default.yaml").read_text())["env"]
    small = vfe_env.load_task("small_room")
    for key in ("n_objects", "max_steps", "success_distance"):
        assert small[key] == ppo_env[key], key
    assert small["room_size"] == tuple(ppo_env["room_size"])
    multi = vfe_env.load_task("multiroom")
    # Habitat ObjectNav conventions kept
    assert (multi["max_steps"], multi["success_distance"]) == (500, 1.0)
    assert (multi["robot"]["forward_step"], multi["robot"]["turn_angle"]) == (0.25, 30.0)
    assert 8 <= multi["n_objects"] <= 12 and multi["layout"] == "grid" and multi["target_hidden"]


def test_multiroom_odometry_is_multiroom_with_the_slam_odometry_model_of_the_robot():
    """multiroom_odometry differs from multiroom only in the SLAM's odometry sigma, which is the robot's own
    odometry noise (the two cannot drift apart unnoticed)."""
    from vfe_env.robot import RobotConfig

    multi, odo = vfe_env.load_task("multiroom"), vfe_env.load_task("multiroom_odometry")
    assert {k: v for k, v in odo.items() if k != "mapper"} == multi
    assert "mapper" not in multi and set(odo["mapper"]) == {"odometry_sigma"}
    assert odo["mapper"]["odometry_sigma"] == tuple(RobotConfig(**odo["robot"]).odometry_noise)


def test_load_task_refuses_unknown_names_keys_and_values(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"task 'nope'.*multiroom"):
        vfe_env.load_task("nope")
    bad = tmp_path / "bad.yaml"
    bad.write_text("room_size: [6, 6]\nn_objets: 4\n")
    with pytest.raises(ValueError, match=r"bad\.yaml: unknown keys \['n_objets'\]"):
        vfe_env.load_task(bad)
    bad.write_text("layout: maze\n")
    with pytest.raises(ValueError, match=r"bad\.yaml: layout must be one of \('open', 'grid'\)"):
        vfe_env.load_task(bad)


def test_floor_plan_arguments_are_checked():
    with pytest.raises(ValueError, match="target_hidden=True needs interior walls"):
        EnvConfig(target_hidden=True)
    with pytest.raises(ValueError, match=r"near_distractors must be an integer in \[0, 4\]"):
        EnvConfig(near_distractors=5)
    with pytest.raises(ValueError, match=r"room_grid\[0\]=5: rooms 1.20 m wide cannot hold"):
        EnvConfig(layout="grid", room_grid=(5, 2))


def test_multiroom_env_passes_the_checker_and_observes_depth(make):
    env = make("multiroom", max_steps=20)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=0)
    assert obs["depth"].shape == (1, 24, 32) and info["n_objects_placed"] == 10
    assert len(env.unwrapped.room.walls) >= 4 and len(env.unwrapped.room.doors) == 4


# -- walls: geodesic distance, collisions, depth ---------------------------------------------------------
def test_interior_wall_enters_geodesic_distance_collisions_and_depth(client):
    room = Room(client, (6.0, 6.0))
    # a wall along x = 3 with a 1 m doorway at y in [4.5, 5.5]
    room.set_interior_walls([(2.95, 0.0, 3.05, 4.5), (2.95, 5.5, 3.05, 6.0)], doors=[(2.95, 4.5, 3.05, 5.5)])
    start, goal = np.array([1.5, 1.0]), np.array([4.5, 1.0])
    gx, gy = (np.arange(room.shape[0]) + 0.5) * room.cell, (np.arange(room.shape[1]) + 0.5) * room.cell
    mask = np.hypot(gx[:, None] - goal[0], gy[None, :] - goal[1]) <= 0.1
    field = room.distance_field(mask)
    geo = float(field[room.to_cell(start)])
    euclid = float(np.linalg.norm(goal - start))
    # the shortest path through the doorway bends at the lower jamb, a robot radius off it; its
    # length in the grid's 8-connected metric (octile: up to 8 % above Euclidean on slanted legs),
    # to the 0.1 m goal disc
    jamb = np.array([3.0, 4.5 + room.robot_radius])

    def octile(a, b):
        dx, dy = sorted(np.abs(np.asarray(b) - np.asarray(a)))
        return dy + (math.sqrt(2) - 1) * dx

    via_door = octile(start, jamb) + octile(jamb, goal) - 0.1
    assert geo > euclid + 4.0
    assert geo == pytest.approx(via_door, rel=0.03), (geo, via_door)
    # collisions: through the wall blocked, through the doorway free
    assert not room.segment_free([2.7, 2.0], [3.3, 2.0])
    assert room.segment_free([2.7, 5.0], [3.3, 5.0])
    # the camera sees the wall: the wall's pixels back-project onto its face at x = 2.95
    cfg = RobotConfig()
    pose = camera_pose((1.5, 2.0, 0.0), cfg)
    _, depth, seg = render_rgbd(client, cfg.camera, pose)
    on_wall = np.isin(seg, list(room.wall_bodies))
    assert on_wall.mean() > 0.3
    pts = backproject(depth, cfg.camera, pose, mask=on_wall)
    np.testing.assert_allclose(pts[:, 0], 2.95, atol=0.03)
    # lines of sight stop at walls
    assert not room.line_of_sight(start, goal)
    assert room.line_of_sight([2.0, 5.0], [4.0, 5.0])


def test_multiroom_target_is_not_visible_from_the_start(make):
    env = make("multiroom", features="geometry")
    u = env.unwrapped
    for seed in range(6):
        _, info = env.reset(seed=seed)
        targets = [o for o in u.room.objects if o.class_id == u.target]
        bodies = [o.body for o in targets]
        for k in range(12):  # every heading of the start position
            pose = camera_pose((u._pose[0], u._pose[1], k * math.pi / 6), u.cfg.robot)
            _, _, seg = render_rgbd(u.client, u.camera, pose)
            assert not np.isin(seg, bodies).any(), f"seed {seed}: target seen at heading {30 * k} deg"
        euclid = min(float(o.distance_to_footprint(u._pose[None, :2])[0]) for o in targets)
        assert info["geodesic_start_distance"] + u.cfg.success_distance > euclid - 0.05


def test_multiroom_places_near_class_distractors_away_from_the_target(make):
    env = make("multiroom", features="geometry")
    u = env.unwrapped
    found = 0
    for seed in range(40):
        env.reset(seed=seed)
        target = u.classes[u.target]
        if target not in NEAR_CLASSES:
            continue
        found += 1
        targets = [o for o in u.room.objects if o.class_id == u.target]
        near = [o for o in u.room.objects if o.class_name in NEAR_CLASSES[target]]
        assert len(near) >= u.cfg.near_distractors, (seed, target, [o.class_name for o in u.room.objects])
        # at least near_distractors of them stand 2 success distances from every target footprint
        gap = lambda a, b: min(a.distance_to_footprint(b.corners()).min(),  # noqa: E731
                               b.distance_to_footprint(a.corners()).min())
        apart = [o for o in near if all(gap(t, o) > 2 * u.cfg.success_distance for t in targets)]
        assert len(apart) >= u.cfg.near_distractors, seed
        if found == 3:
            break
    assert found == 3


def test_render_map_shows_the_interior_walls(make):
    multi = make("multiroom", render_mode="rgb_array", features="geometry")
    open_ = make("default", render_mode="rgb_array", features="geometry")
    multi.reset(seed=0)
    open_.reset(seed=0)
    wall = lambda f: int(np.all(f == (60, 60, 60), axis=-1).sum())  # noqa: E731
    fm, fo = multi.render(), open_.render()
    assert fm.shape == fo.shape
    assert wall(fm) > wall(fo) + 300  # the interior walls, drawn in the border's colour


# -- frontier baseline -----------------------------------------------------------------------------------
def test_frontier_beats_random_in_the_small_room(make):
    from agents.baselines import BASELINES
    from agents.rollout import run_episode

    env = make("small_room", features="oracle", include_depth=True, split="eval")
    seeds = range(100, 108)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # best_effort placement note
        rand = [run_episode(BASELINES["random"](seed=0), env, s) for s in seeds]
        front = [run_episode(BASELINES["frontier"](seed=0), env, s) for s in seeds]
    sr_rand = np.mean([e["success"] for e in rand])
    sr_front = np.mean([e["success"] for e in front])
    assert sr_front >= 0.5 and sr_front > sr_rand, (sr_front, sr_rand)


def test_frontier_needs_the_depth_observation(make):
    from agents.frontier import FrontierAgent

    env = make("small_room", features="oracle")
    obs, _ = env.reset(seed=0)
    with pytest.raises(ValueError, match="include_depth=True"):
        FrontierAgent().predict(obs)


def test_evaluate_cli_runs_the_frontier_baseline(tmp_path, tiny_checkpoint):
    from agents.evaluate import main

    rc = main(["--baseline", "frontier", "--episodes", "1", "--seed", "5", "--features", "oracle",
               "--checkpoint", str(tiny_checkpoint), "--env", "include_depth=true", "--env", "room_size=[3.5, 3.5]",
               "--env", "n_objects=3", "--env", "max_steps=30", "--out", str(tmp_path / "eval")])
    assert rc == 0 and (tmp_path / "eval" / "results.json").is_file()
    with pytest.raises(SystemExit, match=r"evaluate.py: error: the frontier baseline needs the depth observation"):
        main(["--baseline", "frontier", "--episodes", "1", "--features", "oracle", "--checkpoint", str(tiny_checkpoint),
              "--env", "max_steps=5", "--out", str(tmp_path / "nodepth")])
    assert not (tmp_path / "nodepth" / "results.json").exists()


def test_ppo_config_task_key_starts_the_env_from_the_task(tmp_path):
    """``task:`` in a PPO config: the task's env keys, then the config's env keys and env.* overrides."""
    from agents.train_ppo import load_config
    from vfe.config import ConfigError

    cfg = load_config(REPO / "configs" / "ppo" / "multiroom_prior.yaml", ["env.max_steps=300"])
    multi = vfe_env.load_task("multiroom")
    assert cfg["env"]["max_steps"] == 300 and cfg["env"]["n_objects"] == multi["n_objects"]
    assert cfg["env"]["room_size"] == list(multi["room_size"]) and "include_time" not in cfg["env"]
    assert cfg["env"]["robot"] == multi["robot"]
    bad = tmp_path / "bad.yaml"
    text = (REPO / "configs" / "ppo" / "multiroom_prior.yaml").read_text()
    bad.write_text(text.replace("task: multiroom", "task: no_such_task"))
    with pytest.raises(ConfigError, match="no_such_task"):
        load_config(bad)
