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
``model_sha256``    :func:`weights_digest` of ``model``, written by :func:`save_checkpoint`
==================  =========================================================================

Integrity: :func:`load_checkpoint` refuses (:class:`CheckpointError`) a file whose zip members fail
their CRC-32 (``torch.save`` writes one per member, ``torch.load`` does not check them), whose
``model_sha256`` does not match its weights, or whose weights hold NaN or inf. Checkpoints from before
``model_sha256`` load after the CRC and finiteness checks alone.
"""

from __future__ import annotations

import hashlib
import os
import zipfile
import zlib
from pathlib import Path

import torch

from vfe.fileio import atomic_path
from vfe.model import VFE, VFEConfig

CHECKPOINT_FORMAT = "vfe-checkpoint-1"


class CheckpointError(ValueError):
    """A checkpoint file is unreadable, not a VFE checkpoint, or does not match what is expected."""


#: Bytes read per step while checking zip CRCs (bounded memory for large checkpoints).
_CRC_CHUNK = 1 << 20


def weights_digest(weights: dict) -> str:
    """sha256 (hex) of a state dict: every tensor's name, dtype, shape and raw bytes, in sorted name
    order, so a digest is independent of dict order and of the zip container it was saved in."""
    h = hashlib.sha256()
    for name in sorted(weights):
        t = weights[name]
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"weights[{name!r}] is a {type(t).__name__}, not a tensor")
        t = t.detach().to("cpu").contiguous()
        h.update(f"{name}\0{t.dtype}\0{tuple(t.shape)}\0".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def to_cpu(obj):
    """``obj`` with every tensor inside dicts / lists / tuples moved to the CPU (others unchanged)."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu() if obj.device.type != "cpu" else obj
    if isinstance(obj, dict):
        return {k: to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(to_cpu(v) for v in obj)
    return obj


def save_checkpoint(path: str | os.PathLike, state: dict) -> Path:
    """Write ``state`` (a dict as in the module docstring; ``format`` and a fresh ``model_sha256`` are
    added) to ``path`` atomically: a temporary file in the same folder, then ``os.replace``."""
    path = Path(path)
    state = to_cpu(state)  # a checkpoint saved on a GPU loads on any machine
    extra = {"model_sha256": weights_digest(state["model"])} if isinstance(state.get("model"), dict) else {}
    with atomic_path(path) as tmp:
        torch.save({"format": CHECKPOINT_FORMAT, **state, **extra}, tmp)
    return path


def verify_zip_crc(path: str | os.PathLike) -> None:
    """Raise :class:`CheckpointError` naming ``path`` and the member when the file is not a zip archive
    (every ``torch.save`` file since PyTorch 1.6 is one) or a member's data fails its stored CRC-32."""
    path = Path(path)
    try:
        is_zip = zipfile.is_zipfile(path)
    except OSError as err:
        raise CheckpointError(f"checkpoint {path} cannot be read ({err})") from err
    if not is_zip:
        raise CheckpointError(f"checkpoint {path} is not a readable torch checkpoint (not a zip archive: "
                              f"truncated, or not written by torch.save)")
    try:
        with zipfile.ZipFile(path) as zf:
            for info in zf.infolist():
                crc = 0
                with zf.open(info) as f:  # zipfile itself raises BadZipFile on a CRC mismatch at EOF
                    while chunk := f.read(_CRC_CHUNK):
                        crc = zlib.crc32(chunk, crc)
                if crc != info.CRC:  # belt and braces: zipfile skips the check for some members
                    raise zipfile.BadZipFile(f"Bad CRC-32 for file {info.filename!r}")
    except zipfile.BadZipFile as err:
        raise CheckpointError(f"checkpoint {path} is corrupt: {err} (the file was damaged after it was "
                              f"written; restore or re-create it)") from err
    except (OSError, EOFError, ValueError, NotImplementedError) as err:
        raise CheckpointError(f"checkpoint {path} is not a readable torch checkpoint ({type(err).__name__}: "
                              f"{err})") from err


def check_weights(path: str | os.PathLike, state: dict) -> None:
    """Raise :class:`CheckpointError` when ``state["model"]`` is not a dict of tensors, does not match
    its stored ``model_sha256`` (when there is one), or holds non-finite values (a diverged training
    must not load silently)."""
    weights = state["model"]
    if not isinstance(weights, dict) or not all(isinstance(v, torch.Tensor) for v in weights.values()):
        raise CheckpointError(f"checkpoint {path}: 'model' is not a state dict of tensors")
    stored = state.get("model_sha256")
    if stored is not None:
        found = weights_digest(weights)
        if found != stored:
            raise CheckpointError(f"checkpoint {path}: weights do not match their stored sha256 digest "
                                  f"(stored {str(stored)[:16]}..., found {found[:16]}...): the weights were "
                                  f"changed after saving")
    bad = [name for name, t in weights.items() if t.is_floating_point() and not bool(torch.isfinite(t).all())]
    if bad:
        shown = ", ".join(bad[:5]) + (f", ... ({len(bad)} in all)" if len(bad) > 5 else "")
        raise CheckpointError(f"checkpoint {path}: {len(bad)} of {len(weights)} weight tensors hold NaN or "
                              f"inf ({shown}); the training that wrote it diverged")


def load_checkpoint(path: str | os.PathLike, expected_model_config: dict | VFEConfig | None = None) -> dict:
    """Read a checkpoint; clear errors for a missing file (FileNotFoundError), an unreadable, corrupt
    (zip CRC, weights digest), non-finite or foreign one, or a model config that differs from
    ``expected_model_config`` (:class:`CheckpointError`)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    verify_zip_crc(path)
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
    check_weights(path, state)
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


#: The one weight whose shape depends on the number of viewpoints: the viewpoint prior's first layer,
#: (prior_hidden, n_viewpoints); a one-hot l^v selects one of its columns.
VIEWPOINT_PRIOR_WEIGHT = "priors.nets.viewpoint.fc1.weight"


def resample_viewpoints(weights: dict, n_from: int, n_to: int) -> dict:
    """``weights`` (a VFE state dict trained with ``n_from`` viewpoints) for a model with ``n_to``, where
    ``n_to`` is a multiple of ``n_from`` (12 -> 24: the paper's two training sets). View v of V sits at
    azimuth 2πv/V (:func:`vfe.data.view_poses`), so view k·i of the new set is view i of the old one and
    keeps its column; the k − 1 views between old views i and i + 1 (cyclically) get the linear
    interpolation of their two columns. Only the viewpoint prior's first layer changes; a new dict is
    returned. Raises :class:`CheckpointError` for counts that do not nest."""
    if not (isinstance(n_from, int) and isinstance(n_to, int) and n_from >= 1 and n_to >= 1
            and n_to % n_from == 0):
        raise CheckpointError(f"cannot resample {n_from} viewpoints to {n_to}: the new count must be a "
                              f"multiple of the old one (e.g. 12 -> 24)")
    w = weights.get(VIEWPOINT_PRIOR_WEIGHT)
    if w is None or w.dim() != 2 or w.shape[1] != n_from:
        got = None if w is None else tuple(w.shape)
        raise CheckpointError(f"{VIEWPOINT_PRIOR_WEIGHT} should have shape (hidden, {n_from}), got {got}")
    k = n_to // n_from
    frac = torch.arange(n_to, dtype=torch.float64) / k          # position of each new view in old units
    lo = frac.floor().long()
    t = (frac - lo).to(w.dtype)
    new = w[:, lo] * (1 - t) + w[:, (lo + 1) % n_from] * t
    out = dict(weights)
    out[VIEWPOINT_PRIOR_WEIGHT] = new.contiguous()
    return out


def load_init_weights(path: str | os.PathLike, model_config: VFEConfig) -> tuple[dict, str | None, object]:
    """(state dict for ``model_config``, a note or None, the checkpoint's step or "?"): the weights of
    checkpoint ``path`` to start a
    fresh run (``train.init_from``). The configs must agree, except that a checkpoint trained with
    fewer viewpoints whose count divides the new one is resampled by :func:`resample_viewpoints`
    (e.g. a 12-view checkpoint warm-starting a run on 24-view data); anything else raises
    :class:`CheckpointError` naming the differing fields."""
    state = load_checkpoint(path)
    try:
        found = VFEConfig.from_dict(state["model_config"])
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"checkpoint {path}: invalid model_config: {err}") from err
    weights, note = state["model"], None
    if found.n_viewpoints != model_config.n_viewpoints:
        same_otherwise = VFEConfig.from_dict({**found.to_dict(), "n_viewpoints": model_config.n_viewpoints})
        check_model_config(same_otherwise.to_dict(), model_config, where=str(path))
        try:
            weights = resample_viewpoints(weights, found.n_viewpoints, model_config.n_viewpoints)
        except CheckpointError as err:
            raise CheckpointError(f"train.init_from checkpoint {path} ({found.n_viewpoints} viewpoints) for data "
                                  f"with {model_config.n_viewpoints}: {err}") from None
        note = (f"viewpoint prior resampled from {found.n_viewpoints} to {model_config.n_viewpoints} views "
                f"(vfe.checkpoint.resample_viewpoints)")
    else:
        check_model_config(state["model_config"], model_config, where=str(path))
    return weights, note, state.get("step", "?")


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


def trained_weights_checkpoint(src: str | os.PathLike, dst: str | os.PathLike) -> Path:
    """Write to ``dst`` (atomically) a copy of the ``train.ema`` checkpoint ``src`` whose ``model`` is the
    *trained* weights (``train_model``) instead of their moving average, so that ``vfe.evaluate`` and
    ``scripts/bundle_checkpoint.py`` can score the two weight sets of one run against each other. The copy
    holds no optimizer state and no RNG (it evaluates; it does not resume) and records where it came from
    in ``weights_source``."""
    src, dst = Path(src), Path(dst)
    state = load_checkpoint(src)
    if "train_model" not in state:
        raise CheckpointError(f"checkpoint {src} has no trained weights ('train_model'): it was not written "
                              f"by a run with train.ema > 0, so its 'model' already is the trained weights")
    if src.resolve() == dst.resolve():
        raise ValueError(f"trained_weights_checkpoint: dst {dst} is the source checkpoint; write a new file")
    out = {k: v for k, v in state.items()
           if k not in ("format", "model", "model_sha256", "train_model", "optimizer", "rng", "ema_steps",
                        "metrics", "best_val_acc", "bn_refreshed")}  # those described the average
    out["model"] = state["train_model"]
    out["weights_source"] = f"train_model of {src} (the trained weights, not the train.ema average)"
    check_weights(src, {"model": out["model"]})
    return save_checkpoint(dst, out)
