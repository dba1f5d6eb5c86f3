"""Observation.unknown: the cells no camera saw, validated and frozen like the other fields."""

import dataclasses
import pickle

import numpy as np
import pytest

from tests.fakes import H, W, valid_kwargs
from unveiler.core.types import Observation, ObservationError


def shadow() -> np.ndarray:
    """(H, W) bool: a strip beside object 0 (rows 10-19, cols 10-19 in valid_kwargs)."""
    unknown = np.zeros((H, W), dtype=bool)
    unknown[10:20, 20:26] = True
    return unknown


def test_unknown_is_optional_and_frozen_as_a_copy():
    assert Observation(**valid_kwargs()).unknown is None
    given = shadow()
    obs = Observation(**valid_kwargs(), unknown=given)
    assert obs.unknown is not given and np.array_equal(obs.unknown, given) and obs.unknown.sum() == 60
    given[0, 0] = True  # the caller's array is not the observation's
    assert not obs.unknown[0, 0]
    with pytest.raises(ValueError):
        obs.unknown[0, 0] = True


def test_no_unknown_cell_is_stored_as_none():
    obs = Observation(**valid_kwargs(), unknown=np.zeros((H, W), dtype=bool))
    assert obs.unknown is None and obs == Observation(**valid_kwargs())


@pytest.mark.parametrize(
    "unknown, message",
    [
        (np.zeros((H, W - 1), dtype=bool), f"unknown must have the heightmap's shape \\({H}, {W}\\), got \\({H}, {W - 1}\\)"),
        (np.zeros((1, H, W), dtype=bool), "unknown must have the heightmap's shape"),
        (np.zeros((H, W), dtype=np.uint8), "unknown must have dtype bool, got uint8"),
        (np.zeros((H, W), dtype=np.float32), "unknown must have dtype bool, got float32"),
        ("everything", "unknown must be an array, got str"),
    ],
)
def test_bad_unknown_maps_are_named(unknown, message):
    with pytest.raises(ObservationError, match=message):
        Observation(**valid_kwargs(), unknown=unknown)


def test_a_mask_may_not_cover_an_unknown_cell():
    unknown = shadow()
    unknown[45, 45] = True  # inside object 1
    unknown[12, 12] = True  # inside object 0
    with pytest.raises(ObservationError, match="masks \\[0, 1\\] cover unknown cells.*masks & ~unknown"):
        Observation(**valid_kwargs(), unknown=unknown)


def test_equality_copies_and_pickles_keep_the_unknown_cells():
    obs = Observation(**valid_kwargs(), unknown=shadow())
    other = shadow()
    other[30, 30] = True
    assert obs == Observation(**valid_kwargs(), unknown=shadow())
    assert obs != Observation(**valid_kwargs(), unknown=other) and obs != Observation(**valid_kwargs())
    assert np.array_equal(dataclasses.replace(obs).unknown, obs.unknown)
    back = pickle.loads(pickle.dumps(obs))
    assert back == obs and np.array_equal(back.unknown, obs.unknown)
