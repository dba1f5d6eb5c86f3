"""How often can the named object be lifted at all? (``unveiler grasp-ceiling``; issue 19)

The default planner lifts the object it names on about 45 % of its attempts at 9-12 objects,
and with the oracle choosing the object, as often (``reports/execution-aware``). Whether a
better ranking of the push-grasps the decoder proposes could raise that, or whether few of the
push-grasps it and the analytic planner propose lift the object from these states at all, is a
question of the ceiling: from one state, how many of many proposed push-grasps lift the object.

For each case's first state, rebuilt from its case file before every attempt (the simulator is
deterministic: every attempt starts from the same state, checked on the heightmap):

- ``top``: the planner (a policy label, default the gripper's default planner) names an object
  and plans its push-grasp, the attempt an evaluation would execute;
- ``sampled``: ``samples`` push-grasps for the same object drawn from the decoder's checked
  ranking map at ``temperature`` (:meth:`~unveiler.executors.fcn.FCNExecutor.sample`: every
  draw passes the decoder's checks);
- ``analytic``: ``analytic`` push-grasps from the analytic planner's sampling variant (the
  paper's Algorithm 2, a random aperture);
- ``object`` (with ``every_object``): the decoder's own push-grasp for every visible object,
  each attempted for that object: whether a planner that named another object could lift it.
  An object is useful when it is the target or one of the oracle's acceptable removals.

An attempt lifts the named object when the object the gripper lifted alone is that object's
mask (several lifted at once is not a lift). Reported per condition folder: the planner's own
lift rate, each source's mean lift rate over its draws, and the share of states in which some
attempt lifted the named object ("best of N": what a perfect ranking among those N could
reach), with 95 % Wilson intervals; an attempt the simulator faulted on is counted apart, not
as a miss. Each case's result is appended to ``cases.jsonl`` (one line
per case, flushed to disk) when it is back, so a stopped run resumes where it was (a line cut
short by the stop is run again); a case that faults is recorded with its error and left out of
the rates.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from tqdm import tqdm

from unveiler.core.geometry import GRIPPERS, bin_angle
from unveiler.core.protocols import reset_component
from unveiler.core.records import portable_path, write_text_atomic
from unveiler.core.registry import make_executor
from unveiler.core.types import Outcome
from unveiler.eval.metrics import wilson_interval
from unveiler.eval.rollouts import case_files
from unveiler.eval.tables import markdown_table, pct, pct_interval

if TYPE_CHECKING:
    from unveiler.core.types import ExecutionPlan
    from unveiler.sim.env import ClutterEnv

SOURCES = ("top", "sampled", "analytic")
"""The attempts at the named object; ``object`` attempts (``every_object``) are counted apart."""


@dataclass(frozen=True)
class CeilingConfig:
    """What to try from each state (module docstring).

    Attributes:
        policy: the planner's label (:class:`~unveiler.core.policy_spec.PolicySpec`); None is
            :func:`~unveiler.core.policy_spec.default_planner` for ``gripper``. Its executor
            must sample push-grasps (the fcn decoder) when ``samples`` > 0.
        samples: push-grasps drawn from the decoder's map per state (>= 0).
        analytic: push-grasps from the analytic planner's sampling variant per state (>= 0).
        temperature: the decoder's sampling temperature (> 0; 1 is its ranking map's softmax).
        seed: seeds the draws (with each case's own seed).
        gripper: the gripper preset (:data:`~unveiler.core.geometry.GRIPPERS`) of the
            simulator and the planners.
        every_object: also attempt the decoder's own push-grasp for every visible object.
    """

    policy: str | None = None
    samples: int = 16
    analytic: int = 8
    temperature: float = 1.0
    seed: int = 0
    gripper: str = "compact"
    every_object: bool = False

    def __post_init__(self) -> None:
        for name in ("samples", "analytic", "seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"CeilingConfig.{name} must be an integer >= 0, got {value!r}")
        if not (isinstance(self.temperature, (int, float)) and self.temperature > 0):
            raise ValueError(f"CeilingConfig.temperature must be a positive number, got {self.temperature!r}")
        if not isinstance(self.every_object, bool):
            raise ValueError(f"CeilingConfig.every_object must be true or false, got {self.every_object!r}")
        if self.gripper not in GRIPPERS:
            raise ValueError(f"CeilingConfig.gripper must be one of {sorted(GRIPPERS)}, got {self.gripper!r}")

    def policy_label(self) -> str:
        from unveiler.core.policy_spec import default_planner

        return self.policy if self.policy is not None else default_planner(GRIPPERS[self.gripper])


def _attempt(env: ClutterEnv, case: Any, plan: ExecutionPlan, named: int, heights: np.ndarray, source: str) -> dict[str, Any]:
    """Execute ``plan`` (meant for object ``named``) from the case's first state, rebuilt; what it did."""
    env.reset(options={"case": case})
    obs = env.current_observation
    if obs is None or not np.array_equal(obs.heightmap, heights):
        raise RuntimeError("the case's first state was not rebuilt as before (the simulator is expected to be deterministic)")
    assert plan.grasp is not None  # the caller sends valid plans only
    info = env.step(plan.grasp)[4]
    return {
        "source": source,
        "outcome": info["outcome"].value,
        "lifted": info.get("grasped_mask") == named,
        "success_probability": plan.info.get("success_probability"),
        "rotation_bin": plan.grasp.rotation_bin,
        "pixel": list(plan.grasp.pixel) if plan.grasp.pixel is not None else None,
        "aperture": plan.grasp.aperture,
    }


def probe_case(env: ClutterEnv, case_path: str | os.PathLike[str], config: CeilingConfig) -> dict[str, Any]:
    """Every attempt of :data:`SOURCES` from one case's first state (module docstring)."""
    from unveiler.core.policy_spec import PolicySpec
    from unveiler.sim.scenes import SceneCase

    case = SceneCase.load(case_path)
    env.reset(options={"case": case})
    obs = env.current_observation
    if obs is None:
        raise RuntimeError(f"{case_path}: the case has no observation after reset")
    policy = PolicySpec.parse(config.policy_label()).build(env)
    reset_component(policy)
    decision = policy.act(obs)
    named = int(decision.selection.index)
    useful = sorted({*env.acceptable_masks(), *([obs.target_index] if obs.target_index is not None else [])})
    result: dict[str, Any] = {"named": named, "named_is_target": named == obs.target_index, "n_objects": obs.n_objects, "useful": useful, "attempts": []}
    if not decision.plan.is_valid:
        result["no_valid_action"] = str(decision.plan.info.get("reason", ""))
        return result
    plans: list[tuple[str, ExecutionPlan]] = [("top", decision.plan)]
    rng = np.random.default_rng([config.seed, int(case.seed or 0)])
    # The decision noted its start as tried on this scene, which would veto the starts around
    # it; the samples are drawn from the whole checked map, as if it were the first attempt.
    reset_component(policy)
    if config.samples:
        sample = getattr(policy.executor, "sample", None)
        if not callable(sample):
            raise ValueError(f"the planner's executor ({type(policy.executor).__name__}) cannot sample push-grasps; use samples=0 or an fcn decoder")
        plans += [("sampled", sample(obs, named, rng, config.temperature)) for _ in range(config.samples)]
    if config.analytic:
        analytic = make_executor("analytic", variant="sample", seed=int(rng.integers(2**31)), gripper=env.gripper_spec)
        plans += [("analytic", analytic.plan(obs, named)) for _ in range(config.analytic)]
    heights = obs.heightmap.copy()
    for source, plan in plans:
        if plan.is_valid:
            result["attempts"].append(_attempt(env, case, plan, named, heights, source))
        else:
            result["attempts"].append({"source": source, "outcome": "no_valid_action", "lifted": False})
    if config.every_object:
        plan_objects = getattr(policy.executor, "plan_objects", None)
        if not callable(plan_objects):
            raise ValueError(f"the planner's executor ({type(policy.executor).__name__}) cannot plan every object at once; use every_object=False")
        reset_component(policy)
        result["objects"] = [
            {**(_attempt(env, case, plan, index, heights, "object") if plan.is_valid else {"outcome": "no_valid_action", "lifted": False}), "index": index}
            for index, plan in enumerate(plan_objects(obs, list(range(obs.n_objects))))
        ]
    return result


def _probe_in_worker(env: ClutterEnv, task: tuple[CeilingConfig, str]) -> dict[str, Any]:
    config, case_path = task
    return probe_case(env, case_path, config)


def _stored(path: Path, config: CeilingConfig) -> dict[tuple[str, str], dict[str, Any]]:
    """The results ``path`` (``cases.jsonl``) holds for ``config``, by (folder, case name); a
    line that does not parse (cut short by a stop), that another configuration wrote or that
    records an error is skipped, so its case runs again."""
    stored: dict[tuple[str, str], dict[str, Any]] = {}
    if not path.is_file():
        return stored
    for line in path.read_text().splitlines():
        try:
            value = json.loads(line)
        except ValueError:
            continue
        # A setting a stored line lacks was added later, with the behaviour before it as default.
        if not isinstance(value, dict) or not isinstance(value.get("config"), dict):
            continue
        if {**asdict(CeilingConfig()), **value["config"]} == asdict(config) and "attempts" in value and "error" not in value:
            stored[(value["folder"], value["name"])] = value
    return stored


def _append_line(path: Path, value: dict[str, Any]) -> None:
    """One JSON line appended and flushed to disk (what a stop leaves is the lines before it,
    and at worst a last line cut short, which :func:`_stored` skips)."""
    torn = path.is_file() and path.stat().st_size > 0 and path.read_bytes()[-1:] != b"\n"
    with path.open("a") as handle:
        # A line cut short by a stop ends here, so that this one stays whole.
        handle.write(("\n" if torn else "") + json.dumps(value) + "\n")
        handle.flush()
        os.fsync(handle.fileno())


def _proportion(lifted: int, n: int, counted: str) -> dict[str, Any]:
    """``lifted`` of ``n`` (``counted``: "attempts" or "states") with its rate and 95 % Wilson interval."""
    return {counted: n, "lifted": lifted, "rate": lifted / n if n else None, "ci": wilson_interval(lifted, n)}


def _best_rated(candidates: Sequence[list[dict[str, Any]]]) -> dict[str, Any]:
    """Per state, the attempt of its candidates the success head rated highest: how often it lifted."""
    rated = [max(c, key=lambda a: a["success_probability"]) for c in candidates if c]
    return _proportion(sum(a["lifted"] for a in rated), len(rated), "states")


AHEAD_CELLS = 0.5
"""A decoder sample starts "ahead" of the planner's push-grasp when it lies more than this many
heightmap cells further along the push (2.5 mm at 5 mm cells)."""
WIDER_M = 0.001
"""A decoder sample is "wider" than the planner's push-grasp when its aperture exceeds it by
more than this, metres."""


def _along_push_cells(attempt: dict[str, Any], reference: dict[str, Any]) -> float:
    """How far ``attempt``'s start lies ahead of ``reference``'s along ``reference``'s push, in
    heightmap cells (DESIGN: x grows with the column, y falls with the row)."""
    angle = bin_angle(reference["rotation_bin"])
    rows, cols = (a - b for a, b in zip(attempt["pixel"], reference["pixel"]))
    return cols * math.cos(angle) - rows * math.sin(angle)


def sample_offsets(ran: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Where the decoder samples that lift lie, against the planner's own push-grasp of the same
    state: among each state's samples in the planner's rotation bin, the lift rate of those
    ahead along the push (:data:`AHEAD_CELLS`) minus that of the others, and of those wider
    (:data:`WIDER_M`) minus the others; the mean of those differences over the states that have
    samples on both sides, with its standard error. A positive mean says the planner's choices
    stop short of (or narrower than) the ones that lift more often in the same state."""
    effects: dict[str, Any] = {}
    tests = {"ahead": lambda a, top: _along_push_cells(a, top) > AHEAD_CELLS, "wider": lambda a, top: a["aperture"] - top["aperture"] > WIDER_M}
    for name, is_more in tests.items():
        differences = []
        for r in ran:
            top = next((a for a in r["attempts"] if a["source"] == "top"), None)
            if top is None or top.get("pixel") is None:
                continue
            same_bin = [
                a
                for a in r["attempts"]
                if a["source"] == "sampled"
                and a.get("pixel") is not None
                and a["rotation_bin"] == top["rotation_bin"]
                and a["outcome"] != Outcome.SIM_FAULT.value
            ]
            more = [a["lifted"] for a in same_bin if is_more(a, top)]
            rest = [a["lifted"] for a in same_bin if not is_more(a, top)]
            if more and rest:
                differences.append(float(np.mean(more)) - float(np.mean(rest)))
        n = len(differences)
        effects[name] = {
            "states": n,
            "mean_difference": float(np.mean(differences)) if n else None,
            "standard_error": float(np.std(differences, ddof=1) / math.sqrt(n)) if n > 1 else None,
        }
    return effects


def summarise(results: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Rates over the cases of ``results`` that ran (no error, a valid first plan): per source
    the attempts and lifts, and "best of" (some attempt of the sources so far lifted the object)."""
    fault = Outcome.SIM_FAULT.value
    ran = [r for r in results if "error" not in r and r.get("attempts")]
    summary: dict[str, Any] = {"cases": len(results), "probed": len(ran), "errors": sum("error" in r for r in results)}
    summary["named_is_target"] = sum(bool(r["named_is_target"]) for r in ran)
    # An attempt the simulator faulted on says nothing about the push-grasp: counted apart.
    summary["attempt_faults"] = sum(a["outcome"] == fault for r in ran for a in r["attempts"])
    for source in SOURCES:
        tried = [a for r in ran for a in r["attempts"] if a["source"] == source and a["outcome"] != fault]
        summary[source] = _proportion(sum(a["lifted"] for a in tried), len(tried), "attempts")
    # Of each state's decoder samples, the one the success head rates highest: what a planner
    # that draws candidates and executes the best-rated would lift.
    summary["sampled_best_rated"] = _best_rated(
        [[a for a in r["attempts"] if a["source"] == "sampled" and a.get("success_probability") is not None] for r in ran]
    )
    with_objects = [r for r in ran if "objects" in r]
    if with_objects:
        tried = [a for r in with_objects for a in r["objects"] if a["outcome"] not in ("no_valid_action", fault)]
        summary["object"] = _proportion(sum(a["lifted"] for a in tried), len(tried), "attempts")
        for label, only_useful in (("some_object_lifts", False), ("some_useful_object_lifts", True)):
            hits = sum(any(a["lifted"] and (not only_useful or a["index"] in r["useful"]) for a in r["objects"]) for r in with_objects)
            summary[label] = _proportion(hits, len(with_objects), "states")
        # The useful object whose push-grasp the success head rates highest: what a decision
        # among the useful objects by predicted success alone would lift.
        summary["useful_best_rated"] = _best_rated(
            [[a for a in r["objects"] if a["index"] in r["useful"] and a.get("success_probability") is not None] for r in with_objects]
        )
    for label, sources in (("best_of_top_sampled", ("top", "sampled")), ("best_of_all", SOURCES)):
        hits = sum(any(a["lifted"] for a in r["attempts"] if a["source"] in sources) for r in ran)
        summary[label] = _proportion(hits, len(ran), "states")
    summary["sample_offsets"] = sample_offsets(ran)
    return summary


def _rate(entry: dict[str, Any], count: str) -> str:
    if entry["rate"] is None:
        return "-"
    return f"{pct(entry['rate'])} ({pct_interval(entry['ci'])}), {entry[count]}"


def grasp_ceiling(
    case_dirs: Sequence[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    config: CeilingConfig,
    workers: int = 1,
    command: str = "",
    progress: bool = True,
) -> dict[str, dict[str, Any]]:
    """Probe the first state of every case in ``case_dirs`` (folders of case files, e.g. one per
    condition); writes ``cases.jsonl``, ``ceiling.json`` and ``README.md`` into ``out`` and
    returns the summary per folder (its name) and ``all``. ``progress``: a bar of the states
    probed (those stored by an earlier run count as done)."""
    from unveiler.sim.pool import simulator_pool

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = {Path(d).name: case_files(d) for d in case_dirs}
    if len(files) != len(case_dirs):
        raise ValueError(f"two case folders share a name (each names a row): {[str(d) for d in case_dirs]}")
    stored = _stored(out / "cases.jsonl", config)
    results: dict[str, dict[str, dict[str, Any]]] = {name: {} for name in files}
    tasks: list[tuple[str, Path]] = []
    for name, paths in files.items():
        for path in paths:
            kept = stored.get((name, path.stem))
            if kept is not None and kept.get("case") == portable_path(path):
                results[name][path.stem] = kept
            else:
                tasks.append((name, path))
    total = sum(len(paths) for paths in files.values())
    bar = tqdm(total=total, initial=total - len(tasks), desc="states", unit="state", disable=not progress)
    with bar, simulator_pool(workers, GRIPPERS[config.gripper]) as pool:
        for done in pool.results(_probe_in_worker, [(config, str(path)) for _, path in tasks]):
            bar.update()
            name, path = tasks[done.index]
            value = done.value if done.error is None else {"error": done.error, "attempts": []}
            value = {**(value or {}), "folder": name, "name": path.stem, "case": portable_path(path), "config": asdict(config)}
            _append_line(out / "cases.jsonl", value)
            results[name][path.stem] = value
    summaries = {name: summarise(list(per_case.values())) for name, per_case in results.items()}
    summaries["all"] = summarise([r for per_case in results.values() for r in per_case.values()])
    payload = {"command": command, "config": {**asdict(config), "policy": config.policy_label()}, "summaries": summaries}
    write_text_atomic(out / "ceiling.json", json.dumps(payload, indent=1))
    write_text_atomic(out / "README.md", markdown(payload))
    return summaries


def markdown(payload: dict[str, Any]) -> str:
    """The report of :func:`grasp_ceiling`'s payload."""
    c = payload["config"]
    rows = []
    for name, s in payload["summaries"].items():
        rows.append(
            [
                name,
                f"{s['probed']} ({s['named_is_target']} target)",
                _rate(s["top"], "attempts"),
                _rate(s["sampled"], "attempts"),
                _rate(s["sampled_best_rated"], "states"),
                _rate(s["analytic"], "attempts"),
                _rate(s["best_of_top_sampled"], "states"),
                _rate(s["best_of_all"], "states"),
                f"{s['errors']} / {s['attempt_faults']}",
            ]
        )
    object_rows = [
        [
            name,
            _rate(s["object"], "attempts"),
            _rate(s["some_object_lifts"], "states"),
            _rate(s["some_useful_object_lifts"], "states"),
            _rate(s["useful_best_rated"], "states"),
        ]
        for name, s in payload["summaries"].items()
        if "object" in s
    ]
    objects = (
        "\n\nEvery visible object, each attempted with the decoder's own push-grasp for it (useful: the target or an acceptable "
        "removal of the oracle's):\n\n"
        + markdown_table(
            [
                "cases",
                "an object's own push-grasp lifts it: % (95% CI), attempts",
                "some object is lifted: % of states",
                "some useful object is lifted: % of states",
                "the useful object the success head rates highest is lifted: % of states",
            ],
            object_rows,
        )
        if object_rows
        else ""
    )
    table = markdown_table(
        [
            "cases",
            "states probed (named the target)",
            "planner's push-grasp lifts: % (95% CI), attempts",
            f"decoder samples at T={c['temperature']}",
            "the sample the success head rates highest: % of states",
            "analytic samples",
            "some of planner + decoder samples lifts: % of states",
            "some attempt lifts: % of states",
            "errors: cases / attempts",
        ],
        rows,
    )
    offset_rows = [
        [name, *(_difference(s["sample_offsets"][test]) for test in ("ahead", "wider"))]
        for name, s in payload["summaries"].items()
        # A run without decoder samples (--samples 0) has nothing to compare.
        if any(effect["states"] for effect in s.get("sample_offsets", {}).values())
    ]
    offsets = (
        "\n\nWhere the decoder samples that lift lie, against the planner's own push-grasp of the same state (its rotation bin's "
        f"samples; ahead: more than {AHEAD_CELLS:g} cell further along the push; wider: an aperture more than {WIDER_M * 1000:g} mm "
        "larger): the lift rate of those samples minus that of the others, averaged over the states that have both, with its "
        "standard error (`sample_offsets`).\n\n"
        + markdown_table(["cases", "ahead minus the rest: points (se), states", "wider minus the rest: points (se), states"], offset_rows)
        if offset_rows
        else ""
    )
    return (
        "# How often can the named object be lifted? (grasp ceiling)\n\n"
        f"Produced by `{payload['command']}`. Planner `{c['policy']}`, gripper {c['gripper']}; from each case's first state "
        f"(rebuilt from its case file before every attempt) the planner's own push-grasp for the object it names, {c['samples']} "
        f"push-grasps for that object drawn from the decoder's checked ranking map and {c['analytic']} from the analytic planner's "
        "sampling variant, each executed in the simulator. An attempt lifts when the gripper lifts the named object alone "
        "(`unveiler.eval.grasp_ceiling`). States where the planner had no valid push-grasp are left out.\n\n"
        f"{table}{objects}{offsets}\n"
    )


def _difference(effect: dict[str, Any]) -> str:
    if effect["mean_difference"] is None:
        return "-"
    se = "-" if effect["standard_error"] is None else f"{100 * effect['standard_error']:.1f}"
    return f"{100 * effect['mean_difference']:+.1f} ({se}), {effect['states']}"
