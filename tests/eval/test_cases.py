"""Case generation: seeds come from the named split, one block of seeds per grid condition."""

from pathlib import Path

import pytest

import unveiler.eval.cases as cases
from unveiler.core.seeding import split_of_seed
from unveiler.eval.conditions import GRID, Condition


@pytest.fixture
def recorded(monkeypatch):
    seeds = []

    def fake_generate(condition, seed, path: Path, object_set):
        seeds.append((condition.name, seed, object_set))
        return path, 2

    monkeypatch.setattr(cases, "_generate", fake_generate)
    return seeds


def test_tuning_cases_come_from_the_validation_split(tmp_path, recorded):
    rates = cases.generate_grid_cases(tmp_path, 3, (Condition.parse("9-12-full"),), object_set="seen", split="val")
    assert rates == {"9-12-full": 0.5}
    assert [split_of_seed(seed) for _, seed, _ in recorded] == ["val"] * 3
    assert {object_set for _, _, object_set in recorded} == {"seen"}
    block = 10_000 * GRID.index(Condition.parse("9-12-full"))
    assert [seed % 1_000_000_000 for _, seed, _ in recorded] == [block, block + 1, block + 2]


def test_evaluation_cases_are_the_default_and_training_scenes_are_refused(tmp_path, recorded):
    cases.generate_grid_cases(tmp_path, 1, (Condition.parse("2-6-partial"),))
    assert split_of_seed(recorded[0][1]) == "eval"
    with pytest.raises(ValueError, match="case split must be one of"):
        cases.generate_grid_cases(tmp_path, 1, (Condition.parse("2-6-partial"),), split="train")


def test_a_seed_that_gives_up_is_recorded_and_replaced(tmp_path, monkeypatch):
    """Issue 18: one hard seed never stops case generation; it is listed in the condition's
    failed-seeds file, the next seed takes its place, and a rerun does not try it again."""
    import json

    from unveiler.eval import cases as case_module
    from unveiler.eval.conditions import Condition

    tried: list[int] = []

    def fake_generate(condition, seed, path, object_set):
        tried.append(seed)
        if len(tried) == 2:
            return path, f"no scene met the spec (seed {seed})"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("{}")
        return path, 3

    monkeypatch.setattr(case_module, "_generate", fake_generate)
    condition = Condition((9, 12), "partial")
    rates = case_module.generate_grid_cases(tmp_path, 3, [condition], object_set="household-unseen")
    folder = tmp_path / condition.name
    assert len(list(folder.glob("case-*.json"))) == 3 and len(tried) == 4
    failed = case_module.failed_seeds(folder)
    assert list(failed) == [tried[1]] and "no scene" in failed[tried[1]]
    assert json.loads((folder / case_module.FAILED_SEEDS).read_text()) == {str(tried[1]): failed[tried[1]]}
    assert rates == {condition.name: 1 / 3}
    tried.clear()
    case_module.generate_grid_cases(tmp_path, 4, [condition], object_set="household-unseen")
    assert len(tried) == 1 and len(list(folder.glob("case-*.json"))) == 4  # only the one new seed ran
