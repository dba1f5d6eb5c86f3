"""The decoder's checks of every rotation bin at once (issue 19) answer exactly as the per-bin
checks: the same free, reaching, sweeping and unknown-cell starts at every start in view, and
the same plans (maps, info, grasp) as the decoder that ran each bin's checks in turn on the
whole (16, P, P) maps."""

import dataclasses

import numpy as np
import pytest
import torch

from unveiler import GripperSpec, make_executor
from unveiler.core.types import ExecutionPlan, Observation
from unveiler.executors import fcn
from unveiler.executors.fcn import bins_toward_near_edges, collision_free, edge_gaps, fcn_config, rotated_inputs
from unveiler.executors.footprints import (
    FingerGeometry,
    StackedCollisionCheck,
    StackedFingers,
    _workspace_limits,
    _workspace_rows,
    capture_hits,
    finger_descent_hits,
    finger_sweep_hits,
    graspable_cells,
    layout_margin,
    stacked_capture_hits,
    stacked_finger_descent_hits,
    stacked_finger_sweep_hits,
    unknown_in_bins,
)
from unveiler.perception.rotation import pad_for_rotation, rotate_from_bin, rotated_scene, to_bin_frame, unrotate_score_maps
from unveiler.synthetic import observe, random_scene

SPEC = GripperSpec()
PIXEL = 0.005
MARGIN = 0.005
TINY = fcn_config("compact", channels=(4, 8, 8), dropout=0.0)


def with_unknown(obs: Observation) -> Observation:
    """``obs`` with two bands no camera saw (the masks cleared there, emptied objects dropped)."""
    unknown = np.zeros(obs.shape, dtype=bool)
    unknown[10:30, 20:70] = True
    unknown[60:64, :] = True
    masks = obs.masks & ~unknown
    keep = masks.reshape(len(masks), -1).any(axis=1)
    target = None if obs.target_index is None or not keep[obs.target_index] else int(np.cumsum(keep)[obs.target_index] - 1)
    return dataclasses.replace(obs, masks=masks[keep], unknown=unknown, target_index=target)


def tall_heights() -> np.ndarray:
    """(100, 100) metres: boxes below and above the grasp height, and above the palm."""
    rng = np.random.default_rng(3)
    heights = np.zeros((100, 100), dtype=np.float32)
    for _ in range(12):
        r, c = rng.integers(5, 90, size=2)
        heights[r : r + rng.integers(3, 12), c : c + rng.integers(3, 12)] = rng.choice([0.012, 0.03, 0.09, 0.2])
    return heights


def random_widths(rng: np.random.Generator, size: int) -> np.ndarray:
    """(16, P, P) apertures in metres across the gripper's range, its two limits included."""
    widths = rng.uniform(SPEC.aperture_min, SPEC.aperture_max, (16, size, size)).astype(np.float32)
    widths.reshape(-1)[::7] = SPEC.aperture_min
    widths.reshape(-1)[::11] = SPEC.aperture_max
    return widths


def stacked_fingers(shape: tuple[int, int], widths: np.ndarray) -> StackedFingers:
    geometry = FingerGeometry.of(SPEC, PIXEL, MARGIN)
    starts = fcn._in_view(shape, widths.shape[-1], layout_margin(geometry)).starts
    inner, outer = geometry.finger_rows(widths.reshape(-1).take(starts.at))
    return StackedFingers(geometry, starts, inner, outer)


def per_bin(fingers: StackedFingers, values: np.ndarray) -> list[np.ndarray]:
    """The stacked answers (one per start) split by bin, in the order of each bin's starts."""
    bounds = fingers.starts.bounds
    return [values[bounds[k] : bounds[k + 1]] for k in range(16)]


@pytest.mark.parametrize("unseen", [False, True], ids=["all-seen", "unknown-cells"])
def test_the_stacked_collision_check_is_each_bins_collision_filter(unseen):
    heights = tall_heights()
    unknown = np.zeros(heights.shape, dtype=bool)
    if unseen:
        unknown[40:48, 10:90] = True
    obs = Observation(
        heightmap=heights,
        masks=(heights > 0)[None] & ~unknown,
        target_reference=np.ones((4, 4), dtype=np.float32) * 0.03,
        target_prior_px=(50.0, 50.0),
        unknown=unknown if unseen else None,
    )
    scene, rotated_unknown = rotated_scene(obs), unknown_in_bins(obs)
    assert (scene.nearest > SPEC.grasp_height + SPEC.finger_length).any()  # the palm term is tested too
    widths = random_widths(np.random.default_rng(0), scene.padded.shape[0])
    fingers = stacked_fingers(obs.shape, widths)
    check = StackedCollisionCheck(scene.nearest, obs.shape, fingers.geometry, SPEC, MARGIN, rotated_unknown)
    stacked = per_bin(fingers, check.free(fingers))
    for k, at in enumerate(fcn._starts_in_view(obs.shape)):
        expected = collision_free(scene, k, widths[k].ravel().take(at), SPEC, PIXEL, MARGIN, at, rotated_unknown)
        assert np.array_equal(stacked[k], expected), k
    free = np.concatenate(stacked)
    assert 0.05 < free.mean() < 0.95


def test_the_stacked_reach_sweep_and_unknown_sums_are_each_bins():
    obs = observe(*random_scene(np.random.default_rng(8), 10))
    widths = random_widths(np.random.default_rng(1), 144)
    fingers = stacked_fingers(obs.shape, widths)
    geometry = fingers.geometry
    cells = graspable_cells(obs.heightmap, obs.masks[3], SPEC)
    unknown = np.zeros(obs.shape, dtype=bool)
    unknown[30:35, 10:60] = True
    stacks = {name: np.stack([to_bin_frame(image, k) for k in range(16)]) for name, image in (("cells", cells), ("unknown", unknown))}
    capture = per_bin(fingers, stacked_capture_hits(stacks["cells"], fingers))
    sweep = per_bin(fingers, stacked_finger_sweep_hits(stacks["cells"], fingers))
    descent = per_bin(fingers, stacked_finger_descent_hits(stacks["unknown"], fingers))
    for k, at in enumerate(fcn._starts_in_view(obs.shape)):
        inner, outer = geometry.finger_rows(widths[k].ravel().take(at))
        assert np.array_equal(capture[k], capture_hits(stacks["cells"][k], geometry, inner, at)), k
        assert np.array_equal(sweep[k], finger_sweep_hits(stacks["cells"][k], geometry, inner, outer, at)), k
        assert np.array_equal(descent[k], finger_descent_hits(stacks["unknown"][k], geometry, inner, outer, at)), k
    assert np.concatenate(capture).any() and np.concatenate(sweep).any() and np.concatenate(descent).any()
    # A subset of the starts reads the same sums.
    keep = np.random.default_rng(2).random(fingers.at.shape) < 0.3
    assert np.array_equal(stacked_capture_hits(stacks["cells"], fingers.subset(keep)), stacked_capture_hits(stacks["cells"], fingers)[keep])


def test_the_workspace_limit_is_the_two_read_finger_test():
    geometry = FingerGeometry.of(SPEC, PIXEL, MARGIN)
    limits = _workspace_limits((100, 100), geometry)
    size = limits.shape[-1]
    every = np.arange(size * size)
    for k, rows in enumerate(_workspace_rows((100, 100), geometry)):
        for outer in range(geometry.margin + 1):
            assert np.array_equal(outer <= limits[k].ravel(), rows.fingers_inside(outer, every)), (k, outer)


def test_a_finger_row_past_the_stacked_layout_is_refused():
    widths = np.full((16, 144, 144), SPEC.aperture_max, dtype=np.float32)
    fingers = stacked_fingers((100, 100), widths)
    fingers.check_rows(fingers.geometry.grow + 1)  # the widest aperture fits
    wide = StackedFingers(fingers.geometry, fingers.starts, fingers.inner, fingers.outer + fingers.margin)
    with pytest.raises(ValueError, match="outside|past the"):
        wide.check_rows(fingers.geometry.grow + 1)


# -- the plans against the per-bin decoder ---------------------------------------------------------


def per_bin_checked(executor, obs, index, logits, aperture, success):
    """What FCNExecutor._checked returned before the stacked checks (issue 19): each bin's
    checks in turn on the whole (16, P, P) maps; (maps, info, (bin, row, col, aperture)) or the
    "no valid action" plan."""
    g = executor.gripper
    widths = (g.aperture_min + aperture * (g.aperture_max - g.aperture_min)).astype(np.float32)
    rank_by = executor.rank_by if success is not None else "imitation"
    # log P(success) + the imitation logit, in torch's log-sigmoid as the decoder computes it.
    product = None if success is None else (torch.nn.functional.logsigmoid(torch.from_numpy(success)) + torch.from_numpy(logits)).numpy()
    ranking = {"success": success, "product": product}.get(rank_by, logits)
    if ranking is None:
        ranking = logits
    info = {
        "executor": "fcn",
        "config": executor.config.name,
        "collision_check": executor.collision_check,
        "reach_check": executor.reach_check,
        "rank_by": rank_by,
    }
    geometry = FingerGeometry.of(g, obs.pixel_size, executor.descent_margin)
    used = fcn._starts_in_view(obs.shape)

    def each_start(test):
        result = np.zeros(widths.shape, dtype=bool)
        flat = result.reshape(16, -1)
        for k in range(16):
            flat[k, used[k]] = test(k, widths[k].ravel().take(used[k]), used[k])
        return result

    unknown = unknown_in_bins(obs)
    if obs.unknown is not None:
        info["unknown_cells"] = int(np.count_nonzero(obs.unknown))
    scene = rotated_scene(obs)
    if executor.collision_check:
        free = each_start(lambda k, w, at: collision_free(scene, k, w, g, obs.pixel_size, executor.descent_margin, at, unknown))
        info["vetoed_fraction"] = float(1.0 - free.mean())
        ranking = np.where(free, ranking, -np.inf)
        if not np.isfinite(ranking).any():
            return ExecutionPlan.no_valid_action("no start in view of the decoder's map is collision-free", **info)
    elif unknown is not None:
        seen = each_start(lambda k, w, at: finger_descent_hits(unknown[k], geometry, *geometry.finger_rows(w), at) == 0)
        info["unknown_vetoed_fraction"] = float(1.0 - seen.mean())
        ranking = np.where(seen, ranking, -np.inf)
        if not np.isfinite(ranking).any():
            return ExecutionPlan.no_valid_action("every start in view of the decoder's map puts a finger down on a cell no camera saw", **info)
    if executor.reach_check:
        cells = graspable_cells(obs.heightmap, obs.masks[index], g)
        reaches = each_start(lambda k, w, at: capture_hits(to_bin_frame(cells, k), geometry, geometry.finger_rows(w)[0], at) > 0)
        reaching = np.where(reaches, ranking, -np.inf)
        info["reach_vetoed"] = int(np.isfinite(ranking).sum() - np.isfinite(reaching).sum())
        if not np.isfinite(reaching).any():
            return ExecutionPlan.no_valid_action("no start reaches", **info)
        ranking = reaching
    if executor.edge_margin > 0:
        toward_edge = bins_toward_near_edges(obs.masks[index], obs.pixel_size, executor.edge_margin)
        if toward_edge.all():
            toward_edge[:] = False
        ranking = np.where(toward_edge[:, None, None], -np.inf, ranking)
        info["edge_vetoed_bins"] = [int(k) for k in np.flatnonzero(toward_edge)]
    if executor.target_guard_margin > 0 and obs.target_index is not None:
        target = obs.masks[obs.target_index] & (obs.heightmap > g.grasp_height)
        if target.any() and min(edge_gaps(target, obs.pixel_size)) < executor.target_guard_margin:
            sweeps = each_start(lambda k, w, at: finger_sweep_hits(to_bin_frame(target, k), geometry, *geometry.finger_rows(w), at) > 0)
            guarded = np.where(sweeps, -np.inf, ranking)
            info["target_guard"] = bool(np.isfinite(guarded).any())
            ranking = guarded if info["target_guard"] else ranking
    _, padding = pad_for_rotation(obs.heightmap)
    maps = padding.crop(unrotate_score_maps(ranking, fill=-np.inf)).astype(np.float32)
    if not np.isfinite(maps).any():
        return ExecutionPlan.no_valid_action("every start vetoed", score_maps=maps, **info)
    k, r, c = (int(i) for i in np.unravel_index(int(np.argmax(maps)), maps.shape))
    aperture_map = padding.crop(rotate_from_bin(widths[k], k, "nearest", g.aperture_min))
    return maps, info, (k, r, c, float(aperture_map[r, c]))


def decoders(tmp_path):
    options = dict(config=TINY, allow_random=True, weights=tmp_path / "none.safetensors", avoid_repeats=False)
    success = dict(options, config=fcn_config("compact", channels=(4, 8, 8), dropout=0.0, success_head=True))
    return {
        "default": make_executor("fcn", **options),
        "unchecked": make_executor("fcn", **options, collision_check=False),
        "network-alone": make_executor("fcn", **options, collision_check=False, reach_check=False, edge_margin=0.25, target_guard_margin=1.0),
        "target-guard": make_executor("fcn", **options, target_guard_margin=1.0),
        "success-product": make_executor("fcn", **success),
        "success-alone": make_executor("fcn", **success, rank_by="success", collision_check=False),
    }


@pytest.mark.parametrize("seed,n,unseen", [(0, 12, False), (3, 8, True)], ids=["all-seen", "unknown-cells"])
def test_the_decoders_plans_are_the_per_bin_decoders(tmp_path, seed, n, unseen):
    obs = observe(*random_scene(np.random.default_rng(seed), n))
    obs = with_unknown(obs) if unseen else obs
    outputs = {}  # the network's maps, per decoder network and object
    compared = valid = 0
    for name, executor in decoders(tmp_path).items():
        for index in (0, obs.n_objects - 1):
            key = (executor.config, index)
            if key not in outputs:
                scenes, objects, padding = rotated_inputs(obs, index, executor.config)
                with torch.inference_mode():
                    out = executor.network.maps(scenes, objects)
                outputs[key] = (out.logits.numpy(), out.aperture.numpy(), None if out.success is None else out.success.numpy(), padding)
            logits, aperture, success, padding = outputs[key]
            expected = per_bin_checked(executor, obs, index, logits, aperture, success)
            scored = executor._checked(obs, index, rotated_scene(obs), padding, logits, aperture, success)
            compared += 1
            if isinstance(expected, ExecutionPlan):
                assert isinstance(scored, ExecutionPlan) and not scored.is_valid, (name, index)
                assert {k: v for k, v in scored.info.items() if k != "reason"} == {k: v for k, v in expected.info.items() if k != "reason"}
                continue
            maps, info, grasp = expected
            assert not isinstance(scored, ExecutionPlan), (name, index, scored.info)
            assert np.array_equal(scored.maps, maps) and scored.info == info, (name, index)
            plan = executor._plan_of(scored)
            assert (plan.grasp.rotation_bin, *plan.grasp.pixel, plan.grasp.aperture) == grasp, (name, index)
            valid += 1
    assert compared == 12 and valid >= 8


# What the shipped SRE + decoder chose on these scenes before the stacked checks (issue 19):
# (seed, objects) -> (object, rotation bin, start pixel, aperture in metres).
SHIPPED_DECISIONS = {
    (2026, 12): (2, 8, (60, 73), 0.0858612060546875),
    (1, 12): (4, 5, (81, 62), 0.07980882376432419),
    (2, 9): (1, 12, (17, 43), 0.06522470712661743),
    (7, 16): (0, 2, (70, 24), 0.0928059071302414),
}


def test_the_shipped_planner_decides_as_before():
    from unveiler import FactorisedPolicy, make_selector

    policy = FactorisedPolicy(make_selector("sre"), make_executor("fcn"))
    for (seed, n), (index, rotation_bin, pixel, aperture) in SHIPPED_DECISIONS.items():
        policy.reset()
        decision = policy.act(observe(*random_scene(np.random.default_rng(seed), n)))
        grasp = decision.plan.grasp
        assert (decision.selection.index, grasp.rotation_bin, grasp.pixel) == (index, rotation_bin, pixel), (seed, n)
        assert grasp.aperture == pytest.approx(aperture, abs=1e-6), (seed, n)
