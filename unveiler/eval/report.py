"""The evaluation report: ``report.md``, ``results.json`` (versioned), figures and overlays.

Sections of ``report.md``: the command and step cap; the main table laid out like the paper's
Table II (conditions as rows, % and steps per method); every metric per policy and condition;
the ablation layout of Table III (methods x density, partial and full); the error
decomposition and the bound check; the Delta estimates; the efficiency table of Table I
(parameters, median decision time); the scenes; the figures.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from unveiler.core.records import to_jsonable, write_bytes_atomic, write_text_atomic
from unveiler.eval.conditions import DENSITIES, OCCLUSIONS, Condition
from unveiler.eval.protocol import EvalResult
from unveiler.eval.rollouts import PolicySpec
from unveiler.eval.tables import OUTCOME_SHORT

SCHEMA = "unveiler.eval/1"
"""results.json schema: bump when a field changes meaning or goes away (adding fields is fine)."""


def _fmt(value: float | None, digits: int = 1, scale: float = 1.0) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    rounded = round(scale * value, digits)
    return f"{rounded if rounded != 0 else 0.0:.{digits}f}"  # no "-0.0"


def _pct_ci(ci: tuple[float, float]) -> str:
    return f"{_fmt(ci[0], 1, 100)}-{_fmt(ci[1], 1, 100)}"


def _density(d: tuple[int, int]) -> str:
    return f"{d[0]}-{d[1]}"


def main_table(result: EvalResult) -> str:
    """Table II layout: one row per condition, completion % and steps per evaluated method."""
    policies = result.plan.policies
    header = "| objects | occlusion | " + " | ".join(f"{p.label} % | {p.label} steps" for p in policies) + " |"
    lines = [header, "|---|---|" + "---|---|" * len(policies)]
    for condition in result.plan.conditions:
        cells = []
        for p in policies:
            s = result.summaries[(p.label, condition.name)]
            cells += [_fmt(s.completion, 1, 100), _fmt(s.mean_steps, 2)]
        lines.append(f"| {_density(condition.n_objects)} | {condition.occlusion} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def metrics_table(result: EvalResult, policies: Sequence[PolicySpec]) -> str:
    lines = [
        "| policy | condition | episodes | completion % | 95% CI | steps (all, 95% CI) | steps (success) | first attempt % | grasp success % | eps_sel % | selector ms | executor ms | faults | outcomes |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for p in policies:
        for condition in result.plan.conditions:
            s = result.summaries[(p.label, condition.name)]
            outcomes = ", ".join(f"{OUTCOME_SHORT.get(k, k)} {v}" for k, v in s.outcomes.items())
            lines.append(
                f"| {p.label} | {condition.name} | {s.episodes} | {_fmt(s.completion, 1, 100)} | {_pct_ci(s.completion_ci)} | {_fmt(s.mean_steps, 2)} ({_fmt(s.steps_ci[0], 2)}-{_fmt(s.steps_ci[1], 2)}) "
                f"| {_fmt(s.mean_steps_success, 2)} | {_fmt(s.first_attempt.value, 1, 100)} | {_fmt(s.grasp_success.value, 1, 100)} "
                f"| {_fmt(s.selection_error.value, 1, 100)} | {_fmt(s.selector_ms)} | {_fmt(s.executor_ms)} | {s.faults} | {outcomes} |"
            )
    return "\n".join(lines) + "\n"


def ablation_table(result: EvalResult) -> str:
    """Table III layout: one row per (method, density), partial and full side by side."""
    lines = ["| method | objects | partial % | partial steps | full % | full steps |", "|---|---|---|---|---|---|"]
    names = {c.name for c in result.plan.conditions}
    for p in result.plan.policies:
        for density in DENSITIES:
            cells = []
            for occlusion in OCCLUSIONS:
                name = Condition(density, occlusion).name
                s = result.summaries.get((p.label, name)) if name in names else None
                cells += [_fmt(s.completion, 1, 100), _fmt(s.mean_steps, 2)] if s else ["-", "-"]
            if any(c != "-" for c in cells):
                lines.append(f"| {p.label} | {_density(density)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def bound_table(result: EvalResult) -> str:
    lines = [
        "| policy | condition | eps_sel % (CI) | eps_exec % (CI) | exec attempt failures % | H (observed) | Delta (CI) | J* - J % (CI) | bound % (CI) | bound at H = cap % | verdict | margin % |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for p in result.plan.policies:
        for condition in result.plan.conditions:
            b = result.bounds.get((p.label, condition.name))
            if b is None:
                continue
            lines.append(
                f"| {p.label} | {condition.name} | {_fmt(b.eps_sel.value, 1, 100)} ({_pct_ci(b.eps_sel.ci)}) | {_fmt(b.eps_exec, 1, 100)} ({_pct_ci(b.eps_exec_ci)}) "
                f"| {_fmt(b.eps_exec_attempt.value, 1, 100)} | {_fmt(b.horizon, 2)} | {_fmt(b.delta.value, 3)} ({_fmt(b.delta.ci[0], 3)} to {_fmt(b.delta.ci[1], 3)}) "
                f"| {_fmt(b.gap, 1, 100)} ({_pct_ci(b.gap_ci)}) | {_fmt(b.bound, 1, 100)} ({_fmt(b.bound_ci[0], 1, 100)} to {_fmt(b.bound_ci[1], 1, 100)}) "
                f"| {_fmt(b.bound_at_cap, 1, 100)} | {b.verdict} | {_fmt(b.margin, 1, 100)} |"
            )
    return "\n".join(lines) + "\n"


def delta_table(result: EvalResult) -> str:
    lines = ["| executor | condition | injection rate: episodes, wrong picks / episode, completion % | Delta (95% CI) |", "|---|---|---|---|"]
    for (executor, condition), d in result.deltas.items():
        points = "; ".join(f"p={rate:g}: {n}, {picks:.2f}, {100 * j:.1f}" for rate, n, picks, j in d.points)
        lines.append(f"| {executor} | {condition} | {points} | {_fmt(d.value, 3)} ({_fmt(d.ci[0], 3)} to {_fmt(d.ci[1], 3)}) |")
    return "\n".join(lines) + "\n"


def parameter_count(component: Any) -> int:
    """Learned parameters of a component (its ``network``), 0 for rule-based ones."""
    network = getattr(component, "network", None)
    return int(sum(p.numel() for p in network.parameters())) if network is not None else 0


def efficiency_rows(result: EvalResult) -> list[dict[str, Any]]:
    """Table I: parameters and median decision time per evaluated method. Parameters come from
    building each non-privileged component here; times are the medians over every recorded
    step (selector + executor, in the evaluation's worker processes, one torch thread each)."""
    from unveiler.core.registry import make_executor, make_selector
    from unveiler.eval.rollouts import PRIVILEGED_SELECTORS

    rows = []
    for p in result.plan.policies:
        selector_params = 0 if p.selector in PRIVILEGED_SELECTORS else parameter_count(make_selector(p.selector, **p.selector_config))
        executor_params = parameter_count(make_executor(p.executor, **p.executor_config))
        totals = [s.timings.total_s for c in result.plan.conditions for r in result.records.get((p.label, c.name), []) for s in r.steps]
        rows.append({
            "policy": p.label, "selector_parameters": selector_params, "executor_parameters": executor_params,
            "median_decision_ms": 1000 * float(np.median(totals)) if totals else float("nan"), "steps_timed": len(totals),
            "privileged": p.selector in PRIVILEGED_SELECTORS,
        })
    return rows


def efficiency_table(rows: Sequence[dict[str, Any]]) -> str:
    lines = ["| method | params (M) | selector params | executor params | median ms / decision | steps timed |", "|---|---|---|---|---|---|"]
    for r in rows:
        total = (r["selector_parameters"] + r["executor_parameters"]) / 1e6
        note = " (privileged)" if r["privileged"] else ""
        lines.append(f"| {r['policy']}{note} | {total:.2f} | {r['selector_parameters']:,} | {r['executor_parameters']:,} | {_fmt(r['median_decision_ms'])} | {r['steps_timed']} |")
    return "\n".join(lines) + "\n"


# -- figures -----------------------------------------------------------------------------------


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_completion(result: EvalResult, path: Path) -> Path:
    """Completion against density, one line per method, a panel per occlusion level."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(OCCLUSIONS), figsize=(10, 3.8), sharey=True)
    names = {c.name for c in result.plan.conditions}
    for ax, occlusion in zip(axes, OCCLUSIONS):
        for p in result.plan.policies:
            xs, ys, lo, hi = [], [], [], []
            for k, density in enumerate(DENSITIES):
                name = Condition(density, occlusion).name
                if name not in names:
                    continue
                s = result.summaries[(p.label, name)]
                xs.append(k)
                ys.append(100 * s.completion)
                lo.append(100 * (s.completion - s.completion_ci[0]))
                hi.append(100 * (s.completion_ci[1] - s.completion))
            if xs:
                ax.errorbar(xs, ys, yerr=[lo, hi], marker="o", capsize=3, label=p.label)
        ax.set_xticks(range(len(DENSITIES)), [_density(d) for d in DENSITIES])
        ax.set_xlabel("objects")
        ax.set_title(f"{occlusion} occlusion")
        ax.set_ylim(0, 105)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("task completion % (95% CI)")
    handles, labels = next(((h, lab) for h, lab in (ax.get_legend_handles_labels() for ax in axes) if h), ([], []))
    if handles:
        axes[-1].legend(handles, labels, fontsize=7, loc="lower left")
    return _save(fig, path)


def plot_decomposition(result: EvalResult, path: Path) -> Path:
    """eps_sel of each method and eps_exec of its executor, per condition."""
    plt = _pyplot()
    conditions = result.plan.conditions
    policies = [p for p in result.plan.policies if any((p.label, c.name) in result.bounds for c in conditions)]
    fig, ax = plt.subplots(figsize=(11, 4))
    width = 0.8 / max(1, 2 * len(policies))
    for j, p in enumerate(policies):
        for k, (field, hatch) in enumerate((("eps_sel", None), ("eps_exec", "//"))):
            values, errors = [], [[], []]
            for c in conditions:
                b = result.bounds.get((p.label, c.name))
                if b is None:
                    values.append(np.nan)
                    errors[0].append(0)
                    errors[1].append(0)
                    continue
                v, ci = (b.eps_sel.value, b.eps_sel.ci) if field == "eps_sel" else (b.eps_exec, b.eps_exec_ci)
                values.append(100 * v)
                errors[0].append(100 * max(0.0, v - ci[0]))
                errors[1].append(100 * max(0.0, ci[1] - v))
            offset = (2 * j + k) * width - 0.4 + width / 2
            ax.bar(np.arange(len(conditions)) + offset, values, width, yerr=errors, capsize=2, hatch=hatch, color=f"C{j}", alpha=0.9 if k == 0 else 0.5, label=f"{p.label}: {field}")
    ax.set_xticks(range(len(conditions)), [c.name for c in conditions])
    ax.set_ylabel("% (95% CI)")
    ax.set_title("eps_sel (steps picking outside the acceptable set) and eps_exec (1 - completion of oracle + executor)")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3, axis="y")
    return _save(fig, path)


def plot_bound(result: EvalResult, path: Path) -> Path:
    """Left side J* - J against the right side of the bound, with intervals, per policy."""
    plt = _pyplot()
    policies = [p for p in result.plan.policies if any((p.label, c.name) in result.bounds for c in result.plan.conditions)]
    fig, axes = plt.subplots(1, max(1, len(policies)), figsize=(3.6 * max(1, len(policies)), 3.8), squeeze=False)
    for ax, p in zip(axes[0], policies):
        names = [c.name for c in result.plan.conditions if (p.label, c.name) in result.bounds]
        for k, name in enumerate(names):
            b = result.bounds[(p.label, name)]
            ax.errorbar(k - 0.1, 100 * b.gap, yerr=[[100 * (b.gap - b.gap_ci[0])], [100 * (b.gap_ci[1] - b.gap)]], fmt="o", color="C3", capsize=3, label="J* - J" if k == 0 else None)
            ax.errorbar(k + 0.1, 100 * b.bound, yerr=[[100 * max(0.0, b.bound - b.bound_ci[0])], [100 * max(0.0, b.bound_ci[1] - b.bound)]], fmt="s", color="C0", capsize=3, label="H Delta eps_sel + eps_exec" if k == 0 else None)
            ax.annotate(b.verdict[0].upper(), (k, 2), ha="center", fontsize=8)
        ax.set_xticks(range(len(names)), names, rotation=45, ha="right", fontsize=7)
        ax.set_title(p.label, fontsize=8)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("% of episodes")
    axes[0][0].legend(fontsize=7)
    fig.suptitle("bound check (H = holds, V = violated, I = inconclusive)", fontsize=9)
    return _save(fig, path)


def _save(fig, path: Path) -> Path:
    import io

    import matplotlib.pyplot as plt

    fig.tight_layout()
    buffer = io.BytesIO()
    try:
        fig.savefig(buffer, format="png", dpi=110)
    finally:
        plt.close(fig)
    return write_bytes_atomic(path, buffer.getvalue())


def selection_overlays(result: EvalResult, folder: Path, conditions: Sequence[str] = ("6-9-partial", "9-12-full")) -> list[Path]:
    """The paper's Fig. 6 for sample steps: the first step of the first case of each listed
    condition, for every evaluated method (target outlined in red, chosen object in green,
    each object's selection probability printed on it)."""
    import cv2

    from unveiler.eval.rollouts import case_files
    from unveiler.overlay import decision_overlay
    from unveiler.sim.env import process_env

    env = process_env()
    written = []
    evaluated = [c.name for c in result.plan.conditions]
    for name in [c for c in conditions if c in evaluated] or evaluated[:1]:
        case = case_files(result.plan.cases / name)[0]
        for p in result.plan.policies:
            policy = p.build(env)
            policy.reset()
            _, info = env.reset(options={"case": case})
            obs = info["observation"]
            decision = policy.act(obs)
            path = folder / f"{p.label.replace('/', '_')}--{name}--{case.stem}.png"
            ok, encoded = cv2.imencode(".png", decision_overlay(obs, decision))
            if not ok:
                raise RuntimeError(f"could not encode the overlay {path}")
            write_bytes_atomic(path, encoded.tobytes())
            written.append(path)
    return written


# -- the report --------------------------------------------------------------------------------


def results_json(result: EvalResult, command: str, efficiency: Sequence[dict[str, Any]], scenes: dict[str, Any]) -> dict[str, Any]:
    plan = result.plan
    return to_jsonable({
        "schema": SCHEMA,
        "command": command,
        "max_steps": plan.max_steps,
        "episodes_per_condition": plan.episodes,
        "fallback": plan.fallback,
        "cases": str(plan.cases),
        "conditions": [c.name for c in plan.conditions],
        "policies": [p.label for p in plan.policies],
        "support_policies": [p.label for p in plan.support_policies()],
        "delta_rates": list(plan.delta_rates) if plan.decomposition else [],
        "wall_s_this_run": round(result.wall_s, 1),
        "rows": [{"policy": label, "condition": condition, **asdict(s)} for (label, condition), s in result.summaries.items()],
        "deltas": [{"executor": e, "condition": c, **asdict(d)} for (e, c), d in result.deltas.items()],
        "bounds": [{"policy": p, "condition": c, **asdict(b)} for (p, c), b in result.bounds.items()],
        "efficiency": list(efficiency),
        "scenes": scenes,
    })


def write_report(result: EvalResult, out: str | Path, command: str, cases_note: str, overlays: bool = True) -> Path:
    """Write report.md, results.json, figures/ and overlays/ under ``out``."""
    from unveiler.eval.cases import case_statistics

    out = Path(out)
    plan = result.plan
    scenes = {c.name: case_statistics(plan.cases / c.name, plan.episodes) for c in plan.conditions}
    efficiency = efficiency_rows(result)
    figures = [plot_completion(result, out / "figures" / "completion_vs_density.png")]
    if result.bounds:
        figures += [plot_decomposition(result, out / "figures" / "error_decomposition.png"), plot_bound(result, out / "figures" / "bound_check.png")]
    overlay_paths = selection_overlays(result, out / "overlays") if overlays else []
    write_text_atomic(out / "results.json", json.dumps(results_json(result, command, efficiency, scenes), indent=1))

    support = plan.support_policies()
    parts = [
        "# Evaluation\n",
        f"Produced by `{command}` on {cases_note}: {plan.episodes} episodes per condition, step cap (max steps) "
        f"{plan.max_steps}, executor fallback {'on' if plan.fallback else 'off'}. Completion intervals are 95% Wilson "
        "intervals; steps count every attempt including the final grasp. `results.json` holds every figure "
        f"(schema `{SCHEMA}`); the episode records are under `episodes/`.\n",
        "## Task completion and steps (layout of the paper's Table II)\n",
        main_table(result),
        "## Every metric\n",
        "First attempt: episodes whose first executed push-grasp lifted the object it was planned for, alone. "
        "Grasp success: the same over all executed push-grasps. eps_sel: steps whose selector pick (before the "
        "executor fallback) is outside the oracle's acceptable set. Times are medians per step, measured in the "
        "evaluation's worker processes (one torch thread each, all workers busy). Steps carry the 95% Student-t interval of their mean.\n",
        metrics_table(result, plan.policies),
        "## Methods by density (layout of the paper's Table III)\n",
        ablation_table(result),
    ]
    if plan.decomposition:
        parts += [
            "## Error decomposition and the bound check\n",
            "J(pi*) - J(pi) <= H * Delta * eps_sel + eps_exec, with J(pi*) = 1 (an ideal policy retrieves every "
            "target), H = the policy's observed mean steps, eps_exec = 1 - completion of the oracle selector with "
            "the same executor, Delta = completion lost per injected wrong pick (below). Verdict: holds when the "
            "left side's upper 95% bound is below the right side's lower bound, violated when its lower bound is "
            "above the right side's upper bound, else inconclusive; margin = right - left.\n",
            bound_table(result),
            "### Delta: the cost of one wrong pick\n",
            f"The `noisy` selector replaces the oracle's pick by a uniformly drawn object outside the acceptable set "
            f"at rate p (p = 0 is the oracle pair); Delta = minus the least-squares slope of completion against wrong "
            f"picks per episode, 95% percentile bootstrap over episodes. Runs: {', '.join(p.label for p in support)}.\n",
            delta_table(result),
            "### Support runs (oracle and noisy oracle)\n",
            metrics_table(result, support),
        ]
    parts += [
        "## Efficiency (layout of the paper's Table I)\n",
        efficiency_table(efficiency),
        "## Scenes\n",
        "Acceptance rate = scenes accepted / attempts, from the case files.\n",
        "| condition | cases | acceptance rate | mean objects | mean visible fraction |\n|---|---|---|---|---|\n"
        + "\n".join(f"| {n} | {st['cases']} | {st['acceptance_rate']:.2f} | {st['mean_objects']:.1f} | {st['mean_visible_fraction']:.2f} |" for n, st in scenes.items())
        + "\n",
        "## Figures\n",
        "\n".join(f"![{p.stem}](figures/{p.name})" for p in figures) + "\n",
    ]
    if overlay_paths:
        parts += [
            "Selection probabilities on sample steps (target outlined in red, chosen object in green, each object's "
            "probability printed on it; a red cross marks the prior of a hidden target):\n",
            "\n".join(f"![{p.stem}](overlays/{p.name})" for p in overlay_paths) + "\n",
        ]
    legend = ", ".join(f"{v} = {k}" for k, v in OUTCOME_SHORT.items())
    parts.append(f"Outcome counts are over steps: {legend}.\n")
    return write_text_atomic(out / "report.md", "\n".join(parts))

