"""The decision-level agent (agents/options.py) and the planner fixes it needed (blocked moves)."""

import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import yaml

import vfe_env
from agents.frontier import FrontierAgent
from agents.frontier_value import PositionCost
from agents.options import (
    OPT_EXPLORE,
    OPT_STOP,
    FrontierOptionTeacher,
    OptionEnv,
    OptionExecutor,
    OptionPolicyAgent,
    n_options,
    option_name,
)
from vfe.config import ConfigError
from vfe_env.occupancy import OccupancyMapper
from vfe_env.robot import MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT, RobotConfig

REPO = Path(__file__).resolve().parents[1]
SMALL = dict(room_size=(3.0, 3.0), n_objects=2, max_steps=40, robot={"image_width": 64, "image_height": 48},
             include_depth=True)


def _env(tiny_checkpoint, **kw):
    return gym.make(vfe_env.ENV_ID, checkpoint=str(tiny_checkpoint), **{**SMALL, **kw})


def test_option_ids_and_names():
    assert n_options(8) == 18
    assert [option_name(i, 2) for i in range(n_options(2))] == ["stop", "explore", "approach[0]", "approach[1]",
                                                                 "view[0]", "view[1]"]


def test_option_env_runs_each_option_for_at_most_its_budget(tiny_checkpoint):
    env = OptionEnv(_env(tiny_checkpoint), max_option_steps=5)
    try:
        assert env.action_space == gym.spaces.Discrete(n_options(env.unwrapped.cfg.n_slots))
        obs, _ = env.reset(seed=3)
        steps, total = 0, 0
        for _ in range(20):
            obs, r, term, trunc, info = env.step(OPT_EXPLORE)
            assert 1 <= info["option_steps"] <= 5 and info["option"] == OPT_EXPLORE
            steps += info["option_steps"]
            assert info["env_steps"] == steps
            total += 1
            if term or trunc:
                break
        assert trunc and steps == 40  # exploring never stops: the step budget ends the episode
        # an option on an empty slot explores; STOP ends the episode in one step
        obs, _ = env.reset(seed=3)
        k = env.unwrapped.cfg.n_slots
        assert obs["landmark_mask"][k - 1] == 0.0
        _, _, _, _, info = env.step(2 + k - 1)
        assert info["option"] == OPT_EXPLORE
        _, _, term, _, info = env.step(OPT_STOP)
        assert term and info["option_steps"] == 1 and info["option"] == OPT_STOP
    finally:
        env.close()


def test_option_env_needs_depth_and_checks_options(tiny_checkpoint):
    env = _env(tiny_checkpoint, include_depth=False)
    with pytest.raises(ConfigError, match="include_depth"):
        OptionEnv(env)
    env.close()
    with pytest.raises(ConfigError, match="max_option_steps"):
        OptionExecutor(max_option_steps=0)
    with pytest.raises(ConfigError, match="view_distance"):
        OptionExecutor(view_distance=(3.0, 2.0))
    with pytest.raises(ValueError, match="option must be in"):
        ex = OptionExecutor(n_slots=2)
        ex.begin(99, {}, ex.new_memory())


def _teacher_obs(beliefs, positions, n_slots=4):
    o = {"target": np.eye(10, dtype=np.float32)[0], "landmark_mask": np.zeros(n_slots, np.float32),
         "landmark_target": np.zeros(n_slots, np.float32), "landmark_position": np.zeros((n_slots, 2), np.float32)}
    for k, (b, p) in enumerate(zip(beliefs, positions)):
        o["landmark_mask"][k], o["landmark_target"][k], o["landmark_position"][k] = 1.0, b, p
    return o


def test_frontier_option_teacher_rule():
    t = FrontierOptionTeacher(belief_threshold=0.5)
    assert t.predict(_teacher_obs([], []))[0] == OPT_EXPLORE
    assert t.predict(_teacher_obs([0.2, 0.4], [(1, 0), (2, 0)]))[0] == OPT_EXPLORE
    assert t.predict(_teacher_obs([0.2, 0.9, 0.7], [(1, 0), (3, 1), (2, 0)]))[0] == 2 + 1  # APPROACH slot 1
    batch = {k: np.stack([v, v]) for k, v in _teacher_obs([0.9], [(1, 0)]).items()}
    assert list(t.predict(batch)[0]) == [2, 2]


def test_option_agent_plays_like_the_option_env(tiny_checkpoint):
    """The step-by-step agent (agents/evaluate.py's view) and the decision-level env (PPO's view) run
    the same episode for the same decisions."""
    from agents.rollout import run_episode

    env = _env(tiny_checkpoint)
    cfg = env.unwrapped.cfg
    agent = OptionPolicyAgent(FrontierOptionTeacher(), OptionExecutor(n_slots=cfg.n_slots, robot=cfg.robot,
                                                                      max_option_steps=6))
    try:
        a = run_episode(agent, env, seed=5)
        b = run_episode(agent, env, seed=5)
        assert a == b  # deterministic
        oenv = OptionEnv(env, max_option_steps=6)
        obs, _ = oenv.reset(seed=5)
        teacher, ret = FrontierOptionTeacher(), 0.0
        while True:
            obs, r, term, trunc, info = oenv.step(int(teacher.predict(obs)[0]))
            ret += r
            if term or trunc:
                break
        assert info["env_steps"] == a["episode_length"] and math.isclose(ret, a["return"], abs_tol=1e-6)
        assert info["is_success"] == bool(a["success"])
    finally:
        env.close()


def test_view_option_goes_to_the_ring_and_faces_the_landmark(tiny_checkpoint):
    env = OptionEnv(_env(tiny_checkpoint, room_size=(5.0, 5.0), max_steps=200), max_option_steps=60,
                    view_distance=(1.0, 1.8))
    try:
        obs, _ = env.reset(seed=1)
        for _ in range(3):  # the initial look around finds the objects
            obs, *_ = env.step(OPT_EXPLORE)
        assert obs["landmark_mask"][0] == 1.0
        k = env.unwrapped.cfg.n_slots
        obs, _, term, trunc, info = env.step(2 + k)  # VIEW slot 0
        assert info["option"] == 2 + k and not term
        mem = env._mem
        target, pose = mem["opt_target"], mem["pose"]
        d = float(np.hypot(*(target - pose[:2])))
        bearing = (math.atan2(*(target - pose[:2])[::-1]) - pose[2] + math.pi) % (2 * math.pi) - math.pi
        assert info["option_steps"] < 60  # ended by itself: in the ring, facing the landmark
        assert 1.0 <= d <= 1.8 and abs(bearing) <= math.radians(15) + 1e-9
    finally:
        env.close()


def test_blocked_marks_ahead_survive_the_robot_footprint():
    """A blocked move marks the cells just ahead; clearing the robot's footprint must not erase them
    (its bounding square did, and the planner then pushed into the obstacle for the rest of the episode)."""
    robot = RobotConfig()
    m = OccupancyMapper(robot, cell=0.1, extent=5.0)
    mem = m.new_memory()
    for yaw in (0.0, -2.63, 0.8):
        mem = m.new_memory()
        pose = np.array([0.03, -0.04, yaw])
        m.mark_blocked(pose, mem)
        m.mark_robot(pose, mem)
        centres = np.argwhere(mem["occ"]) * m.cell + m.origin + 0.5 * m.cell
        # the first row of marks, at radius + 0.05 m, survives (the bounding square left only the second,
        # its nearest cell centre 0.28-0.32 m away)
        assert np.hypot(*(centres - pose[:2]).T).min() < robot.radius + 0.05, yaw
        i, j = m.to_cell(pose[:2])
        assert mem["free"][i, j] and mem["trail"][i, j] and not mem["occ"][i, j]


def test_frontier_does_not_push_into_what_blocks_it():
    """Blocked with the nearest reachable cell to the target less than a step away: the approach
    gives up (None, so the agent explores) instead of repeating the blocked move."""
    fa = FrontierAgent(cell=0.1, extent=5.0)
    mem = fa._new_memory()
    mem["free"][:] = True
    # a wall one cell thick at x = 0.4 between the robot and the target
    wall = fa._to_cell(np.array([[0.4, y] for y in np.arange(-5.0, 5.0, 0.05)]))
    mem["occ"][wall[:, 0], wall[:, 1]] = True
    mem["free"][wall[:, 0], wall[:, 1]] = False
    pose = np.array([0.05, 0.05, 0.0])
    start = fa._to_cell(pose[:2])
    plan = fa._plan(mem, start)
    target = np.array([2.5, 0.0])
    assert fa._approach(target, pose, mem, plan, start, blocked=True) is None
    # not blocked, far from the wall: it steers (forward, along the x axis)
    pose = np.array([-2.0, 0.05, 0.0])
    start = fa._to_cell(pose[:2])
    a = fa._approach(target, pose, mem, fa._plan(mem, start), start, blocked=False)
    assert a == MOVE_FORWARD and a != STOP


def test_option_policy_trains_saves_and_loads_for_evaluation(tiny_checkpoint, tmp_path):
    """A PPO policy on the option env, saved with its run config, loads through agents/evaluate.py's
    loader as an OptionPolicyAgent that plays env steps; its config is checked."""
    from stable_baselines3 import PPO

    from agents.extractors import LandmarkSetExtractor
    from agents.rollout import check_observation_space, load_policy, run_episode
    from agents.train_ppo import load_config, make_teacher

    env = OptionEnv(_env(tiny_checkpoint), max_option_steps=4)
    model = PPO("MultiInputPolicy", env, seed=0, n_steps=8, batch_size=8, n_epochs=1,
                policy_kwargs={"features_extractor_class": LandmarkSetExtractor})
    model.learn(8)
    model.save(tmp_path / "model.zip")
    env_cfg = {**SMALL, "checkpoint": str(tiny_checkpoint)}
    (tmp_path / "config.yaml").write_text(yaml.safe_dump({"env": env_cfg, "options": {"max_option_steps": 4}}))
    agent = load_policy(tmp_path / "model.zip")
    assert isinstance(agent, OptionPolicyAgent) and agent.executor.max_option_steps == 4
    plain = _env(tiny_checkpoint)
    try:
        check_observation_space("p", agent, plain)
        ep = run_episode(agent, plain, seed=2)
        assert 1 <= ep["episode_length"] <= 40
        # sampled options are seeded per episode, as for any policy
        assert run_episode(agent, plain, seed=3, deterministic=False) == \
            run_episode(agent, plain, seed=3, deterministic=False)
    finally:
        plain.close()
        env.close()
    cfg = load_config(None, [])
    cfg["options"] = {}
    with pytest.raises(ConfigError, match="frontier_options"):
        make_teacher({"teacher_agent": "heuristic"}, cfg, {})
    assert isinstance(make_teacher({"teacher_agent": "frontier_options"}, cfg, {}), FrontierOptionTeacher)
    shipped = load_config(REPO / "configs/ppo/multiroom_options.yaml")
    assert shipped["env"]["include_depth"] and shipped["bc"]["teacher_agent"] == "frontier_options"
    with pytest.raises(ConfigError, match="options keys"):
        load_config(REPO / "configs/ppo/multiroom_options.yaml", ["options.bogus=1"])


def test_view_teacher_views_each_unclassified_landmark_once():
    t = FrontierOptionTeacher(view_unclassified=True, view_range=4.0)
    o = _teacher_obs([0.1, 0.1, 0.1], [(1, 0), (2, 0), (6, 0)])
    o["pose"] = np.array([0.0, 0.0, 1.0, 0.0], np.float32)
    o["landmark_logbelief"] = np.full((4, 10), -math.log(10), np.float32)
    o["landmark_logbelief"][0, 0] = -0.1  # slot 0 has class evidence: not viewed
    k = 4
    assert t.predict(o, episode_start=np.array([True]))[0] == 2 + k + 1  # VIEW slot 1
    assert t.predict(o)[0] == OPT_EXPLORE  # slot 1 viewed; slot 2 is beyond view_range
    assert t.predict(o, episode_start=np.array([True]))[0] == 2 + k + 1  # a new episode forgets
    with pytest.raises(ValueError, match="one env at a time"):
        t.predict({kk: np.stack([v, v]) for kk, v in o.items()})


def test_slot_codes_follow_their_slots():
    """With slot_codes, the extractor appends a code per slot in slot order (0 for empty slots):
    permuting the slots permutes the codes and leaves the pooled part unchanged."""
    import torch

    from agents.extractors import LandmarkSetExtractor

    space = gym.make(vfe_env.ENV_ID, features="geometry").observation_space
    ext = LandmarkSetExtractor(space, features_dim=16, slot_codes=3)
    k = space["landmark_mask"].shape[0]
    assert ext.features_dim == 16 + 3 * k
    rng = np.random.default_rng(0)
    obs = {n: torch.as_tensor(rng.uniform(np.maximum(s.low, -2), np.minimum(s.high, 2), (2, *s.shape)),
                              dtype=torch.float32) for n, s in space.spaces.items()}
    obs["landmark_mask"] = torch.tensor([[1.0] * (k - 2) + [0.0] * 2] * 2)
    perm = torch.tensor(rng.permutation(k))
    pobs = {n: (v[:, perm] if n.startswith("landmark_") else v) for n, v in obs.items()}
    with torch.no_grad():
        a, b = ext(obs), ext(pobs)
    assert torch.allclose(a[:, :16], b[:, :16], atol=1e-5)
    codes_a, codes_b = a[:, 16:].reshape(2, k, 3), b[:, 16:].reshape(2, k, 3)
    assert torch.allclose(codes_a[:, perm], codes_b, atol=1e-5)
    assert torch.all(codes_a[:, k - 2:] == 0)


def test_option_baselines_follow_the_env_slots_and_configs_check_values(tiny_checkpoint):
    from agents.baselines import BASELINES
    from agents.rollout import run_episode
    from agents.train_ppo import load_config

    env = _env(tiny_checkpoint, n_slots=4, max_steps=15)
    try:
        ep = run_episode(BASELINES["frontier_view"](seed=0), env, seed=1)
        assert 1 <= ep["episode_length"] <= 15
    finally:
        env.close()
    with pytest.raises(ConfigError, match="max_option_steps"):
        load_config(REPO / "configs/ppo/multiroom_options.yaml", ["options.max_option_steps=0"])
    with pytest.raises(ConfigError, match="view_distance"):
        load_config(REPO / "configs/ppo/multiroom_options.yaml", ["options.view_distance=[1, 2, 3]"])
    with pytest.raises(ConfigError, match="options keys"):
        load_config(REPO / "configs/ppo/multiroom_options.yaml", ["options.cell=0.2"])


def test_relaxed_inflation_finds_the_frontier_through_a_narrow_passage():
    """A pocket whose only exit is 0.5 m wide: the planning grid (radius 0.2 + margin 0.05 m, 3 cells)
    closes it, so the plain agent finds no reachable frontier and wanders (MOVE_FORWARD); with
    ``relaxed_inflation=0`` (2 cells) the exit opens and the agent turns towards the frontier beyond
    it. The plain agent's choice is unchanged by the option's existence (None: off)."""
    def world(fa):
        mem = fa._new_memory()
        # known free: a 2 m square pocket around the origin and a corridor beyond its exit at x ≈ 1.0
        grid = np.meshgrid(np.arange(-1.0, 2.0, 0.05), np.arange(-1.0, 1.0, 0.05), indexing="ij")
        xy = np.stack(grid, -1).reshape(-1, 2)
        ij = fa._to_cell(xy)
        mem["free"][ij[:, 0], ij[:, 1]] = True
        # walls of the pocket, with an exit in the east wall at y ∈ [0.3, 0.8): 5 cells (0.5 m)
        ring = [(x, y) for x in np.arange(-1.0, 1.05, 0.05) for y in (-1.0, 0.95)]
        ring += [(x, y) for y in np.arange(-1.0, 1.0, 0.05) for x in (-1.0,)]
        ring += [(1.0, y) for y in np.arange(-1.0, 1.0, 0.05) if not 0.3 <= y < 0.8]
        w = fa._to_cell(np.array(ring))
        mem["occ"][w[:, 0], w[:, 1]] = True
        mem["free"][w[:, 0], w[:, 1]] = False
        mem["scanned"] = fa.scan_turns
        return mem

    pose = np.array([0.0, 0.0, math.pi])  # facing west, away from the exit
    plain, relaxed = FrontierAgent(cell=0.1, extent=5.0), FrontierAgent(cell=0.1, extent=5.0, relaxed_inflation=0.0)
    assert plain.inflate_cells == 3 and relaxed.relaxed_cells == 2 and plain.relaxed_cells is None
    for fa in (plain, relaxed):
        mem = world(fa)
        start = fa._to_cell(pose[:2])
        assert len(fa._frontiers(mem, fa._plan(mem, start))) == 0  # the inflated grid reaches no frontier
    mem = world(plain)
    assert plain._choose({"landmark_mask": np.zeros(4)}, pose, mem, blocked=False) == MOVE_FORWARD  # wanders
    assert mem["goal"] is None
    mem = world(relaxed)
    fronts = relaxed._frontiers(mem, relaxed._plan(mem, relaxed._to_cell(pose[:2]), relaxed.relaxed_cells))
    assert len(fronts) > 0
    a = relaxed._choose({"landmark_mask": np.zeros(4)}, pose, mem, blocked=False)
    assert a in (TURN_LEFT, TURN_RIGHT) and mem["goal"] is not None  # heads for the frontier past the exit
    assert relaxed._to_xy(mem["goal"])[0] > 0.9
    with pytest.raises(ValueError, match="relaxed_inflation"):
        FrontierAgent(relaxed_inflation=0.5)


def test_timeout_study_classes_by_hand():
    """scripts/timeout_study.py: a failed episode's class from its record (a wrong STOP first, then
    never mapped, belief never passed, passed but not reached, reached without STOP), and the summary's
    counts and per-class means."""
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "scripts" / "timeout_study.py"
    spec = importlib.util.spec_from_file_location("timeout_study", path)
    ts = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ts)

    def rec(success=False, stopped=False, mapped=None, passed=None, reached=False, blocked=0.0):
        return {"success": success, "stopped": stopped, "first_mapped": mapped, "first_passed": passed,
                "reached": reached, "start_geodesic": 3.0, "steps": 500, "turn_share": 0.5,
                "blocked_share": blocked, "revisit_share": 0.0, "cells": 10, "line_of_sight": True,
                "min_geodesic": 1.0}

    eps = [rec(success=True, mapped=3, passed=5, reached=True), rec(stopped=True, mapped=3, passed=4),
           rec(blocked=0.4), rec(mapped=10, blocked=0.2), rec(mapped=10, passed=20),
           rec(mapped=10, passed=20, reached=True)]
    assert [ts.classify(e) for e in eps] == [None, "wrong_stop", "never_mapped", "mapped_below_threshold",
                                             "mapped_not_reached", "reached_no_stop"]
    out = ts.summarise(eps)
    assert out["successes"] == 1 and sum(out["failures"].values()) == 5
    assert out["by_kind"]["never_mapped"]["blocked_share"] == pytest.approx(0.4)
    assert out["by_kind"]["never_mapped"]["line_of_sight_share"] == 1.0
    assert out["by_kind"]["mapped_below_threshold"]["first_mapped_step_mean"] == 10.0


def _free_box_memory(fa):
    """A memory of ``fa`` whose map is free in the box x ∈ [−1, 2), y ∈ [−1, 1) m and unknown around it,
    the initial look-around done: its frontiers are the box's edges."""
    mem = fa._new_memory()
    grid = np.meshgrid(np.arange(-1.0, 2.0, 0.05), np.arange(-1.0, 1.0, 0.05), indexing="ij")
    ij = fa._to_cell(np.stack(grid, -1).reshape(-1, 2))
    mem["free"][ij[:, 0], ij[:, 1]] = True
    mem["scanned"] = fa.scan_turns
    return mem


def test_frontier_cost_hook_changes_only_the_choice_of_frontier():
    """A PositionCost as FrontierAgent's frontier_value (the hook of scripts/frontier_headroom.py): None keeps
    the nearest frontier (the rule); a cost in metres over frontier positions moves the choice towards cheap ones."""
    pose = np.array([0.0, 0.0, 0.0])
    goals = {}
    for name, cost in (("rule", None), ("south", lambda xy: 100.0 * np.abs(xy[:, 1] + 1.0)),
                       ("north", lambda xy: 100.0 * np.abs(xy[:, 1] - 1.0))):
        fa = FrontierAgent(cell=0.1, extent=5.0)
        fa.frontier_value = None if cost is None else PositionCost(cost)
        mem = _free_box_memory(fa)
        fa._choose({"landmark_mask": np.zeros(4)}, pose, mem, blocked=False)
        assert mem["goal"] is not None
        goals[name] = fa._to_xy(mem["goal"])
    plan = FrontierAgent(cell=0.1, extent=5.0)
    mem = _free_box_memory(plan)
    fronts = plan._frontiers(mem, plan._plan(mem, plan._to_cell(pose[:2])))
    assert len(fronts) > 0
    assert goals["south"][1] < -0.5 and goals["north"][1] > 0.5  # the cost decides
    d = np.hypot(*(goals["rule"] - pose[:2]))
    assert d < np.hypot(*(goals["south"] - pose[:2])) + 1e-9  # the rule's is the nearest (by path ~ straight here)


def test_switch_weight_follows_the_previous_choice_through():
    """FrontierAgent(switch_weight=λ): λ × the distance from the frontier chosen before is added to a new
    frontier's cost, so a strong λ keeps the choice beside the last one; each choice is logged; bad λ refused."""
    pose = np.array([0.0, 0.0, 0.0])
    south = PositionCost(lambda xy: 1.0 * np.abs(xy[:, 1] + 1.0))  # prefers the south edge (y = -1)
    goals = {}
    for lam in (None, 0.0, 100.0):
        fa = FrontierAgent(cell=0.1, extent=5.0, frontier_value=south, switch_weight=lam)
        fa._memory = [_free_box_memory(fa)]
        mem = fa._memory[0]
        mem["choices"].append((0.5, 1.0))  # the frontier chosen before lay in the north
        fa._choose({"landmark_mask": np.zeros(4)}, pose, mem, blocked=False)
        assert len(fa.choices) == 2 and np.allclose(fa.choices[-1], fa._to_xy(mem["goal"]))
        goals[lam] = fa._to_xy(mem["goal"])
    assert goals[None][1] < -0.5 and np.allclose(goals[0.0], goals[None])  # λ = 0 is the value alone
    assert goals[100.0][1] > 0.5 and np.hypot(*(goals[100.0] - (0.5, 1.0))) < 0.3
    for bad in (-1.0, float("nan"), True, "1"):
        with pytest.raises(ConfigError, match="switch_weight"):
            FrontierAgent(switch_weight=bad)


def test_info_gain_weight_prefers_frontiers_beside_unknown_space():
    """FrontierAgent(info_gain_weight=W): the unknown share within info_gain_radius of a cell, read
    from the agent's own map (0 where all is known, 1 in unknown space), and W × it taken off a
    frontier's path length; bad values are refused."""
    fa = FrontierAgent(cell=0.1, extent=5.0, info_gain_weight=3.0)
    mem = fa._new_memory()
    grid = np.meshgrid(np.arange(-2.5, 0.5, 0.05), np.arange(-2.5, 2.5, 0.05), indexing="ij")
    ij = fa._to_cell(np.stack(grid, -1).reshape(-1, 2))
    mem["free"][ij[:, 0], ij[:, 1]] = True  # the west known, the east unknown
    share = fa._unknown_share(mem, fa._to_cell(np.array([[-1.5, 0.0], [0.4, 0.0], [1.8, 0.0]])))
    assert share[0] == pytest.approx(0.0, abs=1e-6) and share[2] == pytest.approx(1.0, abs=1e-6)
    assert 0.0 < share[1] < 1.0
    for bad in (0.0, -1.0, float("nan"), True, "1"):
        with pytest.raises(ValueError, match="info_gain_weight"):
            FrontierAgent(info_gain_weight=bad)
