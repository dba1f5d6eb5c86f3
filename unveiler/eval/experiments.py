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
    max_steps = 15
    conditions = ["2-6-partial", ...] # default: the whole grid
    out = "reports/baselines/main-results"

    [[methods]]
    name = "SRE IL"                  # the row / column label
    policy = "sre+fcn"               # what `unveiler eval --policies` takes
    note = "..."                     # optional, printed under the table

    [[requires]]                     # files a method needs that a clean install lacks
    path = "runs/tiny-clip/config.json"
    command = "unveiler tiny-clip --out runs/tiny-clip"

Paths are relative to the directory the command runs in (the repository root).
"""

from __future__ import annotations

import json
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from unveiler.core.policy_spec import PolicySpec
from unveiler.eval.conditions import DENSITIES, GRID, OCCLUSIONS, Condition
from unveiler.eval.protocol import EvalResult
from unveiler.eval.tables import density_label, fmt, markdown_table, pct

TABLES = ("main", "ablation", "efficiency")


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


def load_experiment(path: str | Path) -> Experiment:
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
    max_steps = _get(head, "max_steps", int, where, 15)
    if episodes < 1 or max_steps < 1:
        raise ExperimentError(f"{where}: episodes and max_steps must be >= 1, got {episodes} and {max_steps}")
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
    )


def _cell(result: EvalResult, method: Method, condition: Condition) -> tuple[str, str]:
    s = result.summaries.get((method.policy.label, condition.name))
    if s is None:
        return "-", "-"
    return pct(s.completion), fmt(s.mean_steps, 2)


def experiment_table(experiment: Experiment, result: EvalResult, efficiency: Sequence[Mapping[str, Any]] | None = None) -> str:
    """The spec's table with display names: Table II (conditions x methods), Table III
    (methods x density, partial and full) or Table I (parameters, decision time; ``efficiency``
    the rows of :func:`unveiler.eval.efficiency.efficiency_rows`)."""
    methods = experiment.methods
    if experiment.table == "main":
        header = ["objects", "occlusion", *(title for m in methods for title in (f"{m.name} %", f"{m.name} steps"))]
        rows = [[density_label(c.n_objects), c.occlusion, *(v for m in methods for v in _cell(result, m, c))] for c in experiment.conditions]
    elif experiment.table == "ablation":
        header = ["method", "objects", "partial %", "partial steps", "full %", "full steps"]
        present = {c.name for c in experiment.conditions}
        rows = []
        for density in DENSITIES:
            for m in methods:
                cells = [v for o in OCCLUSIONS for v in (_cell(result, m, Condition(density, o)) if Condition(density, o).name in present else ("-", "-"))]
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
    notes = [f"- **{m.name}**: `{m.policy.label}`" + (f". {m.note}" if m.note else "") for m in methods]
    return markdown_table(header, rows) + "\n" + "\n".join(notes) + "\n"


def write_experiment_table(
    experiment: Experiment, result: EvalResult, out: str | Path, command: str, cases: str, episodes: int, max_steps: int
) -> tuple[str, Path]:
    """Write ``out/table.md``: how it was produced (``command``, the spec, ``cases`` in words,
    the episodes and step cap) and :func:`experiment_table`, with the efficiency rows of the
    report's ``out/results.json`` (write the report first). Returns the table and the path."""
    from unveiler.core.records import write_text_atomic

    out = Path(out)
    efficiency = json.loads((out / "results.json").read_text())["efficiency"]
    table = experiment_table(experiment, result, efficiency)
    header = (
        f"# {experiment.title}\n\nProduced by `{command}` from `{experiment.source}` on {cases}: {episodes} episodes per "
        f"condition, step cap {max_steps}, the same cases for every method. Every figure, with intervals: `report.md`.\n\n"
    )
    return table, write_text_atomic(out / "table.md", header + table)
