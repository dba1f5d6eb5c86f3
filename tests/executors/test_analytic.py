import math

import numpy as np
import pytest

from tests.fakes import WORKSPACE, observation_from_boxes
from unveiler import GripperSpec, make_executor
from unveiler.core.geometry import angle_bin
from unveiler.core.types import PushGrasp

SPEC = GripperSpec()
FREE = (46, 46, 54, 54)  # an 8 x 8 px (4 cm) box in the middle


def finger_centres(grasp, at_end=False):
    """World (x, y) of both finger centres, from the PushGrasp alone."""
    d = np.array([math.cos(grasp.angle), math.sin(grasp.angle)])
    n = np.array([-d[1], d[0]])
    centre = np.array(grasp.position) + (SPEC.push_distance * d if at_end else 0)
    offset = (grasp.aperture / 2 + SPEC.finger_thickness / 2) * n
    return centre + offset, centre - offset


def heights_at(obs, points):
    px = WORKSPACE.world_to_pixel(np.array(points))
    return obs.heightmap[px[:, 0], px[:, 1]]


def test_free_object_gets_a_clean_push_grasp():
    obs = observation_from_boxes([FREE], target=0)
    plan = make_executor("analytic").plan(obs, 0)
    grasp = plan.grasp
    assert plan.is_valid and plan.score_maps.shape == (16, 100, 100)
    # The score map's best entry is the returned grasp.
    k, r, c = np.unravel_index(np.argmax(plan.score_maps), plan.score_maps.shape)
    assert (grasp.rotation_bin, grasp.pixel) == (k, (r, c))
    assert np.allclose(grasp.position, WORKSPACE.pixel_to_world((r, c)))
    # The push ends with the object between the finger pads.
    end = np.array(grasp.position) + SPEC.push_distance * np.array([math.cos(grasp.angle), math.sin(grasp.angle)])
    assert np.linalg.norm(end - WORKSPACE.pixel_to_world((49.5, 49.5))) < 0.02 + SPEC.finger_width / 2
    assert 0.04 <= grasp.aperture <= SPEC.aperture_max
    # Fingers descend on free table.
    assert np.all(heights_at(obs, finger_centres(grasp)) < SPEC.grasp_height)
    assert plan.info["n_feasible"] > 0 and 0 < plan.info["score"] <= 1


def test_plans_are_deterministic():
    obs = observation_from_boxes([FREE, (46, 60, 54, 70)], target=0)
    a, b = make_executor("analytic").plan(obs, 0), make_executor("analytic").plan(obs, 0)
    assert a.grasp == b.grasp and np.array_equal(a.score_maps, b.score_maps)


def test_fingers_never_land_on_a_neighbour():
    # Tall neighbours 3 px to the right of the object and 3 px below it.
    obs = observation_from_boxes([FREE, (46, 57, 54, 70), (57, 40, 66, 60)], target=0, heights=[0.05, 0.08, 0.08])
    plan = make_executor("analytic").plan(obs, 0)
    k = plan.grasp.rotation_bin
    starts = np.argwhere(np.isfinite(plan.score_maps[k]))
    assert len(starts) > 0
    for r, c in starts:  # every feasible start of the chosen bin (one aperture per bin)
        probe = PushGrasp(tuple(WORKSPACE.pixel_to_world((r, c))), plan.grasp.angle, plan.grasp.aperture)
        assert np.all(heights_at(obs, finger_centres(probe)) < SPEC.grasp_height)


def test_object_against_the_boundary_keeps_fingers_inside():
    obs = observation_from_boxes([(46, 0, 54, 8)], target=0)
    plan = make_executor("analytic").plan(obs, 0)
    assert plan.is_valid
    # Every feasible action, not only the best, keeps both fingers on the table from start to end.
    feasible = np.argwhere(np.isfinite(plan.score_maps))
    assert len(feasible) > 0
    for k, r, c in feasible:
        probe = PushGrasp(tuple(WORKSPACE.pixel_to_world((r, c))), k * math.pi / 8, plan.info["bin_apertures"][k])
        for at_end in (False, True):
            for finger in finger_centres(probe, at_end):
                assert WORKSPACE.contains_point(finger), (k, r, c, at_end)
    # Pushing toward +x would have to start 0.12 m left of the object, off the table: bin 0 is empty.
    assert not np.isfinite(plan.score_maps[0]).any()


def test_boxed_in_object_has_no_valid_action():
    walls = [(40, 40, 45, 60), (55, 40, 60, 60), (45, 40, 55, 45), (45, 55, 55, 60)]
    obs = observation_from_boxes([(45, 45, 55, 55)] + walls, target=0, heights=[0.05] + [0.08] * 4)
    plan = make_executor("analytic").plan(obs, 0)
    assert not plan.is_valid and plan.grasp is None
    assert "no feasible push-grasp" in plan.info["reason"]
    assert np.isneginf(plan.score_maps).all()


def test_too_wide_and_too_flat_objects_have_no_valid_action():
    wide = observation_from_boxes([(30, 30, 70, 70)], target=0)
    plan = make_executor("analytic").plan(wide, 0)
    assert not plan.is_valid and plan.info["infeasible_bins"]["too_wide"] == 16
    flat = observation_from_boxes([FREE], target=0, heights=[0.01])
    plan = make_executor("analytic").plan(flat, 0)
    assert not plan.is_valid and "no taller than the grasp height" in plan.info["reason"]


def test_bad_index_is_an_error():
    obs = observation_from_boxes([FREE], target=0)
    with pytest.raises(ValueError, match="object index"):
        make_executor("analytic").plan(obs, 1)


def test_sample_variant_follows_algorithm_2():
    obs = observation_from_boxes([FREE, (20, 20, 28, 28)], target=0)
    grasps = set()
    for seed in range(8):
        executor = make_executor("analytic", variant="sample", seed=seed)
        plan = executor.plan(obs, 0)
        assert plan.is_valid and plan.score_maps is None
        g = plan.grasp
        assert executor.plan(obs, 0).grasp == g  # same seed and state, same draw
        r1, c1 = g.pixel
        r2, c2 = plan.info["push_target_px"]
        assert obs.heightmap[r1, c1] < SPEC.grasp_height
        assert max(abs(r2 - r1), abs(c2 - c1)) < round(SPEC.push_distance / WORKSPACE.pixel_size)
        assert obs.masks[0][r2, c2]  # the push aims at a point on the object's boundary
        assert g.rotation_bin == angle_bin(math.atan2(-(r2 - r1), c2 - c1))
        assert math.isclose(g.angle, g.rotation_bin * math.pi / 8)
        assert SPEC.aperture_min <= g.aperture <= SPEC.aperture_max
        grasps.add(g)
    assert len(grasps) > 1


def test_sample_variant_without_free_start_has_no_valid_action():
    obs = observation_from_boxes([(0, 0, 100, 50), (0, 50, 100, 100)], target=0)
    plan = make_executor("analytic", variant="sample").plan(obs, 0)
    assert not plan.is_valid and "no free start pixel" in plan.info["reason"]
