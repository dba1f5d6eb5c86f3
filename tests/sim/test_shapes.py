"""The ``shapes`` library of random compound objects for training perception."""

import numpy as np
import pytest

from unveiler.sim.objects import MAX_PARTS, ObjectSetError
from unveiler.sim.scenes import SceneSpec, generate_scene, model_by_name
from unveiler.sim.shapes import COUNT, EXTENT, MASS_RANGE, MAX_HEIGHT, shapes_model, shapes_model_by_name, shapes_set, shapes_split


def test_objects_span_both_tiers_sizes_and_are_compounds_of_few_parts():
    sizes, part_counts = [], []
    for index in range(0, COUNT, 9):
        model = shapes_model(index)
        across, tall = float(max(model.extents[:2])), float(model.extents[2])
        # The body frame may be turned from the build frame by at most the hull's diagonal: bound loosely.
        assert 0.02 <= across <= EXTENT[1] * 1.5, (model.name, across)
        assert 0.01 <= tall <= MAX_HEIGHT * 1.5, (model.name, tall)
        assert MASS_RANGE[0] <= model.mass <= MASS_RANGE[1]
        assert np.all(model.inertia > 0)
        assert len(model.parts) <= MAX_PARTS
        sizes.append(across)
        part_counts.append(max(1, len(model.parts)))
    assert min(sizes) < 0.07 and max(sizes) > 0.15, "the sizes cover compact and household scale"
    assert set(part_counts) == {1, 2, 3, 4, 5}


def test_models_are_pure_functions_of_their_index():
    shapes_model.cache_clear()
    first = shapes_model(12)
    shapes_model.cache_clear()
    again = shapes_model(12)
    assert first is not again
    assert np.array_equal(first.vertices, again.vertices) and first.mass == again.mass
    assert all(np.array_equal(a, b) for a, b in zip(first.parts, again.parts))
    assert shapes_model_by_name("shapes/12") is again is model_by_name("shapes/12")
    assert not np.array_equal(shapes_model(13).vertices, again.vertices)


def test_split_rule_and_sets():
    seen, unseen, everything = shapes_set("seen"), shapes_set("unseen"), shapes_set("all")
    assert len(everything) == COUNT and len(seen) + len(unseen) == COUNT
    assert not set(seen.names) & set(unseen.names)
    assert all(shapes_split(int(n.split("/")[1])) == "unseen" for n in unseen.names)
    assert "shapes/4" in unseen.names and "shapes/5" in seen.names
    assert seen.name == "shapes-seen"
    assert SceneSpec(object_set="shapes-seen").resolve_set().names == seen.names


@pytest.mark.parametrize("name", ["shapes/-1", f"shapes/{COUNT}", "shapes/x", "shape/3"])
def test_bad_names_are_refused(name):
    with pytest.raises(ObjectSetError, match="unknown object"):
        shapes_model_by_name(name)


def test_bad_index_and_split_are_refused():
    with pytest.raises(ValueError, match="shapes index"):
        shapes_model(COUNT)
    with pytest.raises(ValueError, match="split must be"):
        shapes_set("train")


def test_shapes_scenes_settle_like_the_household_tier():
    assert SceneSpec(object_set="shapes-seen").resolved_placement() == "settle"
    assert SceneSpec(object_set="seen").resolved_placement() == "pack"


@pytest.mark.sim
def test_a_scene_of_shapes_builds_and_replays_its_names():
    case = generate_scene(SceneSpec(n_objects=(5, 5), occlusion="partial", object_set="shapes-seen"), seed=3)
    assert len(case.objects) == 5
    assert all(o.name.startswith("shapes/") and shapes_split(int(o.name.split("/")[1])) == "seen" for o in case.objects)
