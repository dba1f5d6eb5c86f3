import dataclasses

import numpy as np
import pytest

from tests.fakes import observation_from_boxes
from unveiler import make_executor
from unveiler.executors.memory import TriedStarts

BOXES = [(46, 46, 54, 54), (46, 60, 54, 70)]


def next_step(obs, heightmap=None):
    """The observation of the next step: a new object, the same scene unless ``heightmap``."""
    return dataclasses.replace(obs, heightmap=obs.heightmap.copy() if heightmap is None else heightmap)


@pytest.mark.parametrize("name,config", [("analytic", {}), ("fcn", {"allow_random": True, "weights": "absent.safetensors"})])
def test_an_unchanged_scene_gets_a_different_start(name, config):
    executor = make_executor(name, **config)
    obs = observation_from_boxes(BOXES, target=0)
    first = executor.plan(obs, 0)
    # The same observation object is the same step (e.g. a fallback): same answer.
    assert executor.plan(obs, 0).grasp == first.grasp
    second = executor.plan(next_step(obs), 0)
    assert second.is_valid and second.info["tried_starts"] == 1
    k, (r, c) = first.grasp.rotation_bin, first.grasp.pixel
    assert np.all(np.isneginf(second.score_maps[k, r - 2 : r + 3, c - 2 : c + 3]))
    assert (second.grasp.rotation_bin, second.grasp.pixel) != (k, (r, c))
    # A new episode forgets.
    executor.reset()
    assert executor.plan(next_step(obs), 0).grasp == first.grasp


def test_a_changed_scene_clears_the_memory():
    executor = make_executor("analytic")
    obs = observation_from_boxes(BOXES, target=0)
    first = executor.plan(obs, 0)
    executor.plan(next_step(obs), 0)
    moved = obs.heightmap.copy()
    moved[20:30, 20:30] = 0.05  # 100 cells (1 %) are not a changed scene, 101 are
    moved[30, 20] = 0.05
    third = executor.plan(next_step(obs, moved), 0)
    assert third.info["tried_starts"] == 0 and third.grasp == first.grasp


def test_memory_can_be_switched_off_and_checks_its_arguments():
    executor = make_executor("analytic", avoid_repeats=False)
    obs = observation_from_boxes(BOXES, target=0)
    assert executor.plan(next_step(obs), 0).grasp == executor.plan(next_step(obs), 0).grasp
    with pytest.raises(ValueError, match="radius_px"):
        TriedStarts(radius_px=-1)
    with pytest.raises(ValueError, match="follow veto"):
        TriedStarts().remember(obs, None)
