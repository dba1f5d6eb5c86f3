"""Training data for the learned segmenter (issue 20, item 1): the collection's settings, the
instance labels of a fused heightmap, and one rendered shard."""

import json

import numpy as np
import pytest

from unveiler.cli import main
from unveiler.perception.heightmap import FusedHeightmap
from unveiler.sim.observe import MIN_MASK_AREA, instance_labels
from unveiler.sim.segmentation_data import (
    CAMERA_KINDS,
    SCHEMA,
    SceneRenderer,
    SegmentationDataConfig,
    collect_segmentation_data,
    load_segmentation_data,
    render_shard,
)


@pytest.mark.parametrize(
    "change, field",
    [
        ({"scenes": 0}, "scenes"),
        ({"views_per_state": 0}, "views_per_state"),
        ({"first_scene": -1}, "first_scene"),
        ({"n_objects": (0, 3)}, "n_objects"),
        ({"n_objects": (5, 4)}, "n_objects"),
        ({"n_objects": (2, 21)}, "n_objects"),
        ({"occlusions": ("heavy",)}, "occlusions"),
        ({"occlusions": ()}, "occlusions"),
        ({"rig_share": 1.5}, "rig_share"),
        ({"top_share": -0.1}, "top_share"),
        ({"palette_share": 2.0}, "palette_share"),
        ({"texture_share": -1.0}, "texture_share"),
        ({"rig_share": 0.6, "top_share": 0.6}, r"rig_share \+ top_share"),
        ({"elevation_top": (0.0, 90.0)}, "elevation_top"),
        ({"elevation_top": (85.0, 80.0)}, "elevation_top"),
        ({"elevation_oblique": (30.0, 95.0)}, "elevation_oblique"),
        ({"distance": (0.0, 1.0)}, "distance"),
        ({"distance": (1.2, 0.4)}, "distance"),
        ({"focal": (0.0, 500.0)}, "focal"),
        ({"focal": (620.0, 380.0)}, "focal"),
    ],
)
def test_bad_collection_settings_are_named(change, field):
    with pytest.raises(ValueError, match=field):
        SegmentationDataConfig(**change)


@pytest.mark.parametrize("change", [{"width": 0}, {"height": -1}, {"pose_error_deg": -1.0}, {"pose_error_m": -0.01}, {"split": "test"}], ids=str)
def test_bad_image_pose_error_and_split_settings_are_named(change):
    (field,) = change
    with pytest.raises(ValueError, match=field):
        SegmentationDataConfig(**change)


def fused(labels: np.ndarray) -> FusedHeightmap:
    """A fused heightmap whose objects are the cells of each label (body id) in ``labels``."""
    shape = labels.shape
    heights = np.where(labels >= 0, 0.04, 0.0).astype(np.float32)
    return FusedHeightmap(heights, np.zeros((*shape, 3), np.uint8), labels.astype(np.int32), np.ones(shape, bool))


def test_instance_labels_number_the_visible_bodies_in_id_order():
    assert MIN_MASK_AREA == 4
    body = np.full((12, 12), -1)
    body[0:2, 0:5] = 7  # 10 cells
    body[5:8, 5:7] = 3  # 6 cells
    body[10, 10:12] = 9  # 2 cells: too small to count
    body[11, 0:4] = 4  # exactly MIN_MASK_AREA cells
    labels = instance_labels(fused(body))
    assert labels.dtype == np.int16 and labels.shape == (12, 12)
    expected = np.zeros((12, 12), np.int16)
    expected[body == 3], expected[body == 4], expected[body == 7], expected[body == 9] = 1, 2, 3, -1
    np.testing.assert_array_equal(labels, expected)
    assert not instance_labels(fused(np.full((4, 4), -1))).any()


def test_a_collection_with_other_settings_is_refused_before_rendering(tmp_path):
    (tmp_path / "collection.json").write_text(json.dumps({"schema": SCHEMA, "config": {"scenes": 5}}))
    with pytest.raises(ValueError, match="holds a collection with other settings"):
        collect_segmentation_data(SegmentationDataConfig(scenes=1), tmp_path, workers=1, progress=False)


def test_the_collect_segmentation_command_lists_its_settings(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["collect-segmentation", "--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    assert all(flag in text for flag in ("--scenes", "--n-objects", "--elevation-oblique", "--distance", "--focal", "--workers", "--out"))


def test_the_collect_segmentation_command_passes_its_settings_and_checks_them(monkeypatch, tmp_path):
    from unveiler.sim.export import SensorModel

    seen = []

    def collect(config, out, workers=1, progress=True):
        seen.append((config, out, workers))
        return {"shards_written": 1, "examples": 2, "scene_errors": [], "failed_shards": []}

    monkeypatch.setattr("unveiler.sim.segmentation_data.collect_segmentation_data", collect)
    assert main(["collect-segmentation", "--scenes", "3", "--width", "160", "--focal", "90", "150", "--workers", "2", "--out", str(tmp_path)]) == 0
    config, out, workers = seen[0]
    assert (config.scenes, config.width, config.focal, str(out), workers) == (3, 160, (90.0, 150.0), str(tmp_path), 2)
    assert (config.noise_at_1m, config.dropout) == (SensorModel().noise_at_1m, SensorModel().dropout)  # the exported scenes' sensor by default
    with pytest.raises(SystemExit, match="n_objects"):
        main(["collect-segmentation", "--n-objects", "4", "2", "--out", str(tmp_path)])


SMALL_VIEWS = SegmentationDataConfig(scenes=1, width=160, height=120, focal=(95.0, 155.0), n_objects=(2, 3), views_per_state=1)


def shard_arrays(path):
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


@pytest.mark.sim
def test_a_rendered_shard_holds_labelled_views_and_is_the_same_every_time(tmp_path):
    for name in ("a", "b", "c"):
        (tmp_path / name).mkdir()
    renderer = SceneRenderer(SMALL_VIEWS)
    try:
        result = render_shard(renderer, 0, tmp_path / "a")
        again = render_shard(renderer, 0, tmp_path / "b")  # the same renderer, the shard again
        empty = render_shard(renderer, 1, tmp_path / "a")  # beyond the collection's one scene
    finally:
        renderer.close()
    fresh = SceneRenderer(SMALL_VIEWS)
    try:
        render_shard(fresh, 0, tmp_path / "c")
    finally:
        fresh.close()

    # One scene of 2-3 objects: one view before a removal and one after.
    assert result == again == {"shard": 0, "examples": 2, "scene_errors": []}
    assert empty == {"shard": 1, "examples": 0, "scene_errors": []}
    shard = shard_arrays(tmp_path / "a" / "shard-000000.npz")
    expected = {"heightmap": ((2, 100, 100), np.float16), "color": ((2, 100, 100, 3), np.uint8), "observed": ((2, 100, 100), np.bool_)}
    expected |= {"labels": ((2, 100, 100), np.int16), "views": ((2, 4), np.float32)}
    assert {k: (v.shape, v.dtype) for k, v in shard.items()} == expected
    for heights, observed, labels in zip(shard["heightmap"], shard["observed"], shard["labels"]):
        assert labels.max() >= 1 and labels.min() >= -1
        assert set(np.unique(labels[labels > 0])) == set(range(1, labels.max() + 1))  # instances 1..K
        assert observed[labels != 0].all()  # a labelled cell was seen
        assert np.isfinite(heights).all() and heights.min() >= 0 and heights[labels > 0].mean() > 0.005
    for kind, elevation, distance, _ in shard["views"]:
        assert kind in CAMERA_KINDS.values()
        if kind == CAMERA_KINDS["rig"]:
            assert (elevation, distance) == (90.0, 0.5)
        else:
            low, high = SMALL_VIEWS.elevation_top if kind == CAMERA_KINDS["top"] else SMALL_VIEWS.elevation_oblique
            assert low <= elevation <= high and SMALL_VIEWS.distance[0] <= distance <= SMALL_VIEWS.distance[1]

    for other in ("b", "c"):  # seeded: the same arrays from the same renderer and from a new one
        same = shard_arrays(tmp_path / other / "shard-000000.npz")
        assert all(np.array_equal(shard[k], same[k]) for k in shard), other
    loaded = load_segmentation_data(tmp_path / "a")  # the empty shard adds nothing
    assert loaded["labels"].shape == (2, 100, 100) and loaded["skipped"] == [] and set(loaded["shard_index"]) == {0}
