"""The cross-tier benchmark report: it reads stored records, tests the paper's orderings pair by
pair and checks whether the heuristic falls 25 points below the best method (issue 18)."""

import pytest

from tests.eval.test_protocol import step
from unveiler.core.episode_store import EpisodeStore
from unveiler.core.policy_spec import PolicySpec
from unveiler.core.records import EpisodeRecord
from unveiler.core.types import Outcome
from unveiler.eval.benchmark import benchmark_report, experiment_records, ordering_lines, separation_lines
from unveiler.eval.experiments import load_experiment
from unveiler.eval.rollouts import store_path

SPEC = """
[experiment]
name = "bench"
table = "main"
title = "t"
episodes = 20
max_steps = 6
conditions = ["9-12-partial"]
tier = "household"
out = "{out}"

[[methods]]
name = "Heur"
policy = "heuristic+fcn"

[[methods]]
name = "PPG"
policy = "target+ppg"

[[methods]]
name = "SRE IL + PPO"
policy = "sre+fcn"
"""


def _record(policy: str, case: int, success: bool, n_steps: int, max_steps: int = 15, gripper: str | None = "household") -> EpisodeRecord:
    """A record as the runner writes it for the household spec (its tier's gripper); ``gripper``
    None: a record from before there were several grippers (played with the compact one)."""
    steps = [step(t, 1, Outcome.GRASP_MISSED) for t in range(n_steps - 1)]
    steps.append(step(n_steps - 1, 0, Outcome.TARGET_RETRIEVED if success else Outcome.GRASP_MISSED, acceptable=(0,), grasped=0 if success else None))
    info = {"policy": policy, "condition": "9-12-partial", "case": f"case-{case}.json", "fallback": True}
    if gripper is not None:
        info["gripper"] = gripper
    return EpisodeRecord(f"{policy}/case-{case}", None, max_steps, tuple(steps), info=info)


def _write(tmp_path, successes: dict[str, list[tuple[bool, int]]]):
    spec = tmp_path / "bench.toml"
    spec.write_text(SPEC.format(out=(tmp_path / "out").as_posix()))
    experiment = load_experiment(spec)
    for method in experiment.methods:
        records = [_record(method.policy.label, i, ok, n) for i, (ok, n) in enumerate(successes[method.name])]
        EpisodeStore(store_path(experiment.out / "episodes", method.policy)).append(records)
    return spec, experiment


def test_orderings_and_separation_come_from_paired_tests(tmp_path):
    # 20 cases: the full method succeeds on all within 3 steps; the heuristic on the first 10,
    # one of them only at step 8 (a success at cap 15, a failure at the 6-attempt protocol);
    # PPG on the first 9 (all of them the heuristic's too: 1 discordant pair, not significant).
    heur = [(True, 2)] * 9 + [(True, 8)] + [(False, 6)] * 10
    ppg = [(True, 2)] * 9 + [(False, 6)] * 11
    full = [(True, 3)] * 20
    spec, experiment = _write(tmp_path, {"Heur": heur, "PPG": ppg, "SRE IL + PPO": full})
    records = experiment_records(experiment)
    assert {m: len(r["9-12-partial"]) for m, r in records.items()} == {"Heur": 20, "PPG": 20, "SRE IL + PPO": 20}
    assert all(r.max_steps == 6 for rs in records.values() for r in rs["9-12-partial"])

    lines = ordering_lines(records)
    assert lines[0].startswith("- **SRE IL + PPO > Heur** holds in 1 of 1") and "b=11, c=0" in lines[0]
    assert lines[1].startswith("- **Heur > PPG** holds in 0 of 1") and "not significant" in lines[1]
    at_15 = ordering_lines(experiment_records(experiment, 15))
    assert "b=10, c=0" in at_15[0]

    separation = separation_lines(records)
    assert len(separation) == 1 and "55.0 points (separates" in separation[0] and "Heur 45.0 %" in separation[0]

    report = benchmark_report([spec], "unveiler benchmark-report bench.toml")
    assert "## household tier" in report and "paper Unveiler % / steps" in report
    assert "| 9-12 | partial | 45.0 / 4.20 | 45.0 / 4.20 | 100.0 / 3.00 | 50.0 / 3.40 | 4.4 / 4.00 | 92.6 / 2.86 | 20 |" in report


def test_a_condition_without_records_is_left_out_not_invented(tmp_path):
    spec, experiment = _write(tmp_path, {"Heur": [(True, 2)] * 3, "PPG": [], "SRE IL + PPO": [(True, 2)] * 3})
    records = experiment_records(experiment)
    assert ordering_lines(records)[1] == "- **Heur > PPG** holds in 0 of 0 conditions: ."
    assert PolicySpec.parse("heuristic+fcn").label in EpisodeStore(store_path(experiment.out / "episodes", experiment.methods[0].policy)).read()[0].episode_id


def test_scene_table_counts_the_seeds_that_gave_up(tmp_path):
    import json
    import shutil

    from unveiler.eval.benchmark import scene_table
    from unveiler.eval.cases import FAILED_SEEDS, shipped_cases

    folder = tmp_path / "9-12-full"
    folder.mkdir()
    for path in sorted((shipped_cases() / "9-12-full").glob("case-*.json"))[:3]:
        shutil.copy(path, folder)
    (folder / FAILED_SEEDS).write_text(json.dumps({"7": "no scene met 'full' occlusion"}))
    table = scene_table(tmp_path, 100)
    assert "| 9-12-full | 3 | 3 / 4 (75.0 %) |" in table and "2-6-partial" not in table


def test_benchmark_report_command_writes_the_report(tmp_path, capsys):
    from unveiler.cli import main

    spec, _ = _write(tmp_path, {"Heur": [(False, 6)] * 4, "PPG": [(False, 6)] * 4, "SRE IL + PPO": [(True, 2)] * 4})
    out = tmp_path / "benchmark.md"
    assert main(["benchmark-report", str(spec), "--out", str(out)]) == 0
    text = out.read_text()
    assert text.startswith("# The benchmark") and "Made by `unveiler benchmark-report" in text and "SRE IL + PPO > Heur** holds in 0 of 1" in text
    with pytest.raises(SystemExit, match="no experiment spec"):
        main(["benchmark-report", str(tmp_path / "missing.toml"), "--out", str(out)])


def test_a_rerun_supersedes_and_a_shorter_cap_is_left_out(tmp_path):
    """The store is append-only: a case's last record counts, and an episode run under a
    smaller cap than the report's is not shown as if it had that cap."""
    spec, experiment = _write(tmp_path, {"Heur": [(False, 6)] * 2, "PPG": [(True, 2)] * 2, "SRE IL + PPO": [(True, 2)] * 2})
    heur = experiment.methods[0]
    EpisodeStore(store_path(experiment.out / "episodes", heur.policy)).append(
        [_record(heur.policy.label, 0, True, 3), _record(heur.policy.label, 1, True, 2, max_steps=4)]
    )
    records = experiment_records(experiment)
    assert [r.success for r in records["Heur"]["9-12-partial"]] == [True, False]
    assert [r.max_steps for r in records["Heur"]["9-12-partial"]] == [6, 6]


def test_records_of_another_gripper_are_left_out(tmp_path):
    """A household spec reads its tier's gripper's records: a later record of the same case played
    with the compact gripper (or one from before grippers were recorded) does not replace it."""
    spec, experiment = _write(tmp_path, {"Heur": [(False, 6)] * 2, "PPG": [(True, 2)] * 2, "SRE IL + PPO": [(True, 2)] * 2})
    heur = experiment.methods[0]
    EpisodeStore(store_path(experiment.out / "episodes", heur.policy)).append(
        [_record(heur.policy.label, 0, True, 3, gripper="compact"), _record(heur.policy.label, 1, True, 2, gripper=None)]
    )
    records = experiment_records(experiment)
    assert [r.success for r in records["Heur"]["9-12-partial"]] == [False, False]
    assert all(r.info["gripper"] == "household" for r in records["Heur"]["9-12-partial"])
