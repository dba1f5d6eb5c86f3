"""Real RGB-D frames: units, one-camera heightmaps, pose errors and the table calibration,
on depth images ray-cast analytically (a table, boxes on it, the floor below)."""

import numpy as np
import pytest

from unveiler.core.geometry import Workspace
from unveiler.perception.camera import CameraIntrinsics, PerceptionError, look_at_pose
from unveiler.perception.rgbd import calibrate_table, depth_in_metres, heightmap_from_rgbd

K = CameraIntrinsics.from_fov(160, 120, 60.0)
TABLE_HALF = 0.30  # the table top spans x, y in [-0.3, 0.3] m
FLOOR = -0.75
BOXES = [((-0.10, -0.05, 0.00, 0.05), 0.05), ((0.05, 0.10, 0.05, 0.12), 0.12)]  # (x0, x1, y0, y1), height


def render(pose, table_pose=None):
    """(H, W) float32 depth (metres along the optical axis) of the scene, whose table frame is
    ``table_pose`` in the world the camera ``pose`` is given in."""
    in_table = np.linalg.inv(np.eye(4) if table_pose is None else table_pose) @ pose
    rays = np.stack(np.meshgrid((np.arange(K.width) - K.cx) / K.fx, (np.arange(K.height) - K.cy) / K.fy), -1)
    rays = np.concatenate([rays, np.ones((*rays.shape[:2], 1))], -1)  # camera frame, z = 1: t is the depth
    d = rays @ in_table[:3, :3].T
    eye = in_table[:3, 3]
    depth = np.full(d.shape[:2], np.inf)

    def hit(z, x0, x1, y0, y1):
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (z - eye[2]) / d[..., 2]
        x, y = eye[0] + t * d[..., 0], eye[1] + t * d[..., 1]
        inside = (t > 0) & (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
        np.minimum(depth, np.where(inside, t, np.inf), out=depth)

    hit(0.0, -TABLE_HALF, TABLE_HALF, -TABLE_HALF, TABLE_HALF)
    hit(FLOOR, -5, 5, -5, 5)
    for (x0, x1, y0, y1), h in BOXES:
        hit(h, x0, x1, y0, y1)
    return np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)


TOP = look_at_pose([0.0, 0.0, 0.7], [0.0, 0.0, 0.0], up=[0.0, 1.0, 0.0])


def test_millimetres_and_metres_give_the_same_heightmap():
    depth = render(TOP)
    from_m = heightmap_from_rgbd(depth, K, TOP)
    from_mm = heightmap_from_rgbd(np.rint(depth * 1000).astype(np.uint16), K, TOP)
    assert np.abs(from_m.heightmap - from_mm.heightmap).max() < 0.002  # 1 mm quantisation
    r, c = Workspace().world_to_pixel(np.array([[-0.075, 0.025]]))[0]  # the middle of the 5 cm box
    assert from_m.heightmap[r, c] == pytest.approx(0.05, abs=0.002)
    np.testing.assert_array_equal(depth_in_metres(np.array([[0, 700]], np.uint16)), np.array([[0.0, 0.7]], np.float32))


@pytest.mark.parametrize(
    "depth, units, message",
    [
        (np.full((120, 160), 700.0, np.float32), None, "millimetres\\? pass units='mm'"),
        (np.full((120, 160), 1, np.uint16), None, "metres read as millimetres"),
        (np.zeros((120, 160), np.float32), None, "no valid pixel"),
        (np.zeros((120, 160, 1), np.float32), None, "\\(H, W\\) image"),
        (np.full((120, 160), 0.7, np.float32), "cm", "units must be one of"),
    ],
)
def test_wrong_units_and_shapes_are_named(depth, units, message):
    with pytest.raises(PerceptionError, match=message):
        heightmap_from_rgbd(depth, K, TOP, units=units)


def test_wrong_image_sizes_and_colour_are_named():
    depth = render(TOP)
    with pytest.raises(PerceptionError, match="does not match intrinsics 120 x 160"):
        heightmap_from_rgbd(depth[:, :100], K, TOP)
    with pytest.raises(PerceptionError, match="color must be"):
        heightmap_from_rgbd(depth, K, TOP, color=np.zeros((120, 160, 3), np.float32))
    with pytest.raises(PerceptionError, match="4 x 4"):
        heightmap_from_rgbd(depth, K, TOP[:3])


def test_a_pose_that_leaves_the_table_out_of_view_says_so():
    depth = render(TOP)
    wrong = TOP.copy()
    wrong[:3, 3] += [1.5, 0.0, 0.0]  # the pose claims the camera is 1.5 m to the side
    with pytest.raises(PerceptionError, match="out of view.*camera is at \\(\\+1.50"):
        heightmap_from_rgbd(depth, K, wrong)


def test_calibration_recovers_a_tilted_raised_table_and_its_extent():
    # The user's world has the table 0.72 m up, tilted 4 degrees and shifted: the pose they
    # give is right in their world, the heightmap from it is not (the table is not z = 0).
    tilt = np.radians(4.0)
    table_pose = np.eye(4)
    table_pose[:3, :3] = [[1, 0, 0], [0, np.cos(tilt), -np.sin(tilt)], [0, np.sin(tilt), np.cos(tilt)]]
    table_pose[:3, 3] = [0.02, -0.03, 0.72]
    given = table_pose @ TOP
    depth = render(given, table_pose)
    with pytest.raises(PerceptionError, match="out of view"):
        heightmap_from_rgbd(depth, K, given)
    calibration = calibrate_table(depth, K, given, np.random.default_rng(0))
    assert np.degrees(np.arccos(abs(calibration.normal @ table_pose[:3, 2]))) < 0.5
    assert calibration.rms_error < 1e-3 and calibration.inlier_fraction > 0.5
    # The whole 0.6 m table is in view, so the fitted frame is centred on it and its bounds
    # are the table (a square); x stays the table's x (the tilt is about x).
    np.testing.assert_allclose(calibration.table_extent, [[-TABLE_HALF, TABLE_HALF]] * 2, atol=0.01)
    assert calibration.bounds[0, 1] == calibration.bounds[1, 1] == pytest.approx(TABLE_HALF, abs=0.01)
    ws = calibration.workspace()
    fused = heightmap_from_rgbd(depth, K, calibration.camera_pose, ws)
    assert np.percentile(fused.heightmap[fused.observed], 50) < 0.002  # the table is at z = 0 now
    # Each box reads its height over its footprint (shrunk by a cell; a 160 x 120 camera at
    # 0.7 m leaves some 5 mm cells without a point, and the renderer has no box sides, so a
    # ray past a top's edge can reach the table under it).
    for (x0, x1, y0, y1), h in BOXES:
        (r1, c0), (r0, c1) = ws.world_to_pixel(np.array([[x0 + 0.006, y0 + 0.006], [x1 - 0.006, y1 - 0.006]]))
        cells = fused.heightmap[r0 : r1 + 1, c0 : c1 + 1][fused.observed[r0 : r1 + 1, c0 : c1 + 1]]
        assert cells.size >= 10 and np.mean(np.abs(cells - h) < 0.003) > 0.9


def test_no_dominant_plane_is_an_error():
    rng = np.random.default_rng(1)
    depth = rng.uniform(0.3, 2.0, (K.height, K.width)).astype(np.float32)
    with pytest.raises(PerceptionError, match="no dominant plane"):
        calibrate_table(depth, K, TOP, np.random.default_rng(0))
