"""Experiment specs: one TOML file per table of the paper (``baselines/*.toml``), run by
``unveiler experiment SPEC``, which evaluates every method through the same protocol as
``unveiler eval`` and writes the usual report plus ``table.md``, the table with the methods'
display names and notes.

A spec::

    [experiment]
    name = "main-results"            # the report folder's default name
    table = "main"                   # main (Table II) | ablation (Table III) | efficiency (Table I)
    title = "..."
    episodes = 30                    # per condition
    max_steps = 6                    # the protocol's step cap (default 6: the paper's)
    extra_caps = [15]                # more caps to report completion at (default none): run once at the largest
    conditions = ["2-6-partial", ...] # default: the whole grid
    tier = "compact"                 # compact | household: whose shipped cases (default compact)
    gripper = "household"            # optional: a gripper preset other than the tier's (compact | household)
    reference = "SRE IL"             # optional: a method every other one is also compared with (paired)
    out = "reports/baselines/main-results"

    [[methods]]
    name = "SRE IL"                  # the row / column label
    policy = "sre+fcn"               # what `unveiler eval --policies` takes
    note = "..."                     # optional, printed under the table

    [[requires]]                     # files a method needs that a clean install lacks
    path = "runs/tiny-clip/config.json"
    command = "unveiler tiny-clip --out runs/tiny-clip"

Paths are relative to the directory the command runs in (the repository root).

With ``extra_caps`` the episodes run once, at the largest cap, and the figures at every other
cap are derived by truncation (:meth:`~unveiler.core.records.EpisodeRecord.at_cap`); the table's
main figures are at ``max_steps`` and each extra cap adds a completion column per method
(``Heur % @15``). Cells that differ significantly (5 %, paired tests of :mod:`unveiler.eval.paired`)
from their condition's best method are marked, and ``table.md`` closes with the paired
comparisons per condition.
"""

from __future__ import annotations

import json
import os
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from unveiler.core.geometry import GRIPPERS
from unveiler.core.policy_spec import PolicySpec
from unveiler.core.runner import DEFAULT_MAX_STEPS
from unveiler.eval.cases import TIERS
from unveiler.eval.conditions import DENSITIES, GRID, OCCLUSIONS, Condition
from unveiler.eval.paired import ConditionComparisons, PairedComparison, Significance, marked, paired_section, significance_legend
from unveiler.eval.protocol import EvalResult
from unveiler.eval.tables import density_label, fmt, markdown_table, pct

TABLES = ("main", "ablation", "efficiency")
HEAD_KEYS = frozenset({"name", "table", "title", "episodes", "max_steps", "extra_caps", "conditions", "tier", "gripper", "reference", "out"})
"""The keys of a spec's ``[experiment]`` table."""


class ExperimentError(ValueError):
    """A spec that cannot be run; the message names the file and the key."""


@dataclass(frozen=True)
class Method:
    name: str
    policy: PolicySpec
    note: str = ""


@dataclass(frozen=True)
class Requirement:
    path: Path
    command: str


@dataclass(frozen=True)
class Experiment:
    name: str
    table: str
    title: str
    methods: tuple[Method, ...]
    conditions: tuple[Condition, ...]
    episodes: int
    max_steps: int
    out: Path
    requires: tuple[Requirement, ...] = ()
    source: Path | None = None
    extra_caps: tuple[int, ...] = ()
    tier: str = "compact"
    reference: str | None = None
    gripper: str | None = None
    """A gripper preset named by the spec (:data:`unveiler.core.geometry.GRIPPERS`); None: the
    tier's (:func:`unveiler.eval.cases.tier_gripper`)."""

    def reference_label(self) -> str | None:
        """The policy label of the declared reference method (None without one)."""
        return next((m.policy.label for m in self.methods if m.name == self.reference), None)

    def missing(self) -> list[Requirement]:
        """The requirements whose file is not there yet."""
        return [r for r in self.requires if not r.path.exists()]


def _get(table: dict, key: str, kind: type, where: str, default=None):
    if key not in table:
        if default is not None:
            return default
        raise ExperimentError(f"{where}: missing key {key!r}")
    value = table[key]
    if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
        raise ExperimentError(f"{where}: {key!r} must be {kind.__name__}, got {value!r}")
    return value


def load_experiment(path: str | os.PathLike[str]) -> Experiment:
    """Read and check a spec (module docstring); any problem is an ExperimentError naming it."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ExperimentError(f"no experiment spec at {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ExperimentError(f"{path}: not valid TOML ({exc})") from None
    unknown = sorted(set(data) - {"experiment", "methods", "requires"})
    if unknown:
        raise ExperimentError(f"{path}: unknown section(s) {unknown}; a spec has [experiment], [[methods]] and [[requires]]")
    head = _get(data, "experiment", dict, str(path))
    where = f"{path} [experiment]"
    table = _get(head, "table", str, where)
    if table not in TABLES:
        raise ExperimentError(f"{where}: table must be one of {TABLES}, got {table!r}")
    try:
        conditions = tuple(Condition.parse(c) for c in head["conditions"]) if "conditions" in head else GRID
    except (ValueError, TypeError) as exc:
        raise ExperimentError(f"{where}: conditions: {exc}") from None
    methods = []
    for i, m in enumerate(_get(data, "methods", list, str(path))):
        w = f"{path} [[methods]] #{i + 1}"
        if not isinstance(m, dict):
            raise ExperimentError(f"{w}: must be a table with name and policy")
        try:
            policy = PolicySpec.parse(_get(m, "policy", str, w))
        except ValueError as exc:
            raise ExperimentError(f"{w}: {exc}") from None
        methods.append(Method(_get(m, "name", str, w), policy, m.get("note", "")))
    if not methods:
        raise ExperimentError(f"{path}: [[methods]] is empty")
    names = [m.name for m in methods]
    labels = [m.policy.label for m in methods]
    if len(set(names)) != len(names) or len(set(labels)) != len(labels):
        raise ExperimentError(f"{path}: method names and policies must be distinct, got {names} / {labels}")
    requires = tuple(
        Requirement(Path(_get(r, "path", str, f"{path} [[requires]]")), _get(r, "command", str, f"{path} [[requires]]")) for r in data.get("requires", [])
    )
    episodes = _get(head, "episodes", int, where, 30)
    max_steps = _get(head, "max_steps", int, where, DEFAULT_MAX_STEPS)
    if episodes < 1 or max_steps < 1:
        raise ExperimentError(f"{where}: episodes and max_steps must be >= 1, got {episodes} and {max_steps}")
    extra_caps = _get(head, "extra_caps", list, where, [])
    if any(isinstance(c, bool) or not isinstance(c, int) or c < 1 for c in extra_caps) or len(set(extra_caps)) != len(extra_caps) or max_steps in extra_caps:
        raise ExperimentError(f"{where}: extra_caps must be distinct integers >= 1 other than max_steps ({max_steps}), got {extra_caps!r}")
    tier = _get(head, "tier", str, where, "compact")
    if tier not in TIERS:
        raise ExperimentError(f"{where}: tier must be one of {TIERS}, got {tier!r}")
    gripper = head.get("gripper")
    if gripper is not None and (not isinstance(gripper, str) or gripper not in GRIPPERS):
        raise ExperimentError(f"{where}: gripper must be one of {tuple(GRIPPERS)}, got {gripper!r}")
    reference = head.get("reference")
    if reference is not None and (not isinstance(reference, str) or reference not in names):
        raise ExperimentError(f"{where}: reference {reference!r} is not the name of one of the [[methods]] {names}")
    unknown_keys = sorted(set(head) - HEAD_KEYS)
    if unknown_keys:
        raise ExperimentError(f"{where}: unknown key(s) {unknown_keys}; known: {sorted(HEAD_KEYS)}")
    name = _get(head, "name", str, where)
    return Experiment(
        name,
        table,
        head.get("title", name),
        tuple(methods),
        conditions,
        episodes,
        max_steps,
        Path(_get(head, "out", str, where, f"runs/{name}")),
        requires,
        path,
        tuple(extra_caps),
        tier,
        reference,
        gripper,
    )


def _renamed(compared: ConditionComparisons, names: Mapping[str, str]) -> ConditionComparisons:
    """``compared`` with policy labels replaced by the methods' display names."""

    def one(c: PairedComparison) -> PairedComparison:
        return replace(c, a=names.get(c.a, c.a), b=names.get(c.b, c.b))

    against_reference = None if compared.against_reference is None else {names[k]: one(c) for k, c in compared.against_reference.items()}
    reference = None if compared.reference is None else names[compared.reference]
    return ConditionComparisons(names[compared.best], {names[k]: one(c) for k, c in compared.against_best.items()}, reference, against_reference)


def experiment_comparisons(experiment: Experiment, result: EvalResult, cap: int | None = None) -> dict[str, ConditionComparisons]:
    """Condition name -> the paired comparisons at step cap ``cap`` (default the plan's
    ``max_steps``), with the methods' display names: each method against the condition's best
    and against the spec's ``reference`` (:func:`unveiler.eval.report.comparisons`)."""
    from unveiler.eval.report import comparisons

    names = {m.policy.label: m.name for m in experiment.methods}
    return {condition: _renamed(c, names) for condition, c in comparisons(result, cap, experiment.reference_label()).items()}


def _cells(result: EvalResult, method: Method, condition: Condition, marks: Mapping[int, Mapping[tuple[str, str], Significance]]) -> list[str]:
    """A method's cells in one condition: completion % and steps at the plan's cap, then
    completion at each extra cap, each marked where it differs significantly from the
    condition's best method at that cap."""
    plan = result.plan
    key = (method.policy.label, condition.name)
    s = result.summaries.get(key)
    if s is None:
        return ["-"] * (2 + len(plan.extra_caps))
    none = Significance(False, False)
    mark = marks.get(plan.max_steps, {}).get(key, none)
    cells = [marked(pct(s.completion), mark.completion), marked(fmt(s.mean_steps, 2), mark.steps)]
    for cap in plan.extra_caps:
        at_cap = result.summaries_at(cap).get(key)
        cells.append("-" if at_cap is None else marked(pct(at_cap.completion), marks.get(cap, {}).get(key, none).completion))
    return cells


def experiment_table(experiment: Experiment, result: EvalResult, efficiency: Sequence[Mapping[str, Any]] | None = None) -> str:
    """The spec's table with display names: Table II (conditions x methods), Table III
    (methods x density, partial and full) or Table I (parameters, decision time; ``efficiency``
    the rows of :func:`unveiler.eval.efficiency.efficiency_rows`). Table II and III give
    completion % and steps at the plan's step cap and a completion column per extra cap
    (``% @15``); a cell that differs significantly from its condition's best method (paired
    tests) carries :data:`~unveiler.eval.paired.MARK`, explained under the table."""
    from unveiler.eval.report import significance_marks

    methods = experiment.methods
    extra = result.plan.extra_caps
    marks = significance_marks(result) if experiment.table != "efficiency" else {}
    if experiment.table == "main":
        header = ["objects", "occlusion"]
        for m in methods:
            header += [f"{m.name} %", f"{m.name} steps", *(f"{m.name} % @{cap}" for cap in extra)]
        rows = [[density_label(c.n_objects), c.occlusion, *(v for m in methods for v in _cells(result, m, c, marks))] for c in experiment.conditions]
    elif experiment.table == "ablation":
        header = ["method", "objects"]
        for o in OCCLUSIONS:
            header += [f"{o} %", f"{o} steps", *(f"{o} % @{cap}" for cap in extra)]
        present = {c.name for c in experiment.conditions}
        rows = []
        for density in DENSITIES:
            for m in methods:
                cells = [
                    v
                    for o in OCCLUSIONS
                    for v in (_cells(result, m, Condition(density, o), marks) if Condition(density, o).name in present else ["-"] * (2 + len(extra)))
                ]
                if any(v != "-" for v in cells):
                    rows.append([m.name, density_label(density), *cells])
    else:
        by_label = {row["policy"]: row for row in efficiency or []}
        header = ["method", "params (M)", "median ms / decision", "steps timed"]
        rows = []
        for m in methods:
            row = by_label.get(m.policy.label)
            if row is None:
                continue
            selector, executor = row["selector_parameters"], row["executor_parameters"]
            params = (selector + executor) / 1e6 if selector is not None and executor is not None else None
            rows.append([m.name, fmt(params, 2), fmt(row["median_decision_ms"]), row["steps_timed"]])
    legend = f"\n{significance_legend()} The tests' figures are under Paired comparisons below and in `report.md`.\n" if marks else ""
    notes = [f"- **{m.name}**: `{m.policy.label}`" + (f". {m.note}" if m.note else "") for m in methods]
    return markdown_table(header, rows) + legend + "\n" + "\n".join(notes) + "\n"


def write_experiment_table(
    experiment: Experiment, result: EvalResult, out: str | Path, command: str, cases: str, episodes: int, max_steps: int
) -> tuple[str, Path]:
    """Write ``out/table.md``: how it was produced (``command``, the spec, ``cases`` in words,
    the episodes and step caps), :func:`experiment_table` with the efficiency rows of the
    report's ``out/results.json`` (write the report first), and the paired comparisons of every
    condition at ``max_steps`` (:func:`experiment_comparisons`). Returns the table and the path."""
    from unveiler.core.records import write_text_atomic

    out = Path(out)
    efficiency = json.loads((out / "results.json").read_text())["efficiency"]
    table = experiment_table(experiment, result, efficiency)
    extra = result.plan.extra_caps
    caps = f"step cap {max_steps}" + (
        f" (completion also at cap {', '.join(map(str, extra))}, from the same episodes run at cap {result.plan.run_cap})" if extra else ""
    )
    header = (
        f"# {experiment.title}\n\nProduced by `{command}` from `{experiment.source}` on {cases}: {episodes} episodes per "
        f"condition, {caps}, the same cases for every method. Every figure, with intervals: `report.md`.\n\n"
    )
    compared = experiment_comparisons(experiment, result) if experiment.table != "efficiency" else {}
    section = f"\n## Paired comparisons at step cap {max_steps}\n\n{paired_section(compared, max_steps)}" if compared else ""
    return table + section, write_text_atomic(out / "table.md", header + table + section)
