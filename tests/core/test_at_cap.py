"""EpisodeRecord.at_cap: an episode run at a larger step cap, cut to a smaller one, is the
episode run at the smaller cap (the runner's cap only stops its loop)."""

import numpy as np
import pytest

from tests.fakes import CentroidExecutor, ScriptedEnv, ScriptedSelector, observation_from_boxes, square
from unveiler import FactorisedPolicy, Outcome, run_episode
from unveiler.core.records import EpisodeRecord
from unveiler.core.runner import DEFAULT_MAX_STEPS


def obs():
    return observation_from_boxes([square((20, 20)), square((50, 50)), square((80, 80))], target=0)


def comparable(record: EpisodeRecord) -> dict:
    """A record's content without what a rerun changes (timings) or a derivation adds."""
    data = record.to_dict()
    data["info"].pop("derived_from_max_steps", None)
    for step in data["steps"]:
        step.pop("timings")
    return data


class BrokenObservationEnv(ScriptedEnv):
    """A ScriptedEnv whose step ``bad`` (0-based) returns no typed observation."""

    def __init__(self, outcomes, bad):
        super().__init__(obs(), outcomes)
        self.bad = bad

    def step(self, action):
        t = self.t
        result = super().step(action)
        if t == self.bad:
            return (*result[:4], {**result[4], "observation": "not an observation"})
        return result


class FailingSelector(ScriptedSelector):
    """A ScriptedSelector that raises on its call number ``fail``."""

    def __init__(self, script, fail):
        super().__init__(script)
        self.fail = fail

    def select(self, obs):
        if self.calls == self.fail:
            raise ZeroDivisionError("selector bug")
        return super().select(obs)


def episodes(rng):
    """A random scripted episode: (policy factory, env factory)."""
    outcomes = list(rng.choice([Outcome.GRASP_MISSED, Outcome.OBSTACLE_REMOVED, Outcome.SLIPPED, Outcome.TARGET_RETRIEVED], size=12, p=[0.4, 0.3, 0.2, 0.1]))
    kind = rng.integers(4)
    if kind == 1:  # a simulator fault somewhere
        outcomes[int(rng.integers(12))] = RuntimeError("solver exploded")
    script = [int(i) for i in rng.integers(0, 3, size=12)]
    refuse = [int(rng.integers(3))] if rng.random() < 0.5 else []
    fail = int(rng.integers(1, 12)) if kind == 2 else -1
    bad = int(rng.integers(12)) if kind == 3 else -1

    def policy():
        return FactorisedPolicy(FailingSelector(script, fail), CentroidExecutor(refuse=refuse))

    def env():
        return BrokenObservationEnv(outcomes, bad)

    return policy, env


def test_the_default_cap_is_the_papers_protocol():
    assert DEFAULT_MAX_STEPS == 6
    record = run_episode(FactorisedPolicy(ScriptedSelector([1]), CentroidExecutor()), ScriptedEnv(obs(), [Outcome.GRASP_MISSED] * 20))
    assert record.max_steps == 6 and record.n_steps == 6 and record.end_reason == "step_cap"


@pytest.mark.parametrize("seed", range(40))
def test_a_run_at_a_larger_cap_cut_to_a_smaller_one_is_the_run_at_that_cap(seed):
    policy, env = episodes(np.random.default_rng(seed))
    long = run_episode(policy(), env(), max_steps=12, seed=seed)
    for n in range(1, 13):
        short = run_episode(policy(), env(), max_steps=n, seed=seed)
        derived = long.at_cap(n)
        assert comparable(derived) == comparable(short), n
        assert derived.success == short.success and derived.n_steps == short.n_steps and derived.error == short.error
        assert derived.end_reason == short.end_reason and derived.max_steps == n


def test_at_cap_cuts_steps_success_and_errors():
    env = ScriptedEnv(obs(), [Outcome.GRASP_MISSED] * 7 + [Outcome.TARGET_RETRIEVED])
    record = run_episode(FactorisedPolicy(ScriptedSelector([1]), CentroidExecutor()), env, max_steps=15, seed=1)
    assert record.success and record.n_steps == 8 and record.end_reason == "target_retrieved"
    six = record.at_cap(6)
    assert not six.success and six.n_steps == 6 and six.max_steps == 6 and six.error is None and six.end_reason == "step_cap"
    assert six.info["derived_from_max_steps"] == 15 and six.episode_id == record.episode_id and six.seed == 1
    assert six.at_cap(3).info["derived_from_max_steps"] == 15  # the cap it was run at, not the view's
    assert record.at_cap(8).success and record.at_cap(15) is record
    # a simulator fault at step 6 (0-based 5) is within cap 6; at step 8 it is not
    fault = run_episode(FactorisedPolicy(ScriptedSelector([1]), CentroidExecutor()), ScriptedEnv(obs(), [Outcome.GRASP_MISSED] * 5 + [RuntimeError("x")]))
    assert fault.error and fault.at_cap(6).error == fault.error and fault.at_cap(5).error is None
    assert EpisodeRecord.from_json(six.to_json()).to_dict() == six.to_dict()  # a view is a valid record


@pytest.mark.parametrize("n", [0, -1, 1.5, True, "6"])
def test_at_cap_refuses_what_is_not_a_cap(n):
    record = EpisodeRecord("e", None, 15, ())
    with pytest.raises(ValueError, match="integer >= 1"):
        record.at_cap(n)


def test_at_cap_refuses_a_cap_larger_than_the_run():
    with pytest.raises(ValueError, match="was run at step cap 6; a larger cap cannot be derived"):
        EpisodeRecord("e", None, 6, ()).at_cap(15)


def test_the_runner_reads_nothing_after_its_last_step():
    """An unreadable observation after the cap's last step is never read at that cap."""
    env = BrokenObservationEnv([Outcome.GRASP_MISSED] * 4, bad=2)
    record = run_episode(FactorisedPolicy(ScriptedSelector([1]), CentroidExecutor()), env, max_steps=3)
    assert record.error is None and record.n_steps == 3
    record = run_episode(FactorisedPolicy(ScriptedSelector([1]), CentroidExecutor()), BrokenObservationEnv([Outcome.GRASP_MISSED] * 4, bad=2), max_steps=4)
    assert "env.step at step 2" in record.error and record.n_steps == 3 and record.at_cap(3).error is None
