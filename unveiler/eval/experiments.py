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

import tomllib
from dataclasses import dataclass
from pathlib import Path

from unveiler.eval.conditions import DENSITIES, GRID, OCCLUSIONS, Condition
from unveiler.eval.protocol import EvalResult
from unveiler.eval.rollouts import PolicySpec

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
    requires = tuple(Requirement(Path(_get(r, "path", str, f"{path} [[requires]]")), _get(r, "command", str, f"{path} [[requires]]")) for r in data.get("requires", []))
    episodes = _get(head, "episodes", int, where, 30)
    max_steps = _get(head, "max_steps", int, where, 15)
    if episodes < 1 or max_steps < 1:
        raise ExperimentError(f"{where}: episodes and max_steps must be >= 1, got {episodes} and {max_steps}")
    name = _get(head, "name", str, where)
    return Experiment(name, table, head.get("title", name), tuple(methods), conditions, episodes, max_steps, Path(_get(head, "out", str, where, f"runs/{name}")), requires, path)


def _cell(result: EvalResult, method: Method, condition: Condition) -> tuple[str, str]:
    s = result.summaries.get((method.policy.label, condition.name))
    if s is None:
        return "-", "-"
    return f"{100 * s.completion:.1f}", f"{s.mean_steps:.2f}"


def experiment_table(experiment: Experiment, result: EvalResult, efficiency: list[dict] | None = None) -> str:
    """The spec's table with display names: Table II (conditions x methods), Table III
    (methods x density, partial and full) or Table I (parameters, decision time)."""
    methods = experiment.methods
    if experiment.table == "main":
        lines = ["| objects | occlusion | " + " | ".join(f"{m.name} % | {m.name} steps" for m in methods) + " |", "|---|---|" + "---|---|" * len(methods)]
        for c in experiment.conditions:
            cells = [v for m in methods for v in _cell(result, m, c)]
            lines.append(f"| {c.n_objects[0]}-{c.n_objects[1]} | {c.occlusion} | " + " | ".join(cells) + " |")
    elif experiment.table == "ablation":
        lines = ["| method | objects | partial % | partial steps | full % | full steps |", "|---|---|---|---|---|---|"]
        present = {c.name for c in experiment.conditions}
        for density in DENSITIES:
            for m in methods:
                cells = [v for o in OCCLUSIONS for v in (_cell(result, m, Condition(density, o)) if Condition(density, o).name in present else ("-", "-"))]
                if any(v != "-" for v in cells):
                    lines.append(f"| {m.name} | {density[0]}-{density[1]} | " + " | ".join(cells) + " |")
    else:
        by_label = {row["policy"]: row for row in efficiency or []}
        lines = ["| method | params (M) | median ms / decision | steps timed |", "|---|---|---|---|"]
        for m in methods:
            row = by_label.get(m.policy.label)
            if row is None:
                continue
            params = (row["selector_parameters"] + row["executor_parameters"]) / 1e6
            lines.append(f"| {m.name} | {params:.2f} | {row['median_decision_ms']:.1f} | {row['steps_timed']} |")
    notes = [f"- **{m.name}**: `{m.policy.label}`" + (f". {m.note}" if m.note else "") for m in methods]
    return "\n".join(lines) + "\n\n" + "\n".join(notes) + "\n"
