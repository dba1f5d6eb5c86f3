"""compare-runs: two evaluation folders' records paired by case, per policy and condition."""

import json

import pytest

from tests.eval.test_paired import record
from unveiler.cli import main
from unveiler.core.episode_store import EpisodeStore
from unveiler.core.records import EpisodeRecord
from unveiler.eval.compare_runs import compare_runs, folder_records


def write_run(folder, successes, masks="true", policy="sre+fcn", condition="9-12-partial"):
    """One store of records whose episodes succeed (True) or fail per case, played with ``masks``."""
    records = []
    for k, success in enumerate(successes):
        base = record(policy, k, success, 2, condition=condition, max_steps=6)
        records.append(EpisodeRecord(base.episode_id, None, 6, base.steps, info={**base.info, "gripper": "compact", "masks": masks}))
    store = EpisodeStore(folder / "episodes" / f"{policy}.jsonl.gz")
    with store.writing() as writer:
        writer.append(records)
    return folder


@pytest.fixture
def runs(tmp_path):
    a = write_run(tmp_path / "a", [True] * 10)
    b = write_run(tmp_path / "b", [True] * 4 + [False] * 6, masks="learned")
    return a, b


def test_records_are_read_per_policy_and_condition_and_mask_source(runs):
    a, b = runs
    assert [len(v) for v in folder_records(a, 6).values()] == [10]
    assert folder_records(b, 6) == {}  # played with learned masks, not the simulator's
    assert [len(v) for v in folder_records(b, 6, masks="learned").values()] == [10]


def test_the_comparison_pairs_cases_and_tests_them(runs):
    a, b = runs
    table, rows = compare_runs(a, b, 6, masks=("true", "learned"), names=("true", "segmented"))
    (row,) = rows
    assert row["pairs"] == 10 and row["completion_a"] == 1.0 and row["completion_b"] == 0.4 and row["mcnemar_p"] == pytest.approx(2 / 2**6)
    assert "true better" in table
    with pytest.raises(ValueError, match="share no policy"):
        compare_runs(a, b, 6)


def test_the_command_writes_its_table(runs, tmp_path, capsys):
    a, b = runs
    assert main(["compare-runs", str(a), str(b), "--masks", "true", "learned", "--names", "true", "seg", "--out", str(tmp_path / "cmp")]) == 0
    assert json.loads((tmp_path / "cmp" / "comparison.json").read_text())["rows"][0]["pairs"] == 10
    assert main(["compare-runs", str(tmp_path / "none"), str(b)]) == 2
    assert "no episode stores" in capsys.readouterr().err


def test_prune_records_keeps_the_last_record_of_each_job_across_perception_settings(tmp_path, capsys):
    # Three runs into one folder: learned masks with one segmenter's settings, the same cases
    # again after a default changed, and true masks. Pruning drops the first run's records only.
    def run(successes, masks, settings):
        records = []
        for k, success in enumerate(successes):
            base = record("sre+fcn", k, success, 2, condition="9-12-partial", max_steps=6)
            info = {**base.info, "gripper": "compact", "masks": masks}
            if settings is not None:
                info["perception"] = {"segmenter": {"small_seed_px": settings}}
            records.append(EpisodeRecord(base.episode_id, None, 6, base.steps, info=info))
        return records

    store = EpisodeStore(tmp_path / "episodes" / "sre+fcn.jsonl.gz")
    with store.writing() as writer:
        writer.append(run([False] * 4, "learned", 15) + run([True] * 4, "learned", 8) + run([True, False, True, False], "true", None))
    assert main(["prune-records", str(tmp_path), "--dry-run"]) == 0
    assert "8 kept, 4 would be dropped" in capsys.readouterr().out and len(store.read()) == 12
    assert main(["prune-records", str(tmp_path)]) == 0
    kept = store.read()
    assert len(kept) == 8 and all(r.info.get("perception", {}).get("segmenter", {}).get("small_seed_px") != 15 for r in kept)
    assert [len(v) for v in folder_records(tmp_path, 6, masks="learned").values()] == [4]
    assert main(["prune-records", str(tmp_path)]) == 0 and "8 kept, 0 dropped" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="no episode stores"):
        main(["prune-records", str(tmp_path / "absent")])
