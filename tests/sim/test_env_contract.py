"""ClutterEnv's action and episode contract (issue 17, finding 6): actions outside
``action_space`` are rejected, stepping after termination, truncation or close() raises a clear
error, and the constructor's arguments are validated."""

import math

import numpy as np
import pytest

from unveiler.core.types import ActionError, PushGrasp
from unveiler.eval.cases import shipped_cases
from unveiler.sim import ClutterEnv, SceneCase
from unveiler.sim.env import EpisodeOverError
from unveiler.sim.world import SimulationFault

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def case() -> SceneCase:
    return SceneCase.load(sorted((shipped_cases() / "2-6-partial").glob("case-*.json"))[0])


@pytest.mark.parametrize("max_steps", [-1, 0, 1.5, True, "6"])
def test_max_steps_must_be_a_positive_integer(max_steps):
    """issue 17, finding 6: max_steps=-1 was accepted."""
    with pytest.raises(ValueError, match="max_steps must be an integer >= 1"):
        ClutterEnv(max_steps=max_steps)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [({"scene": "partial"}, "scene must be a SceneSpec"), ({"gui": "yes"}, "gui must be True or False"), ({"render_mode": "human"}, "render_mode")],
)
def test_other_constructor_arguments_are_checked(kwargs, message):
    """issue 17, finding 6: the constructor validates its arguments before starting a simulator."""
    with pytest.raises((TypeError, ValueError), match=message):
        ClutterEnv(**kwargs)


def test_actions_outside_the_action_space_are_rejected_and_not_counted(case):
    """issue 17, finding 6: a start at x = 10 m and an aperture of 1e6 m were executed."""
    env = ClutterEnv()
    try:
        env.reset(options={"case": case})
        with pytest.raises(ActionError, match=r"action x = 10 m is outside the action space"):
            env.step(np.array([10.0, 0.0, 0.0, 0.05]))
        with pytest.raises(ActionError, match=r"action aperture = 1e\+06 m is outside"):
            env.step(PushGrasp((0.0, 0.0), 0.0, 1e6))
        assert env.steps == 0
        # The angle is wrapped, not rejected: -pi/2 is 3 pi / 2.
        _, _, _, _, info = env.step(np.array([0.2, 0.2, -math.pi / 2, 0.05]))
        assert env.steps == 1 and "outcome" in info
    finally:
        env.close()


def test_stepping_after_truncation_termination_or_close_raises_and_says_reset(case, monkeypatch):
    """issue 17, finding 6: stepping after truncation went on; after the end a raw pybullet.error."""
    env = ClutterEnv()
    with pytest.raises(EpisodeOverError, match="call reset"):
        env.step_without_action()
    env.reset(options={"case": case, "max_steps": 1})
    *_, truncated, _ = env.step_without_action("nothing")
    assert truncated
    for call in (lambda: env.step(np.array([0.2, 0.2, 0.0, 0.05])), lambda: env.step_without_action(), lambda: env.step_ideal(0)):
        with pytest.raises(EpisodeOverError, match=r"truncated at its step cap \(1 steps\).*call reset\(\)"):
            call()
    env.reset(options={"case": case})

    def fault() -> None:
        raise SimulationFault("objects through the table")

    monkeypatch.setattr(env.world, "check_state", fault)
    _, _, terminated, _, info = env.step(np.array([0.2, 0.2, 0.0, 0.05]))
    assert terminated and info["outcome"].value == "sim_fault"
    with pytest.raises(EpisodeOverError, match="terminated on a simulator fault.*call reset"):
        env.step(np.array([0.2, 0.2, 0.0, 0.05]))
    monkeypatch.undo()
    env.reset(options={"case": case})
    env.close()
    env.close()
    with pytest.raises(EpisodeOverError, match="closed ClutterEnv: make a new ClutterEnv"):
        env.step(np.array([0.2, 0.2, 0.0, 0.05]))
    with pytest.raises(EpisodeOverError, match="closed"):
        env.reset(options={"case": case})
