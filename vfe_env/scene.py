"""The room: walls, floor and furniture at real metric scale, in one PyBullet client.

PyBullet renders the scene (``p.DIRECT``, TinyRenderer, via :mod:`vfe.render`). Collisions of the
planar robot are computed on a 2D occupancy grid of the room, not by the physics engine: every object
is its **footprint rectangle** (the oriented bounding box of its mesh in x-y), walls are the room
border, and the robot is a disc. That is exact for the kinematic base the task uses, deterministic,
and avoids PyBullet colliding concave meshes as their convex hulls. The same grid gives geodesic
distances (Dijkstra over 8-connected free cells, :func:`scipy.sparse.csgraph.dijkstra`).

Interior walls (:func:`grid_walls`, set with :meth:`Room.set_interior_walls`) are axis-aligned
rectangles with doorways between them: they are PyBullet bodies (so the camera sees them and they
occlude what is behind), cells of the occupancy grid (so collisions and geodesic distances go
around them, through the doorways) and obstacles for furniture placement, which also keeps a zone
in front of every doorway clear so each room stays reachable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet as p
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra

from vfe.render import add_visual_mesh, create_visual_mesh
from vfe_env.colours import class_colour


@dataclass
class SceneObject:
    """A piece of furniture in the room."""

    body: int  # PyBullet body id = its value in segmentation images
    class_name: str
    class_id: int
    name: str  # model name (MeshItem.name)
    position: np.ndarray  # (2,) footprint centre in the world
    yaw: float
    half_extents: np.ndarray  # (2,) footprint half-length along its own x and y
    height: float

    def corners(self) -> np.ndarray:
        """(4, 2) footprint corners in the world."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        r = np.array([[c, -s], [s, c]])
        hx, hy = self.half_extents
        local = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
        return local @ r.T + self.position

    def distance_to_footprint(self, points: np.ndarray) -> np.ndarray:
        """Euclidean distance (n,) from world points (n, 2) to the footprint rectangle (0 inside)."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        local = (np.atleast_2d(points) - self.position) @ np.array([[c, -s], [s, c]])
        d = np.maximum(np.abs(local) - self.half_extents, 0.0)
        return np.hypot(d[:, 0], d[:, 1])


def rectangles_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating-axis test of two convex quadrilaterals given as (4, 2) corners."""
    for poly in (a, b):
        for i in range(4):
            edge = poly[(i + 1) % 4] - poly[i]
            axis = np.array([-edge[1], edge[0]])
            pa, pb = a @ axis, b @ axis
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def rect_corners(rect) -> np.ndarray:
    """(4, 2) corners of an axis-aligned rectangle ``(x0, y0, x1, y1)``, in the order of
    :meth:`SceneObject.corners` (so :func:`_grow` and :func:`rectangles_overlap` accept them)."""
    x0, y0, x1, y1 = (float(v) for v in rect)
    return np.array([[x1, y1], [x0, y1], [x0, y0], [x1, y0]])


def grid_walls(size, grid, door_width: float, thickness: float, rng: np.random.Generator,
               keep_out_depth: float = 0.6) -> tuple[list[tuple], list[tuple], list[tuple]]:
    """Interior walls dividing the ``size`` = (W, D) footprint into ``grid`` = (nx, ny) equal rooms,
    with one doorway of ``door_width`` m in every wall between two neighbouring rooms (its position
    along the wall drawn from ``rng``, at least 0.3 m from the wall's ends).

    Returns (walls, doors, keep_out): axis-aligned rectangles ``(x0, y0, x1, y1)`` of the wall
    pieces, of the door openings (the wall's thickness), and of the doors grown by
    ``keep_out_depth`` on both sides (where furniture may not stand, so no doorway is blocked).
    ``grid = (1, 1)`` gives no walls and draws nothing from ``rng``.
    """
    w, d = (float(v) for v in size)
    nx, ny = (int(v) for v in grid)
    t = 0.5 * float(thickness)
    walls, doors, keep = [], [], []

    def split(axis_pos: float, lo: float, hi: float, vertical: bool) -> None:
        # one wall line from lo to hi (along y if vertical, else along x) with a door in [lo, hi]
        seg = hi - lo
        if seg < door_width + 0.6:
            raise ValueError(f"rooms {seg:.2f} m wide cannot hold a door_width={door_width:g} m doorway "
                             f"(need door_width + 0.6 m); use fewer rooms or a narrower door")
        a = lo + 0.3 + float(rng.uniform(0.0, seg - door_width - 0.6))
        b = a + door_width
        pieces = [(lo, a), (b, hi)]
        for p0, p1 in pieces:
            if p1 - p0 > 1e-9:
                walls.append((axis_pos - t, p0, axis_pos + t, p1) if vertical else (p0, axis_pos - t, p1, axis_pos + t))
        doors.append((axis_pos - t, a, axis_pos + t, b) if vertical else (a, axis_pos - t, b, axis_pos + t))
        k = t + keep_out_depth
        keep.append((axis_pos - k, a, axis_pos + k, b) if vertical else (a, axis_pos - k, b, axis_pos + k))

    for i in range(1, nx):  # vertical walls at x = i W / nx, one door per room row
        x = w * i / nx
        for j in range(ny):
            split(x, d * j / ny, d * (j + 1) / ny, vertical=True)
    for j in range(1, ny):  # horizontal walls at y = j D / ny, one door per room column
        y = d * j / ny
        for i in range(nx):
            split(y, w * i / nx, w * (i + 1) / nx, vertical=False)
    return walls, doors, keep


def _grow(corners: np.ndarray, margin: float) -> np.ndarray:
    centre = corners.mean(axis=0)
    out = corners - centre
    # move each corner outward along both edge normals: equivalent to growing the half extents
    e1 = corners[0] - corners[1]
    e2 = corners[0] - corners[3]
    u1, u2 = e1 / np.linalg.norm(e1), e2 / np.linalg.norm(e2)
    signs = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]])
    return centre + out + margin * (signs[:, :1] * u1 + signs[:, 1:] * u2)


class Room:
    """A rectangular room [0, W] × [0, D] with walls, a floor and static furniture.

    Args:
        client: the PyBullet client that renders it.
        size: (W, D) in metres.
        wall_height: metres.
        cell: occupancy-grid resolution in metres.
        robot_radius: the robot's disc radius (free space is the grid eroded by it).
    """

    def __init__(self, client: int, size=(6.0, 6.0), wall_height: float = 1.2, cell: float = 0.05,
                 robot_radius: float = 0.2):
        if min(size) < 2.0:
            raise ValueError(f"room size must be at least 2 m × 2 m, got {size}")
        self.client = client
        self.size = (float(size[0]), float(size[1]))
        self.cell = float(cell)
        self.robot_radius = float(robot_radius)
        self.objects: list[SceneObject] = []
        self.walls: list[tuple] = []  # interior wall rectangles (x0, y0, x1, y1)
        self.doors: list[tuple] = []  # their doorways
        self._keep_out: list[np.ndarray] = []  # corners of the walls and the zones before the doors
        self._wall_bodies: list[int] = []
        self._static: list[int] = []
        self._visuals: dict[str, int] = {}  # visual shapes by model name, reused across resets
        self._build_shell(wall_height)
        self.shape = (int(round(self.size[0] / cell)), int(round(self.size[1] / cell)))
        self.wall_mask = np.zeros(self.shape, bool)  # cells of the interior walls
        self.occupied = np.zeros(self.shape, bool)
        self.free = self._free_space()

    # -- shell ---------------------------------------------------------------------------------------
    def _build_shell(self, wall_height: float) -> None:
        w, d = self.size
        t = 0.05
        floor = p.createVisualShape(p.GEOM_BOX, halfExtents=[w / 2, d / 2, 0.005], rgbaColor=[0.75, 0.72, 0.68, 1],
                                    physicsClientId=self.client)
        self._static.append(p.createMultiBody(0, -1, floor, [w / 2, d / 2, -0.005], physicsClientId=self.client))
        for pos, half in [([w / 2, -t, wall_height / 2], [w / 2 + t, t, wall_height / 2]),
                          ([w / 2, d + t, wall_height / 2], [w / 2 + t, t, wall_height / 2]),
                          ([-t, d / 2, wall_height / 2], [t, d / 2 + t, wall_height / 2]),
                          ([w + t, d / 2, wall_height / 2], [t, d / 2 + t, wall_height / 2])]:
            vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=[0.9, 0.9, 0.88, 1],
                                      physicsClientId=self.client)
            self._static.append(p.createMultiBody(0, -1, vis, pos, physicsClientId=self.client))

    @property
    def static_bodies(self) -> set[int]:
        return set(self._static) | set(self._wall_bodies)

    @property
    def wall_bodies(self) -> set[int]:
        """PyBullet bodies of the interior walls (occluders for perception)."""
        return set(self._wall_bodies)

    def set_interior_walls(self, walls, doors=(), keep_out=(), height: float = 2.5) -> None:
        """Replace the interior walls by ``walls`` (rectangles ``(x0, y0, x1, y1)``, ``height`` m tall:
        above the camera's highest line of sight, so nothing behind a wall is seen over it), with
        ``doors`` (their openings, for drawing and tests) and ``keep_out`` rectangles where furniture
        may not stand. Removes the furniture (the grid is rebuilt from the walls)."""
        for body in self._wall_bodies:
            p.removeBody(body, physicsClientId=self.client)
        self._wall_bodies = []
        self.clear_objects()
        self.walls = [tuple(float(v) for v in r) for r in walls]
        self.doors = [tuple(float(v) for v in r) for r in doors]
        self._keep_out = [rect_corners(r) for r in (*self.walls, *keep_out)]
        self.wall_mask = np.zeros(self.shape, bool)
        xs, ys = self._cell_centres()
        half = 0.5 * self.cell
        for x0, y0, x1, y1 in self.walls:
            self.wall_mask |= ((xs[:, None] >= x0 - half) & (xs[:, None] <= x1 + half) &
                               (ys[None, :] >= y0 - half) & (ys[None, :] <= y1 + half))
            vis = p.createVisualShape(p.GEOM_BOX, halfExtents=[(x1 - x0) / 2, (y1 - y0) / 2, height / 2],
                                      rgbaColor=[0.82, 0.82, 0.8, 1], physicsClientId=self.client)
            self._wall_bodies.append(p.createMultiBody(0, -1, vis, [(x0 + x1) / 2, (y0 + y1) / 2, height / 2],
                                                       physicsClientId=self.client))
        self.occupied = self.wall_mask.copy()
        self.free = self._free_space()

    # -- furniture -----------------------------------------------------------------------------------
    def clear_objects(self) -> None:
        for obj in self.objects:
            p.removeBody(obj.body, physicsClientId=self.client)
        self.objects = []
        self.occupied = self.wall_mask.copy()
        self.free = self._free_space()

    def can_place(self, corners: np.ndarray, clearance: float) -> bool:
        """True if a footprint with these (4, 2) corners stays ``clearance`` from the walls and from
        every object's footprint. Objects whose bounding circles are apart are skipped before the
        exact separating-axis test (the same answer, in time that grows little with the object count)."""
        lo, hi = corners.min(axis=0), corners.max(axis=0)
        if lo.min() < clearance or hi[0] > self.size[0] - clearance or hi[1] > self.size[1] - clearance:
            return False
        if self._keep_out:
            grown = _grow(corners, clearance)
            if any(rectangles_overlap(grown, r) for r in self._keep_out):
                return False
        if not self.objects:
            return True
        grown = _grow(corners, clearance)
        centre = grown.mean(axis=0)
        reach = float(np.max(np.hypot(*(grown - centre).T)))
        centres = np.array([o.position for o in self.objects])
        radii = np.array([math.hypot(*o.half_extents) for o in self.objects])
        near = np.hypot(*(centres - centre).T) <= reach + radii + 1e-9
        return not any(rectangles_overlap(grown, self.objects[i].corners()) for i in np.flatnonzero(near))

    def add_object(self, mesh, class_name: str, class_id: int, name: str, position, yaw: float,
                   colour_index: int = 0, update_free: bool = True) -> SceneObject:
        """Place ``mesh`` (object frame of :mod:`vfe.catalogue`) with its footprint centre at
        ``position`` (2,) and heading ``yaw``. ``update_free=False`` leaves the free-space grid for
        one :meth:`refresh_free` after a whole layout (``can_place`` does not read it)."""
        lo, hi = mesh.bounds
        if name not in self._visuals:
            rgb = tuple(c / 255 for c in class_colour(colour_index))
            self._visuals[name] = create_visual_mesh(self.client, mesh, rgba=(*rgb, 1.0))
        body = add_visual_mesh(self.client, mesh, position=(position[0], position[1], 0.0), yaw=yaw,
                               visual_shape=self._visuals[name])
        obj = SceneObject(body=body, class_name=class_name, class_id=class_id, name=name,
                          position=np.asarray(position, float), yaw=float(yaw),
                          half_extents=0.5 * (hi[:2] - lo[:2]), height=float(hi[2]))
        self.objects.append(obj)
        self._rasterise(obj)
        if update_free:
            self.free = self._free_space()
        return obj

    def refresh_free(self) -> None:
        """Recompute the free-space grid from the objects placed (after ``add_object(update_free=False)``)."""
        self.free = self._free_space()

    def _cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        xs = (np.arange(self.shape[0]) + 0.5) * self.cell
        ys = (np.arange(self.shape[1]) + 0.5) * self.cell
        return xs, ys

    def _rasterise(self, obj: SceneObject) -> None:
        xs, ys = self._cell_centres()
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        d = obj.distance_to_footprint(np.stack([gx.ravel(), gy.ravel()], axis=1)).reshape(self.shape)
        self.occupied |= d <= 0.5 * self.cell

    def _free_space(self) -> np.ndarray:
        """Cells where the robot's centre may be: away from walls and furniture by its radius."""
        r = int(math.ceil(self.robot_radius / self.cell))
        yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
        disc = xx**2 + yy**2 <= (self.robot_radius / self.cell) ** 2
        blocked = self.occupied.copy()
        if blocked.any():
            blocked = ndimage.binary_dilation(blocked, structure=disc)
        blocked[:r, :] = blocked[-r:, :] = True
        blocked[:, :r] = blocked[:, -r:] = True
        return ~blocked

    # -- queries -------------------------------------------------------------------------------------
    def to_cell(self, xy) -> tuple[int, int]:
        i = int(np.clip(math.floor(xy[0] / self.cell), 0, self.shape[0] - 1))
        j = int(np.clip(math.floor(xy[1] / self.cell), 0, self.shape[1] - 1))
        return i, j

    def is_free(self, xy) -> bool:
        if not (0.0 <= xy[0] < self.size[0] and 0.0 <= xy[1] < self.size[1]):
            return False
        return bool(self.free[self.to_cell(xy)])

    def segment_free(self, a, b) -> bool:
        """True if the robot's centre can move on the straight segment a -> b."""
        a, b = np.asarray(a, float), np.asarray(b, float)
        n = max(2, int(math.ceil(np.linalg.norm(b - a) / (0.5 * self.cell))) + 1)
        return all(self.is_free(a + (b - a) * t) for t in np.linspace(0.0, 1.0, n))

    def line_of_sight(self, a, b) -> bool:
        """True if the straight segment a -> b crosses no interior wall rectangle (exact slab test;
        walls only: furniture is lower than the camera's view over it). ``b`` may be (n, 2): True if
        any of the n segments is clear."""
        return bool(self.sight_lines(a, b).any())

    def sight_lines(self, a, b) -> np.ndarray:
        """(n,) bool: which of the segments a -> b[k] cross no interior wall rectangle."""
        a = np.asarray(a, float)
        b = np.atleast_2d(np.asarray(b, float))
        clear = np.ones(len(b), bool)
        d = b - a
        for x0, y0, x1, y1 in self.walls:
            t_in, t_out = np.zeros(len(b)), np.ones(len(b))
            hit = np.ones(len(b), bool)
            for axis, lo, hi in ((0, x0, x1), (1, y0, y1)):
                da = d[:, axis]
                par = np.abs(da) < 1e-12
                hit &= ~(par & ((a[axis] < lo) | (a[axis] > hi)))
                with np.errstate(divide="ignore", invalid="ignore"):
                    t1, t2 = (lo - a[axis]) / da, (hi - a[axis]) / da
                t_in = np.where(par, t_in, np.maximum(t_in, np.minimum(t1, t2)))
                t_out = np.where(par, t_out, np.minimum(t_out, np.maximum(t1, t2)))
            clear &= ~(hit & (t_in <= t_out))
        return clear

    def distance_field(self, goal_mask: np.ndarray) -> np.ndarray:
        """Geodesic distance (m) from every free cell to the nearest cell of ``goal_mask`` moving
        through free cells (8-connected, diagonal steps √2 cells); inf where unreachable."""
        free = self.free
        idx = -np.ones(self.shape, np.int64)
        idx[free] = np.arange(int(free.sum()))
        rows, cols, w = [], [], []
        n0, n1 = self.shape
        for di, dj, cost in [(1, 0, 1.0), (0, 1, 1.0), (1, 1, math.sqrt(2)), (1, -1, math.sqrt(2))]:
            j0, j1 = max(0, -dj), n1 - max(0, dj)  # columns j whose neighbour j + dj exists
            a = idx[0:n0 - di, j0:j1]
            b = idx[di:n0, j0 + dj:j1 + dj]
            ok = (a >= 0) & (b >= 0)
            rows.append(a[ok])
            cols.append(b[ok])
            w.append(np.full(int(ok.sum()), cost * self.cell))
        n = int(free.sum())
        graph = coo_matrix((np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)).tocsr()
        sources = idx[goal_mask & free]
        out = np.full(self.shape, np.inf)
        if len(sources) == 0:
            return out
        dist = dijkstra(graph, directed=False, indices=sources, min_only=True)
        out[free] = dist
        return out

    def goal_mask(self, objects: list[SceneObject], success_distance: float) -> np.ndarray:
        """Cells whose centre lies within ``success_distance`` of any of ``objects``' footprints."""
        xs, ys = self._cell_centres()
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
        mask = np.zeros(self.shape, bool)
        for obj in objects:
            mask |= (obj.distance_to_footprint(pts) <= success_distance).reshape(self.shape)
        return mask
