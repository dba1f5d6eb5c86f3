"""The CLIP-Grounding selector on a tiny randomly initialised CLIP built offline."""

import numpy as np
import pytest

pytest.importorskip("transformers")

from tests.fakes import observation_from_boxes  # noqa: E402
from unveiler import make_selector  # noqa: E402
from unveiler.selectors.clip import ENV_VAR, ClipUnavailableError, build_tiny_clip, reference_view  # noqa: E402

# Box 0 is 8 x 8 px at 5 cm with even corners: its centred view equals the fake observation's
# 8 x 8 x 0.05 m reference pasted in the centre of the window (the centroid rounds to the same
# pixel), so any CLIP embeds the two identically. The others differ in size or height.
BOXES = [(20, 20, 28, 28), (60, 20, 66, 26), (20, 60, 28, 68), (60, 60, 64, 74)]
HEIGHTS = [0.05, 0.05, 0.15, 0.05]


@pytest.fixture(scope="module")
def tiny_clip(tmp_path_factory):
    return build_tiny_clip(tmp_path_factory.mktemp("tiny-clip"), seed=0)


def test_the_object_that_looks_like_the_reference_is_grounded(tiny_clip):
    obs = observation_from_boxes(BOXES, target=None, heights=HEIGHTS, prior=(40.0, 40.0))
    sel = make_selector("clip", model_dir=str(tiny_clip)).select(obs)
    assert sel.index == 0
    assert sel.scores[0] == pytest.approx(1.0, abs=1e-5)
    assert np.all(sel.scores[1:] < sel.scores[0])
    assert sel.probs.sum() == pytest.approx(1.0) and np.argmax(sel.probs) == 0
    assert sel.info["rule"] == "clip" and "text_similarity" not in sel.info


def test_clip_is_equivariant_to_object_order(tiny_clip):
    order = [2, 0, 3, 1]
    obs = observation_from_boxes(BOXES, target=None, heights=HEIGHTS, prior=(40.0, 40.0))
    shuffled = observation_from_boxes([BOXES[i] for i in order], target=None, heights=[HEIGHTS[i] for i in order], prior=(40.0, 40.0))
    selector = make_selector("clip", model_dir=str(tiny_clip))
    probs, shuffled_probs = selector.select(obs).probs, selector.select(shuffled).probs
    np.testing.assert_allclose(shuffled_probs, probs[order], atol=1e-6)


def test_a_text_prompt_adds_text_similarity_deterministically(tiny_clip):
    obs = observation_from_boxes(BOXES, target=0, heights=HEIGHTS)
    first = make_selector("clip", model_dir=str(tiny_clip), prompt="a red mug").select(obs)
    again = make_selector("clip", model_dir=str(tiny_clip), prompt="a red mug").select(obs)
    assert len(first.info["text_similarity"]) == len(BOXES)
    np.testing.assert_allclose(first.scores, (np.array(first.info["image_similarity"]) + np.array(first.info["text_similarity"])) / 2, atol=1e-4)
    np.testing.assert_array_equal(first.probs, again.probs)


def test_without_weights_it_says_where_to_put_them(monkeypatch, tmp_path):
    monkeypatch.delenv(ENV_VAR, raising=False)
    with pytest.raises(ClipUnavailableError, match=ENV_VAR):
        make_selector("clip")
    with pytest.raises(ClipUnavailableError, match="no config.json"):
        make_selector("clip", model_dir=str(tmp_path))


def test_the_directory_may_come_from_the_environment(monkeypatch, tiny_clip):
    monkeypatch.setenv(ENV_VAR, str(tiny_clip))
    assert make_selector("clip").model_dir == str(tiny_clip)


def test_a_prompt_without_a_tokenizer_is_a_clear_error(tmp_path):
    model = build_tiny_clip(tmp_path / "no-tokenizer", with_tokenizer=False)
    with pytest.raises(ClipUnavailableError, match="tokenizer"):
        make_selector("clip", model_dir=str(model), prompt="a mug")


def test_reference_view_centres_and_crops():
    small = reference_view(np.ones((4, 6), np.float32), 10)
    assert small.shape == (10, 10) and small.sum() == 24 and small[3:7, 2:8].all()
    big = reference_view(np.arange(400, dtype=np.float32).reshape(20, 20), 10)
    assert big.shape == (10, 10) and big[0, 0] == 5 * 20 + 5


def test_building_and_loading_leave_torch_state_to_the_caller(tmp_path):
    """The same seed gives the same tiny model, and neither writing it nor loading it reseeds
    torch's global generator or changes its thread count."""
    import torch

    threads = torch.get_num_threads()
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    first = build_tiny_clip(tmp_path / "a", seed=5)
    build_tiny_clip(tmp_path / "b", seed=5)
    make_selector("clip", model_dir=first)
    assert torch.equal(torch.rand(3), expected)
    assert torch.get_num_threads() == threads
    assert (first / "model.safetensors").read_bytes() == (tmp_path / "b" / "model.safetensors").read_bytes()
