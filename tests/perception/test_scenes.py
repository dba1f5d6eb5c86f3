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
    with pytest.raises(SystemExit, match="no scene folders"):
        main(["eval-selection", "--scenes", str(tmp_path / "nothing"), "--out", str(tmp_path)])
