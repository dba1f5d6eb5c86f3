"""Frames the way a RealSense-class camera gives them (uint16 millimetres, 640 x 480 and
1280 x 720, a 58-degree vertical depth field of view, noise growing as z^2), top-down and oblique,
through the default RGB-D planner (the shipped learned segmenter, no colour): the objects come
out one mask each and a removal is planned. The frames are ray-cast analytically."""

from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from tests.perception.test_multiview import noisy_millimetres, orbit, render
from unveiler.perception.camera import CameraIntrinsics
from unveiler.perception.segmentation import mask_precision_recall
from unveiler.planner import RGBDPlanner

SHIPPED = Path(str(resources.files("unveiler.assets") / "weights" / "segmenter-unet.safetensors"))
# Household-scale boxes on a 0.8 m x 0.6 m table: (x0, x1, y0, y1), height in metres.
BOXES = [((-0.12, -0.04, -0.05, 0.05), 0.14), ((0.04, 0.12, 0.05, 0.13), 0.06), ((-0.03, 0.05, -0.16, -0.08), 0.09)]


def box_masks(workspace):
    """(3, H, W) the boxes' footprints in the heightmap frame (what a top-down camera sees)."""
    rows, cols = np.mgrid[0 : workspace.shape[0], 0 : workspace.shape[1]]
    xy = workspace.pixel_to_world(np.stack([rows.ravel(), cols.ravel()], 1)).reshape(*workspace.shape, 2)
    return np.stack([(xy[..., 0] >= x0) & (xy[..., 0] <= x1) & (xy[..., 1] >= y0) & (xy[..., 1] <= y1) for (x0, x1, y0, y1), _ in BOXES])


@pytest.mark.skipif(not SHIPPED.is_file(), reason="no shipped segmenter weights")
@pytest.mark.parametrize("size", [(640, 480), (1280, 720)])
@pytest.mark.parametrize(("elevation", "distance"), [(90, 0.6), (60, 0.7)])
def test_a_realsense_frame_gives_one_mask_per_object_and_a_removal(size, elevation, distance):
    intrinsics = CameraIntrinsics.from_fov(size[0], size[1], 58.0)
    pose = orbit(elevation, 30.0, distance)
    depth = noisy_millimetres(render(intrinsics, pose, boxes=BOXES), np.random.default_rng(0))
    assert depth.dtype == np.uint16 and depth.shape == (size[1], size[0])
    planner = RGBDPlanner()
    reference = np.full((16, 16), 0.06, np.float32)  # the 6 cm box alone, 8 cm square at 5 mm
    removal = planner.plan(depth, intrinsics, pose, reference, prior_world=(0.08, 0.09))
    obs = removal.observation
    truth = box_masks(planner.workspace)
    seen = truth & ~obs.unknown[None] if obs.unknown is not None else truth
    score = mask_precision_recall(obs.masks, seen)
    assert score["precision"] == 1.0 and score["recall"] == 1.0, score
    assert obs.target_index is not None and (obs.masks[obs.target_index] & truth[1]).sum() > 0.5 * obs.masks[obs.target_index].sum()
    assert removal.grasp is not None
