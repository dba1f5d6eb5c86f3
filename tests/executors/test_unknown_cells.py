"""Unknown cells (Observation.unknown) are blocked for the fingers of every executor, and an
observation without any plans exactly as before."""

import dataclasses
import math

import numpy as np
import pytest

from unveiler import GripperSpec, make_executor
from unveiler.core.types import Observation, PushGrasp
from unveiler.executors.fcn import collision_free, fcn_config
from unveiler.executors.footprints import CollisionCheck, FingerGeometry, collision_check, unknown_in_bins
from unveiler.perception.rotation import pad_for_rotation, rotate_to_bin, rotated_scene, to_bin_frame
from unveiler.synthetic import observe, random_scene

SPEC = GripperSpec()
TINY = fcn_config("compact", channels=(4, 8, 8), dropout=0.0)


def finger_cells(grasp: PushGrasp, obs: Observation, gripper: GripperSpec = SPEC, shrink: float = 0.001) -> np.ndarray:
    """(H, W) bool: the cells under either finger where it comes down at the start of the push
    (the fingers' rectangles, ``finger_width`` along the push and ``finger_thickness`` across,
    their inner faces ``aperture`` apart, shrunk by ``shrink`` metres), sampled every 0.5 mm."""
    push = np.array([math.cos(grasp.angle), math.sin(grasp.angle)])
    across = np.array([-push[1], push[0]])
    along = np.arange(-gripper.finger_width / 2 + shrink, gripper.finger_width / 2 - shrink + 1e-9, 0.0005)
    depth = np.arange(grasp.aperture / 2 + shrink, grasp.aperture / 2 + gripper.finger_thickness - shrink + 1e-9, 0.0005)
    cells = np.zeros(obs.shape, dtype=bool)
    for side in (-1.0, 1.0):
        a, d = np.meshgrid(along, depth)
        points = np.asarray(grasp.position) + a.reshape(-1, 1) * push + side * d.reshape(-1, 1) * across
        pixels = obs.workspace.world_to_pixel(points)
        inside = np.all((pixels >= 0) & (pixels < np.array(obs.shape)), axis=1)
        cells[pixels[inside, 0], pixels[inside, 1]] = True
    return cells


@pytest.fixture(scope="module")
def scene():
    return observe(*random_scene(np.random.default_rng(20), 6))


def executors(tmp_path):
    weights = tmp_path / "none.safetensors"
    return {
        "analytic": make_executor("analytic", avoid_repeats=False),
        "fcn": make_executor("fcn", config=TINY, allow_random=True, weights=weights, avoid_repeats=False),
        "fcn-unchecked": make_executor("fcn", config=TINY, allow_random=True, weights=weights, avoid_repeats=False, collision_check=False),
    }


@pytest.mark.parametrize("name", ["analytic", "fcn", "fcn-unchecked"])
def test_no_finger_comes_down_on_a_cell_no_camera_saw(scene, tmp_path, name):
    executor = executors(tmp_path)[name]
    for index in range(scene.n_objects):
        before = executor.plan(scene, index)
        if before.grasp is None:
            continue
        # Where the fingers went is now unseen: the plan must move them.
        unknown = finger_cells(before.grasp, scene) & ~scene.masks.any(axis=0)
        assert unknown.sum() >= 4
        hidden = dataclasses.replace(scene, unknown=unknown)
        after = executor.plan(hidden, index)
        assert after.info["unknown_cells"] == int(unknown.sum())
        if after.grasp is not None:
            assert not (finger_cells(after.grasp, hidden) & unknown).any()
            assert (after.grasp.pixel, after.grasp.rotation_bin) != (before.grasp.pixel, before.grasp.rotation_bin)
            # Every start the map still allows keeps its fingers off the unknown cells.
            assert np.isfinite(after.score_maps).sum() < np.isfinite(before.score_maps).sum()
        return
    pytest.fail("no object of the scene had a plan")


def test_a_workspace_mostly_unseen_leaves_the_fingers_only_the_seen_part(scene):
    # Everything but a band of rows around object 0 is unknown (masks keep their cells).
    rows = np.flatnonzero(scene.masks[0].any(axis=1))
    unknown = np.ones(scene.shape, dtype=bool)
    unknown[max(0, rows[0] - 12) : rows[-1] + 13] = False
    unknown &= ~scene.masks.any(axis=0)
    hidden = dataclasses.replace(scene, unknown=unknown)
    plan = make_executor("analytic", avoid_repeats=False).plan(hidden, 0)
    assert plan.grasp is not None and not (finger_cells(plan.grasp, hidden) & unknown).any()
    # The band is along the rows: only pushes along it (bins near 0 or 8) can keep both fingers in it.
    assert plan.grasp.rotation_bin in (15, 0, 1, 7, 8, 9)
    nothing = dataclasses.replace(scene, unknown=~scene.masks.any(axis=0))
    assert not make_executor("analytic", avoid_repeats=False).plan(nothing, 0).is_valid


def test_the_sample_variant_starts_on_no_unknown_cell(scene):
    sampler = make_executor("analytic", variant="sample")
    before = sampler.plan(scene, 0)
    unknown = np.zeros(scene.shape, dtype=bool)
    r, c = before.grasp.pixel
    unknown[r - 1 : r + 2, c - 1 : c + 2] = True
    unknown &= ~scene.masks.any(axis=0)
    after = sampler.plan(dataclasses.replace(scene, unknown=unknown), 0)
    assert after.grasp is not None and not unknown[after.grasp.pixel]


@pytest.mark.parametrize("name", ["analytic", "fcn", "fcn-unchecked"])
def test_without_unknown_cells_the_plans_are_unchanged(scene, tmp_path, name):
    first, second = executors(tmp_path)[name], executors(tmp_path)[name]
    unseen_nothing = dataclasses.replace(scene, unknown=np.zeros(scene.shape, dtype=bool))
    assert unseen_nothing.unknown is None
    for index in range(scene.n_objects):
        a, b = first.plan(scene, index), second.plan(unseen_nothing, index)
        assert a.grasp == b.grasp and a.info == b.info and "unknown_cells" not in a.info
        assert (a.score_maps is None) == (b.score_maps is None)
        if a.score_maps is not None:
            np.testing.assert_array_equal(a.score_maps, b.score_maps)


def test_the_unknown_cells_turn_with_the_heights(scene):
    # A heightmap that is 0.2 m exactly on the unknown cells: its rotation and theirs must agree
    # cell for cell in every bin (the same nearest-neighbour rotation).
    unknown = np.zeros(scene.shape, dtype=bool)
    unknown[5:30, 60:64] = True
    unknown[70, 10:40] = True
    unknown &= ~scene.masks.any(axis=0)
    marked = Observation(
        heightmap=np.where(unknown, np.float32(0.2), np.float32(0.0)),
        masks=scene.masks,
        target_reference=scene.target_reference,
        target_prior_px=scene.target_prior_px,
        unknown=unknown,
    )
    rotated = unknown_in_bins(marked)
    assert rotated.shape == (16, *rotated_scene(marked).padded.shape) and not rotated.flags.writeable
    for k in range(16):
        np.testing.assert_array_equal(rotated[k], rotated_scene(marked).nearest[k] == np.float32(0.2))
        np.testing.assert_array_equal(rotated[k], to_bin_frame(unknown, k))
    assert unknown_in_bins(marked) is rotated  # kept with the observation
    assert unknown_in_bins(dataclasses.replace(marked)) is not rotated and unknown_in_bins(scene) is None


@pytest.mark.parametrize("k", [0, 5, 10])
def test_an_unknown_cell_blocks_a_finger_as_a_tall_cell_does_but_not_the_palm(k):
    rng = np.random.default_rng(k)
    heights = np.zeros((100, 100), dtype=np.float32)
    heights[40:60, 45:55] = 0.08
    unknown = rng.random((100, 100)) < 0.03
    unknown[40:60, 45:55] = False
    geometry = FingerGeometry.of(SPEC, 0.005, 0.005)
    rot_heights = rotate_to_bin(pad_for_rotation(heights)[0], k)
    rot_unknown = to_bin_frame(unknown, k)
    check = CollisionCheck(rot_heights, k, (100, 100), geometry, SPEC, 0.005, unknown=rot_unknown)
    # Unknown cells raised to the grasp height: above the fingers' clearance, below the palm's.
    as_tall = CollisionCheck(np.where(rot_unknown, np.float32(SPEC.grasp_height), rot_heights), k, (100, 100), geometry, SPEC, 0.005)
    plain = CollisionCheck(rot_heights, k, (100, 100), geometry, SPEC, 0.005)
    apertures = rng.uniform(SPEC.aperture_min, SPEC.aperture_max, size=rot_heights.shape).astype(np.float32)
    inner, outer = geometry.finger_rows(apertures)
    np.testing.assert_array_equal(check.free(inner, outer), as_tall.free(inner, outer))
    assert check.free(inner, outer).sum() < plain.free(inner, outer).sum()
    with pytest.raises(ValueError, match="unknown must be a \\(144, 144\\) bool map"):
        CollisionCheck(rot_heights, k, (100, 100), geometry, SPEC, 0.005, unknown=rot_unknown.astype(np.uint8))


def test_the_kept_collision_check_tells_an_observation_with_unknown_cells_apart(scene):
    unknown = np.zeros(scene.shape, dtype=bool)
    unknown[:, :30] = True
    unknown &= ~scene.masks.any(axis=0)
    hidden = dataclasses.replace(scene, unknown=unknown)
    scene_of_hidden = rotated_scene(hidden)
    geometry = FingerGeometry.of(SPEC, hidden.pixel_size, 0.005)
    blind = collision_check(scene_of_hidden, 3, geometry, SPEC, 0.005)
    seeing = collision_check(scene_of_hidden, 3, geometry, SPEC, 0.005, unknown_in_bins(hidden))
    assert blind is not seeing and seeing is collision_check(scene_of_hidden, 3, geometry, SPEC, 0.005, unknown_in_bins(hidden))
    free_blind = collision_free(scene_of_hidden, 3, 0.05, SPEC, hidden.pixel_size, 0.005)
    free_seeing = collision_free(scene_of_hidden, 3, 0.05, SPEC, hidden.pixel_size, 0.005, unknown=unknown_in_bins(hidden))
    assert np.all(free_seeing <= free_blind) and free_seeing.sum() < free_blind.sum()
