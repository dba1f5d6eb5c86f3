import json
import os

import pytest

import unveiler.sim.pool
from unveiler.core.episode_store import EpisodeStore, StoreBusyError
from unveiler.core.policy_spec import PolicySpec
from unveiler.eval.cases import shipped_cases
from unveiler.eval.rollouts import Job, _failed, case_files, load_finished, record_key, run_jobs, store_path
from unveiler.sim.scenes import SceneCase

pytestmark = pytest.mark.sim


def test_shipped_cases_cover_the_grid():
    for condition in ("2-6-partial", "2-6-full", "6-9-partial", "6-9-full", "9-12-partial", "9-12-full"):
        files = case_files(shipped_cases() / condition)
        assert len(files) >= 30
        case = SceneCase.load(files[0])
        lo, hi = (int(v) for v in condition.split("-")[:2])
        assert case.spec["occlusion"] == condition.split("-")[2] and case.spec["n_objects"] == [lo, hi]
        assert case.seed >= 2_000_000_000  # the evaluation split's seeds


def test_runs_resume_and_keep_faults_local(tmp_path):
    cases = case_files(shipped_cases() / "2-6-partial")[:2]
    bad_case = tmp_path / "case-999.json"
    bad_case.write_text(json.dumps({"schema": 1, "objects": [], "target": 0}))
    policy = PolicySpec.parse("heuristic+analytic")
    store = store_path(tmp_path / "episodes", policy)
    jobs = [Job(policy, c, store, max_steps=4, info={"condition": "2-6-partial"}) for c in [*cases, bad_case]]
    records = run_jobs(jobs, workers=1, progress=False)
    assert len(records) == 3
    assert records[2].error is not None and "reset" in records[2].error  # the broken case fails alone
    assert all(r.error is None for r in records[:2])
    contents = EpisodeStore(store).scan()  # complete: compacted to one member, in job order
    assert contents.members == 1 and [r.episode_id for r in contents.records] == [j.episode_id for j in jobs]
    # A run killed while appending the first case's record, after the second's was written: the
    # store ends in a cut-off member. A rerun (in worker processes) runs the missing episodes only.
    store.unlink()
    EpisodeStore(store).append([records[1]])
    intact = store.read_bytes()
    EpisodeStore(store).append([records[0]])
    store.write_bytes(store.read_bytes()[: len(intact) + 40])
    again = run_jobs(jobs, workers=2, progress=False)
    assert again[1].to_dict() == records[1].to_dict()  # taken from the store, timings and all
    assert [(s["outcome"], s["selection"]["index"], s["plan"]["grasp"]) for s in again[0].to_dict()["steps"]] == [
        (s["outcome"], s["selection"]["index"], s["plan"]["grasp"]) for s in records[0].to_dict()["steps"]
    ]  # the same episode replays exactly (timings aside)
    assert again[0].steps[0].timings != records[0].steps[0].timings  # ... and it was run again
    contents = EpisodeStore(store).scan()
    assert contents.members == 1 and contents.dropped_bytes == 0 and len(contents.records) == 3
    assert [r.to_dict() for r in run_jobs(jobs, progress=False)] == [r.to_dict() for r in again]  # nothing left to run


def test_a_record_counts_only_for_its_own_case_condition_and_cap(tmp_path):
    policy = PolicySpec.parse("heuristic+analytic")
    cases = case_files(shipped_cases() / "2-6-partial")[:2]
    store = store_path(tmp_path, policy)
    job = Job(policy, cases[0], store, 4, {"condition": "2-6-partial"})
    assert load_finished(job) is None  # no store yet
    others = [
        Job(policy, cases[1], store, 4, {"condition": "2-6-partial"}),  # another case
        Job(policy, cases[0], store, 6, {"condition": "2-6-partial"}),  # another step cap
        Job(policy, cases[0], store, 4, {"condition": "2-6-full"}),  # the same file name in another condition
        Job(PolicySpec.parse("random+analytic"), cases[0], store, 4, {"condition": "2-6-partial"}),  # another policy
        Job(PolicySpec.parse("heuristic+analytic", fallback=False), cases[0], store, 4, {"condition": "2-6-partial"}),  # --no-fallback
    ]
    EpisodeStore(store).append([_failed(other, "stand-in") for other in others])
    assert load_finished(job) is None
    EpisodeStore(store).append([_failed(job, "stand-in")])
    assert load_finished(job).episode_id == job.episode_id and load_finished(job).error == "stand-in"
    assert [record_key(r) for r in EpisodeStore(store).read()] == [j.key for j in [*others, job]]


def test_a_runs_records_stay_after_those_of_other_settings(tmp_path):
    # A store holding a record of the same case under another setting (here another step cap,
    # as another segmenter's would be): after the run, the run's record comes last, so the
    # readers that take a case's last record (compare-runs, benchmark-report) read this run's.
    policy = PolicySpec.parse("heuristic+analytic")
    case = case_files(shipped_cases() / "2-6-partial")[0]
    store = store_path(tmp_path, policy)
    job = Job(policy, case, store, 4, {"condition": "2-6-partial"})
    other = Job(policy, case, store, 6, {"condition": "2-6-partial"})
    EpisodeStore(store).append([_failed(other, "stand-in")])
    run_jobs([job], progress=False)
    contents = EpisodeStore(store).scan()
    assert contents.members == 1 and [record_key(r) for r in contents.records] == [other.key, job.key]


class CountedEnv:
    """Stands in for ClutterEnv in the simulator pool: counts the simulators built."""

    built = 0

    def __init__(self) -> None:
        CountedEnv.built += 1

    def close(self) -> None:
        pass


def test_a_fully_resumed_run_builds_no_simulator_and_a_second_writer_is_refused(tmp_path, monkeypatch):
    policy = PolicySpec.parse("heuristic+analytic")
    jobs = [Job(policy, case, store_path(tmp_path, policy), 4, {"condition": "2-6-partial"}) for case in case_files(shipped_cases() / "2-6-partial")[:2]]
    EpisodeStore(jobs[0].store).append([_failed(job, "stand-in") for job in jobs])
    monkeypatch.setattr(unveiler.sim.pool, "ClutterEnv", CountedEnv)
    monkeypatch.setattr(CountedEnv, "built", 0)
    # Error records are taken as finished only with keep_errors (by default their episodes run again: issue 17, finding 3).
    assert [r.error for r in run_jobs(jobs, workers=1, progress=False, keep_errors=True)] == ["stand-in"] * 2 and CountedEnv.built == 0
    # Another run writing the same store: refused before anything runs, the store untouched.
    before = jobs[0].store.read_bytes()
    with EpisodeStore(jobs[0].store).writing():
        with pytest.raises(StoreBusyError, match="being written by another run"):
            run_jobs(jobs, workers=1, progress=False)
    assert jobs[0].store.read_bytes() == before


class ExitingSelector:
    """A selector whose process dies when asked to select (a crash in native code, say)."""

    def select(self, obs):
        os._exit(7)


def test_a_job_that_kills_its_worker_costs_that_job_only(tmp_path):
    cases = case_files(shipped_cases() / "2-6-partial")[:2]
    good = PolicySpec.parse("heuristic+analytic")
    dying = PolicySpec.parse(f"{__name__}:ExitingSelector+analytic")
    jobs = [Job(policy, case, store_path(tmp_path, policy), 2) for policy, case in [(good, cases[0]), (dying, cases[0]), (good, cases[1])]]
    records = run_jobs(jobs, workers=2, progress=False)
    assert records[1].error is not None and "died" in records[1].error and "exit code 7" in records[1].error
    assert records[0].error is None and records[2].error is None and records[0].n_steps >= 1
