"""The simulated gripper is built from its GripperSpec: the generated URDF (the compact one is the
shipped asset's), its content-named file, and the household gripper at work in the simulator."""

import xml.etree.ElementTree as ET
from importlib import resources

import pytest
import trimesh

from unveiler.core.geometry import GripperSpec, gripper_for
from unveiler.core.types import Outcome, PushGrasp
from unveiler.sim.gripper import BASE_OFFSET, Gripper, gripper_urdf, gripper_urdf_path, joint_limit
from unveiler.sim.objects import model_from_parts
from unveiler.sim.primitive import execute_push_grasp
from unveiler.sim.world import World

COMPACT, HOUSEHOLD = gripper_for("compact"), gripper_for("household")


def _canonical(root: ET.Element) -> list[tuple[str, tuple]]:
    """Every element's tag and attributes in document order, numbers read as floats."""
    out = []
    for element in root.iter():
        attributes = {}
        for key, value in element.attrib.items():
            try:
                attributes[key] = tuple(float(v) for v in value.split())
            except ValueError:
                attributes[key] = value
        out.append((element.tag, tuple(sorted(attributes.items()))))
    return out


def _sizes(urdf: str) -> dict[str, list[float]]:
    root = ET.fromstring(urdf)
    return {
        "palm": [float(v) for v in root.find("link[@name='palm']/collision/geometry/box").get("size").split()],
        "finger": [float(v) for v in root.find("link[@name='left_finger']/collision/geometry/box").get("size").split()],
        "finger_origin": [float(v) for v in root.find("link[@name='right_finger']/collision/origin").get("xyz").split()],
        "limit": [float(root.find(f"joint[@name='{j}']/limit").get("upper")) for j in ("left_finger_joint", "right_finger_joint")],
    }


def test_the_generated_compact_urdf_is_the_shipped_asset():
    asset = ET.parse(str(resources.files("unveiler.assets") / "gripper.urdf")).getroot()
    generated = ET.fromstring(gripper_urdf(GripperSpec()))
    assert _canonical(generated) == _canonical(asset)  # links, joints, every number (inertias too)
    assert joint_limit(COMPACT) == pytest.approx(0.055)


def test_the_household_urdf_has_the_household_dimensions():
    sizes = _sizes(gripper_urdf(HOUSEHOLD))
    assert sizes["palm"] == [0.035, 0.165, 0.02]
    assert sizes["finger"] == [0.025, 0.0125, 0.155]
    assert sizes["finger_origin"] == [0.0, -0.00625, -0.0775]  # the inner face on the joint's origin, hanging down
    assert sizes["limit"] == [0.065, 0.065] and 2 * 0.065 >= HOUSEHOLD.aperture_max
    compact = _sizes(gripper_urdf(COMPACT))
    assert all(h > c for h, c in zip(sizes["finger"], compact["finger"])) and sizes["palm"][1] > compact["palm"][1]


def test_a_spec_gets_one_file_named_by_its_content(tmp_path):
    first = gripper_urdf_path(HOUSEHOLD, tmp_path)
    assert first == gripper_urdf_path(HOUSEHOLD, tmp_path) and first.read_text() == gripper_urdf(HOUSEHOLD)
    other = gripper_urdf_path(COMPACT, tmp_path)
    assert other != first and other.parent == first.parent and len(first.stem) == 64
    first.write_text("damaged")  # a file that does not hold its name's content is written again
    assert gripper_urdf_path(HOUSEHOLD, tmp_path).read_text() == gripper_urdf(HOUSEHOLD)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([first.name, other.name])  # no temporary files left


@pytest.fixture
def world():
    w = World()
    yield w
    w.close()


@pytest.mark.sim
def test_the_simulated_fingers_are_the_specs(world):
    gripper = Gripper(world, HOUSEHOLD)
    assert gripper.spec == HOUSEHOLD
    gripper.teleport((0.0, 0.0, 0.5), 0.0, aperture=HOUSEHOLD.aperture_max)
    gripper.hold(60)
    assert gripper.aperture() == pytest.approx(HOUSEHOLD.aperture_max, abs=1e-3)
    lo, hi = world.client.getAABB(gripper.body, 0)  # the left finger
    assert hi[2] - lo[2] == pytest.approx(HOUSEHOLD.finger_length, abs=0.002)
    assert lo[2] == pytest.approx(0.5 - BASE_OFFSET - HOUSEHOLD.finger_length, abs=0.002)  # pybullet moves the palm by its centre of mass


@pytest.mark.sim
@pytest.mark.parametrize("extents", [(0.06, 0.09, 0.15), (0.05, 0.105, 0.20), (0.15, 0.05, 0.03)])
def test_the_household_gripper_lifts_a_1_kg_object(world, extents):
    # A carton 20 cm tall would meet the compact palm (7.5 cm up) during the push; a 10.5 cm side
    # exceeds the compact aperture. Friction 0.5, the household objects' lowest.
    model = model_from_parts("heavy", [trimesh.creation.box(extents)], 5000.0, (1.0, 1.0), 0.5)
    body = world.add_object(model, (0.0, 0.0, extents[2] / 2 + 0.001))
    world.settle()
    grasp = PushGrasp((-0.12, 0.0), 0.0, min(HOUSEHOLD.aperture_max, extents[1] + 0.015))
    result = execute_push_grasp(world, Gripper(world, HOUSEHOLD), grasp, HOUSEHOLD)
    assert model.mass == pytest.approx(1.0)
    assert result.status == "grasped" and result.grasped == body


@pytest.mark.sim
def test_the_primitive_refuses_a_gripper_of_another_spec(world):
    with pytest.raises(ValueError, match="not from the spec the push-grasp is executed with"):
        execute_push_grasp(world, Gripper(world, COMPACT), PushGrasp((0.0, 0.0), 0.0, 0.05), HOUSEHOLD)


@pytest.mark.sim
def test_a_household_gripper_env_runs_a_push_grasp_without_fault():
    from unveiler.core.policy_spec import PolicySpec
    from unveiler.sim.env import ClutterEnv
    from unveiler.sim.scenes import SceneSpec

    env = ClutterEnv(scene=SceneSpec((1, 1), "none", "household-seen"), gripper=HOUSEHOLD)
    try:
        assert env.gripper.spec == HOUSEHOLD and env.oracle.gripper == HOUSEHOLD
        assert env.action_space.high[3] == pytest.approx(HOUSEHOLD.aperture_max)
        _, info = env.reset(seed=3)
        assert env.gripper.spec == HOUSEHOLD  # rebuilt with the same spec on every reset
        policy = PolicySpec.parse("oracle+analytic").build(env)
        assert policy.executor.gripper == HOUSEHOLD  # the executor plans for the simulated hand
        decision = policy.act(info["observation"])
        assert decision.plan.is_valid and decision.plan.grasp.aperture > COMPACT.aperture_max - 0.05
        _, _, terminated, truncated, info = env.step(decision.plan.grasp)
        assert info["outcome"] is not Outcome.SIM_FAULT and "error" not in info
        assert info["outcome"] is Outcome.TARGET_RETRIEVED and terminated and not truncated
    finally:
        env.close()
