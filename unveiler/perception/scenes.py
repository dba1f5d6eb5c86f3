"""Labelled RGB-D scenes on disk, and the observation a real camera's frame gives.

A scene is a folder::

    scene.json      {"schema": "unveiler.scene/1", "intrinsics": {fx, fy, cx, cy, width, height},
                     "camera_pose": 4 x 4 camera-to-world (OpenCV axes, table top at z = 0),
                     "depth_units": "mm" | "m", "workspace": {"bounds": 3 x 2, "pixel_size": m},
                     "target": {"reference": "reference.npy", "prior_world": [x, y]},
                     "correct_next_world": [[x, y], ...], "note": "..."}
    depth.png       uint16 depth (16-bit PNG), or depth.npy (float metres)
    color.png       optional RGB image registered to the depth (stored as an ordinary PNG)
    reference.npy   (h, w) float32 top-down heights of the target alone at the workspace's pixel size

``correct_next_world`` holds one world point (metres) on each object that is a right next
removal (one point suffices: the object whose mask contains it is correct). A person labels a
real scene by clicking those objects; :mod:`unveiler.sim.export` writes simulated scenes in
the same format with the oracle's acceptable set.

:func:`observation_from_scene` runs the real-robot path: the depth image to a heightmap, the
segmenter to masks, the target matcher to the target's index, the labels to mask indices.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from unveiler.core.geometry import Workspace
from unveiler.core.types import Observation
from unveiler.perception.camera import CameraIntrinsics, PerceptionError, check_pose
from unveiler.perception.rgbd import heightmap_from_rgbd
from unveiler.perception.segmentation import DepthSegmenter, Segmenter
from unveiler.perception.target_matching import TargetMatcher

SCHEMA = "unveiler.scene/1"


@dataclass(frozen=True)
class LabelledScene:
    """One scene folder, loaded and checked (module docstring for the fields)."""

    path: Path
    depth: np.ndarray
    color: np.ndarray | None
    intrinsics: CameraIntrinsics
    camera_pose: np.ndarray
    depth_units: str
    workspace: Workspace
    reference: np.ndarray
    prior_world: np.ndarray
    correct_next_world: np.ndarray
    meta: dict[str, Any]


def _need(data: dict[str, Any], key: str, where: Path) -> Any:
    if key not in data:
        raise PerceptionError(f"{where}: missing {key!r}")
    return data[key]


def load_scene(folder: str | Path) -> LabelledScene:
    """Read one scene folder; any missing or malformed part is a PerceptionError naming it."""
    folder = Path(folder)
    spec_path = folder / "scene.json"
    try:
        data = json.loads(spec_path.read_text())
    except FileNotFoundError:
        raise PerceptionError(f"{folder}: no scene.json (not a scene folder)") from None
    except json.JSONDecodeError as exc:
        raise PerceptionError(f"{spec_path}: not valid JSON ({exc})") from None
    if data.get("schema") != SCHEMA:
        raise PerceptionError(f"{spec_path}: schema must be {SCHEMA!r}, got {data.get('schema')!r}")
    k = _need(data, "intrinsics", spec_path)
    try:
        intrinsics = CameraIntrinsics(float(k["fx"]), float(k["fy"]), float(k["cx"]), float(k["cy"]), int(k["width"]), int(k["height"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise PerceptionError(f"{spec_path}: intrinsics need fx, fy, cx, cy, width, height ({exc})") from None
    pose = check_pose(np.array(_need(data, "camera_pose", spec_path), dtype=np.float64), f"{spec_path} camera_pose")
    ws = _need(data, "workspace", spec_path)
    try:
        workspace = Workspace(np.array(ws["bounds"], dtype=np.float64), float(ws["pixel_size"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise PerceptionError(f"{spec_path}: workspace needs bounds (3 x 2) and pixel_size ({exc})") from None
    if (folder / "depth.png").exists():
        depth = cv2.imread(str(folder / "depth.png"), cv2.IMREAD_UNCHANGED)
        if depth is None or depth.dtype != np.uint16:
            raise PerceptionError(f"{folder / 'depth.png'}: not a 16-bit depth PNG")
    elif (folder / "depth.npy").exists():
        depth = np.load(folder / "depth.npy", allow_pickle=False)
    else:
        raise PerceptionError(f"{folder}: no depth.png or depth.npy")
    color = None
    if (folder / "color.png").exists():
        bgr = cv2.imread(str(folder / "color.png"), cv2.IMREAD_COLOR)
        if bgr is None:
            raise PerceptionError(f"{folder / 'color.png'}: unreadable")
        color = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    target = _need(data, "target", spec_path)
    reference_path = folder / str(_need(target, "reference", spec_path))
    try:
        reference = np.load(reference_path, allow_pickle=False).astype(np.float32)
    except (FileNotFoundError, ValueError) as exc:
        raise PerceptionError(f"{reference_path}: the target reference could not be read ({exc})") from None
    prior = np.array(_need(target, "prior_world", spec_path), dtype=np.float64)
    correct = np.array(_need(data, "correct_next_world", spec_path), dtype=np.float64).reshape(-1, 2)
    if prior.shape != (2,) or not np.all(np.isfinite(prior)):
        raise PerceptionError(f"{spec_path}: target.prior_world must be [x, y] metres, got {target['prior_world']!r}")
    if len(correct) == 0:
        raise PerceptionError(f"{spec_path}: correct_next_world is empty (label at least one object)")
    return LabelledScene(folder, depth, color, intrinsics, pose, str(data.get("depth_units", "mm")), workspace, reference, prior, correct, data)


def observation_from_scene(scene: LabelledScene, segmenter: Segmenter | None = None, matcher: TargetMatcher | None = None) -> tuple[Observation, list[int]]:
    """The observation the real-robot path makes of a scene, and the indices of the masks the
    labels name (the right next removals). Raises PerceptionError when nothing is segmented or
    no label falls on a mask."""
    segmenter = segmenter or DepthSegmenter()
    matcher = matcher or TargetMatcher()
    fused = heightmap_from_rgbd(scene.depth, scene.intrinsics, scene.camera_pose, scene.workspace, scene.color, scene.depth_units)
    masks = segmenter.segment(fused.heightmap, fused.color if scene.color is not None else None)
    if len(masks) == 0:
        raise PerceptionError(f"{scene.path}: the segmenter found no object")
    ws = scene.workspace
    prior_row, prior_col = ws.world_to_pixel(scene.prior_world[None])[0]
    prior_px = (float(prior_row), float(prior_col))
    target = matcher.match(fused.heightmap, masks, scene.reference, prior_px)
    h, w = ws.shape
    cells = np.clip(ws.world_to_pixel(scene.correct_next_world), 0, [h - 1, w - 1])
    correct = sorted({int(i) for r, c in cells for i in np.flatnonzero(masks[:, r, c])})
    if not correct:
        raise PerceptionError(f"{scene.path}: no labelled point falls on a segmented object")
    obs = Observation(
        heightmap=fused.heightmap,
        masks=masks,
        target_reference=scene.reference,
        target_prior_px=prior_px,
        target_index=target,
        color=fused.color if scene.color is not None else None,
        pixel_size=ws.pixel_size,
        bounds=ws.bounds,
    )
    return obs, correct
