"""Simulated scenes written as labelled real-camera scenes (:mod:`unveiler.perception.scenes`),
through a camera model like a consumer RGB-D sensor's, so that the real-data path (one camera,
units, segmentation, target matching) runs on scenes whose right answer is known.

The camera (:class:`SensorModel`): one RGB-D camera at 640 x 480, fx = fy = 450 px (the
authors' intrinsics), by default top-down 0.5 m above the table centre; ``elevation``,
``azimuth`` and ``distance`` place it anywhere on a sphere about the table centre, looking at
it (an oblique view: elevation 30-75 degrees, 0.4-1.2 m). Its depth goes through:

- noise growing with the square of the distance, sigma = ``noise_at_1m`` * z^2 (the form
  structured-light and active-stereo sensors follow; 2 mm at 1 m gives 0.5 mm at 0.5 m);
- missing pixels: a random ``dropout`` share, plus ``edge_dropout`` of the pixels where the
  depth jumps by more than ``edge_jump`` to a neighbour (the flying pixels a stereo matcher
  leaves out at object edges); the farthest surface in view gives no measurement either (the
  renderer's far plane; top-down, the floor, all at one depth);
- quantisation to whole millimetres, written as a 16-bit PNG as a RealSense records it.

The pose written to scene.json can carry a calibration error (``pose_error_deg``,
``pose_error_m``: a rotation of exactly that angle about a random axis through the camera
centre and a shift of exactly that length in a random direction), the error a rough hand-eye
calibration leaves, for trying :func:`~unveiler.perception.rgbd.calibrate_table`; the exact
pose is kept beside it (``camera_pose_exact``).

Labels: the oracle's acceptable next removals, one world point on each (the cell of its
simulator mask farthest from the mask's edge; where this camera sees that cell on another
object, as an oblique camera can, the same point of the object's mask in this camera's view
instead), and the target's prior as a world point. Ground truth for scoring a segmenter: the
visible instances as this one camera sees them, in the heightmap frame (``truth_labels.npy``,
module :mod:`unveiler.perception.scenes` for the format): the simulator's segmentation
rendered by the same camera, back-projected with its noise-free depth through the exact pose.

Views (:func:`view_sensor`): ``top`` (today's camera), ``oblique`` (45 degrees, 0.8 m),
``oblique-E`` (elevation E degrees, 0.8 m), each with an optional ``-dM`` (distance M metres)
and ``-aA`` (azimuth A degrees), e.g. ``oblique-30-d1.0-a90``.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from unveiler.core.records import atomic_path, write_bytes_atomic, write_text_atomic
from unveiler.perception import CameraView, fuse_views
from unveiler.perception.scenes import SCHEMA, TRUTH_LABELS
from unveiler.perception.segmentation import height_jumps
from unveiler.sim.cameras import SimCamera
from unveiler.sim.observe import instance_labels

TOP_DISTANCE = 0.5
"""Metres from the table centre of the ``top`` view (today's exported camera)."""
OBLIQUE_ELEVATION, OBLIQUE_DISTANCE = 45.0, 0.8
"""Degrees and metres of the ``oblique`` view, and the distance of ``oblique-E``."""
_VIEW = re.compile(r"(?P<kind>top|oblique)(?:-(?P<elevation>\d+(?:\.\d+)?))?(?:-d(?P<distance>\d+(?:\.\d+)?))?(?:-a(?P<azimuth>\d+(?:\.\d+)?))?")
_FOLDER_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")


@dataclass(frozen=True)
class SensorModel:
    """The exported camera, its placement and its depth and pose errors (module docstring).

    Attributes:
        width, height: image size, pixels.
        focal: fx = fy, pixels (the principal point is the image centre).
        elevation: degrees above the table plane the camera looks down from (90 = top-down).
        azimuth: degrees, counter-clockwise about +z from +x: where the camera stands, seen from
            the table centre (no effect top-down).
        distance: metres from the table centre (the camera looks at it).
        noise_at_1m: depth noise sigma at 1 m, metres (it grows as z^2).
        dropout: share of pixels missing at random.
        edge_dropout: share of the pixels at a depth jump above ``edge_jump`` metres missing.
        pose_error_deg, pose_error_m: the calibration error of the pose written to scene.json:
            a rotation of this many degrees, a shift of this many metres (0 = the exact pose).
    """

    width: int = 640
    height: int = 480
    focal: float = 450.0
    elevation: float = 90.0
    azimuth: float = 0.0
    distance: float = TOP_DISTANCE
    noise_at_1m: float = 0.002
    dropout: float = 0.01
    edge_dropout: float = 0.3
    edge_jump: float = 0.01
    pose_error_deg: float = 0.0
    pose_error_m: float = 0.0

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"SensorModel.{name} must be a positive number of pixels, got {value!r}")
        numbers = ("focal", "elevation", "azimuth", "distance", "noise_at_1m", "dropout", "edge_dropout", "edge_jump", "pose_error_deg", "pose_error_m")
        for name in numbers:
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"SensorModel.{name} must be a finite number, got {getattr(self, name)!r}")
        if not 0 < self.elevation <= 90:
            raise ValueError(f"SensorModel.elevation must be degrees in (0, 90] (90 = top-down), got {self.elevation}")
        for name in ("focal", "distance", "edge_jump"):
            if not getattr(self, name) > 0:
                raise ValueError(f"SensorModel.{name} must be positive, got {getattr(self, name)}")
        for name in ("dropout", "edge_dropout"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"SensorModel.{name} must be a share in [0, 1], got {getattr(self, name)}")
        if self.noise_at_1m < 0 or self.pose_error_m < 0 or not 0 <= self.pose_error_deg <= 180:
            raise ValueError(
                f"SensorModel: noise_at_1m and pose_error_m must be >= 0 and pose_error_deg in [0, 180], "
                f"got {self.noise_at_1m}, {self.pose_error_m}, {self.pose_error_deg}"
            )

    def camera(self) -> SimCamera:
        """The camera at its exact pose, looking at the table centre."""
        if self.elevation == 90:  # looking_at, not orbit: the very pose of the first exports (orbit leaves 1e-17 m of cos(pi/2))
            return SimCamera.looking_at((0.0, 0.0, self.distance), width=self.width, height=self.height, focal=self.focal)
        return SimCamera.orbit(
            math.radians(self.elevation), math.radians(self.azimuth), self.distance, (0.0, 0.0, 0.0), width=self.width, height=self.height, focal=self.focal
        )

    def reported_pose(self, pose: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(4, 4) the pose a calibration with this sensor's error reports for the exact ``pose``:
        rotated by ``pose_error_deg`` about a random axis through the camera centre, shifted by
        ``pose_error_m`` in a random direction (a copy of ``pose`` when both are 0)."""
        out = np.array(pose, dtype=np.float64)
        if self.pose_error_deg == 0 and self.pose_error_m == 0:
            return out
        axis, shift = rng.normal(size=3), rng.normal(size=3)
        rotation, _ = cv2.Rodrigues(axis / np.linalg.norm(axis) * math.radians(self.pose_error_deg))
        out[:3, :3] = rotation @ out[:3, :3]
        out[:3, 3] += shift / np.linalg.norm(shift) * self.pose_error_m
        return out

    def corrupt(self, depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(H, W) float metres (0 = missing) -> (H, W) uint16 millimetres with the sensor's errors."""
        valid = depth > 0
        noisy = depth + rng.normal(0.0, 1.0, depth.shape) * self.noise_at_1m * depth**2
        jump = height_jumps(depth)
        missing = (rng.random(depth.shape) < self.dropout) | ((jump > self.edge_jump) & (rng.random(depth.shape) < self.edge_dropout))
        millimetres = np.rint(np.where(valid & ~missing, noisy, 0.0) * 1000.0)
        return np.clip(millimetres, 0, np.iinfo(np.uint16).max).astype(np.uint16)


def view_sensor(view: str, base: SensorModel | None = None) -> SensorModel:
    """``base`` (default :class:`SensorModel`) placed as the named view (module docstring):
    ``top``, ``oblique`` or ``oblique-E``, with optional ``-dM`` and ``-aA``. ValueError for
    another text, naming the forms."""
    base = base or SensorModel()
    found = _VIEW.fullmatch(view) if isinstance(view, str) else None
    if found is None or (found["kind"] == "top" and found["elevation"] is not None):
        raise ValueError(
            f"view {view!r} is not one of: top, oblique (45 degrees, 0.8 m), oblique-E (elevation E degrees), each with an optional "
            "-dM (distance M metres) and -aA (azimuth A degrees), e.g. top-d0.6, oblique-30-d1.0-a90"
        )
    top = found["kind"] == "top"
    elevation = 90.0 if top else float(found["elevation"] or OBLIQUE_ELEVATION)
    distance = float(found["distance"]) if found["distance"] else (TOP_DISTANCE if top else OBLIQUE_DISTANCE)
    azimuth = float(found["azimuth"]) if found["azimuth"] else base.azimuth
    return replace(base, elevation=elevation, distance=distance, azimuth=azimuth)


def _inner_point(mask: np.ndarray) -> tuple[int, int]:
    """(row, col) of the mask cell farthest from its edge."""
    distance = cv2.distanceTransform(np.pad(mask, 1).astype(np.uint8), cv2.DIST_L2, 3)[1:-1, 1:-1]
    r, c = np.unravel_index(int(np.argmax(distance)), mask.shape)
    return int(r), int(c)


def _write_png(path: Path, image: np.ndarray) -> None:
    ok, encoded = cv2.imencode(".png", image)
    if not ok:
        raise RuntimeError(f"could not encode {path}")
    write_bytes_atomic(path, encoded.tobytes())


def _write_scene(env: Any, info: dict[str, Any], case: Path, folder: Path, view: str | None, sensor: SensorModel, seed: int, k: int) -> None:
    """One scene folder of the env's current state seen by ``sensor`` (module docstring); the
    depth noise of case ``k`` comes from stream (``seed``, k), its pose error from (``seed``, k, 1)."""

    obs = info["observation"]
    ws = env.workspace
    camera = sensor.camera()
    depth, color, segmentation = camera.render(env.world)
    depth = np.where(depth < 0.999 * depth.max(), depth, 0.0).astype(np.float32)
    millimetres = sensor.corrupt(depth.astype(np.float64), np.random.default_rng([seed, k]))
    pose = sensor.reported_pose(camera.pose, np.random.default_rng([seed, k, 1]))

    # The truth: what this camera sees of each object, through the exact pose and the noise-free depth.
    objects = list(env.world.objects)
    labels = np.where(np.isin(segmentation, objects), segmentation, -1).astype(np.int32)
    fused = fuse_views([CameraView(depth, camera.intrinsics, camera.pose, labels=labels)], ws)
    truth = instance_labels(fused)
    bodies = [int(fused.labels[truth == label][0]) for label in range(1, int(truth.max()) + 1)]
    label_of = {body: label + 1 for label, body in enumerate(bodies)}

    correct, correct_labels = [], []
    mask_bodies = env.mask_bodies()
    for i in info["acceptable"]:
        cell = _inner_point(obs.masks[i])
        group = [b for b in mask_bodies[i] if b in label_of]
        if group and int(fused.labels[cell]) not in mask_bodies[i]:
            cell = _inner_point(truth == label_of[group[0]])
        correct.append(ws.pixel_to_world(cell).tolist())
        correct_labels += [label_of[b] for b in group if label_of[b] not in correct_labels]
    prior = ws.pixel_to_world(obs.target_prior_px).tolist()

    folder.mkdir(parents=True, exist_ok=True)
    _write_png(folder / "depth.png", millimetres)
    _write_png(folder / "color.png", cv2.cvtColor(color, cv2.COLOR_RGB2BGR))
    with atomic_path(folder / "reference.npy") as tmp, open(tmp, "wb") as handle:
        np.save(handle, obs.target_reference.astype(np.float32))
    with atomic_path(folder / TRUTH_LABELS) as tmp, open(tmp, "wb") as handle:
        np.save(handle, truth)
    intrinsics = camera.intrinsics
    spec = {
        "schema": SCHEMA,
        "intrinsics": {
            "fx": intrinsics.fx,
            "fy": intrinsics.fy,
            "cx": intrinsics.cx,
            "cy": intrinsics.cy,
            "width": intrinsics.width,
            "height": intrinsics.height,
        },
        "camera_pose": pose.tolist(),
        "depth_units": "mm",
        "workspace": {"bounds": ws.bounds.tolist(), "pixel_size": ws.pixel_size},
        "target": {"reference": "reference.npy", "prior_world": prior},
        "correct_next_world": correct,
        "note": f"exported from {Path(case).name}{f' as view {view}' if view else ''}: the oracle's acceptable next removals; sensor {asdict(sensor)}",
        "condition": Path(case).parent.name,  # the grid cell of a shipped case (its folder), for reports by occlusion
        "visible_objects_simulator": int(obs.n_objects),
        "target_visible_simulator": obs.target_index is not None,
        "view": {"name": view, "elevation_deg": sensor.elevation, "azimuth_deg": sensor.azimuth, "distance_m": sensor.distance},
        "camera_pose_exact": camera.pose.tolist(),
        "pose_error": {"degrees": sensor.pose_error_deg, "metres": sensor.pose_error_m},
        "truth": {
            "labels": TRUTH_LABELS,
            "target_label": label_of.get(env.target_body),
            "correct_labels": correct_labels,
        },
    }
    write_text_atomic(folder / "scene.json", json.dumps(spec, indent=1))


def export_scenes(
    cases: Sequence[Path], out: str | Path, sensor: SensorModel | None = None, seed: int = 0, views: Mapping[str, SensorModel] | None = None
) -> list[Path]:
    """Write one scene folder per case file (its first state) under ``out``, seen by ``sensor``
    (default :class:`SensorModel`: top-down); with ``views`` (folder name -> sensor, e.g. from
    :func:`view_sensor`), one folder per view and case, ``out/<view>/<case>``, all views of a
    case rendered from the same state. Returns the folders, case after case. A folder that
    already has its scene.json is kept (a rerun resumes). A case whose first state has no
    acceptable next removal (the oracle finds no object it may take first, e.g. every one over
    a hidden target held down by another) is left out: a scene needs one to be scored."""
    from unveiler.sim.env import ClutterEnv

    if views is not None and sensor is not None:
        raise ValueError("export_scenes: give sensor or views, not both")
    if views is not None:
        if not views:
            raise ValueError("export_scenes: views is empty (give at least one view, or none for one top-down camera)")
        bad = [name for name in views if not isinstance(name, str) or not _FOLDER_NAME.fullmatch(name)]
        if bad:
            raise ValueError(f"export_scenes: view names must be plain folder names (letters, digits, '.', '_', '-'), got {bad!r}")
    sensors: dict[str | None, SensorModel] = {None: sensor or SensorModel()} if views is None else {name: model for name, model in views.items()}
    out = Path(out)
    env = ClutterEnv()
    written: list[Path] = []
    try:
        for k, case in enumerate(cases):
            folders = {view: (out / view if view else out) / Path(case).stem for view in sensors}
            missing = [view for view, folder in folders.items() if not (folder / "scene.json").exists()]
            if not missing:
                written += folders.values()
                continue
            _, info = env.reset(options={"case": case})
            if not info["acceptable"]:
                continue
            written += folders.values()
            for view in missing:
                _write_scene(env, info, Path(case), folders[view], view, sensors[view], seed, k)
    finally:
        env.close()
    return written
