"""Where did the gripper touch when a push-grasp of an evaluation collided?

Replays each episode of an ``unveiler eval`` record file that has a collision, from its case
file, executing the recorded push-grasps in order (the simulator is deterministic on one
machine: a replayed step that does not give the recorded outcome stops that episode), and at
the episode's first collision prints pybullet's contact points between the gripper and the
object it touched while descending: the link (-1 palm, 0 / 1 fingers), the contact's height
and its offset from the palm's centre along the push and across it, in metres. A contact is
put down as ``inner`` when it lies within 2 mm of a finger's inner face (half the aperture
across), ``outer`` within 2 mm of its outer face, ``palm`` on the palm, else ``other``.

Usage (from the repository root, after ``make install``)::

    .venv/bin/python reports/execution-aware/tuning-inner-clearance/where_collisions_touch.py \\
        RECORDS.jsonl.gz CASES_FOLDER --gripper household
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import math

import numpy as np

from unveiler.core.geometry import gripper_for
from unveiler.core.types import Outcome, PushGrasp
from unveiler.sim.env import ClutterEnv
from unveiler.sim.gripper import Gripper

FACE_TOLERANCE = 0.002
"""Metres: a contact this close to a finger face is on that face."""


class ContactLog:
    """Wraps :meth:`Gripper.move_to` so that a descent that stops on a contact leaves its
    contact points here (each a dict of link, body, z, along, across in metres)."""

    def __init__(self) -> None:
        self.contacts: list[dict[str, float]] = []
        self._move_to = Gripper.move_to
        log = self

        def move_to(gripper: Gripper, goal, speed, abort_on_contact=False, ignore=frozenset()):
            touched = log._move_to(gripper, goal, speed, abort_on_contact, ignore)
            if abort_on_contact and touched:
                palm = np.asarray(gripper.palm_position())
                cos, sin = math.cos(gripper._yaw), math.sin(gripper._yaw)
                for point in gripper.client.getContactPoints(bodyA=gripper.body):
                    if point[2] in ignore:
                        continue
                    on_gripper = np.asarray(point[5])
                    dx, dy = on_gripper[:2] - palm[:2]
                    log.contacts.append(
                        {"link": point[3], "body": point[2], "z": float(on_gripper[2]), "along": dx * cos + dy * sin, "across": -dx * sin + dy * cos}
                    )
            return touched

        Gripper.move_to = move_to


def face(contact: dict[str, float], aperture: float, finger_thickness: float) -> str:
    """Which part of the gripper ``contact`` lies on (module docstring)."""
    if contact["link"] == -1:
        return "palm"
    across = abs(contact["across"])
    if abs(across - aperture / 2) < FACE_TOLERANCE:
        return "inner"
    if abs(across - aperture / 2 - finger_thickness) < FACE_TOLERANCE:
        return "outer"
    return "other"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("records", help="an evaluation's episodes/<policy>.jsonl.gz")
    parser.add_argument("cases", help="the case folder the evaluation played (condition folders inside)")
    parser.add_argument("--gripper", default="household", help="the gripper preset the evaluation used")
    args = parser.parse_args()
    records = [json.loads(line) for line in gzip.open(args.records, "rt", encoding="utf-8")]
    env = ClutterEnv(gripper=gripper_for(args.gripper))
    log = ContactLog()
    faces: collections.Counter[str] = collections.Counter()
    try:
        for record in records:
            steps = record["steps"]
            collided = [i for i, step in enumerate(steps) if step["outcome"] == Outcome.COLLISION.value]
            if not collided:
                continue
            info = record["info"]
            env.reset(options={"case": f"{args.cases}/{info['condition']}/{info['case']}"})
            for i, step in enumerate(steps[: collided[0] + 1]):
                g = step["plan"]["grasp"]
                log.contacts.clear()
                outcome = env.step(PushGrasp(tuple(g["position"]), g["angle"], g["aperture"], tuple(g["pixel"]), g["rotation_bin"]))[4]["outcome"]
                if outcome.value != step["outcome"]:
                    print(f"{info['condition']}/{info['case']}: step {i} replayed as {outcome.value}, recorded {step['outcome']}; left out")
                    break
                if i == collided[0] and log.contacts:
                    first = log.contacts[0]
                    where = face(first, g["aperture"], env.gripper_spec.finger_thickness)
                    faces[where] += 1
                    described = ", ".join(f"{k} {v:.4f}" if isinstance(v, float) else f"{k} {v}" for k, v in first.items())
                    print(f"{info['condition']}/{info['case']}: step {i}, aperture {g['aperture']:.4f} m: {where} ({described})")
    finally:
        env.close()
    print(f"first collisions of {sum(faces.values())} episodes by where they touched: {dict(faces.most_common())}")


if __name__ == "__main__":
    main()
