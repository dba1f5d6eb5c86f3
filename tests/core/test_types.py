import dataclasses
import math

import numpy as np
import pytest

from tests.fakes import H, W, valid_kwargs
from unveiler.core.geometry import Workspace
from unveiler.core.types import (
    ActionError,
    ExecutionPlan,
    Observation,
    ObservationError,
    Outcome,
    PushGrasp,
    Selection,
    SelectionError,
)


def test_valid_observation_is_frozen_and_read_only():
    obs = Observation(**valid_kwargs())
    assert obs.n_objects == 2 and obs.shape == (H, W) and obs.target_visible
    assert obs.workspace.shape == (H, W)
    with pytest.raises(dataclasses.FrozenInstanceError):
        obs.target_index = 1
    with pytest.raises(ValueError):
        obs.heightmap[0, 0] = 1.0
    with pytest.raises(ValueError):
        obs.masks[0, 0, 0] = True


def test_observation_pickles_for_worker_processes():
    import pickle

    obs = Observation(**valid_kwargs())
    back = pickle.loads(pickle.dumps(obs))
    assert np.array_equal(back.masks, obs.masks) and back.target_prior_px == obs.target_prior_px
    assert back.workspace.shape == obs.workspace.shape


def test_observation_is_independent_of_the_callers_arrays():
    kwargs = valid_kwargs()
    obs = Observation(**kwargs)
    kwargs["heightmap"][0, 0] = 0.01  # the caller's own array stays theirs ...
    kwargs["masks"][1] = False
    assert obs.heightmap[0, 0] == 0.0 and obs.masks[1].any()  # ... and the observation keeps what it validated


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("heightmap", np.zeros((H, W, 1)), "heightmap must be a non-empty (H, W)"),
        ("heightmap", np.full((H, W), np.nan), "NaN or infinite"),
        ("heightmap", np.zeros((H - 1, W)), "does not cover bounds"),
        ("heightmap", "zeros", "heightmap must be an array"),
        ("masks", np.zeros((2, H, W), dtype=np.uint8), "masks must have dtype bool"),
        ("masks", np.zeros((2, H, W + 1), dtype=bool), "masks must have shape"),
        ("masks", np.zeros((0, H, W), dtype=bool), "at least one object"),
        ("masks", np.zeros((1, H, W), dtype=bool), "are empty"),
        ("target_reference", np.zeros((0, 3)), "target_reference must be a non-empty"),
        ("target_reference", np.full((4, 4), np.inf), "target_reference has NaN"),
        ("target_prior_px", (1.0, 2.0, 3.0), "(row, col) pair"),
        ("target_prior_px", (float(H), 1.0), "outside"),
        ("target_prior_px", (np.nan, 1.0), "must be finite"),
        ("target_index", 2, "out of range"),
        ("target_index", -1, "out of range"),
        ("target_index", 0.0, "must be an integer"),
        ("target_index", True, "must be an integer"),
        ("color", np.zeros((H, W, 3), dtype=np.float32), "color must have dtype uint8"),
        ("color", np.zeros((H, W), dtype=np.uint8), "color must have shape"),
        ("pixel_size", 0.0, "pixel_size must be positive"),
        ("pixel_size", "5mm", "pixel_size must be a real number"),
        ("bounds", np.zeros((2, 2)), "bounds"),
        ("bounds", [[0.25, -0.25], [-0.25, 0.25], [0, 0.3]], "min < max"),
    ],
)
def test_observation_rejects_bad_fields(field, value, message):
    kwargs = valid_kwargs()
    kwargs[field] = value
    with pytest.raises(ObservationError) as err:
        Observation(**kwargs)
    assert message in str(err.value)


def _with(array, at, value):
    array = np.array(array, copy=True)
    array[at] = value
    return array


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("heightmap", _with(np.zeros((H, W), np.float32), (3, 3), -0.05), "heightmap has 1 cells below the table top"),
        ("heightmap", _with(np.zeros((H, W), np.float32), (3, 3), 1000.0), "heightmap has 1 cells above 2 m"),
        ("heightmap", np.zeros((H, W), dtype="datetime64[s]"), "heightmap must be numeric, got dtype datetime64[s]"),
        ("heightmap", np.zeros((H, W), dtype="timedelta64[ms]"), "heightmap must be numeric"),
        ("heightmap", np.zeros((H, W), dtype=object), "heightmap must be numeric"),
        ("heightmap", np.zeros((H, W), dtype=np.complex64), "heightmap must be real"),
        ("target_reference", np.full((4, 4), -0.5), "target_reference has 16 cells below the table top"),
        ("target_reference", np.full((4, 4), 40.0), "target_reference has 16 cells above"),
        ("target_reference", np.zeros((4, 4), dtype="datetime64[D]"), "target_reference must be numeric"),
    ],
)
def test_observation_rejects_implausible_heights_and_dtypes(field, value, message):
    """Issue 17, finding 10: negative heights below the noise tolerance, heights of 1,000 m and
    non-numeric dtypes are an ObservationError naming the field."""
    kwargs = valid_kwargs()
    kwargs[field] = value
    with pytest.raises(ObservationError) as err:
        Observation(**kwargs)
    assert message in str(err.value)


def test_sensor_noise_and_stacked_objects_are_accepted():
    """Issue 17, finding 10: validation is not stricter than real data: a few millimetres below the
    table (depth noise) and heights above the bounds' 0.30 m z range (stacked objects) load."""
    kwargs = valid_kwargs()
    heights = np.array(kwargs["heightmap"], np.float32, copy=True)
    heights[0, 0], heights[1, 1] = -0.008, 0.45
    kwargs["heightmap"] = heights
    obs = Observation(**kwargs)
    assert obs.heightmap[0, 0] == np.float32(-0.008) and obs.heightmap[1, 1] == np.float32(0.45)
    tall = valid_kwargs()
    tall["bounds"] = np.array([[-0.25, 0.25], [-0.25, 0.25], [0.0, 3.0]])
    tall["heightmap"] = _with(np.asarray(tall["heightmap"], np.float32), (2, 2), 2.5)
    assert Observation(**tall).heightmap[2, 2] == 2.5


def test_masks_overlapping_everywhere_are_rejected():
    kwargs = valid_kwargs()
    masks = kwargs["masks"].copy()
    masks[1] = masks[0]
    kwargs["masks"] = masks
    with pytest.raises(ObservationError, match="overlap other masks everywhere"):
        Observation(**kwargs)


def test_partially_overlapping_masks_are_accepted():
    kwargs = valid_kwargs()
    masks = kwargs["masks"].copy()
    masks[1, 15:25, 15:25] = True  # overlaps mask 0 in a corner, keeps pixels of its own
    kwargs["masks"] = masks
    assert Observation(**kwargs).n_objects == 2


def test_hidden_target_and_numpy_index():
    kwargs = valid_kwargs()
    kwargs["target_index"] = None
    assert not Observation(**kwargs).target_visible
    kwargs["target_index"] = np.int64(1)
    assert Observation(**kwargs).target_index == 1


def test_other_workspace_sizes_are_accepted():
    workspace = Workspace(bounds=[[-0.2, 0.2], [-0.1, 0.1], [0, 0.3]], pixel_size=0.004)
    h, w = workspace.shape
    assert (h, w) == (50, 100)
    masks = np.zeros((1, h, w), dtype=bool)
    masks[0, 5:9, 5:9] = True
    obs = Observation(np.zeros((h, w)), masks, np.ones((3, 3)), (6.0, 6.0), 0, pixel_size=0.004, bounds=workspace.bounds)
    assert obs.heightmap.dtype == np.float32


def test_selection_validation():
    sel = Selection(probs=[0.25, 0.75], index=1, scores=[1.0, -np.inf])
    assert sel.probs.dtype == np.float64 and math.isclose(sel.probs.sum(), 1.0)
    with pytest.raises(SelectionError, match="sum to 1"):
        Selection(probs=[0.5, 0.6], index=0)
    with pytest.raises(SelectionError, match="non-negative"):
        Selection(probs=[1.5, -0.5], index=0)
    with pytest.raises(SelectionError, match="out of range"):
        Selection(probs=[1.0], index=1)
    with pytest.raises(SelectionError, match="scores must have shape"):
        Selection(probs=[1.0], index=0, scores=[1.0, 2.0])
    with pytest.raises(SelectionError, match="NaN"):
        Selection(probs=[1.0], index=0, scores=[np.nan])
    with pytest.raises(SelectionError, match="non-empty"):
        Selection(probs=[], index=0)


def test_push_grasp_validation_and_array_round_trip():
    grasp = PushGrasp((0.1, -0.05), angle=-math.pi / 2, aperture=0.05, pixel=(60, 70), rotation_bin=12)
    assert math.isclose(grasp.angle, 3 * math.pi / 2)
    back = PushGrasp.from_array(grasp.to_array(), Workspace())
    assert back.position == grasp.position and back.rotation_bin == 12 and back.pixel == (60, 70)
    with pytest.raises(ActionError, match="not in rotation_bin"):
        PushGrasp((0, 0), angle=0.0, aperture=0.05, rotation_bin=4)
    with pytest.raises(ActionError, match="aperture must be positive"):
        PushGrasp((0, 0), angle=0.0, aperture=0.0)
    with pytest.raises(ActionError, match="position must be a finite"):
        PushGrasp((0, np.nan), angle=0.0, aperture=0.05)
    with pytest.raises(ActionError, match="rotation_bin must be in"):
        PushGrasp((0, 0), angle=0.0, aperture=0.05, rotation_bin=16)
    with pytest.raises(ActionError, match=r"\(4,\) vector"):
        PushGrasp.from_array(np.zeros(3))


def test_execution_plan_validation():
    assert not ExecutionPlan.no_valid_action("boxed in").is_valid
    maps = np.full((16, 4, 4), -np.inf, dtype=np.float32)
    assert ExecutionPlan(None, score_maps=maps).score_maps.shape == (16, 4, 4)
    with pytest.raises(ActionError, match=r"\(16, H, W\)"):
        ExecutionPlan(None, score_maps=np.zeros((8, 4, 4)))
    with pytest.raises(ActionError, match="NaN or \\+inf"):
        ExecutionPlan(None, score_maps=np.full((16, 4, 4), np.inf))
    with pytest.raises(ActionError, match="PushGrasp or None"):
        ExecutionPlan(grasp=(0.0, 0.0))


def test_outcome_removal_flag():
    assert Outcome.OBSTACLE_REMOVED.removed_an_object and not Outcome.GRASP_MISSED.removed_an_object
    assert Outcome("sim_fault") is Outcome.SIM_FAULT
