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


def create_visual_mesh(client: int, mesh: trimesh.Trimesh, rgba=(0.8, 0.8, 0.8, 1.0)) -> int:
    """A PyBullet visual shape of ``mesh``; reusable by many bodies (see :func:`add_visual_mesh`).

    Faces are added with both windings: ModelNet meshes are not consistently oriented, and a
    back-face-culled triangle would vanish from the depth image.
    """
    faces = np.asarray(mesh.faces, dtype=np.int32)
    both = np.concatenate([faces, faces[:, ::-1]], axis=0)
    return p.createVisualShape(
        p.GEOM_MESH,
        vertices=np.asarray(mesh.vertices, dtype=np.float64).tolist(),
        indices=both.reshape(-1).tolist(),
        rgbaColor=list(rgba),
        physicsClientId=client,
    )


def add_visual_mesh(client: int, mesh: trimesh.Trimesh, position=(0.0, 0.0, 0.0), yaw: float = 0.0,
                    rgba=(0.8, 0.8, 0.8, 1.0), visual_shape: int | None = None) -> int:
    """Add ``mesh`` (object frame) to PyBullet ``client`` as a static body at ``position`` rotated by
    ``yaw`` about z; returns the body id (= its value in segmentation images). Pass a
    ``visual_shape`` made by :func:`create_visual_mesh` to reuse it instead of creating one."""
    vis = create_visual_mesh(client, mesh, rgba) if visual_shape is None else visual_shape
    orn = p.getQuaternionFromEuler([0.0, 0.0, float(yaw)])
    return p.createMultiBody(baseMass=0.0, baseCollisionShapeIndex=-1, baseVisualShapeIndex=vis,
                             basePosition=list(map(float, position)), baseOrientation=orn,
                             physicsClientId=client)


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
