"""Property tests: malformed observations raise ObservationError, and nothing else."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from tests.fakes import H, W, valid_kwargs
from unveiler.core.types import HEIGHT_TOLERANCE_M, Observation, ObservationError

junk = st.one_of(
    st.none(),
    st.text(max_size=3),
    st.integers(-5, 5),
    st.floats(allow_nan=True, allow_infinity=True),
    st.lists(st.floats(allow_nan=True), max_size=4),
    st.lists(st.lists(st.integers(), max_size=3), max_size=3),
    hnp.arrays(
        dtype=st.sampled_from([np.float32, np.float64, np.int32, np.uint8, np.bool_, np.complex64]),
        shape=hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=5),
    ),
)

FIELDS = ["heightmap", "masks", "target_reference", "target_prior_px", "target_index", "color", "pixel_size", "bounds"]


@settings(max_examples=300, deadline=None, derandomize=True)
@given(field=st.sampled_from(FIELDS), value=junk)
def test_junk_in_any_field_raises_observation_error_only(field, value):
    kwargs = valid_kwargs()
    kwargs[field] = value
    try:
        obs = Observation(**kwargs)
    except ObservationError:
        return
    # Whatever was accepted satisfies the documented invariants.
    assert obs.heightmap.shape == (H, W) and np.all(np.isfinite(obs.heightmap))
    assert obs.masks.dtype == np.bool_ and obs.masks.shape[1:] == (H, W)
    assert obs.target_reference.ndim == 2 and obs.target_reference.size > 0 and np.all(np.isfinite(obs.target_reference))
    assert 0 <= obs.target_prior_px[0] < H and 0 <= obs.target_prior_px[1] < W
    assert obs.target_index is None or 0 <= obs.target_index < obs.n_objects
    assert obs.color is None or (obs.color.shape == (H, W, 3) and obs.color.dtype == np.uint8)
    assert obs.pixel_size > 0 and obs.workspace.shape == (H, W)


@settings(max_examples=100, deadline=None, derandomize=True)
@given(
    heightmap=hnp.arrays(np.float32, (H, W), elements=st.floats(-1, 1, width=32) | st.just(np.float32(np.nan)) | st.just(np.float32(np.inf))),
)
def test_non_finite_heightmaps_are_rejected(heightmap):
    kwargs = valid_kwargs()
    kwargs["heightmap"] = heightmap
    # Finite heights from the table top up are valid; below the table's sensor tolerance they are
    # rejected (a depth in the wrong frame), as non-finite ones are.
    if np.all(np.isfinite(heightmap)) and heightmap.min() >= -HEIGHT_TOLERANCE_M:
        Observation(**kwargs)
    else:
        try:
            Observation(**kwargs)
        except ObservationError as err:
            assert "heightmap" in str(err)
        else:
            raise AssertionError("a non-finite or below-the-table heightmap was accepted")


@settings(max_examples=100, deadline=None, derandomize=True)
@given(n=st.integers(1, 4), data=st.data())
def test_random_masks_either_validate_or_name_the_masks(n, data):
    masks = data.draw(hnp.arrays(np.bool_, (n, H, W), elements=st.booleans(), fill=st.just(False)))
    kwargs = valid_kwargs()
    kwargs["masks"], kwargs["target_index"] = masks, 0
    try:
        obs = Observation(**kwargs)
    except ObservationError as err:
        assert "masks" in str(err)
    else:
        assert obs.n_objects == n and np.all(obs.masks.reshape(n, -1).any(axis=1))
