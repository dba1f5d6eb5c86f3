"""The floating parallel-jaw gripper, built from a :class:`~unveiler.core.geometry.GripperSpec`
and driven with bounded forces.

:func:`gripper_urdf` writes the URDF of a spec: the link and joint layout of
``assets/gripper.urdf`` (the compact gripper, whose numbers it reproduces), with the palm and
finger boxes, the finger offsets and the joint limits taken from the spec. :class:`Gripper`
loads it from :func:`gripper_urdf_path`, a file named by the SHA-256 of its text (pybullet
caches what it loads by file name, so a name must never be given to another geometry).

The palm hangs from a fixed constraint whose pivot we move (bounded by ``max_force``); the two
prismatic fingers are position-controlled with bounded force. Frame conventions are in the
URDF: local +x is the push direction, fingers close along local y, fingertips sit
``spec.finger_length`` below the URDF's palm origin (the palm's underside).

pybullet places, reports and constrains a base at its inertial frame, here the palm box's
centre, :data:`BASE_OFFSET` above the URDF origin: the "palm position" of :class:`Gripper`
(``teleport``, ``move_to``, ``palm_position``) is that centre, so the fingertips are
``BASE_OFFSET + spec.finger_length`` below it and the push-grasp primitive, which commands the
palm to ``grasp_height + finger_length``, runs the fingertips at ``grasp_height - BASE_OFFSET``
(5 mm for the compact gripper, as every compact result was measured) and the palm's underside
at ``grasp_height + finger_length - BASE_OFFSET``.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from dataclasses import fields
from pathlib import Path

import numpy as np
import pybullet

from unveiler.core.geometry import GripperSpec
from unveiler.core.records import write_text_atomic
from unveiler.sim.world import TIME_STEP, World

HOME = (0.0, 0.0, 1.0)
"""Where the gripper waits between steps: above the cameras, out of their view."""
JOINT_SLACK = 0.005
"""Metres each finger may open beyond half the spec's largest aperture (the URDF's joint limit)."""
PALM_HEIGHT = 0.02
"""The palm box's extent along z, metres (above the palm origin)."""
BASE_OFFSET = PALM_HEIGHT / 2
"""Metres from the URDF's palm origin up to the palm's centre of mass, the point pybullet moves
(module docstring)."""
PALM_MASS, FINGER_MASS = 0.5, 0.05
"""kg of the palm and of each finger, for every spec: the hand is carried by a constraint, so
its mass only has to be plausible."""
_COMPACT = GripperSpec()
_PALM_INERTIA = (0.001, 0.0002, 0.001)
_FINGER_INERTIA = (0.00002, 0.00002, 0.000005)
"""kg m^2 about x, y, z of the compact gripper's palm and fingers (the asset's values): another
spec's are these scaled as a box's moments scale with its extents."""


def joint_limit(spec: GripperSpec) -> float:
    """Largest distance, metres, of a finger's inner face from the centre line (the URDF's joint
    limit): half ``spec.aperture_max`` plus :data:`JOINT_SLACK` (0.055 m for the compact spec)."""
    return spec.aperture_max / 2 + JOINT_SLACK


def _number(value: float) -> str:
    """A URDF number: fixed point, no trailing zeros (``0.00002``, ``-0.03``, ``0``)."""
    text = f"{value:.10f}".rstrip("0").rstrip(".")
    return "0" if text in ("", "-0") else text


def _numbers(*values: float) -> str:
    return " ".join(_number(v) for v in values)


def _box_inertia(compact: tuple[float, float, float], size: tuple[float, float, float], compact_size: tuple[float, float, float]) -> tuple[float, ...]:
    """``compact`` (the moments of a box of ``compact_size``) scaled to a box of ``size`` of the
    same mass: each moment goes as the sum of the squared extents across its axis."""
    out = []
    for axis in range(3):
        others = [i for i in range(3) if i != axis]
        out.append(compact[axis] * sum(size[i] ** 2 for i in others) / sum(compact_size[i] ** 2 for i in others))
    return tuple(out)


def _link(name: str, origin: tuple[float, float, float], size: tuple[float, float, float], mass: float, inertia: tuple[float, ...], colour: str) -> str:
    ixx, iyy, izz = inertia
    xyz, box = _numbers(*origin), _numbers(*size)
    return f"""  <link name="{name}">
    <inertial>
      <origin xyz="{xyz}"/>
      <mass value="{_number(mass)}"/>
      <inertia ixx="{_number(ixx)}" ixy="0" ixz="0" iyy="{_number(iyy)}" iyz="0" izz="{_number(izz)}"/>
    </inertial>
    <visual>
      <origin xyz="{xyz}"/>
      <geometry><box size="{box}"/></geometry>
      {colour}
    </visual>
    <collision>
      <origin xyz="{xyz}"/>
      <geometry><box size="{box}"/></geometry>
    </collision>
  </link>
"""


def _joint(name: str, child: str, axis_y: int, upper: float) -> str:
    return f"""  <joint name="{name}" type="prismatic">
    <parent link="palm"/>
    <child link="{child}"/>
    <origin xyz="0 0 0"/>
    <axis xyz="0 {axis_y} 0"/>
    <limit lower="0.0" upper="{_number(upper)}" effort="40" velocity="0.2"/>
  </joint>
"""


def gripper_urdf(spec: GripperSpec) -> str:
    """The URDF text of the gripper with ``spec``'s dimensions (metres).

    Links: ``palm``, a box of ``palm_depth`` x ``palm_width`` x :data:`PALM_HEIGHT` above the
    palm origin; ``left_finger`` and ``right_finger``, boxes of ``finger_width`` x
    ``finger_thickness`` x ``finger_length`` hanging below it, each on a prismatic joint along
    the closing axis whose value is the distance of the finger's inner face from the centre line
    (0 to :func:`joint_limit`; the aperture is the sum of the two). Effort 40 N and velocity
    0.2 m/s are the joints' declared limits; :class:`Gripper` drives them with less."""
    palm = (spec.palm_depth, spec.palm_width, PALM_HEIGHT)
    finger = (spec.finger_width, spec.finger_thickness, spec.finger_length)
    compact_palm = (_COMPACT.palm_depth, _COMPACT.palm_width, PALM_HEIGHT)
    compact_finger = (_COMPACT.finger_width, _COMPACT.finger_thickness, _COMPACT.finger_length)
    finger_inertia = _box_inertia(_FINGER_INERTIA, finger, compact_finger)
    half_t, half_l = spec.finger_thickness / 2, spec.finger_length / 2
    limit = joint_limit(spec)
    header = (
        '<?xml version="1.0"?>\n'
        "<!-- Unveiler's floating parallel-jaw gripper, generated by unveiler.sim.gripper.gripper_urdf from\n"
        f"     GripperSpec({', '.join(f'{f.name}={_number(getattr(spec, f.name))}' for f in fields(spec))}).\n"
        "     Frame: origin at the palm's underside, centred; local +x is the push direction, local y the\n"
        "     closing axis, local -z points down the fingers. Each finger slides on a prismatic joint along\n"
        "     the closing axis; the joint value is the distance in metres from the centre line to the\n"
        "     finger's inner face, so the aperture is the sum of the two joint values. -->\n"
    )
    return (
        header
        + '<robot name="unveiler_parallel_gripper">\n'
        + _link(
            "palm",
            (0.0, 0.0, PALM_HEIGHT / 2),
            palm,
            PALM_MASS,
            _box_inertia(_PALM_INERTIA, palm, compact_palm),
            '<material name="grey"><color rgba="0.5 0.5 0.55 1"/></material>',
        )
        + _link("left_finger", (0.0, half_t, -half_l), finger, FINGER_MASS, finger_inertia, '<material name="dark"><color rgba="0.2 0.2 0.25 1"/></material>')
        + _link("right_finger", (0.0, -half_t, -half_l), finger, FINGER_MASS, finger_inertia, '<material name="dark"><color rgba="0.2 0.2 0.25 1"/></material>')
        + _joint("left_finger_joint", "left_finger", 1, limit)
        + _joint("right_finger_joint", "right_finger", -1, limit)
        + "</robot>\n"
    )


def gripper_urdf_path(spec: GripperSpec, folder: str | os.PathLike[str] | None = None) -> Path:
    """The URDF of ``spec`` as a file named ``<sha256 of its text>.urdf`` in ``folder`` (default:
    ``unveiler-grippers`` in the system's temporary folder), written (to a temporary file, then
    renamed) when it is not there with that text. Named by its content, a file is never given to
    another geometry and workers that write it at once write the same bytes."""
    text = gripper_urdf(spec)
    root = Path(folder) if folder is not None else Path(tempfile.gettempdir()) / "unveiler-grippers"
    path = root / f"{hashlib.sha256(text.encode('utf-8')).hexdigest()}.urdf"
    try:
        current = path.read_text(encoding="utf-8")
    except OSError:
        current = None
    if current != text:
        root.mkdir(parents=True, exist_ok=True)
        write_text_atomic(path, text)
    return path


class Gripper:
    """The gripper of ``spec`` (default the compact ``GripperSpec()``) in a :class:`World`.

    Args:
        world: the world that owns the client.
        spec: the dimensions the URDF is built from (:func:`gripper_urdf`).
        max_force: newtons the base constraint may apply.
        finger_force: newtons each finger motor may apply.
    """

    def __init__(self, world: World, spec: GripperSpec | None = None, max_force: float = 300.0, finger_force: float = 30.0) -> None:
        if spec is not None and not isinstance(spec, GripperSpec):
            raise TypeError(f"Gripper spec must be a GripperSpec or None, got {type(spec).__name__}")
        self.world = world
        self.client = world.client
        self.spec = spec or GripperSpec()
        self.joint_limit = joint_limit(self.spec)
        self.max_force = max_force
        self.finger_force = finger_force
        self.body = self.client.loadURDF(str(gripper_urdf_path(self.spec)), basePosition=HOME, useFixedBase=False)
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
        half = float(np.clip(aperture / 2, 0.0, self.joint_limit))
        for joint in self.fingers:
            self.client.resetJointState(self.body, joint, half)
        self.set_aperture(aperture)
        self.client.changeConstraint(self.constraint, self._target.tolist(), orientation, maxForce=self.max_force)

    def set_aperture(self, aperture: float) -> None:
        """Command the fingers to an aperture (metres); they move under bounded force."""
        half = float(np.clip(aperture / 2, 0.0, self.joint_limit))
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
