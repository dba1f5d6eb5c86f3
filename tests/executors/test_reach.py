"""The reach check shared by the analytic planner and the fcn decoder (issue 17, finding 7): the
decoder answers "no valid action" for an object below the grasp height, vetoes the starts whose
fingers would close on none of the selected object, and answers "no valid action" when no start
is left, so that the policy's fallback can act."""

import dataclasses
import math

import numpy as np
import pytest

from unveiler import make_executor
from unveiler.core.geometry import GripperSpec, Workspace
from unveiler.executors.footprints import BoxSums, FingerGeometry, capture_hits, graspable_cells
from unveiler.synthetic import observe, random_scene

TINY = {"config": "compact", "channels": (4, 8, 8), "dropout": 0.0, "allow_random": True}
SPEC = GripperSpec()
WORKSPACE = Workspace()


def _decoder(tmp_path, **options):
    return make_executor("fcn", weights=tmp_path / "none.safetensors", avoid_repeats=False, **TINY, **options)


def _closes_on_object(obs, index, grasp, slack_px=1.0):
    """From the PushGrasp alone: does a cell of the object taller than the grasp height lie
    between the finger pads at the end of the push (within ``slack_px`` cells of rasterisation)?"""
    d = np.array([math.cos(grasp.angle), math.sin(grasp.angle)])
    n = np.array([-d[1], d[0]])
    end = np.array(grasp.position) + SPEC.push_distance * d
    cells = np.argwhere(graspable_cells(obs.heightmap, obs.masks[index], SPEC))
    offsets = np.array([WORKSPACE.pixel_to_world(rc) for rc in cells]) - end
    slack = slack_px * WORKSPACE.pixel_size
    along, across = offsets @ d, offsets @ n
    return bool(np.any((np.abs(along) <= SPEC.finger_width / 2 + slack) & (np.abs(across) <= grasp.aperture / 2 + slack)))


def test_the_decoder_says_no_valid_action_for_an_object_below_the_grasp_height(tmp_path):
    """issue 17, finding 7: where the analytic planner says the object is below grasp height,
    the decoder returned a start."""
    obs = observe(*random_scene(np.random.default_rng(3), 6))
    heights = obs.heightmap.copy()
    heights[obs.masks[2]] = 0.01
    low = dataclasses.replace(obs, heightmap=heights)
    analytic = make_executor("analytic").plan(low, 2)
    plan = _decoder(tmp_path).plan(low, 2)
    assert not analytic.is_valid and not plan.is_valid
    assert plan.info["reason"] == analytic.info["reason"] == "object 2 is no taller than the grasp height 0.015 m"
    assert _decoder(tmp_path, reach_check=False).plan(low, 2).is_valid  # the old behaviour, on request


def test_every_grasp_of_the_decoder_closes_on_the_selected_object(tmp_path):
    """issue 17, finding 7: grasps of the decoder never reached the selected object (83 of 1,200
    in a fuzz); with the reach check the argmax is the best start that reaches it."""
    checked, unchecked = _decoder(tmp_path), _decoder(tmp_path, reach_check=False)
    missed_before = 0
    for seed in range(6):
        obs = observe(*random_scene(np.random.default_rng([17, seed]), 10))
        for index in range(obs.n_objects):
            plan = checked.plan(obs, index)
            if plan.is_valid:
                assert _closes_on_object(obs, index, plan.grasp), (seed, index, plan.grasp)
                assert np.isfinite(plan.score_maps).sum() + plan.info["reach_vetoed"] >= 1
            else:
                assert "reaches object" in plan.info["reason"] or "collision-free" in plan.info["reason"]
            old = unchecked.plan(obs, index)
            missed_before += old.is_valid and not _closes_on_object(obs, index, old.grasp)
    assert missed_before > 0  # the untrained decoder's argmax often misses: the check is what changed


def test_no_reaching_start_left_is_no_valid_action_with_a_reason(tmp_path, monkeypatch):
    """issue 17, finding 7: when no collision-free start reaches the object the decoder answers
    "no valid action", so the policy's fallback can act."""
    obs = observe(*random_scene(np.random.default_rng(5), 6))
    decoder = _decoder(tmp_path)
    monkeypatch.setattr(decoder, "_reach_hits", lambda cells, fingers: np.zeros(fingers.at.shape, dtype=bool))
    plan = decoder.plan(obs, 1)
    assert not plan.is_valid and plan.info["reason"].startswith("no collision-free start of the decoder's map reaches object 1")


@pytest.mark.parametrize("aperture", [0.02, 0.047, 0.1])
def test_the_shared_reach_check_is_the_analytic_planners_capture_term(aperture):
    """issue 17, finding 7: one function for both planners; per-start apertures agree with a shared one."""
    rng = np.random.default_rng(0)
    cells = rng.random((144, 144)) < 0.02
    geometry = FingerGeometry.of(SPEC, 0.005, 0.005)
    inner, _ = geometry.finger_rows(aperture)
    expected = BoxSums(cells, geometry.margin).box((-inner, inner), geometry.end_cols)
    assert np.array_equal(capture_hits(cells, geometry, inner), expected)
    band = (40, 90)
    assert np.array_equal(capture_hits(cells, geometry, inner, anchor_rows=band), expected[40:90])
    at = np.array([0, 500, 144 * 144 - 1, 70 * 144 + 3])
    per_start = capture_hits(cells, geometry, np.full(at.shape, inner, dtype=np.int32), at)
    assert np.array_equal(per_start, expected.ravel()[at])


def test_the_decoders_banded_reach_map_is_the_whole_maps(tmp_path):
    """issue 17, finding 7: testing only the rows near the object changes no start's answer."""
    from unveiler.executors.fcn import _starts_in_view
    from unveiler.perception.rotation import to_bin_frame

    decoder = _decoder(tmp_path)
    obs = observe(*random_scene(np.random.default_rng(8), 8))
    geometry = FingerGeometry.of(SPEC, obs.pixel_size, decoder.descent_margin)
    widths = np.random.default_rng(1).uniform(SPEC.aperture_min, SPEC.aperture_max, (16, 144, 144)).astype(np.float32)
    for index in (0, 3):
        cells = graspable_cells(obs.heightmap, obs.masks[index], SPEC)
        banded = decoder._reaches(cells, widths, obs.pixel_size).reshape(16, -1)
        for k, at in enumerate(_starts_in_view(obs.shape)):
            inner, _ = geometry.finger_rows(widths[k].ravel().take(at))
            assert np.array_equal(banded[k, at], capture_hits(to_bin_frame(cells, k), geometry, inner, at) > 0)
        assert banded.any()
