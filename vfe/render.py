"""Offline depth + segmentation rendering with PyBullet's TinyRenderer (CPU, no display).

The environment renders its scenes with the same calls (``p.DIRECT`` and ``ER_TINY_RENDERER``,
pinned: TinyRenderer and EGL give different pixels), and both convert the depth buffer with
:meth:`vfe.camera.Camera.depth_from_buffer`, so training and evaluation see the same images.
This module is the only place in :mod:`vfe` that imports PyBullet.
"""

from __future__ import annotations

import numpy as np
import pybullet as p
import trimesh

from vfe.camera import Camera, view_matrix_gl

#: PyBullet's caps on one ``createVisualShape`` mesh (found by bisection on pybullet 3.2.x,
#: API 202010061: 131,072 vertices and 524,288 indices pass, one more fails). With both windings
#: a face costs 6 indices, so one visual shape holds at most 87,381 faces; ModelNet10 has originals
#: of up to 114,448 faces (``bathtub_0150.off``).
MAX_SHAPE_VERTICES = 131_072
MAX_SHAPE_INDICES = 524_288

#: A visual mesh made by :func:`create_visual_mesh`: one PyBullet visual shape id, or a tuple of
#: ids (the pieces of a mesh above the caps) that :func:`add_visual_mesh` puts into one body.
VisualMesh = int | tuple[int, ...]


def split_faces(faces: np.ndarray, n_vertices: int, max_vertices: int = MAX_SHAPE_VERTICES,
                max_faces: int = MAX_SHAPE_INDICES // 6) -> list[np.ndarray]:
    """Split ``faces`` (F, 3) into consecutive groups that each fit one visual shape: at most
    ``max_faces`` faces and ``max_vertices`` distinct vertices. A mesh within both caps is one group.

    Every face lands in exactly one group, so the pieces rasterise to the same pixels as the whole.
    """
    faces = np.asarray(faces)
    if len(faces) <= max_faces and n_vertices <= max_vertices:
        return [faces]
    groups, todo = [], [faces[i:i + max_faces] for i in range(0, len(faces), max_faces)]
    while todo:
        f = todo.pop(0)
        if len(f) > 1 and len(np.unique(f)) > max_vertices:
            half = len(f) // 2
            todo[:0] = [f[:half], f[half:]]
        else:
            groups.append(f)
    return groups


def _create_shape(client: int, vertices: np.ndarray, faces: np.ndarray, rgba) -> int:
    both = np.concatenate([faces, faces[:, ::-1]], axis=0).astype(np.int32)
    try:
        return p.createVisualShape(
            p.GEOM_MESH,
            vertices=np.asarray(vertices, dtype=np.float64).tolist(),
            indices=both.reshape(-1).tolist(),
            rgbaColor=list(rgba),
            physicsClientId=client,
        )
    except (p.error, SystemError) as err:  # above the vertex cap pybullet raises SystemError
        raise RuntimeError(f"PyBullet refused a visual mesh of {len(vertices)} vertices and {len(faces)} "
                           f"faces ({err}); the caps are {MAX_SHAPE_VERTICES} vertices and "
                           f"{MAX_SHAPE_INDICES // 6} faces per shape") from None


def create_visual_mesh(client: int, mesh: trimesh.Trimesh, rgba=(0.8, 0.8, 0.8, 1.0),
                       max_vertices: int = MAX_SHAPE_VERTICES,
                       max_faces: int = MAX_SHAPE_INDICES // 6) -> VisualMesh:
    """A PyBullet visual mesh of ``mesh`` of any size; reusable by many bodies (see :func:`add_visual_mesh`).

    Faces are added with both windings: ModelNet meshes are not consistently oriented, and a
    back-face-culled triangle would vanish from the depth image. A mesh within PyBullet's caps
    (:data:`MAX_SHAPE_VERTICES`, :data:`MAX_SHAPE_INDICES`) is one visual shape (an ``int``); a
    larger one is split by :func:`split_faces` into several shapes (a ``tuple``), rendered as the
    links of one body: the same triangles, so the same depth and segmentation pixels, no simplification.
    """
    faces = np.asarray(mesh.faces, dtype=np.int64)
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    groups = split_faces(faces, len(vertices), max_vertices, max_faces)
    if len(groups) == 1:
        return _create_shape(client, vertices, faces, rgba)
    shapes = []
    for f in groups:
        used, local = np.unique(f.reshape(-1), return_inverse=True)
        shapes.append(_create_shape(client, vertices[used], local.reshape(-1, 3), rgba))
    return tuple(shapes)


def add_visual_mesh(client: int, mesh: trimesh.Trimesh, position=(0.0, 0.0, 0.0), yaw: float = 0.0,
                    rgba=(0.8, 0.8, 0.8, 1.0), visual_shape: VisualMesh | None = None) -> int:
    """Add ``mesh`` (object frame) to PyBullet ``client`` as a static body at ``position`` rotated by
    ``yaw`` about z; returns the body id (= its value in segmentation images, links included). Pass
    a ``visual_shape`` made by :func:`create_visual_mesh` to reuse it instead of creating one."""
    vis = create_visual_mesh(client, mesh, rgba) if visual_shape is None else visual_shape
    orn = p.getQuaternionFromEuler([0.0, 0.0, float(yaw)])
    pos = list(map(float, position))
    if isinstance(vis, tuple):  # pieces of a large mesh: base + fixed links at the base frame
        n = len(vis) - 1
        return p.createMultiBody(
            baseMass=0.0, baseCollisionShapeIndex=-1, baseVisualShapeIndex=vis[0],
            basePosition=pos, baseOrientation=orn,
            linkMasses=[0.0] * n, linkCollisionShapeIndices=[-1] * n, linkVisualShapeIndices=list(vis[1:]),
            linkPositions=[[0.0, 0.0, 0.0]] * n, linkOrientations=[[0.0, 0.0, 0.0, 1.0]] * n,
            linkInertialFramePositions=[[0.0, 0.0, 0.0]] * n,
            linkInertialFrameOrientations=[[0.0, 0.0, 0.0, 1.0]] * n,
            linkParentIndices=[0] * n, linkJointTypes=[p.JOINT_FIXED] * n,
            linkJointAxis=[[0.0, 0.0, 1.0]] * n, physicsClientId=client)
    return p.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=-1, baseVisualShapeIndex=vis,
                             basePosition=pos, baseOrientation=orn, physicsClientId=client)


def render_depth(client: int, camera: Camera, world_from_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Render ``client``'s scene: returns (depth (H, W) float32 metres, inf = nothing;
    segmentation (H, W) int32 body ids, -1 = nothing)."""
    _, depth, seg = render_rgbd(client, camera, world_from_camera)
    return depth, seg


def render_rgbd(client: int, camera: Camera, world_from_camera: np.ndarray):
    """Like :func:`render_depth`, plus the colour image (H, W, 3) uint8 the same call produces."""
    _, _, rgba, depth_buf, seg = p.getCameraImage(
        camera.width,
        camera.height,
        viewMatrix=view_matrix_gl(world_from_camera),
        projectionMatrix=camera.projection_matrix_gl(),
        renderer=p.ER_TINY_RENDERER,
        flags=p.ER_NO_SEGMENTATION_MASK * 0,
        physicsClientId=client,
    )
    depth = camera.depth_from_buffer(np.asarray(depth_buf, dtype=np.float32).reshape(camera.height, camera.width))
    seg = np.asarray(seg, dtype=np.int32).reshape(camera.height, camera.width)
    # Segmentation values pack link indices in the high bits; keep the body id.
    seg = np.where(seg >= 0, seg & ((1 << 24) - 1), -1).astype(np.int32)
    depth[seg < 0] = np.inf
    rgb = np.asarray(rgba, dtype=np.uint8).reshape(camera.height, camera.width, 4)[..., :3]
    return rgb, depth, seg


class DepthRenderer:
    """A private headless PyBullet client for rendering single objects (one per worker process)."""

    def __init__(self):
        self.client = p.connect(p.DIRECT)

    def close(self) -> None:
        if self.client is not None and p.isConnected(self.client):
            p.disconnect(self.client)
        self.client = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def add(self, mesh: trimesh.Trimesh, position=(0.0, 0.0, 0.0), yaw: float = 0.0) -> int:
        return add_visual_mesh(self.client, mesh, position, yaw)

    def remove(self, body: int) -> None:
        p.removeBody(body, physicsClientId=self.client)

    def render(self, camera: Camera, world_from_camera: np.ndarray):
        return render_depth(self.client, camera, world_from_camera)
