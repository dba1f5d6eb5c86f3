"""Oblique and several registered RGB-D frames: fusion, unknown cells, their fill, errors that
name the frame, and the table calibration from oblique rough poses. Depth images are ray-cast
analytically: a table top at z = 0, boxes standing on it (tops and sides), the floor below."""

import dataclasses

import cv2
import numpy as np
import pytest

from unveiler.core.geometry import Workspace
from unveiler.perception.camera import CameraIntrinsics, PerceptionError, depth_to_points, look_at_pose
from unveiler.perception.heightmap import CameraView, fill_unseen, fuse_views, unseen_regions
from unveiler.perception.rgbd import RGBDFrame, calibrate_table, heightmap_from_frames, heightmap_from_rgbd

TABLE = (-0.40, 0.40, -0.30, 0.30)  # x0, x1, y0, y1 of the table top, metres
FLOOR = -0.75
TALL = ((-0.10, -0.04, -0.03, 0.03), 0.12)  # (x0, x1, y0, y1), height
BOXES = [TALL, ((0.05, 0.11, 0.06, 0.12), 0.05), ((-0.02, 0.04, -0.15, -0.09), 0.08)]
K = CameraIntrinsics.from_fov(320, 240, 45.0)
WS = Workspace()


def render(intrinsics, pose, boxes=BOXES, table=TABLE, floor=FLOOR):
    """(H, W) float32 depth in metres along the optical axis (0 where a ray hits nothing) of
    the camera ``pose`` (camera-to-world, OpenCV axes) looking at the scene."""
    rays = np.stack(
        np.meshgrid((np.arange(intrinsics.width) - intrinsics.cx) / intrinsics.fx, (np.arange(intrinsics.height) - intrinsics.cy) / intrinsics.fy), -1
    )
    rays = np.concatenate([rays, np.ones((*rays.shape[:2], 1))], -1)  # camera frame at depth 1: t is the depth
    d = rays @ pose[:3, :3].T
    eye = pose[:3, 3]
    depth = np.full(d.shape[:2], np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):

        def plane(z, rect):
            t = (z - eye[2]) / d[..., 2]
            x, y = eye[0] + t * d[..., 0], eye[1] + t * d[..., 1]
            hit = t > 0
            if rect is not None:
                hit &= (x >= rect[0]) & (x <= rect[1]) & (y >= rect[2]) & (y <= rect[3])
            np.minimum(depth, np.where(hit, t, np.inf), out=depth)

        plane(0.0, table)
        plane(floor, None)
        for (x0, x1, y0, y1), h in boxes:  # slab test: the box's faces, sides included
            t1, t2 = (np.array([x0, y0, 0.0]) - eye) / d, (np.array([x1, y1, h]) - eye) / d
            near, far = np.nanmax(np.minimum(t1, t2), axis=-1), np.nanmin(np.maximum(t1, t2), axis=-1)
            np.minimum(depth, np.where((far >= near) & (near > 0), near, np.inf), out=depth)
    return np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)


def orbit(elevation, azimuth, distance, target=(0.0, 0.0, 0.0)):
    """Camera pose ``distance`` metres from ``target`` at ``elevation`` degrees above the table
    and ``azimuth`` degrees about z from +x, looking at the target."""
    e, a = np.radians(elevation), np.radians(azimuth)
    eye = np.asarray(target, dtype=np.float64) + distance * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    return look_at_pose(eye, target, up=(0.0, 0.0, 1.0))


def perturbed(pose, rng, degrees, metres):
    """``pose`` moved in the world by a rotation of ``degrees`` about a random axis and a shift
    of ``metres`` in a random direction: a rough pose."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    cross = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    angle = np.radians(degrees)
    delta = np.eye(4)
    delta[:3, :3] = np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * cross @ cross
    shift = rng.normal(size=3)
    delta[:3, 3] = metres * shift / np.linalg.norm(shift)
    return delta @ pose


def true_heights(workspace=WS, boxes=BOXES):
    """(H, W) metres: the boxes' heights over their footprints, 0 elsewhere."""
    h, w = workspace.shape
    rows, cols = np.mgrid[0:h, 0:w]
    xy = workspace.pixel_to_world(np.stack([rows.ravel(), cols.ravel()], axis=1)).reshape(h, w, 2)
    heights = np.zeros((h, w), dtype=np.float32)
    for (x0, x1, y0, y1), top in boxes:
        heights[(xy[..., 0] >= x0) & (xy[..., 0] <= x1) & (xy[..., 1] >= y0) & (xy[..., 1] <= y1)] = top
    return heights


def cell(x, y):
    r, c = WS.world_to_pixel(np.array([[x, y]]))[0]
    return int(r), int(c)


FRONT = orbit(45, 0, 0.7)  # from +x: the tall box's shadow falls toward -x
BACK = orbit(45, 180, 0.7)


def test_one_oblique_frame_marks_the_shadow_behind_a_box_unknown_and_as_tall_as_it():
    fused = heightmap_from_rgbd(render(K, FRONT), K, FRONT)
    behind, before, top = cell(-0.17, 0.0), cell(0.10, -0.02), cell(-0.07, 0.0)
    assert fused.unknown[behind] and not fused.observed[behind]
    assert fused.heightmap[behind] == 0.0  # the measured map keeps 0 where no point fell
    assert fused.filled[behind] == pytest.approx(0.12, abs=0.002)  # the fill: as tall as the box casting the shadow
    assert fused.observed[before] and fused.filled[before] == pytest.approx(0.0, abs=0.002)
    assert fused.filled[top] == pytest.approx(0.12, abs=0.002) and not fused.unknown[top]
    # The shadow is a long strip beyond the box (to the workspace's -x edge), not a few cells.
    shadow = fused.unknown[cell(0.0, 0.02)[0] : cell(0.0, -0.02)[0] + 1, : cell(-0.11, 0.0)[1]]
    assert shadow.mean() > 0.9 and fused.unknown.sum() > 150
    # Where a point fell the heights are right (away from the boxes' edges, where a cell mixes both).
    truth = true_heights()
    edges = np.abs(np.gradient(truth)[0]) + np.abs(np.gradient(truth)[1]) > 0
    seen = fused.observed & ~edges
    assert np.abs(fused.heightmap[seen] - truth[seen]).max() < 0.003
    np.testing.assert_array_equal(fused.filled[fused.observed], fused.heightmap[fused.observed])
    assert fused.frame_coverage == (pytest.approx(fused.coverage),) and 0.85 < fused.coverage < 0.99


def test_a_second_view_sees_into_the_first_views_shadow():
    front, back = render(K, FRONT), render(K, BACK)
    one = heightmap_from_frames([RGBDFrame(front, K, FRONT)])
    two = heightmap_from_frames([RGBDFrame(front, K, FRONT), RGBDFrame(back, K, BACK)])
    behind = cell(-0.17, 0.0)
    assert one.unknown[behind] and not two.unknown[behind] and two.filled[behind] == pytest.approx(0.0, abs=0.002)
    assert two.unknown.sum() < 0.1 * one.unknown.sum() and len(two.frame_coverage) == 2
    assert np.all(two.observed >= one.observed)
    # Fusing frame by frame is fusing all points at once (the highest point per cell).
    everything = fuse_views([CameraView(front, K, FRONT), CameraView(back, K, BACK)], WS)
    np.testing.assert_array_equal(two.heightmap, everything.heightmap)
    np.testing.assert_array_equal(two.observed, everything.observed)


def test_frames_with_colour_fuse_the_colour_of_the_highest_point():
    front, back = render(K, FRONT), render(K, BACK)
    red, blue = np.zeros((*front.shape, 3), np.uint8), np.zeros((*back.shape, 3), np.uint8)
    red[..., 0], blue[..., 2] = 200, 200
    fused = heightmap_from_frames([RGBDFrame(front, K, FRONT, red), RGBDFrame(back, K, BACK, blue)])
    only_back = fused.observed & ~heightmap_from_rgbd(front, K, FRONT).observed
    assert only_back.sum() > 100 and np.all(fused.color[only_back] == [0, 0, 200])
    assert np.all(fused.color[~fused.observed] == 0) and np.all(fused.color[fused.observed].max(axis=1) == 200)


def test_the_one_frame_form_is_todays_heightmap():
    depth_mm = np.rint(render(K, FRONT) * 1000).astype(np.uint16)
    one = heightmap_from_rgbd(depth_mm, K, FRONT)
    for other in (heightmap_from_frames(RGBDFrame(depth_mm, K, FRONT)), heightmap_from_frames([RGBDFrame(depth_mm, K, FRONT, units="mm")])):
        for field in ("heightmap", "color", "labels", "observed", "filled", "unknown"):
            np.testing.assert_array_equal(getattr(one, field), getattr(other, field))
    # The measured fields are exactly what one view's fusion gave before unknown cells existed.
    view = fuse_views([CameraView(depth_mm.astype(np.float32) / np.float32(1000.0), K, FRONT)], WS)
    for field in ("heightmap", "color", "labels", "observed"):
        np.testing.assert_array_equal(getattr(one, field), getattr(view, field))


def _frames():
    return [RGBDFrame(render(K, FRONT), K, FRONT), RGBDFrame(render(K, BACK), K, BACK)]


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda f: dataclasses.replace(f, depth=f.depth[:, :200]), "frames\\[1\\]: depth shape \\(240, 200\\) does not match intrinsics 240 x 320"),
        (lambda f: dataclasses.replace(f, depth=f.depth * 1000), "frames\\[1\\]: median depth .* pass units='mm'"),
        (lambda f: dataclasses.replace(f, units="cm"), "frames\\[1\\]: depth units must be one of"),
        (lambda f: dataclasses.replace(f, pose=f.pose[:3]), "frames\\[1\\]: pose must be a 4 x 4"),
        (lambda f: dataclasses.replace(f, pose=np.diag([2.0, 2.0, 2.0, 1.0]) @ f.pose), "frames\\[1\\]: pose rotation block is not a proper rotation"),
        (lambda f: dataclasses.replace(f, intrinsics=(320, 240)), "frames\\[1\\]: intrinsics must be CameraIntrinsics, got tuple"),
        (lambda f: dataclasses.replace(f, color=np.zeros((240, 320, 3), np.float32)), "frames\\[1\\]: color must be \\(240, 320, 3\\) uint8"),
        (lambda f: (f.depth, f.intrinsics, f.pose), "frames\\[1\\] must be an RGBDFrame, got tuple"),
    ],
)
def test_a_bad_frame_is_named(change, message):
    frames = _frames()
    frames[1] = change(frames[1])
    with pytest.raises(PerceptionError, match=message):
        heightmap_from_frames(frames)


def test_frames_that_do_not_fit_together_are_named():
    frames = _frames()
    with pytest.raises(PerceptionError, match="at least one RGBDFrame"):
        heightmap_from_frames([])
    with pytest.raises(PerceptionError, match="^frame: pose must be a 4 x 4"):
        heightmap_from_frames(dataclasses.replace(frames[0], pose=frames[0].pose[:3]))
    coloured = dataclasses.replace(frames[0], color=np.zeros((240, 320, 3), np.uint8))
    with pytest.raises(PerceptionError, match="frames \\[0\\] have colour and frames \\[1\\] do not"):
        heightmap_from_frames([coloured, frames[1]])
    elsewhere = frames[1].pose.copy()
    elsewhere[:3, 3] += [3.0, 0.0, 0.0]  # its pose claims the camera is 3 m away
    with pytest.raises(PerceptionError, match="frames\\[1\\] puts none of its depth points in the workspace.*camera is at \\(\\+2.51"):
        heightmap_from_frames([frames[0], dataclasses.replace(frames[1], pose=elsewhere)])
    with pytest.raises(PerceptionError, match="got a depth point from any frame \\(frames\\[0\\] \\d+%, frames\\[1\\] \\d+%\\)"):
        heightmap_from_frames(frames, min_coverage=1.0)
    with pytest.raises(PerceptionError, match="close_radius must be a non-negative integer"):
        heightmap_from_frames(frames, close_radius=-1)
    # min_coverage 0 turns the view checks off.
    assert heightmap_from_frames([frames[0], dataclasses.replace(frames[1], pose=elsewhere)], min_coverage=0.0).frame_coverage[1] == 0.0


def test_narrow_gaps_count_as_seen_and_read_their_surroundings():
    observed = np.ones((12, 12), dtype=bool)
    observed[2, 2] = observed[2, 3] = False  # a two-cell hole
    observed[0:5, 9] = False  # a one-cell-wide stripe
    observed[6:10, 2:6] = False  # a 4 x 4 region: too wide to be a gap
    region = ~observed & (np.arange(12)[:, None] >= 6)
    np.testing.assert_array_equal(unseen_regions(observed, 1), region)
    np.testing.assert_array_equal(unseen_regions(observed, 0), ~observed)
    assert unseen_regions(observed, 2).sum() == 0  # a 5 x 5 closing fills the 4 x 4 region too
    heights = np.zeros((12, 12), dtype=np.float32)
    heights[5, 6] = 0.07  # touches the region at a corner only (8-connected)
    heights[10, 3] = 0.03
    heights[1, 2] = 0.02  # beside the hole
    heights[2, 10] = 0.04  # beside the middle of the stripe
    filled = fill_unseen(heights, observed, region)
    assert np.all(filled[region] == np.float32(0.07)) and filled[2, 2] == filled[2, 3] == np.float32(0.02)
    # A gap reads the cells nearest to it, not the tallest anywhere along it.
    assert filled[2, 9] == np.float32(0.04) and filled[0, 9] == 0.0
    np.testing.assert_array_equal(filled[observed], heights[observed])
    assert np.all(fill_unseen(heights, np.zeros((12, 12), dtype=bool), np.ones((12, 12), dtype=bool)) == 0.0)  # nothing observed
    with pytest.raises(PerceptionError, match="unknown cells must be cells without a point"):
        fill_unseen(heights, observed, ~region)


def test_the_sampling_gaps_of_a_distant_camera_are_not_unknown():
    far = orbit(90, 0, 1.2)
    coarse = CameraIntrinsics.from_fov(160, 120, 45.0)  # 8 mm per pixel on the table: rows and columns of 5 mm cells get no point
    depth = render(coarse, far)
    fused = heightmap_from_rgbd(depth, coarse, far)
    strict = heightmap_from_rgbd(depth, coarse, far, close_radius=0)
    assert fused.coverage < 0.5 and strict.unknown.sum() == (~fused.observed).sum()
    # What stays unknown is where the boxes hide the table from the camera, a few cells.
    assert fused.unknown.sum() < 0.02 * fused.unknown.size
    truth = true_heights()
    edges = cv2.dilate((np.abs(np.gradient(truth)[0]) + np.abs(np.gradient(truth)[1]) > 0).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert np.abs(fused.filled - truth)[~edges].max() < 0.003


# -- the table calibration from oblique rough poses ------------------------------------------


def calibration_error(calibration, true_pose):
    """(height error in metres over the 0.5 m workspace, tilt in degrees) of the calibrated
    table frame against the true one (the world of ``true_pose``, table top at z = 0)."""
    to_table = calibration.camera_pose @ np.linalg.inv(true_pose)  # true world -> calibrated table frame
    x, y = np.meshgrid(np.linspace(-0.25, 0.25, 11), np.linspace(-0.25, 0.25, 11))
    points = np.stack([x.ravel(), y.ravel(), np.zeros(x.size), np.ones(x.size)])
    height = float(np.abs((to_table @ points)[2]).max())
    tilt = float(np.degrees(np.arccos(np.clip((to_table[:3, :3] @ [0.0, 0.0, 1.0])[2], -1.0, 1.0))))
    return height, tilt


def noisy_millimetres(depth, rng):
    """A RealSense-like frame: noise growing with the square of the depth (1 mm at 1 m),
    rounded to uint16 millimetres."""
    noisy = depth + rng.normal(size=depth.shape) * 0.001 * depth**2
    return np.where(depth > 0, np.rint(noisy * 1000), 0).astype(np.uint16)


WIDE = CameraIntrinsics.from_fov(160, 90, 58.0)  # a RealSense D4xx depth stream's field of view
SMALL_TABLE = (-0.30, 0.30, -0.30, 0.30)


@pytest.mark.parametrize("elevation", [30, 45, 60, 90])
@pytest.mark.parametrize("distance", [0.4, 0.8, 1.2])
def test_calibration_from_an_oblique_pose_off_by_15_degrees_and_10_cm(elevation, distance):
    rng = np.random.default_rng(elevation * 10 + int(distance * 10))
    for intrinsics, table in ((WIDE, SMALL_TABLE), (CameraIntrinsics.from_fov(160, 120, 45.0), TABLE)):
        true = orbit(elevation, rng.uniform(0, 360), distance, target=(*rng.uniform(-0.08, 0.08, 2), 0.0))
        depth = noisy_millimetres(render(intrinsics, true, table=table), rng)
        given = perturbed(true, rng, 15.0, 0.10)
        calibration = calibrate_table(depth, intrinsics, given, np.random.default_rng(0))
        height, tilt = calibration_error(calibration, true)
        assert height < 0.005 and tilt < 1.0, (intrinsics, table, height, tilt)


def test_the_table_wins_over_more_floor_in_the_middle_of_the_image():
    # From 1.2 m at 30 degrees a 58-degree camera sees several times more floor than table in
    # the middle of the image: the plane with the most points there is the floor (the
    # calibration before it fitted several planes came out 0.75 m off here).
    rng = np.random.default_rng(3)
    true = orbit(30, 40, 1.2)
    depth = noisy_millimetres(render(WIDE, true, table=SMALL_TABLE), rng)
    points, valid = depth_to_points(depth.astype(np.float32) / 1000, WIDE, true)
    middle = points[23:68, 40:120][valid[23:68, 40:120]]
    assert np.mean(np.abs(middle[:, 2] - FLOOR) < 0.01) > 2 * np.mean(np.abs(middle[:, 2]) < 0.01)
    calibration = calibrate_table(depth, WIDE, perturbed(true, rng, 15.0, 0.10), np.random.default_rng(0))
    height, tilt = calibration_error(calibration, true)
    assert height < 0.005 and tilt < 1.0 and calibration.inlier_fraction < 0.3
    # The table's extent, not the floor's: the 0.6 m table in its own frame.
    assert np.all(np.abs(calibration.table_extent) < 0.32)


def test_a_pose_whose_z_is_not_up_finds_no_table():
    true = orbit(60, 0, 0.8)
    sideways = true.copy()
    sideways[:3] = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]) @ true[:3]  # the world turned 90 degrees about x
    with pytest.raises(PerceptionError, match="no table plane: .* tilted 90 degrees from the given world's z"):
        calibrate_table(render(K, true), K, sideways, np.random.default_rng(0))
    assert calibrate_table(render(K, true), K, sideways, np.random.default_rng(0), max_tilt=90).rms_error < 1e-3
