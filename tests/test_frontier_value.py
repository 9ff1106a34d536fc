"""The learned frontier value (agents/frontier_value.py) and its DAgger fit (scripts/fit_frontier_value.py)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from agents.frontier import FrontierAgent
from agents.frontier_value import FEATURE_NAMES, FrontierValue, fit_frontier_value, frontier_features
from vfe.config import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def _world(fa, x=(-1.0, 2.0), y=(-1.0, 1.0)):
    """A map whose free space is the box x × y (m), the rest unknown; the scan is done."""
    mem = fa._new_memory()
    grid = np.meshgrid(np.arange(x[0], x[1], 0.05), np.arange(y[0], y[1], 0.05), indexing="ij")
    ij = fa._to_cell(np.stack(grid, -1).reshape(-1, 2))
    mem["free"][ij[:, 0], ij[:, 1]] = True
    mem["scanned"] = fa.scan_turns
    return mem


def _script():
    spec = importlib.util.spec_from_file_location("fit_frontier_value", ROOT / "scripts" / "fit_frontier_value.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_frontier_features_read_the_map_and_the_landmarks():
    """One row per candidate with every named feature: the unknown share is 0 inside the known box and
    1 in unknown space, path − nearest starts at 0, and a landmark's target belief shows only near it."""
    fa = FrontierAgent(cell=0.1, extent=5.0)
    mem = _world(fa, y=(-1.5, 1.5))
    cells = fa._to_cell(np.array([[0.0, 0.0], [1.95, 0.0], [3.5, 0.0]]))
    path = np.array([0.5, 2.0, 3.5])
    pose = np.array([0.0, 0.0, 0.0])
    obs = {"landmark_mask": np.array([1.0, 0.0]), "landmark_target": np.array([0.4, 0.9]),
           "landmark_position": np.array([[2.0, 0.3], [0.0, 0.0]])}
    x = frontier_features(fa, mem, cells, path, pose, obs)
    assert x.shape == (3, len(FEATURE_NAMES)) and np.isfinite(x).all()
    f = dict(zip(FEATURE_NAMES, x.T))
    assert f["path_minus_nearest_m"].tolist() == pytest.approx([0.0, 1.5, 3.0])
    assert f["unknown_1m"][0] == pytest.approx(0.0, abs=1e-6) and f["unknown_1m"][2] == pytest.approx(1.0, abs=1e-6)
    assert 0.0 < f["unknown_1m"][1] < 1.0
    assert f["bearing_cos"][2] == pytest.approx(1.0, abs=1e-3)  # cell centres sit off the axis
    # the masked slot (belief 0.9) is ignored; the valid one (0.4) is near the middle candidate only
    assert f["landmark_belief_1.5m"].tolist() == pytest.approx([0.0, 0.4, 0.0])
    assert f["landmark_best_belief"].tolist() == pytest.approx([0.4] * 3)
    assert f["landmark_dist_m"][1] < 0.5 < f["landmark_dist_m"][0]
    zero = frontier_features(fa, mem, cells, path, pose, {**obs, "landmark_target": np.zeros(2)})
    assert zero[:, FEATURE_NAMES.index("landmark_dist_m")].tolist() == [10.0] * 3  # no candidate landmark
    none = frontier_features(fa, mem, cells, path, pose, None)
    assert none[:, FEATURE_NAMES.index("landmark_dist_m")].tolist() == [10.0] * 3
    with pytest.raises(ValueError, match="3 cells but 2 path"):
        frontier_features(fa, mem, cells, path[:2], pose, obs)


def test_fit_learns_a_function_of_the_features_and_round_trips(tmp_path):
    """The MLP regression recovers a target that depends on two features (far better than the constant),
    is deterministic for a seed, and saves / loads to the same predictions; bad files are refused by name."""
    rng = np.random.default_rng(0)
    x = rng.normal(size=(3000, len(FEATURE_NAMES)))
    y = 5.0 + 2.0 * x[:, 0] - 3.0 * np.maximum(x[:, 7], 0.0)
    v = fit_frontier_value(x, y, hidden=(32, 32), epochs=40, seed=3)
    mae = np.abs(v.predict(x) - y).mean()
    assert mae < 0.25 * np.abs(y - y.mean()).mean()
    again = fit_frontier_value(x, y, hidden=(32, 32), epochs=40, seed=3)
    assert np.array_equal(v.predict(x[:50]), again.predict(x[:50]))
    path = v.save(tmp_path / "value.json")
    back = FrontierValue.load(path)
    assert np.allclose(back.predict(x[:50]), v.predict(x[:50]))
    assert np.allclose(back.cost(x[:5], np.zeros((5, 2))), v.predict(x[:5]))
    with pytest.raises(ValueError, match=r"takes \(n, 16\) features"):
        v.predict(x[:, :3])
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ConfigError, match="bad.json is not a frontier value"):
        FrontierValue.load(bad)
    d = json.loads(path.read_text())
    d["feature_names"] = d["feature_names"][:-1]
    old = tmp_path / "old.json"
    old.write_text(json.dumps(d))
    with pytest.raises(ConfigError, match="fit it again"):
        FrontierValue.load(old)
    with pytest.raises(ConfigError, match="cannot read the frontier value"):
        FrontierValue.load(tmp_path / "missing.json")
    with pytest.raises(ValueError, match="non-finite"):
        fit_frontier_value(x[:10], np.r_[np.inf, y[1:10]])
    with pytest.raises(ValueError, match="not positive"):
        FrontierValue(v.layers, v.mean, np.zeros_like(v.std))


def test_agent_goes_where_the_value_says_and_loads_it_from_a_path(tmp_path):
    """FrontierAgent(frontier_value=V): a new frontier is argmin path + V.cost(features, xy); the value's
    features are the agent's own (one row per candidate); a path loads the JSON."""
    class North:
        def __init__(self):
            self.calls = []

        def cost(self, features, xy):
            self.calls.append(features.shape)
            return 100.0 * np.abs(xy[:, 1] - 1.0)

    pose = np.array([0.0, 0.0, 0.0])
    rule = FrontierAgent(cell=0.1, extent=5.0)
    mem = _world(rule)
    rule._choose({"landmark_mask": np.zeros(4)}, pose, mem, blocked=False)
    north = North()
    fa = FrontierAgent(cell=0.1, extent=5.0, frontier_value=north)
    mem2 = _world(fa)
    fa._choose({"landmark_mask": np.zeros(4)}, pose, mem2, blocked=False)
    assert north.calls and north.calls[0][1] == len(FEATURE_NAMES)
    assert fa._to_xy(mem2["goal"])[1] > 0.5
    assert np.hypot(*fa._to_xy(mem["goal"])) <= np.hypot(*fa._to_xy(mem2["goal"])) + 1e-9
    # a fitted value from a file: the agent plays with it
    rng = np.random.default_rng(1)
    v = fit_frontier_value(rng.normal(size=(200, len(FEATURE_NAMES))), rng.normal(size=200), hidden=(8,), epochs=2)
    fa2 = FrontierAgent(cell=0.1, extent=5.0, frontier_value=str(v.save(tmp_path / "v.json")))
    assert isinstance(fa2.frontier_value, FrontierValue)
    mem3 = _world(fa2)
    fa2._choose({"landmark_mask": np.zeros(4)}, pose, mem3, blocked=False)
    assert mem3["goal"] is not None


def test_choice_regret_scores_a_rule_against_the_best_candidate():
    """scripts/fit_frontier_value.py's regret: the true cost (path + remaining) of the pick minus the best."""
    mod = _script()
    x = np.zeros((3, len(FEATURE_NAMES)))
    x[:, 0] = [1.0, 2.0, 3.0]
    events = [{"x": x, "y": np.array([5.0, 1.0, 0.5])}]  # true costs 6, 3, 3.5
    assert mod.choice_regret(events, lambda a: a[:, 0]) == pytest.approx(3.0)       # nearest picks 6
    assert mod.choice_regret(events, lambda a: -a[:, 0]) == pytest.approx(0.5)      # farthest picks 3.5
    assert mod.choice_regret(events, lambda a: np.array([9.0, 0.0, 9.0])) == 0.0
    assert np.isnan(mod.choice_regret([], lambda a: a[:, 0]))


def test_fit_script_runs_dagger_rounds_on_train_episodes(tmp_path, monkeypatch):
    """Two DAgger rounds of short small-room episodes: the second rolls in with the first's value; the value
    file and the report are written, every recorded label is finite; the events file resumes a collection
    (rounds in it are not played again) and refuses other collection settings."""
    import agents.rollout

    mod = _script()
    played = []
    real = agents.rollout.frontier_rollouts

    def counting(worker, env_kw, seeds, workers=1, agent_kw=None):
        played.append(list(seeds))
        return real(worker, env_kw, seeds, workers, agent_kw)

    monkeypatch.setattr(agents.rollout, "frontier_rollouts", counting)
    out, report, events = tmp_path / "v.json", tmp_path / "r.json", tmp_path / "events.npz"
    common = ["--task", "small_room", "--env", "include_depth=true", "max_steps=60", "--episodes", "2",
              "--workers", "1", "--seed", "5", "--epochs", "2", "--hidden", "8", "--holdout", "0.5",
              "--events", str(events), "--out", str(out), "--report", str(report)]
    assert mod.main(common + ["--rounds", "1"]) == 0
    assert played == [[5, 6]] and events.exists()
    assert mod.main(common + ["--rounds", "2"]) == 0
    assert played == [[5, 6], [7, 8]]  # round 0 came from the events file
    v = FrontierValue.load(out)
    assert v.meta["rounds"] == 2 and "fit_frontier_value.py" in v.meta["command"]
    assert v.meta["target"] == "within-choice" and v.offset == 0.0
    r = json.loads(report.read_text())
    assert [row["roll_in"] for row in r["rounds"]] == ["nearest frontier", "value of round 0"]
    assert r["rounds"][0]["seeds"] == [5, 6] and r["rounds"][1]["seeds"] == [7, 8]
    assert r["rounds"][1]["roll_in_fit"]["hidden"] == [8]
    assert all(row["rows_fitted"] > 0 for row in r["rounds"])
    assert not (tmp_path / "v.round.json").exists()
    keys = ("task", "env_overrides", "first_seed", "episodes_per_round", "max_candidates", "relaxed_inflation",
            "feature_names", "workers")
    collection = {k: r[k] for k in keys}
    stored = mod.load_events(events, collection)
    assert len(stored) == 2 and all(np.isfinite(e["y"]).all() for rd in stored for e in rd["events"])
    assert [len(rd["events"]) for rd in stored] == [row["choice_events"] for row in r["rounds"]]
    copy = tmp_path / "copy.npz"  # the round trip is exact
    mod.save_events(copy, collection, stored)
    again = mod.load_events(copy, collection)
    for a, b in zip(stored, again):
        assert a["episodes"] == b["episodes"] and a["roll_in_fit"] == b["roll_in_fit"]
        assert all(ea["seed"] == eb["seed"] and np.array_equal(ea["x"], eb["x"]) and np.array_equal(ea["y"], eb["y"])
                   for ea, eb in zip(a["events"], b["events"]))
    # more rounds on top of roll-ins fitted with other settings are refused; refitting the stored ones is not
    with pytest.raises(SystemExit, match="rolled in with a value fitted with"):
        mod.main(common + ["--rounds", "3", "--epochs", "3"])
    assert mod.main([*common, "--rounds", "2", "--epochs", "3"]) == 0
    damaged = tmp_path / "damaged.npz"
    with np.load(events) as z:
        arrays = dict(z)
    np.savez(damaged, **{**arrays, "y": arrays["y"][:-1]})
    with pytest.raises(SystemExit, match="damaged.npz is not an events file"):
        mod.load_events(damaged, collection)
    with pytest.raises(SystemExit, match="collected with other settings"):
        mod.main([*common[:-6], "--max-candidates", "8", "--events", str(events), "--out", str(out), "--rounds", "1"])


def test_frontier_headroom_plays_a_value_arm(tmp_path):
    """scripts/frontier_headroom.py --frontier-value PATH: one more arm, paired with the nearest frontier."""
    spec = importlib.util.spec_from_file_location("frontier_headroom", ROOT / "scripts" / "frontier_headroom.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    rng = np.random.default_rng(2)
    value = fit_frontier_value(rng.normal(size=(100, len(FEATURE_NAMES))), rng.normal(size=100), hidden=(4,), epochs=1)
    path = value.save(tmp_path / "tiny.json")
    out = tmp_path / "report.json"
    assert mod.main(["--task", "small_room", "--env", "include_depth=true", "max_steps=40", "--episodes", "1",
                     "--seed", "3", "--frontier-value", str(path), "--switch-weight", "0.5", "--out", str(out)]) == 0
    r = json.loads(out.read_text())
    assert set(r["arms"]) == {"nearest", "oracle_choice", "value_tiny", "value_tiny_switch_0.5"}
    assert set(r["minus_nearest"]["value_tiny"]) == {"success", "spl"}
    row = r["per_episode"][0]["nearest"]
    assert row["choices"] >= 0 and row["mean_jump_m"] >= 0.0
    with pytest.raises(SystemExit):
        mod.main(["--task", "small_room", "--switch-weight", "0.5"])  # needs a --frontier-value arm


def test_pose_error_probe_reports_the_estimate_against_the_truth(tmp_path):
    """scripts/pose_error_probe.py: per train episode the pose error of every step (mean, max, each 100th
    step) and the blocked moves, and their means."""
    spec = importlib.util.spec_from_file_location("pose_error_probe", ROOT / "scripts" / "pose_error_probe.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "pose.json"
    assert mod.main(["--task", "small_room", "--env", "include_depth=true", "max_steps=30", "--episodes", "1",
                     "--seed", "4", "--out", str(out)]) == 0
    r = json.loads(out.read_text())
    (ep,) = r["episodes"]
    assert r["split"] == "train" and 0 < ep["steps"] <= 30 and 0 <= ep["blocked"] <= ep["steps"]
    assert 0.0 <= ep["mean_error_m"] <= ep["max_error_m"] < 5.0
    assert len(ep["error_every_100_m"]) == ep["steps"] // 100
    assert r["mean"]["max_error_m"] == ep["max_error_m"]
