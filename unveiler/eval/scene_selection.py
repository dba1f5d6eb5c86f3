"""Selection accuracy on labelled RGB-D scenes (the paper's Table IV): each scene goes through the
real-robot path (:func:`unveiler.perception.scenes.observation_from_scene`) and a selector's
pick counts as correct when it is one of the labelled next removals."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from unveiler.core.protocols import Selector, reset_component
from unveiler.core.records import write_text_atomic
from unveiler.eval.metrics import wilson_interval
from unveiler.eval.tables import markdown_table, pct, pct_interval
from unveiler.perception.camera import PerceptionError
from unveiler.perception.scenes import load_scene, observation_from_scene
from unveiler.perception.segmentation import Segmenter, make_segmenter, segmenter_settings

DENSITY_BINS = ((2, 4), (5, 8), (9, 99))
"""Visible (segmented) object counts of the rows: the paper's 2-4 and 5-8, and 9 or more."""


def scene_folders(root: str | Path) -> list[Path]:
    """Every scene folder (one with a scene.json) under ``root``, sorted."""
    folders = sorted(p.parent for p in Path(root).rglob("scene.json"))
    if not folders:
        raise FileNotFoundError(f"no scene folders (with a scene.json) under {root}")
    return folders


def selection_on_scenes(selectors: dict[str, Selector], folders: Sequence[Path], segmenter: Segmenter | None = None) -> dict[str, Any]:
    """Per selector and density bin: scenes, correct picks, accuracy and its 95% Wilson
    interval, on the masks of ``segmenter`` (default: :func:`make_segmenter`'s, the shipped
    default; its settings are in the summary's ``segmenter``). Scenes the perception path
    cannot use (nothing segmented, no label on a mask) are counted, with their reasons, and
    left out of every selector's accuracy alike."""
    segmenter = segmenter or make_segmenter()
    usable, skipped = [], []
    for folder in folders:
        try:
            usable.append(observation_from_scene(load_scene(folder), segmenter))
        except PerceptionError as exc:
            skipped.append({"scene": str(folder), "reason": str(exc)})
    rows: dict[str, dict[str, Any]] = {}
    for name, selector in selectors.items():
        per_bin: dict[str, dict[str, Any]] = {}
        for lo, hi in DENSITY_BINS:
            picks = []
            for obs, correct in usable:
                if lo <= obs.n_objects <= hi:
                    reset_component(selector)
                    picks.append(selector.select(obs).index in correct)
            if picks:
                hits = sum(picks)
                per_bin[f"{lo}-{hi}" if hi < 99 else f"{lo}+"] = {
                    "scenes": len(picks),
                    "correct": hits,
                    "accuracy": hits / len(picks),
                    "ci": wilson_interval(hits, len(picks)),
                }
        rows[name] = per_bin
    return {"scenes": len(folders), "usable": len(usable), "skipped": skipped, "segmenter": segmenter_settings(segmenter), "results": rows}


def markdown(summary: dict[str, Any]) -> str:
    """The table of :func:`selection_on_scenes`'s summary: per selector and density bin,
    accuracy % (95% Wilson interval) and the number of scenes."""
    bins = sorted({b for r in summary["results"].values() for b in r}, key=lambda b: int(b.split("-")[0].rstrip("+")))
    rows = []
    for name, per_bin in summary["results"].items():
        cells = [name]
        for b in bins:
            r = per_bin.get(b)
            cells.append(f"{pct(r['accuracy'])} ({pct_interval(r['ci'])}), {r['scenes']}" if r else "-")
        rows.append(cells)
    return markdown_table(["selector", *(f"{b} objects: % (95% CI), scenes" for b in bins)], rows)


def write_scene_selection_report(out: str | Path, summary: dict[str, Any], scenes: str | Path, command: str) -> Path:
    """Write ``selection.md`` (how the scenes under ``scenes`` were scored and the
    :func:`markdown` table) and ``selection.json`` (the command and ``summary``, the result of
    :func:`selection_on_scenes`) under ``out``; returns the markdown file's path."""
    out = Path(out)
    note = (
        f"# Selection accuracy on labelled RGB-D scenes (layout of the paper's Table IV)\n\nProduced by `{command}`: "
        f"{summary['scenes']} scenes under `{scenes}`, {summary['usable']} usable (the rest: no object segmented or no label on a mask; "
        f"reasons in selection.json). Each scene goes through the real-camera path: depth to heightmap, the segmenter "
        f"(`{summary.get('segmenter', {}).get('type', 'DepthSegmenter')}`, settings in selection.json), `TargetMatcher` with the tolerant "
        "matching of a split or merged target; "
        "a pick is correct when its mask holds a labelled next removal. Rows by the number of segmented objects.\n\n"
    )
    write_text_atomic(out / "selection.md", note + markdown(summary))
    write_text_atomic(out / "selection.json", json.dumps({"command": command, **summary}, indent=1))
    return out / "selection.md"
