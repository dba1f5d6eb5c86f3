"""Perception benchmarks: fusing two RGB-D views into the heightmap, and the 16 rotations."""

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
