"""The RGB-D planner on the committed example scenes: no simulator anywhere on the path."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from unveiler.perception.camera import PerceptionError
from unveiler.perception.rgbd import RGBDFrame, heightmap_from_rgbd
from unveiler.perception.scenes import load_scene
from unveiler.planner import RGBDPlanner

ROOT = Path(__file__).resolve().parents[1]
SCENES = sorted((ROOT / "examples" / "scenes").iterdir())


@pytest.mark.parametrize("folder", SCENES, ids=lambda p: p.name)
def test_a_frame_gives_an_object_its_mask_and_a_world_grasp(folder):
    scene = load_scene(folder)
    planner = RGBDPlanner("heuristic", "analytic", workspace=scene.workspace)
    removal = planner.plan(scene.depth, scene.intrinsics, scene.camera_pose, scene.reference, tuple(scene.prior_world), scene.color)
    obs = removal.observation
    assert np.array_equal(removal.mask, obs.masks[removal.index]) and removal.is_target == (removal.index == obs.target_index)
    assert removal.grasp is not None and np.all(np.abs(removal.grasp.position) <= 0.25)
    # Later frames of the same task need no prior: the tracker keeps the target's place.
    again = planner.plan(scene.depth, scene.intrinsics, scene.camera_pose, scene.reference, color=scene.color)
    assert again.index == removal.index
    planner.reset()
    with pytest.raises(PerceptionError, match="needs prior_world"):
        planner.plan(scene.depth, scene.intrinsics, scene.camera_pose, scene.reference)


def test_the_example_script_runs_without_the_simulator():
    script = ROOT / "examples" / "plan_from_rgbd.py"
    code = f"import runpy, sys; sys.argv = ['plan', sys.argv[1]]; runpy.run_path({str(script)!r}, run_name='__main__'); print('pybullet' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code, str(SCENES[0])], capture_output=True, text=True, check=True).stdout
    assert "push-grasp at" in out and out.strip().endswith("False")


def test_todays_call_and_one_frame_give_the_same_removal():
    scene = load_scene(SCENES[0])
    frame = RGBDFrame(scene.depth, scene.intrinsics, scene.camera_pose, scene.color, scene.depth_units)
    old = RGBDPlanner("heuristic", "analytic", workspace=scene.workspace)
    new = RGBDPlanner("heuristic", "analytic", workspace=scene.workspace)
    a = old.plan(scene.depth, scene.intrinsics, scene.camera_pose, scene.reference, tuple(scene.prior_world), scene.color, scene.depth_units)
    b = new.plan(frame, scene.reference, prior_world=tuple(scene.prior_world))
    c = new.plan([frame], scene.reference)  # the same scene again: the executor's memory moves the grasp
    assert a.observation == b.observation == c.observation and a.grasp == b.grasp and a.index == b.index == c.index
    fused = heightmap_from_rgbd(scene.depth, scene.intrinsics, scene.camera_pose, scene.workspace, scene.color, scene.depth_units)
    np.testing.assert_array_equal(a.observation.heightmap, fused.filled)
    assert (a.observation.unknown is None) == (not fused.unknown.any())


def test_oblique_frames_give_unknown_cells_that_no_mask_covers_and_no_finger_touches():
    from tests.executors.test_unknown_cells import finger_cells
    from tests.perception.test_multiview import BACK, FRONT, K, render

    reference = np.full((12, 12), 0.05, dtype=np.float32)  # the 5 cm box seen alone
    one = [RGBDFrame(render(K, FRONT), K, FRONT)]
    two = [*one, RGBDFrame(render(K, BACK), K, BACK)]
    removals = []
    for frames in (one, two):
        planner = RGBDPlanner("heuristic", "analytic")
        removal = planner.plan(frames, reference, prior_world=(0.08, 0.09))
        obs = removal.observation
        assert obs.n_objects == 3 and obs.masks[obs.target_index].sum() > 100
        assert removal.grasp is not None
        if obs.unknown is not None:
            assert not (obs.masks & obs.unknown).any() and not (finger_cells(removal.grasp, obs) & obs.unknown).any()
        removals.append(removal)
    unknown_one = removals[0].observation.unknown
    assert unknown_one is not None and unknown_one.sum() > 150
    unknown_two = removals[1].observation.unknown
    assert unknown_two is None or unknown_two.sum() < 0.1 * unknown_one.sum()
    # The shadow behind the 12 cm box reads as tall as the box, and is no object's.
    r, c = removals[0].observation.workspace.world_to_pixel(np.array([[-0.17, 0.0]]))[0]
    assert unknown_one[r, c] and removals[0].observation.heightmap[r, c] == pytest.approx(0.12, abs=0.002)
    with pytest.raises(PerceptionError, match="frames\\[1\\] must be an RGBDFrame"):
        RGBDPlanner("heuristic", "analytic").plan([one[0], "depth.png"], reference, prior_world=(0.08, 0.09))


def test_the_default_planner_is_the_progress_decision_with_the_outcome_decoder():
    from unveiler.core.geometry import GRIPPERS
    from unveiler.core.policy_spec import DEFAULT_PLANNERS, default_planner

    planner = RGBDPlanner()
    policy = planner.policy
    assert (policy.decide, policy.objective, policy.top_k, policy.obstacle_value) == ("joint", "progress", 1, 0.5)
    assert policy.executor.predicts_success and policy.fallback
    assert default_planner() == default_planner(GRIPPERS["compact"]) == DEFAULT_PLANNERS["compact"]
    assert default_planner(GRIPPERS["household"]) == DEFAULT_PLANNERS["household"]
    household = RGBDPlanner(executor_config={"gripper": GRIPPERS["household"]}).policy
    assert household.executor.gripper == GRIPPERS["household"] and household.decide == "joint"
    # Naming a pair keeps today's sequential decision; a label decides as it says.
    assert RGBDPlanner("sre", "fcn").policy.decide == "sequential"
    assert RGBDPlanner(policy="heuristic+analytic").policy.decide == "sequential"
    with pytest.raises(ValueError, match="not both"):
        RGBDPlanner("sre", policy="sre+fcn")


def test_the_default_planner_plans_an_example_scene():
    scene = load_scene(SCENES[0])
    removal = RGBDPlanner(workspace=scene.workspace).plan(
        scene.depth, scene.intrinsics, scene.camera_pose, scene.reference, tuple(scene.prior_world), scene.color
    )
    assert removal.grasp is not None and removal.decision.selection.info["decided"] == "joint"
