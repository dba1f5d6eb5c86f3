"""Mask precision and recall of a segmenter on rendered scenes (the shipped evaluation cases):
the simulator's cameras give the heightmap, its segmentation the true visible masks."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from unveiler.core.records import write_text_atomic
from unveiler.eval.conditions import Condition
from unveiler.eval.tables import fmt, markdown_table, pct
from unveiler.perception.camera import PerceptionError
from unveiler.perception.segmentation import Segmenter, mask_iou, mask_precision_recall, segment_fused, segmentation_input, segmenter_settings
from unveiler.perception.target_matching import TargetMatcher, resolve_target


def _target_correct(found: int | None, masks: np.ndarray, true_masks: np.ndarray, true_index: int | None, iou_threshold: float) -> bool:
    """A match is right when it names a mask that overlaps the true target's by the IoU
    threshold, or names none while the target is hidden."""
    if true_index is None or found is None:
        return found is None and true_index is None
    return bool(mask_iou(masks[found : found + 1], true_masks[true_index : true_index + 1])[0, 0] >= iou_threshold)


def matcher_from_options(options: dict[str, Any]) -> TargetMatcher:
    """A :class:`TargetMatcher` with the fields in ``options`` changed from its defaults (the
    text ``None`` is None, which turns rules off); an unknown field or a value of the wrong
    type is a ValueError that names it (a value out of range, the matcher's own)."""
    known = sorted(f.name for f in fields(TargetMatcher))
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise ValueError(f"unknown TargetMatcher option(s) {unknown}; fields: {known}")
    values: dict[str, Any] = {k: None if isinstance(v, str) and v.lower() == "none" else v for k, v in options.items()}
    defaults = TargetMatcher()
    for key, value in values.items():
        default = getattr(defaults, key)
        if value is not None and isinstance(default, (int, float)) and (isinstance(value, bool) or not isinstance(value, (int, float))):
            raise ValueError(f"TargetMatcher option {key} must be a number, got {value!r}")
    return TargetMatcher(**values)


KNOCK_AXES = ((1.0, 0.0), (0.0, 1.0))
"""The horizontal axes a knocked-over target is turned about, case after case in turn."""


def segmentation_accuracy(
    segmenter: Segmenter,
    cases: Path,
    conditions: Sequence[Condition],
    scenes: int,
    iou_threshold: float = 0.5,
    matcher: TargetMatcher | None = None,
    knock_over: bool = False,
) -> dict[str, dict[str, Any]]:
    """Per condition: the first ``scenes`` case files' initial observations, segmented from the
    heightmap (and colour) alone and matched against the simulator's masks. Pooled precision
    = matched / predicted masks over all scenes, recall = matched / true masks. Target
    matching (:class:`TargetMatcher`) is scored on the simulator's masks and on the
    segmenter's: the share of scenes where it names the target, or nothing when it is hidden.

    ``knock_over``: each case's target is first knocked over
    (:meth:`~unveiler.sim.env.ClutterEnv.knock_over_target`, a quarter turn about the x and the
    y axis in turn, then the scene settles), while the reference stays the upright one the case
    gives: how perception copes with a target that a push tipped over. A case whose scene comes
    out broken, or whose target falls off the table or ends with nothing in view, is left out
    (``knocked_out``: how many)."""
    matcher = matcher or TargetMatcher()
    from unveiler.sim.env import ClutterEnv
    from unveiler.sim.world import SimulationFault

    env = ClutterEnv()
    results: dict[str, dict[str, Any]] = {}
    try:
        for condition in conditions:
            files = sorted((cases / condition.name).glob("*.json"))[:scenes]
            if not files:
                raise FileNotFoundError(f"no case files in {cases / condition.name}")
            rows, on_true, on_segmented, on_tolerant = [], [], [], []
            knocked_out = 0
            for k, case in enumerate(files):
                _, info = env.reset(options={"case": case})
                obs = info["observation"]
                if knock_over:
                    try:
                        obs = env.knock_over_target(KNOCK_AXES[k % len(KNOCK_AXES)])
                    except (SimulationFault, RuntimeError):
                        obs = None
                    if obs is None:
                        knocked_out += 1
                        continue
                # The segmenter reads what it reads on a robot (gaps filled, unseen cells marked).
                fused = env.fused
                assert fused is not None  # reset observed the scene
                masks = segment_fused(segmenter, fused)
                heights, _ = segmentation_input(fused.heightmap, fused.observed)
                rows.append(mask_precision_recall(masks, obs.masks, iou_threshold))
                args = (obs.target_reference, obs.target_prior_px)
                on_true.append(matcher.match(obs.heightmap, obs.masks, *args) == obs.target_index)
                on_segmented.append(
                    _target_correct(matcher.match(heights, masks, *args) if len(masks) else None, masks, obs.masks, obs.target_index, iou_threshold)
                )
                resolved, index = resolve_target(matcher, heights, masks, *args)
                on_tolerant.append(_target_correct(index, resolved, obs.masks, obs.target_index, iou_threshold))
            if not rows:
                raise RuntimeError(f"{condition.name}: no case could be scored ({knocked_out} knocked-over targets left out)")
            results[condition.name] = {
                **_pooled(rows),
                "target_matching_true_masks": float(np.mean(on_true)),
                "target_matching_segmented": float(np.mean(on_segmented)),
                "target_matching_tolerant": float(np.mean(on_tolerant)),
                **({"knocked_out": knocked_out} if knock_over else {}),
            }
    finally:
        env.close()
    return results


def markdown(results: dict[str, dict[str, Any]]) -> str:
    """The table of :func:`segmentation_accuracy`'s or :func:`scene_segmentation_accuracy`'s
    results, one row per condition or view."""
    scenes = any("segment_ms" in r for r in results.values())
    header = ["condition" if not scenes else "view", "scenes", "true masks", "predicted", "matched", "precision", "recall", "mean IoU of matches"]
    header += ["target matched (segmented)", "target matched (segmented, tolerant)"]
    header += ["target shown in a sliver (scenes)", "tolerant, without those", "segmenter ms (median)"] if scenes else ["target matched (true masks)"]
    knocked = any("knocked_out" in r for r in results.values())
    if knocked:
        header += ["knocked out"]
    rows = []
    for name, r in results.items():
        row = [
            name,
            r["scenes"],
            r["true_masks"],
            r["predicted_masks"],
            r["matched"],
            fmt(r["precision"], 3),
            fmt(r["recall"], 3),
            fmt(r["mean_iou_of_matches"], 3),
        ]
        row += [f"{pct(r['target_matching_segmented'])} %", f"{pct(r['target_matching_tolerant'])} %"]
        if scenes:
            slivers = r.get("target_slivers")
            row += [
                "" if slivers is None else slivers,
                f"{pct(r['target_matching_tolerant_no_slivers'])} %" if slivers is not None else "",
                fmt(r["segment_ms"], 1),
            ]
        else:
            row += [f"{pct(r['target_matching_true_masks'])} %"]
        if knocked:
            row += [r.get("knocked_out", "")]
        rows.append(row)
    return markdown_table(header, rows)


def write_segmentation_report(
    out: str | Path,
    segmenters: dict[str, Segmenter],
    results: dict[str, dict[str, dict[str, Any]]],
    iou_threshold: float,
    command: str,
    scenes: bool = False,
    skipped: Sequence[dict[str, str]] = (),
    knock_over: bool = False,
    matcher: TargetMatcher | None = None,
) -> Path:
    """Write ``segmentation.md`` (what was measured, how, and one :func:`markdown` table per
    segmenter) and ``segmentation.json`` (the command, each segmenter's settings and
    ``results``) under ``out``; returns the markdown file's path. ``scenes``: the results are
    :func:`scene_segmentation_accuracy`'s (exported scene folders), else the rendered cases';
    ``skipped``: the scene folders it left out, with their reasons (listed in both files);
    ``knock_over``: the rendered cases' targets were knocked over first (said in both files);
    ``matcher``: the target matcher the results used (its fields that differ from the
    defaults are named in the markdown, all of them in the JSON)."""
    out = Path(out)
    settings = {name: segmenter_settings(s) for name, s in segmenters.items()}
    if scenes:
        source = (
            "exported scene folders (`unveiler export-scenes`: one RGB-D camera with the sensor model's depth errors, through the real-camera path "
            "`heightmap_from_rgbd`), against each folder's true visible instances"
        )
    else:
        source = "the heightmap of each case's first observation (two rendered RGB-D cameras fused, DESIGN section 6), against the simulator's visible masks"
        if knock_over:
            source += (
                ", after the target was knocked over (`ClutterEnv.knock_over_target`: a quarter turn about the x and the y axis in turn, then the "
                "scene settles) while its reference stays the upright one; cases whose scene broke, whose target left the table or that showed "
                "nothing are left out (*knocked out*)"
            )
    text = (
        f"# Segmentation\n\nProduced by `{command}` on {source}; a predicted mask counts when its one-to-one (Hungarian) match reaches IoU "
        f"{iou_threshold}. Target matched: the share of scenes where `TargetMatcher` ({_matcher_text(matcher)}) names a mask overlapping the true target's by that "
        "IoU, or none while the target is hidden; *plain* scores each mask alone (`match`), *tolerant* fuses a split target, carves it out of a "
        "merged mask or adds it when no mask holds it (`match_pieces` + `apply_match`).\n"
    )
    if scenes:
        text += (
            "\nA target *shown in a sliver* shows fewer cells than the matcher names (`part_min_area_px`, 8; the segmenters drop masks under 8 "
            "cells too), though the truth counts it as visible from 4 cells: such a scene is right only when a mask reaches IoU 0.5 with the "
            "sliver. *Tolerant, without those* is the tolerant rate over the other scenes.\n"
        )
    if skipped:
        text += f"\n{len(skipped)} scene folder(s) could not be read and are left out:\n\n" + "".join(f"- `{s['scene']}`: {s['reason']}\n" for s in skipped)
    for name, rows in results.items():
        text += f"\n## {name}\n\nSettings: `{settings[name]}`\n\n{markdown(rows)}\n"
    write_text_atomic(out / "segmentation.md", text)
    payload = {
        "command": command,
        "segmenters": settings,
        "iou_threshold": iou_threshold,
        "source": "scenes" if scenes else "cases",
        "knock_over": knock_over,
        "matcher": asdict(matcher or TargetMatcher()),
        "skipped": list(skipped),
        "results": results,
    }
    write_text_atomic(out / "segmentation.json", json.dumps(payload, indent=1, default=str))
    return out / "segmentation.md"


def _matcher_text(matcher: TargetMatcher | None) -> str:
    """ "defaults", or the fields of ``matcher`` that differ from them."""
    defaults = asdict(TargetMatcher())
    changed = {k: v for k, v in asdict(matcher or TargetMatcher()).items() if v != defaults[k]}
    return "defaults" if not changed else ", ".join(f"{k}={v}" for k, v in changed.items()) + ", other fields as default"


def scene_segmentation_accuracy(
    folders: Sequence[Path], segmenter: Segmenter, iou_threshold: float = 0.5, matcher: TargetMatcher | None = None
) -> tuple[dict[str, dict[str, Any]], list[dict[str, str]]]:
    """Mask precision and recall on labelled scene folders with a ``truth`` (exported by
    ``unveiler export-scenes``), grouped by the view each was exported with: the real-camera
    path (the depth image to a heightmap, the segmenter on it and its colour, cells no point
    fell into marked unknown) against the true visible instances. Target matching as in
    :func:`segmentation_accuracy`, on the segmented masks, by the plain match
    (``target_matching_segmented``) and by the tolerant one, which fuses a split target and
    carves it out of a merged mask (``target_matching_tolerant``,
    :func:`~unveiler.perception.target_matching.resolve_target`); ``target_slivers``: the scenes
    whose true target shows fewer cells than the matcher names (``part_min_area_px``; the truth
    keeps an instance of 4 cells), and ``target_matching_tolerant_no_slivers`` the tolerant
    rate over the other scenes; ``segment_ms``: the segmenter's median wall time per heightmap.

    Returns the rows by view, and the scenes left out with their reasons (``{"scene", "reason"}``):
    a folder that cannot be read (a damaged or incomplete scene.json) is left out rather than
    ending the report. Folders without a truth are an error (a real scene has no right answer
    to score against)."""
    import time

    from unveiler.perception.rgbd import heightmap_from_rgbd
    from unveiler.perception.scenes import load_scene

    matcher = matcher or TargetMatcher()
    groups: dict[str, dict[str, list[Any]]] = {}
    skipped: list[dict[str, str]] = []
    for folder in folders:
        try:
            scene = load_scene(folder)
        except PerceptionError as exc:
            skipped.append({"scene": str(folder), "reason": str(exc)})
            continue
        if scene.truth is None:
            raise ValueError(f"{folder}: the scene has no truth labels to score against (export it with unveiler export-scenes)")
        view = str(scene.meta.get("view", {}).get("name") or Path(folder).parent.name)
        occlusion = str(scene.meta.get("condition", "")).rpartition("-")[2]
        if occlusion in ("none", "partial", "full"):  # rows per view and target occlusion when the export says
            view = f"{view}, {occlusion}"
        fused = heightmap_from_rgbd(scene.depth, scene.intrinsics, scene.camera_pose, scene.workspace, scene.color, scene.depth_units)
        began = time.perf_counter()
        masks = segment_fused(segmenter, fused, with_color=scene.color is not None)
        elapsed = time.perf_counter() - began
        truth = scene.truth.masks()
        row = groups.setdefault(view, {"scores": [], "target": [], "tolerant": [], "sliver": [], "ms": []})
        row["scores"].append(mask_precision_recall(masks, truth, iou_threshold))
        ws = scene.workspace
        row_px, col_px = ws.world_to_pixel(scene.prior_world[None])[0]
        prior = (float(row_px), float(col_px))
        heights = np.where(fused.unknown, np.float32(0.0), fused.filled)  # what the segmenter read
        scene_matcher = matcher if matcher.pixel_size == ws.pixel_size else replace(matcher, pixel_size=ws.pixel_size)  # extents in the scene's cells
        found = scene_matcher.match(heights, masks, scene.reference, prior) if len(masks) else None
        row["target"].append(_target_correct(found, masks, truth, scene.truth.target_index, iou_threshold))
        resolved, index = resolve_target(scene_matcher, heights, masks, scene.reference, prior)
        row["tolerant"].append(_target_correct(index, resolved, truth, scene.truth.target_index, iou_threshold))
        shown = 0 if scene.truth.target_index is None else int(truth[scene.truth.target_index].sum())
        row["sliver"].append(0 < shown < matcher.part_min_area_px)
        row["ms"].append(1000 * elapsed)
    results: dict[str, dict[str, Any]] = {}
    for view, row in groups.items():
        summary = _pooled(row["scores"])
        results[view] = {
            **summary,
            "target_matching_segmented": float(np.mean(row["target"])),
            "target_matching_tolerant": float(np.mean(row["tolerant"])),
            "target_slivers": int(np.sum(row["sliver"])),
            "target_matching_tolerant_no_slivers": float(np.mean([ok for ok, sliver in zip(row["tolerant"], row["sliver"]) if not sliver] or [np.nan])),
            "segment_ms": float(np.median(row["ms"])),
        }
    return results, skipped


def _pooled(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Pooled precision (matched / predicted) and recall (matched / true) of per-scene scores."""
    tp, predicted, true = (sum(r[k] for r in rows) for k in ("true_positives", "predicted", "true"))
    ious = [r["mean_iou"] for r in rows if r["true_positives"]]
    return {
        "scenes": len(rows),
        "true_masks": true,
        "predicted_masks": predicted,
        "matched": tp,
        "precision": tp / predicted if predicted else float("nan"),
        "recall": tp / true if true else float("nan"),
        "mean_iou_of_matches": float(np.mean(ious)) if ious else float("nan"),
    }
