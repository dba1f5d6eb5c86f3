import pytest

from tests.fakes import CentroidExecutor, ScriptedEnv, ScriptedSelector, observation_from_boxes, square
from unveiler import FactorisedPolicy, Outcome, run_episode


def obs():
    return observation_from_boxes([square((20, 20)), square((50, 50)), square((80, 80))], target=0)


def test_episode_ends_when_the_target_is_retrieved():
    selector = ScriptedSelector([2, 1, 0])
    env = ScriptedEnv(obs(), [Outcome.OBSTACLE_REMOVED, Outcome.GRASP_MISSED, Outcome.TARGET_RETRIEVED, Outcome.SLIPPED])
    record = run_episode(FactorisedPolicy(selector, CentroidExecutor()), env, max_steps=15, seed=4)
    assert record.success and record.n_steps == 3 and record.error is None
    assert [s.outcome for s in record.steps] == [Outcome.OBSTACLE_REMOVED, Outcome.GRASP_MISSED, Outcome.TARGET_RETRIEVED]
    assert record.steps[0].acceptable == (0,) and record.steps[0].info["moved"] == {"3": 0.01}
    assert record.steps[2].info["reward"] == 1.0
    assert selector.resets == 1 and record.seed == 4 and record.episode_id == "seed-4"


def test_the_step_cap_is_respected():
    env = ScriptedEnv(obs(), [Outcome.GRASP_MISSED] * 20)
    record = run_episode(FactorisedPolicy(ScriptedSelector([1]), CentroidExecutor()), env, max_steps=5)
    assert record.n_steps == 5 and not record.success and len(env.steps) == 5


def test_no_valid_action_uses_a_step_without_touching_the_env():
    env = ScriptedEnv(obs(), [Outcome.TARGET_RETRIEVED])
    record = run_episode(FactorisedPolicy(ScriptedSelector([1, 0]), CentroidExecutor(refuse=[1])), env, max_steps=15)
    assert [s.outcome for s in record.steps] == [Outcome.NO_VALID_ACTION, Outcome.TARGET_RETRIEVED]
    assert len(env.steps) == 1


def test_a_simulator_fault_is_recorded_and_ends_only_this_episode():
    env = ScriptedEnv(obs(), [Outcome.OBSTACLE_REMOVED, RuntimeError("solver exploded")])
    record = run_episode(FactorisedPolicy(ScriptedSelector([1]), CentroidExecutor()), env)
    assert [s.outcome for s in record.steps] == [Outcome.OBSTACLE_REMOVED, Outcome.SIM_FAULT]
    assert "solver exploded" in record.error and "solver exploded" in record.steps[1].info["error"]


def test_reset_and_policy_faults_end_the_episode_with_an_error():
    record = run_episode(FactorisedPolicy(ScriptedSelector([1]), CentroidExecutor()), ScriptedEnv(obs(), [], reset_error=OSError("no display")))
    assert record.n_steps == 0 and record.error.startswith("reset: OSError: no display")

    class Broken:
        def select(self, obs):
            raise ZeroDivisionError("bug")

    record = run_episode(FactorisedPolicy(Broken(), CentroidExecutor()), ScriptedEnv(obs(), [Outcome.TARGET_RETRIEVED]))
    assert record.n_steps == 0 and "policy at step 0: ZeroDivisionError: bug" in record.error


def test_bad_step_cap_is_refused():
    with pytest.raises(ValueError, match="max_steps"):
        run_episode(FactorisedPolicy(ScriptedSelector([1]), CentroidExecutor()), ScriptedEnv(obs(), []), max_steps=0)


def test_on_step_sees_every_step():
    seen = []
    env = ScriptedEnv(obs(), [Outcome.GRASP_MISSED, Outcome.TARGET_RETRIEVED])
    policy = FactorisedPolicy(ScriptedSelector([1, 0]), CentroidExecutor(refuse=[]))
    record = run_episode(policy, env, on_step=lambda o, d, s: seen.append((o.n_objects, d.selection.index, s.outcome)))
    assert seen == [(3, 1, Outcome.GRASP_MISSED), (3, 0, Outcome.TARGET_RETRIEVED)] and record.success
