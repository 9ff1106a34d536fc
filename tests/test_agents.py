"""Agents: extractor invariances, baselines' interface, and the train / evaluate CLIs end to end (tiny)."""

import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
import yaml
from scipy import stats

import vfe_env
from agents.baselines import HeuristicAgent, RandomAgent
from agents.extractors import LandmarkSetExtractor, masked_pool
from vfe_env.robot import MOVE_FORWARD, STOP, TURN_LEFT

REPO = Path(__file__).resolve().parents[1]


def _space(**kw):
    env = gym.make(vfe_env.ENV_ID, features="geometry", **kw)
    space = env.observation_space
    env.close()
    return space


def _random_obs(space, n, rng):
    obs = {k: torch.as_tensor(rng.uniform(np.maximum(s.low, -3), np.minimum(s.high, 3), (n, *s.shape)),
                              dtype=torch.float32) for k, s in space.spaces.items()}
    obs["landmark_mask"] = torch.as_tensor(rng.random((n, space["landmark_mask"].shape[0])) < 0.6,
                                           dtype=torch.float32)
    obs["landmark_mask"][0] = 0.0  # one empty map
    return obs


@pytest.mark.parametrize("depth,map_memory", [(False, False), (True, False), (True, True)])
def test_extractor_permutation_invariant_and_masked(depth, map_memory):
    space = _space(include_depth=depth, include_map=map_memory)
    torch.manual_seed(0)
    ext = LandmarkSetExtractor(space, features_dim=32).eval()
    obs = _random_obs(space, 6, np.random.default_rng(0))
    with torch.no_grad():
        y = ext(obs)
        assert y.shape == (6, 32) and torch.isfinite(y).all()
        # permuting the slots changes nothing
        perm = torch.randperm(space["landmark_mask"].shape[0])
        permuted = {k: (v[:, perm] if k.startswith("landmark_") else v) for k, v in obs.items()}
        torch.testing.assert_close(ext(permuted), y)
        # what sits in masked-out slots changes nothing
        junk = {k: v.clone() for k, v in obs.items()}
        off = junk["landmark_mask"] == 0
        for k in ("landmark_position", "landmark_logbelief", "landmark_feature"):
            junk[k][off] = 7.0
        junk["landmark_target"][off] = 1.0
        torch.testing.assert_close(ext(junk), y)
        # a valid landmark does change the output
        more = {k: v.clone() for k, v in obs.items()}
        more["landmark_mask"][0, 0] = 1.0
        assert not torch.allclose(ext(more)[0], y[0])
        if map_memory:  # the map's layout is seen: a wall moved from ahead to behind changes the code
            assert ext.map_cnn is not None
            a = {k: v.clone() for k, v in obs.items()}
            a["map"].zero_()
            b = {k: v.clone() for k, v in a.items()}
            a["map"][:, 0, 2:10, :] = 1.0
            b["map"][:, 0, -10:-2, :] = 1.0
            assert not torch.allclose(ext(a), ext(b))
        else:
            assert ext.map_cnn is None


def test_extractor_sees_the_time_left():
    space = _space(include_time=True)
    torch.manual_seed(0)
    ext = LandmarkSetExtractor(space, features_dim=32).eval()
    assert "time_left" in ext.history_keys
    obs = _random_obs(space, 4, np.random.default_rng(1))
    late = {k: v.clone() for k, v in obs.items()}
    obs["time_left"].fill_(1.0)
    late["time_left"].fill_(0.05)
    with torch.no_grad():
        assert not torch.allclose(ext(obs), ext(late))


def test_masked_pool_empty_set_is_zero_not_nan():
    h = torch.randn(2, 5, 3)
    mask = torch.tensor([[0, 0, 0, 0, 0], [1, 0, 1, 0, 0]], dtype=torch.float32)
    out = masked_pool(h, mask, weight=torch.zeros(2, 5))
    assert out.shape == (2, 9) and torch.isfinite(out).all()
    assert torch.all(out[0] == 0)
    torch.testing.assert_close(out[1, :3], (h[1, 0] + h[1, 2]) / 2)
    torch.testing.assert_close(out[1, 3:6], torch.maximum(h[1, 0], h[1, 2]))


def _obs(space, landmarks=()):
    o = {k: np.zeros(s.shape, np.float32) for k, s in space.spaces.items()}
    o["target"][3] = 1.0
    o["pose"][2] = 1.0
    for slot, (x, y, b) in enumerate(landmarks):
        o["landmark_position"][slot] = (x, y)
        o["landmark_target"][slot] = b
        o["landmark_mask"][slot] = 1.0
    return o


def test_baselines_predict_shapes_and_heuristic_rules():
    space = _space()
    single = space.sample()
    batch = {k: np.stack([space[k].sample() for _ in range(3)]) for k in space.spaces}
    for agent in (RandomAgent(seed=0), HeuristicAgent(seed=0)):
        a, state = agent.predict(single)
        assert np.asarray(a).shape == () and 0 <= int(a) < 4 and state is None
        a, _ = agent.predict(batch, episode_start=np.ones(3, bool))
        assert a.shape == (3,) and a.dtype.kind == "i" and ((0 <= a) & (a < 4)).all()
    h = HeuristicAgent(seed=0)
    assert h.predict(_obs(space, [(0.5, 0.1, 0.9), (0.3, 0.0, 0.05)]))[0] == STOP
    h.reset()
    assert h.predict(_obs(space, [(2.0, 0.0, 0.9)]))[0] == MOVE_FORWARD
    h.reset()
    assert h.predict(_obs(space, [(0.5, 2.0, 0.9)]))[0] == TURN_LEFT
    h.reset()
    assert h.predict(_obs(space, [(0.5, 0.0, 0.2)]))[0] != STOP  # low belief: explore, never STOP
    # a blocked forward move (the pose did not change) leads to a turn
    h.reset()
    o = _obs(space)
    acts = [int(h.predict(o, episode_start=np.array([i == 0]))[0]) for i in range(12)]
    assert STOP not in acts and any(a in (2, 3) for a in acts[1:])


HANG_GUARD_S = 900  # only against a hang: the CLIs take seconds, but a loaded 2-core machine is slow


def _run(args, timeout=HANG_GUARD_S):
    proc = subprocess.run([sys.executable, *args], cwd=REPO, capture_output=True, text=True, timeout=timeout)
    assert proc.returncode == 0, f"{args[0]} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return proc.stdout + proc.stderr


@pytest.mark.slow
def test_train_resume_and_evaluate_cli(tiny_checkpoint, tmp_path, capsys):
    out = tmp_path / "ppo"
    tiny = [f"env.checkpoint={tiny_checkpoint}", "env.room_size=[3.0, 3.0]", "env.n_objects=2", "env.max_steps=20",
            "ppo.n_steps=64", "ppo.batch_size=32", "ppo.n_epochs=2", "eval.episodes=1", "eval.freq=128",
            "checkpoint.freq=64", "progress_bar=false", "env.robot={image_width: 64, image_height: 48}"]
    _run(["agents/train_ppo.py", "total_timesteps=128", *tiny, "--n-envs", "1", "--seed", "3", "--out", str(out)])
    for name in ("model.zip", "config.yaml", "learning_curve.png", "evals.json", "train_episodes.csv",
                 "summary.json", "checkpoints/ppo_128_steps.zip"):
        assert (out / name).is_file(), name
    assert (out / "learning_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    assert cfg["seed"] == 3 and cfg["env"]["checkpoint"] == str(tiny_checkpoint) and cfg["env"]["max_steps"] == 20
    evals = json.loads((out / "evals.json").read_text())
    assert {e["agent"] for e in evals} == {"random", "heuristic", "ppo"}
    assert [e["timestep"] for e in evals if e["agent"] == "ppo"] == [0, 128]
    assert set(evals[-1]) >= {"success", "spl", "soft_spl", "distance_to_goal", "episode_length"}
    assert list(out.glob("tb/*/events.out.tfevents.*"))

    # --resume continues from the last checkpoint with its timestep count
    log = _run(["agents/train_ppo.py", "total_timesteps=192", *tiny, "--n-envs", "1", "--seed", "3",
                "--out", str(out), "--resume"])
    assert "resuming from" in log and "at 128 timesteps" in log
    from stable_baselines3 import PPO

    assert PPO.load(out / "model.zip", device="cpu").num_timesteps == 192
    evals = json.loads((out / "evals.json").read_text())
    assert [e["timestep"] for e in evals if e["agent"] == "ppo"] == [0, 128, 192]

    ev = tmp_path / "eval"
    _run(["agents/evaluate.py", "--policy", str(out / "model.zip"), "--baseline", "random", "--baseline", "heuristic",
          "--episodes", "2", "--seed", "5", "--out", str(ev), "--video", str(ev / "episode.mp4")])
    res = json.loads((ev / "results.json").read_text())
    assert res["meta"]["split"] == "eval" and res["meta"]["env"]["checkpoint"] == str(tiny_checkpoint)
    assert set(res["results"]) == {"ppo", "random", "heuristic"}
    seeds = {name: [e["seed"] for e in r["episodes"]] for name, r in res["results"].items()}
    assert all(s == [5, 6] for s in seeds.values())
    targets = {name: [e["target_class"] for e in r["episodes"]] for name, r in res["results"].items()}
    assert targets["ppo"] == targets["random"] == targets["heuristic"]  # the same episodes for every agent
    for r in res["results"].values():
        s = r["summary"]
        assert s["n_episodes"] == 2
        for key in ("success", "spl", "soft_spl", "distance_to_goal", "episode_length"):
            assert s[key]["ci_low"] <= s[key]["mean"] <= s[key]["ci_high"]
    assert set(res["paired"]) == {"ppo - random", "ppo - heuristic"}
    md = (ev / "results.md").read_text()
    assert "| ppo - heuristic |" in md
    assert "| heuristic |" in md and "SPL" in md and "SoftSPL" in md
    video = Path(res["meta"]["video"])
    assert video.is_file() and video.suffix in (".mp4", ".gif") and video.stat().st_size > 0

    # a policy whose run used other env settings plays in its own env, on the same episodes
    short = tmp_path / "ppo_short"
    short.mkdir()
    (short / "model.zip").write_bytes((out / "model.zip").read_bytes())
    (short / "config.yaml").write_text(yaml.safe_dump({**cfg, "env": {**cfg["env"], "max_steps": 6}}))
    ev2 = tmp_path / "eval2"
    from agents import evaluate

    # in-process from here on (the CLI itself ran above): saves a torch + SB3 start per call
    evaluate.main(["--policy", str(out / "model.zip"), "--policy", str(short / "model.zip"),
                   "--episodes", "2", "--seed", "5", "--out", str(ev2)])
    log = capsys.readouterr().err
    assert "ppo_short: evaluated in its own run's env (differs from the first policy's in ['max_steps'])" in log
    res2 = json.loads((ev2 / "results.json").read_text())
    assert res2["meta"]["env"]["max_steps"] == 20 and res2["meta"]["agent_env"]["ppo_short"]["max_steps"] == 6
    assert all(e["episode_length"] <= 6 for e in res2["results"]["ppo_short"]["episodes"])
    assert [e["target_class"] for e in res2["results"]["ppo_short"]["episodes"]] == targets["ppo"]
    # a policy trained on other features (another observation shape) in this env: a clear error
    (short / "config.yaml").write_text(yaml.safe_dump({**cfg, "env": {**cfg["env"], "features": "geometry"}}))
    with pytest.raises(ValueError, match="policy 'ppo_short': observation 'landmark_"):
        evaluate.main(["--policy", str(short / "model.zip"), "--episodes", "1", "--out", str(tmp_path / "eval3")])


def test_paired_differences_by_hand():
    from agents.evaluate import paired_differences, paired_table

    def eps(spl):
        return [{"seed": i, "success": float(v > 0), "spl": v, "soft_spl": v} for i, v in enumerate(spl)]

    res = {"a": {"episodes": eps([0.5, 0.6, 0.0, 0.9])}, "b": {"episodes": eps([0.4, 0.4, 0.0, 0.5])}}
    d = paired_differences(res)["a - b"]["spl"]
    diff = np.array([0.1, 0.2, 0.0, 0.4])
    half = stats.t.ppf(0.975, 3) * diff.std(ddof=1) / 2.0
    assert d["mean"] == pytest.approx(0.175) and d["ci_high"] - d["mean"] == pytest.approx(half)
    assert d["p_value"] == pytest.approx(stats.ttest_rel([0.5, 0.6, 0.0, 0.9], [0.4, 0.4, 0.0, 0.5]).pvalue)
    assert paired_differences(res)["a - b"]["success"]["p_value"] == 1.0  # identical successes
    assert "| a - b |" in paired_table(paired_differences(res))
    assert paired_differences({"a": res["a"]}) == {}
    res["b"]["episodes"][0]["seed"] = 99
    with pytest.raises(ValueError, match="same episodes"):
        paired_differences(res)


def test_demonstrations_and_bc_pretraining(tiny_checkpoint):
    """Teacher rollouts: discounted returns per step; BC pre-training fits the teacher's actions."""
    from stable_baselines3 import PPO

    from agents.imitation import collect_demonstrations, pretrain_policy

    env = gym.make(vfe_env.ENV_ID, checkpoint=str(tiny_checkpoint), room_size=(3.0, 3.0), n_objects=2,
                   max_steps=15, robot={"image_width": 64, "image_height": 48})
    demos = collect_demonstrations(env, HeuristicAgent(seed=0), [0, 1, 2], gamma=0.9)
    n = len(demos["actions"])
    assert n == sum(e["length"] for e in demos["episodes"]) and demos["returns"].shape == (n,)
    assert all(v.shape[0] == n for v in demos["obs"].values())
    # G_t = r_t + γ G_{t+1} within an episode, G = r at its last step
    first = demos["episodes"][0]["length"]
    g = demos["returns"][:first]
    rewards = g[:-1] - 0.9 * g[1:]
    assert np.isclose(rewards.sum() + g[-1], demos["episodes"][0]["return"], atol=1e-3)
    torch.manual_seed(0)
    model = PPO("MultiInputPolicy", env, seed=0, n_steps=16, batch_size=16,
                policy_kwargs={"features_extractor_class": LandmarkSetExtractor})
    hist = pretrain_policy(model.policy, demos, epochs=40, batch_size=32, lr=3e-3, log=lambda *_: None)
    majority = np.bincount(demos["actions"]).max() / n
    assert hist[-1]["nll"] < 0.7 * hist[0]["nll"] and hist[-1]["acc"] > majority + 0.1, (hist[-1], majority)
    assert hist[-1]["value_mse"] < hist[0]["value_mse"]
    env.close()
    with pytest.raises(ValueError, match="no seeds"):
        collect_demonstrations(env, HeuristicAgent(seed=0), [], gamma=0.9)


def test_frontier_teacher_for_bc_and_the_multiroom_config(tiny_checkpoint):
    """bc.teacher_agent=frontier clones the frontier baseline (it needs the depth observation); the
    shipped multiroom PPO config holds the multiroom task's env values and the map memory."""
    import yaml

    from agents.frontier import FrontierAgent
    from agents.imitation import collect_demonstrations
    from agents.train_ppo import load_config, make_teacher
    from vfe.config import ConfigError

    cfg = load_config(REPO / "configs/ppo/multiroom.yaml")
    task = vfe_env.load_task("multiroom")
    for key, value in task.items():
        if key != "robot":
            got = cfg["env"][key]
            assert (tuple(got) if isinstance(got, list) else got) == value, key
    assert cfg["env"]["include_map"] and cfg["bc"]["teacher_agent"] == "frontier"
    kw = dict(checkpoint=str(tiny_checkpoint), room_size=(3.0, 3.0), n_objects=2, max_steps=12,
              robot={"image_width": 64, "image_height": 48}, include_depth=True, include_map=True)
    teacher = make_teacher({"teacher_agent": "frontier", "teacher": {"scan_turns": 2}}, {"seed": 0}, kw)
    assert isinstance(teacher, FrontierAgent) and teacher.robot.image_width == 64
    env = gym.make(vfe_env.ENV_ID, **kw)
    try:
        demos = collect_demonstrations(env, teacher, [0, 1], gamma=0.9)
    finally:
        env.close()
    assert demos["obs"]["map"].shape[1:] == (3, 48, 48) and len(demos["actions"]) >= 2
    with pytest.raises(ConfigError, match="include_depth"):
        make_teacher({"teacher_agent": "frontier"}, {"seed": 0}, {})
    with pytest.raises(ConfigError, match="teacher_agent must be one of"):
        make_teacher({"teacher_agent": "oracle"}, {"seed": 0}, kw)
    # the depth the frontier teacher maps from: set by the config's task (configs/tasks/multiroom.yaml)
    assert yaml.safe_load((REPO / "configs/ppo/multiroom.yaml").read_text())["task"] == "multiroom"
    assert cfg["env"]["include_depth"] is True


def test_policy_without_new_observation_keys_still_plays(tiny_checkpoint):
    """A policy saved before the env gained ``last_action``/``collided`` gets the observation
    without them; one that needs keys the env lacks gets a clear error."""
    from stable_baselines3 import PPO

    from agents.evaluate import policy_obs_keys, run_episode

    kw = dict(checkpoint=str(tiny_checkpoint), room_size=(3.0, 3.0), n_objects=2, max_steps=5,
              robot={"image_width": 64, "image_height": 48})
    old_env = gym.make(vfe_env.ENV_ID, include_action_history=False, **kw)
    new_env = gym.make(vfe_env.ENV_ID, **kw)
    model = PPO("MultiInputPolicy", old_env, seed=0, n_steps=16, batch_size=16,
                policy_kwargs={"features_extractor_class": LandmarkSetExtractor})
    assert "last_action" not in policy_obs_keys(model) and policy_obs_keys(HeuristicAgent()) is None
    ep = run_episode(model, new_env, seed=1)
    assert ep["episode_length"] >= 1
    newer = PPO("MultiInputPolicy", new_env, seed=0, n_steps=16, batch_size=16,
                policy_kwargs={"features_extractor_class": LandmarkSetExtractor})
    with pytest.raises(ValueError, match="last_action"):
        run_episode(newer, old_env, seed=1)
    old_env.close()
    new_env.close()


def test_evaluate_refuses_bad_policy_files_naming_them(tmp_path, capsys):
    """A missing policy, a truncated zip and a policy of another env: one clear line naming the file."""
    from stable_baselines3 import PPO

    from agents import evaluate

    def fails(path, *match):
        with pytest.raises(SystemExit) as err:
            evaluate.main(["--policy", str(path), "--episodes", "1", "--out", str(tmp_path / "out")])
        msg = str(err.value.code)
        assert msg.startswith("evaluate.py: error: ") and str(path) in msg and ".zip.zip" not in msg, msg
        for m in match:
            assert m in msg, msg
        assert not (tmp_path / "out").exists()  # nothing written

    fails(tmp_path / "model.zip", "no such file", "expected an SB3 PPO model.zip")
    cartpole = PPO("MlpPolicy", "CartPole-v1", n_steps=16, batch_size=16, seed=0, device="cpu")
    cartpole.save(tmp_path / "cartpole.zip")
    fails(tmp_path / "cartpole.zip", "Discrete(4)", "another env")
    data = (tmp_path / "cartpole.zip").read_bytes()
    (tmp_path / "cut.zip").write_bytes(data[: len(data) // 2])
    fails(tmp_path / "cut.zip", "truncated")
    (tmp_path / "empty.zip").write_bytes(b"")
    fails(tmp_path / "empty.zip", "not a readable zip")


def test_ppo_config_overrides_checked_against_ppo_and_env():
    """agents/train_ppo.py parses through vfe.config: YAML 1.2 numbers, ppo.* checked against
    stable_baselines3.PPO's signature, env.* against vfe_env.EnvConfig, typed run keys."""
    from agents.evaluate import parse_env_overrides
    from agents.train_ppo import load_config
    from vfe.config import ConfigError

    repo = Path(__file__).resolve().parents[1]
    cfg = load_config(repo / "configs/ppo/default.yaml",
                      ["ppo.target_kl=0.02", "ppo.learning_rate=2e-3", "env.step_penalty=5e-4",
                       "policy.net_arch.pi=[32]"])
    assert cfg["ppo"]["target_kl"] == 0.02 and cfg["ppo"]["learning_rate"] == 0.002
    assert cfg["env"]["step_penalty"] == 0.0005 and cfg["policy"]["net_arch"] == {"pi": [32], "vf": [64]}
    with pytest.raises(ConfigError, match=r"unknown config key ppo.not_an_arg; valid keys in ppo: .*target_kl"):
        load_config(repo / "configs/ppo/default.yaml", ["ppo.not_an_arg=1"])
    with pytest.raises(ConfigError, match="unknown config key ppo.env"):  # set by the script, not a config key
        load_config(repo / "configs/ppo/default.yaml", ["ppo.env=1"])
    with pytest.raises(ConfigError, match="env.room_sise; valid keys in env: .*room_size"):
        load_config(repo / "configs/ppo/default.yaml", ["env.room_sise=4"])
    with pytest.raises(ConfigError, match="total_timesteps must be an integer >= 1"):
        load_config(repo / "configs/ppo/default.yaml", ["total_timesteps=0"])
    assert parse_env_overrides(["step_penalty=1e-3"]) == {"step_penalty": 0.001}
    with pytest.raises(ConfigError, match="env.nope"):
        parse_env_overrides(["nope=1"])
    # every shipped policy's recorded config still loads
    for path in sorted((repo / "agents" / "policies").glob("*/config.yaml")):
        load_config(path)


# -- package layout ----------------------------------------------------------------------------------
def _env_without_pythonpath() -> dict:
    import os

    return {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}  # only the installed package counts


def test_shipped_policy_loads_and_clis_run_outside_the_repo(tmp_path):
    """After ``pip install -e .`` the pickled ``agents.extractors.LandmarkSetExtractor`` imports from
    any directory (it was ``ModuleNotFoundError: No module named 'agents'``), and the two CLIs run by
    path from there without a ``sys.path`` hack."""
    model = REPO / "agents" / "policies" / "search" / "model.zip"
    code = ("from stable_baselines3 import PPO; "
            f"m = PPO.load({str(model)!r}, device='cpu'); "
            "print(type(m.policy.features_extractor).__module__)")
    proc = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=_env_without_pythonpath(),
                          capture_output=True, text=True, timeout=HANG_GUARD_S)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip().splitlines()[-1] == "agents.extractors"
    for script, usage in (("train_ppo.py", "usage: train_ppo.py"), ("evaluate.py", "usage: evaluate.py")):
        proc = subprocess.run([sys.executable, str(REPO / "agents" / script), "--help"], cwd=tmp_path,
                              env=_env_without_pythonpath(), capture_output=True, text=True, timeout=HANG_GUARD_S)
        assert proc.returncode == 0 and usage in proc.stdout, proc.stderr[-3000:]


CONSOLE_SCRIPTS = {"vfe-data": "vfe.data:main", "vfe-train": "vfe.train:main", "vfe-evaluate": "vfe.evaluate:main",
                   "vfe-classifier": "vfe.classifier:main", "vfe-train-ppo": "agents.train_ppo:main",
                   "vfe-evaluate-agents": "agents.evaluate:main"}


def test_console_scripts_installed_and_answer_help(tmp_path, capsys):
    """Every console script is declared in the installed metadata, its ``main`` takes argv and prints
    its usage for ``--help``; one runs as an executable from outside the repo."""
    import sysconfig
    from importlib.metadata import entry_points

    eps = {ep.name: ep for ep in entry_points(group="console_scripts") if ep.name.startswith("vfe-")}
    assert {n: eps[n].value for n in CONSOLE_SCRIPTS if n in eps} == CONSOLE_SCRIPTS, \
        "reinstall the package (pip install -e .) after changing pyproject.toml"
    for name in CONSOLE_SCRIPTS:
        with pytest.raises(SystemExit) as err:
            eps[name].load()(["--help"])
        assert err.value.code == 0, name
        assert "usage:" in capsys.readouterr().out, name
    exe = Path(sysconfig.get_path("scripts")) / "vfe-evaluate-agents"
    assert exe.is_file(), f"{exe} not installed"
    proc = subprocess.run([str(exe), "--help"], cwd=tmp_path, env=_env_without_pythonpath(), capture_output=True,
                          text=True, timeout=HANG_GUARD_S)
    assert proc.returncode == 0 and "--baseline" in proc.stdout, proc.stderr[-3000:]


def test_library_modules_and_old_import_paths():
    """Rollouts, statistics, reports and callbacks are modules of their own; ``agents.evaluate`` still
    re-exports the names that benchmarks and older code import from it."""
    from agents import callbacks, evaluate, report, rollout
    from agents import stats as agent_stats

    assert evaluate.summarise is agent_stats.summarise and evaluate.run_episode is rollout.run_episode
    assert evaluate.paired_differences is agent_stats.paired_differences
    assert evaluate.markdown_table is report.markdown_table and evaluate.load_policy is rollout.load_policy
    for name in evaluate.__all__:
        assert hasattr(evaluate, name), name
    from stable_baselines3.common.callbacks import BaseCallback

    for name in callbacks.__all__:
        cls = getattr(callbacks, name)
        assert issubclass(cls, BaseCallback) and cls.__module__ == "agents.callbacks" and "<locals>" not in \
            cls.__qualname__


# -- statistics --------------------------------------------------------------------------------------
def _wilson(k: int, n: int, z: float) -> tuple[float, float]:
    """The Wilson score interval written out: (p + z²/2n ± z √(p(1−p)/n + z²/4n²)) / (1 + z²/n)."""
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return centre - half, centre + half


@pytest.mark.parametrize("k", [0, 37, 200])
def test_success_interval_is_wilson_valid_at_0_and_1(k, tmp_path):
    """Success rates get the Wilson interval (0/200 was [0.000, 0.000] with the t-interval on 0/1
    data); the continuous metrics keep the Student-t interval; results' meta says which is which."""
    from agents.report import write_report
    from agents.stats import proportion_interval, summarise

    n = 200
    outcomes = [1.0] * k + [0.0] * (n - k)
    rate, lo, hi = proportion_interval(outcomes)
    ref = stats.binomtest(k, n).proportion_ci(confidence_level=0.95, method="wilson")
    by_hand = _wilson(k, n, stats.norm.ppf(0.975))
    assert rate == k / n
    assert lo == pytest.approx(ref.low, abs=1e-12) and hi == pytest.approx(ref.high, abs=1e-12)
    assert lo == pytest.approx(max(by_hand[0], 0.0), abs=1e-9) and hi == pytest.approx(min(by_hand[1], 1.0), abs=1e-9)
    assert lo < hi and 0.0 <= lo <= rate <= hi <= 1.0
    if k == 0:
        assert lo == 0.0 and hi == pytest.approx(0.018845, abs=1e-6)
    if k == n:
        assert hi == 1.0 and lo == pytest.approx(1 - 0.018845, abs=1e-6)

    rng = np.random.default_rng(k)
    spl = rng.uniform(0, 1, n) * np.array(outcomes)
    episodes = [{"seed": i, "success": s, "spl": float(v), "soft_spl": float(v), "distance_to_goal": 1.0 - float(v),
                 "episode_length": 10.0 + i % 7, "return": float(r)}
                for i, (s, v, r) in enumerate(zip(outcomes, spl, rng.normal(0, 1, n)))]
    summary = summarise(episodes)
    assert (summary["success"]["ci_low"], summary["success"]["ci_high"]) == (lo, hi)
    ret = np.array([e["return"] for e in episodes])
    t_lo, t_hi = stats.t.interval(0.95, n - 1, loc=ret.mean(), scale=ret.std(ddof=1) / np.sqrt(n))
    assert summary["return"]["ci_low"] == pytest.approx(t_lo) and summary["return"]["ci_high"] == pytest.approx(t_hi)
    jpath, mpath = write_report({"agent": {"summary": summary, "episodes": episodes}}, tmp_path, {"seed": 0})
    ci = json.loads(jpath.read_text())["meta"]["ci"]
    assert "Wilson" in ci and "success" in ci and "Student-t" in ci
    assert f"{rate:.3f} [{lo:.3f}, {hi:.3f}]" in mpath.read_text()


def test_proportion_interval_refuses_non_binary_values():
    from agents.stats import proportion_interval

    with pytest.raises(ValueError, match=r"values must be 0 or 1 .*0\.5"):
        proportion_interval([1.0, 0.5, 0.0])
    assert all(np.isnan(proportion_interval([])))


def test_evaluate_task_sets_every_agents_env(tmp_path, capsys):
    """``--task`` gives every agent the task's env (here the small room), still overridable by
    ``--env``; an unknown task is one line naming the task names."""
    import json

    from agents import evaluate

    out = tmp_path / "eval"
    evaluate.main(["--baseline", "random", "--task", "small_room", "--features", "oracle",
                   "--env", "max_steps=3", "--episodes", "1", "--out", str(out)])
    meta = json.loads((out / "results.json").read_text())["meta"]
    assert meta["task"] == "small_room"
    assert list(meta["env"]["room_size"]) == [3.5, 3.5] and meta["env"]["n_objects"] == 3
    assert meta["env"]["max_steps"] == 3 and meta["env"]["split"] == "eval"
    with pytest.raises(SystemExit) as err:
        evaluate.main(["--baseline", "random", "--task", "no_such_task", "--out", str(tmp_path / "x")])
    assert "no_such_task" in str(err.value) and "multiroom" in str(err.value)


def _count_steps(env, play):
    steps = []
    play(lambda: steps.append(env.unwrapped._steps))
    return steps


def test_frontier_rollouts_play_each_seed_and_call_on_step_after_every_step(tiny_checkpoint):
    from agents.rollout import frontier_rollouts

    kw = {"checkpoint": str(tiny_checkpoint), "max_steps": 3, "include_depth": True}
    parts = frontier_rollouts(_count_steps, kw, [0, 1], workers=1)
    assert len(parts) == 1 and parts[0] == [1, 2, 3, 1, 2, 3]  # two episodes of 3 steps (the scan turns)
    with pytest.raises(ValueError, match="needs seeds"):
        frontier_rollouts(_count_steps, kw, [], workers=1)


def _labels_by_hand(env, play):
    """labelled_landmarks against the start-frame rotation written out, after every step."""
    import math

    from agents.rollout import labelled_landmarks

    u, rows = env.unwrapped, []

    def on_step():
        x0, y0, yaw0 = (float(v) for v in u._pose_start)
        c0, s0 = math.cos(yaw0), math.sin(yaw0)
        opos = np.array([o.position for o in u.room.objects])
        want = []
        for lm in u.mapper.landmarks:
            px, py = lm.position
            d = np.linalg.norm(opos - np.array([x0 + c0 * px - s0 * py, y0 + s0 * px + c0 * py]), axis=1)
            if d.min() < 1.0:
                want.append((lm.id, u.room.objects[int(d.argmin())].class_id))
        rows.append(([(lm.id, c) for lm, c in labelled_landmarks(env, 1.0)], want))

    play(on_step)
    return rows


def test_labelled_landmarks_match_the_start_frame_rotation(tiny_checkpoint):
    from agents.rollout import frontier_rollouts

    kw = {"checkpoint": str(tiny_checkpoint), "max_steps": 20, "include_depth": True}
    rows = frontier_rollouts(_labels_by_hand, kw, [0], workers=1)[0]
    assert len(rows) == 20 and any(got for got, _ in rows)  # landmarks formed and were labelled
    assert all(got == want for got, want in rows)


def test_failure_counts_split_time_outs_from_wrong_stops():
    from agents.report import failure_counts

    def ep(success, length, stopped=None):
        e = {"success": float(success), "episode_length": float(length)}
        return e if stopped is None else {**e, "stopped": stopped}

    results = {"a": {"episodes": [ep(1, 30, True), ep(0, 40, True), ep(0, 50, True), ep(0, 50, False),
                                  ep(0, 12, True)]},
               "old": {"episodes": [ep(0, 20), ep(0, 100), ep(1, 10), ep(0, 99)]}}
    meta = {"env": {"max_steps": 50}, "agent_env": {"old": {"max_steps": 100}}}
    f = failure_counts(results, meta)
    # "a": a wrong STOP on the last step (length 50, stopped) is a STOP, not a time-out
    assert f["a"] == {"time_outs": 1, "wrong_stops": 3}
    # "old" (no "stopped" key): by length against its own env's max_steps (100)
    assert f["old"] == {"time_outs": 1, "wrong_stops": 2}


def test_evaluate_add_results_merges_earlier_runs_on_the_same_episodes(tmp_path, capsys):
    """``--add-results``: baselines evaluated once join a later run's report with paired differences;
    other seeds, or episodes that are not the same rooms, are refused in one line."""
    import json

    from agents import evaluate

    common = ["--task", "small_room", "--features", "oracle", "--env", "max_steps=4", "--episodes", "2"]
    a, b, m = tmp_path / "a", tmp_path / "b", tmp_path / "m"
    evaluate.main(["--baseline", "random", *common, "--out", str(a)])
    evaluate.main(["--baseline", "heuristic", *common, "--add-results", str(a / "results.json"), "--out", str(b)])
    rep = json.loads((b / "results.json").read_text())
    assert list(rep["results"]) == ["heuristic", "random"] and "heuristic - random" in rep["paired"]
    assert rep["results"]["random"] == json.loads((a / "results.json").read_text())["results"]["random"]
    assert rep["meta"]["added_results"] == [str(a / "results.json")]
    assert set(rep["failures"]) == {"heuristic", "random"} and "wrong STOPs" in (b / "results.md").read_text()
    # merge only
    evaluate.main(["--add-results", str(b / "results.json"), "--out", str(m)])
    assert list(json.loads((m / "results.json").read_text())["results"]) == ["heuristic", "random"]
    # refused: another seed; the same agent twice; episodes that differ; a file that is not a report
    with pytest.raises(SystemExit, match="its seed is 0, this run's 5"):
        evaluate.main(["--baseline", "heuristic", *common, "--seed", "5", "--add-results", str(a / "results.json"),
                       "--out", str(tmp_path / "x")])
    with pytest.raises(SystemExit, match="'random' is already in the report"):
        evaluate.main(["--baseline", "random", *common, "--add-results", str(a / "results.json"),
                       "--out", str(tmp_path / "x")])
    # --suffix: the same agent in another env joins under its own name, paired with the first
    evaluate.main(["--baseline", "random", *common, "--env", "step_penalty=0.02", "--suffix", "+pen",
                   "--add-results", str(a / "results.json"), "--out", str(tmp_path / "s")])
    rep = json.loads((tmp_path / "s" / "results.json").read_text())
    assert list(rep["results"]) == ["random+pen", "random"] and "random+pen - random" in rep["paired"]
    bad = json.loads((a / "results.json").read_text())
    bad["results"]["random"]["episodes"][1]["geodesic_start_distance"] += 1.0
    (tmp_path / "bad.json").write_text(json.dumps(bad))
    with pytest.raises(SystemExit, match="played other episodes"):
        evaluate.main(["--baseline", "heuristic", *common, "--add-results", str(tmp_path / "bad.json"),
                       "--out", str(tmp_path / "x")])
    with pytest.raises(SystemExit, match="--video needs an agent"):
        evaluate.main(["--add-results", str(a / "results.json"), "--video", str(tmp_path / "v.gif"),
                       "--out", str(tmp_path / "x")])
    (tmp_path / "junk.json").write_text("[1, 2]")
    with pytest.raises(SystemExit, match="not a results.json"):
        evaluate.main(["--add-results", str(tmp_path / "junk.json"), "--out", str(tmp_path / "x")])


def test_across_run_aggregates_iqm_stratified_bootstrap_and_probability_of_improvement():
    """rliable's aggregates (agents.stats): IQM = 25 %-trimmed mean over runs × episodes; the bootstrap
    resamples runs within each episode (identical runs -> a zero-width interval, which an i.i.d.
    bootstrap over all cells would not give); P(X > Y) by Mann–Whitney with ties at ½."""
    from agents.stats import aggregate_across_runs, iqm, probability_of_improvement

    assert iqm(np.arange(1, 9).reshape(2, 4)) == pytest.approx(4.5)  # mean of 3, 4, 5, 6
    same_runs = np.tile(np.random.default_rng(0).random(30), (3, 1))
    agg = aggregate_across_runs(same_runs, reps=500, seed=1)
    assert agg["runs"] == 3 and agg["episodes"] == 30
    for k in ("iqm", "mean"):
        assert agg[k]["ci_low"] == pytest.approx(agg[k]["mean"]) == pytest.approx(agg[k]["ci_high"])
    x = np.random.default_rng(2).random((4, 50))
    a, b = aggregate_across_runs(x, reps=500, seed=3), aggregate_across_runs(x, reps=500, seed=3)
    assert a == b and a["mean"]["ci_low"] < a["mean"]["mean"] < a["mean"]["ci_high"]
    assert a["mean"]["mean"] == pytest.approx(x.mean()) and a["iqm"]["ci_low"] < a["iqm"]["ci_high"]
    assert probability_of_improvement([[1.0], [0.0]], [[0.0], [0.0]], reps=200)["mean"] == pytest.approx(0.75)
    p = probability_of_improvement(x + 2.0, x, reps=200)
    assert p["mean"] == p["ci_low"] == p["ci_high"] == 1.0
    assert probability_of_improvement(x, x, reps=200)["mean"] == pytest.approx(0.5)
    with pytest.raises(ValueError, match="same episodes"):
        probability_of_improvement(x, x[:, :10])
    with pytest.raises(ValueError, match=r"\(runs, episodes\)"):
        aggregate_across_runs(np.zeros(5))


def test_gap_closed_by_hand_and_refusals(tmp_path):
    """agents.stats.gap_closed: (vfe − geometry) / (oracle − geometry) per metric, a paired bootstrap
    interval around it; undefined (None) where the gap is not positive; rows of other episodes refused.
    scripts/gap_closure.py prints and writes the same from a results.json."""
    from agents.stats import gap_closed

    def eps(success, spl):
        return [{"seed": i, "success": float(s), "spl": p} for i, (s, p) in enumerate(zip(success, spl))]

    rng = np.random.default_rng(0)
    n = 60
    geo_s, orc_s = rng.random(n) < 0.2, rng.random(n) < 0.9
    vfe_s = np.where(rng.random(n) < 0.75, orc_s, geo_s)
    res = {"v": {"episodes": eps(vfe_s, vfe_s * 0.5)}, "g": {"episodes": eps(geo_s, geo_s * 0.5)},
           "o": {"episodes": eps(orc_s, orc_s * 0.5)}}
    out = gap_closed(res, "v", "g", "o", reps=2000)
    want = (vfe_s.mean() - geo_s.mean()) / (orc_s.mean() - geo_s.mean())
    for m, scale in (("success", 1.0), ("spl", 0.5)):  # SPL is success × 0.5 here: the same fraction
        assert out[m]["fraction"] == pytest.approx(want)
        assert out[m]["ci_low"] < want < out[m]["ci_high"] and out[m]["undefined_share"] == 0.0
        assert out[m]["oracle_minus_geometry"] == pytest.approx(scale * (orc_s.mean() - geo_s.mean()))
    # the interval's level: a 95 % percentile bootstrap (scipy's, other resamples) agrees to within 0.05
    ref = stats.bootstrap((vfe_s.astype(float), geo_s.astype(float), orc_s.astype(float)),
                          lambda v, g, o, axis=-1: (v.mean(axis) - g.mean(axis)) / (o.mean(axis) - g.mean(axis)),
                          paired=True, vectorized=True, n_resamples=4000, method="percentile", random_state=1)
    assert out["success"]["ci_low"] == pytest.approx(ref.confidence_interval.low, abs=0.05)
    assert out["success"]["ci_high"] == pytest.approx(ref.confidence_interval.high, abs=0.05)
    # oracle below geometry: no gap to close
    assert gap_closed({**res, "o": res["g"], "g": res["o"]}, "v", "g", "o", reps=100)["success"]["fraction"] is None
    # vfe = oracle: everything closed, a zero-width interval at 1
    same = gap_closed({**res, "v": res["o"]}, "v", "g", "o", reps=500)["success"]
    assert same["fraction"] == pytest.approx(1.0) and same["ci_low"] == pytest.approx(1.0) == same["ci_high"]
    # no gap: no fraction, no interval
    flat = gap_closed({**res, "o": res["g"]}, "v", "g", "o", reps=500)["success"]
    assert flat["fraction"] is None and flat["ci_low"] is None
    with pytest.raises(ValueError, match="no row 'x'"):
        gap_closed(res, "x", "g", "o")
    for row in ("g", "o"):
        res[row]["episodes"][3]["seed"] = 99
        with pytest.raises(ValueError, match="same episodes"):
            gap_closed(res, "v", "g", "o")
        res[row]["episodes"][3]["seed"] = 3
    unseeded = {k: {"episodes": [{m: v for m, v in e.items() if m != "seed"} for e in r["episodes"]]}
                for k, r in res.items()}
    with pytest.raises(ValueError, match="without a 'seed'"):  # rows that cannot be paired
        gap_closed(unseeded, "v", "g", "o")
    with pytest.raises(ValueError, match="lack the metric 'soft_spl'"):
        gap_closed(res, "v", "g", "o", metrics=("soft_spl",))
    with pytest.raises(ValueError, match="reps"):
        gap_closed(res, "v", "g", "o", reps=0)
    # the script, from a results.json
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
    import gap_closure

    (tmp_path / "r.json").write_text(json.dumps({"meta": {"task": "t", "seed": 0, "episodes": n}, "results": res}))
    assert gap_closure.main(["--results", str(tmp_path / "r.json"), "--vfe", "v", "--geometry", "g", "--oracle", "o",
                             "--reps", "500", "--out", str(tmp_path / "gap.json")]) == 0
    assert json.loads((tmp_path / "gap.json").read_text())["gap_closed"]["success"]["fraction"] == pytest.approx(want)
    with pytest.raises(SystemExit):
        gap_closure.main(["--results", str(tmp_path / "r.json"), "--vfe", "nope", "--geometry", "g", "--oracle", "o"])


def test_evaluate_baseline_options_reach_the_constructor_and_the_report(tmp_path):
    """--baseline-option KEY=VALUE: passed to each --baseline's constructor (frontier_relaxed's to
    FrontierAgent), recorded per row in meta.agent_options; an option a baseline does not take, or
    one without a baseline, is a one-line error naming it."""
    from agents import evaluate
    from agents.rollout import make_agent
    from vfe.config import ConfigError

    assert make_agent("frontier_relaxed", 0, belief_threshold=0.05).belief_threshold == 0.05
    assert make_agent("frontier_relaxed", 0).relaxed_cells is not None  # its own fallback stays on
    assert make_agent("frontier_relaxed", 0, belief_threshold=0.05).relaxed_cells is not None
    assert make_agent("frontier_relaxed", 0, relaxed_inflation=None).relaxed_cells is None  # the user's value wins
    assert make_agent("heuristic_scan", 0, scan_turns=6).scan_turns == 6
    assert make_agent("heuristic_scan", 0).scan_turns == 12
    with pytest.raises(ConfigError, match="heuristic_scan.nope"):
        make_agent("heuristic_scan", 0, nope=1)
    with pytest.raises(ConfigError, match="'frontier_view' takes no options"):
        make_agent("frontier_view", 0, belief_threshold=0.05)
    assert make_agent("frontier", 0, belief_threshold=0.3).belief_threshold == 0.3
    with pytest.raises(ConfigError, match="frontier_relaxed.belief_thresh .*valid keys: belief_threshold"):
        make_agent("frontier_relaxed", 0, belief_thresh=0.05)
    with pytest.raises(ConfigError, match="random.belief_threshold"):
        make_agent("random", 0, belief_threshold=0.05)
    assert evaluate.parse_baseline_options(["belief_threshold=5e-2", "scan_turns=12"]) == {
        "belief_threshold": 0.05, "scan_turns": 12}
    for bad in (["belief_threshold"], ["belief_threshold="], ["=1"]):
        with pytest.raises(ConfigError, match="expected KEY=VALUE"):
            evaluate.parse_baseline_options(bad)
    with pytest.raises(ConfigError, match="given twice"):
        evaluate.parse_baseline_options(["scan_turns=1", "scan_turns=2"])
    common = ["--task", "small_room", "--features", "geometry", "--env", "max_steps=3", "--env", "include_depth=true",
              "--episodes", "1"]
    evaluate.main(["--baseline", "frontier", "--baseline-option", "belief_threshold=0.05", "--suffix", "+any",
                   *common, "--out", str(tmp_path / "a")])
    meta = json.loads((tmp_path / "a" / "results.json").read_text())["meta"]
    assert meta["agent_options"] == {"frontier+any": {"belief_threshold": 0.05}}
    # merged into a later report with a policy-free run of another baseline: its options come along,
    # and the new row (no options) gets none
    evaluate.main(["--baseline", "random", *common, "--add-results", str(tmp_path / "a" / "results.json"),
                   "--out", str(tmp_path / "m")])
    merged = json.loads((tmp_path / "m" / "results.json").read_text())["meta"]
    assert merged["agent_options"] == {"frontier+any": {"belief_threshold": 0.05}}
    with pytest.raises(SystemExit, match="needs a --baseline"):
        evaluate.main(["--add-results", str(tmp_path / "a" / "results.json"), "--baseline-option", "x=1",
                       "--out", str(tmp_path / "b")])
    with pytest.raises(SystemExit, match="frontier.nope"):
        evaluate.main(["--baseline", "frontier", "--baseline-option", "nope=1", *common, "--out", str(tmp_path / "c")])
