"""Named task configurations: env keyword arguments stored as YAML in ``configs/tasks/``.

>>> import gymnasium as gym, vfe_env
>>> env = gym.make("VFEObjectSearch-v0", **vfe_env.load_task("multiroom"))

``load_task(name)`` reads ``configs/tasks/<name>.yaml`` (or any YAML path), turns lists into the
tuples :class:`vfe_env.EnvConfig` expects and validates every key and value by building an
``EnvConfig`` from it, so a typo fails here with the file's name rather than at ``gym.make``.
"""

from __future__ import annotations

from pathlib import Path

#: where the named task configurations live (the repository's ``configs/tasks``)
TASKS_DIR = Path(__file__).resolve().parent.parent / "configs" / "tasks"
#: EnvConfig fields that are tuples (YAML and JSON give lists)
TUPLE_KEYS = ("room_size", "depth_obs_size", "classes", "room_grid")


def normalise_env_kwargs(kw: dict) -> dict:
    """A copy of env kwargs with the lists of YAML / JSON turned into the tuples :class:`EnvConfig`
    holds (top-level tuple fields, and list values inside the ``robot`` / ``mapper`` dicts)."""
    kw = dict(kw)
    for k in TUPLE_KEYS:
        if isinstance(kw.get(k), list):
            kw[k] = tuple(kw[k])
    for k in ("robot", "mapper"):
        if isinstance(kw.get(k), dict):
            kw[k] = {a: tuple(b) if isinstance(b, list) else b for a, b in kw[k].items()}
    return kw


def task_names() -> list[str]:
    """The names of the task configurations in :data:`TASKS_DIR`."""
    return sorted(p.stem for p in TASKS_DIR.glob("*.yaml"))


def load_task(name_or_path: str | Path, **overrides) -> dict:
    """Env kwargs of a task: ``name_or_path`` is a name in :data:`TASKS_DIR` (``"multiroom"``) or a
    YAML file; ``overrides`` replace its keys (e.g. ``features="oracle"``, ``split="eval"``).

    Raises FileNotFoundError naming the valid task names, or ValueError naming the file and the bad key.
    """
    from vfe_env.env import EnvConfig

    path = Path(name_or_path)
    if path.suffix not in (".yaml", ".yml"):
        path = TASKS_DIR / f"{name_or_path}.yaml"
    if not path.is_file():
        raise FileNotFoundError(f"task {str(name_or_path)!r}: no file {path} (named tasks: {task_names()})")
    from vfe.config import ConfigError, load_yaml

    try:
        data = load_yaml(path) or {}  # YAML 1.2 numbers, as every config of the project
    except ConfigError as err:
        raise ValueError(f"task file {path}: {err}") from None
    if not isinstance(data, dict):
        raise ValueError(f"task file {path}: expected a mapping of VFEObjectSearch-v0 arguments, "
                         f"got {type(data).__name__}")
    kw = normalise_env_kwargs({**data, **overrides})
    unknown = sorted(set(kw) - set(EnvConfig.__dataclass_fields__))
    if unknown:
        raise ValueError(f"task file {path}: unknown keys {unknown}; valid: {sorted(EnvConfig.__dataclass_fields__)}")
    try:
        EnvConfig(**kw)
    except (ValueError, TypeError) as err:
        raise ValueError(f"task file {path}: {err}") from None
    return kw
