"""The grasp ceiling's probes as outcome shards (``unveiler probe-outcomes``): every executed
attempt of a probed state becomes an example of that state, meant for the object it was."""

import json
from dataclasses import asdict

import pytest

from unveiler.core.seeding import split_seed
from unveiler.eval.cases import shipped_cases
from unveiler.eval.grasp_ceiling import CeilingConfig
from unveiler.training.data import load_demonstrations
from unveiler.training.probe_outcomes import read_probes


def probe_line(case="a.json", **extra):
    """One record line as ``unveiler grasp-ceiling`` writes it, with one missed attempt."""
    attempt = {"source": "top", "outcome": "grasp_missed", "lifted": False, "rotation_bin": 3, "pixel": [40, 50], "aperture": 0.05}
    return {"case": case, "named": 0, "n_objects": 3, "attempts": [attempt], "config": asdict(CeilingConfig()), **extra}


def write_lines(path, *lines):
    path.write_text("".join((line if isinstance(line, str) else json.dumps(line)) + "\n" for line in lines))
    return path


def test_records_that_are_not_probes_or_of_another_gripper_are_named(tmp_path):
    path = tmp_path / "cases.jsonl"
    lines = [probe_line(), {"error": "SimulationFault: boom", "attempts": []}, probe_line("b.json", no_valid_action="none"), '{"case": "c.json", "na']
    by_case, torn = read_probes([write_lines(path, *lines)], "compact")
    assert list(by_case) == ["a.json"] and torn == 1  # a line cut short by a stop is skipped, as grasp-ceiling skips it
    (executed,) = by_case["a.json"][0]["executed"]
    assert executed[1:] == (0, "top")
    with pytest.raises(ValueError, match="'compact' gripper, not 'household'"):
        read_probes([path], "household")
    with pytest.raises(ValueError, match="line 1 lacks"):
        read_probes([write_lines(path, {"case": "a.json"})], "compact")
    bad = probe_line()
    bad["attempts"][0]["outcome"] = "exploded"
    with pytest.raises(ValueError, match="line 2: outcome 'exploded' is none of"):
        read_probes([write_lines(path, probe_line(), bad)], "compact")
    bad["attempts"][0].update(outcome="grasp_missed", rotation_bin=16)
    with pytest.raises(ValueError, match="rotation_bin must be an integer in 0..15"):
        read_probes([write_lines(path, bad)], "compact")
    with pytest.raises(FileNotFoundError, match="absent"):
        read_probes([tmp_path / "absent.jsonl"], "compact")


def test_cases_are_checked_before_anything_is_written(tmp_path, monkeypatch):
    from unveiler.training.probe_outcomes import probe_outcomes

    monkeypatch.chdir(tmp_path)
    shipped = json.loads((shipped_cases() / "9-12-partial" / "case-2000040000.json").read_text())
    seed = split_seed("val", 3)
    for name in ("one.json", "two.json"):
        (tmp_path / name).write_text(json.dumps({**shipped, "seed": seed}))
    records = write_lines(tmp_path / "cases.jsonl", probe_line("one.json"), probe_line("two.json"))
    with pytest.raises(ValueError, match="share the scene seed"):
        probe_outcomes([records], tmp_path / "out", progress=False)
    write_lines(records, probe_line(str(shipped_cases() / "9-12-partial" / "case-2000040000.json")))
    with pytest.raises(ValueError, match="evaluation-split"):
        probe_outcomes([records], tmp_path / "out", progress=False)
    write_lines(records, probe_line("absent.json"))
    with pytest.raises(ValueError, match="absent.json, named by the probe records, does not load"):
        probe_outcomes([records], tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()
    (tmp_path / "explored").mkdir()
    (tmp_path / "explored" / "manifest.json").write_text(json.dumps({"kind": "outcomes", "config": {"gripper": "compact"}}))
    write_lines(records, probe_line("one.json"))
    with pytest.raises(ValueError, match="holds another collection"):
        probe_outcomes([records], tmp_path / "explored", progress=False)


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
    executed = lambda a: a.get("pixel") is not None and a["outcome"] not in ("no_valid_action", "sim_fault")  # noqa: E731
    attempts = [(a, line["named"]) for line in (probed, every) for a in line["attempts"] if executed(a)]
    attempts += [(o, o["index"]) for o in every["objects"] if executed(o)]
    assert manifest["attempts"] == len(demos) == len(attempts) and manifest["seeds"] == [seed]
    for d, (a, meant) in zip(demos, attempts):
        assert (d.seed, d.label, d.grasp_bin, tuple(d.grasp_pixel), d.outcome) == (seed, meant, a["rotation_bin"], tuple(a["pixel"]), a["outcome"])
        assert d.grasp_aperture == pytest.approx(a["aperture"]) and (d.result == "lifted_named") == a["lifted"]
        assert d.explore == a.get("source", "object")
    # A second run keeps the shard; one from other records is written again.
    shard = tmp_path / "out" / f"episode-{seed}.npz"
    written = shard.stat().st_ino  # a shard written again is a new file renamed into place
    assert probe_outcomes(records, tmp_path / "out", progress=False)["attempts"] == len(demos) and shard.stat().st_ino == written
    assert probe_outcomes(records[:1], tmp_path / "out", progress=False)["attempts"] == len(probed["attempts"])
    assert len(load_demonstrations(tmp_path / "out")) == len(probed["attempts"])
