"""The learned landmark verifier (agents/verifier.py) and the env/rollout helpers it is fitted with."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from agents.verifier import LandmarkVerifier, belief_log_proba, decision_scores, fit_verifier, slot_features

CLASSES = ["a", "b", "c"]


def _obs(lb, feat, conf, target, mask=None):
    k = len(lb)
    t = np.zeros(len(CLASSES), np.float32)
    t[target] = 1.0
    return {"landmark_logbelief": np.asarray(lb, np.float32), "landmark_feature": np.asarray(feat, np.float32),
            "landmark_confidence": np.asarray(conf, np.float32), "target": t,
            "landmark_mask": np.ones(k, np.float32) if mask is None else np.asarray(mask, np.float32),
            "landmark_target": np.exp(np.asarray(lb, np.float32)[:, target])}


def _synthetic(n, rng):
    """Features whose class is the argmax of the feature block, with a misleading log-belief for
    class 0 (it reads class 1): the situation the verifier is for."""
    y = rng.integers(-1, 3, n)
    feat = rng.normal(0, 0.3, (n, 3))
    feat[y >= 0, y[y >= 0]] += 2.0
    lb = np.full((n, 3), -5.0)
    lb[np.arange(n), np.where(y == 0, 1, np.maximum(y, 0))] = 0.0
    conf = rng.uniform(0, 1, n)
    return np.concatenate([lb, feat, conf[:, None]], axis=1), y


def test_fit_learns_the_class_from_the_feature_when_the_belief_misleads():
    rng = np.random.default_rng(0)
    x, y = _synthetic(3000, rng)
    v = fit_verifier(x, y, CLASSES, l2=1e-3)
    xt, yt = _synthetic(600, np.random.default_rng(1))
    lp = v.log_proba(xt)
    assert lp.shape == (600, 4) and np.allclose(np.exp(lp).sum(1), 1.0)
    acc = (lp.argmax(1) == np.where(yt < 0, 3, yt)).mean()
    assert acc > 0.9
    tgt = np.zeros(600, np.int64)  # target class 0: the belief says 1 for every true 0
    ours = decision_scores(lp, yt, tgt, 0.5)
    lab = yt >= 0
    em = decision_scores(belief_log_proba(xt[lab, :3]), yt[lab], tgt[lab], 0.5)
    assert em["recall"] == 0.0 and ours["recall"] > 0.9 and ours["precision"] > 0.9


def test_save_load_round_trip_and_bad_files(tmp_path):
    rng = np.random.default_rng(2)
    x, y = _synthetic(500, rng)
    v = fit_verifier(x, y, CLASSES, meta={"note": "t"})
    path = v.save(tmp_path / "v.json")
    w = LandmarkVerifier.load(path)
    assert w.classes == CLASSES and w.meta["note"] == "t"
    assert np.allclose(w.log_proba(x[:20]), v.log_proba(x[:20]))
    (tmp_path / "bad.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(ValueError, match="bad.json is not a landmark verifier"):
        LandmarkVerifier.load(tmp_path / "bad.json")
    with pytest.raises(ValueError, match="cannot read the landmark verifier"):
        LandmarkVerifier.load(tmp_path / "missing.json")
    d = v.to_dict()
    d["weights"] = d["weights"][:-1]
    (tmp_path / "short.json").write_text(json.dumps(d))
    with pytest.raises(ValueError, match="short.json"):
        LandmarkVerifier.load(tmp_path / "short.json")
    with pytest.raises(ValueError, match=r"takes \(n, 7\) features"):
        v.log_proba(np.zeros((2, 5)))
    with pytest.raises(ValueError, match="labels must be class ids"):
        fit_verifier(x, np.full(len(x), 3), CLASSES)


def test_target_probability_masks_empty_slots_and_reads_the_target():
    rng = np.random.default_rng(3)
    x, y = _synthetic(2000, rng)
    v = fit_verifier(x, y, CLASSES)
    lb = [[-5, 0, -5], [-5, 0, -5], [0, -5, -5]]
    feat = [[2.0, 0, 0], [0, 2.0, 0], [2.0, 0, 0]]
    obs = _obs(lb, feat, [0.5, 0.5, 0.5], target=0, mask=[1, 1, 0])
    p = v.target_probability(obs)
    assert p.shape == (3,) and p[2] == 0.0 and p[0] > 0.8 and p[1] < 0.2
    assert slot_features(obs).shape == (3, 7)
    with pytest.raises(ValueError, match="unbatched"):
        slot_features({k: np.asarray(v)[None] for k, v in obs.items()})


def test_frontier_agent_takes_the_verifier_goal_over_the_belief():
    """The goal landmark is the verifier's most likely target, not the EM belief's."""
    from agents.frontier import FrontierAgent

    rng = np.random.default_rng(4)
    x, y = _synthetic(2000, rng)
    v = fit_verifier(x, y, CLASSES)
    lb = [[-5, 0, -5], [0, -5, -5]]  # slot 0: the belief reads b, the feature says a; slot 1: belief a, feature c
    feat = [[2.0, 0, 0], [0, 0, 2.0]]
    obs = _obs(lb, feat, [0.9, 0.9], target=0)
    obs["landmark_position"] = np.array([[1.0, 0.0], [0.0, 2.0]], np.float32)
    pose = np.zeros(3)
    plain = FrontierAgent()._target_landmark(obs, pose)
    assert np.allclose(plain, [0.0, 2.0])  # the EM belief's goal: slot 1
    verified = FrontierAgent(goal_scorer=v)._target_landmark(obs, pose)
    assert np.allclose(verified, [1.0, 0.0])
    assert FrontierAgent(goal_scorer=v, belief_threshold=0.999999)._target_landmark(obs, pose) is None
    # veto: the belief's choice (slot 1) stands unless the verifier's P(target) is below the veto
    agent = FrontierAgent(goal_scorer=v, veto_threshold=0.5)
    assert agent._target_landmark(obs, pose) is None  # slot 1 vetoed (its feature says c); slot 0's belief < 0.5
    assert agent.vetoes == 1  # counted: the veto changed the goal
    agent.reset()
    assert agent.vetoes == 0
    kept = FrontierAgent(goal_scorer=v, veto_threshold=0.0)
    assert np.allclose(kept._target_landmark(obs, pose), [0.0, 2.0]) and kept.vetoes == 0
    with pytest.raises(ValueError, match="veto_threshold needs a goal_scorer"):
        FrontierAgent(veto_threshold=0.1)
    with pytest.raises(ValueError, match="veto_threshold needs a goal_scorer and a probability.*'abc'"):
        FrontierAgent(goal_scorer=v, veto_threshold="abc")
    with pytest.raises(ValueError, match="fitted for 3 classes"):
        v.target_probability({**obs, "target": np.eye(4, dtype=np.float32)[0]})


def _slots_and_classes(env, play):
    from agents.rollout import labelled_landmarks, landmark_classes
    from vfe.slam.geometry import world_to_robot

    u, rows = env.unwrapped, []

    def on_step():
        lms = u.mapper.landmarks
        obs = u._observation()
        slots = u.slot_landmarks()
        if len(slots):
            rel = world_to_robot(u.mapper.pose, np.array([lms[j].position for j in slots]))
            same_slots = bool(np.allclose(obs["landmark_position"][: len(slots)], np.clip(rel, -20, 20), atol=1e-5))
        else:
            same_slots = not obs["landmark_mask"].any()
        cls = landmark_classes(env, 1.0)
        labelled = [(lm.id, c) for lm, c in labelled_landmarks(env, 1.0)]
        rows.append((same_slots, labelled == [(lm.id, int(c)) for lm, c in zip(lms, cls) if c >= 0],
                     len(slots) == min(len(lms), u.cfg.n_slots)))

    play(on_step)
    return rows


def test_slot_landmarks_are_the_observation_order_and_landmark_classes_agree(tiny_checkpoint):
    from agents.rollout import frontier_rollouts

    kw = {"checkpoint": str(tiny_checkpoint), "max_steps": 20, "include_depth": True}
    rows = frontier_rollouts(_slots_and_classes, kw, [0], workers=1)[0]
    assert len(rows) == 20 and all(all(r) for r in rows)


def test_fit_verifier_script_end_to_end(tiny_checkpoint, tmp_path, capsys):
    """A few short train-split episodes: snapshots, fit, the tuning rows and the chosen threshold."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "fit_verifier.py"
    spec = importlib.util.spec_from_file_location("fit_verifier", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    main = mod.main

    out, rep = tmp_path / "v.json", tmp_path / "r.json"
    rc = main(["--task", "default", "--episodes", "3", "--seed", "83000", "--env", "max_steps=25", "include_depth=true",
               f"checkpoint={tiny_checkpoint}", "--l2", "0.01", "--tune-episodes", "1",
               "--thresholds", "0.5", "--vetoes", "0.1", "--out", str(out), "--report", str(rep)])
    assert rc == 0
    v = LandmarkVerifier.load(out)
    r = json.loads(rep.read_text())
    tune = r["tune"]
    assert r["snapshots"] > 0 and set(tune["rows"]) == {"frontier_relaxed", "verifier@0.5", "veto@0.1"}
    assert tune["chosen"] == max(("verifier@0.5", "veto@0.1"), key=lambda n: tune["rows"][n]["spl"])
    assert tune["beats_baseline"] == (tune["rows"][tune["chosen"]]["spl"] > tune["rows"]["frontier_relaxed"]["spl"])
    # the keywords to evaluate with: only a variant above the baseline earns them
    assert v.meta["agent_options"] == (tune["chosen_options"] if tune["beats_baseline"] else None)
    assert tune["rows"]["frontier_relaxed"]["veto_steps"] == 0 and len(v.meta["tunes"]) == 1
    assert math.isfinite(v.meta["train_nll"]) and "command" in v.meta
    retuned = tmp_path / "v2.json"
    assert main(["--task", "default", "--env", "max_steps=25", "include_depth=true", f"checkpoint={tiny_checkpoint}",
                 "--verifier", str(out), "--tune-episodes", "1", "--thresholds", "--vetoes", "0.2",
                 "--out", str(retuned)]) == 0
    w = LandmarkVerifier.load(retuned)
    assert [t["chosen"] for t in w.meta["tunes"]] == [tune["chosen"], "veto@0.2"]  # the history is kept
    assert "tune_command" in w.meta and np.allclose(w.weights, v.weights)
    with pytest.raises(SystemExit):  # tuning episodes overlapping the fit's
        main(["--episodes", "2", "--seed", "10", "--tune-episodes", "2", "--tune-seed", "11", "--out", str(out)])
    assert "overlap the fitting episodes" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--task", "default", "--verifier", str(out), "--tune-episodes", "1", "--tune-seed", "83001",
              "--out", str(retuned)])
    assert f"overlap the episodes {out} was fitted on" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--task", "multiroom", "--verifier", str(out), "--tune-episodes", "1", "--out", str(retuned)])
    assert "was fitted on --task default, not multiroom" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--verifier", str(tmp_path / "none.json"), "--tune-episodes", "1", "--out", str(retuned)])
    assert "--verifier: cannot read the landmark verifier" in capsys.readouterr().err
