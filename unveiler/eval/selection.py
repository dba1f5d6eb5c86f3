"""Selection accuracy on held-out demonstrations, per density and occlusion level.

For each held-out demonstration (validation scenes of an imitation run), every selector
answers on the same observation; we count agreement with the teacher's label (top-1) and
with the oracle's acceptable set (the selection is acceptable). Demonstrations carry the
scene's occlusion level and the visible object count N, grouped as in the paper's grid.
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Mapping, Sequence
from pathlib import Path

from unveiler.core.protocols import Selector
from unveiler.core.records import write_text_atomic
from unveiler.eval.tables import markdown_table, pct
from unveiler.training.data import Demonstration, as_observation, load_demonstrations, shard_meta, split_by_scene

DENSITY_BINS = ((1, 5), (6, 8), (9, 20))


def density_of(n: int) -> str:
    for lo, hi in DENSITY_BINS:
        if lo <= n <= hi:
            return f"{lo}-{hi}"
    return f"{n}"


def held_out(data: Sequence[str | Path], val_fraction: float = 0.15, seed: int = 0) -> tuple[list[Demonstration], dict[int, str]]:
    """The validation demonstrations of an imitation run on ``data`` (same split rule) and each
    episode seed's occlusion level (from the shards' metadata)."""
    demos = [d for folder in data for d in load_demonstrations(folder)]
    _, val = split_by_scene(demos, val_fraction, seed)
    levels: dict[int, str] = {}
    for folder in data:
        for path in Path(folder).glob("episode-*.npz"):
            meta = shard_meta(path)
            if meta is not None:
                levels[int(meta["seed"])] = meta.get("occlusion", "?")
    return val, levels


def selection_accuracy(selectors: Mapping[str, Selector], demos: Sequence[Demonstration], levels: Mapping[int, str]) -> dict[str, dict[str, dict[str, float]]]:
    """selector -> group ("<density>/<occlusion>" and "all") -> {n, top1_teacher, top1_oracle}."""
    counts: dict[str, dict[str, list[int]]] = {name: defaultdict(lambda: [0, 0, 0, 0]) for name in selectors}
    for d in demos:
        obs = as_observation(d)
        groups = ("all", f"{density_of(obs.n_objects)}/{levels.get(d.seed, '?')}")
        for name, selector in selectors.items():
            choice = selector.select(obs).index
            for group in groups:
                c = counts[name][group]
                c[0] += 1
                c[1] += int(choice == d.label)
                if len(d.acceptable):
                    c[2] += 1
                    c[3] += int(choice in set(d.acceptable.tolist()))
    return {
        name: {g: {"n": c[0], "top1_teacher": c[1] / c[0], "top1_oracle": (c[3] / c[2]) if c[2] else float("nan")} for g, c in sorted(groups.items())}
        for name, groups in counts.items()
    }


def markdown(results: Mapping[str, Mapping[str, Mapping[str, float]]]) -> str:
    """The table of :func:`selection_accuracy`'s results: one row per group, each selector's
    top-1 agreement % with the teacher and with the oracle."""
    names = list(results)
    groups = sorted({g for r in results.values() for g in r}, key=lambda g: (g != "all", g))
    rows = []
    for g in groups:
        cells: list[object] = [g, results[names[0]].get(g, {}).get("n", 0)]
        for n in names:
            r = results[n].get(g, {})
            cells += [pct(r.get("top1_teacher")), pct(r.get("top1_oracle"))]
        rows.append(cells)
    return markdown_table(["group", "n", *(title for n in names for title in (f"{n} vs teacher", f"{n} vs oracle"))], rows)


def write_selection_report(out: str | Path, results: Mapping[str, Mapping[str, Mapping[str, float]]], demonstrations: int, command: str) -> Path:
    """Write ``selection.md`` (what was measured on how many held-out ``demonstrations`` and the
    :func:`markdown` table) and ``selection.json`` (the command and ``results``) under ``out``;
    returns the markdown file's path."""
    out = Path(out)
    write_text_atomic(
        out / "selection.md",
        f"# Held-out selection accuracy (%)\n\nProduced by `{command}`: {demonstrations} held-out demonstrations (validation scenes of the imitation "
        "split), top-1 agreement with the teacher's label and with the oracle's acceptable set, by visible objects / occlusion level.\n\n"
        f"{markdown(results)}",
    )
    write_text_atomic(out / "selection.json", json.dumps({"command": command, "results": results}, indent=1))
    return out / "selection.md"
