import numpy as np
import pytest

from tests.fakes import valid_kwargs
from unveiler.core.seeding import SPLIT_SIZE, make_rng, observation_rng, seed_everything, split_of_seed, split_seed
from unveiler.core.types import Observation


def test_make_rng_is_deterministic_and_refuses_none():
    assert make_rng(3).random() == make_rng(3).random()
    rng = np.random.default_rng(1)
    assert make_rng(rng) is rng
    for bad in (None, -1, 1.5, True):
        with pytest.raises(ValueError, match="seed"):
            make_rng(bad)


def test_split_seeds_are_disjoint():
    train = {split_seed("train", i) for i in range(1000)}
    val = {split_seed("val", i) for i in range(1000)}
    evaluation = {split_seed("eval", i) for i in range(1000)}
    assert not (train & val) and not (train & evaluation) and not (val & evaluation)
    assert split_of_seed(split_seed("eval", 7)) == "eval"
    assert split_of_seed(split_seed("train", SPLIT_SIZE - 1)) == "train"
    with pytest.raises(ValueError, match="split must be one of"):
        split_seed("test", 0)
    with pytest.raises(ValueError, match="episode index"):
        split_seed("train", SPLIT_SIZE)


def test_observation_rng_depends_on_state_not_history():
    obs = Observation(**valid_kwargs())
    first = observation_rng(5, obs, 1).random()
    observation_rng(5, obs, 2).random()  # another draw in between changes nothing
    assert observation_rng(5, obs, 1).random() == first
    assert observation_rng(6, obs, 1).random() != first


def test_seed_everything_seeds_torch():
    torch = pytest.importorskip("torch")
    seed_everything(11)
    a = torch.rand(3)
    seed_everything(11)
    assert torch.equal(a, torch.rand(3))
