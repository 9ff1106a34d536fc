"""The frontier rule as a logit prior (agents/prior_policy.py) and evidence interrupts of options."""

from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from agents.options import OPT_EXPLORE, FrontierOptionTeacher, OptionEnv, OptionExecutor, OptionPolicyAgent
from agents.prior_policy import TeacherPriorPolicy, frontier_rule
from tests.test_options import SMALL, _env  # the same tiny room as the option tests
from vfe.config import ConfigError

REPO = Path(__file__).resolve().parents[1]


def test_frontier_rule_in_torch_is_the_teachers_rule():
    rng = np.random.default_rng(0)
    n, k = 300, 8
    mask = (rng.random((n, k)) < 0.5).astype(np.float32)
    belief = np.round(rng.random((n, k)), 1).astype(np.float32)  # rounded: ties happen, as argmax's first
    belief[:40] = 0.5  # exactly the threshold: not above it
    obs = {"landmark_mask": mask, "landmark_target": belief, "target": np.zeros((n, 10), np.float32),
           "landmark_position": np.zeros((n, k, 2), np.float32)}
    want = FrontierOptionTeacher(belief_threshold=0.5).predict(obs)[0]
    got = frontier_rule({key: torch.as_tensor(v) for key, v in obs.items()}, 0.5).numpy()
    assert (got == want).all()
    assert (got[:40] == OPT_EXPLORE).all() and (got != OPT_EXPLORE).any()


def test_untrained_prior_policy_decides_as_the_rule_and_reloads(tiny_checkpoint, tmp_path):
    from stable_baselines3 import PPO

    from agents.extractors import LandmarkSetExtractor
    from agents.rollout import load_policy, run_episode

    env = OptionEnv(_env(tiny_checkpoint), max_option_steps=4, interrupt_delta=0.1)
    try:
        model = PPO(TeacherPriorPolicy, env, seed=0, n_steps=8, batch_size=8, n_epochs=1,
                    policy_kwargs={"features_extractor_class": LandmarkSetExtractor, "prior_logit": 6.0})
        teacher = FrontierOptionTeacher()
        obs, _ = env.reset(seed=4)
        decisions = []
        for _ in range(12):
            a = int(model.predict(obs, deterministic=True)[0])
            assert a == int(teacher.predict(obs)[0])
            decisions.append(a)
            obs, _, term, trunc, _ = env.step(a)
            if term or trunc:
                obs, _ = env.reset(seed=5)
        # the prior dominates sampling too: e^6 : 5 against the other options of 2 slots
        probs = model.policy.get_distribution(model.policy.obs_to_tensor(obs)[0]).distribution.probs[0]
        assert float(probs.max().detach()) > 0.95
        model.learn(16)  # PPO's update path (evaluate_actions) runs with the prior
        model.save(tmp_path / "model.zip")
        loaded = PPO.load(tmp_path / "model.zip")
        assert isinstance(loaded.policy, TeacherPriorPolicy) and loaded.policy.prior_logit == 6.0
        o_t = model.policy.obs_to_tensor(obs)[0]
        with torch.no_grad():
            assert torch.allclose(model.policy.get_distribution(o_t).distribution.logits,
                                  loaded.policy.get_distribution(o_t).distribution.logits)
        env_cfg = {**SMALL, "checkpoint": str(tiny_checkpoint)}
        (tmp_path / "config.yaml").write_text(yaml.safe_dump(
            {"env": env_cfg, "options": {"max_option_steps": 4, "interrupt_delta": 0.1}}))
        agent = load_policy(tmp_path / "model.zip")
        assert isinstance(agent, OptionPolicyAgent) and agent.executor.interrupt_delta == 0.1
        ep = run_episode(agent, env.env, seed=2)
        assert 1 <= ep["episode_length"] <= 40
    finally:
        env.close()
    with pytest.raises(ValueError, match="options"):
        PPO(TeacherPriorPolicy, _env(tiny_checkpoint), policy_kwargs={"features_extractor_class": LandmarkSetExtractor})


@pytest.mark.parametrize("shared", [True, False])
def test_prior_is_on_every_path_and_survives_reload(tiny_checkpoint, tmp_path, shared):
    """forward (rollouts), evaluate_actions (PPO's update) and get_distribution (predict) give the same
    log-probabilities, all with the prior; a non-default threshold and a separate actor extractor
    survive PPO.load."""
    from stable_baselines3 import PPO

    from agents.extractors import LandmarkSetExtractor

    env = OptionEnv(_env(tiny_checkpoint), max_option_steps=4)
    try:
        model = PPO(TeacherPriorPolicy, env, seed=0, policy_kwargs={
            "features_extractor_class": LandmarkSetExtractor, "prior_logit": 4.0, "belief_threshold": 0.05,
            "share_features_extractor": shared})
        obs, _ = env.reset(seed=2)
        for _ in range(3):  # a few steps, so that landmarks are in the map
            obs, *_ = env.step(OPT_EXPLORE)
        model.save(tmp_path / "m.zip")
        loaded = PPO.load(tmp_path / "m.zip")
        assert loaded.policy.belief_threshold == 0.05 and loaded.policy.share_features_extractor == shared
        for m in (model, loaded):
            pol = m.policy
            ot = pol.obs_to_tensor(obs)[0]
            with torch.no_grad():
                actions, _, logp_fwd = pol.forward(ot, deterministic=True)
                _, logp_eval, _ = pol.evaluate_actions(ot, actions)
                logp_dist = pol.get_distribution(ot).log_prob(actions)
                rule = frontier_rule(ot, 0.05)
            assert torch.allclose(logp_fwd, logp_eval) and torch.allclose(logp_fwd, logp_dist)
            assert int(actions[0]) == int(rule[0])  # the untrained head: argmax is the rule
            assert float(logp_fwd.exp()[0]) > 0.5  # e^4 : 17 others
    finally:
        env.close()


def _evidence(o):
    valid = o["landmark_mask"] > 0.5
    return int(valid.sum()), float(o["landmark_target"][valid].max()) if valid.any() else 0.0


def test_options_end_on_new_evidence(tiny_checkpoint):
    """With interrupt_delta, an option that ends early (before its budget, episode still running) ends
    on a new landmark, a belief change of at least the delta or a threshold crossing; without it,
    EXPLORE always runs its full budget."""
    with pytest.raises(ConfigError, match="interrupt_delta"):
        OptionExecutor(interrupt_delta=0.0)
    for delta in (None, 0.05):
        env = OptionEnv(_env(tiny_checkpoint, max_steps=80), max_option_steps=10, interrupt_delta=delta)
        try:
            early = 0
            for seed in (1, 2):
                obs, _ = env.reset(seed=seed)
                while True:
                    before = _evidence(obs)
                    obs, _, term, trunc, info = env.step(OPT_EXPLORE)
                    if term or trunc:
                        break
                    if info["option_steps"] < 10:
                        early += 1
                        assert delta is not None
                        (n0, b0), (n1, b1) = before, _evidence(obs)
                        assert n1 > n0 or abs(b1 - b0) >= delta or (b0 > 0.5) != (b1 > 0.5)
            assert (early > 0) == (delta is not None)
        finally:
            env.close()


@pytest.mark.parametrize("override, match", [
    ("policy.teacher_prior.bogus=1", "teacher_prior keys"),
    ("policy.teacher_prior.prior_logit=-1", "prior_logit"),
    ("options.interrupt_delta=-0.1", "interrupt_delta"),
    ("options=null", "prior over options"),
    ("policy.teacher_prior.belief_threshold=0.3", "differs from options.belief_threshold"),
    ("policy.teacher_prior.prior_logit=true", "prior_logit"),
    ("policy.teacher_prior.pointer=1", "pointer must be true or false"),
    ("policy.teacher_prior.pointer=true policy.extractor.slot_codes=0", "slot_codes"),
    ("policy.teacher_prior.pointer=true policy.extractor.slot_codes=null", "slot_codes"),
])
def test_teacher_prior_config_is_checked(override, match):
    from agents.train_ppo import load_config

    path = REPO / "configs/ppo/multiroom_prior.yaml"
    cfg = load_config(path)
    assert cfg["policy"]["teacher_prior"]["prior_logit"] > 0 and cfg["options"]["interrupt_delta"] > 0
    assert int(cfg["bc"]["episodes"]) == 0
    with pytest.raises(ConfigError, match=match):
        load_config(path, override.split())


@pytest.mark.parametrize("prior_logit", [6.0, 0.0])
def test_option_deviations_counts_the_decisions_that_leave_the_rule(tiny_checkpoint, tmp_path, capsys,
                                                                    prior_logit):
    """``scripts/option_deviations.py`` on a saved run: the argmax leaves the rule exactly where the
    learned head's margin exceeds β (``above_prior == deviations``). With β = 6 an untrained head never
    leaves it; with β = 0 its random logits do."""
    import importlib.util
    import json

    from stable_baselines3 import PPO

    from agents.extractors import LandmarkSetExtractor

    opts = {"max_option_steps": 4, "interrupt_delta": 0.1}
    env = OptionEnv(_env(tiny_checkpoint), **opts)
    try:
        model = PPO(TeacherPriorPolicy, env, seed=0, n_steps=8, batch_size=8, n_epochs=1,
                    policy_kwargs={"features_extractor_class": LandmarkSetExtractor, "prior_logit": prior_logit})
        model.save(tmp_path / "model.zip")
    finally:
        env.close()
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(
        {"env": {**SMALL, "checkpoint": str(tiny_checkpoint)}, "options": opts}))
    path = Path(__file__).resolve().parents[1] / "scripts" / "option_deviations.py"
    spec = importlib.util.spec_from_file_location("option_deviations", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    with torch.no_grad():
        assert script.main(["--policy", str(tmp_path / "model.zip"), "--episodes", "2", "--seed", "3"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["decisions"] >= 2 and out["prior_logit"] == prior_logit
    assert out["learned_margin"]["above_prior"] == out["deviations"]
    assert sum(out["by_kind"].values()) == out["deviations"]
    if prior_logit > 0:
        assert out["deviations"] == 0
    else:
        assert out["deviations"] > 0
    with pytest.raises(SystemExit):
        script.main(["--policy", str(tmp_path / "model.zip"), "--episodes", "0"])


@pytest.mark.parametrize("shared", [True, False])
def test_pointer_head_is_the_rule_untrained_equivariant_and_reloads(tiny_checkpoint, tmp_path, shared):
    """The pointer head (one scorer shared by the slots): untrained, its logits are near 0 and its
    argmax is the rule; permuting the landmark slots permutes the APPROACH / VIEW logits the same way
    and leaves STOP, EXPLORE and the value alone; the three entry points agree; PPO's update path runs;
    it survives PPO.load; strip_residual makes it the rule again; without slot codes it is refused."""
    from stable_baselines3 import PPO

    from agents.extractors import LandmarkSetExtractor
    from agents.prior_policy import PointerHead, strip_residual

    env = OptionEnv(_env(tiny_checkpoint), max_option_steps=4)
    try:
        kw = {"features_extractor_class": LandmarkSetExtractor, "features_extractor_kwargs": {"slot_codes": 4},
              "prior_logit": 4.0, "belief_threshold": 0.05, "pointer": True, "share_features_extractor": shared}
        model = PPO(TeacherPriorPolicy, env, seed=0, n_steps=8, batch_size=8, n_epochs=1, policy_kwargs=kw)
        pol = model.policy
        assert isinstance(pol.action_net, PointerHead)
        opt_params = {id(p) for g in pol.optimizer.param_groups for p in g["params"]}
        assert opt_params == {id(p) for p in pol.parameters()}  # the optimizer trains the new head, nothing else
        obs, _ = env.reset(seed=2)
        for _ in range(3):
            obs, *_ = env.step(OPT_EXPLORE)
        ot = pol.obs_to_tensor(obs)[0]
        g = torch.Generator().manual_seed(0)
        k = ot["landmark_mask"].shape[1]
        # a batch of full maps of distinct landmarks
        full = {key: (torch.rand((16, *v.shape[1:]), generator=g) if key.startswith("landmark_")
                      else v.expand(16, *v.shape[1:]).clone()) for key, v in ot.items()}
        full["landmark_mask"] = torch.ones(16, k)
        full["landmark_logbelief"] = -3.0 * full["landmark_logbelief"]

        def head(o):  # the learned head's raw logits (before the prior and the softmax), and the value
            latent_pi, latent_vf, codes = pol._latents(o)
            return pol.head_logits(latent_pi, codes), pol.value_net(latent_vf)

        with torch.no_grad():
            assert float(head(full)[0].abs().max()) < 0.05  # the 0.01 output gain: the untrained policy is the rule
            assert (pol.forward(full, deterministic=True)[0] == frontier_rule(full, 0.05)).all()
            for p in pol.action_net.parameters():  # weights of a trained size, so that the checks below bite
                p.copy_(torch.randn(p.shape, generator=g))
            perm = torch.randperm(k, generator=g)
            permuted = {key: (v[:, perm] if key.startswith("landmark_") else v) for key, v in full.items()}
            (a, va), (b, vb) = head(full), head(permuted)
            assert float(a[:, 2:2 + k].std()) > 1e-3  # the slots do get different scores
            assert torch.allclose(a[:, :2], b[:, :2], atol=1e-5)  # STOP, EXPLORE: slot order does not matter
            assert torch.allclose(a[:, 2:2 + k][:, perm], b[:, 2:2 + k], atol=1e-5)  # APPROACH follows its slot
            assert torch.allclose(a[:, 2 + k:][:, perm], b[:, 2 + k:], atol=1e-5)  # VIEW too
            assert torch.allclose(va, vb, atol=1e-5) and torch.allclose(va, pol.predict_values(full), atol=1e-6)
            actions, _, logp_fwd = pol.forward(full)
            _, logp_eval, _ = pol.evaluate_actions(full, actions)
            assert torch.allclose(logp_fwd, logp_eval, atol=1e-6)
            assert torch.allclose(logp_fwd, pol.get_distribution(full).log_prob(actions), atol=1e-6)
        model.learn(16)
        model.save(tmp_path / "p.zip")
        loaded = PPO.load(tmp_path / "p.zip")
        assert loaded.policy.pointer and isinstance(loaded.policy.action_net, PointerHead)
        with torch.no_grad():
            assert torch.allclose(model.policy.get_distribution(full).distribution.logits,
                                  loaded.policy.get_distribution(full).distribution.logits)
        strip_residual(loaded)
        with torch.no_grad():
            logits = loaded.policy.get_distribution(full).distribution.logits
        assert (logits.argmax(1) == frontier_rule(full, 0.05)).all()
        with pytest.raises(ValueError, match="slot_codes"):
            PPO(TeacherPriorPolicy, env, policy_kwargs={**kw, "features_extractor_kwargs": {}})
    finally:
        env.close()


def test_resume_refuses_a_config_whose_teacher_prior_differs(tiny_checkpoint):
    """--resume keeps the checkpoint's policy: a teacher_prior override (β, pointer) that it would
    silently ignore is refused, naming both values; the run's own settings pass."""
    from stable_baselines3 import PPO

    from agents.extractors import LandmarkSetExtractor
    from agents.train_ppo import check_resumed_policy

    env = OptionEnv(_env(tiny_checkpoint), max_option_steps=4)
    try:
        model = PPO(TeacherPriorPolicy, env, seed=0, n_steps=8, batch_size=8, policy_kwargs={
            "features_extractor_class": LandmarkSetExtractor, "features_extractor_kwargs": {"slot_codes": 4},
            "prior_logit": 4.0, "pointer": True})
        own = {"policy": {"teacher_prior": {"prior_logit": 4.0, "belief_threshold": 0.5, "pointer": True}}}
        check_resumed_policy(model.policy, own, "ckpt.zip")
        with pytest.raises(ConfigError, match=r"prior_logit=4.0.*asks prior_logit=3.0"):
            check_resumed_policy(model.policy, {"policy": {"teacher_prior": {"prior_logit": 3.0, "pointer": True}}},
                                 "ckpt.zip")
        with pytest.raises(ConfigError, match="pointer=True.*asks pointer=False"):
            check_resumed_policy(model.policy, {"policy": {"teacher_prior": {"prior_logit": 4.0}}}, "ckpt.zip")
        with pytest.raises(ConfigError, match="has no policy.teacher_prior"):
            check_resumed_policy(model.policy, {"policy": {}}, "ckpt.zip")
    finally:
        env.close()
