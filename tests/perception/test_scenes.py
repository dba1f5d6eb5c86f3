"""Labelled RGB-D scene folders: loading, their errors, and the real-camera path on exported
simulated scenes."""

import json

import numpy as np
import pytest

from unveiler.perception.camera import PerceptionError
from unveiler.perception.scenes import load_scene, observation_from_scene


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    from unveiler.eval.cases import shipped_cases
    from unveiler.sim.export import export_scenes

    cases = sorted((shipped_cases() / "2-6-partial").glob("*.json"))[:2]
    return export_scenes(cases, tmp_path_factory.mktemp("scenes"))


@pytest.mark.sim
def test_an_exported_scene_goes_through_the_real_camera_path(exported):
    scene = load_scene(exported[0])
    assert scene.depth.dtype == np.uint16 and scene.depth.shape == (480, 640) and scene.color.shape == (480, 640, 3)
    assert (scene.depth == 0).mean() > 0.005  # the sensor model's missing pixels
    obs, correct = observation_from_scene(scene)
    assert obs.n_objects >= 2 and correct and all(0 <= i < obs.n_objects for i in correct)
    spec = json.loads((exported[0] / "scene.json").read_text())
    assert obs.n_objects == pytest.approx(spec["visible_objects_simulator"], abs=2)


@pytest.mark.sim
def test_exporting_again_keeps_what_is_there(exported):
    from unveiler.eval.cases import shipped_cases
    from unveiler.sim.export import export_scenes

    before = (exported[0] / "depth.png").stat().st_mtime_ns
    export_scenes(sorted((shipped_cases() / "2-6-partial").glob("*.json"))[:1], exported[0].parent)
    assert (exported[0] / "depth.png").stat().st_mtime_ns == before


@pytest.mark.sim
def test_broken_scene_folders_are_named(exported, tmp_path):
    with pytest.raises(PerceptionError, match="no scene.json"):
        load_scene(tmp_path)
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(exported[0], broken)
    spec = json.loads((broken / "scene.json").read_text())
    spec["correct_next_world"] = []
    (broken / "scene.json").write_text(json.dumps(spec))
    with pytest.raises(PerceptionError, match="correct_next_world is empty"):
        load_scene(broken)
    spec["schema"] = "other/2"
    (broken / "scene.json").write_text(json.dumps(spec))
    with pytest.raises(PerceptionError, match="schema must be"):
        load_scene(broken)
    (broken / "depth.png").unlink()
    spec["schema"] = "unveiler.scene/1"
    spec["correct_next_world"] = [[0.0, 0.0]]
    (broken / "scene.json").write_text(json.dumps(spec))
    with pytest.raises(PerceptionError, match="no depth.png or depth.npy"):
        load_scene(broken)


@pytest.mark.sim
def test_eval_selection_reports_accuracy_by_density(exported, tmp_path, capsys):
    from unveiler.cli import main

    assert main(["eval-selection", "--scenes", str(exported[0].parent), "--selector", "heuristic", "proximity", "--out", str(tmp_path)]) == 0
    summary = json.loads((tmp_path / "selection.json").read_text())
    assert summary["scenes"] == 2 and set(summary["results"]) == {"heuristic", "proximity"}
    assert sum(r["scenes"] for r in summary["results"]["heuristic"].values()) == summary["usable"]
    assert summary["segmenter"]["type"] == "LearnedSegmenter", "the shipped default segmenter unless one is named"
    assert "`LearnedSegmenter`" in (tmp_path / "selection.md").read_text()
    with pytest.raises(SystemExit, match="no scene folders"):
        main(["eval-selection", "--scenes", str(tmp_path / "nothing"), "--out", str(tmp_path)])
    depth = tmp_path / "depth"
    assert (
        main(["eval-selection", "--scenes", str(exported[0].parent), "--selector", "heuristic", "--segmenter", "depth[edge_step=0.02]", "--out", str(depth)])
        == 0
    )
    settings = json.loads((depth / "selection.json").read_text())["segmenter"]
    assert settings["type"] == "DepthSegmenter" and settings["edge_step"] == 0.02
    with pytest.raises(SystemExit, match="--segmenter mask-rcnn: unknown segmenter"):
        main(["eval-selection", "--scenes", str(exported[0].parent), "--segmenter", "mask-rcnn", "--out", str(depth)])


def _scene_folder(folder):
    """A small valid scene folder written by hand (no simulator): a camera 0.6 m above the table
    looking down, a flat table at 0.6 m depth, a 4 x 4 reference."""
    folder.mkdir(parents=True, exist_ok=True)
    pose = [[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 0.6], [0, 0, 0, 1]]
    spec = {
        "schema": "unveiler.scene/1",
        "intrinsics": {"fx": 300.0, "fy": 300.0, "cx": 32.0, "cy": 24.0, "width": 64, "height": 48},
        "camera_pose": pose,
        "depth_units": "m",
        "workspace": {"bounds": [[-0.25, 0.25], [-0.25, 0.25], [0.0, 0.3]], "pixel_size": 0.005},
        "target": {"reference": "reference.npy", "prior_world": [0.0, 0.0]},
        "correct_next_world": [[0.0, 0.0]],
    }
    (folder / "scene.json").write_text(json.dumps(spec))
    np.save(folder / "depth.npy", np.full((48, 64), 0.6, np.float32))
    np.save(folder / "reference.npy", np.full((4, 4), 0.03, np.float32))
    return folder, spec


def test_a_hand_written_scene_loads(tmp_path):
    """Issue 17, finding 10: the checks below do not refuse a well-formed folder."""
    folder, _ = _scene_folder(tmp_path / "scene")
    scene = load_scene(folder)
    assert scene.depth.shape == (48, 64) and scene.reference.shape == (4, 4) and scene.correct_next_world.shape == (1, 2)


@pytest.mark.parametrize("reference", ["ABSOLUTE", "../outside.npy", "sub/../../outside.npy", "..\\outside.npy", 7, ""])
def test_a_target_reference_outside_the_scene_folder_is_refused(tmp_path, reference):
    """Issue 17, finding 10: target.reference is a file inside the scene folder, never an absolute
    path or one that climbs out with '..' (each of these names a readable .npy file outside)."""
    folder, spec = _scene_folder(tmp_path / "scene")
    (folder / "sub").mkdir()
    np.save(tmp_path / "outside.npy", np.zeros((4, 4), np.float32))
    spec["target"]["reference"] = str(tmp_path / "outside.npy") if reference == "ABSOLUTE" else reference
    (folder / "scene.json").write_text(json.dumps(spec))
    with pytest.raises(PerceptionError, match=r"target\.reference"):
        load_scene(folder)


def test_a_link_out_of_the_scene_folder_is_refused(tmp_path):
    """Issue 17, finding 10: a reference that is a symbolic link to a file outside is refused too."""
    folder, spec = _scene_folder(tmp_path / "scene")
    np.save(tmp_path / "outside.npy", np.zeros((4, 4), np.float32))
    (folder / "linked.npy").symlink_to(tmp_path / "outside.npy")
    spec["target"]["reference"] = "linked.npy"
    (folder / "scene.json").write_text(json.dumps(spec))
    with pytest.raises(PerceptionError, match="leads out of the scene folder"):
        load_scene(folder)


def _damage(folder, spec, how):
    if how == "json_not_utf8":
        (folder / "scene.json").write_bytes(b'{"schema": "\xff\xfe"}')
    elif how == "json_list":
        (folder / "scene.json").write_text("[1, 2]")
    elif how == "json_truncated":
        (folder / "scene.json").write_text(json.dumps(spec)[:40])
    elif how == "depth_garbage":
        (folder / "depth.npy").write_bytes(b"not an npy file at all")
    elif how == "depth_truncated":
        (folder / "depth.npy").write_bytes((folder / "depth.npy").read_bytes()[:100])
    elif how == "depth_3d":
        np.save(folder / "depth.npy", np.zeros((2, 48, 64), np.float32))
    elif how == "reference_complex":
        np.save(folder / "reference.npy", np.zeros((4, 4), np.complex64))
    elif how == "reference_strings":
        np.save(folder / "reference.npy", np.array([["a", "b"]]))
    elif how == "reference_missing":
        (folder / "reference.npy").unlink()
    else:
        edits = {
            "pose_text": ("camera_pose", "identity"),
            "pose_ragged": ("camera_pose", [[1, 0], [0]]),
            "target_list": ("target", ["reference.npy"]),
            "prior_text": ("target", {"reference": "reference.npy", "prior_world": ["x", "y"]}),
            "correct_odd": ("correct_next_world", [[0.0, 0.0, 0.1]]),
            "correct_text": ("correct_next_world", "everything"),
            "units": ("depth_units", "inch"),
            "intrinsics_text": ("intrinsics", "kinect"),
        }
        key, value = edits[how]
        spec = {**spec, key: value}
        (folder / "scene.json").write_text(json.dumps(spec))


@pytest.mark.parametrize(
    "how, names",
    [
        ("json_not_utf8", "scene.json"),
        ("json_list", "scene.json"),
        ("json_truncated", "scene.json"),
        ("depth_garbage", "depth.npy"),
        ("depth_truncated", "depth.npy"),
        ("depth_3d", "depth.npy"),
        ("reference_complex", "reference.npy"),
        ("reference_strings", "reference.npy"),
        ("reference_missing", "reference.npy"),
        ("pose_text", "camera_pose"),
        ("pose_ragged", "camera_pose"),
        ("target_list", "target"),
        ("prior_text", "prior_world"),
        ("correct_odd", "correct_next_world"),
        ("correct_text", "correct_next_world"),
        ("units", "depth_units"),
        ("intrinsics_text", "intrinsics"),
    ],
)
def test_malformed_files_are_perception_errors_naming_them(tmp_path, how, names):
    """Issue 17, finding 10: numpy, JSON and Unicode errors of damaged files, and wrong types in
    scene.json, are a PerceptionError naming the file or field, never a raw numpy/json error."""
    folder, spec = _scene_folder(tmp_path / "scene")
    _damage(folder, spec, how)
    with pytest.raises(PerceptionError, match=names):
        load_scene(folder)


def _with_truth(folder, spec, array=None, **truth):
    """Add a truth entry (issue 20, item 5) to a hand-written scene folder: by default two
    instances, the target (2) and one right next removal (1)."""
    if array is None:
        array = np.zeros((100, 100), np.int16)
        array[10:20, 10:20], array[50:60, 50:60], array[0, 0] = 1, 2, -1
    np.save(folder / "truth_labels.npy", array)
    spec = {**spec, "truth": {"labels": "truth_labels.npy", "target_label": 2, "correct_labels": [1], **truth}}
    (folder / "scene.json").write_text(json.dumps(spec))
    return spec


def test_a_real_scene_has_no_truth_and_no_exact_pose(tmp_path):
    scene = load_scene(_scene_folder(tmp_path / "scene")[0])
    assert scene.truth is None and scene.camera_pose_exact is None


def test_the_truth_of_a_scene_loads_as_instance_masks(tmp_path):
    folder, spec = _scene_folder(tmp_path / "scene")
    exact = np.array(spec["camera_pose"], dtype=float)
    exact[0, 3] = 0.01
    _with_truth(folder, {**spec, "camera_pose_exact": exact.tolist()})
    scene = load_scene(folder)
    truth = scene.truth
    assert truth.n_instances == 2 and truth.target_label == 2 and truth.target_index == 1 and truth.correct_labels == (1,)
    masks = truth.masks()
    assert masks.shape == (2, 100, 100) and masks.sum(axis=(1, 2)).tolist() == [100, 100] and masks[1, 55, 55] and not masks[:, 0, 0].any()
    assert np.array_equal(scene.camera_pose_exact, exact)
    _with_truth(folder, spec, target_label=None)
    assert load_scene(folder).truth.target_index is None  # the target unseen by this camera


@pytest.mark.parametrize(
    "how, message",
    [
        ("outside", "truth.labels"),
        ("climbs", "truth.labels"),
        ("missing", "truth labels not found"),
        ("float", "integers of the workspace's shape"),
        ("shape", "integers of the workspace's shape"),
        ("below", "-1, 0 or instance labels"),
        ("gap", "without gaps"),
        ("target_range", "truth.target_label"),
        ("target_bool", "truth.target_label"),
        ("target_text", "truth.target_label"),
        ("correct_text", "truth.correct_labels"),
        ("correct_range", "truth.correct_labels"),
        ("truth_list", "truth must be a JSON object"),
        ("no_labels", "missing 'labels'"),
        ("exact_pose", "camera_pose_exact"),
    ],
)
def test_malformed_truth_is_a_perception_error_naming_it(tmp_path, how, message):
    folder, spec = _scene_folder(tmp_path / "scene")
    labels = np.zeros((100, 100), np.int16)
    labels[10:20, 10:20], labels[50:60, 50:60] = 1, 2
    np.save(tmp_path / "outside.npy", labels)
    edits = {
        "outside": {"labels": str(tmp_path / "outside.npy")},
        "climbs": {"labels": "../outside.npy"},
        "missing": {"labels": "nothing.npy"},
        "target_range": {"target_label": 3},
        "target_bool": {"target_label": True},
        "target_text": {"target_label": "2"},
        "correct_text": {"correct_labels": "1"},
        "correct_range": {"correct_labels": [0]},
    }
    arrays = {"float": labels.astype(np.float32), "shape": labels[:50], "below": labels - 2, "gap": np.where(labels == 1, 3, labels)}
    spec = _with_truth(folder, spec, arrays.get(how), **edits.get(how, {}))
    if how == "truth_list":
        spec["truth"] = ["truth_labels.npy"]
    elif how == "no_labels":
        del spec["truth"]["labels"]
    elif how == "exact_pose":
        spec["camera_pose_exact"] = [[1, 0], [0]]
    (folder / "scene.json").write_text(json.dumps(spec))
    with pytest.raises(PerceptionError, match=message):
        load_scene(folder)
