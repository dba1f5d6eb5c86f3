"""Mask precision and recall of a segmenter on rendered scenes (the shipped evaluation cases):
the simulator's cameras give the heightmap, its segmentation the true visible masks."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np

from unveiler.eval.conditions import Condition
from unveiler.perception.segmentation import Segmenter, mask_precision_recall


def segmentation_accuracy(segmenter: Segmenter, cases: Path, conditions: Sequence[Condition], scenes: int, iou_threshold: float = 0.5) -> dict[str, dict[str, Any]]:
    """Per condition: the first ``scenes`` case files' initial observations, segmented from the
    heightmap (and colour) alone and matched against the simulator's masks. Pooled precision
    = matched / predicted masks over all scenes, recall = matched / true masks."""
    from unveiler.sim.env import ClutterEnv

    env = ClutterEnv()
    results: dict[str, dict[str, Any]] = {}
    try:
        for condition in conditions:
            files = sorted((cases / condition.name).glob("*.json"))[:scenes]
            if not files:
                raise FileNotFoundError(f"no case files in {cases / condition.name}")
            rows = []
            for case in files:
                _, info = env.reset(options={"case": case})
                obs = info["observation"]
                rows.append(mask_precision_recall(segmenter.segment(obs.heightmap, obs.color), obs.masks, iou_threshold))
            tp, predicted, true = (sum(r[k] for r in rows) for k in ("true_positives", "predicted", "true"))
            ious = [r["mean_iou"] for r in rows if r["true_positives"]]
            results[condition.name] = {
                "scenes": len(rows), "true_masks": true, "predicted_masks": predicted, "matched": tp,
                "precision": tp / predicted if predicted else float("nan"), "recall": tp / true if true else float("nan"),
                "mean_iou_of_matches": float(np.mean(ious)) if ious else float("nan"),
            }
    finally:
        env.close()
    return results


def markdown(results: dict[str, dict[str, Any]]) -> str:
    lines = ["| condition | scenes | true masks | predicted | matched | precision | recall | mean IoU of matches |", "|---|---|---|---|---|---|---|---|"]
    for name, r in results.items():
        lines.append(f"| {name} | {r['scenes']} | {r['true_masks']} | {r['predicted_masks']} | {r['matched']} | {r['precision']:.3f} | {r['recall']:.3f} | {r['mean_iou_of_matches']:.3f} |")
    return "\n".join(lines) + "\n"
