import json

import pytest

from unveiler.cli import shipped_cases
from unveiler.core.records import EpisodeRecord
from unveiler.eval.rollouts import Job, PolicySpec, case_files, run_jobs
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
    jobs = [Job(policy, c, tmp_path / "out" / f"{c.stem}.json", max_steps=4) for c in [*cases, bad_case]]
    records = run_jobs(jobs, workers=1, progress=False)
    assert len(records) == 3
    assert records[2].error is not None and "reset" in records[2].error  # the broken case fails alone
    assert all(r.error is None for r in records[:2])
    # Remove one record: a second run reruns that episode only and gets the same result.
    first = EpisodeRecord.load(jobs[0].output).to_dict()
    jobs[0].output.unlink()
    stamp = jobs[1].output.stat().st_mtime_ns
    again = run_jobs(jobs, workers=2, progress=False)
    assert jobs[1].output.stat().st_mtime_ns == stamp
    rerun = again[0].to_dict()["steps"]
    assert [(s["outcome"], s["selection"]["index"], s["plan"]["grasp"]) for s in rerun] == [
        (s["outcome"], s["selection"]["index"], s["plan"]["grasp"]) for s in first["steps"]
    ]  # the same episode replays exactly (timings aside)


def test_policy_names_carry_component_options():
    spec = PolicySpec.parse("sre+fcn[collision_check=false,descent_margin=0.01,config=compact]")
    assert (spec.selector, spec.executor, spec.selector_config) == ("sre", "fcn", {})
    assert spec.executor_config == {"collision_check": False, "descent_margin": 0.01, "config": "compact"}
    assert spec.label == "sre+fcn[collision_check=false,config=compact,descent_margin=0.01]"
    assert PolicySpec.parse(spec.label) == spec
    assert PolicySpec.parse("random[seed=3]+analytic").selector_config == {"seed": 3}
    for bad in ("sre+fcn[collision_check]", "sre+fcn[x=1", "sre", "+fcn"):
        with pytest.raises(ValueError):
            PolicySpec.parse(bad)
