import numpy as np
import pytest
import trimesh

from unveiler.sim.objects import (
    MIN_THICKNESS,
    TABLETOP_EXTENT,
    ObjectSet,
    ObjectSetError,
    model_from_mesh,
    procedural_model,
    split_of,
)


def test_default_library_splits_are_disjoint_and_complete():
    seen, unseen, everything = ObjectSet.default("seen"), ObjectSet.default("unseen"), ObjectSet.default("all")
    assert not set(seen.names) & set(unseen.names)
    assert set(seen.names) | set(unseen.names) == set(everything.names)
    assert len(unseen) == 260 and len(seen) == 1039  # random_urdfs/168 (a seen index) has no readable mesh
    assert all(split_of(int(n.rsplit("/", 1)[1])) == "unseen" for n in unseen.names)
    with pytest.raises(ValueError, match="split"):
        ObjectSet.default("test")


def test_procedural_shapes_are_deterministic_with_physical_properties():
    a, b = procedural_model("hull", 7), procedural_model("hull", 7)
    assert np.array_equal(a.vertices, b.vertices) and a.mass == b.mass
    for kind in ("box", "cylinder", "hull"):
        model = procedural_model(kind, 3)
        assert np.allclose(model.vertices.mean(axis=0), 0, atol=0.01)  # centred near the centre of mass
        assert model.mass > 0 and np.all(model.inertia > 0)
        assert np.allclose(model.inertia_rotation.T @ model.inertia_rotation, np.eye(3), atol=1e-9)


def test_random_urdfs_are_rescaled_to_tabletop_sizes():
    unseen = ObjectSet.default("unseen")
    for i in range(5):
        model = unseen.model(i)
        assert TABLETOP_EXTENT[0] - 1e-6 <= max(model.extents[:2]) <= TABLETOP_EXTENT[1] * 1.2
        assert min(model.extents) >= MIN_THICKNESS * 0.9


def test_thin_meshes_are_thickened():
    model = model_from_mesh("plate", trimesh.creation.box((0.1, 0.08, 0.004)), extent=0.06)
    assert min(model.extents) >= MIN_THICKNESS - 1e-6


def test_folder_of_meshes(tmp_path):
    trimesh.creation.box((0.2, 0.1, 0.05)).export(tmp_path / "brick.stl")
    (tmp_path / "mug").mkdir()
    trimesh.creation.cylinder(radius=0.05, height=0.1).export(tmp_path / "mug" / "mug.obj")
    (tmp_path / "mug" / "mug.urdf").write_text(
        '<robot name="mug"><link name="l"><collision><geometry><mesh filename="mug.obj" scale="0.5 0.5 0.5"/></geometry></collision></link></robot>'
    )
    folder = ObjectSet.from_folder(tmp_path)
    assert folder.names == ("brick.stl", "mug/mug.urdf")  # the URDF's own mesh is not listed twice
    folder.check()
    for i in range(len(folder)):
        assert TABLETOP_EXTENT[0] - 1e-6 <= max(folder.model(i).extents[:2]) <= TABLETOP_EXTENT[1] + 1e-6


def test_broken_and_missing_meshes_name_the_file(tmp_path):
    (tmp_path / "broken.obj").write_text("this is not a mesh\n")
    with pytest.raises(ObjectSetError, match="broken.obj"):
        ObjectSet.from_folder(tmp_path).check()
    (tmp_path / "broken.obj").unlink()
    (tmp_path / "ghost.urdf").write_text('<robot><link name="l"><visual><geometry><mesh filename="ghost.obj"/></geometry></visual></link></robot>')
    with pytest.raises(ObjectSetError, match="ghost.obj"):
        ObjectSet.from_folder(tmp_path).check()
    (tmp_path / "ghost.urdf").write_text("<robot><link")
    with pytest.raises(ObjectSetError, match="ghost.urdf"):
        ObjectSet.from_folder(tmp_path).check()
    with pytest.raises(ObjectSetError, match="not found"):
        ObjectSet.from_folder(tmp_path / "nowhere")


@pytest.mark.sim
def test_env_builds_scenes_of_a_folder_set_named_only_in_the_spec(tmp_path):
    """The documented way to use one's own meshes: the spec's set alone resolves their names at reset."""
    from unveiler.sim import ClutterEnv, SceneSpec

    for i, size in enumerate([(0.06, 0.05, 0.05), (0.07, 0.04, 0.06), (0.05, 0.05, 0.07)]):
        trimesh.creation.box(size).export(tmp_path / f"block{i}.stl")
    own = ObjectSet.from_folder(tmp_path)
    env = ClutterEnv(scene=SceneSpec(n_objects=(3, 3), occlusion="none", object_set=own))
    try:
        _, info = env.reset(seed=0)
        assert info["observation"].n_objects >= 1
        assert {placed.name for placed in env.case.objects} <= set(own.names)
    finally:
        env.close()
