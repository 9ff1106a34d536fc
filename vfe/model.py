"""The VFE networks of Yu & Lee (sections III and IV-C): encoder q_φ(z|s°), decoder p_θ(s^f|z) and the
prior networks f_ψ(l^ω) -> μ^ω, and the Gaussian likelihoods under those priors (Σ^ω = I) that the MLE
classifier and the SLAM side score codes with (:func:`gaussian_class_loglik`,
:func:`instance_mixture_loglik`). Pure ``nn.Module``/tensor code, no I/O; it imports nothing else of
:mod:`vfe` (:mod:`vfe.losses` builds on it, never the reverse).

Latent factors ω ∈ {c, i, v, t} (class, instance, viewpoint, translation); the full latent is their
concatenation in :data:`FACTORS` order, z = (z^c, z^i, z^v, z^t), of size Z = Σ_ω Z_ω.

Architecture (defaults of :class:`VFEConfig`, grid G = 32; chosen by ``benchmarks/bench_encoder.py``
on a 2-core CPU, see the module docstring there):

* Encoder: 9 Conv3d (kernel 3, padding 1) + ELU, channels 8-16-32-32-32-64-64-64-128. The stride-2
  steps are at layers 1, 2, 5, 8 (32→16→8→4→2): no layer runs at 32³ and only layer 1 (8 channels)
  at 16³. BatchNorm on the layers at ≤ 8³ (``bn_max_spatial``). Then 2 dense layers: flatten
  (128·2³) -> hidden (128; BatchNorm, ELU, dropout) -> 2·Z, split into μ and the pre-activation of σ per
  factor.
* σ is parameterised as σ = softplus(a) + σ_min (σ_min = 1e-4), not exp(log σ): softplus grows
  linearly, so a large early activation cannot blow the KL term's σ² up, and σ_min keeps log σ finite.
* Decoder: 2 dense layers Z -> hidden (128) -> 64·2³ (BatchNorm, ELU), then 9 ConvTranspose3d with
  channels 64-64-64-32-32-32-16-8-1. Upsampling layers (kernel 4, stride 2, padding 1: every output
  voxel gets the same number of kernel taps, no checkerboard) at layers 1, 4, 7, 9 (2→4→8→16→32),
  the others kernel 3, stride 1; six of the nine run at 4³/8³. Only the last layer produces the 32³
  grid, from 8 channels at 16³ to 1 channel. ELU after every layer but the last, BatchNorm on those
  at ≤ 8³; the last gives logits, ``sigmoid(logits)`` is the Bernoulli mean p_θ(s^f_j = 1 | z).
  Losses use the logits (log-sigmoid).
* Prior nets: per factor, 2 dense layers one-hot(l^ω) -> prior_hidden (ELU) -> Z_ω, Σ^ω = I. The
  one-hot product with the first layer is computed as a column lookup of its weight (identical result,
  O(batch) instead of O(L_ω) per sample: the instance factor can have thousands of labels).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

#: The latent factors ω in the order their parts are concatenated in z.
FACTORS: tuple[str, ...] = ("class", "instance", "viewpoint", "translation")

SIGMA_MIN = 1e-4

_LOG_2PI = math.log(2.0 * math.pi)


@dataclass
class VFEConfig:
    """Sizes of the VFE networks.

    Latent sizes: Z_c = 16 and Z_i = 16 carry the shape (class rough appearance, instance details);
    the priors of up to 40 classes and thousands of instances must sit ≥ δ apart, which 16 dimensions
    allow with room to spare, and μ^{sC} = (μ^{sc}, μ^{si}) is then a 32-d feature for the SLAM side.
    Viewpoint (12 or 24 labels on a circle) and translation (a few offsets) are low-dimensional
    nuisance factors: Z_v = Z_t = 8. Z = 48 in all.
    """

    grid: int = 32
    z_class: int = 16
    z_instance: int = 16
    z_viewpoint: int = 8
    z_translation: int = 8
    n_classes: int = 10
    n_instances: int = 1
    n_viewpoints: int = 12
    n_translations: int = 1
    enc_channels: tuple[int, ...] = (8, 16, 32, 32, 32, 64, 64, 64, 128)
    enc_strides: tuple[int, ...] = (2, 2, 1, 1, 2, 1, 1, 2, 1)
    enc_hidden: int = 128
    dec_hidden: int = 128
    dec_start_channels: int = 64  # the dense layer's output is (dec_start_channels, s0, s0, s0)
    # output channels of the 9 ConvTranspose3d layers; the last must be 1 (the occupancy logit)
    dec_channels: tuple[int, ...] = (64, 64, 64, 32, 32, 32, 16, 8, 1)
    dec_strides: tuple[int, ...] = (2, 1, 1, 2, 1, 1, 2, 1, 2)
    # BatchNorm after a conv layer only where its output grid is ≤ this (the paper: everywhere, i.e.
    # = grid). BatchNorm3d backward at 16³ costs ~20 % of a CPU training step, so the default keeps it
    # on the ≤ 8³ layers and the dense layers.
    bn_max_spatial: int = 8
    dropout: float = 0.2
    prior_hidden: int = 64
    # None (the default, every bundled checkpoint): the encoder sees the occupancy grid alone. A number
    # θ (degrees): the encoder also gets an occlusion channel, 1 at every voxel at or behind the first
    # occupied voxel along a ray from the camera side, rays running along +x and descending tan θ voxels
    # per voxel (a camera θ above the object, looking along the grid's x axis: :mod:`vfe.voxel`);
    # 0 where the view shows free space. :func:`occlusion_channel`.
    occlusion_elevation_deg: float | None = None

    def __post_init__(self) -> None:
        self.enc_channels = tuple(int(c) for c in self.enc_channels)
        self.enc_strides = tuple(int(s) for s in self.enc_strides)
        self.dec_channels = tuple(int(c) for c in self.dec_channels)
        self.dec_strides = tuple(int(s) for s in self.dec_strides)
        self.validate()

    # -- derived ----------------------------------------------------------------------------------
    @property
    def latent_sizes(self) -> dict[str, int]:
        return {"class": self.z_class, "instance": self.z_instance,
                "viewpoint": self.z_viewpoint, "translation": self.z_translation}

    @property
    def n_labels(self) -> dict[str, int]:
        return {"class": self.n_classes, "instance": self.n_instances,
                "viewpoint": self.n_viewpoints, "translation": self.n_translations}

    @property
    def z_dim(self) -> int:
        return sum(self.latent_sizes.values())

    @property
    def enc_out_spatial(self) -> int:
        return self.grid // math.prod(self.enc_strides)

    @property
    def dec_in_spatial(self) -> int:
        return self.grid // math.prod(self.dec_strides)

    def validate(self) -> None:
        for name in ("grid", "z_class", "z_instance", "z_viewpoint", "z_translation", "n_classes",
                     "n_instances", "n_viewpoints", "n_translations", "enc_hidden", "dec_hidden",
                     "dec_start_channels", "prior_hidden", "bn_max_spatial"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"VFEConfig.{name} must be a positive int, got {v!r}")
        for name in ("enc_channels", "enc_strides", "dec_channels", "dec_strides"):
            if len(getattr(self, name)) != 9:
                raise ValueError(f"VFEConfig.{name} must have 9 entries (9 conv layers as in the paper), "
                                 f"got {len(getattr(self, name))}")
        for name in ("enc_strides", "dec_strides"):
            if any(s not in (1, 2) for s in getattr(self, name)):
                raise ValueError(f"VFEConfig.{name} entries must be 1 or 2, got {getattr(self, name)}")
        for name in ("enc_strides", "dec_strides"):
            f = math.prod(getattr(self, name))
            if self.grid % f:
                raise ValueError(f"VFEConfig.grid={self.grid} is not divisible by the product {f} of "
                                 f"{name}")
        if self.dec_channels[-1] != 1:
            raise ValueError(f"VFEConfig.dec_channels must end with 1 (occupancy logit), got "
                             f"{self.dec_channels}")
        if not 0.0 <= float(self.dropout) < 1.0:
            raise ValueError(f"VFEConfig.dropout must be in [0, 1), got {self.dropout}")
        el = self.occlusion_elevation_deg
        if el is not None and (isinstance(el, bool) or not isinstance(el, (int, float))
                               or not math.isfinite(el) or not 0.0 <= el < 60.0):
            raise ValueError(f"VFEConfig.occlusion_elevation_deg must be None or a number of degrees in "
                             f"[0, 60), got {el!r}")

    # -- (de)serialisation ------------------------------------------------------------------------
    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        for k in ("enc_channels", "enc_strides", "dec_channels", "dec_strides"):
            d[k] = list(d[k])
        return d

    @classmethod
    def from_dict(cls, d: dict) -> VFEConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown VFEConfig keys {unknown}; valid keys are {sorted(names)}")
        return cls(**d)


def occlusion_channel(grid: torch.Tensor, elevation_deg: float) -> torch.Tensor:
    """(N, 1, X, Y, Z) occupancy -> (N, 1, X, Y, Z) float: 1 at every voxel at or behind the first
    occupied voxel along its ray, 0 in front of it (space the view shows free).

    The rays run along +x (away from the camera, :mod:`vfe.voxel`'s grid frame) and descend
    tan(``elevation_deg``) voxels in z per voxel in x: parallel rays, a camera far compared to the object
    (the dataset's is 1.1 bounding radii / tan(fov / 2) away, 15° up). The grid is sheared so that each ray
    is one row along x, a cumulative maximum runs along it, and the result is sheared back; the
    ray through a voxel is found by rounding its z offset to whole voxels.
    VoxNet's occupancy grids (Maturana & Scherer 2015) and 3D ShapeNets' 2.5D input tell free space and
    unknown space apart in the same way; here it is a function of the single view alone, so the
    environment and the dataset need no new code; the rays' slope is the dataset's, and the environment's
    camera sees objects from other elevations (its robot's height against the object's), so an encoder
    trained with this channel reads the env's views with rays that are off by that difference."""
    if grid.dim() != 5 or grid.shape[1] != 1:
        raise ValueError(f"occlusion_channel expects (N, 1, X, Y, Z), got {tuple(grid.shape)}")
    n, _, nx, ny, nz = grid.shape
    shift = torch.round(math.tan(math.radians(float(elevation_deg))) * torch.arange(nx, dtype=torch.float64))
    shift = shift.long().to(grid.device)                        # (X,) z drop of the ray at x
    pad = int(shift.max())
    g = grid.float()
    # sheared[x, r] = g[x, r - shift[x]]: ray r (its z at x = 0 is r) is row r for every x
    r = torch.arange(nz + pad, device=grid.device)
    z_of = r[None, :] - shift[:, None]                          # (X, R) z of ray r at x
    valid = (z_of >= 0) & (z_of < nz)
    idx = z_of.clamp(0, nz - 1)
    sheared = torch.take_along_dim(g, idx[None, None, :, None, :].expand(n, 1, nx, ny, nz + pad), dim=4)
    sheared = sheared * valid[None, None, :, None, :]
    behind = torch.cummax(sheared, dim=2).values
    # back: voxel (x, z) lies on ray r = z + shift[x]
    back = torch.arange(nz, device=grid.device)[None, :] + shift[:, None]  # (X, Z)
    return torch.take_along_dim(behind, back[None, None, :, None, :].expand(n, 1, nx, ny, nz), dim=4)


# ---------------------------------------------------------------------------------------------------
class Encoder(nn.Module):
    """q_φ(z|s°): (N, 1, G, G, G) float single view -> {"mu": {ω: (N, Z_ω)}, "sigma": {ω: (N, Z_ω)}}."""

    def __init__(self, cfg: VFEConfig):
        super().__init__()
        self.cfg = cfg
        layers: list[nn.Module] = []
        c_in, size = (1 if cfg.occlusion_elevation_deg is None else 2), cfg.grid
        for c_out, s in zip(cfg.enc_channels, cfg.enc_strides):
            size //= s
            bn = size <= cfg.bn_max_spatial
            layers.append(nn.Conv3d(c_in, c_out, 3, stride=s, padding=1, bias=not bn))
            if bn:
                layers.append(nn.BatchNorm3d(c_out))
            layers.append(nn.ELU(inplace=True))
            c_in = c_out
        self.convs = nn.Sequential(*layers)
        flat = c_in * cfg.enc_out_spatial**3
        self.hidden = nn.Sequential(nn.Linear(flat, cfg.enc_hidden, bias=False),
                                    nn.BatchNorm1d(cfg.enc_hidden), nn.ELU(inplace=True),
                                    nn.Dropout(cfg.dropout))
        self.out = nn.Linear(cfg.enc_hidden, 2 * cfg.z_dim)
        self._splits = [cfg.latent_sizes[f] for f in FACTORS]

    def forward(self, single_view: torch.Tensor) -> dict[str, dict[str, torch.Tensor]]:
        g = self.cfg.grid
        if single_view.dim() != 5 or tuple(single_view.shape[1:]) != (1, g, g, g):
            raise ValueError(f"Encoder expects single views of shape (N, 1, {g}, {g}, {g}), "
                             f"got {tuple(single_view.shape)}")
        if not single_view.is_floating_point():
            single_view = single_view.float()
        if self.cfg.occlusion_elevation_deg is not None:
            single_view = torch.cat([single_view, occlusion_channel(single_view, self.cfg.occlusion_elevation_deg)
                                     .to(single_view.dtype)], dim=1)
        h = self.convs(single_view)                      # (N, C, g', g', g')
        h = self.hidden(h.flatten(1))                    # (N, enc_hidden)
        with torch.autocast(h.device.type, enabled=False):  # μ, σ in fp32 (they are the features)
            out = self.out(h.float())                    # (N, 2Z)
        mu, a = out.chunk(2, dim=1)
        sigma = F.softplus(a) + SIGMA_MIN
        mus = dict(zip(FACTORS, mu.split(self._splits, dim=1)))
        sigmas = dict(zip(FACTORS, sigma.split(self._splits, dim=1)))
        return {"mu": mus, "sigma": sigmas}


# Output voxel 2m + r of ConvTranspose3d(kernel 4, stride 2, padding 1) reads, along each axis, the
# inputs m − 1, m with kernel taps 3, 1 (parity r = 0) or m, m + 1 with taps 2, 0 (r = 1).
_SUBPIXEL_TAPS = ((3, 1), (2, 0))


class SubpixelConvTranspose3d(nn.ConvTranspose3d):
    """``nn.ConvTranspose3d(in, out, 4, stride=2, padding=1)``: the same parameters (and state-dict
    keys) and the same output values, computed as one ``Conv3d`` of kernel 2 with ``out · 8`` output
    channels (one per output parity (r_z, r_y, r_x), its kernel the 2³ taps that parity reads) on the
    input padded by 1, and one strided view that interleaves the 8 parity grids (sub-pixel
    convolution, Shi et al., CVPR 2016). The output is always contiguous (NCDHW); for one output
    channel, as in the decoder, that is also the channels_last_3d layout.

    Why: oneDNN's transposed convolution runs the decoder's last layer (8 → 1 channel, 16³ → 32³) at a
    few GFLOP/s on CPU; the kernel-2 convolution with 8 outputs does the same work at the speed of an
    ordinary convolution (``benchmarks/bench_encoder.py --layers`` and ``--reference-convt`` measure
    the layer and the training step both ways; numbers in docs/results/model.md). It wins only where
    ``out · 8`` is small (it was slower for 32 → 16 channels at 8³), so the decoder uses it for its last
    layer. Not timed on CUDA, where it is an ordinary convolution too.

    Only the configuration above exists: kernel 4, stride 2, padding 1, no groups, dilation or
    output padding, batched 5-d input."""

    def __init__(self, in_channels: int, out_channels: int, bias: bool = True):
        super().__init__(in_channels, out_channels, 4, stride=2, padding=1, bias=bias)
        self.register_buffer("_taps", torch.tensor(_SUBPIXEL_TAPS), persistent=False)  # (parity, tap)

    def subpixel_weight(self) -> torch.Tensor:
        """(out · 8, in, 2, 2, 2): output channel ``o · 8 + 4 r_z + 2 r_y + r_x`` is parity (r_z, r_y, r_x)
        of output channel o."""
        t = self._taps
        w = self.weight[:, :, t][:, :, :, :, t][..., t]  # (in, out, r_z, a, r_y, b, r_x, c)
        return w.permute(1, 2, 4, 6, 0, 3, 5, 7).reshape(self.out_channels * 8, self.in_channels, 2, 2, 2)

    def forward(self, x: torch.Tensor, output_size=None) -> torch.Tensor:
        if output_size is not None:
            raise ValueError("SubpixelConvTranspose3d: output_size is not supported (the output is 2× the input)")
        if x.dim() != 5:
            raise ValueError(f"SubpixelConvTranspose3d expects (N, C, D, H, W) input, got shape {tuple(x.shape)}")
        n, _, d, h, w = x.shape
        c = self.out_channels
        bias = None if self.bias is None else self.bias.repeat_interleave(8)  # the same bias for every parity
        y = F.conv3d(x, self.subpixel_weight(), bias, padding=1)  # (N, 8c, d + 1, h + 1, w + 1)
        # output voxel 2m + r of channel o is y[:, 8o + 4 r_z + 2 r_y + r_x, m + r] (per axis): one strided
        # view of y, whatever y's memory format (no two output voxels share an element of y), then one
        # copy. The view's backward is a single scatter; slicing the 8 parities apart instead cost 8
        # zero-filled gradients of y's size.
        sn, sc, sz, sy, sx = y.stride()
        return y.as_strided((n, c, d, 2, h, 2, w, 2), (sn, 8 * sc, sz, 4 * sc + sz, sy, 2 * sc + sy, sx, sc + sx),
                            y.storage_offset()).reshape(n, c, 2 * d, 2 * h, 2 * w)


class Decoder(nn.Module):
    """p_θ(s^f|z): (N, Z) -> logits (N, 1, G, G, G); sigmoid(logits) = occupancy probabilities."""

    def __init__(self, cfg: VFEConfig):
        super().__init__()
        self.cfg = cfg
        s0 = cfg.dec_in_spatial
        self.c0 = cfg.dec_start_channels  # channels of the dense output entering the first ConvT
        self.dense = nn.Sequential(
            nn.Linear(cfg.z_dim, cfg.dec_hidden, bias=False), nn.BatchNorm1d(cfg.dec_hidden),
            nn.ELU(inplace=True),
            nn.Linear(cfg.dec_hidden, self.c0 * s0**3, bias=False), nn.BatchNorm1d(self.c0 * s0**3),
            nn.ELU(inplace=True))
        layers: list[nn.Module] = []
        c_in, size = self.c0, s0
        n = len(cfg.dec_channels)
        for k, (c_out, s) in enumerate(zip(cfg.dec_channels, cfg.dec_strides)):
            last = k == n - 1
            size *= s
            bn = not last and size <= cfg.bn_max_spatial
            if s == 2 and last:  # the same layer, computed fast (see SubpixelConvTranspose3d)
                conv = SubpixelConvTranspose3d(c_in, c_out, bias=not bn)
            elif s == 2:
                conv = nn.ConvTranspose3d(c_in, c_out, 4, stride=2, padding=1, bias=not bn)
            else:
                conv = nn.ConvTranspose3d(c_in, c_out, 3, stride=1, padding=1, bias=not bn)
            layers.append(conv)
            if not last:
                if bn:
                    layers.append(nn.BatchNorm3d(c_out))
                layers.append(nn.ELU(inplace=True))
            c_in = c_out
        self.convs = nn.Sequential(*layers)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        if z.dim() != 2 or z.shape[1] != self.cfg.z_dim:
            raise ValueError(f"Decoder expects latents of shape (N, {self.cfg.z_dim}), got {tuple(z.shape)}")
        s0 = self.cfg.dec_in_spatial
        h = self.dense(z).view(len(z), self.c0, s0, s0, s0)    # (N, c0, s0, s0, s0)
        return self.convs(h)                                   # (N, 1, G, G, G) logits


class _PriorNet(nn.Module):
    """f_ψ for one factor: one-hot (L,) -> hidden -> μ^ω (Z_ω,)."""

    def __init__(self, n_labels: int, hidden: int, z: int):
        super().__init__()
        self.n_labels = n_labels
        self.fc1 = nn.Linear(n_labels, hidden)
        self.fc2 = nn.Linear(hidden, z)

    def forward(self, labels: torch.Tensor | None = None) -> torch.Tensor:
        # labels (n,) int64 in [0, L) -> (n, Z_ω); None -> all L labels
        w = self.fc1.weight.t()                                  # (L, hidden): one-hot rows @ W^T
        if labels is not None:
            if labels.numel() and (int(labels.min()) < 0 or int(labels.max()) >= self.n_labels):
                raise ValueError(f"labels must lie in [0, {self.n_labels}), got range "
                                 f"[{int(labels.min())}, {int(labels.max())}]")
            w = w[labels]
        h = F.elu(w + self.fc1.bias)
        return self.fc2(h)


class PriorNets(nn.Module):
    """f_ψ(l^ω) -> μ^ω for every factor (Σ^ω = I)."""

    def __init__(self, cfg: VFEConfig):
        super().__init__()
        self.nets = nn.ModuleDict({
            f: _PriorNet(cfg.n_labels[f], cfg.prior_hidden, cfg.latent_sizes[f]) for f in FACTORS})

    def forward(self, factor: str, labels: torch.Tensor) -> torch.Tensor:
        """Prior means of ``labels`` (n,) of ``factor`` -> (n, Z_ω)."""
        return self.nets[factor](labels)

    def prior_means(self, factor: str, labels: torch.Tensor | None = None) -> torch.Tensor:
        """All (L_ω, Z_ω) prior means of ``factor``, or those of the given label subset."""
        return self.nets[factor](labels)


class VFE(nn.Module):
    """Encoder + decoder + prior networks."""

    def __init__(self, cfg: VFEConfig):
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder(cfg)
        self.decoder = Decoder(cfg)
        self.priors = PriorNets(cfg)

    def forward(self, single_view: torch.Tensor, labels: dict[str, torch.Tensor] | None = None,
                sample: bool | None = None, detach: tuple[str, ...] = (),
                decode: torch.Tensor | None = None) -> dict:
        """(N, 1, G, G, G) -> dict with

        * ``mu``, ``sigma``: {ω: (N, Z_ω)} of q_φ(z|s°);
        * ``z``: (N, Z) the reparameterised sample z = μ + σ·ε (``sample`` defaults to
          ``self.training``; otherwise z = μ);
        * ``logits``: (N, 1, G, G, G) decoder logits of p_θ(s^f|z);
        * ``prior_mu``: {ω: (N, Z_ω)} μ^ω = f_ψ(l^ω), only for the factors given in ``labels``.

        ``detach``: factors whose part of z enters the decoder detached, so that a loss on the logits
        sends no gradient into those encoder heads (``loss.rc_detach``); values are unchanged.

        ``decode``: (N',) indices of the samples to decode; ``logits`` is then (N', 1, G, G, G), in that
        order (``loss.rc_fraction``: a training step that reconstructs part of its batch).
        """
        unknown = sorted(set(detach) - set(FACTORS))
        if unknown:
            raise ValueError(f"detach: unknown factors {unknown}; valid: {list(FACTORS)}")
        enc = self.encoder(single_view)
        mu = torch.cat([enc["mu"][f] for f in FACTORS], dim=1)          # (N, Z)
        if self.training if sample is None else sample:
            sigma = torch.cat([enc["sigma"][f] for f in FACTORS], dim=1)
            z = mu + sigma * torch.randn_like(mu)
        else:
            z = mu
        z_dec = z
        if detach:
            parts = list(torch.split(z, [self.cfg.latent_sizes[f] for f in FACTORS], dim=1))
            z_dec = torch.cat([p.detach() if f in detach else p for f, p in zip(FACTORS, parts)], dim=1)
        if decode is not None:
            z_dec = z_dec[decode]
        out = {"mu": enc["mu"], "sigma": enc["sigma"], "z": z, "logits": self.decoder(z_dec)}
        if labels is not None:
            out["prior_mu"] = {f: self.priors(f, labels[f]) for f in FACTORS if f in labels}
        return out

    def prior_means(self, factor: str, labels: torch.Tensor | None = None) -> torch.Tensor:
        """(L_ω, Z_ω) prior means μ^ω of ``factor`` (all labels, or the given ones)."""
        return self.priors.prior_means(factor, labels)

    def class_log_likelihood(self, mu_c: torch.Tensor) -> torch.Tensor:
        """log N(μ^{sc}; μ^c_ψ(l), I) for every class l: (N, Z_c) -> (N, C).

        The paper's MLE uses μ^{sC} = (μ^{sc}, μ^{si}) with the landmark label l^c = (class, instance).
        For a new object at test time the instance is unknown (no instance prior exists for it), so
        the class likelihood uses the class factor only. The SLAM side can score known landmarks on
        (class, instance) by calling :func:`gaussian_class_loglik` with concatenated means.
        """
        return gaussian_class_loglik(mu_c, self.prior_means("class"))


# -- Gaussian likelihoods under the prior nets (Σ^ω = I) --------------------------------------------
def gaussian_class_loglik(mu: torch.Tensor, prior_means: torch.Tensor) -> torch.Tensor:
    """log N(μ; μ_l, I) for every label l: mu (N, D), prior_means (L, D) -> (N, L).

    = −½‖μ − μ_l‖² − (D/2) log 2π. The MLE label is the argmax over L (eq. argmax_approximated); for
    μ^{sC} = (μ^{sc}, μ^{si}) pass the concatenated means of both factors.
    """
    if mu.dim() != 2 or prior_means.dim() != 2 or mu.shape[1] != prior_means.shape[1]:
        raise ValueError(f"mu (N, D) and prior_means (L, D) must agree in D, got {tuple(mu.shape)} and "
                         f"{tuple(prior_means.shape)}")
    mu = mu.float()
    pm = prior_means.float()
    d2 = (mu.pow(2).sum(1, keepdim=True) - 2.0 * mu @ pm.t() + pm.pow(2).sum(1)[None, :]).clamp(min=0)
    return -0.5 * d2 - 0.5 * mu.shape[1] * _LOG_2PI


def instance_mixture_loglik(mu_i: torch.Tensor, instance_means: torch.Tensor, instance_class: torch.Tensor,
                            n_classes: int, chunk: int = 1024) -> torch.Tensor:
    """log p_ψ(μ^{si} | l^c) = log (1/|I_c|) Σ_{i ∈ I_c} N(μ^{si}; μ^i, I) for every class: (N, C).

    The instance part of the paper's p_ψ(z | l^c) = p_ψ(z | l^c) p_ψ(z | l^i) for an object whose
    instance is unknown: the generative model's p(l^i | l^c) is uniform over the class's (training)
    instances I_c, so the instance factor enters the class likelihood as that mixture. Adding it to
    :func:`gaussian_class_loglik` of μ^{sc} gives log p_ψ(μ^{sC} | l^c), μ^{sC} = (μ^{sc}, μ^{si}).

    mu_i (N, Z_i); instance_means (L_i, Z_i); instance_class (L_i,) int class of each instance, every
    class in [0, n_classes) with at least one instance. Queries go ``chunk`` at a time (N × L_i).
    """
    ic = torch.as_tensor(instance_class, dtype=torch.long)
    if ic.dim() != 1 or len(ic) != instance_means.shape[0]:
        raise ValueError(f"instance_class must have one class per instance ({instance_means.shape[0]}), "
                         f"got shape {tuple(ic.shape)}")
    if len(ic) and (ic.min() < 0 or ic.max() >= n_classes):  # before bincount, which rejects negatives
        raise ValueError(f"instance_class values must be in [0, {n_classes}), got {ic.min()}..{ic.max()}")
    counts = torch.bincount(ic, minlength=n_classes)
    if (counts == 0).any():
        raise ValueError(f"classes {torch.nonzero(counts == 0).flatten().tolist()} have no instance")
    out = []
    for s in range(0, mu_i.shape[0], chunk):
        ll = gaussian_class_loglik(mu_i[s:s + chunk], instance_means)          # (n, L_i)
        out.append(torch.stack([ll[:, ic == c].logsumexp(1) for c in range(n_classes)], 1)
                   - counts.to(ll.dtype).log()[None])
    return torch.cat(out) if out else torch.zeros(0, n_classes)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
