"""The cap is only a reset option: on the shipped cases, an episode run at cap 15 and cut to 6
steps (EpisodeRecord.at_cap) is the episode run at cap 6, decision for decision.

Which case goes past 6 steps depends on the simulator's floating point, which differs between
CPUs (a random+analytic case that took 8 steps on one machine took 5 on another), so each test
plays the shipped cases in order until one has been cut, comparing every one it plays."""

from pathlib import Path

import pytest

from tests.core.test_at_cap import comparable
from unveiler.core.policy_spec import PolicySpec
from unveiler.eval.cases import shipped_cases
from unveiler.eval.rollouts import Job, case_files, play_job

CONDITION = "9-12-partial"


@pytest.mark.sim
@pytest.mark.parametrize(
    "label, cases",
    [
        ("heuristic+analytic", slice(1, 8)),
        ("random+analytic", slice(2, 8)),
    ],
)
def test_a_cap_15_episode_cut_to_6_steps_is_the_cap_6_episode(label, cases, tmp_path):
    from unveiler.sim.env import ClutterEnv

    policy = PolicySpec.parse(label)
    env = ClutterEnv()
    cut = []
    try:
        for case in case_files(shipped_cases() / CONDITION)[cases]:
            long, short = (play_job(Job(policy, case, Path(tmp_path / "unused.jsonl.gz"), cap, {"condition": CONDITION}), env) for cap in (15, 6))
            derived = long.at_cap(6)
            assert long.max_steps == 15 and short.max_steps == derived.max_steps == 6
            assert [s.selection.index for s in derived.steps] == [s.selection.index for s in short.steps]
            assert [s.plan.grasp for s in derived.steps] == [s.plan.grasp for s in short.steps]
            assert [s.outcome for s in derived.steps] == [s.outcome for s in short.steps]
            assert (derived.success, derived.n_steps, derived.error, derived.end_reason) == (short.success, short.n_steps, short.error, short.end_reason)
            assert comparable(derived) == comparable(short)  # every other field too, timings aside
            cut.append(long.n_steps > 6)
            if cut[-1]:
                break
    finally:
        env.close()
    assert any(cut), "no episode went past 6 steps: the truncation was not exercised"
