import numpy as np
import pytest

from unveiler.core.geometry import Workspace
from unveiler.perception import (
    NO_LABEL,
    CameraIntrinsics,
    CameraView,
    PerceptionError,
    depth_to_points,
    fuse_views,
    heightmap_from_points,
    look_at_pose,
    normalise_heightmap,
    to_network_input,
)

WS = Workspace()
BOX = (0.0, 0.1, 0.0, 0.1, 0.05)  # x0, x1, y0, y1, height: a box on the table


def top_camera(size=640):
    """fx = 450 px over 640 px sees +-0.36 m from 0.5 m up: the whole table."""
    intrinsics = CameraIntrinsics(fx=450.0, fy=450.0, cx=(size - 1) / 2, cy=(size - 1) / 2, width=size, height=size)
    return intrinsics, look_at_pose((0, 0, 0.5), (0, 0, 0))


def render_box_depth(intrinsics, pose):
    """Depth of the table with BOX on it, seen by a camera looking straight down."""
    x0, x1, y0, y1, height = BOX
    v, u = np.indices((intrinsics.height, intrinsics.width), dtype=np.float64)
    rays = np.stack([(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy, np.ones_like(u)], axis=-1)
    world_rays = rays @ pose[:3, :3].T
    eye_z = pose[2, 3]
    # Depth along the optical axis to the plane z = height; the optical axis is world -z here.
    top_depth = (eye_z - height) / -world_rays[..., 2]
    hit = pose[:3, 3] + world_rays * top_depth[..., None]
    on_box = (hit[..., 0] >= x0) & (hit[..., 0] <= x1) & (hit[..., 1] >= y0) & (hit[..., 1] <= y1)
    table_depth = eye_z / -world_rays[..., 2]
    return np.where(on_box, top_depth, table_depth), on_box


def test_top_down_camera_axes():
    _, pose = top_camera()
    assert np.allclose(pose[:3, 0], (1, 0, 0)) and np.allclose(pose[:3, 1], (0, -1, 0)) and np.allclose(pose[:3, 2], (0, 0, -1))


def test_back_projection_inverts_projection():
    intrinsics, _ = top_camera()
    pose = look_at_pose((0.3, 0.4, 0.5), (0, 0, 0))
    rng = np.random.default_rng(0)
    points = rng.uniform([-0.2, -0.2, 0.0], [0.2, 0.2, 0.1], size=(50, 3))
    cam = (points - pose[:3, 3]) @ pose[:3, :3]  # world -> camera
    u = intrinsics.fx * cam[:, 0] / cam[:, 2] + intrinsics.cx
    v = intrinsics.fy * cam[:, 1] / cam[:, 2] + intrinsics.cy
    depth = np.zeros((intrinsics.height, intrinsics.width))
    rows, cols = np.rint(v).astype(int), np.rint(u).astype(int)
    inside = (rows >= 0) & (rows < intrinsics.height) & (cols >= 0) & (cols < intrinsics.width)
    assert inside.sum() > 40
    # Put each point exactly at its pixel's centre ray so the round trip is exact.
    depth[rows[inside], cols[inside]] = cam[inside, 2]
    back, valid = depth_to_points(depth, intrinsics, pose)
    assert valid.sum() == len(set(zip(rows[inside], cols[inside])))
    centre_cam = np.stack([(cols - intrinsics.cx) / intrinsics.fx * cam[:, 2], (rows - intrinsics.cy) / intrinsics.fy * cam[:, 2], cam[:, 2]], 1)
    expected = centre_cam @ pose[:3, :3].T + pose[:3, 3]
    assert np.allclose(back[rows[inside], cols[inside]], expected[inside], atol=1e-5)


def test_fused_heightmap_of_a_box_has_the_known_heights():
    intrinsics, pose = top_camera()
    depth, _ = render_box_depth(intrinsics, pose)
    fused = fuse_views([CameraView(depth, intrinsics, pose)], WS)
    hm = fused.heightmap
    assert hm.shape == (100, 100) and hm.dtype == np.float32
    # Cells whose centres lie well inside the box top: rows 30..49 cover y in (0, 0.1), cols 50..69 cover x in (0, 0.1).
    assert np.allclose(hm[31:49, 51:69], 0.05, atol=1e-5)
    assert np.allclose(hm[:25], 0.0, atol=1e-5) and np.allclose(hm[60:], 0.0, atol=1e-5)
    # The only unobserved cells are the table in the box's shadow, next to its outer edges.
    unobserved = np.argwhere(~fused.observed)
    assert 0 < len(unobserved) < 120
    assert np.all((unobserved[:, 0] >= 27) & (unobserved[:, 0] <= 52) & (unobserved[:, 1] >= 47) & (unobserved[:, 1] <= 72))


def test_highest_point_per_cell_wins_with_its_colour_and_label():
    # Three points in the cell of pixel (10, 20), one far below the table, one out of bounds.
    x, y = WS.pixel_to_world((10, 20))
    points = np.array([[x, y, 0.02], [x, y, 0.07], [x + 0.001, y, 0.05], [x, y, -0.5], [0.3, 0.0, 0.1]])
    colors = np.array([[1, 1, 1], [2, 2, 2], [3, 3, 3], [4, 4, 4], [5, 5, 5]], dtype=np.uint8)
    labels = np.array([7, 8, 9, 10, 11])
    fused = heightmap_from_points(points, WS, colors, labels)
    assert np.isclose(fused.heightmap[10, 20], 0.07)
    assert fused.color[10, 20].tolist() == [2, 2, 2] and fused.labels[10, 20] == 8
    assert fused.observed.sum() == 1 and (fused.labels == NO_LABEL).sum() == 100 * 100 - 1


def test_equal_heights_keep_the_last_point():
    x, y = WS.pixel_to_world((40, 40))
    points = np.array([[x, y, 0.03], [x, y, 0.03], [x, y, 0.01]])
    fused = heightmap_from_points(points, WS, labels=np.array([1, 2, 3]))
    assert fused.labels[40, 40] == 2


def test_two_views_fuse_to_the_higher_surface():
    intrinsics, pose = top_camera()
    depth, _ = render_box_depth(intrinsics, pose)
    table_only = np.full_like(depth, 0.5)
    front = look_at_pose((0, 0.5, 0.5), (0, 0, 0))
    front_view = CameraView(np.zeros_like(depth), intrinsics, front)  # an empty view adds nothing
    fused = fuse_views([CameraView(table_only, intrinsics, pose), CameraView(depth, intrinsics, pose), front_view], WS)
    assert np.allclose(fused.heightmap[31:49, 51:69], 0.05, atol=1e-5)


def test_labels_from_views_become_a_label_map():
    intrinsics, pose = top_camera()
    depth, on_box = render_box_depth(intrinsics, pose)
    labels = np.where(on_box, 3, 0).astype(np.int32)
    fused = fuse_views([CameraView(depth, intrinsics, pose, labels=labels)], WS)
    assert (fused.labels[31:49, 51:69] == 3).all() and (fused.labels[:25] == 0).all()


def test_bad_camera_inputs_are_named():
    intrinsics, pose = top_camera()
    with pytest.raises(PerceptionError, match="integer dtype"):
        depth_to_points(np.zeros((640, 640), dtype=np.uint16), intrinsics, pose)
    with pytest.raises(PerceptionError, match="does not match intrinsics"):
        depth_to_points(np.zeros((100, 640)), intrinsics, pose)
    with pytest.raises(PerceptionError, match="4 x 4"):
        depth_to_points(np.zeros((640, 640)), intrinsics, np.eye(3))
    bad = np.eye(4)
    bad[0, 0] = 2
    with pytest.raises(PerceptionError, match="not a proper rotation"):
        depth_to_points(np.zeros((640, 640)), intrinsics, bad)
    with pytest.raises(PerceptionError, match="fx"):
        CameraIntrinsics(fx=0, fy=1, cx=0, cy=0, width=1, height=1)
    with pytest.raises(PerceptionError, match=r"\(M, 3\)"):
        heightmap_from_points(np.zeros((4, 2)), WS)
    with pytest.raises(PerceptionError, match="at least one"):
        fuse_views([], WS)


def test_normalisation():
    hm = np.array([[0.0, 0.15], [0.3, 0.6]], dtype=np.float32)
    assert normalise_heightmap(hm).tolist() == [[0.0, 0.5], [1.0, 1.0]]
    x = to_network_input(np.stack([hm, hm]))
    assert x.shape == (2, 3, 2, 2) and x.dtype == np.float32
    assert np.isclose(x[0, 0, 0, 0], -0.485 / 0.229)
    with pytest.raises(PerceptionError):
        normalise_heightmap(hm, max_height=0)


def test_intrinsics_from_field_of_view():
    k = CameraIntrinsics.from_fov(640, 480, 60.0)
    assert np.isclose(k.fy, 240 / np.tan(np.radians(30))) and k.fx == k.fy
    assert (k.cx, k.cy) == (319.5, 239.5)
    with pytest.raises(PerceptionError, match="fov_y_deg"):
        CameraIntrinsics.from_fov(640, 480, 180.0)
