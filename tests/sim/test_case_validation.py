"""Case files validate physically on load (issue 17, finding 5): finite positions inside the
workspace, unit quaternions, a target index in range, no two objects at one pose; errors name
the file and the object."""

import json
import math

import numpy as np
import pytest

from unveiler.eval.cases import shipped_cases
from unveiler.sim.scenes import PlacedObject, SceneCase, SceneError


def _case_dict() -> dict:
    path = sorted((shipped_cases() / "2-6-partial").glob("case-*.json"))[0]
    return json.loads(path.read_text())


def _write(tmp_path, data, name="case-1.json"):
    path = tmp_path / name
    path.write_text(json.dumps(data))
    return path


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d["objects"][1].__setitem__("position", [float("nan"), 0.0, 0.02]), r"object 1 \(.*\): position must be 3 finite"),
        (lambda d: d["objects"][0].__setitem__("orientation", [0.0, 0.0, 0.0, 0.0]), r"object 0 \(.*\): orientation .* not a unit quaternion"),
        (lambda d: d["objects"][0].__setitem__("orientation", [0.0, 0.0, 0.0, 2.0]), r"object 0 \(.*\): orientation .* not a unit quaternion"),
        (lambda d: d["objects"][d["target"]].__setitem__("position", [5.0, 0.0, 0.02]), r"off the table"),
        (lambda d: d["objects"][0].__setitem__("position", [0.0, 0.0, 3.0]), r"position z 3.0 m is outside"),
        (
            lambda d: d["objects"][1].__setitem__("position", list(np.add(d["objects"][0]["position"], [0.0004, 0.0, 0.0]))),
            r"objects 0 .* and 1 .* at one pose",
        ),
        (lambda d: d.__setitem__("target", 99), r"target 99 is not an index"),
        (lambda d: d.__setitem__("target", True), r"'target' must be an integer"),
        (lambda d: d["objects"][0].__setitem__("position", "here"), r"object 0 \(.*\): 'position' must be a list of 3 numbers"),
        (lambda d: d.__setitem__("target_reference", [[float("inf")]]), r"target_reference"),
    ],
)
def test_a_physically_impossible_case_is_rejected_naming_the_file_and_object(tmp_path, edit, message):
    """issue 17, finding 5: NaN positions, zero quaternions, a target 5 m off the table and two
    objects at one pose were accepted."""
    data = _case_dict()
    edit(data)
    path = _write(tmp_path, data)
    with pytest.raises(SceneError, match=message) as caught:
        SceneCase.load(path)
    assert str(path) in str(caught.value)


def test_a_nearly_unit_quaternion_is_normalised_and_an_exact_one_kept_bit_for_bit(tmp_path):
    """issue 17, finding 5: quaternions are normalised within a tolerance; stored cases replay exactly."""
    data = _case_dict()
    original = list(data["objects"][1]["orientation"])
    data["objects"][0]["orientation"] = [0.0, 0.0, 0.0, 1.004]
    case = SceneCase.load(_write(tmp_path, data))
    assert case.objects[0].orientation == (0.0, 0.0, 0.0, 1.0)
    assert list(case.objects[1].orientation) == original


def test_a_case_built_in_code_is_checked_too():
    """issue 17, finding 5: the checks hold for a SceneCase made directly, not only for files."""
    objects = (PlacedObject("box/1", (0.0, 0.0, 0.02), (0, 0, 0, 1)), PlacedObject("box/2", (0.0, 0.0, 0.02), (0, 0, math.sin(0.1), math.cos(0.1))))
    with pytest.raises(SceneError, match="SceneCase: objects 0 .* and 1 .* at one pose"):
        SceneCase(objects, 0, np.zeros((4, 4), np.float32), 0.5)


def test_every_shipped_case_passes_the_checks():
    """issue 17, finding 5: the checks reject nothing the shipped generator wrote."""
    files = sorted(shipped_cases().rglob("case-*.json"))
    assert len(files) >= 100 and all(SceneCase.load(f).objects for f in files)
