"""Checkpoint files of VFE training: one ``torch.save`` dict, written atomically.

Contents (all plain Python / tensors, so ``torch.load(weights_only=True)`` reads them):

==================  =========================================================================
key                 meaning
==================  =========================================================================
``format``          :data:`CHECKPOINT_FORMAT`
``model``           ``VFE.state_dict()``
``model_config``    ``VFEConfig.to_dict()``
``config``          the full training config (model, loss, train, data sections)
``optimizer``       optimizer state dict (training checkpoints only)
``epoch``, ``step`` epoch being trained / finished, global optimizer step
``batch_in_epoch``  batches of ``epoch`` already done (0 when the epoch finished)
``rng``             {"torch": CPU RNG state tensor}
``meta``            dataset summary: classes, grid, views, n_instances, n_translations, source
``metrics``         last logged metrics (e.g. validation MLE accuracy)
==================  =========================================================================
"""

from __future__ import annotations

import os
from pathlib import Path

import torch

from vfe.fileio import atomic_path
from vfe.model import VFE, VFEConfig

CHECKPOINT_FORMAT = "vfe-checkpoint-1"


class CheckpointError(ValueError):
    """A checkpoint file is unreadable, not a VFE checkpoint, or does not match what is expected."""


def save_checkpoint(path: str | os.PathLike, state: dict) -> Path:
    """Write ``state`` (a dict as in the module docstring; ``format`` is added) to ``path`` atomically:
    a temporary file in the same folder, then ``os.replace``."""
    path = Path(path)
    with atomic_path(path) as tmp:
        torch.save({"format": CHECKPOINT_FORMAT, **state}, tmp)
    return path


def load_checkpoint(path: str | os.PathLike, expected_model_config: dict | VFEConfig | None = None) -> dict:
    """Read a checkpoint; clear errors for a missing file (FileNotFoundError), an unreadable or foreign
    one, or a model config that differs from ``expected_model_config`` (:class:`CheckpointError`)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # pickle / zip / EOF errors of a truncated or foreign file
        raise CheckpointError(f"checkpoint {path} is not a readable torch checkpoint ({type(err).__name__}: "
                              f"{err})") from err
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        got = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise CheckpointError(f"checkpoint {path} has format {got!r}, expected {CHECKPOINT_FORMAT!r}")
    for key in ("model", "model_config"):
        if key not in state:
            raise CheckpointError(f"checkpoint {path} lacks {key!r}")
    if expected_model_config is not None:
        check_model_config(state["model_config"], expected_model_config, where=str(path))
    return state


def check_model_config(found: dict, expected: dict | VFEConfig, where: str) -> None:
    """Raise :class:`CheckpointError` naming every differing field of two model configs."""
    exp = expected.to_dict() if isinstance(expected, VFEConfig) else VFEConfig.from_dict(expected).to_dict()
    try:
        got = VFEConfig.from_dict(found).to_dict()
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"checkpoint {where}: invalid model_config: {err}") from err
    diff = {k: (got.get(k), exp.get(k)) for k in sorted(set(got) | set(exp)) if got.get(k) != exp.get(k)}
    if diff:
        lines = ", ".join(f"{k}: checkpoint {a!r} vs expected {b!r}" for k, (a, b) in diff.items())
        raise CheckpointError(f"checkpoint {where} was trained with a different model config ({lines})")


def load_model(path: str | os.PathLike, device: str | torch.device = "cpu") -> tuple[VFE, dict]:
    """(VFE in eval mode, checkpoint dict) from a checkpoint file."""
    state = load_checkpoint(path)
    cfg = VFEConfig.from_dict(state["model_config"])
    model = VFE(cfg)
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as err:
        raise CheckpointError(f"checkpoint {path}: weights do not fit its model_config: {err}") from err
    return model.to(device).eval(), state
