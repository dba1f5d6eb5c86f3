"""The decoder's moved actions (``FCNExecutor(start_offset=, aperture_margin=)``): every
push-grasp of the network's map taken that far along its push, that much wider."""

import math

import numpy as np
import pytest

from unveiler.core.validation import OptionError
from unveiler.executors.fcn import FCNExecutor, _shifted_along_push
from unveiler.synthetic import observe, random_scene

UNCHECKED = {"collision_check": False, "reach_check": False, "edge_margin": 0.0, "avoid_repeats": False}


def test_maps_move_toward_the_push_and_fill_what_they_leave():
    maps = np.arange(2 * 3 * 4, dtype=np.float32).reshape(2, 3, 4)
    ahead = _shifted_along_push(maps, 1, -np.inf)
    assert np.array_equal(ahead[..., 1:], maps[..., :-1]) and np.all(ahead[..., 0] == -np.inf)
    back = _shifted_along_push(maps, -2, 0.0)
    assert np.array_equal(back[..., :2], maps[..., 2:]) and np.all(back[..., 2:] == 0.0)
    assert np.array_equal(_shifted_along_push(maps, 0, -np.inf), maps)


def test_a_moved_plan_is_the_plain_plan_ahead_along_its_push_and_wider():
    obs = observe(*random_scene(np.random.default_rng(7), 8))
    plain = FCNExecutor(weights="fcn-compact-outcomes-r2.safetensors", **UNCHECKED)
    moved = FCNExecutor(weights="fcn-compact-outcomes-r2.safetensors", start_offset=2 * obs.pixel_size, aperture_margin=0.004, **UNCHECKED)
    for index in range(obs.n_objects):
        a, b = plain.plan(obs, index), moved.plan(obs, index)
        assert a.grasp is not None and b.grasp is not None
        assert b.grasp.rotation_bin == a.grasp.rotation_bin
        dx, dy = np.subtract(b.grasp.position, a.grasp.position)
        along = dx * math.cos(a.grasp.angle) + dy * math.sin(a.grasp.angle)
        across = -dx * math.sin(a.grasp.angle) + dy * math.cos(a.grasp.angle)
        # Two cells ahead in the bin's frame; turning back to the heightmap's cells rounds by
        # up to a cell, and the aperture is then a neighbouring cell's (within a millimetre).
        assert abs(along - 2 * obs.pixel_size) <= obs.pixel_size * 1.01 and abs(across) <= obs.pixel_size * 1.01
        assert b.grasp.aperture == pytest.approx(min(a.grasp.aperture + 0.004, moved.gripper.aperture_max), abs=1e-3)
        assert b.info["moved_actions"] == {"start_offset_m": 2 * obs.pixel_size, "aperture_margin_m": 0.004}
        assert "moved_actions" not in a.info


def test_no_offset_plans_as_before_and_a_bad_offset_is_named():
    obs = observe(*random_scene(np.random.default_rng(8), 6))
    default, zero = FCNExecutor(), FCNExecutor(start_offset=0.0, aperture_margin=0.0)
    assert default.plan(obs, 0).grasp == zero.plan(obs, 0).grasp
    with pytest.raises(OptionError, match="start_offset"):
        FCNExecutor(start_offset=0.2)
    with pytest.raises(OptionError, match="aperture_margin"):
        FCNExecutor(aperture_margin="wide")


def test_move_only_target_leaves_the_obstacles_push_grasps_as_predicted():
    obs = next(o for o in (observe(*random_scene(np.random.default_rng(seed), 8)) for seed in range(20)) if o.target_index is not None)
    plain = FCNExecutor(weights="fcn-compact-outcomes-r2.safetensors", **UNCHECKED)
    targeted = FCNExecutor(weights="fcn-compact-outcomes-r2.safetensors", start_offset=0.01, aperture_margin=0.004, move_only_target=True, **UNCHECKED)
    other = next(i for i in range(obs.n_objects) if i != obs.target_index)
    assert targeted.plan(obs, other).grasp == plain.plan(obs, other).grasp
    assert "moved_actions" not in targeted.plan(obs, other).info
    moved = targeted.plan(obs, obs.target_index)
    assert moved.info["moved_actions"]["start_offset_m"] == 0.01 and moved.grasp != plain.plan(obs, obs.target_index).grasp
