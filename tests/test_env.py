import math

import gymnasium as gym
import numpy as np
import pybullet as p
import pytest
from gymnasium.utils.env_checker import check_env

import vfe_env
from vfe_env.perception import Perception
from vfe_env.robot import MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT
from vfe_env.scene import rectangles_overlap


@pytest.fixture
def make(tiny_checkpoint):
    envs = []

    def _make(**kw):
        kw.setdefault("checkpoint", str(tiny_checkpoint))
        env = gym.make(vfe_env.ENV_ID, **kw)
        envs.append(env)
        return env

    yield _make
    for e in envs:
        e.close()


def test_check_env(make):
    env = make(max_steps=20)
    check_env(env.unwrapped, skip_render_check=True)


def test_same_seed_same_observations(make):
    a, b = make(), make()
    actions = np.random.default_rng(3).choice([1, 1, 2, 3], size=25)
    oa, _ = a.reset(seed=7)
    ob, _ = b.reset(seed=7)
    state = np.random.get_state()
    for act in actions:
        for key in oa:
            np.testing.assert_array_equal(oa[key], ob[key], err_msg=key)
        oa, ra, *_ = a.step(int(act))
        ob, rb, *_ = b.step(int(act))
        assert ra == rb
    assert np.array_equal(np.random.get_state()[1], state[1]), "the env touched numpy's global RNG"
    oc, _ = a.reset(seed=8)
    assert not all(np.array_equal(oc[k], ob[k]) for k in oc)


def _greedy_action(env):
    """Follow the geodesic distance field: turn towards the free neighbour cell of least distance."""
    u = env.unwrapped
    x, y, yaw = u._pose
    best = None
    for k in range(12):  # the headings reachable by 30° turns
        a = yaw + k * math.pi / 6
        nxt = np.array([x + 0.25 * math.cos(a), y + 0.25 * math.sin(a)])
        if u.room.segment_free([x, y], nxt):
            d = u._geodesic(np.array([*nxt, 0.0]))
            if best is None or d < best[0]:
                best = (d, a)
    diff = math.remainder(best[1] - yaw, 2 * math.pi)
    if abs(diff) < 1e-6:
        return MOVE_FORWARD
    return TURN_LEFT if diff > 0 else TURN_RIGHT


def test_scripted_episodes_success_spl_and_rewards(make):
    env = make(features="geometry", shaping_weight=1.0)
    # STOP at once: the start is >= 1 m (geodesic) from the goal region, so this fails
    env.reset(seed=1)
    _, r, term, trunc, info = env.step(STOP)
    assert term and not trunc and not info["is_success"] and info["spl"] == 0.0
    assert r == pytest.approx(-0.01) and info["reward_success"] == 0.0
    # a planner that follows the distance field, then STOP: success with known SPL
    obs, info = env.reset(seed=2)
    d0 = info["geodesic_start_distance"]
    total, terms_sum = 0.0, 0.0
    for _ in range(300):
        if env.unwrapped._target_distance(env.unwrapped._pose) <= 0.9:
            break
        _, r, term, trunc, info = env.step(_greedy_action(env))
        total += r
        terms_sum += sum(v for k, v in info.items() if k.startswith("reward_"))
        assert not term
    _, r, term, _, info = env.step(STOP)
    assert term and info["is_success"]
    assert info["reward_success"] == 10.0
    assert info["spl"] == pytest.approx(d0 / max(d0, info["path_length"]))
    assert 0.4 < info["spl"] <= 1.0 and info["soft_spl"] == pytest.approx(info["spl"])
    assert total == pytest.approx(terms_sum)
    assert info["distance_to_goal"] == 0.0


def test_truncation_and_turning_costs(make):
    env = make(features="geometry", max_steps=5)
    env.reset(seed=0)
    for _ in range(5):
        _, r, term, trunc, info = env.step(TURN_LEFT)
        assert info["reward_shaping"] == 0.0 and r == pytest.approx(-0.01)
    assert trunc and not term


def test_render_shape(make):
    env = make(render_mode="rgb_array")
    env.reset(seed=0)
    env.step(MOVE_FORWARD)
    frame = env.render()
    u = env.unwrapped
    cam_w = round(u.camera.width * 288 / u.camera.height)
    assert frame.dtype == np.uint8 and frame.shape == (288, cam_w + 288 + 120, 3)


def test_objects_never_overlap(make):
    env = make(features="geometry", n_objects=8)
    for seed in range(15):
        env.reset(seed=seed)
        objs = env.unwrapped.room.objects
        assert objs[0].class_id == env.unwrapped.target
        for i in range(len(objs)):
            for j in range(i):
                assert not rectangles_overlap(objs[i].corners(), objs[j].corners())


def test_small_or_nan_crops_are_skipped(tiny_checkpoint):
    from vfe.api import load_encoder
    from vfe.camera import Camera

    cam = Camera(64, 48)
    per = Perception(load_encoder(tiny_checkpoint), cam, min_pixels=30)
    depth = np.full((48, 64), 2.0, np.float32)
    seg = -np.ones((48, 64), np.int32)
    seg[10:13, 10:13] = 5  # 9 pixels: too few
    seg[20:40, 20:40] = 6  # 400 pixels but NaN depth
    depth[20:40, 20:40] = np.nan
    seg[20:30, 45:60] = 7  # 150 good pixels
    pose = np.eye(4)
    pose[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # looking along world +x
    pose[2, 3] = 0.9
    dets, bodies = per.detect(depth, seg, pose, [5, 6, 7], {5: 0, 6: 1, 7: 2})
    assert bodies == [7] and len(dets) == 1 and dets[0].class_loglik.shape == (10,)


def test_vector_envs(tiny_checkpoint):
    venv = gym.make_vec(vfe_env.ENV_ID, num_envs=2, vectorization_mode="sync",
                        checkpoint=str(tiny_checkpoint), max_steps=10)
    obs, _ = venv.reset(seed=0)
    assert obs["landmark_position"].shape == (2, 8, 2)
    for _ in range(3):
        obs, r, term, trunc, info = venv.step(np.array([1, 2]))
    assert r.shape == (2,)
    venv.close()


def test_sb3_subproc_vec_env(tiny_checkpoint):
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import SubprocVecEnv

    # "module:EnvId" makes each spawned worker import vfe_env (which registers the id) first
    venv = make_vec_env(f"vfe_env:{vfe_env.ENV_ID}", n_envs=2, seed=0, vec_env_cls=SubprocVecEnv,
                        vec_env_kwargs={"start_method": "spawn"},
                        env_kwargs={"checkpoint": str(tiny_checkpoint), "max_steps": 10})
    obs = venv.reset()
    obs, r, done, info = venv.step(np.array([1, 3]))
    assert obs["landmark_mask"].shape == (2, 8) and len(info) == 2
    venv.close()


def test_close_releases_client_and_bad_arguments(make):
    env = make(features="geometry")
    client = env.unwrapped.client
    env.close()
    assert not p.isConnected(client)
    with pytest.raises(TypeError, match="unknown VFEObjectSearch-v0 arguments"):
        gym.make(vfe_env.ENV_ID, colour="red")
    with pytest.raises(ValueError, match="features"):
        gym.make(vfe_env.ENV_ID, features="magic")
    env2 = make(features="geometry")
    env2.reset(seed=0)
    with pytest.raises(ValueError, match="invalid action"):
        env2.unwrapped.step(7)


def test_action_history_observation(make):
    env = make()
    obs, _ = env.reset(seed=3)
    assert obs["last_action"].tolist() == [0, 0, 0, 0] and obs["collided"].tolist() == [0.0]
    obs, *_ = env.step(TURN_LEFT)
    assert obs["last_action"][TURN_LEFT] == 1 and obs["last_action"].sum() == 1 and obs["collided"][0] == 0
    for _ in range(60):  # straight ahead until a wall or an object blocks the move
        obs, _, _, _, info = env.step(MOVE_FORWARD)
        assert obs["collided"][0] == float(info["collided"]) and obs["last_action"][MOVE_FORWARD] == 1
        if info["collided"]:
            break
    assert info["collided"]
    obs, *_ = env.step(TURN_RIGHT)
    assert obs["collided"][0] == 0 and obs["last_action"][TURN_RIGHT] == 1
    off = make(include_action_history=False)
    assert "last_action" not in off.observation_space.spaces and "last_action" not in off.reset(seed=0)[0]


def test_time_left_observation(make):
    """``include_time``: 1 − steps / max_steps, from 1 at reset to 0 at the step that truncates."""
    env = make(include_time=True, max_steps=4)
    assert env.observation_space["time_left"].shape == (1,)
    obs, _ = env.reset(seed=3)
    seen = [float(obs["time_left"][0])]
    truncated = False
    while not truncated:
        obs, _, terminated, truncated, _ = env.step(TURN_LEFT)
        assert not terminated and env.observation_space.contains(obs)
        seen.append(float(obs["time_left"][0]))
    assert seen == pytest.approx([1.0, 0.75, 0.5, 0.25, 0.0])
    assert "time_left" not in make().observation_space.spaces  # off by default: older policies load
    with pytest.raises(ValueError, match="include_time"):
        make(include_time=1)


# -- hardening (issue 15): argument validation, capacity, closing, the registered step limit, bad meshes ----
@pytest.mark.parametrize("kw, name", [
    ({"success_distance": -1}, "success_distance"), ({"success_distance": float("nan")}, "success_distance"),
    ({"room_size": (float("nan"), 6.0)}, r"room_size\[0\]"), ({"room_size": (1e6, 1e6)}, r"room_size\[0\]"),
    ({"room_size": (6.0,)}, "room_size"), ({"n_objects": 2.5}, "n_objects"), ({"n_objects": 0}, "n_objects"),
    ({"max_steps": 0}, "max_steps"), ({"step_penalty": float("inf")}, "step_penalty"),
    ({"loglik_clip": 0}, "loglik_clip"), ({"placement_clearance": -0.1}, "placement_clearance"),
    ({"n_slots": True}, "n_slots"), ({"depth_obs_size": (0, 32)}, r"depth_obs_size\[0\]"),
    ({"robot": {"radius": float("nan")}}, "robot.radius"), ({"robot": {"depth_min": 7.0}}, "robot.depth_min"),
    ({"robot": {"odometry_noise": (0.01, -1, 0.0)}}, r"robot.odometry_noise\[1\]"),
    ({"robot": {"wheels": 3}}, "robot: .*wheels"), ({"placement": "tight"}, "placement"),
])
def test_bad_numeric_arguments_are_refused_at_construction(kw, name):
    with pytest.raises(ValueError, match=name) as err:
        gym.make(vfe_env.ENV_ID, features="geometry", **kw)
    if "room_size" in kw and len(kw["room_size"]) == 2:
        assert "[2, 20]" in str(err.value)  # the valid range is stated


def test_n_objects_beyond_the_room_is_refused_and_placement_is_bounded(make):
    import time

    with pytest.raises(ValueError, match=r"n_objects=1000 cannot fit.*holds at most 193"):
        gym.make(vfe_env.ENV_ID, features="geometry", n_objects=1000)
    # within the area bound but far more than fit: "all" names how many fitted, fast
    env = make(features="geometry", n_objects=60, placement="all")
    t0 = time.perf_counter()
    with pytest.raises(RuntimeError, match=r"n_objects=60 do not fit.*the best placed \d+ before"):
        env.reset(seed=0)
    assert time.perf_counter() - t0 < 600  # a hang guard only (~1 s here; n_objects=1000 took 24 s before)
    # "best_effort" (default) leaves objects out, says so once and counts them in info
    env = make(features="geometry", n_objects=60)
    with pytest.warns(UserWarning, match="n_objects=60 is a maximum"):
        _, info = env.reset(seed=0)
    assert info["n_objects_placed"] == len(env.unwrapped.room.objects) < 60
    # "all" with a count that fits places exactly that many
    env = make(features="geometry", n_objects=5, placement="all")
    for seed in range(3):
        _, info = env.reset(seed=seed)
        assert info["n_objects_placed"] == 5


def test_closed_env_reopens_on_reset_and_refuses_step(make):
    env = make(features="geometry", max_steps=10)
    obs0, _ = env.reset(seed=4)
    env.close()
    with pytest.raises(RuntimeError, match="is closed.*call reset"):
        env.unwrapped.step(1)
    env.close()  # idempotent
    obs1, _ = env.reset(seed=4)  # a new PyBullet client, the same episode
    for k in obs0:
        np.testing.assert_array_equal(obs0[k], obs1[k], err_msg=k)
    env.step(1)
    fresh = vfe_env.VFEObjectSearchEnv(features="geometry")
    with pytest.raises(RuntimeError, match=r"call reset\(\) before step"):
        fresh.step(1)
    fresh.close()


def test_registered_step_limit_matches_the_env_budget(make):
    from gymnasium.wrappers import TimeAwareObservation

    assert make(features="geometry").spec.max_episode_steps == 500
    env = make(features="geometry", max_steps=7)
    assert env.spec.max_episode_steps == 7
    # TimeAwareObservation refused the env before (spec.max_episode_steps was None)
    tenv = TimeAwareObservation(env, flatten=False, normalize_time=True)
    obs, _ = tenv.reset(seed=0)
    assert "time" in obs
    for t in range(1, 8):
        obs, _, term, trunc, info = tenv.step(TURN_LEFT)
        assert trunc == (t == 7) and not term and info["steps"] == t
    assert obs["time"][0] == pytest.approx(1.0)  # normalised by the budget that applied
    # max_steps beyond the default is not cut at 500 by a second TimeLimit
    long = make(features="geometry", max_steps=600)
    long.reset(seed=0)
    assert long.spec.max_episode_steps == 600
    u = long.unwrapped
    u._steps = 499
    assert not long.step(TURN_LEFT)[3]


def _copy_modelnet_subset(src, dst, per_class=2):
    import shutil

    for cls in ("bed", "chair"):
        files = sorted((src / cls / "train").glob("*.off"))[:per_class]
        (dst / cls / "train").mkdir(parents=True)
        for f in files:
            shutil.copy(f, dst / cls / "train" / f.name)
    return dst


def test_bad_mesh_under_modelnet_root_fails_at_construction_or_is_skipped(make, modelnet_root, tmp_path, caplog):
    root = _copy_modelnet_subset(modelnet_root, tmp_path / "mn")
    bad = root / "chair" / "train" / "chair_9999.off"
    bad.write_text("OFF\n8 12 0\n0 0 0\n1 1 1\n")  # truncated
    kw = dict(modelnet_root=str(root), classes=("bed", "chair"), features="geometry")
    with pytest.raises(ValueError, match=r"chair_9999\.off.*header promises 8 vertices.*skip_bad_meshes"):
        vfe_env.VFEObjectSearchEnv(**kw)
    env = make(**kw, skip_bad_meshes=True)
    assert "chair_9999" in caplog.text and "skipping bad mesh" in caplog.text
    assert [it.name for it in env.unwrapped._items["chair"]] == sorted(
        f.stem for f in (root / "chair" / "train").glob("chair_0*.off"))
    env.reset(seed=0)
    # a file whose header passes but whose numbers do not: found by mesh_check="full" at construction
    bad.write_text("OFF\n3 1 0\n0 0 0\nnan 1 1\n1 0 0\n3 0 1 2\n")
    with pytest.raises(ValueError, match=r"chair_9999\.off.*finite"):
        vfe_env.VFEObjectSearchEnv(**kw, mesh_check="full")
    # ... and, with the cheap header check, at the reset that draws it: skipped when asked
    env = vfe_env.VFEObjectSearchEnv(**kw, skip_bad_meshes=True, n_objects=3)
    assert "chair_9999" in [it.name for it in env._items["chair"]]  # passed the header check
    caplog.clear()
    for seed in range(6):
        env.reset(seed=seed)
        assert all(o.name != "chair_9999" for o in env.room.objects)
    assert "chair_9999" not in [it.name for it in env._items["chair"]]  # drawn, failed to load, left out
    assert "skipping bad mesh" in caplog.text and "chair_9999" in caplog.text
    env.close()
    strict = vfe_env.VFEObjectSearchEnv(**kw, n_objects=3)
    with pytest.raises(ValueError, match=r"chair_9999\.off.*skip_bad_meshes"):
        for seed in range(6):
            strict.reset(seed=seed)
    strict.close()


def test_modelnet_scene_with_the_bundled_encoder(modelnet_root, tmp_path):
    """``modelnet_root=`` with the bundled ``modelnet10`` encoder: training episodes draw train-split
    meshes, evaluation episodes test-split ones, every object at its class's catalogue size, and the
    encoder's features and class beliefs reach the observation (the MANIFEST's mini rows: 2 train +
    1 test model per class)."""
    import csv
    import shutil
    from pathlib import Path

    from vfe.catalogue import MODELNET10_CLASSES, metric_size

    root = tmp_path / "mn"
    with open(modelnet_root / "MANIFEST.tsv") as fh:
        rows = [r for r in csv.DictReader(fh, delimiter="\t") if r["mini"] == "1"]
    for r in rows:
        (root / r["path"]).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(modelnet_root / r["path"], root / r["path"])
    files = {s: {Path(r["path"]).stem for r in rows if r["split"] == s} for s in ("train", "test")}
    for split, folder in (("train", "train"), ("eval", "test")):
        env = gym.make(vfe_env.ENV_ID, modelnet_root=str(root), checkpoint="modelnet10", split=split,
                       room_size=(4.0, 4.0), n_objects=3, max_steps=10)
        obs, info = env.reset(seed=1)
        objs = env.unwrapped.room.objects
        assert objs and tuple(env.unwrapped.classes) == tuple(MODELNET10_CLASSES)
        for o in objs:
            assert o.name in files[folder], (split, o.name)
            extent = max(2 * float(np.max(o.half_extents)), o.height)
            assert extent == pytest.approx(metric_size(o.class_name), rel=0.03), o.name
        seen = 0
        for _ in range(6):
            obs, _, _, _, info = env.step(TURN_LEFT)
            seen += info["n_detections"]
            assert np.isfinite(obs["landmark_feature"]).all() and np.isfinite(obs["landmark_logbelief"]).all()
        assert seen > 0 and obs["landmark_mask"].sum() >= 1
        env.close()
