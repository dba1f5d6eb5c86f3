"""RotatedScene: one observation's heightmap in every bin's frame, computed once and shared."""

import copy
import dataclasses
import pickle

import numpy as np
import pytest

from unveiler.perception import normalise_heightmap, pad_for_rotation, rotate_to_bin
from unveiler.perception.rotation import RotatedScene, rotated_scene, to_bin_frame
from unveiler.synthetic import observe, random_scene


@pytest.fixture(scope="module")
def obs():
    return observe(*random_scene(np.random.default_rng(11), 10))


def test_the_rotated_scene_is_rotate_to_bin_of_the_padded_heightmap_per_bin(obs):
    scene = RotatedScene(obs.heightmap)
    padded, padding = pad_for_rotation(obs.heightmap)
    assert scene.shape == obs.shape and scene.padding == padding and np.array_equal(scene.padded, padded)
    assert scene.nearest.shape == (16, 144, 144) and scene.nearest.dtype == np.float32
    normalised, _ = pad_for_rotation(normalise_heightmap(obs.heightmap, 0.3))
    for k in range(16):
        assert np.array_equal(scene.nearest[k], rotate_to_bin(padded, k)), k
        assert np.array_equal(scene.normalised(k, 0.3), rotate_to_bin(normalised, k, "linear")), k
    assert not np.array_equal(scene.normalised(3, 0.2), scene.normalised(3, 0.3))  # one per max_height
    # Shared values cannot be changed by whoever reads them.
    for array in (scene.padded, scene.nearest, scene.normalised(5, 0.3)):
        with pytest.raises(ValueError, match="read-only"):
            array[0, 0] = 1.0


def test_each_rotation_is_computed_once(obs, monkeypatch):
    from unveiler.perception import rotation

    calls = []
    warp = rotation._warp
    monkeypatch.setattr(rotation, "_warp", lambda image, *args: calls.append(args[1]) or warp(image, *args))
    scene = RotatedScene(obs.heightmap)
    for _ in range(3):
        assert scene.nearest.shape == (16, 144, 144) and scene.normalised(2, 0.3).shape == (144, 144)
    assert calls.count("nearest") == 16 and calls.count("linear") == 1
    assert scene.memo("key", lambda: [1]) is scene.memo("key", lambda: [2])


def test_to_bin_frame_pads_and_rotates(obs):
    mask = obs.masks[2]
    for k in (0, 5, 10):
        assert np.array_equal(to_bin_frame(mask, k), rotate_to_bin(pad_for_rotation(mask)[0], k))
        assert np.array_equal(to_bin_frame(obs.heightmap, k, fill=0.5), rotate_to_bin(pad_for_rotation(obs.heightmap, fill=0.5)[0], k, fill=0.5))


def test_an_observation_keeps_its_rotated_scene_and_a_copy_does_not(obs):
    observation = dataclasses.replace(obs)
    scene = rotated_scene(observation)
    assert rotated_scene(observation) is scene
    assert rotated_scene(dataclasses.replace(observation)) is not scene  # a new value starts empty
    for other in (pickle.loads(pickle.dumps(observation)), copy.copy(observation), copy.deepcopy(observation)):
        assert other == observation and rotated_scene(other) is not scene  # the memo is a cache, not state
    assert "_memo" not in repr(observation) and observation == dataclasses.replace(observation)
