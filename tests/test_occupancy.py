"""The map memory: vfe_env.occupancy and the env's optional ``map`` observation."""

import math

import gymnasium as gym
import numpy as np
import pytest

import vfe_env
from vfe_env.occupancy import MAP_CHANNELS, OccupancyMapper
from vfe_env.robot import MOVE_FORWARD, TURN_LEFT


@pytest.mark.parametrize("yaw", [0.0, math.pi / 2, 2.0, -2.7])
def test_egocentric_crop_is_heading_up_and_robot_centred(yaw):
    m = OccupancyMapper(cell=0.1, extent=6.0)
    mem = m.new_memory()
    pose = np.array([1.0, -0.5, yaw])
    fwd = np.array([math.cos(yaw), math.sin(yaw)])
    left = np.array([-math.sin(yaw), math.cos(yaw)])
    i, j = m.to_cell(pose[:2] + 1.0 * fwd)  # an obstacle 1 m ahead
    mem["occ"][i, j] = True
    i, j = m.to_cell(pose[:2] + 2.0 * left)  # a trail cell 2 m to the left
    mem["trail"][i, j] = True
    i, j = m.to_cell(pose[:2] - 1.5 * fwd + 0.5 * left)  # free space behind, a little left
    mem["free"][i, j] = True
    e = m.egocentric(mem, pose, size=48, cell=0.25)
    assert e.shape == (len(MAP_CHANNELS), 48, 48) and e.dtype == np.float32
    # the robot sits between rows / columns 23 and 24; 1 m = 4 output cells (a 0.1 m grid cell may
    # straddle two of them)
    rc = np.argwhere(e[0])
    assert len(rc) and np.all((rc[:, 0] >= 19) & (rc[:, 0] <= 20) & (rc[:, 1] >= 23) & (rc[:, 1] <= 24))
    rc = np.argwhere(e[2])
    assert len(rc) and np.all((rc[:, 0] >= 23) & (rc[:, 0] <= 24) & (rc[:, 1] >= 15) & (rc[:, 1] <= 16))
    rc = np.argwhere(e[1])
    assert len(rc) and np.all((rc[:, 0] >= 29) & (rc[:, 0] <= 30) & (rc[:, 1] >= 21) & (rc[:, 1] <= 22))


def test_egocentric_pools_a_thin_wall_and_leaves_outside_unknown():
    m = OccupancyMapper(cell=0.1, extent=3.0)
    mem = m.new_memory()
    mem["occ"][m.to_cell([1.03, 0.0])[0], :] = True  # a one-cell (0.1 m) wall across x = 1.03 m (index i is x)
    e = m.egocentric(mem, np.array([0.0, 0.0, 0.0]), size=40, cell=0.3)
    # the wall is 1.03 m ahead: in every column of the crop that lies inside the 6 m grid
    rows = np.nonzero(e[0].any(1))[0]
    assert len(rows) == 1 and e[0, rows[0]].sum() >= 19
    # beyond the grid's ±3 m nothing is known: the crop's outer ring is empty
    assert not e[:, :, 0].any() and not e[:, 0, :].any()


def test_points_outside_the_grid_are_dropped_not_piled_on_its_border():
    m = OccupancyMapper(cell=0.1, extent=2.0)
    mem = m.new_memory()
    m.mark_robot(np.array([9.0, 0.0, 0.0]), mem)  # far outside the ±2 m grid
    m.mark_blocked(np.array([9.0, 0.0, 0.0]), mem)
    assert not any(mem[k].any() for k in ("occ", "free", "trail"))
    m.mark_robot(np.array([0.0, 0.0, 0.0]), mem)
    assert mem["trail"].sum() > 0 and not mem["trail"][[0, -1]].any() and not mem["trail"][:, [0, -1]].any()


def test_mapper_rejects_bad_arguments():
    with pytest.raises(ValueError, match="cell"):
        OccupancyMapper(cell=0.0)
    with pytest.raises(ValueError, match="extent"):
        OccupancyMapper(cell=0.5, extent=0.1)
    with pytest.raises(ValueError, match="floor_height"):
        OccupancyMapper(floor_height=1.0, obstacle_height=0.5)
    with pytest.raises(ValueError, match="map_size"):
        vfe_env.EnvConfig(include_map=True, map_size=2)
    with pytest.raises(ValueError, match="include_map"):
        vfe_env.EnvConfig(include_map="yes")


def test_env_map_observation(recwarn):
    kw = vfe_env.load_task("small_room")
    env = gym.make(vfe_env.ENV_ID, **kw, include_map=True, features="geometry")
    plain = gym.make(vfe_env.ENV_ID, **kw, features="geometry")
    try:
        obs, _ = env.reset(seed=1)
        assert "map" not in plain.reset(seed=1)[0]
        assert env.observation_space.contains(obs)
        assert obs["map"].shape == (3, kw.get("map_size", 48), kw.get("map_size", 48))
        # the first look already maps free floor and obstacles; the robot stands on its trail
        assert obs["map"][1].sum() > 20 and obs["map"][2, 23:25, 23:25].all()
        seen = obs["map"][:2].sum()
        for _ in range(6):
            obs, *_ = env.step(TURN_LEFT)
        assert obs["map"][:2].sum() > seen  # half a turn later it knows more
        # walk into whatever is ahead: once blocked, the cells just ahead of the robot are obstacles
        for _ in range(20):
            obs, _, _, _, info = env.step(MOVE_FORWARD)
            if info["collided"]:
                break
        assert info["collided"]
        assert obs["map"][0, 20:23, 22:26].any()
        assert obs["map"][2].sum() >= 4  # the trail grew behind it
    finally:
        env.close()
        plain.close()


def test_env_map_is_deterministic():
    kw = dict(vfe_env.load_task("multiroom"), include_map=True, features="geometry")
    maps = []
    for _ in range(2):
        env = gym.make(vfe_env.ENV_ID, **kw)
        try:
            obs, _ = env.reset(seed=7)
            for a in [TURN_LEFT] * 3 + [MOVE_FORWARD] * 4:
                obs, *_ = env.step(a)
            maps.append(obs["map"])
        finally:
            env.close()
    assert np.array_equal(*maps)
