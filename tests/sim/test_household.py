"""The household object library and the settling scene generator (issue 18)."""

import numpy as np
import pytest

from unveiler.eval.cases import shipped_cases
from unveiler.sim.household import (
    FAMILIES,
    FRICTION_RANGE,
    MASS_RANGE,
    PER_FAMILY,
    UNSEEN_FAMILIES,
    household_model,
    household_model_by_name,
    household_set,
    household_split,
)
from unveiler.sim.objects import ObjectSetError, footprint_radius, library_model
from unveiler.sim.oracle import Oracle
from unveiler.sim.scenes import SceneCase, SceneSpec, generate_scene, instantiate, model_by_name
from unveiler.sim.world import World


def test_every_family_is_at_household_scale():
    """5-20 cm across, at most 25 cm tall, 0.05-1.5 kg, friction in its documented range."""
    for family in FAMILIES:
        for index in range(0, PER_FAMILY, 7):
            model = household_model(family, index)
            across, tall = float(max(model.extents[:2])), float(model.extents[2])
            assert 0.05 <= across <= 0.20, (model.name, across)
            assert 0.025 <= tall <= 0.25, (model.name, tall)
            assert MASS_RANGE[0] <= model.mass <= MASS_RANGE[1]
            assert FRICTION_RANGE[0] <= model.friction <= FRICTION_RANGE[1]
            assert np.all(model.inertia > 0)
            assert np.allclose(model.inertia_rotation.T @ model.inertia_rotation, np.eye(3), atol=1e-9)


def test_models_are_pure_functions_of_family_and_index():
    household_model.cache_clear()
    first = household_model("mug", 3)
    household_model.cache_clear()
    again = household_model("mug", 3)
    assert first is not again
    assert np.array_equal(first.vertices, again.vertices) and first.mass == again.mass and first.friction == again.friction
    assert all(np.array_equal(a, b) for a, b in zip(first.parts, again.parts))
    assert household_model_by_name("household/mug/3") is again is model_by_name("household/mug/3")


def test_concave_families_are_unions_of_parts_centred_on_their_mass():
    for family in ("bowl", "cup", "mug", "bottle", "tool"):
        model = household_model(family, 0)
        assert len(model.parts) >= 2, family
        every_part = np.vstack(model.parts)
        assert np.allclose(every_part.min(axis=0), model.vertices.min(axis=0)) and np.allclose(every_part.max(axis=0), model.vertices.max(axis=0))
    assert household_model("can", 0).parts == () and household_model("carton", 0).parts == ()


def test_split_holds_out_whole_families_and_instances():
    seen, unseen, everything = household_set("seen"), household_set("unseen"), household_set("all")
    assert not set(seen.names) & set(unseen.names)
    assert set(seen.names) | set(unseen.names) == set(everything.names)
    assert len(everything) == len(FAMILIES) * PER_FAMILY
    families_seen = {n.split("/")[1] for n in seen.names}
    assert families_seen == set(FAMILIES) - UNSEEN_FAMILIES
    assert {f"household/{f}/{i}" for f in UNSEEN_FAMILIES for i in range(PER_FAMILY)} <= set(unseen.names)
    assert "household/can/4" in unseen.names and "household/can/3" in seen.names
    assert household_split("bottle", 0) == "unseen" and household_split("carton", 9) == "unseen" and household_split("carton", 8) == "seen"
    assert SceneSpec(object_set="household-seen").resolve_set().names == seen.names


@pytest.mark.parametrize("name", ["household/mug", "household/vase/1", "household/can/50", "household/can/x"])
def test_unknown_household_names_are_refused_by_name(name):
    with pytest.raises(ObjectSetError, match="household"):
        model_by_name(name)


@pytest.mark.sim
def test_a_cup_is_open_in_the_simulator():
    """Something dropped into a cup comes to rest inside it, below the rim (a convex hull would
    hold it on top), and the oracle's collision model sees the same opening."""
    cup, pebble = household_model("cup", 1), library_model("box/0")
    world = World()
    try:
        body = world.add_object(cup, (0.0, 0.0, -cup.vertices[:, 2].min() + 0.001))
        world.settle()
        rim = world.aabb(body)[1][2]
        inner = world.add_object(pebble, (0.0, 0.0, rim + 0.05))
        world.settle(max_steps=1440)
        assert world.pose(inner)[0][2] < rim - 0.01
        assert world.client.getContactPoints(bodyA=inner, bodyB=body)
        Oracle().label(world, inner)  # the compound's BVH geometry is usable by fcl
    finally:
        world.close()


@pytest.mark.sim
def test_a_reset_world_builds_each_compound_from_its_own_parts():
    """pybullet caches meshes by file name across resets: the world must never reuse a name for
    another geometry (the first version did, and a mug after a reset took a bowl's parts)."""
    small, large = household_model("cup", 2), household_model("bowl", 7)
    world = World()
    try:
        for model in (small, large, small):
            body = world.add_object(model, (0.0, 0.0, 0.2))
            lo, hi = world.aabb(body)
            assert np.allclose(hi - lo, model.extents, atol=0.004), model.name
            world.reset()
        other = World()
        try:
            body = other.add_object(large, (0.0, 0.0, 0.2))
            lo, hi = other.aabb(body)
            assert np.allclose(hi - lo, large.extents, atol=0.004)
        finally:
            other.close()
    finally:
        world.close()


@pytest.mark.sim
def test_settling_placement_builds_dense_household_scenes():
    """9-12 household objects at both occlusion levels, deterministic for a seed, replayable
    from the case, and measured occlusion within the level."""
    for occlusion, limit in (("partial", (0.2, 0.8)), ("full", (0.0, 0.05))):
        spec = SceneSpec((9, 12), occlusion, "household-unseen")
        assert spec.resolved_placement() == "settle"
        case = generate_scene(spec, seed=3)
        assert 9 <= len(case.objects) <= 12
        assert limit[0] <= case.visible_fraction <= limit[1]
        assert all(o.name.startswith("household/") for o in case.objects)
        again = generate_scene(spec, seed=3)
        assert again.to_dict() == case.to_dict()
        assert SceneCase.from_dict(case.to_dict()).objects == case.objects
    world = World()
    try:
        bodies = instantiate(world, case)
        assert len(bodies) == len(case.objects)
    finally:
        world.close()


def test_placement_is_validated_and_auto_keeps_the_compact_generator():
    assert SceneSpec(object_set="unseen").resolved_placement() == "pack"
    assert SceneSpec(object_set="household-unseen").resolved_placement() == "settle"
    assert SceneSpec(object_set=household_set("seen")).resolved_placement() == "settle"
    assert SceneSpec(object_set="unseen", placement="settle").resolved_placement() == "settle"
    with pytest.raises(ValueError, match="placement"):
        SceneSpec(placement="throw")
    with pytest.raises(ValueError, match="packing"):
        SceneSpec(packing=0.0)
    assert footprint_radius(household_model("tool", 0)) > 0.06


@pytest.mark.sim
def test_compact_cases_still_come_from_the_first_release_generator():
    """A shipped compact case regenerates pose for pose from its seed: ``auto`` placement is
    the unchanged packing generator for the compact library."""
    path = sorted((shipped_cases() / "2-6-partial").glob("case-*.json"))[0]
    shipped = SceneCase.load(path)
    spec = SceneSpec(tuple(shipped.spec["n_objects"]), shipped.spec["occlusion"], shipped.spec["object_set"], shipped.spec["spread"])
    regenerated = generate_scene(spec, shipped.seed)
    assert [o.name for o in regenerated.objects] == [o.name for o in shipped.objects]
    # The poses are the settled ones, and how a pile settles differs by a millimetre or so
    # between CPUs (the simulator's floating point); another placement would move objects by
    # centimetres.
    assert np.allclose([o.position for o in regenerated.objects], [o.position for o in shipped.objects], atol=0.005)


@pytest.mark.sim
def test_every_part_becomes_a_child_of_the_compound_shape():
    """pybullet keeps at most 16 children per compound and drops the rest silently: each
    household model's parts all reach the simulator, and more than 16 are refused."""
    import trimesh

    from unveiler.sim.objects import MAX_PARTS, model_from_parts

    world = World()
    try:
        for family in ("bowl", "cup", "mug", "bottle", "toy"):
            model = household_model(family, 0)
            body = world.add_object(model, (0.0, 0.0, 0.3))
            assert len(world.client.getCollisionShapeData(body, -1)) == len(model.parts) <= MAX_PARTS, family
    finally:
        world.close()
    boxes = [trimesh.creation.box(extents=(0.01, 0.01, 0.01)).apply_translation((0.02 * i, 0, 0)) for i in range(MAX_PARTS + 1)]
    with pytest.raises(ObjectSetError, match="at most 16"):
        model_from_parts("too-many", boxes, 500.0, (0.05, 1.5), 0.8)


@pytest.mark.sim
def test_a_stored_pose_puts_an_object_back_where_it_was():
    """Case files store World.pose (the principal frame's orientation); instantiating a case
    adds each object in that frame, so a replayed scene is the settled one, not one turned by
    each object's principal axes (the first release's replay)."""
    world = World()
    try:
        for model in (household_model("tool", 3), household_model("mug", 1), library_model("hull/3")):
            body = world.add_object(model, (0.0, 0.0, 0.1), (0.3, -0.2, 0.4, 0.84))
            seen = world.aabb(body)
            vertices = model.vertices @ world.body_pose(body)[1].T + world.body_pose(body)[0]
            position, orientation = world.pose(body)
            world.remove_object(body)
            again = world.add_object(model, position, orientation, frame="principal")
            assert np.allclose(world.aabb(again), seen, atol=1e-6)
            assert np.allclose(model.vertices @ world.body_pose(again)[1].T + world.body_pose(again)[0], vertices, atol=1e-9)
            world.remove_object(again)
        case = SceneCase.load(sorted((shipped_cases() / "9-12-partial").glob("case-*.json"))[0])
        world.reset()
        bodies = instantiate(world, case)
        before = {b: world.pose(b)[0] for b in bodies}
        world.step(240)
        assert max(float(np.linalg.norm(world.pose(b)[0] - before[b])) for b in bodies) < 0.02  # settled: nothing jumps
    finally:
        world.close()


@pytest.mark.sim
def test_the_oracle_sees_a_finger_inside_a_solid_part():
    """A finger box wholly inside a bottle's body is a collision (solid convex pieces, not a
    surface mesh), while the inside of a cup stays free."""
    import fcl

    bottle, cup = household_model("bottle", 0), household_model("cup", 0)
    world = World()
    try:
        oracle = Oracle()
        a = world.add_object(bottle, (0.0, 0.0, 0.3))
        b = world.add_object(cup, (0.15, 0.0, 0.3))
        pieces = oracle._objects(world)
        finger = fcl.Box(0.005, 0.005, 0.01)
        inside_bottle = fcl.CollisionObject(finger, fcl.Transform(np.eye(3), world.pose(a)[0]))
        assert any(fcl.collide(inside_bottle, p, fcl.CollisionRequest(), fcl.CollisionResult()) for p in pieces[a])
        cup_floor = world.aabb(b)[0][2] + 0.03
        inside_cup = fcl.CollisionObject(finger, fcl.Transform(np.eye(3), np.array([*world.pose(b)[0][:2], cup_floor])))
        assert not any(fcl.collide(inside_cup, p, fcl.CollisionRequest(), fcl.CollisionResult()) for p in pieces[b])
    finally:
        world.close()
