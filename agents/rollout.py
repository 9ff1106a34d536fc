"""Rollouts in ``VFEObjectSearch-v0``: the env factory, agents (baselines or SB3 policy files, checked
before any episode), seeded episodes with their metrics, several agents on the same episodes, and
a recorded episode (mp4 or GIF).

Every agent plays the same N episodes: episode i is ``reset(seed=seed + i)`` of a fresh-seeded env,
so rooms, targets and start poses are identical across agents. A stochastic policy's sampled actions
are seeded per episode, so every result is reproducible.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import time
from pathlib import Path

import gymnasium as gym
import numpy as np

import vfe_env  # registers the env id
from agents.baselines import BASELINES
from agents.stats import summarise
from vfe.config import load_yaml

#: the env id for vector envs: "module:id" makes each (spawned) worker import vfe_env, which registers it
ENV_ENTRY = "vfe_env:VFEObjectSearch-v0"


# -- env ---------------------------------------------------------------------------------------------
def env_kwargs(cfg_env: dict | None = None, split: str = "eval", **overrides) -> dict:
    """Env kwargs from a config's ``env`` section plus overrides (None values dropped), split forced."""
    from vfe_env.tasks import normalise_env_kwargs

    kw = normalise_env_kwargs({**(cfg_env or {}), **{k: v for k, v in overrides.items() if v is not None}})
    kw["split"] = split
    return kw


def make_env(kwargs: dict, render_mode: str | None = None) -> gym.Env:
    """One ``VFEObjectSearch-v0`` with ``kwargs`` (e.g. from :func:`env_kwargs`)."""
    return gym.make(vfe_env.ENV_ID, render_mode=render_mode, **kwargs)


# -- agents ------------------------------------------------------------------------------------------
class PolicyFileError(ValueError):
    """A policy file is missing, unreadable or not a model of this env; the message names the file."""


def load_policy(path: str | os.PathLike, device: str = "cpu"):
    """An SB3 PPO model from ``path`` (a ``model.zip`` written by train_ppo.py), with errors that name
    the file: missing (SB3 would look for ``model.zip.zip``), not a zip or truncated (SB3 says
    ``AssertionError: No data found``), or its spaces not those of VFEObjectSearch-v0 (checked here
    against :data:`EXPECTED_ACTION_SPACE` and a Dict observation; the shapes are checked against the
    env in :func:`check_observation_space`)."""
    import zipfile

    from stable_baselines3 import PPO

    path = Path(path)
    expected = "an SB3 PPO model.zip written by agents/train_ppo.py"
    if not path.is_file():
        raise FileNotFoundError(f"policy {str(path)!r}: no such file (expected {expected})")
    try:
        with zipfile.ZipFile(path) as zf:
            names = set(zf.namelist())
            bad = zf.testzip()
    except (zipfile.BadZipFile, OSError, EOFError) as err:
        raise PolicyFileError(f"policy {str(path)!r} is not a readable zip (truncated or corrupt? {err}); "
                              f"expected {expected}") from None
    if bad is not None:
        raise PolicyFileError(f"policy {str(path)!r}: member {bad!r} fails its CRC check (corrupt file); "
                              f"expected {expected}")
    missing = {"data", "policy.pth"} - names
    if missing:
        # a truncated SB3 zip can still open: Python finds the end record of the torch zip nested inside
        raise PolicyFileError(f"policy {str(path)!r} lacks the members {sorted(missing)}: truncated, corrupt or not an "
                              f"SB3 model (expected {expected})")
    try:
        model = PPO.load(str(path), device=device)
    except Exception as err:  # SB3 raises assorted errors (AssertionError, KeyError, pickle errors)
        raise PolicyFileError(f"policy {str(path)!r} could not be loaded by stable_baselines3.PPO "
                              f"({type(err).__name__}: {err}); expected {expected}") from err
    run_cfg = run_config_of(path)
    if run_cfg.get("options") is not None:  # a decision-level policy of agents/options.py: a planner acts
        return _option_agent(path, model, run_cfg)
    check_policy_spaces(path, model)
    return model


def _option_agent(path, model, run_cfg: dict):
    """The :class:`agents.options.OptionPolicyAgent` of a policy trained on option decisions (its run's
    ``config.yaml`` has an ``options`` section), with the executor of that run's settings."""
    from agents.options import OptionExecutor, OptionPolicyAgent, n_options

    obs = getattr(model, "observation_space", None)
    if not isinstance(obs, gym.spaces.Dict) or "landmark_mask" not in obs.spaces:
        raise PolicyFileError(f"policy {str(path)!r} observes {obs}, VFEObjectSearch-v0 gives a Dict with "
                              f"'landmark_mask', ...: is it a policy of another env?")
    k = int(obs["landmark_mask"].shape[0])
    if model.action_space != gym.spaces.Discrete(n_options(k)):
        raise PolicyFileError(f"policy {str(path)!r} acts in {model.action_space}; its run config has an "
                              f"'options' section, so it should pick one of {n_options(k)} options ({k} slots)")
    robot = (run_cfg.get("env") or {}).get("robot")
    return OptionPolicyAgent(model, OptionExecutor(n_slots=k, robot=robot, **run_cfg["options"]),
                             obs_keys=tuple(obs.spaces))


#: the action space of VFEObjectSearch-v0 (STOP, MOVE_FORWARD, TURN_LEFT, TURN_RIGHT)
EXPECTED_ACTION_SPACE = gym.spaces.Discrete(4)


def check_policy_spaces(path, model) -> None:
    """Refuse, naming the file, a policy whose action space is not ``Discrete(4)`` or whose
    observation space is not a Dict with the env's keys (e.g. a CartPole policy), before any episode."""
    act = getattr(model, "action_space", None)
    obs = getattr(model, "observation_space", None)
    if act != EXPECTED_ACTION_SPACE:
        raise PolicyFileError(f"policy {str(path)!r} acts in {act}, VFEObjectSearch-v0 expects "
                              f"{EXPECTED_ACTION_SPACE}: is it a policy of another env?")
    keys = {"target", "landmark_position", "landmark_mask"}
    if not isinstance(obs, gym.spaces.Dict) or not keys <= set(obs.spaces):
        raise PolicyFileError(f"policy {str(path)!r} observes {obs}, VFEObjectSearch-v0 gives a Dict with keys "
                              f"'target', 'landmark_position', 'landmark_mask', ...: is it a policy of another env?")


def run_config_of(policy_path: str | os.PathLike) -> dict:
    """The ``config.yaml`` written by train_ppo.py beside a model (or in its parent folder), or {}."""
    p = Path(policy_path).resolve()
    for d in (p.parent, p.parent.parent):
        if (d / "config.yaml").is_file():
            return load_yaml(d / "config.yaml") or {}
    return {}


def make_agent(spec: str, seed: int = 0, **baseline_kwargs):
    """'random' | 'heuristic' | a path to an SB3 model.zip | an RLlib checkpoint folder -> an object
    with ``predict``. ``baseline_kwargs`` go to a baseline's constructor (e.g. ``belief_threshold`` of
    ``frontier``); a keyword it does not take is a ConfigError naming the baseline and the keyword."""
    if spec in BASELINES:
        if baseline_kwargs:
            from vfe.config import ConfigError, check_kwargs, signature_keys

            # a factory that passes its keywords on names the class they are checked against (``builds``)
            target = getattr(BASELINES[spec], "builds", BASELINES[spec])
            if signature_keys(target, exclude=("seed",)) == frozenset():
                raise ConfigError(f"--baseline-option {sorted(baseline_kwargs)[0]}: baseline {spec!r} takes no options")
            check_kwargs(f"--baseline-option {spec}", baseline_kwargs, target, exclude=("seed",))
        return BASELINES[spec](seed=seed, **baseline_kwargs)
    if baseline_kwargs:
        from vfe.config import ConfigError

        raise ConfigError(f"baseline options {sorted(baseline_kwargs)} were given for {spec!r}, which is not a "
                          f"baseline")
    if Path(spec).is_dir():
        return load_rllib_policy(spec)
    return load_policy(spec)


# -- RLlib checkpoints (the optional ``scale`` extra; see agents/train_rllib.py) ---------------------
def load_rllib_policy(path: str | os.PathLike):
    """The policy of an RLlib checkpoint folder written by agents/train_rllib.py, with SB3's
    ``predict`` (:class:`agents.rllib_model.RLlibPolicy`); a folder RLlib did not write, or RLlib
    not installed, is a :class:`PolicyFileError` naming the folder."""
    from agents.rllib_model import HAVE_RLLIB, RLlibPolicy, is_rllib_checkpoint

    if not is_rllib_checkpoint(path):
        raise PolicyFileError(f"policy {str(path)!r} is a folder but not an RLlib checkpoint (no "
                              f"rllib_checkpoint.json with learner_group/, nor an RLModule folder); expected an "
                              f"SB3 model.zip or a checkpoint folder written by agents/train_rllib.py")
    if not HAVE_RLLIB:
        raise PolicyFileError(f"policy {str(path)!r} is an RLlib checkpoint, but Ray RLlib is not installed "
                              f"(pip install -e \".[scale]\")")
    return RLlibPolicy.load(path)


def _reset_agent(agent, seed: int) -> None:
    """Reseed a baseline's own RNG and state at an episode start (SB3 policies have no ``reset``)."""
    if hasattr(agent, "reset") and not hasattr(agent, "policy"):
        agent.reset(seed=seed)


# -- episodes ----------------------------------------------------------------------------------------
def run_episode(agent, env: gym.Env, seed: int, deterministic: bool = True, on_step=None) -> dict:
    """One episode from ``reset(seed=seed)``; returns the per-episode metrics.

    A stochastic SB3 policy samples from torch's global generator: it is seeded with ``seed`` inside
    ``torch.random.fork_rng`` so the episode is reproducible and the caller's RNG state is untouched.
    """
    if deterministic or not hasattr(getattr(agent, "decider", agent), "policy"):  # decider: an option policy
        return _play(agent, env, seed, deterministic, on_step)
    import torch

    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return _play(agent, env, seed, deterministic, on_step)


def policy_obs_keys(agent) -> tuple | None:
    """The observation keys an SB3 policy was trained on (None for the baselines): a policy saved
    before the env gained a key (e.g. ``last_action``) gets the observation without it."""
    space = getattr(agent, "observation_space", None)
    if isinstance(space, gym.spaces.Dict) and hasattr(agent, "policy"):
        return tuple(space.spaces)
    return None


def _play(agent, env: gym.Env, seed: int, deterministic: bool, on_step) -> dict:
    _reset_agent(agent, seed)
    keys = policy_obs_keys(agent)
    if keys is not None and not set(keys) <= set(env.observation_space.spaces):
        raise ValueError(f"the policy needs observation keys {sorted(set(keys) - set(env.observation_space.spaces))} "
                         f"that this env does not provide "
                         f"(check include_depth / include_action_history / include_time)")
    obs, info = env.reset(seed=seed)
    start, ret, length = True, 0.0, 0
    while True:
        o = obs if keys is None else {k: obs[k] for k in keys}
        action, _ = agent.predict(o, episode_start=np.array([start]), deterministic=deterministic)
        obs, r, term, trunc, info = env.step(int(np.asarray(action).reshape(-1)[0]))
        ret += float(r)
        length += 1
        start = False
        if on_step is not None:
            on_step()
        if term or trunc:
            break
    length = int(info.get("env_steps", length))  # agents.options.OptionEnv: env steps, not decisions
    return {"seed": int(seed), "success": float(info["is_success"]), "spl": float(info["spl"]),
            "soft_spl": float(info["soft_spl"]), "distance_to_goal": float(info["distance_to_goal"]),
            "episode_length": float(length), "return": ret, "target_class": info["target_class"],
            "geodesic_start_distance": float(info["geodesic_start_distance"]),
            "stopped": bool(term)}  # the episode ended by STOP (else by the step budget)


def frontier_rollouts(worker, env_kw: dict, seeds, workers: int = 1, agent_kw: dict | None = None) -> list:
    """Play the frontier baseline (:class:`agents.frontier.FrontierAgent`) on the episodes ``seeds`` of the
    env ``env_kw``, split over ``workers`` spawned processes (SB3's and the env's own start method):
    each process builds one env and calls ``worker(env, play)``, where ``play(on_step)`` plays the
    process's episodes in seed order with :func:`run_episode` (``on_step()`` after every env step) and
    returns their metrics.
    ``worker`` (a module-level function, so it pickles) reads what it needs from ``env.unwrapped`` in
    ``on_step`` and returns it; the results come back in seed order, one per process. For analysis
    scripts that need the env's ground truth (scripts/fit_size_likelihood.py, scripts/belief_calibration.py,
    scripts/timeout_study.py). ``agent_kw``: keyword arguments of the agent (e.g. ``relaxed_inflation``)."""
    seeds = [int(s) for s in seeds]
    if not seeds or int(workers) < 1:
        raise ValueError(f"frontier_rollouts needs seeds and workers >= 1, got {len(seeds)} seeds, {workers} workers")
    jobs = [(worker, env_kw, [int(s) for s in c], dict(agent_kw or {}))
            for c in np.array_split(seeds, min(int(workers), len(seeds)))]
    if len(jobs) == 1:
        return [_frontier_chunk(jobs[0])]
    import multiprocessing as mp

    with mp.get_context("spawn").Pool(len(jobs)) as pool:
        return pool.map(_frontier_chunk, jobs)


def _frontier_chunk(job):
    from agents.frontier import FrontierAgent

    worker, env_kw, seeds, agent_kw = job
    env = make_env(env_kw)
    agent = FrontierAgent(robot=env_kw.get("robot"), **agent_kw)
    try:
        def play(on_step=None):
            return [run_episode(agent, env, seed, on_step=on_step) for seed in seeds]

        play.agent = agent  # for workers that read the agent's own counters (fit_verifier's vetoes)
        play.seeds = seeds  # for workers that play the episodes themselves (fit_frontier_value's recorder)
        return worker(env, play)
    finally:
        env.close()


def landmark_classes(env, radius: float) -> np.ndarray:
    """(n_landmarks,) class id of the nearest object (ground truth, ``env.unwrapped.room``) of each
    landmark of ``env``'s mapper, or -1 where none lies within ``radius`` m: the env's own
    ``world_from_map`` takes the mapper's start-frame positions to the world. For analysis scripts."""
    u = env.unwrapped
    lms = list(u.mapper.landmarks)
    if not lms or not u.room.objects:
        return np.full(len(lms), -1, np.int64)
    opos = np.array([o.position for o in u.room.objects], dtype=np.float64)
    world = u.world_from_map(np.array([lm.position for lm in lms], dtype=np.float64))
    d = np.linalg.norm(world[:, None, :] - opos[None, :, :], axis=2)      # (landmarks, objects)
    k = d.argmin(axis=1)
    cls = np.array([int(u.room.objects[int(j)].class_id) for j in k], np.int64)
    return np.where(d[np.arange(len(lms)), k] < radius, cls, -1)


def labelled_landmarks(env, radius: float) -> list[tuple]:
    """(landmark, class id of its nearest object) for each landmark of ``env``'s mapper whose nearest
    object lies within ``radius`` m (:func:`landmark_classes`). For the analysis scripts of
    :func:`frontier_rollouts`."""
    lms = list(env.unwrapped.mapper.landmarks)
    return [(lm, int(c)) for lm, c in zip(lms, landmark_classes(env, radius)) if c >= 0]


def episode_seeds(n: int, seed: int) -> list[int]:
    """The reset seeds of ``n`` evaluation episodes starting at ``seed``."""
    return [int(seed) + i for i in range(n)]


def evaluate_agent(agent, env: gym.Env, seeds: list[int], deterministic: bool = True) -> list[dict]:
    """The metrics of one episode per seed (:func:`run_episode`)."""
    return [run_episode(agent, env, s, deterministic) for s in seeds]


def check_observation_space(name: str, agent, env: gym.Env) -> None:
    """A clear error when a policy was trained on observations of other shapes than ``env`` gives
    (other features, slots or camera), or acts in another action space, instead of SB3's shape
    error deep inside ``predict``."""
    options = hasattr(agent, "decider")  # agents.options.OptionPolicyAgent: its decider picks options
    if options:
        agent = agent.decider
    space = getattr(agent, "observation_space", None)
    if space is None or not hasattr(agent, "policy"):
        return
    env_space = env.observation_space
    if not options and getattr(agent, "action_space", env.action_space) != env.action_space:
        raise ValueError(f"policy {name!r} acts in {agent.action_space}, this env in {env.action_space}")
    if not hasattr(space, "spaces"):
        raise ValueError(f"policy {name!r} observes {space}, this env gives a Dict {sorted(env_space.spaces)}")
    for k, sub in space.spaces.items():
        if k not in env_space.spaces:
            raise ValueError(f"policy {name!r}: its observation {k!r} is not in this env's observations "
                             f"{sorted(env_space.spaces)}")
        if tuple(env_space[k].shape) != tuple(sub.shape):
            raise ValueError(f"policy {name!r}: observation {k!r} has shape {tuple(env_space[k].shape)} in this "
                             f"env but {tuple(sub.shape)} in training: was it trained with other env settings "
                             f"(features, n_slots, camera)? Give it its run's config.yaml beside model.zip, and "
                             f"check that no --env / --task value changes those keys")


def evaluate_agents(agents: dict, kwargs: dict, episodes: int, seed: int, deterministic: bool = True,
                    agent_kwargs: dict | None = None) -> dict:
    """{name: agent} -> {name: {"summary": ..., "episodes": [...]}} on the same seeded episodes.

    ``agent_kwargs`` ({name: env kwargs}) gives an agent an env of its own, e.g. a policy trained
    with ``features="geometry"`` next to ``"vfe"`` ones: the seeds fix rooms, objects, targets and
    starts whatever the features, so the episodes are still the same; the others use ``kwargs``."""
    seeds = episode_seeds(episodes, seed)
    envs: dict[str, gym.Env] = {}
    results = {}
    try:
        for name, agent in agents.items():
            kw = (agent_kwargs or {}).get(name, kwargs)
            key = json.dumps(kw, sort_keys=True, default=str)
            if key not in envs:
                envs[key] = make_env(kw)
            check_observation_space(name, agent, envs[key])
            t0 = time.perf_counter()
            eps = evaluate_agent(agent, envs[key], seeds, deterministic)
            results[name] = {"summary": summarise(eps), "episodes": eps,
                             "wall_s": round(time.perf_counter() - t0, 2)}
    finally:
        for env in envs.values():
            env.close()
    return results


# -- video -------------------------------------------------------------------------------------------
def record_video(agent, kwargs: dict, seed: int, path: str | os.PathLike, deterministic: bool = True) -> Path:
    """Record one episode; mp4 via RecordVideo (needs moviepy), else an animated GIF (imageio/PIL)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    env = make_env(kwargs, render_mode="rgb_array")
    try:
        from gymnasium.wrappers import RecordVideo

        folder = Path(tempfile.mkdtemp(dir=path.parent, prefix=".video.")) / "rec"  # RecordVideo creates it
        try:
            rec = RecordVideo(env, str(folder), episode_trigger=lambda e: e == 0, name_prefix="episode",
                              disable_logger=True)
        except gym.error.DependencyNotInstalled:  # moviepy missing: fall back to a GIF below
            shutil.rmtree(folder.parent, ignore_errors=True)
            rec = None
        if rec is not None:
            run_episode(agent, rec, seed, deterministic)
            rec.close()
            videos = sorted(folder.glob("*.mp4"))
            if videos:
                final = path.with_suffix(".mp4")
                os.replace(videos[0], final)
                shutil.rmtree(folder.parent, ignore_errors=True)
                return final
            shutil.rmtree(folder.parent, ignore_errors=True)
        # GIF fallback: RecordVideo writes through moviepy; without it we collect frames ourselves
        frames = [None]

        def grab():
            frames.append(env.render())

        run_episode(agent, env, seed, deterministic, on_step=grab)
        env.reset(seed=seed)
        frames[0] = env.render()  # the first frame is the start view of the same seeded episode
        final = path.with_suffix(".gif")
        fps = env.metadata.get("render_fps", 4)
        try:
            import imageio.v2 as imageio

            imageio.mimsave(final, frames, duration=1000.0 / fps, loop=0)
        except ImportError:
            from PIL import Image

            ims = [Image.fromarray(f) for f in frames]
            ims[0].save(final, save_all=True, append_images=ims[1:], duration=int(1000 / fps), loop=0)
        return final
    finally:
        env.close()


def oracle_goal_distance(env):
    """A function of map positions (n, 2) (the frame of the agent's map and ``obs["pose"]``) to the env's
    true geodesic distance (m) from there to the success region (``env.unwrapped._dist``; inf where the
    room's free space does not reach). Privileged: for analysis scripts and experts, never for agents."""
    u = env.unwrapped

    def distance(xy_map: np.ndarray) -> np.ndarray:
        world = u.world_from_map(np.asarray(xy_map, np.float64).reshape(-1, 2))
        return np.array([u._dist[u.room.to_cell(p)] for p in world], np.float64)

    return distance
