"""Perception benchmarks: fusing two RGB-D views into the heightmap, the 16 rotations, the depth
and learned segmenters, and the RGB-D planner from one frame to a removal with either."""

from pathlib import Path

import numpy as np
import pytest

from unveiler.core.geometry import Workspace
from unveiler.perception import CameraIntrinsics, CameraView, fuse_views, look_at_pose, pad_for_rotation, rotate_all_bins, unrotate_score_maps


@pytest.fixture(scope="module")
def two_views():
    intrinsics = CameraIntrinsics(fx=450.0, fy=450.0, cx=319.5, cy=239.5, width=640, height=480)
    rng = np.random.default_rng(0)
    views = []
    for eye in ((0.0, 0.0, 0.5), (0.0, 0.5, 0.5)):
        depth = rng.uniform(0.4, 0.7, size=(480, 640))
        color = rng.integers(0, 255, size=(480, 640, 3), dtype=np.uint8)
        labels = rng.integers(0, 12, size=(480, 640)).astype(np.int32)
        views.append(CameraView(depth, intrinsics, look_at_pose(eye, (0, 0, 0)), color=color, labels=labels))
    return views


def test_fuse_two_640x480_views(benchmark, two_views):
    fused = benchmark(fuse_views, two_views, Workspace())
    assert fused.heightmap.shape == (100, 100)


def test_rotate_heightmap_to_16_bins(benchmark):
    padded, _ = pad_for_rotation(np.random.default_rng(0).random((100, 100), dtype=np.float32))
    assert benchmark(rotate_all_bins, padded, "linear").shape == (16, 144, 144)


def test_unrotate_16_score_maps(benchmark):
    maps = np.random.default_rng(0).random((16, 144, 144), dtype=np.float32)
    assert benchmark(unrotate_score_maps, maps).shape == (16, 144, 144)


@pytest.fixture(scope="module")
def example_scene():

    from unveiler.perception.scenes import load_scene

    return load_scene(Path(__file__).resolve().parents[1] / "examples" / "scenes" / "case-2000050000")


def test_depth_segmenter_on_an_exported_heightmap(benchmark, example_scene):
    from unveiler.perception.rgbd import heightmap_from_rgbd
    from unveiler.perception.segmentation import DepthSegmenter

    s = example_scene
    fused = heightmap_from_rgbd(s.depth, s.intrinsics, s.camera_pose, s.workspace)
    masks = benchmark(DepthSegmenter().segment, fused.heightmap)
    assert len(masks) >= 5


SEGMENTER_WEIGHTS = Path(__file__).resolve().parents[1] / "unveiler" / "assets" / "weights" / "segmenter-unet.safetensors"


@pytest.mark.skipif(not SEGMENTER_WEIGHTS.is_file(), reason="no shipped segmenter weights")
def test_learned_segmenter_on_an_exported_heightmap(benchmark, example_scene):
    """The learned segmenter (2 torch threads) on the 100 x 100 heightmap of one exported frame, colour given."""
    import torch

    from unveiler.perception.learned_segmenter import LearnedSegmenter
    from unveiler.perception.rgbd import heightmap_from_rgbd
    from unveiler.perception.segmentation import segment_fused

    torch.set_num_threads(2)
    s = example_scene
    fused = heightmap_from_rgbd(s.depth, s.intrinsics, s.camera_pose, s.workspace, s.color)
    masks = benchmark(segment_fused, LearnedSegmenter(), fused)
    assert len(masks) >= 5


@pytest.mark.parametrize("segmenter", ["depth", "learned"])
def test_rgbd_planner_frame_to_removal(benchmark, example_scene, segmenter):
    """One 640 x 480 frame to a removal: heightmap, segmentation (the depth segmenter, the first
    release's default, or the learned one), target matching, shipped SRE + decoder (2 threads)."""
    import torch

    from unveiler.perception.segmentation import make_segmenter
    from unveiler.planner import RGBDPlanner

    if segmenter == "learned" and not SEGMENTER_WEIGHTS.is_file():
        pytest.skip("no shipped segmenter weights")
    torch.set_num_threads(2)
    s = example_scene
    planner = RGBDPlanner(workspace=s.workspace, executor_config={"avoid_repeats": False}, segmenter=make_segmenter(segmenter))

    def plan():
        return planner.plan(s.depth, s.intrinsics, s.camera_pose, s.reference, tuple(s.prior_world), s.color)

    assert benchmark(plan).grasp is not None
