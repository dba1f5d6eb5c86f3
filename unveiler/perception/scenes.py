"""Labelled RGB-D scenes on disk, and the observation a real camera's frame gives.

A scene is a folder::

    scene.json      {"schema": "unveiler.scene/1", "intrinsics": {fx, fy, cx, cy, width, height},
                     "camera_pose": 4 x 4 camera-to-world (OpenCV axes, table top at z = 0),
                     "depth_units": "mm" | "m", "workspace": {"bounds": 3 x 2, "pixel_size": m},
                     "target": {"reference": "reference.npy", "prior_world": [x, y]},
                     "correct_next_world": [[x, y], ...], "note": "...",
                     optional: "camera_pose_exact": 4 x 4, "truth": {"labels": "truth_labels.npy",
                     "target_label": k | null, "correct_labels": [k, ...]}}
    depth.png       uint16 depth (16-bit PNG), or depth.npy (float metres)
    color.png       optional RGB image registered to the depth (stored as an ordinary PNG)
    reference.npy   (h, w) float32 top-down heights of the target alone at the workspace's pixel size
    truth_labels.npy  optional (H, W) int16 true visible instances in the heightmap frame

``correct_next_world`` holds one world point (metres) on each object that is a right next
removal (one point suffices: the object whose mask contains it is correct). A person labels a
real scene by clicking those objects; :mod:`unveiler.sim.export` writes simulated scenes in
the same format with the oracle's acceptable set.

The optional keys are for simulated scenes, whose right answers are known beyond the labels
(a real scene has neither; they load as None). ``camera_pose_exact`` is the camera's true pose
when ``camera_pose`` carries a calibration error (to try
:func:`~unveiler.perception.rgbd.calibrate_table` on). ``truth`` scores a segmenter and a
target matcher: its ``labels`` file, a file inside the folder, holds for each cell of the
workspace's heightmap (the workspace's shape, DESIGN section 3 layout) 0 where the camera sees
no object, 1..K for the K object instances it sees (each of at least 4 cells, what the
simulator's masks keep), -1 on cells of objects seen on fewer cells; ``target_label`` is the
target's instance (null when this camera does not see it) and ``correct_labels`` the instances
of the right next removals that the camera sees.

:func:`observation_from_scene` runs the real-robot path: the depth image to a heightmap, the
segmenter to masks, the target matcher to the target's index, the labels to mask indices.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path, PurePath, PureWindowsPath
from typing import Any

import cv2
import numpy as np

from unveiler.core.geometry import Workspace
from unveiler.core.types import Observation
from unveiler.perception.camera import CameraIntrinsics, PerceptionError, check_pose
from unveiler.perception.rgbd import heightmap_from_rgbd
from unveiler.perception.segmentation import Segmenter, make_segmenter, segment_fused
from unveiler.perception.target_matching import TargetMatcher, resolve_target

SCHEMA = "unveiler.scene/1"
TRUTH_LABELS = "truth_labels.npy"
"""File name of the true instance labels that exported scenes carry."""


@dataclass(frozen=True)
class SceneTruth:
    """The true visible instances of a simulated scene (module docstring).

    Attributes:
        labels: (H, W) int16 in the heightmap frame: 0 no object, 1..K instances, -1 cells of
            objects seen on too few cells.
        target_label: the target's instance in 1..K, or None when the camera does not see it.
        correct_labels: instances of the right next removals that the camera sees.
    """

    labels: np.ndarray
    target_label: int | None
    correct_labels: tuple[int, ...]

    @property
    def n_instances(self) -> int:
        return int(self.labels.max(initial=0))

    def masks(self) -> np.ndarray:
        """(K, H, W) bool, mask k - 1 for instance k (the order of ``target_index``)."""
        masks: np.ndarray = self.labels[None] == np.arange(1, self.n_instances + 1, dtype=self.labels.dtype)[:, None, None]
        return masks

    @property
    def target_index(self) -> int | None:
        """The target's row in :meth:`masks` (None when unseen)."""
        return None if self.target_label is None else self.target_label - 1


@dataclass(frozen=True)
class LabelledScene:
    """One scene folder, loaded and checked (module docstring for the fields); the optional
    ``camera_pose_exact`` and ``truth`` are None when the folder has none (a real scene)."""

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
    camera_pose_exact: np.ndarray | None = None
    truth: SceneTruth | None = None


DEPTH_UNITS = ("mm", "m")
_READ_ERRORS = (OSError, ValueError, EOFError, UnicodeError)
"""What numpy and json raise on a damaged file (a truncated .npy is an EOFError or a ValueError)."""


def _need(data: Any, key: str, where: Path, what: str = "scene.json") -> Any:
    if not isinstance(data, dict):
        raise PerceptionError(f"{where}: {what} must be a JSON object, got {type(data).__name__}")
    if key not in data:
        raise PerceptionError(f"{where}: missing {key!r}")
    return data[key]


def _floats(value: Any, where: Path, name: str) -> np.ndarray:
    """``value`` (from scene.json) as a finite float64 array, or PerceptionError naming ``name``."""
    try:
        array = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise PerceptionError(f"{where}: {name} must be numbers, got {value!r} ({exc})") from None
    if not np.all(np.isfinite(array)):
        raise PerceptionError(f"{where}: {name} must be finite, got {value!r}")
    return array


def _npy(path: Path, what: str) -> np.ndarray:
    """A 2-D real array from a .npy file (no pickles), or PerceptionError naming the file."""
    try:
        array = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise PerceptionError(f"{path}: {what} not found") from None
    except _READ_ERRORS as exc:
        raise PerceptionError(f"{path}: {what} could not be read ({type(exc).__name__}: {exc})") from None
    if not isinstance(array, np.ndarray) or array.dtype.kind not in "biuf" or array.ndim != 2 or array.size == 0:
        shape, dtype = getattr(array, "shape", None), getattr(array, "dtype", type(array).__name__)
        raise PerceptionError(f"{path}: {what} must be a non-empty 2-D array of real numbers, got shape {shape} dtype {dtype}")
    return array


def _inside(folder: Path, name: Any, where: Path, field: str) -> Path:
    """``folder / name`` for a relative file name that stays in ``folder`` (no absolute path, no
    ``..``, no link out of it); else PerceptionError naming ``field``."""
    if not isinstance(name, str) or not name.strip():
        raise PerceptionError(f"{where}: {field} must be a file name in the scene folder, got {name!r}")
    relative = PurePath(name)
    if relative.is_absolute() or PureWindowsPath(name).is_absolute() or ".." in relative.parts or ".." in PureWindowsPath(name).parts:
        raise PerceptionError(f"{where}: {field} must be a file name in the scene folder (relative, without '..'), got {name!r}")
    path = folder / relative
    if not path.resolve().is_relative_to(folder.resolve()):
        raise PerceptionError(f"{where}: {field} {name!r} leads out of the scene folder {folder} (a link)")
    return path


def load_scene(folder: str | Path) -> LabelledScene:
    """Read one scene folder; any missing or malformed part is a PerceptionError naming the file
    and the field (damaged JSON, .npy or PNG files, text that is not UTF-8, wrong types). The
    target reference and the truth labels must be files inside the folder: an absolute path or
    one with ``..`` is refused. The optional ``camera_pose_exact`` and ``truth`` load as None
    when absent."""
    folder = Path(folder)
    spec_path = folder / "scene.json"
    try:
        data = json.loads(spec_path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise PerceptionError(f"{folder}: no scene.json (not a scene folder)") from None
    except UnicodeDecodeError as exc:
        raise PerceptionError(f"{spec_path}: not UTF-8 text ({exc})") from None
    except json.JSONDecodeError as exc:
        raise PerceptionError(f"{spec_path}: not valid JSON ({exc})") from None
    except OSError as exc:
        raise PerceptionError(f"{spec_path}: could not be read ({exc})") from None
    if not isinstance(data, dict):
        raise PerceptionError(f"{spec_path}: must hold a JSON object, got {type(data).__name__}")
    if data.get("schema") != SCHEMA:
        raise PerceptionError(f"{spec_path}: schema must be {SCHEMA!r}, got {data.get('schema')!r}")
    k = _need(data, "intrinsics", spec_path)
    try:
        intrinsics = CameraIntrinsics(float(k["fx"]), float(k["fy"]), float(k["cx"]), float(k["cy"]), int(k["width"]), int(k["height"]))
    except (KeyError, TypeError, ValueError, OverflowError) as exc:
        raise PerceptionError(f"{spec_path}: intrinsics need fx, fy, cx, cy, width, height ({exc})") from None
    pose = check_pose(_floats(_need(data, "camera_pose", spec_path), spec_path, "camera_pose"), f"{spec_path} camera_pose")
    ws = _need(data, "workspace", spec_path)
    try:
        workspace = Workspace(np.array(ws["bounds"], dtype=np.float64), float(ws["pixel_size"]))
    except (KeyError, TypeError, ValueError, OverflowError) as exc:
        raise PerceptionError(f"{spec_path}: workspace needs bounds (3 x 2) and pixel_size ({exc})") from None
    depth_units = data.get("depth_units", "mm")
    if depth_units not in DEPTH_UNITS:
        raise PerceptionError(f"{spec_path}: depth_units must be one of {list(DEPTH_UNITS)}, got {depth_units!r}")
    if (folder / "depth.png").exists():
        depth = cv2.imread(str(folder / "depth.png"), cv2.IMREAD_UNCHANGED)
        if depth is None or depth.dtype != np.uint16 or depth.ndim != 2:
            raise PerceptionError(f"{folder / 'depth.png'}: not a 16-bit single-channel depth PNG")
    elif (folder / "depth.npy").exists():
        depth = _npy(folder / "depth.npy", "the depth image")
    else:
        raise PerceptionError(f"{folder}: no depth.png or depth.npy")
    color = None
    if (folder / "color.png").exists():
        bgr = cv2.imread(str(folder / "color.png"), cv2.IMREAD_COLOR)
        if bgr is None:
            raise PerceptionError(f"{folder / 'color.png'}: unreadable")
        color = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    target = _need(data, "target", spec_path)
    reference_path = _inside(folder, _need(target, "reference", spec_path, "target"), spec_path, "target.reference")
    reference = _npy(reference_path, "the target reference").astype(np.float32)
    prior = _floats(_need(target, "prior_world", spec_path, "target"), spec_path, "target.prior_world")
    correct = _floats(_need(data, "correct_next_world", spec_path), spec_path, "correct_next_world")
    if prior.shape != (2,):
        raise PerceptionError(f"{spec_path}: target.prior_world must be [x, y] metres, got {target['prior_world']!r}")
    if correct.size % 2 or (correct.size and correct.shape[-1] != 2):
        raise PerceptionError(f"{spec_path}: correct_next_world must be a list of [x, y] points in metres, got {data['correct_next_world']!r}")
    correct = correct.reshape(-1, 2)
    if len(correct) == 0:
        raise PerceptionError(f"{spec_path}: correct_next_world is empty (label at least one object)")
    exact = data.get("camera_pose_exact")
    if exact is not None:
        exact = check_pose(_floats(exact, spec_path, "camera_pose_exact"), f"{spec_path} camera_pose_exact")
    truth = _truth(data["truth"], folder, spec_path, workspace) if data.get("truth") is not None else None
    return LabelledScene(folder, depth, color, intrinsics, pose, str(depth_units), workspace, reference, prior, correct, data, exact, truth)


def _label(value: Any, where: Path, field: str, largest: int) -> int:
    """``value`` as an instance label in 1..``largest``, or PerceptionError naming ``field``."""
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= largest:
        raise PerceptionError(f"{where}: {field} must be an instance label in 1..{largest} of the truth labels, got {value!r}")
    return value


def _truth(spec: Any, folder: Path, where: Path, workspace: Workspace) -> SceneTruth:
    """The ``truth`` entry of scene.json and its label file, checked (module docstring)."""
    path = _inside(folder, _need(spec, "labels", where, "truth"), where, "truth.labels")
    labels = _npy(path, "the truth labels")
    if labels.dtype.kind not in "iu" or labels.shape != workspace.shape:
        raise PerceptionError(f"{path}: the truth labels must be integers of the workspace's shape {workspace.shape}, got {labels.shape} {labels.dtype}")
    if labels.min() < -1 or labels.max() > np.iinfo(np.int16).max:
        raise PerceptionError(f"{path}: the truth labels must be -1, 0 or instance labels 1..K, got values {labels.min()}..{labels.max()}")
    labels = labels.astype(np.int16)
    largest = int(labels.max(initial=0))
    missing = sorted(set(range(1, largest + 1)) - set(np.unique(labels).tolist()))
    if missing:
        raise PerceptionError(f"{path}: the truth labels must number the instances 1..{largest} without gaps; {missing} label no cell")
    target = spec.get("target_label")
    target = None if target is None else _label(target, where, "truth.target_label", largest)
    correct = spec.get("correct_labels", [])
    if not isinstance(correct, list):
        raise PerceptionError(f"{where}: truth.correct_labels must be a list of instance labels, got {correct!r}")
    return SceneTruth(labels, target, tuple(_label(k, where, "truth.correct_labels", largest) for k in correct))


def observation_from_scene(scene: LabelledScene, segmenter: Segmenter | None = None, matcher: TargetMatcher | None = None) -> tuple[Observation, list[int]]:
    """The observation the real-robot path makes of a scene (as :class:`~unveiler.planner.RGBDPlanner`
    makes it: the segmenter on the gap-filled heights, the target matched so that a split,
    merged or unsegmented target is one mask, the unknown cells kept), and the indices of the
    masks the labels name (the right next removals). Raises PerceptionError when nothing is
    segmented or no label falls on a mask."""
    segmenter = segmenter or make_segmenter()
    matcher = matcher or TargetMatcher(pixel_size=scene.workspace.pixel_size)
    fused = heightmap_from_rgbd(scene.depth, scene.intrinsics, scene.camera_pose, scene.workspace, scene.color, scene.depth_units)
    masks = segment_fused(segmenter, fused, with_color=scene.color is not None)
    if len(masks) == 0:
        raise PerceptionError(f"{scene.path}: the segmenter found no object")
    ws = scene.workspace
    prior_row, prior_col = ws.world_to_pixel(scene.prior_world[None])[0]
    prior_px = (float(prior_row), float(prior_col))
    heights = np.where(fused.unknown, np.float32(0.0), fused.filled)
    masks, target = resolve_target(matcher, heights, masks, scene.reference, prior_px)
    h, w = ws.shape
    cells = np.clip(ws.world_to_pixel(scene.correct_next_world), 0, [h - 1, w - 1])
    correct = sorted({int(i) for r, c in cells for i in np.flatnonzero(masks[:, r, c])})
    if not correct:
        raise PerceptionError(f"{scene.path}: no labelled point falls on a segmented object")
    obs = Observation(
        heightmap=fused.filled,
        masks=masks,
        target_reference=scene.reference,
        target_prior_px=prior_px,
        target_index=target,
        color=fused.color if scene.color is not None else None,
        pixel_size=ws.pixel_size,
        bounds=ws.bounds,
        unknown=fused.unknown,
    )
    return obs, correct
