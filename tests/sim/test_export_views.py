"""Labelled-scene export from oblique cameras (issue 20, item 5): the camera's placement and pose
error, several views of a case, the true visible instances in the heightmap frame, and
eval-selection on oblique scenes."""

import json
import math
import shutil

import numpy as np
import pytest

from unveiler.cli import main
from unveiler.perception import look_at_pose
from unveiler.perception.scenes import load_scene, observation_from_scene
from unveiler.sim.export import SensorModel, view_sensor


def test_the_default_camera_is_the_first_exports_top_down_one():
    camera = SensorModel().camera()
    assert np.array_equal(camera.pose, look_at_pose((0.0, 0.0, 0.5), (0.0, 0.0, 0.0)))
    k = camera.intrinsics
    assert (k.width, k.height, k.fx, k.fy) == (640, 480, 450.0, 450.0)


def test_an_oblique_camera_stands_where_its_elevation_azimuth_and_distance_say_and_looks_at_the_table_centre():
    pose = SensorModel(elevation=30.0, azimuth=90.0, distance=1.0).camera().pose
    assert pose[:3, 3] == pytest.approx([0.0, math.cos(math.radians(30)), 0.5], abs=1e-9)
    assert pose[:3, 2] == pytest.approx(-pose[:3, 3] / np.linalg.norm(pose[:3, 3]), abs=1e-9)  # the optical axis meets the origin


@pytest.mark.parametrize(
    "view, placement",
    [
        ("top", (90.0, 0.0, 0.5)),
        ("top-d0.7", (90.0, 0.0, 0.7)),
        ("oblique", (45.0, 0.0, 0.8)),
        ("oblique-30", (30.0, 0.0, 0.8)),
        ("oblique-60-d1.2", (60.0, 0.0, 1.2)),
        ("oblique-45-d0.6-a90", (45.0, 90.0, 0.6)),
        ("oblique-52.5-a180", (52.5, 180.0, 0.8)),
    ],
)
def test_views_are_named_by_their_placement(view, placement):
    sensor = view_sensor(view, SensorModel(pose_error_deg=2.0))
    assert (sensor.elevation, sensor.azimuth, sensor.distance) == placement and sensor.pose_error_deg == 2.0


@pytest.mark.parametrize("view", ["side", "top-45", "oblique-", "oblique-45-x", "oblique-45-d", "oblique-95", "oblique-0", "", "oblique-45/../x"])
def test_a_view_that_is_not_one_of_the_forms_is_refused(view):
    with pytest.raises(ValueError, match="not one of|elevation"):
        view_sensor(view)


@pytest.mark.parametrize(
    "fields, message",
    [
        ({"elevation": 0.0}, "elevation"),
        ({"elevation": 95.0}, "elevation"),
        ({"distance": -0.5}, "distance"),
        ({"dropout": 1.5}, "dropout"),
        ({"pose_error_deg": -1.0}, "pose_error"),
        ({"width": 0}, "width"),
        ({"azimuth": float("nan")}, "azimuth"),
    ],
)
def test_a_sensor_out_of_range_is_refused_naming_the_field(fields, message):
    with pytest.raises(ValueError, match=message):
        SensorModel(**fields)


def test_the_pose_error_has_the_size_asked_for_and_comes_from_the_seed():
    sensor = SensorModel(elevation=45.0, distance=0.8, pose_error_deg=15.0, pose_error_m=0.1)
    exact = sensor.camera().pose
    reported = sensor.reported_pose(exact, np.random.default_rng([3, 0, 1]))
    relative = reported[:3, :3] @ exact[:3, :3].T
    angle = math.degrees(math.acos(np.clip((np.trace(relative) - 1) / 2, -1, 1)))
    assert angle == pytest.approx(15.0, abs=1e-6) and np.linalg.norm(reported[:3, 3] - exact[:3, 3]) == pytest.approx(0.1, abs=1e-9)
    assert np.allclose(reported[:3, :3] @ reported[:3, :3].T, np.eye(3), atol=1e-9)
    assert np.array_equal(reported, sensor.reported_pose(exact, np.random.default_rng([3, 0, 1])))
    assert not np.allclose(reported, sensor.reported_pose(exact, np.random.default_rng([4, 0, 1])))
    assert np.array_equal(SensorModel().reported_pose(exact, np.random.default_rng(0)), exact)


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--views", "top", "top"], "twice"),
        (["--views", "top", "--elevation", "45"], "not both"),
        (["--views", "sideways"], "not one of"),
        (["--elevation", "120"], "elevation"),
        (["--pose-error-m", "-0.1"], "pose_error"),
    ],
)
def test_export_scenes_refuses_bad_camera_flags(tmp_path, flags, message):
    with pytest.raises(SystemExit, match=message):
        main(["export-scenes", "--per-condition", "1", "--conditions", "2-6-partial", "--out", str(tmp_path), *flags])
    assert not any(tmp_path.iterdir())


@pytest.fixture(scope="module")
def two_views(tmp_path_factory):
    """The first shipped 2-6-partial case exported top-down and at 45 degrees from 0.8 m."""
    out = tmp_path_factory.mktemp("views")
    assert main(["export-scenes", "--per-condition", "1", "--conditions", "2-6-partial", "--views", "top", "oblique-45", "--out", str(out)]) == 0
    (case,) = [p.name for p in (out / "top").iterdir()]
    return out, {view: load_scene(out / view / case) for view in ("top", "oblique-45")}


@pytest.mark.sim
def test_each_view_gets_its_folder_and_camera(two_views):
    out, scenes = two_views
    assert sorted(p.name for p in out.iterdir()) == ["oblique-45", "top"]
    top, oblique = scenes["top"], scenes["oblique-45"]
    assert np.array_equal(top.camera_pose, SensorModel().camera().pose) and np.array_equal(top.camera_pose_exact, top.camera_pose)
    assert oblique.camera_pose[:3, 3] == pytest.approx(0.8 * np.array([math.sqrt(0.5), 0.0, math.sqrt(0.5)]), abs=1e-9)
    assert oblique.meta["view"] == {"name": "oblique-45", "elevation_deg": 45.0, "azimuth_deg": 0.0, "distance_m": 0.8}
    assert "as view oblique-45" in oblique.meta["note"] and top.meta["view"]["elevation_deg"] == 90.0


@pytest.mark.sim
@pytest.mark.parametrize("view", ["top", "oblique-45"])
def test_the_truth_is_what_this_camera_sees_in_the_heightmap_frame(two_views, view):
    scene = two_views[1][view]
    truth = scene.truth
    assert truth is not None and truth.labels.dtype == np.int16 and truth.labels.shape == scene.workspace.shape
    masks = truth.masks()
    assert 2 <= len(masks) <= 6 and masks.sum(axis=(1, 2)).min() >= 4
    assert truth.target_label is not None and 1 <= truth.target_label <= len(masks)  # a partially occluded target is seen from both
    obs, correct = observation_from_scene(scene)
    # The truth lies on the heightmap the scene gives: objects stand up from the table, the rest is table.
    heights_on_objects = obs.heightmap[truth.labels > 0]
    assert np.median(heights_on_objects) > 0.015 and (heights_on_objects > 0.005).mean() > 0.9
    # The cells no camera saw (an occlusion shadow) read as tall as their occluder: not table.
    seen = ~obs.unknown if obs.unknown is not None else np.ones(truth.labels.shape, bool)
    table = (truth.labels == 0) & (obs.heightmap > 0) & seen
    assert (obs.heightmap[table] < 0.005).mean() > 0.99  # 0.95-0.97 when the truth is flipped or transposed
    # Every labelled next removal lies on the true instance of an acceptable object.
    cells = scene.workspace.world_to_pixel(scene.correct_next_world)
    assert truth.correct_labels and {int(truth.labels[r, c]) for r, c in cells} <= set(truth.correct_labels)
    assert correct and all(0 <= i < obs.n_objects for i in correct)


@pytest.mark.sim
def test_the_two_views_see_the_same_objects_differently(two_views):
    top, oblique = (two_views[1][v].truth for v in ("top", "oblique-45"))
    assert not np.array_equal(top.labels, oblique.labels)
    a, b = top.masks()[top.target_index], oblique.masks()[oblique.target_index]
    assert (a & b).sum() / (a | b).sum() > 0.3  # the same target, in the same frame


@pytest.mark.sim
def test_eval_selection_runs_on_oblique_scenes(two_views, tmp_path):
    out, _ = two_views
    assert main(["eval-selection", "--scenes", str(out / "oblique-45"), "--selector", "heuristic", "proximity", "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "selection.json").read_text())
    assert summary["scenes"] == 1 and summary["usable"] == 1 and not summary["skipped"]
    assert sum(r["scenes"] for r in summary["results"]["proximity"].values()) == 1


@pytest.mark.sim
def test_segmentation_report_rows_count_slivers_of_the_target(two_views, tmp_path):
    from unveiler.eval.segmentation import markdown, scene_segmentation_accuracy
    from unveiler.perception.segmentation import DepthSegmenter
    from unveiler.perception.target_matching import TargetMatcher

    out, scenes = two_views
    (case,) = [p.name for p in (out / "top").iterdir()]
    folders = [out / view / case for view in scenes]
    results, skipped = scene_segmentation_accuracy(folders, DepthSegmenter())
    assert sorted(results) == ["oblique-45, partial", "top, partial"] and skipped == []
    for view, scene in scenes.items():
        row = results[f"{view}, partial"]
        shown = int(scene.truth.masks()[scene.truth.target_index].sum())
        assert row["target_slivers"] == int(shown < TargetMatcher().part_min_area_px)
        if row["target_slivers"] == 0:
            assert row["target_matching_tolerant_no_slivers"] == row["target_matching_tolerant"]
    # A matcher that names larger regions only counts more targets as slivers.
    strict, _ = scene_segmentation_accuracy(folders, DepthSegmenter(), matcher=TargetMatcher(part_min_area_px=10_000))
    assert all(row["target_slivers"] == 1 and np.isnan(row["target_matching_tolerant_no_slivers"]) for row in strict.values())
    assert "target shown in a sliver (scenes)" in markdown(results)


@pytest.mark.sim
def test_a_scene_that_cannot_be_read_is_left_out_of_the_segmentation_report(two_views, tmp_path):
    out, _ = two_views
    (case,) = [p.name for p in (out / "top").iterdir()]
    scenes = tmp_path / "scenes"
    for view in ("top", "oblique-45"):
        shutil.copytree(out / view / case, scenes / view / case)
    damaged = scenes / "oblique-45" / case / "scene.json"
    damaged.write_text(damaged.read_text()[:50])  # cut off mid-write
    assert main(["segmentation-report", "--segmenters", "depth", "--scene-dirs", str(scenes), "--out", str(tmp_path / "report")]) == 0
    report = json.loads((tmp_path / "report" / "segmentation.json").read_text())
    assert [s["scene"] for s in report["skipped"]] == [str(damaged.parent)] and "scene.json" in report["skipped"][0]["reason"]
    assert sorted(report["results"]["depth"]) == ["top, partial"]
    assert str(damaged.parent) in (tmp_path / "report" / "segmentation.md").read_text()


@pytest.mark.sim
def test_a_case_with_no_acceptable_first_removal_is_not_exported(tmp_path, monkeypatch, capsys):
    # A scene needs a right next removal to be scored (load_scene refuses an empty one), so a
    # case whose oracle finds none is left out and the export says so.
    from unveiler.sim.env import ClutterEnv

    reset = ClutterEnv.reset

    def reset_with_nothing_acceptable(self, *args, **kwargs):
        obs, info = reset(self, *args, **kwargs)
        return obs, {**info, "acceptable": []}

    monkeypatch.setattr(ClutterEnv, "reset", reset_with_nothing_acceptable)
    assert main(["export-scenes", "--per-condition", "1", "--conditions", "2-6-partial", "--views", "top", "--out", str(tmp_path)]) == 0
    assert not list(tmp_path.rglob("scene.json"))
    assert "1 case(s) left out: the oracle finds no acceptable next removal" in capsys.readouterr().out
