"""The floating parallel-jaw gripper (``assets/gripper.urdf``), driven with bounded forces.

The palm hangs from a fixed constraint whose pivot we move (bounded by ``max_force``); the two
prismatic fingers are position-controlled with bounded force. Frame conventions are in the
URDF: local +x is the push direction, fingers close along local y, fingertips sit
``FINGER_LENGTH`` below the palm origin.
"""

from __future__ import annotations

from importlib import resources

import numpy as np
import pybullet

from unveiler.core.geometry import GripperSpec
from unveiler.sim.world import TIME_STEP, World

FINGER_LENGTH = GripperSpec().finger_length
"""Fingertip depth below the palm origin, metres (the URDF's, checked by a test against GripperSpec)."""
JOINT_LIMIT = 0.055
"""Largest inner-face distance from the centre line per finger, metres (URDF): aperture <= 0.11 m."""
HOME = (0.0, 0.0, 1.0)
"""Where the gripper waits between steps: above the cameras, out of their view."""


class Gripper:
    """The gripper in a :class:`World`.

    Args:
        world: the world that owns the client.
        max_force: newtons the base constraint may apply.
        finger_force: newtons each finger motor may apply.
    """

    def __init__(self, world: World, max_force: float = 300.0, finger_force: float = 30.0) -> None:
        self.world = world
        self.client = world.client
        self.max_force = max_force
        self.finger_force = finger_force
        urdf = resources.files("unveiler.assets") / "gripper.urdf"
        with resources.as_file(urdf) as path:
            self.body = self.client.loadURDF(str(path), basePosition=HOME, useFixedBase=False)
        self.fingers = (0, 1)
        self.constraint = self.client.createConstraint(self.body, -1, -1, -1, pybullet.JOINT_FIXED, [0, 0, 0], [0, 0, 0], HOME)
        for link in (-1, *self.fingers):
            self.client.changeDynamics(self.body, link, lateralFriction=1.0, spinningFriction=0.002)
        self._target = np.array(HOME, dtype=np.float64)
        self._yaw = 0.0
        self.teleport(HOME, 0.0, aperture=0.05)

    # -- state ---------------------------------------------------------------------------------

    def palm_position(self) -> np.ndarray:
        return np.asarray(self.client.getBasePositionAndOrientation(self.body)[0])

    def aperture(self) -> float:
        """Current gap between the inner finger faces, metres."""
        return float(sum(self.client.getJointState(self.body, j)[0] for j in self.fingers))

    def touching(self) -> set[int]:
        """Bodies in contact with any gripper link."""
        return {c[2] for c in self.client.getContactPoints(bodyA=self.body)}

    def touching_finger(self, finger: int) -> set[int]:
        return {c[2] for c in self.client.getContactPoints(bodyA=self.body, linkIndexA=finger)}

    # -- commands ------------------------------------------------------------------------------

    def _orientation(self, yaw: float) -> list[float]:
        return list(self.client.getQuaternionFromEuler([0.0, 0.0, float(yaw)]))

    def teleport(self, palm_position, yaw: float, aperture: float) -> None:
        """Place the gripper instantly (only where nothing is in the way) with the given aperture."""
        self._target = np.asarray(palm_position, dtype=np.float64)
        self._yaw = float(yaw)
        orientation = self._orientation(yaw)
        self.client.resetBasePositionAndOrientation(self.body, self._target.tolist(), orientation)
        self.client.resetBaseVelocity(self.body, [0, 0, 0], [0, 0, 0])
        half = float(np.clip(aperture / 2, 0.0, JOINT_LIMIT))
        for joint in self.fingers:
            self.client.resetJointState(self.body, joint, half)
        self.set_aperture(aperture)
        self.client.changeConstraint(self.constraint, self._target.tolist(), orientation, maxForce=self.max_force)

    def set_aperture(self, aperture: float) -> None:
        """Command the fingers to an aperture (metres); they move under bounded force."""
        half = float(np.clip(aperture / 2, 0.0, JOINT_LIMIT))
        self.client.setJointMotorControlArray(
            self.body, list(self.fingers), pybullet.POSITION_CONTROL, targetPositions=[half, half], forces=[self.finger_force] * 2
        )

    def move_to(self, palm_position, speed: float, abort_on_contact: bool = False, ignore: frozenset[int] | set[int] = frozenset()) -> set[int]:
        """Move the palm in a straight line at ``speed`` m/s, stepping the world.

        Returns the bodies touched on the way (other than ``ignore``); with
        ``abort_on_contact`` it stops at the first such contact.
        """
        goal = np.asarray(palm_position, dtype=np.float64)
        start = self._target.copy()
        distance = float(np.linalg.norm(goal - start))
        steps = max(1, int(np.ceil(distance / (speed * TIME_STEP))))
        orientation = self._orientation(self._yaw)
        touched: set[int] = set()
        for i in range(1, steps + 1):
            self._target = start + (goal - start) * (i / steps)
            self.client.changeConstraint(self.constraint, self._target.tolist(), orientation, maxForce=self.max_force)
            self.world.step()
            hits = self.touching() - set(ignore)
            if hits:
                touched |= hits
                if abort_on_contact:
                    break
        return touched

    def hold(self, steps: int) -> None:
        """Keep the current targets for ``steps`` physics steps."""
        self.world.step(steps)

    def go_home(self) -> None:
        self.teleport(HOME, 0.0, aperture=0.05)
