"""The heightmap is padded and rotated once per observation, whatever plans on it."""

import numpy as np
import pytest

from unveiler import FactorisedPolicy, make_executor, make_selector
from unveiler.executors.fcn import fcn_config
from unveiler.perception import normalise_heightmap, pad_for_rotation, rotation
from unveiler.synthetic import observe, random_scene

TINY = fcn_config("compact", channels=(4, 8, 8), dropout=0.0)


@pytest.fixture
def rotations(monkeypatch):
    """Every RotatedScene built and every image warped, as they happen."""
    built, warped = [], []
    init, warp = rotation.RotatedScene.__init__, rotation._warp

    def counting_init(self, heightmap):
        built.append(self)
        init(self, heightmap)

    monkeypatch.setattr(rotation.RotatedScene, "__init__", counting_init)
    monkeypatch.setattr(rotation, "_warp", lambda image, *args: warped.append(np.array(image)) or warp(image, *args))
    return built, warped


def heightmap_warps(warped, obs, max_height=0.30):
    """How many of the warped images were the padded heightmap (in metres or normalised)."""
    padded, _ = pad_for_rotation(obs.heightmap)
    normalised, _ = pad_for_rotation(normalise_heightmap(obs.heightmap, max_height))
    return sum(image.shape == padded.shape and (np.array_equal(image, padded) or np.array_equal(image, normalised)) for image in warped)


def test_the_analytic_planner_rotates_the_heightmap_once_for_every_object(rotations):
    built, warped = rotations
    obs = observe(*random_scene(np.random.default_rng(2026), 12))
    policy = FactorisedPolicy(make_selector("heuristic"), make_executor("analytic"), fallback=True)
    assert policy.act(obs).plan.is_valid
    policy.action_distribution(obs)  # plans all 12 objects
    assert len(built) == 1 and heightmap_warps(warped, obs) == 16


def test_the_decoder_and_its_collision_check_share_one_rotation_of_the_heightmap(rotations, tmp_path):
    built, warped = rotations
    obs = observe(*random_scene(np.random.default_rng(7), 9))
    decoder = make_executor("fcn", config=TINY, allow_random=True, weights=tmp_path / "none.safetensors", avoid_repeats=False)
    policy = FactorisedPolicy(make_selector("heuristic"), decoder, fallback=True)
    policy.act(obs)
    policy.action_distribution(obs)  # every object again, on the same observation
    make_executor("analytic").plan(obs, 0)  # another executor on it as well
    # 16 nearest (collision check, analytic) and 16 linear (the network's scene input) in all.
    assert len(built) == 1 and heightmap_warps(warped, obs) == 32


def test_a_new_observation_is_rotated_anew(rotations):
    built, _ = rotations
    analytic = make_executor("analytic", avoid_repeats=False)
    for seed in range(2):
        analytic.plan(observe(*random_scene(np.random.default_rng(seed), 5)), 0)
    assert len(built) == 2
