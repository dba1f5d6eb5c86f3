import json
import os

import numpy as np
import pytest

from tests.fakes import observation_from_boxes, square
from unveiler.core.records import EpisodeRecord, ObservationSummary, RecordError, StepRecord, atomic_path, write_bytes_atomic
from unveiler.core.types import ExecutionPlan, Outcome, PushGrasp, Selection, Timings


def make_episode():
    obs = observation_from_boxes([square((20, 20)), square((50, 50))], target=None, prior=(30.5, 40.25))
    steps = (
        StepRecord(
            0,
            ObservationSummary.of(obs),
            Selection(probs=[0.3, 0.7], index=1, scores=[np.inf, 0.5], info={"rule": "score", "order": np.array([1, 0])}),
            (1,),
            ExecutionPlan(PushGrasp((0.01, -0.02), 0.39269908169872414, 0.05, pixel=(53, 51), rotation_bin=1), info={"n": np.int64(3)}),
            Outcome.OBSTACLE_REMOVED,
            Timings(0.001, 0.002),
            {"moved": {"4": 0.012}, "reward": np.float32(0.5)},
        ),
        StepRecord(
            1,
            ObservationSummary.of(obs),
            Selection(probs=[1.0, 0.0], index=0),
            None,
            ExecutionPlan.no_valid_action("boxed in"),
            Outcome.NO_VALID_ACTION,
            Timings(0.0, 0.0),
        ),
    )
    return EpisodeRecord("case-3/seed-7", 7, 15, steps, error=None, info={"selector": "heuristic"})


def test_json_round_trip_is_lossless():
    record = make_episode()
    text = record.to_json()
    json.loads(text)  # strict JSON: no Infinity/NaN tokens
    assert "Infinity" not in text
    back = EpisodeRecord.from_json(text)
    assert back.to_dict() == record.to_dict()
    assert back.steps[0].selection.scores[0] == np.inf
    assert back.steps[0].plan.grasp == record.steps[0].plan.grasp
    assert back.steps[0].observation.target_prior_px == (30.5, 40.25) and not back.steps[0].observation.target_visible
    assert back.steps[1].plan.grasp is None and back.steps[1].plan.info["reason"] == "boxed in"


def test_derived_fields():
    record = make_episode()
    assert record.n_steps == 2 and not record.success
    assert record.steps[0].selection_correct is True and record.steps[1].selection_correct is None


def test_save_and_load_atomically(tmp_path):
    record = make_episode()
    path = record.save(tmp_path / "runs" / "episode.json")
    assert EpisodeRecord.load(path).to_dict() == record.to_dict()
    assert [p.name for p in path.parent.iterdir()] == ["episode.json"]  # no temporary file left


def test_atomic_path_replaces_on_success_and_keeps_the_old_file_on_failure(tmp_path):
    target = tmp_path / "deep" / "weights.bin"
    with atomic_path(target) as tmp:
        assert tmp.parent == target.parent and tmp.name.startswith(".weights.bin.") and tmp.name.endswith(".tmp")
        assert tmp.exists() and not target.exists()  # the new contents are not visible until the block ends
        tmp.write_bytes(b"old")
    assert target.read_bytes() == b"old"
    with pytest.raises(RuntimeError, match="writer died"):
        with atomic_path(target) as tmp:
            with open(tmp, "wb") as handle:
                handle.write(b"half a fi")
            raise RuntimeError("writer died")
    assert target.read_bytes() == b"old"
    assert [p.name for p in target.parent.iterdir()] == ["weights.bin"]  # no temporary file left


def test_write_bytes_atomic_failure_leaves_the_old_file(tmp_path, monkeypatch):
    target = write_bytes_atomic(tmp_path / "episode.json", b"old")

    def disk_full(fd: int) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", disk_full)
    with pytest.raises(OSError, match="No space left"):
        write_bytes_atomic(target, b"new")
    assert target.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["episode.json"]


@pytest.mark.skipif(os.name != "posix", reason="POSIX permission bits")
def test_atomic_writes_get_the_permissions_of_a_plain_open(tmp_path):
    plain = tmp_path / "plain"
    plain.write_bytes(b"")
    assert write_bytes_atomic(tmp_path / "atomic", b"").stat().st_mode == plain.stat().st_mode  # not mkstemp's 0o600


def test_bad_records_name_the_problem(tmp_path):
    with pytest.raises(RecordError, match="not valid JSON"):
        EpisodeRecord.from_json("{")
    data = make_episode().to_dict()
    data["schema"] = 99
    with pytest.raises(RecordError, match="schema 99"):
        EpisodeRecord.from_dict(data)
    data = make_episode().to_dict()
    del data["steps"][0]["outcome"]
    with pytest.raises(RecordError, match="missing key 'outcome'"):
        EpisodeRecord.from_dict(data)
    data = make_episode().to_dict()
    data["steps"][0]["outcome"] = "exploded"
    with pytest.raises(RecordError, match="malformed step record"):
        EpisodeRecord.from_dict(data)
    broken = tmp_path / "broken.json"
    broken.write_text("[1, 2")
    with pytest.raises(RecordError, match="broken.json"):
        EpisodeRecord.load(broken)
    with pytest.raises(RecordError, match="cannot read"):
        EpisodeRecord.load(tmp_path / "missing.json")


def test_an_edited_record_no_longer_matches_its_digest():
    """issue 17, finding 4: an outcome flipped or a step removed after writing is refused; a
    record written before digests existed (none in it) is read as it is."""
    text = make_episode().to_json()
    data = json.loads(text)
    assert len(data["sha256"]) == 64 and EpisodeRecord.from_json(text).n_steps == len(data["steps"])
    flipped = json.loads(text)
    flipped["steps"][-1]["outcome"] = "target_retrieved" if flipped["steps"][-1]["outcome"] != "target_retrieved" else "grasp_missed"
    shortened = json.loads(text)
    shortened["steps"] = shortened["steps"][:-1]
    for edited in (flipped, shortened):
        with pytest.raises(RecordError, match="does not match its sha256"):
            EpisodeRecord.from_json(json.dumps(edited))
    legacy = {k: v for k, v in data.items() if k != "sha256"}
    assert EpisodeRecord.from_json(json.dumps(legacy)).n_steps == len(data["steps"])
