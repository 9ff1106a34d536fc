"""Ray RLlib (the optional ``scale`` extra): the landmark-set RLModule, ``agents/train_rllib.py`` on a
local Ray with 2 env runners for a few hundred env steps, and its checkpoint evaluated by
``agents/evaluate.py`` on the same seeded episodes as the other agents."""

import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("ray.rllib", reason="Ray RLlib is not installed (optional extra: pip install -e \".[scale]\")")
import torch  # noqa: E402

import vfe_env  # noqa: E402
from agents.rllib_model import LandmarkSetPPOModule, RLlibPolicy, is_rllib_checkpoint  # noqa: E402
from agents.rollout import PolicyFileError, make_agent  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
HANG_GUARD_S = 900  # only against a hang: Ray's start and the run take well under a minute
SMALL_ENV = ["env.features=geometry", "env.room_size=[3.5, 3.5]", "env.n_objects=3", "env.max_steps=100",
             "env.robot={image_width: 64, image_height: 48}"]
POLICY_CFG = {"net_arch": {"pi": [64], "vf": [64]}, "activation": "Tanh",
              "extractor": {"features_dim": 32, "phi_hidden": [32, 32], "context_hidden": [16]}}


def _space():
    env = gym.make(vfe_env.ENV_ID, features="geometry", room_size=(3.5, 3.5), n_objects=3, max_steps=100)
    obs_space, act_space = env.observation_space, env.action_space
    env.close()
    return obs_space, act_space


def test_module_matches_the_sb3_policy_architecture():
    """The RLModule holds the same layers as SB3's MultiInputPolicy with the landmark-set extractor
    (shared extractor, pi/vf heads): the same parameter count and shapes, and finite logits and values
    on an empty map."""
    from stable_baselines3 import PPO

    from agents.extractors import LandmarkSetExtractor

    obs_space, act_space = _space()
    torch.manual_seed(0)
    module = LandmarkSetPPOModule(observation_space=obs_space, action_space=act_space, model_config=POLICY_CFG)
    assert isinstance(module.encoder, LandmarkSetExtractor)
    env = gym.make(vfe_env.ENV_ID, features="geometry", room_size=(3.5, 3.5), n_objects=3, max_steps=100)
    ext = dict(POLICY_CFG["extractor"])
    ext["phi_hidden"], ext["context_hidden"] = tuple(ext["phi_hidden"]), tuple(ext["context_hidden"])
    sb3 = PPO("MultiInputPolicy", env, n_steps=16, batch_size=16, device="cpu",
              policy_kwargs={"features_extractor_class": LandmarkSetExtractor, "features_extractor_kwargs": ext,
                             "net_arch": POLICY_CFG["net_arch"], "activation_fn": torch.nn.Tanh})
    env.close()
    shapes = sorted(tuple(p.shape) for p in module.parameters())
    sb3_shapes = sorted(tuple(p.shape) for p in sb3.policy.parameters())
    assert shapes == sb3_shapes
    obs = {k: torch.zeros((2, *s.shape)) for k, s in obs_space.spaces.items()}  # masks 0: an empty map
    out = module.forward_train({"obs": obs})
    values = module.compute_values({"obs": obs})
    assert out["action_dist_inputs"].shape == (2, 4) and values.shape == (2,)
    assert torch.isfinite(out["action_dist_inputs"]).all() and torch.isfinite(values).all()


def test_config_refuses_an_unknown_key_naming_it():
    from agents.train_rllib import load_config
    from vfe.config import ConfigError

    cfg = load_config(None, ["ppo.lambda_=0.9", "env_runners.num_env_runners=3"])
    assert cfg["ppo"]["lambda_"] == 0.9 and cfg["env_runners"]["num_env_runners"] == 3
    with pytest.raises(ConfigError, match=r"ppo\.not_an_arg"):
        load_config(None, ["ppo.not_an_arg=1"])
    with pytest.raises(ConfigError, match=r"env\.n_object"):
        load_config(None, ["env.n_object=3"])


def test_a_folder_that_is_not_a_checkpoint_is_refused(tmp_path):
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "x.txt").write_text("x")
    with pytest.raises(PolicyFileError, match=r"junk.*not an RLlib checkpoint"):
        make_agent(str(tmp_path / "junk"))
    assert not is_rllib_checkpoint(tmp_path / "junk")


@pytest.fixture(scope="module")
def rllib_run(tmp_path_factory):
    """A few hundred env steps with 2 env runners on a local Ray (2 CPUs): 2 iterations of 120 steps."""
    out = tmp_path_factory.mktemp("rllib") / "run"
    args = [sys.executable, "agents/train_rllib.py", "total_timesteps=240", *SMALL_ENV,
            "ppo.train_batch_size_per_learner=120", "ppo.minibatch_size=60", "ppo.num_epochs=2",
            "policy.extractor={features_dim: 32, phi_hidden: [32, 32], context_hidden: [16]}",
            "eval.episodes=2", "eval.freq=100000", "eval.seed=0", "checkpoint.freq=240", "ray.num_cpus=2",
            "--num-env-runners", "2", "--seed", "1", "--out", str(out)]
    proc = subprocess.run(args, cwd=REPO, capture_output=True, text=True, timeout=HANG_GUARD_S)
    assert proc.returncode == 0, f"train_rllib.py failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}"
    return out


@pytest.mark.slow
def test_train_rllib_writes_checkpoint_metrics_and_tensorboard(rllib_run):
    out = rllib_run
    assert is_rllib_checkpoint(out / "checkpoint") and is_rllib_checkpoint(out / "checkpoints" / "step_240")
    assert not list(out.glob("**/.partial_*")), "a temporary checkpoint folder was left behind"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["engine"] == "rllib" and summary["num_env_runners"] == 2
    assert summary["timesteps"] >= 240 and summary["iterations"] == 2
    evals = json.loads((out / "evals.json").read_text())
    assert {e["agent"] for e in evals} == {"random", "ppo"}
    assert [e["timestep"] for e in evals if e["agent"] == "ppo"] == [0, summary["timesteps"]]
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(next((out / "tb").glob("events.out.tfevents.*"))))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    # 240 steps of 100-step episodes on 2 runners: episodes finished, so the callback's metrics are there
    assert {"train_episodes/success_rate", "train_episodes/spl", "eval/success_rate", "eval/spl",
            "rllib/env_runners/episode_return_mean", "rllib/learners/default_policy/policy_loss"} <= tags


@pytest.mark.slow
def test_evaluate_cli_plays_the_checkpoint_on_the_seeded_episodes(rllib_run, tmp_path):
    from agents.evaluate import main

    out = rllib_run
    assert main(["--policy", str(out / "checkpoint"), "--policy", str(out / "checkpoints" / "step_240"),
                 "--baseline", "random", "--episodes", "2", "--seed", "0", "--out", str(tmp_path / "ev")]) == 0
    res = json.loads((tmp_path / "ev" / "results.json").read_text())["results"]
    assert set(res) == {"run", "step_240", "random"}  # the run's checkpoint/ is named after the run
    eps = {name: r["episodes"] for name, r in res.items()}
    for name in res:  # the same seeded episodes for every agent
        assert [e["seed"] for e in eps[name]] == [0, 1]
        assert [e["target_class"] for e in eps[name]] == [e["target_class"] for e in eps["random"]]
        assert [e["geodesic_start_distance"] for e in eps[name]] == \
               [e["geodesic_start_distance"] for e in eps["random"]]
    # the final checkpoint and the one at the same step hold the same weights: the same episodes, exactly
    assert eps["run"] == eps["step_240"]
    # and the train script's own final evaluation (eval.seed=0, the run's stochastic setting) agrees
    final = [e for e in json.loads((out / "evals.json").read_text()) if e["agent"] == "ppo"][-1]
    again = main(["--policy", str(out / "checkpoint"), "--episodes", "2", "--seed", "0",
                  "--out", str(tmp_path / "ev2")])
    assert again == 0
    res2 = json.loads((tmp_path / "ev2" / "results.json").read_text())
    assert res2["meta"]["deterministic"] is False  # read from the run's config.yaml (eval.deterministic)
    assert res2["results"]["run"]["summary"]["spl"]["mean"] == pytest.approx(final["spl"]["mean"])
    assert res2["results"]["run"]["summary"]["return"]["mean"] == pytest.approx(final["return"]["mean"])


@pytest.mark.slow
def test_loaded_policy_acts_like_its_module(rllib_run):
    agent = RLlibPolicy.load(rllib_run / "checkpoint")
    obs_space, _ = _space()
    rng = np.random.default_rng(0)
    obs = {k: rng.uniform(np.maximum(s.low, -1), np.minimum(s.high, 1), s.shape).astype(np.float32)
           for k, s in obs_space.spaces.items()}
    a, _ = agent.predict(obs, deterministic=True)
    with torch.no_grad():
        logits = agent.policy.forward_inference({"obs": {k: torch.as_tensor(v)[None] for k, v in obs.items()}})
    assert int(a) == int(logits["action_dist_inputs"].argmax())
    assert agent.observation_space == obs_space
