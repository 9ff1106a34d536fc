"""Seeded procedural furniture for the ten ModelNet10 classes (the embedded default data source).

Every shape is assembled from closed convex primitives (boxes, prisms of convex polygons, tapered
cylinders, lofted ellipse stacks, ellipsoids, hollow "cups") that are simply concatenated (no boolean
operations). Each class has several structural *families* (e.g. a chair on four legs, on a pedestal
with a star base, or on sled runners) and many discrete and continuous options within a family, so
that instances differ in structure and proportions, not only in scale. ``mesh.metadata["variant"]``
names the discrete choices made for an instance. Families per class:

* chair: four legs (square / round / turned; straight or splayed; stretchers, apron), office pedestal
  with a 4/5-arm star base (casters or glides), sled runners, cantilever tube; no arms / arm posts /
  arm panels; solid, vertical-slat, ladder (horizontal rails), panel-on-posts or rounded back; tilt.
* table: rectangular / rounded / round / oval top; four legs (apron or ring apron, lower shelf,
  H- or X-stretchers), tripod, pedestal (disc / cross / plate foot), twin pedestals, trestle.
* desk: one or two drawer pedestals (plinth / legs / flush; 2-4 drawers), four legs, slab ends,
  T-leg frame; modesty panel, centre drawer or keyboard tray.
* bed: legs / platform / under-bed drawers / frame on posts; solid, slatted, upholstered or framed
  headboard (or none for low beds); footboard none / low / panel; pillows, blanket.
* sofa: arms on both / one / no side (box, rolled, thin, low, sloped); 1-4 seat cushions; solid,
  cushioned or rounded back; legs, skirt or plinth.
* dresser / night_stand: panel carcass on plinth / legs / tall legs / bun feet / flush; drawer grids
  (graded rows, split top row), door column, open shelf (top / middle / bottom), drawer + door;
  knob / bar / cup / no handles; optional mirror (rect / oval / arched) on dressers.
* monitor: aspect 4:3 ... 21:9, flat or curved (segments), bezel and chin, back housing, tilt;
  rectangular / round / oval / V base or feet; straight, round, slanted or arm neck.
* bathtub: rectangular / rounded / oval / one-round-end hollow tub; skirted (with apron), clawfoot
  (claw / ball / block feet), plinth or flat freestanding (tapered walls, rolled lip); faucet, headrest.
* toilet: floor tank, wall-hung on an installation panel, one-piece, tankless with flush valve;
  elongated / round / square bowl on a tapered, elliptic or straight base; seat ring, lid down / up.

Known gaps: the desk height range of the catalogue (0.72-0.78 m) leaves no room for a hutch, and the
sofa depth range (0.80-1.00 m) none for an L-shaped sofa, so neither is generated.

Meshes are built directly in the object frame of :mod:`vfe.catalogue` (metres, z up, standing on
z = 0, footprint centred, long side along x, front towards -y) and finally scaled per axis to an
overall size drawn from :data:`vfe.catalogue.SIZE_RANGES` (the scale factors are close to one: parts
are laid out for that size already).

Determinism: :func:`generate` uses only ``np.random.default_rng(seed)``; no global random state is
read or written.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np
import trimesh

from vfe.catalogue import MODELNET10_CLASSES, SIZE_RANGES, class_index
from vfe.meshes.item import MeshItem, register_source

#: Bump whenever the meshes produced for a given (class, seed) change.
GENERATOR_VERSION: int = 1

_TAU = 2.0 * np.pi

# --------------------------------------------------------------------------------------------------
# 2-D convex outlines (counter-clockwise, seen from +z)
# --------------------------------------------------------------------------------------------------


def _rect(w: float, d: float) -> np.ndarray:
    hw, hd = 0.5 * w, 0.5 * d
    return np.array([[-hw, -hd], [hw, -hd], [hw, hd], [-hw, hd]], dtype=float)


def _ellipse(a: float, b: float, n: int = 16) -> np.ndarray:
    t = np.linspace(0.0, _TAU, n, endpoint=False)
    return np.stack([a * np.cos(t), b * np.sin(t)], axis=1)


def _superellipse(a: float, b: float, p: float, n: int = 24) -> np.ndarray:
    """|x/a|^p + |y/b|^p = 1 (p = 2: ellipse; large p: rounded rectangle). Convex for p >= 1."""
    t = np.linspace(0.0, _TAU, n, endpoint=False) + np.pi / n
    c, s = np.cos(t), np.sin(t)
    e = 2.0 / p
    return np.stack([a * np.sign(c) * np.abs(c) ** e, b * np.sign(s) * np.abs(s) ** e], axis=1)


def _rounded_rect(w: float, d: float, radii, n_corner: int = 4) -> np.ndarray:
    """Rectangle w x d with rounded corners; ``radii`` a float or (br, tr, tl, bl)."""
    r = np.broadcast_to(np.asarray(radii, dtype=float), (4,)).copy()
    r = np.clip(r, 1e-3, 0.49 * min(w, d))
    hw, hd = 0.5 * w, 0.5 * d
    centres = [
        (hw - r[0], -hd + r[0]),
        (hw - r[1], hd - r[1]),
        (-hw + r[2], hd - r[2]),
        (-hw + r[3], -hd + r[3]),
    ]
    pts = []
    for k, (cx, cy) in enumerate(centres):
        a0 = -0.5 * np.pi + k * 0.5 * np.pi
        t = np.linspace(a0, a0 + 0.5 * np.pi, n_corner + 1)
        pts.append(np.stack([cx + r[k] * np.cos(t), cy + r[k] * np.sin(t)], axis=1))
    return np.concatenate(pts, axis=0)


# --------------------------------------------------------------------------------------------------
# 3-D primitives: each returns (vertices (n, 3), faces (m, 3)) with outward-facing triangles
# --------------------------------------------------------------------------------------------------


def _loft(rings: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Closed solid through a stack of rings (each (k, 3), CCW seen from the top end), bottom first;
    the two end rings are closed by fans (they must be convex)."""
    m, k = len(rings), len(rings[0])
    v = np.concatenate(rings, axis=0)
    i = np.arange(k)
    i1 = (i + 1) % k
    j = np.arange(m - 1)[:, None] * k
    a, b, c, d = j + i, j + i1, j + k + i1, j + k + i
    side = np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)], axis=0).reshape(-1, 3)
    f = np.arange(1, k - 1)
    bottom = np.stack([np.zeros_like(f), f + 1, f], axis=1)
    top = np.stack([np.zeros_like(f), f, f + 1], axis=1) + (m - 1) * k
    return v, np.concatenate([side, bottom, top], axis=0)


def _ring(poly: np.ndarray, z: float, scale=1.0, offset=(0.0, 0.0)) -> np.ndarray:
    p = poly * np.asarray(scale, dtype=float) + np.asarray(offset, dtype=float)
    return np.column_stack([p, np.full(len(p), z)])


def _prism(poly: np.ndarray, z0: float, z1: float, top_scale=1.0, top_offset=(0.0, 0.0), centre=(0.0, 0.0)):
    c = np.asarray(centre, dtype=float)
    return _loft(
        [_ring(poly, z0, 1.0, c), _ring(poly, z1, top_scale, c + np.asarray(top_offset, dtype=float))]
    )


def _box(lo, hi):
    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    lo, hi = np.minimum(lo, hi), np.maximum(lo, hi)
    c = 0.5 * (lo + hi)
    return _prism(_rect(hi[0] - lo[0], hi[1] - lo[1]), lo[2], hi[2], centre=c[:2])


def _cbox(centre, size):
    c, s = np.asarray(centre, dtype=float), 0.5 * np.asarray(size, dtype=float)
    return _box(c - s, c + s)


def _frame(w: np.ndarray):
    """Right-handed frame (u, v, w) with u as close to world x as possible (or y if w is along x)."""
    ref = np.array([1.0, 0.0, 0.0]) if abs(w[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = ref - np.dot(ref, w) * w
    u /= np.linalg.norm(u)
    return u, np.cross(w, u), w


def _seg(p0, p1, poly: np.ndarray, scale1=1.0):
    """Prism of ``poly`` (cross-section) from point p0 to point p1, section scaled by ``scale1`` at p1."""
    p0, p1 = np.asarray(p0, dtype=float), np.asarray(p1, dtype=float)
    axis = p1 - p0
    length = float(np.linalg.norm(axis))
    v, f = _prism(poly, 0.0, length, top_scale=scale1)
    u, vv, w = _frame(axis / length)
    return p0 + v[:, :1] * u + v[:, 1:2] * vv + v[:, 2:3] * w, f


def _cyl(p0, p1, r: float, n: int = 12, scale1=1.0):
    return _seg(p0, p1, _ellipse(r, r, n), scale1)


def _sbar(p0, p1, w: float, d: float | None = None, scale1=1.0):
    return _seg(p0, p1, _rect(w, w if d is None else d), scale1)


def _ellipsoid(centre, radii, nu: int = 12, nv: int = 7):
    theta = np.pi * (1.0 - (np.arange(nv) + 0.5) / nv)
    circ = _ellipse(1.0, 1.0, nu)
    rings = [np.column_stack([circ * np.sin(t), np.full(nu, np.cos(t))]) for t in theta]
    v, f = _loft(rings)
    return v * np.asarray(radii, dtype=float) + np.asarray(centre, dtype=float), f


def _cup(outer: Sequence[np.ndarray], inner: Sequence[np.ndarray]):
    """Closed hollow vessel: ``outer`` rings bottom to top, ``inner`` rings top (the opening) to bottom
    (the inner floor); all rings with the same vertex count."""
    k = len(outer[0])
    rings = list(outer) + list(inner)
    m = len(rings)
    v = np.concatenate(rings, axis=0)
    i = np.arange(k)
    i1 = (i + 1) % k
    j = np.arange(m - 1)[:, None] * k
    a, b, c, d = j + i, j + i1, j + k + i1, j + k + i
    # Going up the outside, across the rim inwards and down the inside keeps the same winding rule, so
    # the inner walls face the cavity.
    side = np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)], axis=0).reshape(-1, 3)
    f = np.arange(1, k - 1)
    bottom = np.stack([np.zeros_like(f), f + 1, f], axis=1)
    floor = np.stack([np.zeros_like(f), f, f + 1], axis=1) + (m - 1) * k  # faces up, into the cavity
    return v, np.concatenate([side, bottom, floor], axis=0)


def _rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=float)


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=float)


class _Parts:
    """Accumulates primitives (optionally under a rigid transform) and the variant tags."""

    def __init__(self) -> None:
        self.v: list[np.ndarray] = []
        self.f: list[np.ndarray] = []
        self.tags: list[str] = []
        self._n = 0

    def add(self, vf, rot: np.ndarray | None = None, pivot=(0.0, 0.0, 0.0)) -> None:
        v, f = vf
        if rot is not None:
            p = np.asarray(pivot, dtype=float)
            v = (v - p) @ rot.T + p
        self.v.append(v)
        self.f.append(f + self._n)
        self._n += len(v)

    def extend(self, other: _Parts, rot: np.ndarray | None = None, pivot=(0.0, 0.0, 0.0)) -> None:
        for v, f, base in zip(other.v, other.f, other._bases()):
            self.add((v, f - base), rot, pivot)

    def _bases(self) -> list[int]:
        out, n = [], 0
        for v in self.v:
            out.append(n)
            n += len(v)
        return out

    def tag(self, *names: str) -> None:
        self.tags.extend(str(x) for x in names)


class _R:
    """Thin wrapper over a Generator with the draws used below."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.g = rng

    def u(self, a: float, b: float) -> float:
        return float(self.g.uniform(a, b))

    def coin(self, p: float = 0.5) -> bool:
        return bool(self.g.random() < p)

    def pick(self, options: Sequence, p: Sequence[float] | None = None):
        if p is not None:
            w = np.asarray(p, dtype=float)
            return options[int(self.g.choice(len(options), p=w / w.sum()))]
        return options[int(self.g.integers(len(options)))]

    def int(self, lo: int, hi: int) -> int:
        """Uniform integer in [lo, hi] (inclusive)."""
        return int(self.g.integers(lo, hi + 1))


# --------------------------------------------------------------------------------------------------
# Shared components
# --------------------------------------------------------------------------------------------------


def _leg(parts: _Parts, r: _R, top, bottom, w: float, shape: str, taper: float = 1.0) -> None:
    """A leg from ``top`` (x, y, z) to ``bottom`` (x, y, z), cross-section ``shape``."""
    if shape == "round":
        parts.add(_cyl(top, bottom, 0.5 * w, 10, taper))
    elif shape == "turned":
        top, bottom = np.asarray(top, float), np.asarray(bottom, float)
        n = 10
        ts = np.array([0.0, 0.12, 0.18, 0.35, 0.55, 0.75, 0.92, 1.0])
        rs = 0.5 * w * np.array([1.0, 1.0, 0.7, 0.85, 0.6, 0.75, 0.55, 0.5])
        circ = _ellipse(1.0, 1.0, n)
        axis = bottom - top
        u, vv, ww = _frame(axis / np.linalg.norm(axis))
        rings = []
        for t, rad in zip(ts, rs):
            c = top + t * axis
            rings.append(c + rad * (circ[:, :1] * u + circ[:, 1:2] * vv))
        parts.add(_loft(rings))
    else:  # square
        parts.add(_sbar(top, bottom, w, w, taper))


def _handle(parts: _Parts, style: str, x: float, y_front: float, z: float, width: float) -> None:
    """A drawer/door handle on a front whose face is the plane y = y_front (facing -y)."""
    if style == "knob":
        parts.add(_cyl((x, y_front + 0.002, z), (x, y_front - 0.022, z), 0.011, 8, 1.3))
    elif style == "bar":
        L = min(0.16, 0.45 * width)
        parts.add(_box((x - 0.5 * L, y_front - 0.028, z - 0.007), (x + 0.5 * L, y_front - 0.018, z + 0.007)))
        for sx in (-0.45 * L, 0.45 * L):
            parts.add(
                _box(
                    (x + sx - 0.005, y_front - 0.02, z - 0.005), (x + sx + 0.005, y_front + 0.002, z + 0.005)
                )
            )
    elif style == "cup":
        parts.add(_box((x - 0.04, y_front - 0.015, z - 0.015), (x + 0.04, y_front + 0.002, z + 0.012)))
    elif style == "vbar":
        parts.add(_box((x - 0.007, y_front - 0.028, z - 0.08), (x + 0.007, y_front - 0.018, z + 0.08)))
        parts.add(_box((x - 0.005, y_front - 0.02, z - 0.07), (x + 0.005, y_front + 0.002, z - 0.06)))
        parts.add(_box((x - 0.005, y_front - 0.02, z + 0.06), (x + 0.005, y_front + 0.002, z + 0.07)))
    # "none": push-to-open fronts


def _drawer_front(parts: _Parts, x0, x1, z0, z1, y_face: float, prot: float, gap: float) -> None:
    parts.add(_box((x0 + gap, y_face - prot, z0 + gap), (x1 - gap, y_face + 0.01, z1 - gap)))


def _drawer_stack(parts, r: _R, x0, x1, z0, z1, y_face, n, handle, prot, gap, graded: bool):
    """n drawers between z0 and z1 (graded: lower drawers taller)."""
    if graded and n > 1:
        w = 1.0 + 0.18 * np.arange(n)[::-1]
    else:
        w = np.ones(n)
    edges = z0 + (z1 - z0) * np.concatenate([[0.0], np.cumsum(w) / w.sum()])
    for k in range(n):
        a, b = edges[k], edges[k + 1]
        _drawer_front(parts, x0, x1, a, b, y_face, prot, gap)
        zc = 0.5 * (a + b) if (b - a) < 0.25 else b - 0.07
        if handle in ("knob", "cup") and (x1 - x0) > 0.5:
            for xc in (x0 + 0.27 * (x1 - x0), x0 + 0.73 * (x1 - x0)):
                _handle(parts, handle, xc, y_face - prot, zc, x1 - x0)
        else:
            _handle(parts, handle, 0.5 * (x0 + x1), y_face - prot, zc, x1 - x0)


# --------------------------------------------------------------------------------------------------
# Classes
# --------------------------------------------------------------------------------------------------


def _chair(r: _R, L: float, D: float, H: float) -> _Parts:
    p = _Parts()
    base = r.pick(["legs4", "pedestal", "sled", "cantilever"], p=[0.55, 0.25, 0.1, 0.1])
    arms = r.pick(["none", "posts", "panel"], p=[0.6, 0.28, 0.12])
    if base in ("pedestal", "cantilever") and arms == "panel":
        arms = "posts"
    p.tag(base, "arms-" + arms)
    seat_h = r.u(0.40, 0.48)
    seat_t = r.u(0.05, 0.10) if base == "pedestal" else r.u(0.025, 0.07)
    tilt = r.u(0.0, 0.28)
    back_t = r.u(0.02, 0.06)
    arm_w = r.u(0.04, 0.08) if arms != "none" else 0.0
    seat_w = L - 2 * arm_w
    back_len = H - seat_h
    seat_d = max(0.34, D - np.tan(tilt) * back_len)
    y0 = -0.5 * D
    yr = y0 + seat_d
    seat_shape = r.pick(["rect", "rounded", "trapezoid"])
    p.tag("seat-" + seat_shape)
    if seat_shape == "rect":
        poly = _rect(seat_w, seat_d)
    elif seat_shape == "rounded":
        poly = _rounded_rect(seat_w, seat_d, r.u(0.03, 0.12))
    else:  # wider at the front
        k = r.u(0.8, 0.92)
        poly = np.array(
            [
                [-0.5 * seat_w, -0.5 * seat_d],
                [0.5 * seat_w, -0.5 * seat_d],
                [0.5 * k * seat_w, 0.5 * seat_d],
                [-0.5 * k * seat_w, 0.5 * seat_d],
            ]
        )
    p.add(_prism(poly, seat_h - seat_t, seat_h, centre=(0.0, y0 + 0.5 * seat_d)))
    z_under = seat_h - seat_t
    inset = r.u(0.015, 0.05)
    hx = 0.5 * seat_w * (0.88 if seat_shape == "trapezoid" else 1.0)

    # --- base
    if base == "legs4":
        leg_w = r.u(0.025, 0.055)
        shape = r.pick(["square", "round", "turned"], p=[0.45, 0.4, 0.15])
        splay = r.u(0.015, 0.05) if r.coin(0.4) else 0.0
        taper = r.u(0.6, 1.0) if shape != "turned" else 1.0
        p.tag("leg-" + shape, "splay" if splay else "straight")
        xs = 0.5 * seat_w - inset - 0.5 * leg_w - splay
        xr = hx - inset - 0.5 * leg_w - splay
        feet = []
        for x, y in ((xs, y0 + inset + 0.5 * leg_w + splay), (xr, yr - inset - 0.5 * leg_w - splay)):
            for sx in (-1, 1):
                sy = -1 if y < 0.5 * (y0 + yr) else 1
                top = (sx * x, y, z_under)
                bot = (sx * (x + splay), y + sy * splay, 0.0)
                _leg(p, r, top, bot, leg_w, shape, taper)
                feet.append((top, bot))
        if r.coin(0.35):
            p.tag("stretchers")
            zs = r.u(0.12, 0.22)
            f = zs / z_under
            pts = [np.asarray(b) + (np.asarray(t) - np.asarray(b)) * f for t, b in feet]
            sw = 0.6 * leg_w
            p.add(_sbar(pts[0], pts[2], sw))  # left side front-rear
            p.add(_sbar(pts[1], pts[3], sw))
            if r.coin(0.5):
                p.add(_sbar(pts[0], pts[1], sw))
        if r.coin(0.5):
            p.tag("apron")
            ah = r.u(0.04, 0.09)
            at = 0.02
            p.add(_box((-xs, y0 + inset, z_under - ah), (xs, y0 + inset + at, z_under)))
            p.add(_box((-xr, yr - inset - at, z_under - ah), (xr, yr - inset, z_under)))
            p.add(
                _box(
                    (-xs - 0.5 * leg_w, y0 + inset, z_under - ah),
                    (-xs - 0.5 * leg_w + at, yr - inset, z_under),
                )
            )
            p.add(
                _box(
                    (xs + 0.5 * leg_w - at, y0 + inset, z_under - ah), (xs + 0.5 * leg_w, yr - inset, z_under)
                )
            )
    elif base == "pedestal":
        n_arm = r.pick([5, 5, 4])
        R = 0.5 * min(L, seat_d) * r.u(0.85, 1.0)
        hub_z = r.u(0.07, 0.11)
        casters = r.coin(0.75)
        p.tag(f"star{n_arm}", "casters" if casters else "glides")
        cr = 0.025
        col_r = r.u(0.02, 0.035)
        p.add(_cyl((0, 0.5 * (y0 + yr), hub_z - 0.03), (0, 0.5 * (y0 + yr), z_under - 0.04), col_r, 12))
        p.add(_cyl((0, 0.5 * (y0 + yr), hub_z - 0.04), (0, 0.5 * (y0 + yr), hub_z + 0.04), col_r * 1.8, 12))
        p.add(_cbox((0, 0.5 * (y0 + yr), z_under - 0.025), (0.16, 0.16, 0.05)))
        a0 = r.u(0, _TAU)
        for k in range(n_arm):
            a = a0 + k * _TAU / n_arm
            tip = np.array([R * np.cos(a), 0.5 * (y0 + yr) + R * np.sin(a), 2 * cr if casters else 0.015])
            p.add(_sbar((0, 0.5 * (y0 + yr), hub_z), tip, 0.035, 0.03))
            if casters:
                p.add(_ellipsoid((tip[0], tip[1], cr), (cr, 0.7 * cr, cr), 8, 5))
            else:
                p.add(_cyl((tip[0], tip[1], 0.0), (tip[0], tip[1], 0.02), 0.02, 8))
    elif base == "sled":
        rr = r.u(0.01, 0.016)
        for sx in (-1, 1):
            x = sx * (0.5 * seat_w - inset)
            yf, yb = y0 + 0.02, yr - 0.03
            p.add(_cyl((x, yf - 0.02, rr), (x, yb, rr), rr, 8))
            p.add(_cyl((x, yf, rr), (x, yf + 0.03, z_under), rr, 8))
            p.add(_cyl((x, yb, rr), (x, yb - 0.03, z_under), rr, 8))
    else:  # cantilever: tube runs along the floor, up at the front, under the seat
        rr = r.u(0.01, 0.016)
        for sx in (-1, 1):
            x = sx * (0.5 * seat_w - inset)
            yf, yb = y0 + r.u(0.03, 0.08), yr - 0.02
            p.add(_cyl((x, yb, rr), (x, yf, rr), rr, 8))
            p.add(_cyl((x, yf, rr), (x, yf - 0.02, z_under), rr, 8))
            p.add(_cyl((x, yf - 0.02, z_under - rr), (x, yr - 0.05, z_under - rr), rr, 8))
        p.add(_cyl((-0.5 * seat_w + inset, yb, rr), (0.5 * seat_w - inset, yb, rr), rr, 8))

    # --- back (built upright at the rear edge, then tilted back about the seat's rear edge)
    back = _Parts()
    style = r.pick(["solid", "slats_v", "rails_h", "panel_gap", "rounded"], p=[0.3, 0.2, 0.17, 0.18, 0.15])
    p.tag("back-" + style)
    top = seat_h + back_len / max(np.cos(tilt), 0.5)
    by0, by1 = yr - back_t, yr
    bw = 2 * hx
    post_w = r.u(0.025, 0.045)
    if style == "solid":
        back.add(_box((-0.5 * bw, by0, seat_h - 0.01), (0.5 * bw, by1, top)))
    elif style == "rounded":
        hgt = r.u(0.55, 0.85) * (top - seat_h)
        gap = top - seat_h - hgt
        zc = top - 0.5 * hgt
        pe = r.u(2.5, 6.0)
        back.add(_seg((0, by0, zc), (0, by1, zc), _superellipse(0.5 * bw, 0.5 * hgt, pe, 24)))
        if gap > 0.02:
            for sx in (-1, 1):
                back.add(_box((sx * 0.3 * bw - 0.02, by0, seat_h - 0.01), (sx * 0.3 * bw + 0.02, by1, zc)))
    else:
        for sx in (-1, 1):
            back.add(
                _box(
                    (sx * 0.5 * bw - (post_w if sx > 0 else 0), by0, seat_h - 0.01),
                    (sx * 0.5 * bw + (post_w if sx < 0 else 0), by1, top),
                )
            )
        inner0, inner1 = -0.5 * bw + post_w, 0.5 * bw - post_w
        if style == "slats_v":
            rail = r.u(0.04, 0.09)
            back.add(_box((inner0, by0, top - rail), (inner1, by1, top)))
            low = seat_h + r.u(0.05, 0.15)
            back.add(_box((inner0, by0 + 0.003, low - 0.03), (inner1, by1 - 0.003, low)))
            n = r.int(2, 7)
            sw = r.u(0.015, 0.6 * (inner1 - inner0) / (n + 1))
            xs = np.linspace(inner0, inner1, n + 2)[1:-1]
            for x in xs:
                back.add(_box((x - 0.5 * sw, by0 + 0.004, low), (x + 0.5 * sw, by1 - 0.004, top - rail)))
            p.tag(f"slats{n}")
        elif style == "rails_h":
            n = r.int(2, 5)
            rh = r.u(0.025, 0.06)
            zs = np.linspace(top - 0.5 * rh, seat_h + r.u(0.12, 0.3) * (top - seat_h), n)
            for z in zs:
                back.add(_box((inner0, by0 + 0.003, z - 0.5 * rh), (inner1, by1 - 0.003, z + 0.5 * rh)))
            p.tag(f"rails{n}")
        else:  # panel_gap: upholstered panel on two posts, open below
            hgt = r.u(0.45, 0.7) * (top - seat_h)
            back.add(_box((inner0 - 0.5 * post_w, by0 - 0.01, top - hgt), (inner1 + 0.5 * post_w, by1, top)))
    p.extend(back, _rot_x(-tilt), pivot=(0.0, yr, seat_h))

    # --- arms
    if arms != "none":
        arm_h = seat_h + r.u(0.17, 0.27)
        ya, yb = y0 + r.u(0.02, 0.08), yr - 0.02
        for sx in (-1, 1):
            x0 = sx * 0.5 * seat_w
            x1 = sx * (0.5 * seat_w + arm_w)
            lo, hi = min(x0, x1), max(x0, x1)
            xc = 0.5 * (lo + hi)
            if arms == "panel":
                p.add(_box((lo, ya, 0.0 if base == "legs4" and r.coin(0.3) else z_under), (hi, yb, arm_h)))
            else:
                p.add(_box((lo, ya, arm_h - 0.03), (hi, yb, arm_h)))
                if base == "pedestal":
                    p.add(
                        _box(
                            (xc - 0.015 - sx * 0.5 * arm_w, 0.5 * (ya + yb) - 0.03, z_under - 0.02),
                            (xc + 0.015 - sx * 0.5 * arm_w, 0.5 * (ya + yb) + 0.03, arm_h - 0.03),
                        )
                    )
                else:
                    p.add(
                        _box((xc - 0.015, ya + 0.02, z_under - 0.02), (xc + 0.015, ya + 0.05, arm_h - 0.03))
                    )
                    if base == "legs4":
                        p.add(_box((lo, yb - 0.04, z_under), (hi, yb, arm_h - 0.03)))
    return p


def _table_top_poly(r: _R, shape: str, L: float, D: float) -> np.ndarray:
    if shape == "rect":
        return _rect(L, D)
    if shape == "rounded":
        return _rounded_rect(L, D, r.u(0.02, 0.2), 4)
    if shape == "round":
        return _ellipse(0.5 * L, 0.5 * D, 32)
    return _superellipse(0.5 * L, 0.5 * D, r.u(2.0, 4.0), 32)  # oval / rounded oval


def _four_legs(p: _Parts, r: _R, L, D, z_top, shape_top, inset, leg_w, leg_shape, splay, taper, n=4):
    """Legs under a top of size L x D; returns the leg top points."""
    if shape_top in ("round", "oval"):
        k = r.u(0.55, 0.72)
        if n == 3:
            angles = np.array([90.0, 210.0, 330.0]) * np.pi / 180 + np.pi
        else:
            angles = np.array([45.0, 135.0, 225.0, 315.0]) * np.pi / 180
        tops = [(k * 0.5 * L * np.cos(a), k * 0.5 * D * np.sin(a)) for a in angles]
    else:
        x = 0.5 * L - inset - 0.5 * leg_w - splay
        y = 0.5 * D - inset - 0.5 * leg_w - splay
        tops = [(-x, -y), (x, -y), (x, y), (-x, y)]
    out = []
    for x, y in tops:
        sx, sy = np.sign(x) or 1.0, np.sign(y) or 1.0
        t = (x, y, z_top)
        b = (x + sx * splay, y + sy * splay, 0.0)
        _leg(p, r, t, b, leg_w, leg_shape, taper)
        out.append((np.array(t), np.array(b)))
    return out


def _table(r: _R, L: float, D: float, H: float) -> tuple[_Parts, tuple[float, float, float]]:
    p = _Parts()
    shape = r.pick(["rect", "rounded", "round", "oval"], p=[0.4, 0.2, 0.2, 0.2])
    if shape == "round":
        L = D = r.u(0.8, 1.0)
    support = r.pick(["legs4", "pedestal", "trestle"], p=[0.6, 0.25, 0.15])
    if shape == "round" and support == "trestle":
        support = "tripod"
    if support == "pedestal" and L > 1.3 and shape != "round":
        support = "pedestal2"
    p.tag(shape, support)
    top_t = r.u(0.02, 0.06)
    z_top = H - top_t
    p.add(_prism(_table_top_poly(r, shape, L, D), z_top, H, top_scale=r.pick([1.0, 1.0, 0.985])))
    if support in ("legs4", "tripod"):
        leg_w = r.u(0.035, 0.08)
        leg_shape = r.pick(["square", "round", "turned"], p=[0.5, 0.35, 0.15])
        splay = r.u(0.02, 0.08) if r.coin(0.3) or support == "tripod" else 0.0
        taper = r.u(0.55, 1.0) if leg_shape != "turned" else 1.0
        inset = r.u(0.02, 0.12)
        p.tag("leg-" + leg_shape)
        legs = _four_legs(
            p, r, L, D, z_top, shape, inset, leg_w, leg_shape, splay, taper, 3 if support == "tripod" else 4
        )
        if support == "legs4" and shape in ("rect", "rounded") and r.coin(0.6):
            p.tag("apron")
            ah = r.u(0.05, 0.12)
            x = 0.5 * L - inset - 0.5 * leg_w - splay
            y = 0.5 * D - inset - 0.5 * leg_w - splay
            at = 0.02
            for sy in (-1, 1):
                p.add(_box((-x, sy * y - 0.5 * at, z_top - ah), (x, sy * y + 0.5 * at, z_top)))
            for sx in (-1, 1):
                p.add(_box((sx * x - 0.5 * at, -y, z_top - ah), (sx * x + 0.5 * at, y, z_top)))
        elif support == "legs4" and shape in ("round", "oval") and r.coin(0.4):
            p.tag("ring-apron")
            ah = r.u(0.04, 0.09)
            k = np.linalg.norm(legs[0][0][:2] / np.array([0.5 * L, 0.5 * D]))
            outer = _ellipse(k * 0.5 * L + 0.02, k * 0.5 * D + 0.02, 24)
            inner = _ellipse(k * 0.5 * L, k * 0.5 * D, 24)
            p.add(
                _cup(
                    [_ring(outer, z_top - ah), _ring(outer, z_top)],
                    [_ring(inner, z_top), _ring(inner, z_top - ah)],
                )
            )
        if support == "legs4" and r.coin(0.45):
            zs = r.u(0.1, 0.25)
            f = zs / z_top
            pts = [b + (t - b) * f for t, b in legs]
            if r.coin(0.5) and shape in ("rect", "rounded"):
                p.tag("shelf")
                lo = np.min(pts, axis=0)
                hi = np.max(pts, axis=0)
                p.add(_box((lo[0], lo[1], zs - 0.02), (hi[0], hi[1], zs)))
            else:
                p.tag("stretchers")
                sw = 0.5 * leg_w
                if r.coin(0.5):  # H-stretcher
                    p.add(_sbar(pts[0], pts[3], sw))
                    p.add(_sbar(pts[1], pts[2], sw))
                    p.add(_sbar(0.5 * (pts[0] + pts[3]), 0.5 * (pts[1] + pts[2]), sw))
                else:  # X-stretcher
                    p.add(_sbar(pts[0], pts[2], sw))
                    p.add(_sbar(pts[1], pts[3], sw))
    elif support in ("pedestal", "pedestal2"):
        col = r.pick(["round", "square", "tapered"])
        foot = r.pick(["disc", "cross", "square_plate"])
        p.tag("col-" + col, "foot-" + foot)
        col_r = r.u(0.04, 0.1)
        xs = [0.0] if support == "pedestal" else [-r.u(0.22, 0.32) * L, 0.0]
        if support == "pedestal2":
            xs[1] = -xs[0]
        fr = 0.5 * min(L, D) * r.u(0.5, 0.85)
        base_h = r.u(0.02, 0.06)
        for x in xs:
            if col == "square":
                p.add(_box((x - col_r, -col_r, base_h), (x + col_r, col_r, z_top)))
            else:
                p.add(
                    _cyl(
                        (x, 0, base_h),
                        (x, 0, z_top),
                        col_r * (1.6 if col == "tapered" else 1.0),
                        16,
                        0.55 if col == "tapered" else 1.0,
                    )
                )
            p.add(_cyl((x, 0, z_top - 0.03), (x, 0, z_top), min(fr, 0.35 * D), 16))
            if foot == "disc":
                p.add(_cyl((x, 0, 0), (x, 0, base_h), fr, 24, 0.9))
            elif foot == "square_plate":
                p.add(_box((x - fr * 0.8, -fr * 0.8, 0), (x + fr * 0.8, fr * 0.8, base_h)))
            else:
                for k in range(4):
                    if support == "pedestal":
                        a, rad = np.pi / 4 + k * np.pi / 2, min(1.2 * fr, 0.48 * min(L, D))
                    elif k % 2:
                        continue  # pedestal pairs stand on T-feet along y
                    else:
                        a, rad = np.pi / 2 + k * np.pi / 2, min(1.2 * fr, 0.46 * D)
                    tip = (x + rad * np.cos(a), rad * np.sin(a), 0.0)
                    p.add(_sbar((x, 0, 0.0), tip, 0.06, 0.06))
                    p.add(
                        _box((tip[0] - 0.03, tip[1] - 0.03, 0), (tip[0] + 0.03, tip[1] + 0.03, base_h + 0.02))
                    )
        if support == "pedestal2":
            p.add(_box((xs[0], -0.03, r.u(0.15, 0.45)), (xs[1], 0.03, r.u(0.5, 0.6))))
    else:  # trestle
        inset = r.u(0.08, 0.2) * L
        fw = r.u(0.05, 0.09)
        style = r.pick(["slab", "posts"])
        p.tag("trestle-" + style)
        fl = r.u(0.75, 0.95) * D
        for sx in (-1, 1):
            x = sx * (0.5 * L - inset)
            p.add(_box((x - 0.5 * fw, -0.5 * fl, 0.0), (x + 0.5 * fw, 0.5 * fl, r.u(0.04, 0.08))))
            p.add(_box((x - 0.5 * fw, -0.4 * fl, z_top - 0.05), (x + 0.5 * fw, 0.4 * fl, z_top)))
            if style == "slab":
                p.add(_box((x - 0.02, -0.2 * fl, 0.03), (x + 0.02, 0.2 * fl, z_top - 0.04)))
            else:
                for sy in (-1, 1):
                    p.add(
                        _box(
                            (x - 0.025, sy * 0.25 * fl - 0.025, 0.03),
                            (x + 0.025, sy * 0.25 * fl + 0.025, z_top - 0.04),
                        )
                    )
        zb = r.u(0.2, 0.45)
        p.add(_box((-(0.5 * L - inset), -0.025, zb - 0.04), (0.5 * L - inset, 0.025, zb + 0.04)))
    return p, (L, D, H)


def _desk(r: _R, L: float, D: float, H: float) -> _Parts:
    p = _Parts()
    config = r.pick(["ped1", "ped2", "legs", "panels", "frame"], p=[0.28, 0.2, 0.2, 0.16, 0.16])
    p.tag(config)
    top_t = r.u(0.022, 0.05)
    z_top = H - top_t
    p.add(_prism(_rounded_rect(L, D, r.u(0.005, 0.05), 2) if r.coin(0.4) else _rect(L, D), z_top, H))
    handle = r.pick(["bar", "knob", "cup", "none"])
    prot = r.u(0.004, 0.015)
    gap = r.u(0.002, 0.006)
    yf = -0.5 * D + r.u(0.0, 0.03)  # carcass front face
    yb = 0.5 * D - r.u(0.0, 0.04)
    spans = []  # x-intervals occupied by supports

    def pedestal(x0: float, x1: float) -> None:
        plinth = r.pick(["plinth", "legs", "flush"])
        zb = {"plinth": r.u(0.04, 0.1), "legs": r.u(0.05, 0.12), "flush": 0.0}[plinth]
        t = 0.018
        if plinth == "plinth":
            p.add(_box((x0 + 0.02, yf + 0.03, 0), (x1 - 0.02, yb, zb)))
        elif plinth == "legs":
            for xx in (x0 + 0.03, x1 - 0.03):
                for yy in (yf + 0.03, yb - 0.03):
                    p.add(_cyl((xx, yy, 0), (xx, yy, zb), 0.015, 8))
        p.add(_box((x0, yf, zb), (x1, yb, zb + t)))
        p.add(_box((x0, yf, zb), (x0 + t, yb, z_top)))
        p.add(_box((x1 - t, yf, zb), (x1, yb, z_top)))
        p.add(_box((x0, yb - t, zb), (x1, yb, z_top)))
        n = r.int(2, 4)
        _drawer_stack(p, r, x0, x1, zb + t, z_top, yf, n, handle, prot, gap, graded=r.coin(0.5))
        spans.append((x0, x1))

    pw = r.u(0.3, 0.45) * (1.0 if L > 1.1 else 0.85)
    if config in ("ped1", "ped2"):
        left = r.coin(0.5)
        if config == "ped2" or not left:
            pedestal(0.5 * L - pw - r.u(0.0, 0.03), 0.5 * L - r.u(0.0, 0.03))
        if config == "ped2" or left:
            pedestal(-0.5 * L + r.u(0.0, 0.03), -0.5 * L + pw + r.u(0.0, 0.03))
        if config == "ped1":
            other = r.pick(["legs", "panel"])
            p.tag("other-" + other)
            xo = -0.5 * L + 0.03 if not left else 0.5 * L - 0.03
            if other == "panel":
                p.add(_box((xo - 0.015, yf, 0), (xo + 0.015, yb, z_top)))
                spans.append((xo - 0.015, xo + 0.015))
            else:
                for yy in (yf + 0.03, yb - 0.03):
                    p.add(_box((xo - 0.025, yy - 0.025, 0), (xo + 0.025, yy + 0.025, z_top)))
                spans.append((xo - 0.025, xo + 0.025))
    elif config == "legs":
        leg_w = r.u(0.035, 0.07)
        leg_shape = r.pick(["square", "round"])
        inset = r.u(0.02, 0.06)
        _four_legs(p, r, L, D, z_top, "rect", inset, leg_w, leg_shape, 0.0, r.u(0.7, 1.0))
        x = 0.5 * L - inset - 0.5 * leg_w
        spans += [(-x - 0.5 * leg_w, -x + 0.5 * leg_w), (x - 0.5 * leg_w, x + 0.5 * leg_w)]
        p.tag("leg-" + leg_shape)
        if r.coin(0.5):
            p.tag("apron")
            y = 0.5 * D - inset - 0.5 * leg_w
            p.add(_box((-x, y - 0.01, z_top - 0.08), (x, y + 0.01, z_top)))
            for sx in (-1, 1):
                p.add(_box((sx * x - 0.01, -y, z_top - 0.08), (sx * x + 0.01, y, z_top)))
    elif config == "panels":
        th = r.u(0.02, 0.05)
        for sx in (-1, 1):
            x = sx * (0.5 * L - r.u(0.0, 0.03) - 0.5 * th)
            p.add(_box((x - 0.5 * th, yf, 0), (x + 0.5 * th, yb, z_top)))
            spans.append((x - 0.5 * th, x + 0.5 * th))
    else:  # frame: metal T-legs (foot bar along y + upright) like a bench desk
        for sx in (-1, 1):
            x = sx * (0.5 * L - r.u(0.05, 0.12))
            p.add(_box((x - 0.03, -0.45 * D, 0), (x + 0.03, 0.45 * D, 0.04)))
            p.add(_box((x - 0.03, -0.04, 0.04), (x + 0.03, 0.04, z_top - 0.04)))
            p.add(_box((x - 0.03, -0.42 * D, z_top - 0.04), (x + 0.03, 0.42 * D, z_top)))
            spans.append((x - 0.03, x + 0.03))
    spans.sort()
    xa, xb = spans[0][1], spans[-1][0]
    if r.coin(0.6) and xb - xa > 0.2:
        p.tag("modesty")
        mh = r.u(0.2, 0.45)
        ym = yb - r.u(0.01, 0.1)
        p.add(_box((xa, ym - 0.009, z_top - mh), (xb, ym + 0.009, z_top)))
    extra = r.pick(["none", "drawer", "tray"], p=[0.5, 0.3, 0.2])
    if extra == "drawer" and xb - xa > 0.5:
        p.tag("centre-drawer")
        w = min(0.6, 0.8 * (xb - xa))
        p.add(_box((-0.5 * w, yf, z_top - 0.09), (0.5 * w, yf + 0.4 * D, z_top)))
        _drawer_front(p, -0.5 * w, 0.5 * w, z_top - 0.09, z_top, yf, prot, gap)
        _handle(p, handle, 0.0, yf - prot, z_top - 0.045, w)
    elif extra == "tray" and xb - xa > 0.65:
        p.tag("keyboard-tray")
        w = min(0.65, 0.8 * (xb - xa))
        zt = z_top - r.u(0.06, 0.1)
        p.add(_box((-0.5 * w, yf + 0.02, zt - 0.015), (0.5 * w, yf + 0.02 + r.u(0.25, 0.35), zt)))
        for sx in (-1, 1):
            p.add(_box((sx * 0.5 * w - 0.01, yf + 0.05, zt), (sx * 0.5 * w + 0.01, yf + 0.45 * D, z_top)))
    return p


def _bed(r: _R, L: float, D: float, H: float) -> _Parts:
    p = _Parts()
    support = r.pick(["legs", "platform", "drawers", "frame_rails"], p=[0.35, 0.3, 0.15, 0.2])
    p.tag(support)
    mat_t = r.u(0.15, 0.3)
    mat_top = r.u(0.42, 0.62)
    has_head = H - mat_top > 0.12
    n_p = 2 if D > 1.25 else r.pick([1, 1, 2]) if D > 1.0 else 1
    n_p = n_p if r.coin(0.85) else 0
    if not has_head:
        mat_top = H - (0.09 if n_p else 0.0)  # pillows on top
    frame_top = max(0.08, mat_top - mat_t)
    mat_t = mat_top - frame_top
    head_t = r.u(0.04, 0.1)
    head_style = r.pick(["solid", "slats", "upholstered", "posts_panel"]) if has_head else "none"
    p.tag("head-" + head_style)
    x_head = 0.5 * L - head_t
    foot = r.pick(["none", "low", "panel"], p=[0.5, 0.3, 0.2])
    p.tag("foot-" + foot)
    foot_t = head_t if foot != "none" else 0.0
    fx0 = -0.5 * L + foot_t
    # frame / support
    side_h = r.u(0.08, 0.25)
    z_frame0 = frame_top - side_h if support in ("legs", "frame_rails") else 0.0
    if support == "legs":
        leg_w = r.u(0.04, 0.08)
        for x in (fx0 + 0.05, x_head - 0.05):
            for sy in (-1, 1):
                y = sy * (0.5 * D - 0.05)
                _leg(p, r, (x, y, z_frame0 + 0.01), (x, y, 0.0), leg_w, r.pick(["square", "round"]), 1.0)
        if D > 1.3:
            p.add(_box((-0.03, -0.03, 0), (0.03, 0.03, z_frame0 + 0.01)))
    p.add(
        _box(
            (fx0, -0.5 * D + (0.0 if support != "platform" else r.u(0.0, 0.05)), z_frame0),
            (x_head, 0.5 * D - (0.0 if support != "platform" else r.u(0.0, 0.05)), frame_top),
        )
    )
    if support == "frame_rails":
        for x in (fx0 + 0.03, x_head - 0.03):
            for sy in (-1, 1):
                p.add(
                    _box(
                        (x - 0.03, sy * (0.5 * D - 0.03) - 0.03, 0),
                        (x + 0.03, sy * (0.5 * D - 0.03) + 0.03, z_frame0),
                    )
                )
    if support == "drawers":
        nd = r.int(2, 3)
        xs = np.linspace(fx0 + 0.1, x_head - 0.1, nd + 1)
        for a, b in zip(xs[:-1], xs[1:]):
            p.add(_box((a + 0.02, -0.5 * D - 0.015, 0.04), (b - 0.02, -0.5 * D + 0.01, frame_top - 0.03)))
    # mattress (slightly inset, rounded corners)
    mi = r.u(0.0, 0.04)
    mpoly = _rounded_rect(x_head - fx0 - 2 * mi, D - 2 * mi, r.u(0.02, 0.08), 3)
    p.add(_prism(mpoly, frame_top, mat_top, top_scale=r.u(0.985, 1.0), centre=(0.5 * (fx0 + x_head), 0.0)))
    if r.coin(0.35):
        p.tag("blanket")
        bx0 = fx0 + mi - 0.01
        bx1 = bx0 + r.u(0.55, 0.8) * (x_head - fx0)
        hang = r.u(0.05, 0.2)
        p.add(_box((bx0, -0.5 * D + mi - 0.02, mat_top - hang), (bx1, 0.5 * D - mi + 0.02, mat_top + 0.02)))
    # pillows
    p.tag(f"pillows{n_p}")
    for k in range(n_p):
        pw = (D - 2 * mi - 0.1) / n_p - 0.05
        yc = -0.5 * (D - 2 * mi - 0.1) + (k + 0.5) * (D - 2 * mi - 0.1) / n_p
        ph = r.u(0.05, 0.09)
        p.add(_ellipsoid((x_head - 0.25, yc, mat_top + 0.4 * ph), (0.2, 0.5 * pw, ph), 12, 6))
    # headboard
    if has_head:
        zh0 = 0.0 if support != "legs" or r.coin(0.5) else z_frame0
        x0, x1 = x_head, 0.5 * L
        if head_style == "solid":
            p.add(_box((x0, -0.5 * D, zh0), (x1, 0.5 * D, H)))
        elif head_style == "upholstered":
            z_mid = r.u(0.6, 0.85) * H
            p.add(_box((x0, -0.5 * D, zh0), (x1, 0.5 * D, z_mid)))
            hh = H - z_mid
            p.add(
                _seg(
                    (x0, 0, z_mid + 0.5 * hh - 0.02),
                    (x1, 0, z_mid + 0.5 * hh - 0.02),
                    _superellipse(0.5 * D, 0.5 * hh + 0.02, r.u(2.2, 5.0), 28),
                )
            )
        else:
            pw = r.u(0.04, 0.08)
            for sy in (-1, 1):
                p.add(
                    _box(
                        (x0, sy * 0.5 * D - (pw if sy > 0 else 0), zh0),
                        (x1, sy * 0.5 * D + (pw if sy < 0 else 0), H),
                    )
                )
            rail = r.u(0.04, 0.1)
            p.add(_box((x0 + 0.005, -0.5 * D + pw, H - rail), (x1 - 0.005, 0.5 * D - pw, H - r.u(0.0, 0.03))))
            if head_style == "slats":
                n = r.int(4, 12)
                ys = np.linspace(-0.5 * D + pw, 0.5 * D - pw, n + 2)[1:-1]
                sw = r.u(0.02, 0.06)
                for y in ys:
                    p.add(
                        _box((x0 + 0.01, y - 0.5 * sw, mat_top - 0.05), (x1 - 0.01, y + 0.5 * sw, H - rail))
                    )
                p.tag(f"slats{n}")
            else:
                p.add(
                    _box(
                        (x0 + 0.01, -0.5 * D + pw, frame_top),
                        (x1 - 0.01, 0.5 * D - pw, H - rail - r.u(0.02, 0.1)),
                    )
                )
    if foot != "none":
        fz = mat_top + r.u(-0.1, 0.05) if foot == "low" else min(H, mat_top + r.u(0.1, 0.35))
        p.add(
            _box(
                (-0.5 * L, -0.5 * D, 0.0 if support != "legs" else z_frame0),
                (fx0, 0.5 * D, max(fz, frame_top + 0.05)),
            )
        )
        if foot == "panel" and r.coin(0.5):
            for sy in (-1, 1):
                p.add(
                    _box(
                        (-0.5 * L - 0.005, sy * 0.5 * D - 0.03, 0),
                        (fx0 + 0.005, sy * 0.5 * D + 0.03, min(H, fz + 0.04)),
                    )
                )
    return p


def _sofa(r: _R, L: float, D: float, H: float) -> _Parts:
    p = _Parts()
    arms = r.pick(["both", "both", "one", "none"])
    arm_style = r.pick(["box", "rolled", "thin", "low", "sloped"]) if arms != "none" else "none"
    base = r.pick(["legs", "skirt", "plinth"])
    p.tag("arms-" + arms, "arm-" + arm_style, base)
    seat_z = r.u(0.38, 0.48)
    back_t = r.u(0.12, 0.25)
    arm_w = {
        "box": r.u(0.12, 0.25),
        "rolled": r.u(0.15, 0.25),
        "thin": r.u(0.05, 0.1),
        "low": r.u(0.12, 0.22),
        "sloped": r.u(0.12, 0.2),
        "none": 0.0,
    }[arm_style]
    z0 = r.u(0.06, 0.18) if base == "legs" else (0.0 if base == "skirt" else r.u(0.02, 0.06))
    y0, y1 = -0.5 * D, 0.5 * D
    cush_t = r.u(0.08, 0.18)
    base_top = seat_z - cush_t
    side = r.pick([-1, 1])
    ax = []  # x intervals of the arms
    if arms == "both":
        ax = [(-0.5 * L, -0.5 * L + arm_w), (0.5 * L - arm_w, 0.5 * L)]
    elif arms == "one":
        ax = [(-0.5 * L, -0.5 * L + arm_w)] if side < 0 else [(0.5 * L - arm_w, 0.5 * L)]
    sx0 = ax[0][1] if ax and ax[0][0] < 0 else -0.5 * L
    sx1 = ax[-1][0] if ax and ax[-1][1] > 0 else 0.5 * L
    # base block
    p.add(
        _box(
            (-0.5 * L if base == "skirt" else sx0, y0 + 0.02, z0),
            (0.5 * L if base == "skirt" else sx1, y1, base_top),
        )
    )
    if base == "legs":
        leg = r.pick(["square", "round"])
        nlx = 3 if L > 2.0 else 2
        for x in np.linspace(-0.5 * L + 0.08, 0.5 * L - 0.08, nlx):
            for y in (y0 + 0.08, y1 - 0.08):
                _leg(p, r, (x, y, z0 + 0.01), (x, y, 0.0), r.u(0.03, 0.06), leg, r.u(0.6, 1.0))
    elif base == "plinth":
        p.add(_box((-0.5 * L + 0.05, y0 + 0.07, 0), (0.5 * L - 0.05, y1 - 0.05, z0 + 0.01)))
    # seat cushions
    n_c = r.pick([1, 2, 3, 3, 4]) if L > 1.9 else r.pick([1, 2, 2, 3])
    p.tag(f"cushions{n_c}")
    xs = np.linspace(sx0, sx1, n_c + 1)
    cg = r.u(0.003, 0.015)
    for a, b in zip(xs[:-1], xs[1:]):
        p.add(
            _prism(
                _rounded_rect(b - a - cg, y1 - back_t - y0, r.u(0.02, 0.06), 2),
                base_top,
                seat_z,
                centre=(0.5 * (a + b), 0.5 * (y0 + y1 - back_t)),
            )
        )
    # back
    back_style = r.pick(["solid", "cushions", "tight_rounded"])
    p.tag("back-" + back_style)
    bx0 = -0.5 * L if arms == "none" or r.coin(0.5) else sx0
    bx1 = 0.5 * L if arms == "none" or r.coin(0.5) else sx1
    if back_style == "cushions":
        bz = r.u(0.55, 0.8) * (H - seat_z) + seat_z
        p.add(_box((bx0, y1 - back_t * 0.5, base_top), (bx1, y1, bz)))
        nb = n_c if r.coin(0.7) else max(1, n_c - 1)
        bxs = np.linspace(sx0, sx1, nb + 1)
        for a, b in zip(bxs[:-1], bxs[1:]):
            p.add(
                _prism(
                    _rounded_rect(b - a - cg, 0.5 * back_t, 0.04, 2),
                    seat_z,
                    H,
                    top_offset=(0.0, 0.03),
                    centre=(0.5 * (a + b), y1 - 0.75 * back_t),
                )
            )
    elif back_style == "tight_rounded":
        p.add(_box((bx0, y1 - back_t, base_top), (bx1, y1, H - 0.5 * back_t)))
        p.add(
            _seg(
                (bx0, y1 - 0.5 * back_t, H - 0.5 * back_t),
                (bx1, y1 - 0.5 * back_t, H - 0.5 * back_t),
                _ellipse(0.5 * back_t, 0.5 * back_t, 12),
            )
        )
    else:
        p.add(
            _prism(
                _rect(bx1 - bx0, back_t),
                base_top,
                H,
                top_scale=(1.0, r.u(0.6, 1.0)),
                top_offset=(0.0, 0.0),
                centre=(0.5 * (bx0 + bx1), y1 - 0.5 * back_t),
            )
        )
    # arms
    arm_top = {
        "box": r.u(0.58, 0.72),
        "rolled": r.u(0.58, 0.7),
        "thin": r.u(0.55, 0.7),
        "low": seat_z + r.u(0.05, 0.12),
        "sloped": r.u(0.6, 0.75),
        "none": 0.0,
    }[arm_style]
    arm_top = min(arm_top, H - 0.05)
    for a, b in ax:
        zb = 0.0 if base == "skirt" else z0
        if arm_style == "rolled":
            rad = 0.5 * (b - a) * r.u(0.8, 1.1)
            p.add(_box((a, y0, zb), (b, y1, arm_top - rad)))
            p.add(
                _seg(
                    (0.5 * (a + b), y0, arm_top - rad),
                    (0.5 * (a + b), y1, arm_top - rad),
                    _ellipse(0.5 * (b - a) + 0.01, rad, 14),
                )
            )
        elif arm_style == "sloped":
            poly = np.array(
                [
                    [y0, zb],
                    [y1, zb],
                    [y1, arm_top],
                    [y0 + 0.1, arm_top - r.u(0.0, 0.12)],
                    [y0, arm_top - 0.15],
                ]
            )
            v, f = _prism(poly, a, b)
            # built along z with (y, z) outline coordinates: (px, py, pz) -> (pz, px, py), a rotation
            p.add((v[:, [2, 0, 1]], f))
        else:
            p.add(_box((a, y0 + (0.0 if arm_style != "thin" else 0.03), zb), (b, y1, arm_top)))
    return p


def _cabinet(r: _R, L: float, D: float, H: float, kind: str) -> _Parts:
    """Dresser or night stand: carcass (panels) + drawers / shelves / doors on a base."""
    p = _Parts()
    dresser = kind == "dresser"
    base = r.pick(
        ["plinth", "legs", "feet", "flush", "tall_legs"],
        p=[0.3, 0.25, 0.2, 0.15, 0.1] if dresser else [0.25, 0.2, 0.15, 0.15, 0.25],
    )
    p.tag(base)
    z_base = {
        "plinth": r.u(0.04, 0.1),
        "legs": r.u(0.06, 0.15),
        "feet": r.u(0.03, 0.07),
        "flush": 0.0,
        "tall_legs": r.u(0.15, 0.28),
    }[base]
    mirror = dresser and H > 1.0 and r.coin(0.45)
    p.tag("mirror" if mirror else "no-mirror")
    top_z = H - (r.u(0.3, min(0.6, H - 0.7)) if mirror else 0.0)
    over = r.u(0.0, 0.025) if r.coin(0.6) else 0.0
    top_t = r.u(0.018, 0.04)
    prot = r.u(0.004, 0.02)
    W = L - 2 * over
    yf = -0.5 * D + prot + 0.5 * over  # carcass front plane (drawer fronts stand proud of it)
    yb = 0.5 * D
    xs0, xs1 = -0.5 * W, 0.5 * W
    t = 0.018
    p.add(_box((-0.5 * L, yf - over, top_z - top_t), (0.5 * L, yb + min(over, 0.01), top_z)))
    zc0 = z_base
    p.add(_box((xs0, yf, zc0), (xs1, yb, zc0 + t)))
    p.add(_box((xs0, yf, zc0), (xs0 + t, yb, top_z - top_t)))
    p.add(_box((xs1 - t, yf, zc0), (xs1, yb, top_z - top_t)))
    p.add(_box((xs0, yb - t, zc0), (xs1, yb, top_z - top_t)))
    if base == "plinth":
        ins = r.u(0.0, 0.03)
        p.add(_box((xs0 + ins, yf + ins, 0.0), (xs1 - ins, yb - ins, z_base)))
    elif base in ("legs", "tall_legs"):
        shape = r.pick(["square", "round", "turned"]) if base == "tall_legs" else r.pick(["square", "round"])
        lw = r.u(0.03, 0.05)
        splay = r.u(0.0, 0.03) if r.coin(0.4) else 0.0
        for x in (xs0 + 0.5 * lw + 0.01, xs1 - 0.5 * lw - 0.01):
            for y in (yf + 0.5 * lw + 0.01, yb - 0.5 * lw - 0.01):
                _leg(
                    p,
                    r,
                    (x, y, z_base + 0.01),
                    (x + np.sign(x) * splay, y + np.sign(y) * splay, 0.0),
                    lw,
                    shape,
                    r.u(0.6, 1.0),
                )
    elif base == "feet":
        fr = r.u(0.025, 0.045)
        for x in (xs0 + fr, xs1 - fr):
            for y in (yf + fr, yb - fr):
                p.add(_cyl((x, y, 0.0), (x, y, z_base + 0.005), fr, 10, 1.3))
    # front layout
    zi0, zi1 = zc0 + t, top_z - top_t
    inner_h = zi1 - zi0
    handle = r.pick(["knob", "bar", "cup", "none"], p=[0.35, 0.35, 0.15, 0.15])
    gap = r.u(0.002, 0.008)
    if dresser:
        layout = r.pick(["grid", "split_top", "doors_side", "open_top"], p=[0.45, 0.3, 0.15, 0.1])
        rows = r.int(2, 5 if inner_h > 0.55 else 3)
        cols = r.pick([1, 2, 2, 3]) if W > 1.0 else r.pick([1, 1, 2])
    else:
        layout = r.pick(
            ["grid", "open_bottom", "open_mid", "door", "open_top"], p=[0.35, 0.25, 0.15, 0.15, 0.1]
        )
        rows = r.int(1, 3)
        cols = 1
    p.tag(layout, f"{rows}x{cols}")
    fx0, fx1 = xs0, xs1
    if layout == "doors_side":
        # a door column (or two) beside the drawers
        dw = r.u(0.3, 0.45) * W
        dside = r.pick([-1, 1])
        dx0, dx1 = (xs0, xs0 + dw) if dside < 0 else (xs1 - dw, xs1)
        _drawer_front(p, dx0, dx1, zi0, zi1, yf, prot, gap)
        _handle(
            p,
            "vbar" if handle in ("bar", "none") else handle,
            dx1 - 0.04 if dside < 0 else dx0 + 0.04,
            yf - prot,
            zi0 + 0.6 * inner_h,
            dw,
        )
        p.add(_box((dx1 - t if dside < 0 else dx0, yf, zi0), (dx1 if dside < 0 else dx0 + t, yb, zi1)))
        fx0, fx1 = (dx1, xs1) if dside < 0 else (xs0, dx0)
        cols = 1
    zr0, zr1 = zi0, zi1
    if layout in ("open_bottom", "open_mid", "open_top"):
        frac = r.u(0.3, 0.55) if layout != "open_mid" else r.u(0.25, 0.4)
        oh = frac * inner_h
        back_recess = r.u(0.0, 0.05)
        if layout == "open_bottom":
            zo0, zo1 = zi0, zi0 + oh
            zr0 = zo1
        elif layout == "open_top":
            zo0, zo1 = zi1 - oh, zi1
            zr1 = zo0
        else:
            zo0, zo1 = zi0 + 0.5 * (inner_h - oh), zi0 + 0.5 * (inner_h + oh)
        p.add(_box((fx0, yf + 0.01, zo0 - t), (fx1, yb, zo0)))
        p.add(_box((fx0, yf + 0.01, zo1), (fx1, yb, zo1 + t)))
        if back_recess > 0.02:
            p.add(_box((fx0, yb - t - back_recess, zo0), (fx1, yb - t, zo1)))
        if layout == "open_mid":
            _drawer_stack(p, r, fx0, fx1, zo1 + t, zi1, yf, 1, handle, prot, gap, False)
            n_low = max(1, rows - 1)
            _drawer_stack(p, r, fx0, fx1, zi0, zo0 - t, yf, n_low, handle, prot, gap, False)
            zr0 = zr1 = None
        else:
            rows = max(1, rows - 1) if rows > 1 and not dresser else rows
    if layout == "door":
        # a drawer on top, a door below
        zd = zi1 - r.u(0.25, 0.4) * inner_h
        _drawer_stack(p, r, fx0, fx1, zd, zi1, yf, 1, handle, prot, gap, False)
        _drawer_front(p, fx0, fx1, zi0, zd, yf, prot, gap)
        _handle(
            p, "vbar" if handle in ("bar", "none") else handle, fx1 - 0.05, yf - prot, zd - 0.1, fx1 - fx0
        )
    elif zr0 is not None:
        if layout == "split_top" and rows >= 2:
            hz = (zr1 - zr0) / rows
            nt = r.int(2, 3)
            txs = np.linspace(fx0, fx1, nt + 1)
            for a, b in zip(txs[:-1], txs[1:]):
                _drawer_stack(p, r, a, b, zr1 - hz * 0.85, zr1, yf, 1, handle, prot, gap, False)
            zr1 = zr1 - hz * 0.85
            rows -= 1
        cx = np.linspace(fx0, fx1, cols + 1)
        graded = r.coin(0.5)
        for a, b in zip(cx[:-1], cx[1:]):
            _drawer_stack(p, r, a, b, zr0, zr1, yf, rows, handle, prot, gap, graded)
    if mirror:
        mw = r.u(0.5, 0.9) * L
        mh = H - top_z
        my = yb - 0.03
        shape = r.pick(["rect", "oval", "arched"])
        p.tag("mirror-" + shape)
        if shape == "rect":
            p.add(_box((-0.5 * mw, my - 0.025, top_z), (0.5 * mw, my, H)))
        else:
            poly = (
                _ellipse(0.5 * mw, 0.5 * mh, 24)
                if shape == "oval"
                else _superellipse(0.5 * mw, 0.5 * mh, 4.0, 24)
            )
            p.add(_seg((0, my - 0.025, top_z + 0.5 * mh), (0, my, top_z + 0.5 * mh), poly))
        for sx in (-1, 1):
            p.add(
                _box((sx * 0.5 * mw - 0.02, my, top_z), (sx * 0.5 * mw + 0.02, my + 0.02, top_z + 0.8 * mh))
            )
    return p


def _dresser(r, L, D, H):
    return _cabinet(r, L, D, H, "dresser")


def _night_stand(r, L, D, H):
    return _cabinet(r, L, D, H, "night_stand")


def _monitor(r: _R, L: float, D: float, H: float) -> tuple[_Parts, tuple[float, float, float]]:
    p = _Parts()
    aspect = r.pick([16 / 9, 16 / 10, 21 / 9, 4 / 3, 5 / 4, 3 / 2])
    sw = L
    sh = sw / aspect
    if H - sh < 0.06:
        H = float(np.clip(sh + r.u(0.06, 0.2), *SIZE_RANGES["monitor"][2]))
    z_s0 = max(0.04, H - sh)
    sh = H - z_s0
    curved = aspect > 2.0 and r.coin(0.6) or r.coin(0.12)
    tilt = r.u(0.0, 0.2)
    bezel = r.u(0.004, 0.03)
    chin = bezel + (r.u(0.0, 0.04) if r.coin(0.4) else 0.0)
    pt = r.u(0.01, 0.025)
    R = max(r.u(0.8, 1.8), (0.5 * sw) ** 2 / (0.6 * D)) if curved else 0.0
    sag = R * (1.0 - np.cos(0.5 * sw / R)) if curved else 0.0  # how far the edges come forward
    fwd = np.sin(tilt) * 0.5 * sh  # the tilted screen's bottom edge comes forward by this much
    y_s = -0.5 * D + sag + fwd + r.u(0.02, 0.5) * (D - sag - fwd) * 0.4  # screen front (centre)
    stand = r.pick(["rect", "round", "V", "feet", "oval"], p=[0.3, 0.2, 0.2, 0.12, 0.18])
    neck = r.pick(["box", "cyl", "slanted", "arm"]) if stand != "feet" else "none"
    p.tag(f"aspect{aspect:.2f}", "curved" if curved else "flat", "stand-" + stand, "neck-" + neck)
    scr = _Parts()
    zc = z_s0 + 0.5 * sh
    if curved:
        k = 8
        half = 0.5 * sw / R
        angs = np.linspace(-half, half, k + 1)
        for a, b in zip(angs[:-1], angs[1:]):
            m = 0.5 * (a + b)
            segw = 2 * R * np.sin(0.5 * (b - a)) + 0.002
            piece = _Parts()
            piece.add(_box((-0.5 * segw, 0.0, z_s0), (0.5 * segw, pt, H)))
            piece.add(_box((-0.5 * segw, -0.004, z_s0), (0.5 * segw, 0.0, z_s0 + chin)))
            piece.add(_box((-0.5 * segw, -0.004, H - bezel), (0.5 * segw, 0.0, H)))
            rot = _rot_z(-m)  # concave towards the viewer: the edges come forward (-y)
            off = np.array([R * np.sin(m), y_s - R * (1 - np.cos(m)), 0.0])
            for v, f, base in zip(piece.v, piece.f, piece._bases()):
                scr.add(((v @ rot.T) + off, f - base))
    else:
        scr.add(_box((-0.5 * sw, y_s, z_s0), (0.5 * sw, y_s + pt, H)))
        fr = 0.004
        scr.add(_box((-0.5 * sw, y_s - fr, z_s0), (0.5 * sw, y_s, z_s0 + chin)))
        scr.add(_box((-0.5 * sw, y_s - fr, H - bezel), (0.5 * sw, y_s, H)))
        scr.add(_box((-0.5 * sw, y_s - fr, z_s0), (-0.5 * sw + bezel, y_s, H)))
        scr.add(_box((0.5 * sw - bezel, y_s - fr, z_s0), (0.5 * sw, y_s, H)))
    # back housing: tapered block behind the panel
    hd = r.u(0.01, 0.05)
    hs = r.u(0.4, 0.8)
    v, f = _prism(_rect(hs * sw, hs * sh), 0.0, hd, top_scale=r.u(0.5, 0.9))
    v = v[:, [0, 2, 1]]  # (x, y, z) <- (px, pz, py): extrude towards +y
    v[:, 1] += y_s + pt
    v[:, 2] += zc - 0.05 * sh
    scr.add((v, f[:, [0, 2, 1]]))
    y_back = y_s + pt + hd
    p.extend(scr, _rot_x(-tilt), pivot=(0.0, y_s + pt, zc))
    # stand
    base_t = r.u(0.008, 0.02)
    yb0, yb1 = -0.5 * D, 0.5 * D
    ycen = 0.5 * (yb0 + yb1)
    if stand == "rect":
        bw = r.u(0.2, 0.45) * sw + 0.1
        p.add(_prism(_rounded_rect(bw, D, r.u(0.005, 0.05), 3), 0.0, base_t, centre=(0.0, ycen)))
    elif stand == "round":
        p.add(_cyl((0, ycen, 0), (0, ycen, base_t), 0.5 * D, 24, 0.97))
    elif stand == "oval":
        bw = r.u(0.25, 0.5) * sw + 0.1
        p.add(_prism(_ellipse(0.5 * bw, 0.5 * D, 24), 0.0, base_t, centre=(0.0, ycen)))
    elif stand == "V":
        spread = min(r.u(0.1, 0.22) + 0.1 * sw, 0.45 * sw)
        hub = (0.0, yb1 - 0.03, 0.5 * base_t)
        for sx in (-1, 1):
            p.add(_sbar(hub, (sx * spread, yb0 + 0.02, 0.5 * base_t), 0.03, base_t))
        p.add(_box((-0.04, yb1 - 0.06, 0.0), (0.04, yb1, base_t)))
    else:  # feet under the screen ends
        for sx in (-1, 1):
            x = sx * r.u(0.3, 0.45) * sw
            p.add(_box((x - 0.02, yb0, 0), (x + 0.02, yb1, base_t)))
            p.add(
                _sbar((x, 0.5 * (y_s + y_back), base_t), (x, 0.5 * (y_s + y_back), z_s0 + 0.03), 0.02, 0.015)
            )
    nz1 = zc + r.u(-0.1, 0.15) * sh
    ny = min(y_back + 0.005, yb1 - 0.03)
    if neck == "box":
        p.add(_sbar((0.0, ny, 0.5 * base_t), (0.0, ny, nz1), r.u(0.03, 0.08), r.u(0.015, 0.03)))
    elif neck == "cyl":
        p.add(_cyl((0.0, ny, 0.5 * base_t), (0.0, ny, nz1), r.u(0.012, 0.025), 12))
    elif neck == "slanted":
        p.add(_sbar((0.0, yb1 - 0.03, 0.5 * base_t), (0.0, ny - 0.01, nz1), r.u(0.03, 0.07), 0.02))
    elif neck == "arm":
        elbow = (0.0, yb1 - 0.02, r.u(0.3, 0.7) * z_s0 + 0.03)
        p.add(_sbar((0.0, ycen, 0.5 * base_t), elbow, 0.035, 0.025))
        p.add(_sbar(elbow, (0.0, ny, nz1), 0.03, 0.02))
    return p, (L, D, H)


def _bathtub(r: _R, L: float, D: float, H: float) -> _Parts:
    p = _Parts()
    shape = r.pick(["rect", "rounded", "oval", "one_end"], p=[0.3, 0.3, 0.2, 0.2])
    support = r.pick(["skirted", "clawfoot", "plinth", "flat"], p=[0.35, 0.3, 0.15, 0.2])
    if shape == "oval" and support == "skirted":
        support = "flat"
    p.tag(shape, support)
    faucet = r.coin(0.45)
    if faucet:
        H = H - 0.082  # the rim is lower; the faucet reaches the overall height
    rim = r.u(0.04, 0.12)
    floor_t = r.u(0.04, 0.07)
    nc = 5

    def outline(w: float, d: float) -> np.ndarray:
        if shape == "rect":
            return _rounded_rect(w, d, 0.01, nc)
        if shape == "rounded":
            return _rounded_rect(w, d, rr, nc)
        if shape == "oval":
            return _rounded_rect(w, d, 0.49 * min(w, d), nc)
        return _rounded_rect(w, d, (0.02, 0.02, 0.49 * d, 0.49 * d), nc)  # one rounded end (-x)

    rr = r.u(0.08, 0.3)
    z_body = {"skirted": 0.0, "clawfoot": r.u(0.1, 0.18), "plinth": r.u(0.06, 0.15), "flat": 0.0}[support]
    taper = r.u(0.78, 0.92) if support in ("clawfoot", "plinth", "flat") else 1.0
    outer_top = outline(L, D)
    lip = support != "skirted" and r.coin(0.6)
    p.tag("lip" if lip else "no-lip")
    ring_w = rim
    inner_L, inner_D = L - 2 * ring_w - (0.1 if r.coin(0.5) else 0.0), D - 2 * ring_w
    inner_top = outline(inner_L, inner_D)
    in_taper = r.u(0.7, 0.9)
    z_floor = z_body + floor_t
    depth_in = H - z_floor
    xoff = r.u(-0.05, 0.05) * L
    outer = [_ring(outer_top, z_body, taper)]
    if lip:
        outer.append(_ring(outer_top, H - 0.03, 0.97))
        outer.append(_ring(outer_top, H - 0.025, 1.0))
    outer.append(_ring(outer_top, H, 1.0))
    inner = [
        _ring(inner_top, H, 1.0, (xoff, 0.0)),
        _ring(inner_top, H - 0.5 * depth_in, 0.5 * (1 + in_taper), (xoff, 0.0)),
        _ring(inner_top, z_floor, in_taper, (xoff, 0.0)),
    ]
    p.add(_cup(outer, inner))
    if support == "clawfoot":
        foot = r.pick(["claw", "ball", "block"])
        p.tag("foot-" + foot)
        for sx in (-1, 1):
            for sy in (-1, 1):
                x, y = sx * 0.36 * L * taper, sy * 0.3 * D * taper
                if foot == "block":
                    p.add(_box((x - 0.04, y - 0.04, 0), (x + 0.04, y + 0.04, z_body + 0.02)))
                elif foot == "ball":
                    p.add(_ellipsoid((x, y, 0.5 * z_body + 0.01), (0.045, 0.045, 0.5 * z_body + 0.01), 10, 6))
                else:
                    p.add(_cyl((x, y, z_body + 0.02), (x + sx * 0.04, y + sy * 0.03, 0.03), 0.035, 10, 0.6))
                    p.add(_ellipsoid((x + sx * 0.045, y + sy * 0.035, 0.025), (0.04, 0.035, 0.025), 8, 5))
    elif support == "plinth":
        p.add(_prism(outline(L * taper * 0.85, D * taper * 0.8), 0.0, z_body + 0.01))
    if support == "skirted" and r.coin(0.5):
        p.tag("apron")
        p.add(_box((-0.5 * L + 0.02, -0.5 * D - 0.0, 0.0), (0.5 * L - 0.02, -0.5 * D + 0.03, H - 0.03)))
    if faucet:
        p.tag("faucet")
        fx = 0.5 * L - 0.5 * ring_w if shape != "one_end" else 0.5 * L - 0.5 * ring_w
        p.add(_cyl((fx, 0.0, H - 0.01), (fx, 0.0, H + 0.08), 0.015, 8))
        p.add(_cyl((fx, 0.0, H + 0.07), (fx - 0.12, 0.0, H + 0.07), 0.012, 8))
        for sy in (-1, 1):
            p.add(_cyl((fx, sy * 0.08, H - 0.01), (fx, sy * 0.08, H + 0.04), 0.02, 8))
    if r.coin(0.3):
        p.tag("headrest")
        hx = -0.5 * inner_L + xoff + 0.03
        p.add(_seg((hx, -0.2 * inner_D, H - 0.15), (hx + 0.06, -0.2 * inner_D, H - 0.02), _rect(0.04, 0.02)))
        p.add(_box((hx - 0.01, -0.15, H - 0.2), (hx + 0.05, 0.15, H - 0.02)))
    return p


def _toilet(r: _R, L: float, D: float, H: float) -> _Parts:
    """Width along x, depth along y: bowl at the front (-y), tank/wall at the back (+y)."""
    p = _Parts()
    kind = r.pick(["tank", "wall_hung", "one_piece", "tankless"], p=[0.45, 0.2, 0.2, 0.15])
    bowl_shape = r.pick(["elongated", "round", "square"])
    p.tag(kind, "bowl-" + bowl_shape)
    W = L
    seat_z = r.u(0.38, 0.45)
    rim_z = seat_z - r.u(0.02, 0.04)
    back_d = {
        "tank": r.u(0.15, 0.23),
        "wall_hung": r.u(0.12, 0.2),
        "one_piece": r.u(0.18, 0.25),
        "tankless": r.u(0.1, 0.16),
    }[kind]
    y_back = 0.5 * D
    y_tank0 = y_back - back_d
    bowl_len = float(np.clip(D - back_d + r.u(0.0, 0.05), 0.42, 0.62))
    ry = 0.5 * bowl_len
    rx = 0.5 * W * r.u(0.88, 1.0)
    pe = {"elongated": 2.0, "round": 2.0, "square": r.u(3.0, 5.0)}[bowl_shape]
    if bowl_shape == "round":
        ry = min(ry, 1.15 * rx)
    yc = -0.5 * D + ry  # the bowl's front is the front of the toilet
    n = 24
    unit = _superellipse(1.0, 1.0, pe, n)

    def ring(z, sx, sy, cy):
        return _ring(unit, z, (sx, sy), (0.0, cy))

    # bowl profile (outer): rings (z, x-radius, y-radius, y-centre)
    if kind == "wall_hung":
        zb = rim_z - r.u(0.22, 0.32)
        prof = [
            (zb, 0.35 * rx, 0.5 * ry, yc + 0.3 * ry),
            (zb + 0.05, 0.65 * rx, 0.8 * ry, yc + 0.1 * ry),
            (rim_z - 0.08, 0.97 * rx, 0.98 * ry, yc),
            (rim_z, rx, ry, yc),
        ]
    else:
        foot_rx, foot_ry = r.u(0.45, 0.7) * rx, r.u(0.5, 0.75) * ry
        neck = r.u(0.45, 0.65)
        zn = r.u(0.12, 0.2)
        shape = r.pick(["tapered", "elliptic", "straight"])
        p.tag("base-" + shape)
        if shape == "straight":
            prof = [
                (0.0, foot_rx, foot_ry * 1.1, yc + 0.25 * ry),
                (rim_z - 0.12, 0.95 * rx, 0.9 * ry, yc + 0.05 * ry),
                (rim_z, rx, ry, yc),
            ]
        else:
            prof = [
                (0.0, foot_rx, foot_ry, yc + 0.25 * ry),
                (0.03, foot_rx * 0.95, foot_ry * 0.95, yc + 0.25 * ry),
                (zn, neck * rx, neck * ry, yc + 0.2 * ry),
            ]
            if shape == "elliptic":
                for t in np.linspace(0.25, 1.0, 4):
                    s = np.sin(0.5 * np.pi * t)
                    prof.append(
                        (
                            zn + (rim_z - zn) * t,
                            (neck + (1 - neck) * s) * rx,
                            (neck + (1 - neck) * s) * ry,
                            yc + 0.2 * ry * (1 - t),
                        )
                    )
            else:
                prof += [(0.6 * rim_z + 0.4 * zn, 0.85 * rx, 0.85 * ry, yc + 0.08 * ry), (rim_z, rx, ry, yc)]
    outer = [ring(z, a, b, c) for z, a, b, c in prof]
    wall = r.u(0.025, 0.045)
    depth = r.u(0.12, 0.2)
    inner = [
        ring(rim_z, rx - wall, ry - wall, yc),
        ring(rim_z - depth, 0.5 * (rx - wall), 0.5 * (ry - wall), yc + 0.1 * ry),
    ]
    p.add(_cup(outer, inner))
    # rear body joining the bowl to the tank / wall
    if kind != "wall_hung":
        jw = r.u(0.5, 0.8) * rx
        p.add(_box((-jw, yc, 0.0 if r.coin(0.5) else 0.05), (jw, y_tank0 + 0.02, rim_z - 0.01)))
    else:
        p.add(_box((-0.5 * rx, yc, prof[0][0] + 0.03), (0.5 * rx, y_tank0, rim_z - 0.01)))
    # seat ring and lid
    seat = r.pick(["ring", "ring_lid_down", "ring_lid_up", "none"], p=[0.3, 0.3, 0.3, 0.1])
    p.tag("seat-" + seat)
    st = r.u(0.015, 0.03)
    if seat != "none":
        sr = ring(rim_z, rx * 1.0, ry * 1.02, yc)
        si = ring(rim_z, rx - 1.6 * wall - 0.02, ry - 1.6 * wall - 0.03, yc + 0.01)
        p.add(_cup([sr, sr + [0, 0, st]], [si + [0, 0, st], si + [0, 0, 0.004]]))
        p.add(_box((-0.6 * rx, yc + 0.8 * ry, rim_z), (0.6 * rx, y_tank0, rim_z + st)))
        if seat == "ring_lid_down":
            p.add(
                _loft(
                    [ring(rim_z + st, rx * 0.98, ry, yc), ring(rim_z + st + 0.02, rx * 0.95, ry * 0.97, yc)]
                )
            )
        elif seat == "ring_lid_up":
            ly = min(ry * 0.98, 0.5 * (H - 0.01 - rim_z - st))  # the raised lid stays below the top
            lid = _loft([ring(0.0, rx * 0.97, ly, 0.0), ring(0.018, rx * 0.95, ly * 0.98, 0.0)])
            v, f = lid
            # stand the lid up against the tank: rotate the plate about x so it leans back slightly
            ang = 0.5 * np.pi - r.u(0.05, 0.2)
            v = v @ _rot_x(ang).T
            v = v + np.array([0.0, y_tank0 - 0.03, rim_z + st + ly])
            v[:, 1] -= max(0.0, v[:, 1].max() - (y_tank0 - 0.005))
            p.add((v, f))
    # back: tank / wall-hung frame / one-piece / flush pipe
    tank_w = r.u(0.8, 1.0) * W
    if kind == "tank":
        tz0 = rim_z + r.u(-0.08, 0.03)
        style = r.pick(["box", "rounded", "tapered"])
        p.tag("tank-" + style)
        lid_t = r.u(0.015, 0.04)
        cy = 0.5 * (y_tank0 + y_back)
        if style == "box":
            p.add(_box((-0.5 * tank_w, y_tank0, tz0), (0.5 * tank_w, y_back - 0.005, H - lid_t)))
        elif style == "rounded":
            poly = _rounded_rect(tank_w, back_d - 0.005, r.u(0.02, 0.07), 3)
            p.add(_prism(poly, tz0, H - lid_t, centre=(0.0, cy - 0.0025)))
        else:  # narrower at the bottom
            poly = _rounded_rect(tank_w, back_d - 0.005, r.u(0.02, 0.07), 3)
            p.add(
                _prism(
                    poly * np.array([r.u(0.75, 0.9), 0.9]),
                    tz0,
                    H - lid_t,
                    top_scale=(1 / 0.82, 1 / 0.9),
                    centre=(0.0, cy - 0.0025),
                )
            )
        p.add(_box((-0.5 * tank_w - 0.01, y_tank0 - 0.01, H - lid_t), (0.5 * tank_w + 0.01, y_back, H)))
        if r.coin(0.6):
            p.add(
                _box(
                    (0.5 * tank_w - 0.1, y_tank0 - 0.025, H - lid_t - 0.06),
                    (0.5 * tank_w - 0.04, y_tank0, H - lid_t - 0.045),
                )
            )
        else:
            p.add(_cyl((0.0, y_tank0 + 0.5 * back_d, H), (0.0, y_tank0 + 0.5 * back_d, H + 0.008), 0.025, 10))
        # a short pipe/pedestal block under the tank
        p.add(_box((-0.08, y_tank0, 0.0), (0.08, y_back - 0.01, tz0 + 0.01)))
    elif kind == "wall_hung":
        fw = r.u(0.95, 1.0) * W
        p.add(_box((-0.5 * fw, y_tank0, 0.0), (0.5 * fw, y_back, H)))
        p.add(_cbox((0.0, y_tank0 - 0.006, H - r.u(0.15, 0.3)), (0.2, 0.012, 0.14)))
    elif kind == "one_piece":
        hz = r.u(0.15, 0.3)
        cy = 0.5 * (y_tank0 + y_back)
        rings = [
            ring(rim_z - 0.1, 0.5 * tank_w, 0.5 * back_d, cy),
            ring(H - hz, 0.5 * tank_w, 0.5 * back_d, cy),
            ring(H - 0.02, 0.48 * tank_w, 0.47 * back_d, cy),
            ring(H, 0.44 * tank_w, 0.42 * back_d, cy),
        ]
        p.add(_loft(rings))
        p.add(_box((-0.1, y_tank0 + 0.01, 0.0), (0.1, y_back - 0.01, rim_z)))
    else:  # tankless: flush valve pipe on a wall plate
        px_ = r.u(-0.05, 0.05)
        p.add(_box((-0.5 * W, y_back - 0.015, 0.0), (0.5 * W, y_back, H)))
        p.add(_cyl((px_, y_back - 0.04, rim_z - 0.02), (px_, y_back - 0.04, H - 0.08), 0.018, 10))
        p.add(_cyl((px_, y_back - 0.04, H - 0.08), (px_, y_back - 0.015, H - 0.08), 0.03, 10))
        p.add(_cbox((px_, y_back - 0.04, H - 0.04), (0.07, 0.05, 0.08)))
    return p


_BUILDERS = {
    "bathtub": _bathtub,
    "bed": _bed,
    "chair": _chair,
    "desk": _desk,
    "dresser": _dresser,
    "monitor": _monitor,
    "night_stand": _night_stand,
    "sofa": _sofa,
    "table": _table,
    "toilet": _toilet,
}


# --------------------------------------------------------------------------------------------------
# Public API
# --------------------------------------------------------------------------------------------------


def _finish(parts: _Parts, size: tuple[float, float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate, put on z = 0, centre the footprint and scale each axis to ``size`` exactly."""
    v = np.concatenate(parts.v, axis=0)
    f = np.concatenate(parts.f, axis=0).astype(np.int64)
    lo, hi = v.min(axis=0), v.max(axis=0)
    centre = np.array([0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1]), lo[2]])
    v = (v - centre) * (np.asarray(size, dtype=float) / (hi - lo))
    v[:, 2] = np.maximum(v[:, 2], 0.0)
    return v, f


def generate(class_name: str, seed: int) -> trimesh.Trimesh:
    """A procedural mesh of ``class_name`` in the object frame, fully determined by ``seed``.

    Raises:
        KeyError: for a class outside :data:`vfe.catalogue.MODELNET10_CLASSES`.
    """
    if class_name not in _BUILDERS:
        raise KeyError(
            f"unknown procedural class {class_name!r}; expected one of {', '.join(MODELNET10_CLASSES)}"
        )
    rng = np.random.default_rng(int(seed))
    r = _R(rng)
    ranges = SIZE_RANGES[class_name]
    L, D, H = (r.u(lo, hi) for lo, hi in ranges)
    out = _BUILDERS[class_name](r, L, D, H)
    if isinstance(out, tuple):
        parts, (L, D, H) = out
    else:
        parts = out
    v, f = _finish(parts, (L, D, H))
    mesh = trimesh.Trimesh(vertices=v, faces=f, process=True, validate=False)
    mesh.metadata["class_name"] = class_name
    mesh.metadata["seed"] = int(seed)
    mesh.metadata["variant"] = "/".join(parts.tags)
    mesh.metadata["generator_version"] = GENERATOR_VERSION
    return mesh


def _check_count(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def _instance_seed(seed: int, class_idx: int, idx: int) -> int:
    """A 63-bit seed (fits int64 and JSON) from (data-set seed, class index, instance index)."""
    state = np.random.SeedSequence([seed, class_idx, idx]).generate_state(1, np.uint64)[0]
    return int(state >> np.uint64(1))


def items(
    n_per_class: int = 120,
    test_per_class: int = 20,
    seed: int = 0,
    classes: Iterable[str] = MODELNET10_CLASSES,
) -> list[MeshItem]:
    """The procedural data set: ``n_per_class`` instances of every class, ``test_per_class`` of them
    (a seeded choice) in the "test" split and the rest in "train".

    An instance's seed depends only on (``seed``, the class's catalogue index, its index), so a class
    gets the same shapes whatever the other classes asked for.
    """
    n = _check_count("n_per_class", n_per_class, 1)
    t = _check_count("test_per_class", test_per_class, 0)
    if t >= n:
        raise ValueError(f"test_per_class ({t}) must be smaller than n_per_class ({n})")
    s = _check_count("seed", seed, 0)
    if isinstance(classes, str):
        classes = (classes,)
    classes = tuple(classes)
    if not classes:
        raise ValueError("classes must name at least one class")
    if len(set(classes)) != len(classes):
        raise ValueError(f"classes contains duplicates: {classes}")
    out: list[MeshItem] = []
    for cls in classes:
        ci = class_index(cls)  # KeyError naming the valid classes
        split_rng = np.random.default_rng(np.random.SeedSequence([s, ci, 0x7E57]))
        test_idx = set(split_rng.choice(n, size=t, replace=False).tolist()) if t else set()
        for idx in range(n):
            out.append(
                MeshItem(
                    source="procedural",
                    class_name=cls,
                    split="test" if idx in test_idx else "train",
                    name=f"{cls}_p{idx:04d}",
                    path=None,
                    seed=_instance_seed(s, ci, idx),
                )
            )
    return out


def load_item(item: MeshItem) -> trimesh.Trimesh:
    """The mesh of a procedural :class:`MeshItem`."""
    if item.seed is None:
        raise ValueError(f"procedural item {item.name!r} has no seed")
    return generate(item.class_name, item.seed)


__all__ = ["GENERATOR_VERSION", "generate", "items", "load_item"]


register_source("procedural", load_item,
                lambda it: f"procedural:v{GENERATOR_VERSION}:{it.class_name}:{it.name}:{it.seed}")
