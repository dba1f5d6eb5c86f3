import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from unveiler.core.geometry import GripperSpec, Workspace, angle_bin, angle_difference, bin_angle

WS = Workspace()


def test_default_workspace_is_the_papers_table():
    assert WS.shape == (100, 100)
    assert WS.pixel_size == 0.005
    assert WS.bounds.tolist() == [[-0.25, 0.25], [-0.25, 0.25], [0.0, 0.30]]


def test_pixel_centres_follow_the_design_layout():
    # Row 0 is the far (+y) edge, column 0 the -x edge; centres are half a pixel in.
    assert np.allclose(WS.pixel_to_world((0, 0)), (-0.2475, 0.2475))
    assert np.allclose(WS.pixel_to_world((99, 99)), (0.2475, -0.2475))
    assert np.allclose(WS.pixel_to_world((49.5, 49.5)), (0.0, 0.0))


def test_workspace_edges():
    assert WS.world_to_pixel((-0.25, 0.25)).tolist() == [0, 0]
    assert WS.world_to_pixel((0.2499, -0.2499)).tolist() == [99, 99]
    outside = WS.world_to_pixel((0.25, -0.25))  # the max edges belong to the next cell out
    assert outside.tolist() == [100, 100] and not WS.contains_pixel(outside)
    assert WS.contains_point((0.25, -0.25)) and not WS.contains_point((0.2501, 0.0))


@settings(max_examples=200, deadline=None, derandomize=True)
@given(r=st.integers(0, 99), c=st.integers(0, 99))
def test_pixel_world_round_trip(r, c):
    assert WS.world_to_pixel(WS.pixel_to_world((r, c))).tolist() == [r, c]


@settings(max_examples=200, deadline=None, derandomize=True)
@given(x=st.floats(-0.25, 0.2499), y=st.floats(-0.2499, 0.25))
def test_world_pixel_round_trip_within_half_a_pixel(x, y):
    back = WS.pixel_to_world(WS.world_to_pixel((x, y)))
    assert np.all(np.abs(back - (x, y)) <= WS.pixel_size / 2 + 1e-12)


def test_batched_conversions_keep_shape():
    px = np.array([[[0, 0], [10, 20]], [[30, 40], [99, 0]]])
    assert WS.pixel_to_world(px).shape == (2, 2, 2)
    assert WS.world_to_pixel(WS.pixel_to_world(px)).tolist() == px.tolist()
    with pytest.raises(ValueError, match="last axis of 2"):
        WS.pixel_to_world(np.zeros((3, 3)))


def test_bad_workspaces_are_named():
    with pytest.raises(ValueError, match="shape"):
        Workspace(bounds=np.zeros((2, 2)))
    with pytest.raises(ValueError, match="min < max"):
        Workspace(bounds=[[0, 0], [0, 1], [0, 1]])
    with pytest.raises(ValueError, match="pixel_size"):
        Workspace(pixel_size=-1)


def test_rotation_bins():
    assert bin_angle(0) == 0.0 and math.isclose(bin_angle(4), math.pi / 2)
    assert [angle_bin(bin_angle(k)) for k in range(16)] == list(range(16))
    assert angle_bin(-math.pi / 8) == 15 and angle_bin(2 * math.pi) == 0
    assert angle_bin(math.radians(11.0)) == 0 and angle_bin(math.radians(12.0)) == 1
    assert math.isclose(angle_difference(0.1, 2 * math.pi - 0.1), 0.2)
    with pytest.raises(ValueError):
        bin_angle(16)


def test_gripper_spec_validation():
    assert GripperSpec().aperture_max > GripperSpec().aperture_min
    with pytest.raises(ValueError, match="aperture_min < aperture_max"):
        GripperSpec(aperture_min=0.1, aperture_max=0.05)
    with pytest.raises(ValueError, match="grasp_height"):
        GripperSpec(grasp_height=0)
