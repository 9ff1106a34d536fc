"""Perception: segmented depth -> object detections with VFE features.

Every object seen by at least ``min_pixels`` valid depth pixels becomes a single-view grid by
:func:`vfe.voxel.single_view` (the function that made the training data) and all grids of a frame
are encoded in one batch by the encoder API, giving μ^{sC} and the class log-likelihoods
log p_ψ(μ^{sc} | c). A crop with too few valid pixels (including NaN depth) is skipped, not crashed on.

The camera pose passed to ``single_view`` is the one in the robot's own frame: the grid frame only
needs gravity and the camera → object bearing, so the true world pose (unknown to the robot) is not
used anywhere in perception.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from vfe.slam import Detection
from vfe.voxel import EmptyViewError, single_view

FEATURE_MODES = ("vfe", "oracle", "geometry")


@dataclass
class ObjectView:
    """One object seen in one frame (before encoding)."""

    body: int
    grid: np.ndarray  # (G, G, G) bool
    position: np.ndarray  # (2,) centroid of the visible points in the robot frame (x fwd, y left)
    n_pixels: int
    size: tuple[float, float] = (0.0, 0.0)  # visible (height, horizontal span) in metres (vfe.voxel.visible_size)
    truncated: bool = False  # the object touches the image border (only part of it is in view)
    occluded: bool = False  # a nearer object hides part of it

    @property
    def complete(self) -> bool:
        return not (self.truncated or self.occluded)


def _det_covariance(position: np.ndarray, base: float, per_metre: float) -> np.ndarray:
    """Range-dependent covariance: radial std base + per_metre·range, tangential std base."""
    r = float(np.hypot(*position))
    bearing = math.atan2(position[1], position[0])
    c, s = math.cos(bearing), math.sin(bearing)
    rot = np.array([[c, -s], [s, c]])
    return rot @ np.diag([(base + per_metre * r) ** 2, base**2]) @ rot.T


def _occluded(depth: np.ndarray, seg: np.ndarray, mask: np.ndarray, others: set[int], margin: float = 0.05) -> bool:
    """True if a pixel next to the object's mask shows another object nearer than the object there."""
    from scipy import ndimage

    ring = ndimage.binary_dilation(mask) & ~mask
    if not others or not ring.any():
        return False
    near_obj = ndimage.grey_erosion(np.where(mask, depth, np.inf), size=3)  # nearest object depth around
    cand = ring & np.isin(seg, list(others)) & (depth < near_obj - margin)
    return bool(cand.any())


class Perception:
    """Turns a depth image + segmentation into :class:`vfe.slam.Detection` objects.

    Args:
        encoder: a :class:`vfe.api.VFEEncoder` (unused for ``features="geometry"``).
        camera: the :class:`vfe.camera.Camera` of the robot.
        features: "vfe" (encoded features), "oracle" (true class: log-likelihood 0 for it and
            ``oracle_margin`` below for the others, feature = its prior mean μ^c) or "geometry"
            (positions only).
        min_pixels: fewer valid pixels and the object is skipped.
        position_sigma, position_sigma_per_m: detection position noise model.
        semantic_views: "complete" (default) gives class evidence only for views of a whole object —
            not cut by the image border, not hidden behind a nearer object — because the VAE was
            trained on whole-object views; other views become geometry-only detections. "all" gives
            every view class evidence.
        size_likelihood: a :class:`vfe.size_prior.SizeLikelihood` over the encoder's classes, or None.
            With ``features="vfe"`` its log p(size | c) of each complete view's visible size is added
            to the encoder's class log-likelihood (the grid's frame is scale-normalised, so the encoder never
            sees size); ignored by "oracle" (already exact) and "geometry" (no class evidence).
    """

    def __init__(self, encoder, camera, features: str = "vfe", min_pixels: int = 60,
                 position_sigma: float = 0.15, position_sigma_per_m: float = 0.05,
                 oracle_margin: float = 20.0, n_classes: int | None = None, semantic_views: str = "complete",
                 size_likelihood=None):
        if features not in FEATURE_MODES:
            raise ValueError(f"features must be one of {FEATURE_MODES}, got {features!r}")
        if features != "geometry" and encoder is None:
            raise ValueError(f"features={features!r} needs an encoder")
        self.encoder = encoder
        self.camera = camera
        self.features = features
        self.min_pixels = int(min_pixels)
        self.position_sigma = float(position_sigma)
        self.position_sigma_per_m = float(position_sigma_per_m)
        self.oracle_margin = float(oracle_margin)
        if semantic_views not in ("complete", "all"):
            raise ValueError(f"semantic_views must be 'complete' or 'all', got {semantic_views!r}")
        self.semantic_views = semantic_views
        self.n_classes = n_classes if encoder is None else len(encoder.classes)
        self.grid = 32 if encoder is None else encoder.grid
        # the encoder's training frame rule (vfe.voxel); the geometry features use the default
        self.frame_scale = "extent" if encoder is None else getattr(encoder, "frame_scale", "extent")
        self.feature_dim = 0 if encoder is None else encoder.cfg.latent_sizes["class"]
        if encoder is not None and features == "oracle":
            self._prior_means = encoder.prior_means("class")
        if size_likelihood is not None and encoder is not None and \
                tuple(size_likelihood.classes) != tuple(encoder.classes):
            raise ValueError(f"size_likelihood knows classes {size_likelihood.classes}, the encoder "
                             f"{tuple(encoder.classes)}")
        self.size_likelihood = size_likelihood
        self.timings = {"voxelize": 0.0, "encode": 0.0}
        self.last_views: list[ObjectView] = []  # the last frame's views and class log-likelihoods,
        self.last_loglik: np.ndarray | None = None  # kept for evaluation (benchmarks/bench_env_consistency.py)

    def views(self, depth: np.ndarray, seg: np.ndarray, cam_pose_robot: np.ndarray,
              bodies: list[int], occluders=frozenset()) -> list[ObjectView]:
        """Single views of the bodies seen in this frame (skipping those with too few pixels).
        A view is occluded when another of ``bodies`` or one of ``occluders`` (interior walls) hides part of it."""
        out = []
        ids, counts = np.unique(seg[seg >= 0], return_counts=True)
        wanted = set(bodies)
        occluders = set(occluders)
        for body, count in zip(ids.tolist(), counts.tolist()):
            if body not in wanted or count < self.min_pixels:
                continue
            mask = seg == body
            try:
                sv = single_view(depth, mask, self.camera, cam_pose_robot, grid=self.grid,
                                 min_points=self.min_pixels, scale=self.frame_scale)
            except EmptyViewError:
                continue  # too few finite depth pixels (e.g. NaN or out of range)
            rows, cols = np.nonzero(mask)
            border = rows.min() == 0 or cols.min() == 0 or rows.max() == mask.shape[0] - 1 or \
                cols.max() == mask.shape[1] - 1
            hiders = (wanted | occluders) - {body}
            out.append(ObjectView(body=body, grid=sv.grid, position=np.asarray(sv.centroid[:2]), n_pixels=sv.n_points,
                                  size=sv.size, truncated=bool(border), occluded=_occluded(depth, seg, mask, hiders)))
        return out

    def detect(self, depth, seg, cam_pose_robot, bodies: list[int], true_class: dict[int, int],
               occluders=frozenset()):
        """Detections of this frame and their bodies (for evaluation only: the env never gives the
        body ids to the agent). ``true_class`` maps body -> class id (used by "oracle" only);
        ``occluders``: other bodies (interior walls) that make a view they hide part of incomplete."""
        t0 = time.perf_counter()
        views = self.views(depth, seg, cam_pose_robot, bodies, occluders)
        t1 = time.perf_counter()
        self.timings["voxelize"] = t1 - t0
        sem = [k for k, v in enumerate(views) if self.semantic_views == "all" or v.complete]
        loglik = feats = None
        if sem and self.features == "vfe":
            enc = self.encoder.encode(np.stack([views[k].grid for k in sem]))
            feats = enc.mu_class
            loglik = self.encoder.class_log_likelihood(enc)
            if self.size_likelihood is not None:
                # complete views only: a view cut by the border or hidden in part shows less than the
                # object's size (the model is fitted on complete views; with semantic_views="all" the
                # other views keep the encoder's evidence alone)
                whole = [i for i, k in enumerate(sem) if views[k].complete]
                if whole:  # class_log_likelihood returns a fresh array
                    loglik[whole] += self.size_likelihood.log_likelihood(np.array([views[sem[i]].size for i in whole]))
        elif sem and self.features == "oracle":
            cls = np.array([true_class[views[k].body] for k in sem])
            loglik = np.full((len(sem), self.n_classes), -self.oracle_margin)
            loglik[np.arange(len(sem)), cls] = 0.0
            feats = self._prior_means[cls]
        self.timings["encode"] = time.perf_counter() - t1
        self.last_views = [views[k] for k in sem]
        self.last_loglik = loglik
        row = {k: i for i, k in enumerate(sem)}
        dets = []
        for k, v in enumerate(views):
            cov = _det_covariance(v.position, self.position_sigma, self.position_sigma_per_m)
            i = row.get(k)
            dets.append(Detection(position=v.position, covariance=cov,
                                  class_loglik=None if loglik is None or i is None else loglik[i],
                                  feature=None if feats is None or i is None else feats[i]))
        return dets, [v.body for v in views]
