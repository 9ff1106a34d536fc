import math

import numpy as np
import pybullet as p
import pytest
import trimesh
from scipy import ndimage

from vfe.camera import Camera, backproject, look_at, view_matrix_gl
from vfe.data import BuildConfig, render_model, view_poses
from vfe.dataset import unpack_grids
from vfe.meshes import MeshItem
from vfe.render import DepthRenderer
from vfe.voxel import (
    EmptyViewError,
    add_voxel_noise,
    frame_from_points,
    full_shape,
    sample_surface,
    single_view,
    translate,
    translation_label,
    translation_offset,
    viewpoint_label,
)


@pytest.fixture(scope="module")
def renderer():
    with DepthRenderer() as r:
        yield r


def _chair_like():
    seat = trimesh.creation.box((0.5, 0.5, 0.05))
    seat.apply_translation([0, 0, 0.45])
    back = trimesh.creation.box((0.5, 0.05, 0.45))
    back.apply_translation([0, 0.225, 0.7])
    legs = []
    for sx in (-0.22, 0.22):
        for sy in (-0.22, 0.22):
            leg = trimesh.creation.box((0.04, 0.04, 0.45))
            leg.apply_translation([sx, sy, 0.225])
            legs.append(leg)
    return trimesh.util.concatenate([seat, back, *legs])


def test_view_matrix_matches_pybullet():
    pose = look_at([2.0, 0.5, 1.0], [0.0, 0.0, 0.4])
    ours = np.array(view_matrix_gl(pose))
    theirs = np.array(p.computeViewMatrix([2.0, 0.5, 1.0], [0.0, 0.0, 0.4], [0, 0, 1]))
    assert np.allclose(ours, theirs, atol=1e-6)
    cam = Camera(64, 48, 55.0, 0.1, 20.0)
    assert np.allclose(cam.projection_matrix_gl(), p.computeProjectionMatrixFOV(55.0, 64 / 48, 0.1, 20.0), atol=1e-6)


def test_backprojection_recovers_rendered_surface(renderer):
    box = trimesh.creation.box((0.4, 0.4, 0.4))
    body = renderer.add(box, position=(0.0, 0.0, 0.5))
    try:
        cam = Camera(64, 64, 60.0)
        pose = look_at([2.0, 0.0, 0.5], [0.0, 0.0, 0.5])
        depth, seg = renderer.render(cam, pose)
        pts = backproject(depth, cam, pose, seg == body)
    finally:
        renderer.remove(body)
    assert len(pts) > 100
    # the visible face is the plane x = 0.2, within the depth buffer's precision
    assert np.allclose(pts[:, 0], 0.2, atol=0.01)
    assert pts[:, 2].min() > 0.3 and pts[:, 2].max() < 0.7
    # pixel sampling convention: the silhouette spans exactly the rows/columns whose sample points
    # (Camera.pixel_offset) fall inside the projected face
    m = seg == body
    rows, cols = np.nonzero(m.any(1))[0], np.nonzero(m.any(0))[0]
    half = 0.2 / 1.8 * cam.fy
    ox, oy = cam.pixel_offset
    assert rows.min() == math.ceil(cam.cy - half - oy) and rows.max() == math.floor(cam.cy + half - oy)
    assert cols.min() == math.ceil(cam.cx - half - ox) and cols.max() == math.floor(cam.cx + half - ox)


def test_single_view_inside_full_shape(renderer):
    mesh = _chair_like()
    cfg = BuildConfig()
    surface = sample_surface(mesh, 60_000, seed=0)
    body = renderer.add(mesh)
    try:
        for pose in view_poses(mesh, cfg)[::3]:
            depth, seg = renderer.render(cfg.camera, pose)
            sv = single_view(depth, seg == body, cfg.camera, pose)
            fs = full_shape(surface, sv.frame)
            near = ndimage.binary_dilation(fs, iterations=1)
            outside = (sv.grid & ~near).sum() / sv.grid.sum()
            assert sv.grid.sum() > 50
            assert outside < 0.01, outside
            assert fs.sum() > 2 * sv.grid.sum()  # the full shape holds what the view cannot see
    finally:
        renderer.remove(body)


def test_modelnet_views_differ_and_stay_inside(modelnet_root, renderer):
    from vfe.meshes.modelnet import modelnet_items

    item = modelnet_items(modelnet_root, classes=["chair"], splits=("test",), select={"mini": "1"})[0]
    cfg = BuildConfig(views=12, surface_samples=50_000)
    out = render_model(item, cfg, renderer)
    sv = unpack_grids(out["single_view"], cfg.grid)
    fs = unpack_grids(out["full_shape"], cfg.grid)
    clean = np.flatnonzero(~out["noisy"])
    assert len(clean) == 12 and len(out["noisy"]) == 24 and len(fs) == 12
    assert out["viewpoint"][clean].tolist() == list(range(12))
    grids = sv[clean]
    for a in range(12):
        assert (grids[a] != grids[(a + 1) % 12]).sum() > 20, "neighbouring viewpoints gave the same grid"
        near = ndimage.binary_dilation(fs[out["full_row"][clean[a]]], iterations=1)
        assert (grids[a] & ~near).sum() <= 0.01 * grids[a].sum()


def test_grid_frame_orientation_and_scale():
    # points of a 1 m wide wall facing a camera on the -x side
    ys, zs = np.meshgrid(np.linspace(-0.5, 0.5, 30), np.linspace(0.0, 1.0, 30))
    pts = np.stack([np.full(ys.size, 3.0), ys.ravel(), zs.ravel()], axis=1)
    frame = frame_from_points(pts, camera_position=[0.0, 0.0, 1.0], grid=32, pad=3)
    assert frame.yaw == pytest.approx(0.0, abs=1e-9)  # x axis points away from the camera
    assert frame.voxel_size == pytest.approx(1.0 / 26)
    g = frame.world_to_grid(pts)
    assert g[:, 0].min() == pytest.approx(3.0)  # nearest visible point `pad` voxels from the front
    assert g[:, 1].min() == pytest.approx(3.0) and g[:, 1].max() == pytest.approx(29.0)
    assert np.allclose(frame.grid_to_world(g), pts)
    # a camera on the +y side turns the frame by -90°
    frame2 = frame_from_points(pts, camera_position=[3.0, 5.0, 1.0])
    assert frame2.yaw == pytest.approx(-math.pi / 2)


def test_translations_move_by_label():
    rng = np.random.default_rng(0)
    grid = np.zeros((1, 32, 32, 32), bool)
    grid[0, 10:14, 12:20, 5:9] = rng.random((4, 8, 4)) > 0.3
    k = 2
    for label in range(25):
        dx, dy = translation_offset(label, k)
        moved = translate(grid, [label], k)[0]
        assert moved.sum() == grid.sum()
        assert np.array_equal(np.argwhere(moved), np.argwhere(grid[0]) + [int(dx), int(dy), 0])
    assert translation_offset(12, 2) == (0, 0)
    labels = np.arange(25)
    assert np.array_equal(translation_label(*translation_offset(labels, k), k), labels)  # the inverse
    with pytest.raises(ValueError, match="offsets"):
        translation_label(3, 0, k)
    with pytest.raises(ValueError, match="out of range"):
        translate(grid, [25], k)


def test_bad_input_errors():
    cam = Camera(16, 16)
    depth = np.full((16, 16), 2.0, np.float32)
    mask = np.zeros((16, 16), bool)
    mask[:2, :2] = True
    with pytest.raises(EmptyViewError, match="only 4 valid object pixels"):
        single_view(depth, mask, cam, np.eye(4))
    nan_depth = depth.copy()
    nan_depth[:] = np.nan
    with pytest.raises(EmptyViewError):
        single_view(nan_depth, np.ones((16, 16), bool), cam, np.eye(4))
    with pytest.raises(ValueError, match="expected \\(height, width\\)"):
        single_view(np.zeros((8, 8)), mask, cam, np.eye(4))
    with pytest.raises(ValueError, match="mask has shape"):
        single_view(depth, np.ones((4, 4), bool), cam, np.eye(4))
    with pytest.raises(ValueError, match="fov_y"):
        Camera(16, 16, fov_y=0.0)
    with pytest.raises(ValueError, match="views"):
        BuildConfig(views=0)
    with pytest.raises(ValueError, match="unknown source"):
        MeshItem("shapenet", "chair", "train", "x").load()


def test_noise_and_viewpoint_label():
    rng = np.random.default_rng(1)
    grid = np.zeros((32, 32, 32), bool)
    grid[8:24, 8:24, 16] = True
    noisy = add_voxel_noise(grid, rng, drop=0.2, spawn=0.1)
    assert 0 < (noisy != grid).sum() < grid.sum()
    assert np.array_equal(add_voxel_noise(grid, np.random.default_rng(1), 0.2, 0.1), noisy)
    views = 12
    for v in range(views):
        rel = -(2 * math.pi * v / views + math.pi)
        assert viewpoint_label(rel, views) == v
        assert viewpoint_label(rel + 2 * math.pi, views) == v


def _scale_ratio(renderer, mesh, scale: str) -> float:
    cfg = BuildConfig()
    body = renderer.add(mesh)
    try:
        sizes = []
        for pose in view_poses(mesh, cfg):
            depth, seg = renderer.render(cfg.camera, pose)
            sizes.append(single_view(depth, seg == body, cfg.camera, pose, scale=scale).frame.voxel_size)
    finally:
        renderer.remove(body)
    return max(sizes) / min(sizes)


def test_footprint_frame_scale_is_the_same_across_views(renderer):
    """scale="footprint:1.414" (vfe.voxel): over the 12 views of a procedural object, max / min voxel
    size averages at most 1.10 for sofas, bathtubs, dressers and monitors (6 objects each), and never
    more than "extent" does (which reaches 1.18 for sofas and 1.67 for one dresser). Desks, beds and
    some tables are the exception the module docstring names: where their top is not in view, up to
    1.8 in either rule (measured with this test's loop over those classes)."""
    from vfe.data import select_items

    items = [it for it in select_items("procedural", classes=["sofa", "bathtub", "dresser", "monitor"])
             if it.split == "train"]
    for name in ("sofa", "bathtub", "dresser", "monitor"):
        meshes = [it.load() for it in items if it.class_name == name][:6]
        footprint = np.mean([_scale_ratio(renderer, m, "footprint:1.414") for m in meshes])
        extent = np.mean([_scale_ratio(renderer, m, "extent") for m in meshes])
        assert footprint <= 1.10, (name, footprint)
        assert footprint <= extent + 1e-9, (name, footprint, extent)


def test_parse_scale_and_footprint_diameter():
    from vfe.voxel import footprint_diameter, parse_scale

    assert parse_scale("extent") == ("extent", 1.0)
    assert parse_scale("footprint") == ("footprint", 1.0)
    assert parse_scale("footprint:1.5") == ("footprint", 1.5)
    for bad in ("extent:2", "footprint:0", "footprint:x", "foot", 3):
        with pytest.raises(ValueError, match="scale"):
            parse_scale(bad)
    square = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.5]], float)
    assert footprint_diameter(square) == pytest.approx(math.sqrt(2))
    assert footprint_diameter(np.array([[0, 0], [1, 1], [2, 2], [3, 3.0]])) == pytest.approx(3 * math.sqrt(2))
    assert footprint_diameter(np.zeros((4, 2))) == 0.0
    # the diameter does not depend on the footprint's yaw
    rng = np.random.default_rng(0)
    pts = rng.random((300, 2)) * [2.0, 0.7]
    c, s = math.cos(0.7), math.sin(0.7)
    assert footprint_diameter(pts @ np.array([[c, -s], [s, c]])) == pytest.approx(footprint_diameter(pts))


# -- sampling density: sub-pixel back-projection of sparse views ----------------------------------
def _render_once(renderer, placed: list, cam: Camera, pose: np.ndarray):
    """Depth, segmentation and body ids of the (mesh, position) pairs ``placed``, rendered once."""
    bodies = [renderer.add(mesh, position=pos) for mesh, pos in placed]
    try:
        depth, seg = renderer.render(cam, pose)
    finally:
        for b in bodies:
            renderer.remove(b)
    return depth, seg, bodies


def test_subpixel_backprojection_factor_one_is_backproject(renderer):
    from vfe.camera import backproject_subpixel

    cam = Camera(48, 40, 60.0)
    pose = look_at([1.8, 0.6, 1.0], [0.0, 0.0, 0.4])
    depth, seg, (body,) = _render_once(renderer, [(_chair_like(), (0.0, 0.0, 0.0))], cam, pose)
    a = backproject(depth, cam, pose, seg == body)
    b = backproject_subpixel(depth, cam, pose, seg == body, factor=1)
    assert a.shape == b.shape and np.allclose(a, b)
    c = backproject_subpixel(depth, cam, pose, seg == body, factor=3)
    assert len(c) == 9 * len(a)
    with pytest.raises(ValueError, match="factor"):
        backproject_subpixel(depth, cam, pose, seg == body, factor=0)
    with pytest.raises(ValueError, match="max_jump"):
        backproject_subpixel(depth, cam, pose, seg == body, max_jump=float("nan"))


def test_subpixel_points_stay_on_the_surface_and_do_not_bridge_depth_edges(renderer):
    """A near and a far box side by side: the sub-samples of each lie on its own front face (no
    point in the gap between the two depths), and they fill each face's pixels evenly."""
    from vfe.camera import backproject_subpixel

    box = trimesh.creation.box((0.2, 0.4, 0.4))
    cam = Camera(24, 24, 60.0)
    pose = look_at([2.0, 0.0, 0.5], [0.0, 0.0, 0.5])
    depth, seg, (b1, b2) = _render_once(renderer, [(box, (0.0, 0.2, 0.5)), (box, (-0.6, -0.2, 0.5))], cam, pose)
    mask = (seg == b1) | (seg == b2)
    pts = backproject_subpixel(depth, cam, pose, mask, factor=4)
    x = pts[:, 0]
    on_near = np.abs(x - 0.1) < 0.01
    on_far = np.abs(x - (-0.5)) < 0.01
    assert on_near.sum() > 0 and on_far.sum() > 0
    assert (on_near | on_far).all(), "sub-samples were interpolated across the depth edge"
    # the near face's sub-samples spread over its pixels' cells: over the face, and at most half a
    # pixel footprint (z / fx / 2) beyond its edges y = 0 and 0.4
    half = 0.5 * 1.9 / cam.fx
    y = pts[on_near, 1]
    assert -half - 1e-3 < y.min() < 0.25 * half and 0.4 - 0.25 * half < y.max() < 0.4 + half + 1e-3
    assert np.ptp(np.unique(np.round(y, 4))) > 0 and len(np.unique(np.round(y, 4))) > 4 * 2


def test_single_view_densifies_sparse_views_only(renderer):
    """At the dataset's density (64 × 64, object filling the image) single_view is unchanged; seen by
    few pixels, the same object's grid holds a surface close to the dense one, not scattered dots."""
    from vfe.voxel import pixel_spacing

    mesh = _chair_like()
    cfg = BuildConfig()
    body = renderer.add(mesh)
    try:
        pose = view_poses(mesh, cfg)[1]
        depth, seg = renderer.render(cfg.camera, pose)
        dense = single_view(depth, seg == body, cfg.camera, pose)
        plain = single_view(depth, seg == body, cfg.camera, pose, max_pixel_spacing=None)
        pts = backproject(depth, cfg.camera, pose, seg == body)
        assert pixel_spacing(pts, cfg.camera, pose, dense.frame.voxel_size) < 0.8
        assert np.array_equal(dense.grid, plain.grid)
        small = Camera(16, 16, cfg.fov_deg, near=0.02, far=50.0)
        depth, seg = renderer.render(small, pose)
        sparse_plain = single_view(depth, seg == body, small, pose, max_pixel_spacing=None)
        sparse = single_view(depth, seg == body, small, pose)
    finally:
        renderer.remove(body)
    assert sparse.n_points == sparse_plain.n_points  # the count of pixels, not of sub-samples
    assert sparse.frame == sparse_plain.frame  # the frame comes from the pixels' own points
    n_dense, n_plain, n_sparse = int(dense.grid.sum()), int(sparse_plain.grid.sum()), int(sparse.grid.sum())
    assert n_plain < 0.5 * n_dense  # 16 px: dots
    assert 0.6 * n_dense < n_sparse < 1.6 * n_dense
    # every voxel of the densified sparse grid lies near the dense view's surface
    near_dense = ndimage.binary_dilation(dense.grid, iterations=2)
    assert (sparse.grid & ~near_dense).sum() < 0.1 * n_sparse
    with pytest.raises(ValueError, match="max_pixel_spacing"):
        single_view(depth, seg == body, small, pose, max_pixel_spacing=-1.0)


def test_stretch_grids_identity_planes_and_closed_surfaces():
    from vfe.voxel import DEFAULT_PAD, stretch_grids

    rng = np.random.default_rng(0)
    g = rng.random((3, 32, 32, 32)) < 0.05
    assert np.array_equal(stretch_grids(g, np.ones((3, 3))), g)  # factors of 1 return the grid
    plane = np.zeros((1, 32, 32, 32), bool)
    plane[0, 10, 5:25, 5:25] = True  # perpendicular to x (the viewing direction), anchored at the pad
    for s in (0.6, 0.8, 1.0, 1.25, 1.6):
        out = stretch_grids(plane, np.array([[s, 1.0, 1.0]]))
        xs = np.unique(np.argwhere(out[0])[:, 0])
        # a 1-voxel surface stays whole and max(1, ~s) voxels thick, around where its centre maps to
        assert out.sum() == 400 * len(xs) and len(xs) == (1 if s <= 1.25 else 2), s
        assert math.floor(DEFAULT_PAD + s * (10.5 - DEFAULT_PAD)) in xs, s
    # a surface along x shrunk or grown along x: one unbroken run about s times as long, no holes
    wall = np.zeros((1, 32, 32, 32), bool)
    wall[0, 3:23, 16, 8:24] = True
    for s in (0.6, 0.75, 1.2):
        out = stretch_grids(wall, np.array([[s, 1.0, 1.0]]))[0]
        run = out[:, 16, 12]
        idx = np.flatnonzero(run)
        assert idx.max() - idx.min() + 1 == len(idx), s  # contiguous
        assert abs(len(idx) - 20 * s) <= 1.0, s
        assert out.sum() == len(idx) * 16  # and unchanged across y, z
    with pytest.raises(ValueError, match="factors"):
        stretch_grids(plane, np.ones((2, 3)))
    with pytest.raises(ValueError, match=r"\[0.5, 2\]"):
        stretch_grids(plane, np.array([[3.0, 1.0, 1.0]]))


def test_stretch_factors_keep_the_largest_extent_and_are_seeded():
    from vfe.voxel import stretch_factors, stretch_grids

    v = np.zeros((4, 32, 32, 32), bool)
    v[:, 3:29, 10:20, 12:18] = True  # x is the largest extent (26 voxels, G - 2 pad)
    f = stretch_factors(v, np.random.default_rng(1), 1.2)
    assert np.array_equal(f, stretch_factors(v, np.random.default_rng(1), 1.2))
    assert f.shape == (4, 3) and (f >= 1 / 1.2**2 - 1e-9).all() and (f <= 1.2**2 + 1e-9).all()
    out = stretch_grids(v, f)
    for n in range(4):
        occ = np.argwhere(out[n])
        ext = occ.max(0) - occ.min(0) + 1
        assert abs(ext.max() - 26) <= 1  # the frame's normalised extent stays
    assert np.array_equal(stretch_factors(v, np.random.default_rng(1), 1.0), np.ones((4, 3)))
    with pytest.raises(ValueError, match="max_stretch"):
        stretch_factors(v, np.random.default_rng(1), 0.9)


def test_cutout_grids_remove_one_image_patch_and_never_a_whole_view():
    """vfe.voxel.cutout_grids: a (y, z) box through every depth x, its side along each axis at most
    max_frac of the view's extent along that axis (y and z differ here), never the whole view; seeded;
    max_frac 0 a copy; out-of-range fractions refused."""
    from vfe.voxel import cutout_grids

    rng = np.random.default_rng(0)
    g = np.zeros((60, 24, 24, 24), bool)
    g[:, 3:5, 2:22, 4:12] = True  # a slab seen from the front: extent 20 along y, 8 along z
    g[-1] = False  # an empty view stays empty
    out = cutout_grids(g, np.random.default_rng(1), 0.5)
    assert np.array_equal(out, cutout_grids(g, np.random.default_rng(1), 0.5))
    assert not out[-1].any() and not (out & ~g).any()
    sizes = []
    for a, b in zip(g[:-1], out[:-1]):
        assert b.any()
        gone = np.argwhere(a & ~b)
        if not len(gone):
            continue
        (y0, z0), (y1, z1) = gone[:, 1:].min(0), gone[:, 1:].max(0)
        assert not b[:, y0:y1 + 1, z0:z1 + 1].any()
        assert set(gone[:, 0]) == {3, 4}  # every depth of the patch
        assert len(gone) == 2 * (y1 - y0 + 1) * (z1 - z0 + 1)  # a full box
        sizes.append((y1 - y0 + 1, z1 - z0 + 1))
    sizes = np.array(sizes)
    assert len(sizes) > 30 and (sizes[:, 0] <= 10).all() and (sizes[:, 1] <= 4).all()
    assert sizes[:, 0].max() > 6 and len(np.unique(sizes[:, 0])) > 4
    assert np.array_equal(cutout_grids(g, rng, 0.0), g)
    tiny = np.zeros((1, 8, 8, 8), bool)
    tiny[0, 2, 4:6, 4:6] = True  # 2 × 2: a patch is at most 1 × 1 of it
    assert all(cutout_grids(tiny, np.random.default_rng(k), 0.99).any() for k in range(20))
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match="max_frac"):
            cutout_grids(g, rng, bad)
