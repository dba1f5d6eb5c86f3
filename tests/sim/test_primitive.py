import pytest
import trimesh

from unveiler.core import GripperSpec, PushGrasp
from unveiler.sim.gripper import Gripper
from unveiler.sim.objects import model_from_mesh
from unveiler.sim.primitive import execute_push_grasp
from unveiler.sim.world import World

pytestmark = pytest.mark.sim
SPEC = GripperSpec()
CUBE = model_from_mesh("cube", trimesh.creation.box((0.03, 0.03, 0.04)))
TOWER = model_from_mesh("tower", trimesh.creation.box((0.04, 0.04, 0.10)))


@pytest.fixture
def world():
    w = World()
    yield w
    w.close()


def test_a_lone_object_is_retrieved(world):
    cube = world.add_object(CUBE, (0.05, 0.05, 0.021))
    world.settle()
    result = execute_push_grasp(world, Gripper(world), PushGrasp((-0.07, 0.05), 0.0, 0.06), SPEC)
    assert result.status == "grasped" and result.grasped == cube
    assert cube not in world.objects  # a held object leaves the scene


def test_descending_onto_an_object_is_a_collision(world):
    tower = world.add_object(TOWER, (0.0, 0.0, 0.051))
    world.settle()
    result = execute_push_grasp(world, Gripper(world), PushGrasp((0.0, 0.0), 0.0, 0.05), SPEC)
    assert result.status == "collision" and result.contact_bodies == (tower,)
    assert tower in world.objects


def test_two_objects_between_the_fingers_are_a_multi_object_grasp(world):
    a = world.add_object(CUBE, (0.0, 0.016, 0.021))
    b = world.add_object(CUBE, (0.0, -0.016, 0.021))
    world.settle()
    result = execute_push_grasp(world, Gripper(world), PushGrasp((-0.10, 0.0), 0.0, 0.09), SPEC)
    assert result.status == "multi" and set(result.lifted) == {a, b}
    assert {a, b} <= set(world.objects)


def test_an_empty_push_misses(world):
    world.add_object(CUBE, (0.05, 0.05, 0.021))
    world.settle()
    result = execute_push_grasp(world, Gripper(world), PushGrasp((-0.07, -0.10), 0.0, 0.06), SPEC)
    assert result.status == "missed" and result.moved == {}


def test_gripper_urdf_matches_the_shared_spec():
    import xml.etree.ElementTree as ET
    from importlib import resources

    root = ET.parse(str(resources.files("unveiler.assets") / "gripper.urdf")).getroot()
    palm = [float(v) for v in root.find("link[@name='palm']/collision/geometry/box").get("size").split()]
    finger = [float(v) for v in root.find("link[@name='left_finger']/collision/geometry/box").get("size").split()]
    limit = float(root.find("joint[@name='left_finger_joint']/limit").get("upper"))
    assert (palm[0], palm[1]) == (SPEC.palm_depth, SPEC.palm_width)
    assert finger == [SPEC.finger_width, SPEC.finger_thickness, SPEC.finger_length]
    assert 2 * limit >= SPEC.aperture_max


def test_saved_state_restores_exactly(world):
    a = world.add_object(CUBE, (0.0, 0.0, 0.021))
    b = world.add_object(CUBE, (0.02, 0.0, 0.08))  # falls onto a
    world.step(10)
    state = world.save_state()
    world.step(200)
    after = {k: v.copy() for k, v in world.positions().items()}
    world.restore_state(state)
    world.step(200)
    assert all((world.positions()[k] == after[k]).all() for k in (a, b))
    world.remove_object(b)
    with pytest.raises(Exception, match="objects changed"):
        world.restore_state(state)
