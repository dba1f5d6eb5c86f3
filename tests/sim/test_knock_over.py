"""A target knocked over by a push: ``World.tip_over``, ``ClutterEnv.knock_over_target`` and
``segmentation-report --knock-over-target`` (how the target matcher copes with a target that
no longer rests as its upright reference shows)."""

import json

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from unveiler.cli import main
from unveiler.eval.cases import shipped_cases
from unveiler.eval.conditions import Condition
from unveiler.eval.segmentation import markdown, segmentation_accuracy
from unveiler.perception.segmentation import DepthSegmenter
from unveiler.sim.env import ClutterEnv, EpisodeOverError
from unveiler.sim.objects import model_from_mesh
from unveiler.sim.world import World

pytestmark = pytest.mark.sim

POST = model_from_mesh("post", trimesh.creation.box((0.03, 0.04, 0.08)))  # stands 8 cm tall


def test_a_standing_post_tipped_over_lies_on_a_long_side():
    world = World()
    post = world.add_object(POST, (0.0, 0.0, 0.041))
    world.settle()
    assert world.aabb(post)[1][2] == pytest.approx(0.08, abs=0.003)
    world.tip_over(post, (1.0, 0.0))  # about x: the 4 cm side turns up
    low, high = world.aabb(post)
    assert 0.035 < high[2] < 0.05 and low[2] > -0.005  # lying on a 4 cm side (AABBs carry a few mm of margin), not through the table
    assert not world.off_table(post)
    world.close()


@pytest.mark.parametrize("axis", [(0.0, 0.0), (1.0, 0.0, 0.0), (np.nan, 1.0)])
def test_tip_over_refuses_an_axis_that_is_not_horizontal(axis):
    world = World()
    post = world.add_object(POST, (0.0, 0.0, 0.041))
    with pytest.raises(ValueError, match="horizontal direction"):
        world.tip_over(post, axis)
    with pytest.raises(ValueError, match="not an object"):
        world.tip_over(post + 100)
    world.close()


def test_the_knocked_over_target_is_observed_again_without_a_step():
    env = ClutterEnv()
    with pytest.raises(EpisodeOverError, match="knock_over_target"):
        env.knock_over_target()
    case = sorted((shipped_cases() / "2-6-partial").glob("*.json"))[0]
    env.reset(options={"case": case})
    before = env.world.pose(env.target_body)[1]
    obs = env.knock_over_target((0.0, 1.0))
    after = env.world.pose(env.target_body)[1]
    turned = (Rotation.from_quat(after) * Rotation.from_quat(before).inv()).magnitude()
    assert turned > np.pi / 4  # it fell over (settling may turn it on, not back)
    assert obs is env.current_observation and env.steps == 0
    assert obs.target_reference.shape == env.case.target_reference.shape  # the reference stays the case's
    env.close()


def test_segmentation_accuracy_on_knocked_over_targets_says_how_many_it_left_out():
    results = segmentation_accuracy(DepthSegmenter(), shipped_cases(), [Condition.parse("2-6-partial")], 2, knock_over=True)
    row = results["2-6-partial"]
    assert row["scenes"] + row["knocked_out"] == 2 and 0 <= row["target_matching_true_masks"] <= 1
    assert "knocked out" in markdown(results)
    upright = segmentation_accuracy(DepthSegmenter(), shipped_cases(), [Condition.parse("2-6-partial")], 2)
    assert "knocked_out" not in upright["2-6-partial"] and "knocked out" not in markdown(upright)


def test_the_report_flag_knocks_targets_over_and_refuses_exported_scenes(tmp_path):
    assert main(["segmentation-report", "--scenes", "1", "--conditions", "2-6-partial", "--knock-over-target", "--out", str(tmp_path)]) == 0
    payload = json.loads((tmp_path / "segmentation.json").read_text())
    assert payload["knock_over"] is True and "knocked_out" in payload["results"]["depth"]["2-6-partial"]
    assert "knocked over" in (tmp_path / "segmentation.md").read_text()
    with pytest.raises(SystemExit, match="does not apply to exported"):
        main(["segmentation-report", "--scene-dirs", str(tmp_path), "--knock-over-target", "--out", str(tmp_path)])


def test_the_report_takes_matcher_options_and_names_them(tmp_path):
    out = tmp_path / "rule5-off"
    assert main(["segmentation-report", "--scenes", "1", "--conditions", "2-6-partial", "--matcher-opt", "pose_min_score=None", "--out", str(out)]) == 0
    assert json.loads((out / "segmentation.json").read_text())["matcher"]["pose_min_score"] is None
    assert "pose_min_score=None" in (out / "segmentation.md").read_text()
    with pytest.raises(SystemExit, match="pose_tolernce"):
        main(["segmentation-report", "--matcher-opt", "pose_tolernce=0.5", "--out", str(tmp_path)])
    with pytest.raises(SystemExit, match="must be a number"):
        main(["segmentation-report", "--matcher-opt", "pose_tolerance=wide", "--out", str(tmp_path)])
