"""The evaluation report: ``report.md``, ``results.json`` (versioned), figures and overlays.

Sections of ``report.md``: the command and step cap; the main table laid out like the paper's
Table II (conditions as rows, % and steps per method, completion at each extra step cap, and a
mark on the cells that differ significantly from the condition's best method); the paired
comparisons (:mod:`unveiler.eval.paired`) per step cap and condition; every metric per policy and condition;
the ablation layout of Table III (methods x density, partial and full); the error
decomposition and the bound check; the Delta estimates; the efficiency table of Table I
(parameters, median decision time); the scenes; the figures.

This module only formats and writes what it is handed: the parameter counts come from
:func:`unveiler.eval.efficiency.count_parameters` and the overlays' decisions from
:func:`unveiler.eval.replay.first_decisions`, both called by the command; the figures are drawn
by :mod:`unveiler.eval.figures`. Nothing here builds a model or runs an episode.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from unveiler.core.options import mask_secrets
from unveiler.core.policy_spec import PolicySpec
from unveiler.core.records import portable_path, to_jsonable, write_text_atomic
from unveiler.eval.conditions import DENSITIES, OCCLUSIONS, Condition
from unveiler.eval.efficiency import ParameterCount, efficiency_rows
from unveiler.eval.figures import DecisionSample, plot_bound, plot_completion, plot_decomposition, write_overlays
from unveiler.eval.paired import ConditionComparisons, Significance, comparisons_in_condition, marked, paired_section, significance_legend
from unveiler.eval.protocol import EvalResult
from unveiler.eval.tables import count, density_label, fmt, interval, markdown_table, outcome_counts, outcome_legend, pct, pct_interval

SCHEMA = "unveiler.eval/1"
"""results.json schema: bump when a field changes meaning or goes away (adding fields is fine)."""


def comparisons(result: EvalResult, cap: int | None = None, reference: str | None = None) -> dict[str, ConditionComparisons]:
    """Condition name -> the paired comparisons of the evaluated policies there at step cap
    ``cap`` (default the plan's ``max_steps``), each against the condition's best policy and
    against ``reference`` (a policy label) when given (:func:`~unveiler.eval.paired.comparisons_in_condition`);
    empty with fewer than two policies."""
    plan = result.plan
    if len(plan.policies) < 2:
        return {}
    records = result.records_at(plan.max_steps if cap is None else cap)
    return {
        condition.name: comparisons_in_condition({p.label: records.get((p.label, condition.name), []) for p in plan.policies}, reference)
        for condition in plan.conditions
    }


def significance_marks(result: EvalResult) -> dict[int, dict[tuple[str, str], Significance]]:
    """Step cap -> (policy label, condition name) -> whether that cell differs significantly
    from its condition's best policy at that cap (:data:`~unveiler.eval.paired.ALPHA`); empty
    with fewer than two policies."""
    marks: dict[int, dict[tuple[str, str], Significance]] = {}
    for cap in result.plan.caps:
        for condition, compared in comparisons(result, cap).items():
            for label, significance in compared.marks().items():
                marks.setdefault(cap, {})[(label, condition)] = significance
    return marks


def main_table(result: EvalResult) -> str:
    """Table II layout: one row per condition, completion % and steps per evaluated method at
    the plan's step cap, then its completion at each extra cap (``% @15``); with several
    methods a cell that differs significantly from its condition's best method carries
    :data:`~unveiler.eval.paired.MARK`, explained under the table."""
    plan = result.plan
    policies = plan.policies
    header = ["objects", "occlusion"]
    for p in policies:
        header += [f"{p.label} %", f"{p.label} steps", *(f"{p.label} % @{cap}" for cap in plan.extra_caps)]
    marks = significance_marks(result)
    none = Significance(False, False)
    rows = []
    for condition in plan.conditions:
        cells = [density_label(condition.n_objects), condition.occlusion]
        for p in policies:
            key = (p.label, condition.name)
            s, mark = result.summaries[key], marks.get(plan.max_steps, {}).get(key, none)
            cells += [marked(pct(s.completion), mark.completion), marked(fmt(s.mean_steps, 2), mark.steps)]
            cells += [marked(pct(result.summaries_at(cap)[key].completion), marks.get(cap, {}).get(key, none).completion) for cap in plan.extra_caps]
        rows.append(cells)
    table = markdown_table(header, rows)
    return table + f"\n{significance_legend()}\n" if marks else table


def paired_sections(result: EvalResult, reference: str | None = None) -> list[str]:
    """The report's paired-comparison sections, one per step cap (the plan's first): empty
    with fewer than two policies."""
    parts = []
    for cap in result.plan.caps:
        by_condition = comparisons(result, cap, reference)
        if by_condition:
            parts += [f"## Paired comparisons at step cap {cap}\n", paired_section(by_condition, cap)]
    return parts


def metrics_table(result: EvalResult, policies: Sequence[PolicySpec]) -> str:
    """Every metric of :class:`~unveiler.eval.metrics.Summary`, one row per (policy, condition)."""
    header = [
        "policy",
        "condition",
        "episodes",
        "completion %",
        "95% CI",
        "steps (all, 95% CI)",
        "steps (success)",
        "first attempt %",
        "grasp success %",
        "eps_sel %",
        "selector ms",
        "executor ms",
        "selector fallback %",
        "faults",
        "outcomes",
    ]
    rows = []
    for p in policies:
        for condition in result.plan.conditions:
            s = result.summaries[(p.label, condition.name)]
            rows.append(
                [
                    p.label,
                    condition.name,
                    s.episodes,
                    pct(s.completion),
                    pct_interval(s.completion_ci),
                    f"{fmt(s.mean_steps, 2)} ({interval(s.steps_ci, 2)})",
                    fmt(s.mean_steps_success, 2),
                    pct(s.first_attempt.value),
                    pct(s.grasp_success.value),
                    pct(s.selection_error.value),
                    fmt(s.selector_ms),
                    fmt(s.executor_ms),
                    pct(s.selector_fallback.value),
                    s.faults,
                    outcome_counts(s.outcomes),
                ]
            )
    return markdown_table(header, rows)


def ablation_table(result: EvalResult) -> str:
    """Table III layout: one row per (method, density), partial and full side by side."""
    names = {c.name for c in result.plan.conditions}
    rows = []
    for p in result.plan.policies:
        for density in DENSITIES:
            cells = []
            for occlusion in OCCLUSIONS:
                name = Condition(density, occlusion).name
                s = result.summaries.get((p.label, name)) if name in names else None
                cells += [pct(s.completion), fmt(s.mean_steps, 2)] if s else ["-", "-"]
            if any(c != "-" for c in cells):
                rows.append([p.label, density_label(density), *cells])
    return markdown_table(["method", "objects", "partial %", "partial steps", "full %", "full steps"], rows)


def bound_table(result: EvalResult) -> str:
    """The bound check of every evaluated policy and condition that has one (module
    :mod:`unveiler.eval.decomposition`); signed intervals are written ``low to high``."""
    header = [
        "policy",
        "condition",
        "eps_sel % (CI)",
        "eps_exec % (CI)",
        "exec attempt failures %",
        "H (observed)",
        "Delta (CI)",
        "J* - J % (CI)",
        "bound % (CI)",
        "bound at H = cap %",
        "verdict",
        "margin %",
    ]
    rows = []
    for p in result.plan.policies:
        for condition in result.plan.conditions:
            b = result.bounds.get((p.label, condition.name))
            if b is None:
                continue
            rows.append(
                [
                    p.label,
                    condition.name,
                    f"{pct(b.eps_sel.value)} ({pct_interval(b.eps_sel.ci)})",
                    f"{pct(b.eps_exec)} ({pct_interval(b.eps_exec_ci)})",
                    pct(b.eps_exec_attempt.value),
                    fmt(b.horizon, 2),
                    f"{fmt(b.delta.value, 3)} ({interval(b.delta.ci, 3, sep=' to ')})",
                    f"{pct(b.gap)} ({pct_interval(b.gap_ci)})",
                    f"{pct(b.bound)} ({pct_interval(b.bound_ci, sep=' to ')})",
                    pct(b.bound_at_cap),
                    b.verdict,
                    pct(b.margin),
                ]
            )
    return markdown_table(header, rows)


def delta_table(result: EvalResult) -> str:
    """Delta per (executor, condition) with the points it was fitted on."""
    rows = []
    for (executor, condition), d in result.deltas.items():
        points = "; ".join(f"p={rate:g}: {n}, {fmt(picks, 2)}, {pct(j)}" for rate, n, picks, j in d.points)
        rows.append([executor, condition, points, f"{fmt(d.value, 3)} ({interval(d.ci, 3, sep=' to ')})"])
    return markdown_table(["executor", "condition", "injection rate: episodes, wrong picks / episode, completion %", "Delta (95% CI)"], rows)


def efficiency_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """Table I layout from :func:`unveiler.eval.efficiency.efficiency_rows` (``-`` where a method's parameters were not counted)."""
    body = []
    for r in rows:
        selector, executor = r["selector_parameters"], r["executor_parameters"]
        total = (selector + executor) / 1e6 if selector is not None and executor is not None else None
        note = " (privileged)" if r["privileged"] else ""
        body.append([f"{r['policy']}{note}", fmt(total, 2), count(selector), count(executor), fmt(r["median_decision_ms"]), r["steps_timed"]])
    return markdown_table(["method", "params (M)", "selector params", "executor params", "median ms / decision", "steps timed"], body)


def scenes_table(scenes: Mapping[str, Mapping[str, Any]]) -> str:
    """The case files' figures per condition (:func:`unveiler.eval.cases.case_statistics`),
    then a list of the case files that could not be read (``unreadable``), if any."""
    rows = [
        [name, st["cases"], fmt(st["acceptance_rate"], 2), fmt(st["mean_objects"], 1), fmt(st["mean_visible_fraction"], 2), len(st.get("unreadable", ()))]
        for name, st in scenes.items()
    ]
    table = markdown_table(["condition", "cases", "acceptance rate", "mean objects", "mean visible fraction", "unreadable"], rows)
    unreadable = [f"- {name}: {problem}" for name, st in scenes.items() for problem in st.get("unreadable", ())]
    if unreadable:
        table += "\nCase files that could not be read (left out of the figures above):\n\n" + "\n".join(unreadable) + "\n"
    return table


# -- the report --------------------------------------------------------------------------------


def paired_json(result: EvalResult, reference: str | None = None) -> list[dict[str, Any]]:
    """Every paired comparison of the report, at every step cap: cap, condition, the
    condition's best policy, what the comparison is against (``"best"`` or ``"reference"``)
    and the :class:`~unveiler.eval.paired.PairedComparison` fields."""
    rows = []
    for cap in result.plan.caps:
        for condition, compared in comparisons(result, cap, reference).items():
            groups = [("best", compared.against_best), ("reference", compared.against_reference or {})]
            for against, group in groups:
                for c in group.values():
                    rows.append({"max_steps": cap, "condition": condition, "best": compared.best, "against": against, **asdict(c)})
    return rows


def results_json(
    result: EvalResult, command: str, efficiency: Sequence[dict[str, Any]], scenes: dict[str, Any], reference: str | None = None
) -> dict[str, Any]:
    plan = result.plan
    return to_jsonable(
        {
            "schema": SCHEMA,
            "command": command,
            "max_steps": plan.max_steps,
            "episodes_per_condition": plan.episodes,
            "fallback": plan.fallback,
            "cases": portable_path(plan.cases),
            "conditions": [c.name for c in plan.conditions],
            "policies": [p.label for p in plan.policies],
            "support_policies": [p.label for p in plan.support_policies()],
            "delta_rates": list(plan.delta_rates) if plan.decomposition else [],
            "wall_s_this_run": round(result.wall_s, 1),
            "rows": [{"policy": label, "condition": condition, **asdict(s)} for (label, condition), s in result.summaries.items()],
            "run_cap": plan.run_cap,
            "extra_caps": list(plan.extra_caps),
            "rows_at_extra_caps": [
                {"max_steps": cap, "policy": label, "condition": condition, **asdict(s)}
                for cap in plan.extra_caps
                for (label, condition), s in result.summaries_at(cap).items()
            ],
            "paired": paired_json(result, reference),
            "deltas": [{"executor": e, "condition": c, **asdict(d)} for (e, c), d in result.deltas.items()],
            "bounds": [{"policy": p, "condition": c, **asdict(b)} for (p, c), b in result.bounds.items()],
            "efficiency": list(efficiency),
            "scenes": scenes,
        }
    )


def write_report(
    result: EvalResult,
    out: str | Path,
    command: str,
    cases_note: str,
    overlays: Sequence[DecisionSample] = (),
    *,
    parameters: Mapping[str, ParameterCount] | None = None,
    scenes: Mapping[str, Mapping[str, Any]] | None = None,
    reference: str | None = None,
) -> Path:
    """Write report.md, results.json, figures/ and overlays/ under ``out``; returns report.md's path.

    Args:
        result: the evaluation's figures (:func:`unveiler.eval.protocol.evaluate` or ``analyse``).
        out: the report folder.
        command: the command line that produced it (quoted in the report).
        cases_note: what the cases are, e.g. "the shipped unseen-object cases (...)".
        overlays: decisions to draw under overlays/ (:func:`unveiler.eval.replay.first_decisions`);
            none: no overlay section.
        parameters: policy label -> learned parameters (:func:`unveiler.eval.efficiency.count_parameters`)
            for the efficiency table; a method without one shows ``-``.
        scenes: condition -> case-file figures; default: read from the plan's case files
            (:func:`unveiler.eval.cases.case_statistics`: a case file that cannot be read is
            named in the report's scenes section, and the report is written all the same).
        reference: a policy label every other policy is also compared with (paired), besides
            each condition's best policy.
    """
    if isinstance(overlays, bool):
        raise TypeError("write_report(overlays=...) takes the decisions to draw (unveiler.eval.replay.first_decisions(plan)), not a flag; pass () for none")
    out = Path(out)
    command = mask_secrets(command, [secret for policy in result.plan.all_policies() for secret in policy.secrets()])  # issue 17: no key in a report
    plan = result.plan
    if scenes is None:
        from unveiler.eval.cases import case_statistics

        scenes = {c.name: case_statistics(plan.cases / c.name, plan.episodes) for c in plan.conditions}
    efficiency = efficiency_rows(result, parameters)
    figures = [plot_completion(result, out / "figures" / "completion_vs_density.png")]
    if result.bounds:
        figures += [plot_decomposition(result, out / "figures" / "error_decomposition.png"), plot_bound(result, out / "figures" / "bound_check.png")]
    overlay_paths = write_overlays(overlays, out / "overlays")
    write_text_atomic(out / "results.json", json.dumps(results_json(result, command, efficiency, dict(scenes), reference), indent=1))

    support = plan.support_policies()
    extra = (
        f" Completion is also given at step cap{'s' if len(plan.extra_caps) > 1 else ''} {', '.join(map(str, plan.extra_caps))} (`% @N`): every "
        f"episode ran once, at cap {plan.run_cap}, and each cap's figures count the first N steps of it (the run at cap N, since "
        "the simulator and the policies are deterministic for a case)."
        if plan.extra_caps
        else ""
    )
    parts = [
        "# Evaluation\n",
        f"Produced by `{command}` on {cases_note}: {plan.episodes} episodes per condition, step cap (max steps) "
        f"{plan.max_steps}, executor fallback {'on' if plan.fallback else 'off'}.{extra} Completion intervals are 95% Wilson "
        "intervals; steps count every attempt including the final grasp. Differences between methods are judged by paired "
        "tests on the shared cases (the paired comparisons below), never by the unpaired intervals. `results.json` holds every figure "
        f"(schema `{SCHEMA}`); the episode records are under `episodes/`.\n",
        "## Task completion and steps (layout of the paper's Table II)\n",
        main_table(result),
        *paired_sections(result, reference),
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
        scenes_table(scenes),
        "## Figures\n",
        "\n".join(f"![{p.stem}](figures/{p.name})" for p in figures) + "\n",
    ]
    if overlay_paths:
        parts += [
            "Selection probabilities on sample steps (target outlined in red, chosen object in green, each object's "
            "probability printed on it; a red cross marks the prior of a hidden target):\n",
            "\n".join(f"![{p.stem}](overlays/{p.name})" for p in overlay_paths) + "\n",
        ]
    parts.append(f"Outcome counts are over steps: {outcome_legend()}.\n")
    return write_text_atomic(out / "report.md", "\n".join(parts))
