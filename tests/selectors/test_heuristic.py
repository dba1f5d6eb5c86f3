import numpy as np
import pytest

from tests.fakes import observation_from_boxes, square
from unveiler import make_selector
from unveiler.selectors.heuristic import min_max

# Hand-built scene (pixel centres): target T in the middle, obstacle A touching it, B near the
# right edge, C near the top edge, D lower left. Worked by hand:
#   d_edge  A 41.5  B 11.5  C 10.5  D 19.5   -> normalised A 1, B 1/31, C 0, D 9/31
#   d_tgt   A 8     B 38    C 40    D 36.06  -> normalised A 0, B 30/32, C 1, D 28.06/32
#   score   A 1.0   B 0.970 C 1.0   D 1.167  -> order B, then A/C tied (A nearer the target), D
T, A, B, C, D = (50, 50), (50, 58), (50, 88), (10, 50), (80, 30)


def scene(target_visible=True, order=(0, 1, 2, 3, 4)):
    centres = [T, A, B, C, D]
    boxes = [square(centres[i]) for i in order]
    target = order.index(0) if target_visible else None
    if not target_visible:
        boxes = [b for i, b in zip(order, boxes) if i != 0]
    return observation_from_boxes(boxes, target=target, prior=(50.0, 50.0))


def test_worked_example():
    sel = make_selector("heuristic").select(scene())
    assert sel.info["rule"] == "score"
    assert sel.index == 2  # B
    assert sel.info["order"] == [2, 1, 3, 4]
    assert sel.probs[0] == 0 and np.isclose(sel.probs.sum(), 1)
    assert np.argmax(sel.probs) == 2
    assert np.isclose(sel.scores[1], 1.0) and np.isclose(sel.scores[3], 1.0)
    assert np.isclose(sel.scores[2], 1 / 31 + 30 / 32)
    assert np.isclose(sel.probs[1], sel.probs[3])  # the tie shows in the distribution


def test_temperature_sets_the_probability_ratios():
    for temperature in (0.1, 0.5):
        sel = make_selector("heuristic", temperature=temperature).select(scene())
        assert np.isclose(sel.probs[2] / sel.probs[4], np.exp((sel.scores[4] - sel.scores[2]) / temperature))


def test_hidden_target_uses_the_prior():
    sel = make_selector("heuristic").select(scene(target_visible=False))
    assert sel.info["rule"] == "score_hidden_target"
    assert sel.info["order"] == [1, 0, 2, 3]  # B, A, C, D with the target's slot removed
    assert sel.probs.shape == (4,) and np.all(sel.probs > 0)


def test_object_order_does_not_change_the_choice():
    reference = make_selector("heuristic").select(scene())
    perm = (3, 1, 4, 0, 2)
    sel = make_selector("heuristic").select(scene(order=perm))
    chosen_original = perm[sel.index]
    assert chosen_original == 2
    assert np.allclose(sel.probs, reference.probs[list(perm)])


def test_few_objects_grasp_the_target():
    obs = observation_from_boxes([square(T), square(A), square(B)], target=0)
    sel = make_selector("heuristic").select(obs)
    assert sel.index == 0 and sel.info["rule"] == "few_objects" and sel.probs.tolist() == [1.0, 0.0, 0.0]


def test_target_nearest_the_edge_is_grasped():
    obs = observation_from_boxes([square((50, 5)), square((50, 12)), square(B), square(C), square(D)], target=0)
    sel = make_selector("heuristic").select(obs)
    assert sel.index == 0 and sel.info["rule"] == "target_nearest_edge"


def test_isolated_target_is_grasped():
    # T has no neighbour within 6 px; A is moved away.
    obs = observation_from_boxes([square(T), square((50, 70)), square(B), square(C), square(D)], target=0)
    sel = make_selector("heuristic").select(obs)
    assert sel.index == 0 and sel.info["rule"] == "target_isolated"
    crowded = make_selector("heuristic", clearance_px=20).select(obs)
    assert crowded.index != 0


def test_ties_break_by_target_distance_then_index():
    # 8 x 8 boxes placed symmetrically about the grid centre (49.5, 49.5). Left/right pair:
    # d_edge 41, d_target 9; top/bottom pair: d_edge 20, d_target 30. Normalised, all four
    # score exactly 1: the pair nearer the target goes first, and within it the lower index.
    boxes = [(46, 46, 54, 54), (46, 55, 54, 63), (46, 37, 54, 45), (16, 46, 24, 54), (76, 46, 84, 54)]
    obs = observation_from_boxes(boxes, target=0, prior=(49.5, 49.5))
    sel = make_selector("heuristic").select(obs)
    assert sel.info["rule"] == "score"
    assert np.allclose(sel.scores[1:], 1.0) and np.allclose(sel.probs[1:], 0.25)
    assert sel.index == 1 and sel.info["order"] == [1, 2, 3, 4]


def test_one_object_with_hidden_target():
    obs = observation_from_boxes([square(A)], target=None, prior=(50.0, 50.0))
    sel = make_selector("heuristic").select(obs)
    assert sel.index == 0 and sel.probs.tolist() == [1.0]


def test_min_max_of_equal_values_is_zero():
    assert min_max(np.array([3.0, 3.0])).tolist() == [0.0, 0.0]
    assert min_max(np.array([1.0, 2.0, 3.0])).tolist() == [0.0, 0.5, 1.0]


def test_bad_configuration():
    with pytest.raises(ValueError, match="temperature"):
        make_selector("heuristic", temperature=0)
