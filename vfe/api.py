"""The encoder API: what a SLAM system (or the environment) calls, with no training code around it.

>>> import numpy as np, vfe
>>> enc = vfe.load_encoder()                     # the bundled default checkpoint (procedural shapes)
>>> grids = np.zeros((2, 32, 32, 32), bool); grids[:, 10:20, 10:20, 5:25] = True
>>> enc.class_log_likelihood(grids).shape        # log p_ψ(μ^{sC} | l^c), (N, C)
(2, 10)
>>> enc.classify(grids).shape
(2,)

Everything is batched and runs under ``torch.inference_mode``; inputs are (N, G, G, G) or
(N, 1, G, G, G) arrays or tensors of bool, integer 0/1 or float occupancy in [0, 1] (a single (G, G, G)
grid is accepted too, and so is an empty batch, N = 0); anything else is a ValueError naming the
argument and the values found. Outputs are NumPy arrays.
"""

from __future__ import annotations

import math
import numbers
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from vfe.checkpoint import load_model
from vfe.model import FACTORS

CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"
#: Name of the bundled checkpoint ``load_encoder()`` uses by default.
DEFAULT_CHECKPOINT = "procedural"


@dataclass
class Encoding:
    """q_φ(z | s°) of a batch: μ and σ per factor ω, each (N, Z_ω) float32."""

    mu: dict[str, np.ndarray]
    sigma: dict[str, np.ndarray]

    @property
    def mu_class(self) -> np.ndarray:
        """μ^{sc}, the class part of the feature."""
        return self.mu["class"]

    @property
    def mu_C(self) -> np.ndarray:
        """μ^{sC} = (μ^{sc}, μ^{si}), the semantic feature of the paper's EM formulation."""
        return np.concatenate([self.mu["class"], self.mu["instance"]], axis=1)


def _is_threshold(t) -> bool:
    """A real number (NumPy scalars too, bool not) strictly between 0 and 1."""
    return isinstance(t, numbers.Real) and not isinstance(t, (bool, np.bool_)) and 0.0 < float(t) < 1.0


def bundled_checkpoints() -> dict[str, Path]:
    """Names and paths of the checkpoints shipped with the package."""
    return {d.name: d / "model.pt" for d in sorted(CHECKPOINT_DIR.iterdir()) if (d / "model.pt").is_file()} \
        if CHECKPOINT_DIR.is_dir() else {}


def resolve_checkpoint(path: str | os.PathLike | None) -> Path:
    """``None`` -> the default bundled checkpoint; a bundled name ("procedural", "modelnet10") -> its
    file; anything else is a path."""
    bundled = bundled_checkpoints()
    if path is None:
        path = DEFAULT_CHECKPOINT
    if str(path) in bundled:
        return bundled[str(path)]
    p = Path(path)
    if not p.is_file():
        names = ", ".join(bundled) or "none"
        raise FileNotFoundError(f"checkpoint {p} does not exist (bundled checkpoints: {names})")
    return p


class VFEEncoder:
    """A trained VFE model behind a NumPy-friendly, batched inference interface.

    Attributes:
        classes: class names, index = class label l^c.
        grid: the grid size G it was trained on.
        views: the number of viewpoint labels.
    """

    def __init__(self, model, checkpoint: dict, device: str | torch.device = "cpu", batch_size: int = 256,
                 source: str | Path | None = None, precision: str = "auto"):
        if precision not in ("auto", "fp32", "bf16"):
            raise ValueError(f"precision must be 'auto', 'fp32' or 'bf16', got {precision!r}")
        self.device = torch.device(device)
        if precision == "auto":
            from vfe.runtime import bf16_supported

            precision = "bf16" if self.device.type == "cpu" and bf16_supported() else "fp32"
        #: "bf16": autocast + channels_last_3d (about 1.5-2x faster on CPUs with AMX / AVX-512 bf16);
        #: the last encoder layer (μ, σ) always runs in fp32.
        self.precision = precision
        self.model = model.to(self.device).eval()
        if precision == "bf16":
            self.model = self.model.to(memory_format=torch.channels_last_3d)
        self.batch_size = int(batch_size)
        self.meta = dict(checkpoint.get("meta") or {})
        #: the training run's config (its ``data`` section names the split it held out); {} if none
        self.train_config = dict(checkpoint.get("config") or {})
        self.metrics = dict(checkpoint.get("metrics") or {})
        self.cfg = model.cfg
        self.grid = int(self.cfg.grid)
        #: the grid frame rule of the training data (vfe.voxel); single views made for this encoder
        #: (encode_depth, the environment) must use it. Checkpoints from before the option: "extent".
        self.frame_scale = str(self.meta.get("frame_scale") or "extent")
        self.views = int(self.cfg.n_viewpoints)
        self.classes = list(self.meta.get("classes") or [str(i) for i in range(self.cfg.n_classes)])
        #: occupancy threshold of :meth:`complete` and of ``vfe.evaluate``'s reconstruction IoU: the
        #: checkpoint's ``meta["recon_threshold"]`` (chosen on validation by ``scripts/bundle_checkpoint.py
        #: --recon-threshold val``), else 0.5
        t = self.meta.get("recon_threshold")
        if t is not None and not _is_threshold(t):
            raise ValueError(f"checkpoint {source}: meta recon_threshold must be a number in (0, 1), got {t!r}")
        self.recon_threshold = 0.5 if t is None else float(t)
        self.recon_threshold_source = "default" if t is None else \
            str(self.meta.get("recon_threshold_source") or "checkpoint meta")
        self.source = source
        with torch.inference_mode():
            self._prior_class = self.model.prior_means("class").float()  # (C, Z_c)
            self._prior_view = self.model.prior_means("viewpoint").float()  # (V, Z_v)

    def prior_means(self, factor: str = "class") -> np.ndarray:
        """(L_ω, Z_ω) prior means μ^ω of a factor ("class", "instance", "viewpoint", "translation")."""
        if factor == "class":
            return self._prior_class.numpy().copy()
        if factor == "viewpoint":
            return self._prior_view.numpy().copy()
        with torch.inference_mode():
            return self.model.prior_means(factor).float().cpu().numpy()

    # -- input checking ------------------------------------------------------------------------------
    def _as_batch(self, grids, name: str = "grids") -> torch.Tensor:
        """(N, 1, G, G, G) float32 tensor of ``grids``, or a ValueError naming ``name`` and what is wrong:
        the shape, the dtype, or values outside {0, 1} (bool / integer) or [0, 1] (float, no NaN).
        Integer grids get the same range check as float ones, so a ``uint8 * 255`` mask is refused
        rather than fed to the network as occupancy 255. Negative-stride (``np.flip``) arrays and
        empty batches (N = 0) are fine."""
        g = self.grid
        if isinstance(grids, torch.Tensor):
            t = grids.detach()
        else:
            a = np.asarray(grids)
            if a.dtype.kind not in "biuf":
                raise ValueError(f"{name} must be a bool, integer or float array, got dtype {a.dtype}")
            t = torch.from_numpy(np.ascontiguousarray(a))  # a copy only for flipped / strided views
        if t.dim() == 3:
            t = t[None]
        if t.dim() == 4:
            t = t[:, None]
        if t.dim() != 5 or tuple(t.shape[1:]) != (1, g, g, g):
            raise ValueError(f"{name} must have shape (N, {g}, {g}, {g}) or (N, 1, {g}, {g}, {g}) for this "
                             f"checkpoint (grid {g}), got {tuple(np.shape(grids))}")
        if t.is_complex():
            raise ValueError(f"{name} must be a bool, integer or float array, got dtype {t.dtype}")
        if t.dtype == torch.bool or t.numel() == 0:
            return t.to(torch.float32)
        if t.is_floating_point():
            t = t.float()
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"{name} must hold occupancy values in [0, 1], found NaN or inf")
            lo, hi = float(t.min()), float(t.max())
            if lo < 0 or hi > 1:
                raise ValueError(f"{name} must hold occupancy values in [0, 1], found values in [{lo:g}, {hi:g}]")
            return t
        lo, hi = int(t.min()), int(t.max())
        if lo < 0 or hi > 1:
            hint = " (a 0/255 mask? pass mask > 0)" if lo >= 0 else ""
            raise ValueError(f"{name} of integer dtype {str(t.dtype).removeprefix('torch.')} must hold occupancy "
                             f"values in {{0, 1}}, found values in [{lo}, {hi}]{hint}")
        return t.to(torch.float32)

    def _batches(self, grids):
        t = self._as_batch(grids)
        for i in range(0, len(t), self.batch_size):
            x = t[i:i + self.batch_size].to(self.device)
            if self.precision == "bf16":
                x = x.contiguous(memory_format=torch.channels_last_3d)
            yield x

    def _autocast(self):
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.precision == "bf16")

    # -- the API -------------------------------------------------------------------------------------
    def encode(self, grids) -> Encoding:
        """q_φ(z | s°): μ and σ per factor of single-view grids (N, G, G, G)."""
        mus = {f: [] for f in FACTORS}
        sigmas = {f: [] for f in FACTORS}
        with torch.inference_mode():
            for x in self._batches(grids):
                with self._autocast():
                    out = self.model.encoder(x)
                for f in FACTORS:
                    mus[f].append(out["mu"][f].float().cpu())
                    sigmas[f].append(out["sigma"][f].float().cpu())
        cat = lambda d: {f: torch.cat(v).numpy() if v else np.zeros((0, self.cfg.latent_sizes[f]), np.float32)
                         for f, v in d.items()}
        return Encoding(mu=cat(mus), sigma=cat(sigmas))

    def class_log_likelihood(self, grids_or_mu) -> np.ndarray:
        """log p_ψ(μ^{sc} | l^c) = log N(μ^{sc}; μ^c_ψ, I) for every class: (N, C).

        Takes single-view grids, an :class:`Encoding`, or μ^{sc} itself as an (N, Z_c) array.
        """
        from vfe.losses import gaussian_class_loglik

        mu = self._class_mu(grids_or_mu)
        return gaussian_class_loglik(torch.from_numpy(mu), self._prior_class).numpy()

    def _class_mu(self, x) -> np.ndarray:
        if isinstance(x, Encoding):
            return x.mu_class
        a = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
        zc = self.cfg.latent_sizes["class"]
        if a.ndim == 2 and a.shape[1] == zc:
            if not np.all(np.isfinite(a)):
                raise ValueError("mu contains NaN or inf")
            return a.astype(np.float32)
        if a.ndim == 2:
            raise ValueError(f"mu must have shape (N, {zc}) (the class latent size), got {a.shape}")
        return self.encode(a).mu_class

    def classify(self, grids_or_mu) -> np.ndarray:
        """MLE class labels argmax_c p_ψ(μ^{sc} | c): (N,) int64."""
        return self.class_log_likelihood(grids_or_mu).argmax(axis=1)

    def class_names(self, labels) -> list[str]:
        """Class names of integer labels in [0, C); anything else is a ValueError naming the valid range
        (a label of -1 must not wrap round to the last class)."""
        a = np.asarray(labels).reshape(-1)
        n = len(self.classes)
        if a.size == 0:
            return []
        if a.dtype.kind == "b" or a.dtype.kind not in "iuf" or (a.dtype.kind == "f" and not np.all(a == np.round(a))):
            raise ValueError(f"labels must be integer class indices in [0, {n}), got dtype {a.dtype}")
        bad = a[(a < 0) | (a >= n)]
        if bad.size:
            raise ValueError(f"labels must be class indices in [0, {n}) ({n} classes), got {bad[0].item()!r}")
        return [self.classes[int(i)] for i in a]

    def reconstruct(self, grids) -> np.ndarray:
        """p_θ(s^f | z = μ): full-shape occupancy probabilities (N, G, G, G) float32."""
        outs = []
        with torch.inference_mode():
            for x in self._batches(grids):
                with self._autocast():
                    enc = self.model.encoder(x)
                    z = torch.cat([enc["mu"][f] for f in FACTORS], dim=1)
                    logits = self.model.decoder(z)
                outs.append(torch.sigmoid(logits.float())[:, 0].cpu())
        g = self.grid
        return torch.cat(outs).numpy() if outs else np.zeros((0, g, g, g), np.float32)

    def complete(self, grids, threshold: float | None = None) -> np.ndarray:
        """The completed full shape: :meth:`reconstruct` ≥ ``threshold`` (default
        :attr:`recon_threshold`), (N, G, G, G) bool."""
        t = self.recon_threshold if threshold is None else threshold
        if not _is_threshold(t):
            raise ValueError(f"threshold must be a number in (0, 1), got {threshold!r}")
        return self.reconstruct(grids) >= float(t)

    def viewpoint(self, grids_or_encoding) -> np.ndarray:
        """MLE viewpoint labels argmax_v log N(μ^{sv}; μ^v_ψ, I): (N,) int64, v in [0, views)."""
        from vfe.losses import gaussian_class_loglik

        enc = grids_or_encoding if isinstance(grids_or_encoding, Encoding) else self.encode(grids_or_encoding)
        mu_v = torch.from_numpy(enc.mu["viewpoint"])
        return gaussian_class_loglik(mu_v, self._prior_view).numpy().argmax(axis=1)

    def viewpoint_yaw(self, grids_or_encoding) -> np.ndarray:
        """The object's yaw relative to the grid frame implied by :meth:`viewpoint` (radians)."""
        v = self.viewpoint(grids_or_encoding)
        return np.array([math.remainder(-(2 * math.pi * int(k) / self.views + math.pi), 2 * math.pi) for k in v])

    def encode_depth(self, depth, mask, camera, world_from_camera) -> dict:
        """Depth image + object mask + camera -> single view (:func:`vfe.voxel.single_view`) and
        everything the other methods give: ``{"single_view", "encoding", "class_log_likelihood",
        "label", "class_name", "viewpoint"}``. Raises :class:`vfe.voxel.EmptyViewError` for too few
        valid pixels, ValueError for a non-finite or mis-shaped ``world_from_camera``."""
        from vfe.voxel import single_view

        pose = np.asarray(world_from_camera)
        if pose.shape != (4, 4) or pose.dtype.kind not in "iuf":
            raise ValueError(f"world_from_camera must be a (4, 4) numeric pose matrix, got shape {pose.shape} "
                             f"dtype {pose.dtype}")
        if not np.all(np.isfinite(pose)):
            raise ValueError("world_from_camera holds NaN or inf; it must be a finite (4, 4) pose matrix")
        sv = single_view(depth, mask, camera, world_from_camera, grid=self.grid, scale=self.frame_scale)
        enc = self.encode(sv.grid[None])
        ll = self.class_log_likelihood(enc)
        label = int(ll[0].argmax())
        return {"single_view": sv, "encoding": enc, "class_log_likelihood": ll[0], "label": label,
                "class_name": self.classes[label], "viewpoint": int(self.viewpoint(enc)[0])}


def load_encoder(path: str | os.PathLike | None = None, device: str | torch.device = "cpu",
                 batch_size: int = 256, precision: str = "auto") -> VFEEncoder:
    """Load a trained VFE encoder.

    Args:
        path: a checkpoint file, the name of a bundled checkpoint ("procedural", "modelnet10"), or
            None for the default bundled one (:data:`DEFAULT_CHECKPOINT`).
        device: torch device to run on ("cpu", "cuda", ...).
        batch_size: the largest batch sent through the network at once.
        precision: "fp32", "bf16" (autocast + channels_last_3d) or "auto" (bf16 on CPUs that support
            it, fp32 elsewhere).
    """
    file = resolve_checkpoint(path)
    model, state = load_model(file, device=device)  # CheckpointError / FileNotFoundError name the file
    return VFEEncoder(model, state, device=device, batch_size=batch_size, source=file, precision=precision)
