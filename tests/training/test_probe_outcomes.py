"""The grasp ceiling's probes as outcome shards (``unveiler probe-outcomes``): every executed
attempt of a probed state becomes an example of that state, meant for the object it was."""

import json
from dataclasses import asdict

import numpy as np
import pytest

from unveiler.core.seeding import split_seed
from unveiler.eval.cases import shipped_cases
from unveiler.eval.grasp_ceiling import CeilingConfig
from unveiler.training.data import load_demonstrations
from unveiler.training.probe_outcomes import read_probes


def test_records_that_are_not_probes_or_of_another_gripper_are_named(tmp_path):
    path = tmp_path / "cases.jsonl"
    good = {"case": "a.json", "named": 0, "n_objects": 3, "attempts": [], "config": asdict(CeilingConfig())}
    lines = [good, {"error": "SimulationFault: boom", "attempts": []}, {**good, "case": "b.json", "no_valid_action": "none"}]
    path.write_text("\n".join(json.dumps(line) for line in lines) + "\n")
    assert list(read_probes([path], "compact")) == ["a.json"]
    with pytest.raises(ValueError, match="'compact' gripper, not 'household'"):
        read_probes([path], "household")
    path.write_text('{"case": "a.json"}\n')
    with pytest.raises(ValueError, match="line 1 lacks"):
        read_probes([path], "compact")
    path.write_text("not json\n")
    with pytest.raises(ValueError, match="line 1 is not JSON"):
        read_probes([path], "compact")
    with pytest.raises(FileNotFoundError, match="absent"):
        read_probes([tmp_path / "absent.jsonl"], "compact")


@pytest.mark.sim
def test_every_executed_attempt_becomes_an_example_of_its_state(tmp_path, monkeypatch):
    from unveiler.eval.grasp_ceiling import grasp_ceiling
    from unveiler.training.probe_outcomes import probe_outcomes

    monkeypatch.chdir(tmp_path)  # the records name their cases relative to the folder they ran in
    folder = tmp_path / "9-12-partial"
    folder.mkdir()
    shipped = json.loads((shipped_cases() / "9-12-partial" / "case-2000040000.json").read_text())
    seed = split_seed("val", 7)
    (folder / f"case-{seed}.json").write_text(json.dumps({**shipped, "seed": seed}))
    grasp_ceiling([folder], tmp_path / "probe", CeilingConfig(samples=2, analytic=1), command="test", progress=False)
    grasp_ceiling([folder], tmp_path / "objects", CeilingConfig(samples=0, analytic=0, every_object=True), command="test", progress=False)
    records = [tmp_path / "probe" / "cases.jsonl", tmp_path / "objects" / "cases.jsonl"]
    (probed,), (every,) = ([json.loads(line) for line in r.read_text().splitlines()] for r in records)
    manifest = probe_outcomes(records, tmp_path / "out", progress=False)
    demos = load_demonstrations(tmp_path / "out")
    attempts = [(a, line["named"]) for line in (probed, every) for a in line["attempts"]] + [(o, o["index"]) for o in every["objects"] if o.get("pixel")]
    assert manifest["attempts"] == len(demos) == len(attempts) and manifest["seeds"] == [seed]
    for d, (a, meant) in zip(demos, attempts):
        assert (d.seed, d.label, d.grasp_bin, tuple(d.grasp_pixel), d.outcome) == (seed, meant, a["rotation_bin"], tuple(a["pixel"]), a["outcome"])
        assert d.grasp_aperture == pytest.approx(a["aperture"]) and (d.result == "lifted_named") == a["lifted"]
        assert d.explore == a.get("source", "object")
    assert np.array_equal(demos[0].heightmap, demos[-1].heightmap)  # one state, rebuilt once
    # A second run keeps the shard; one from other records is written again.
    shard = tmp_path / "out" / f"episode-{seed}.npz"
    written = shard.stat().st_mtime_ns
    assert probe_outcomes(records, tmp_path / "out", progress=False)["attempts"] == len(demos) and shard.stat().st_mtime_ns == written
    assert probe_outcomes(records[:1], tmp_path / "out", progress=False)["attempts"] == len(probed["attempts"])
    assert len(load_demonstrations(tmp_path / "out")) == len(probed["attempts"])
    # A case of the shipped (evaluation) seeds is refused.
    shipped_record = tmp_path / "shipped.jsonl"
    shipped_record.write_text(json.dumps({**probed, "case": str(shipped_cases() / "9-12-partial" / "case-2000040000.json")}) + "\n")
    with pytest.raises(ValueError, match="evaluation-split"):
        probe_outcomes([shipped_record], tmp_path / "refused", progress=False)
