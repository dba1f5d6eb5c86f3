"""The RGB-D planner on the committed example scenes: no simulator anywhere on the path."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from unveiler.perception.camera import PerceptionError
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
