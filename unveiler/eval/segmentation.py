"""Mask precision and recall of a segmenter on rendered scenes (the shipped evaluation cases):
the simulator's cameras give the heightmap, its segmentation the true visible masks."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from unveiler.core.records import write_text_atomic
from unveiler.eval.conditions import Condition
from unveiler.eval.tables import fmt, markdown_table, pct
from unveiler.perception.segmentation import DepthSegmenter, Segmenter, mask_iou, mask_precision_recall
from unveiler.perception.target_matching import TargetMatcher


def _target_correct(found: int | None, masks: np.ndarray, true_masks: np.ndarray, true_index: int | None, iou_threshold: float) -> bool:
    """A match is right when it names a mask that overlaps the true target's by the IoU
    threshold, or names none while the target is hidden."""
    if true_index is None or found is None:
        return found is None and true_index is None
    return bool(mask_iou(masks[found : found + 1], true_masks[true_index : true_index + 1])[0, 0] >= iou_threshold)


def segmentation_accuracy(
    segmenter: Segmenter, cases: Path, conditions: Sequence[Condition], scenes: int, iou_threshold: float = 0.5, matcher: TargetMatcher | None = None
) -> dict[str, dict[str, Any]]:
    """Per condition: the first ``scenes`` case files' initial observations, segmented from the
    heightmap (and colour) alone and matched against the simulator's masks. Pooled precision
    = matched / predicted masks over all scenes, recall = matched / true masks. Target
    matching (:class:`TargetMatcher`) is scored on the simulator's masks and on the
    segmenter's: the share of scenes where it names the target, or nothing when it is hidden."""
    matcher = matcher or TargetMatcher()
    from unveiler.sim.env import ClutterEnv

    env = ClutterEnv()
    results: dict[str, dict[str, Any]] = {}
    try:
        for condition in conditions:
            files = sorted((cases / condition.name).glob("*.json"))[:scenes]
            if not files:
                raise FileNotFoundError(f"no case files in {cases / condition.name}")
            rows, on_true, on_segmented = [], [], []
            for case in files:
                _, info = env.reset(options={"case": case})
                obs = info["observation"]
                masks = segmenter.segment(obs.heightmap, obs.color)
                rows.append(mask_precision_recall(masks, obs.masks, iou_threshold))
                args = (obs.target_reference, obs.target_prior_px)
                on_true.append(matcher.match(obs.heightmap, obs.masks, *args) == obs.target_index)
                on_segmented.append(
                    _target_correct(matcher.match(obs.heightmap, masks, *args) if len(masks) else None, masks, obs.masks, obs.target_index, iou_threshold)
                )
            tp, predicted, true = (sum(r[k] for r in rows) for k in ("true_positives", "predicted", "true"))
            ious = [r["mean_iou"] for r in rows if r["true_positives"]]
            results[condition.name] = {
                "scenes": len(rows),
                "true_masks": true,
                "predicted_masks": predicted,
                "matched": tp,
                "precision": tp / predicted if predicted else float("nan"),
                "recall": tp / true if true else float("nan"),
                "mean_iou_of_matches": float(np.mean(ious)) if ious else float("nan"),
                "target_matching_true_masks": float(np.mean(on_true)),
                "target_matching_segmented": float(np.mean(on_segmented)),
            }
    finally:
        env.close()
    return results


def markdown(results: dict[str, dict[str, Any]]) -> str:
    """The table of :func:`segmentation_accuracy`'s results, one row per condition."""
    header = [
        "condition",
        "scenes",
        "true masks",
        "predicted",
        "matched",
        "precision",
        "recall",
        "mean IoU of matches",
        "target matched (true masks)",
        "target matched (segmented)",
    ]
    rows = [
        [
            name,
            r["scenes"],
            r["true_masks"],
            r["predicted_masks"],
            r["matched"],
            fmt(r["precision"], 3),
            fmt(r["recall"], 3),
            fmt(r["mean_iou_of_matches"], 3),
            f"{pct(r['target_matching_true_masks'])} %",
            f"{pct(r['target_matching_segmented'])} %",
        ]
        for name, r in results.items()
    ]
    return markdown_table(header, rows)


def write_segmentation_report(out: str | Path, segmenter: DepthSegmenter, results: dict[str, dict[str, Any]], iou_threshold: float, command: str) -> Path:
    """Write ``segmentation.md`` (what was measured, how, and the :func:`markdown` table) and
    ``segmentation.json`` (the command, the segmenter's settings and ``results``) under ``out``;
    returns the markdown file's path."""
    out = Path(out)
    settings = asdict(segmenter)
    text = (
        f"# Segmentation without learned weights\n\nProduced by `{command}`: `DepthSegmenter` {settings} on the heightmap of each case's first "
        "observation (two rendered RGB-D cameras fused, DESIGN section 6), against the simulator's visible masks; a predicted mask counts when its "
        f"one-to-one (Hungarian) match reaches IoU {iou_threshold}. Target matched: the share of scenes where `TargetMatcher` (defaults) names the "
        "target's mask (on the segmented masks: one overlapping the true target's by that IoU), or none while it is hidden.\n\n"
        f"{markdown(results)}"
    )
    write_text_atomic(out / "segmentation.md", text)
    write_text_atomic(
        out / "segmentation.json", json.dumps({"command": command, "segmenter": settings, "iou_threshold": iou_threshold, "results": results}, indent=1)
    )
    return out / "segmentation.md"
