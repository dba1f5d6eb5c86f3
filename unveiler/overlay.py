"""Pictures of a decision: the heightmap, the object masks, the target (red), the chosen object
(green) with each object's selection probability, and the push-grasp (arrow and fingers)."""

from __future__ import annotations

import math
import os
from pathlib import Path

import cv2
import numpy as np

from unveiler.core.geometry import GripperSpec
from unveiler.core.records import write_bytes_atomic
from unveiler.core.types import Decision, Observation
from unveiler.perception.masks import mask_centroids

RED, GREEN, WHITE, YELLOW = (0, 0, 255), (0, 200, 0), (255, 255, 255), (0, 220, 255)  # BGR for OpenCV


def decision_overlay(obs: Observation, decision: Decision, scale: int = 6, gripper: GripperSpec | None = None) -> np.ndarray:
    """(H * scale, W * scale, 3) uint8 BGR image of ``decision`` on ``obs``."""
    gripper = gripper or GripperSpec()
    peak = max(float(obs.heightmap.max()), 1e-6)
    gray = (255 * np.clip(obs.heightmap / peak, 0, 1)).astype(np.uint8)
    image = cv2.resize(cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR), None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    chosen = decision.selection.index
    for i, mask in enumerate(obs.masks):
        big = cv2.resize(mask.astype(np.uint8), None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
        contours, _ = cv2.findContours(big, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        colour = RED if i == obs.target_index else GREEN if i == chosen else YELLOW
        cv2.drawContours(image, contours, -1, colour, 3 if colour != YELLOW else 1)
    for i, (r, c) in enumerate(mask_centroids(obs.masks)):
        text = f"{i}:{decision.selection.probs[i]:.2f}"
        origin = (int((c + 0.5) * scale) - 18, int((r + 0.5) * scale) + 4)
        cv2.putText(image, text, origin, cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 3, cv2.LINE_AA)  # dark halo: readable on any height
        cv2.putText(image, text, origin, cv2.FONT_HERSHEY_SIMPLEX, 0.4, WHITE, 1, cv2.LINE_AA)
    if obs.target_index is None:
        r, c = obs.target_prior_px
        cv2.drawMarker(image, (int((c + 0.5) * scale), int((r + 0.5) * scale)), RED, cv2.MARKER_TILTED_CROSS, 14, 2)
    grasp = decision.plan.grasp
    if grasp is not None:
        start = obs.workspace.world_to_pixel(grasp.position)
        to_image = scale / obs.pixel_size  # metres -> overlay pixels
        sx, sy = (start[1] + 0.5) * scale, (start[0] + 0.5) * scale
        dx, dy = math.cos(grasp.angle), -math.sin(grasp.angle)  # world direction in image axes (rows grow toward -y)
        length = gripper.push_distance * to_image
        cv2.arrowedLine(image, (int(sx), int(sy)), (int(sx + dx * length), int(sy + dy * length)), GREEN, 2, tipLength=0.15)
        half = grasp.aperture / 2 * to_image
        for side in (-1, 1):
            ox, oy = -dy * half * side, dx * half * side
            cv2.line(image, (int(sx + ox), int(sy + oy)), (int(sx + ox + dx * length), int(sy + oy + dy * length)), (255, 120, 0), 1)
    return image


def write_overlay(path: str | os.PathLike[str], obs: Observation, decision: Decision, scale: int = 6, gripper: GripperSpec | None = None) -> Path:
    """Write :func:`decision_overlay` of ``decision`` on ``obs`` as a PNG at ``path`` (atomically,
    creating the folder); returns the path."""
    ok, encoded = cv2.imencode(".png", decision_overlay(obs, decision, scale, gripper))
    if not ok:
        raise RuntimeError(f"could not encode the overlay PNG for {path}")
    return write_bytes_atomic(path, encoded.tobytes())
