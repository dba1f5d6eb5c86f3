"""The demonstration runs behind ``unveiler decide`` and ``unveiler demo``: one decision on a
numpy-rendered synthetic scene (no simulator), and a few simulated retrievals on the shipped
cases with one overlay picture per step."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from unveiler.core.options import mask_secrets
from unveiler.core.types import Decision, Observation


def synthetic_decision(seed: int, n_objects: int, hidden: bool, selector: str, executor: str) -> tuple[Observation, Decision]:
    """A synthetic scene of ``n_objects`` (the target covered when ``hidden``) from ``seed`` and
    the decision of ``selector`` + ``executor`` on it; each is a component name with optional
    options, ``name[key=value,...]`` (:mod:`unveiler.core.options`)."""
    from unveiler.core.options import parse_component
    from unveiler.core.policy import FactorisedPolicy
    from unveiler.core.registry import make_executor, make_selector
    from unveiler.core.seeding import make_rng
    from unveiler.synthetic import observe, random_scene

    selector_name, selector_options = parse_component(selector)
    executor_name, executor_options = parse_component(executor)
    objects, target = random_scene(make_rng(seed), n_objects=n_objects, hidden_target=hidden)
    obs = observe(objects, target)
    policy = FactorisedPolicy(make_selector(selector_name, **selector_options), make_executor(executor_name, **executor_options))
    return obs, policy.act(obs)


def describe_decision(obs: Observation, decision: Decision, selector: str, executor: str, seed: int) -> str:
    """A few lines for people: the scene, the selector's choice and probabilities (those of at
    least 0.001, most probable first), the push-grasp in metres / degrees / millimetres, the timings."""
    sel, grasp = decision.selection, decision.plan.grasp
    if obs.target_visible:
        target_text = f"object {obs.target_index}"
    else:
        target_text = f"hidden (prior at pixel {tuple(round(v, 1) for v in obs.target_prior_px)})"
    order = np.argsort(-sel.probs, kind="stable")
    selector, executor = mask_secrets(selector), mask_secrets(executor)  # printed: an api_key=... stays out
    lines = [
        f"Synthetic scene: seed {seed}, {obs.n_objects} visible objects, target {target_text}",
        f"Selector {selector!r}: remove object {sel.index} (rule: {sel.info.get('rule', '-')})",
        "  probabilities: " + ", ".join(f"{i}: {sel.probs[i]:.3f}" for i in order if sel.probs[i] >= 0.001),
    ]
    if grasp is None:
        lines.append(f"Executor {executor!r}: no valid push-grasp ({decision.plan.info.get('reason')})")
    else:
        lines.append(
            f"Executor {executor!r}: push-grasp at ({grasp.position[0]:+.3f}, {grasp.position[1]:+.3f}) m, "
            f"angle {np.degrees(grasp.angle):.1f} deg (bin {grasp.rotation_bin}), aperture {grasp.aperture * 1000:.1f} mm, "
            f"pixel {grasp.pixel}"
        )
    lines.append(f"Timings: selector {decision.timings.selector_s * 1000:.1f} ms, executor {decision.timings.executor_s * 1000:.1f} ms")
    return "\n".join(lines)


def default_demo_policy(tier: str = "compact") -> str:
    """The demo's policy: the default planner for ``tier``'s gripper
    (:func:`~unveiler.core.policy_spec.default_planner`) when the shipped SRE and that
    gripper's outcome decoder are there, else the heuristic pair (``heuristic+analytic``)."""
    from unveiler.core.geometry import gripper_for
    from unveiler.core.policy_spec import default_planner
    from unveiler.eval.cases import tier_gripper
    from unveiler.nn.shipping import weights_folder

    decoder = "fcn-household.safetensors" if tier_gripper(tier) == "household" else "fcn-compact-outcomes-r2.safetensors"
    learned = all((weights_folder() / name).is_file() for name in ("sre-compact.safetensors", decoder))
    return default_planner(gripper_for(tier_gripper(tier))) if learned else "heuristic+analytic"


def run_demo(
    policy_label: str,
    episodes: int,
    max_steps: int,
    cases: str | os.PathLike[str],
    out: str | os.PathLike[str],
    fallback: bool = True,
    report: Callable[[str], Any] = print,
    tier: str = "compact",
) -> str:
    """Simulated retrievals: episode k runs on the (k // 6)-th shipped case of the grid's
    condition k mod 6, so a few episodes cover every density and occlusion, all on one simulator.
    Appends each record to the episode store ``out/episodes.jsonl.gz`` and compacts it at the end;
    a rerun into the same ``out`` resumes like ``unveiler eval``: an episode the store already
    holds (same policy, fallback, case and step cap) is reported from it, not run again. Writes
    ``out/episode-<k>/step-<nn>.png`` (the decision overlay of each step of an episode it runs),
    passes one line per episode to ``report``, and returns the summary table (markdown) with a
    closing line on the time taken. The simulator's scene spec (used for a scene only where no
    case is given) draws from the unseen objects of ``tier`` (:func:`unveiler.eval.cases.tier_object_set`),
    and plays with the tier's gripper (:func:`unveiler.eval.cases.tier_gripper`)."""
    from unveiler.core.geometry import gripper_for
    from unveiler.core.policy_spec import PolicySpec
    from unveiler.eval.cases import tier_gripper, tier_object_set
    from unveiler.eval.conditions import GRID
    from unveiler.eval.metrics import summarise
    from unveiler.eval.rollouts import Job, RunStores, case_files, play_job
    from unveiler.eval.tables import summary_table
    from unveiler.overlay import write_overlay
    from unveiler.sim.env import ClutterEnv
    from unveiler.sim.scenes import SceneSpec

    out = Path(out)
    scene = SceneSpec(object_set=tier_object_set(tier, "unseen"))
    policy = PolicySpec.parse(policy_label, fallback=fallback)
    store = out / "episodes.jsonl.gz"
    jobs = []
    for k in range(episodes):
        condition = GRID[k % len(GRID)]
        jobs.append(
            Job(policy, case_files(Path(cases) / condition.name)[k // len(GRID)], store, max_steps, {"condition": condition.name}, gripper=tier_gripper(tier))
        )
    rows, start = [], time.perf_counter()
    env: ClutterEnv | None = None  # built at the first episode the store does not hold
    try:
        with RunStores(jobs, progress=False) as stores:
            for k, job in enumerate(jobs):
                condition_name = job.info["condition"]
                record = stores.finished.get(job.key)
                resumed = record is not None
                if record is None:
                    frames = out / f"episode-{k}"
                    for stale in frames.glob("step-*.png"):  # a rerun's images replace an earlier episode's
                        stale.unlink()

                    def draw(obs: Observation, decision: Decision, step: Any, frames: Path = frames) -> None:
                        write_overlay(frames / f"step-{step.step:02d}.png", obs, decision)

                    env = env or ClutterEnv(scene=scene, gripper=gripper_for(tier_gripper(tier)))
                    record = play_job(job, env, on_step=draw)
                    stores.add(job, record)  # on disk now; the store is compacted once every episode is in
                outcomes = " ".join(s.outcome.value for s in record.steps)
                result = "retrieved" if record.success else "not retrieved"
                note = f" (already in {store})" if resumed else ""
                report(f"episode {k} [{condition_name}, {job.case.name}]: {result} in {record.n_steps} steps: {outcomes}{note}")
                rows.append((policy.label, condition_name, summarise([record])))
    finally:
        if env is not None:
            env.close()
    return f"{summary_table(rows)}\n{episodes} episodes in {time.perf_counter() - start:.0f} s; records and step images in {out}/"
