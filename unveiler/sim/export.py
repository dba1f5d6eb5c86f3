"""Simulated scenes written as labelled real-camera scenes (:mod:`unveiler.perception.scenes`),
through a camera model like a consumer RGB-D sensor's, so that the real-data path (one camera,
units, segmentation, target matching) runs on scenes whose right answer is known.

The camera (:class:`SensorModel`): one top-down RGB-D camera at 640 x 480, fx = fy = 450 px
(the authors' intrinsics) 0.5 m above the table centre. Its depth goes through:

- noise growing with the square of the distance, sigma = ``noise_at_1m`` * z^2 (the form
  structured-light and active-stereo sensors follow; 2 mm at 1 m gives 0.5 mm at 0.5 m);
- missing pixels: a random ``dropout`` share, plus ``edge_dropout`` of the pixels where the
  depth jumps by more than ``edge_jump`` to a neighbour (the flying pixels a stereo matcher
  leaves out at object edges);
- quantisation to whole millimetres, written as a 16-bit PNG as a RealSense records it.

Labels: the oracle's acceptable next removals, one world point on each (the cell of its
simulator mask farthest from the mask's edge), and the target's prior as a world point.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from unveiler.core.records import atomic_path, write_bytes_atomic, write_text_atomic
from unveiler.perception.scenes import SCHEMA
from unveiler.perception.segmentation import height_jumps
from unveiler.sim.cameras import SimCamera


@dataclass(frozen=True)
class SensorModel:
    """The exported camera and its depth errors (module docstring); lengths in metres."""

    width: int = 640
    height: int = 480
    focal: float = 450.0
    eye_height: float = 0.5
    noise_at_1m: float = 0.002
    dropout: float = 0.01
    edge_dropout: float = 0.3
    edge_jump: float = 0.01

    def camera(self) -> SimCamera:
        return SimCamera.looking_at((0.0, 0.0, self.eye_height), width=self.width, height=self.height, focal=self.focal)

    def corrupt(self, depth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(H, W) float metres (0 = missing) -> (H, W) uint16 millimetres with the sensor's errors."""
        valid = depth > 0
        noisy = depth + rng.normal(0.0, 1.0, depth.shape) * self.noise_at_1m * depth**2
        jump = height_jumps(depth)
        missing = (rng.random(depth.shape) < self.dropout) | ((jump > self.edge_jump) & (rng.random(depth.shape) < self.edge_dropout))
        millimetres = np.rint(np.where(valid & ~missing, noisy, 0.0) * 1000.0)
        return np.clip(millimetres, 0, np.iinfo(np.uint16).max).astype(np.uint16)


def _inner_point(mask: np.ndarray) -> tuple[int, int]:
    """(row, col) of the mask cell farthest from its edge."""
    distance = cv2.distanceTransform(np.pad(mask, 1).astype(np.uint8), cv2.DIST_L2, 3)[1:-1, 1:-1]
    r, c = np.unravel_index(int(np.argmax(distance)), mask.shape)
    return int(r), int(c)


def export_scenes(cases: Sequence[Path], out: str | Path, sensor: SensorModel | None = None, seed: int = 0) -> list[Path]:
    """Write one scene folder per case file (its first state) under ``out``; returns the folders.
    A folder that already has its scene.json is kept (a rerun resumes)."""
    from unveiler.sim.env import ClutterEnv

    sensor = sensor or SensorModel()
    camera = sensor.camera()
    out = Path(out)
    env = ClutterEnv()
    written = []
    try:
        for k, case in enumerate(cases):
            folder = out / Path(case).stem
            written.append(folder)
            if (folder / "scene.json").exists():
                continue
            _, info = env.reset(options={"case": case})
            obs = info["observation"]
            ws = env.workspace
            depth, color, _ = camera.render(env.world)
            depth = np.where(depth < 0.999 * depth.max(), depth, 0.0)  # the far plane: no measurement
            millimetres = sensor.corrupt(depth.astype(np.float64), np.random.default_rng([seed, k]))
            correct = [ws.pixel_to_world(_inner_point(obs.masks[i])).tolist() for i in info["acceptable"]]
            prior = ws.pixel_to_world(obs.target_prior_px).tolist()
            folder.mkdir(parents=True, exist_ok=True)
            for name, image in (("depth.png", millimetres), ("color.png", cv2.cvtColor(color, cv2.COLOR_RGB2BGR))):
                ok, encoded = cv2.imencode(".png", image)
                if not ok:
                    raise RuntimeError(f"could not encode {folder / name}")
                write_bytes_atomic(folder / name, encoded.tobytes())
            with atomic_path(folder / "reference.npy") as tmp, open(tmp, "wb") as handle:
                np.save(handle, obs.target_reference.astype(np.float32))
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
                "camera_pose": camera.pose.tolist(),
                "depth_units": "mm",
                "workspace": {"bounds": ws.bounds.tolist(), "pixel_size": ws.pixel_size},
                "target": {"reference": "reference.npy", "prior_world": prior},
                "correct_next_world": correct,
                "note": f"exported from {Path(case).name}: the oracle's acceptable next removals; sensor {asdict(sensor)}",
                "visible_objects_simulator": int(obs.n_objects),
                "target_visible_simulator": obs.target_index is not None,
            }
            write_text_atomic(folder / "scene.json", json.dumps(spec, indent=1))
    finally:
        env.close()
    return written
