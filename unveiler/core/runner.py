"""The episode runner: one policy, one environment, one :class:`EpisodeRecord`.

The environment contract (DESIGN section 5, met by ``unveiler.sim.ClutterEnv``):
``reset(seed=, options=) -> (obs, info)`` and ``step(PushGrasp) -> (obs, reward, terminated,
truncated, info)``, where ``info["observation"]`` is the typed :class:`Observation`,
``info["outcome"]`` the step's :class:`Outcome` (step only) and ``info.get("acceptable")`` the
oracle's acceptable next removals for that observation, when the environment has an oracle.
"""

from __future__ import annotations

import traceback
from collections.abc import Callable, Mapping
from typing import Any, Protocol

from unveiler.core.records import EpisodeRecord, ObservationSummary, StepRecord, to_jsonable
from unveiler.core.types import Decision, Observation, Outcome

DEFAULT_MAX_STEPS = 6
"""The step cap of an episode: 6 attempts, the authors' evaluation protocol (the paper's tables);
15 is an option (``max_steps=15``)."""
_RESERVED_INFO_KEYS = ("observation", "outcome", "acceptable")


class RetrievalEnv(Protocol):
    """The part of a gymnasium environment the runner uses."""

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]: ...

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]: ...


class Policy(Protocol):
    """The part of a policy the runner uses: :class:`~unveiler.core.policy.FactorisedPolicy` is
    one, a wrapper that also records what another policy decides (DAgger's labelling) another."""

    def reset(self) -> None: ...

    def act(self, obs: Observation) -> Decision: ...


def _fault(where: str, exc: BaseException) -> str:
    frame = traceback.extract_tb(exc.__traceback__)[-1] if exc.__traceback__ else None
    place = f" at {frame.filename}:{frame.lineno}" if frame else ""
    return f"{where}: {type(exc).__name__}: {exc}{place}"


def _observation(info: Mapping[str, Any]) -> Observation:
    obs = info.get("observation")
    if not isinstance(obs, Observation):
        raise TypeError(f"env info['observation'] must be an Observation, got {type(obs).__name__}")
    return obs


def _acceptable(info: Mapping[str, Any]) -> tuple[int, ...] | None:
    labels = info.get("acceptable")
    return None if labels is None else tuple(int(i) for i in labels)


def _extras(info: Mapping[str, Any], reward: float) -> dict[str, Any]:
    """The environment's step info that a record can keep; values JSON cannot hold are kept
    as their repr, so nothing is dropped silently."""
    extras: dict[str, Any] = {"reward": float(reward)}
    for key, value in info.items():
        if key in _RESERVED_INFO_KEYS:
            continue
        try:
            extras[str(key)] = to_jsonable(value)
        except TypeError:
            extras[str(key)] = repr(value)
    return extras


def run_episode(
    policy: Policy,
    env: RetrievalEnv,
    max_steps: int = DEFAULT_MAX_STEPS,
    *,
    seed: int | None = None,
    options: dict[str, Any] | None = None,
    episode_id: str | None = None,
    info: Mapping[str, Any] | None = None,
    on_step: Callable[[Observation, Decision, StepRecord], None] | None = None,
) -> EpisodeRecord:
    """Run ``policy`` in ``env`` until the target is retrieved, the env ends the episode, or
    ``max_steps`` attempts (the final grasp included) have been made (default
    :data:`DEFAULT_MAX_STEPS`, 6).

    The cap only stops the loop: with a deterministic policy and environment, the first ``n``
    steps of an episode run at cap ``N >= n`` are the episode run at cap ``n``
    (:meth:`EpisodeRecord.at_cap` derives it), because nothing after the ``n``-th step, not
    even its resulting observation, is read at cap ``n``.

    A plan without a valid push-grasp is recorded as ``NO_VALID_ACTION``: it uses up a step and
    leaves the scene as it was. An exception in ``env.step`` is recorded as a ``SIM_FAULT`` step
    and ends the episode; an exception in ``env.reset`` or in the policy ends it with
    ``EpisodeRecord.error`` set. No exception other than KeyboardInterrupt/SystemExit leaves
    this function, so one bad episode never stops an evaluation.

    ``on_step(obs, decision, step_record)`` is called after each step (e.g. to draw it); an
    exception it raises is the caller's and propagates.
    """
    if not isinstance(max_steps, int) or max_steps < 1:
        raise ValueError(f"max_steps must be a positive integer, got {max_steps!r}")
    episode_id = episode_id if episode_id is not None else f"seed-{seed}"
    meta = dict(info or {})
    steps: list[StepRecord] = []

    def record(error: str | None = None) -> EpisodeRecord:
        return EpisodeRecord(episode_id=episode_id, seed=seed, max_steps=max_steps, steps=tuple(steps), error=error, info=meta)

    try:
        policy.reset()
        _, env_info = env.reset(seed=seed, options=options)
        obs = _observation(env_info)
    except Exception as exc:  # noqa: BLE001 - a fault in one episode must not end the evaluation
        return record(_fault("reset", exc))

    for t in range(max_steps):
        acceptable = _acceptable(env_info)
        try:
            decision = policy.act(obs)
        except Exception as exc:  # noqa: BLE001
            return record(_fault(f"policy at step {t}", exc))
        summary = ObservationSummary.of(obs)
        if not decision.plan.is_valid:
            steps.append(StepRecord(t, summary, decision.selection, acceptable, decision.plan, Outcome.NO_VALID_ACTION, decision.timings))
            if on_step is not None:
                on_step(obs, decision, steps[-1])
            continue
        try:
            _, reward, terminated, truncated, env_info = env.step(decision.plan.grasp)
            outcome = Outcome(env_info["outcome"])
        except Exception as exc:  # noqa: BLE001
            fault = _fault(f"env.step at step {t}", exc)
            steps.append(StepRecord(t, summary, decision.selection, acceptable, decision.plan, Outcome.SIM_FAULT, decision.timings, {"error": fault}))
            return record(fault)
        steps.append(StepRecord(t, summary, decision.selection, acceptable, decision.plan, outcome, decision.timings, _extras(env_info, reward)))
        if on_step is not None:
            on_step(obs, decision, steps[-1])
        if outcome is Outcome.TARGET_RETRIEVED or terminated or truncated or t == max_steps - 1:
            break  # at the cap the next observation is not read: a run's first n steps are the run at cap n
        try:
            obs = _observation(env_info)
        except TypeError as exc:
            return record(_fault(f"env.step at step {t}", exc))
    return record()
