"""Evaluations with perception in the loop (issue 20, item 4): a job's mask source is part of
what its record must match, the simulator it is played on must take its masks from there, and
``unveiler eval --masks`` passes the source on."""

import hashlib
import pickle
from dataclasses import asdict
from importlib import resources
from pathlib import Path
from types import SimpleNamespace

import pytest

from unveiler.cli import main
from unveiler.core.episode_store import EpisodeStore
from unveiler.core.policy_spec import PolicySpec
from unveiler.core.records import EpisodeRecord
from unveiler.eval.cases import shipped_cases
from unveiler.eval.conditions import Condition
from unveiler.eval.protocol import EvalPlan
from unveiler.eval.rollouts import Job, _failed, load_finished, play_job, record_key, record_problem, run_jobs, store_path
from unveiler.perception.learned_segmenter import SHIPPED_WEIGHTS
from unveiler.perception.segmentation import DepthSegmenter, mask_source_settings, mask_source_weights
from unveiler.perception.target_matching import TargetMatcher
from unveiler.sim.pool import simulator_pool

POLICY = PolicySpec.parse("heuristic+analytic")
CONDITION = Condition.parse("9-12-partial")


def jobs_by_source(tmp_path, sources=("true", "depth")):
    case = tmp_path / "case-7.json"
    return {s: Job(POLICY, case, tmp_path / "s.jsonl.gz", 6, {"condition": CONDITION.name}, masks=s) for s in sources}


def test_the_mask_source_is_part_of_a_jobs_key_and_record(tmp_path):
    jobs = jobs_by_source(tmp_path, ("true", "segmenter", "learned", "depth"))
    assert len({job.key for job in jobs.values()}) == 4 and [job.key[-3] for job in jobs.values()] == list(jobs)
    assert Job(POLICY, tmp_path / "case-7.json", tmp_path / "s.jsonl.gz").masks == "true"  # the default: the simulator's masks
    for source, job in jobs.items():
        record = EpisodeRecord(job.episode_id, None, 6, (), info=job.meta)
        assert job.meta["masks"] == source and record_key(record) == job.key
        assert record_problem(job, record, None) is None


def test_a_learned_segmenters_weights_are_part_of_the_key_and_record(tmp_path):
    """A record played with other segmenter weights (or before the weights were kept) is not
    taken for a job after the segmenter was retrained; masks from code alone carry no hash."""
    shipped = hashlib.sha256(Path(str(resources.files("unveiler.assets") / "weights" / SHIPPED_WEIGHTS)).read_bytes()).hexdigest()
    jobs = jobs_by_source(tmp_path, ("true", "depth", "learned", "segmenter"))
    assert mask_source_weights("learned") == shipped and mask_source_weights("true") is None and mask_source_weights("depth") is None
    assert "segmenter_sha256" not in jobs["true"].meta and "segmenter_sha256" not in jobs["depth"].meta
    job = jobs["learned"]
    assert job.meta["segmenter_sha256"] == shipped and job.key[-2] == shipped
    for weights in ("0" * 64, None):
        info = {k: v for k, v in job.meta.items() if k != "segmenter_sha256"}
        if weights is not None:
            info["segmenter_sha256"] = weights
        record = EpisodeRecord(job.episode_id, None, 6, (), info=info)
        assert record_key(record) != job.key
        assert record_problem(job, record, None) == f"segmenter_sha256 {weights!r} is not the job's {shipped!r}"
    with pytest.raises(ValueError, match="mask source must be one of"):
        mask_source_weights("mask-rcnn")


def test_the_segmenter_and_matcher_settings_are_part_of_a_segmented_jobs_key_and_record(tmp_path):
    """A record segmented or matched with other settings (or before they were kept) is not
    taken for a job after a default changed; the simulator's masks need neither."""
    jobs = jobs_by_source(tmp_path, ("true", "depth", "learned"))
    assert mask_source_settings("true") is None and "perception" not in jobs["true"].meta and jobs["true"].key[-1] is None
    assert mask_source_settings("depth")["segmenter"] == {"type": "DepthSegmenter", **asdict(DepthSegmenter())}
    learned = mask_source_settings("learned")["segmenter"]
    assert learned["type"] == "LearnedSegmenter" and learned["min_seed_px"] == 15 and "weights" not in learned
    job = jobs["depth"]
    assert job.meta["perception"]["matcher"] == asdict(TargetMatcher())
    changed_matcher = {**job.meta["perception"], "matcher": {**job.meta["perception"]["matcher"], "part_min_score": 0.25}}
    changed_segmenter = {**job.meta["perception"], "segmenter": {**job.meta["perception"]["segmenter"], "min_area_px": 3}}
    for settings in (changed_matcher, changed_segmenter, None):
        info = {k: v for k, v in job.meta.items() if k != "perception"}
        if settings is not None:
            info["perception"] = settings
        record = EpisodeRecord(job.episode_id, None, 6, (), info=info)
        assert record_key(record) != job.key
        assert record_problem(job, record, None).startswith("perception ")
    reordered = {"matcher": job.meta["perception"]["matcher"], "segmenter": dict(reversed(list(job.meta["perception"]["segmenter"].items())))}
    same = EpisodeRecord(job.episode_id, None, 6, (), info={**job.meta, "perception": reordered})
    assert record_key(same) == job.key and record_problem(job, same, None) is None


def test_a_record_of_another_mask_source_is_named_as_such(tmp_path):
    jobs = jobs_by_source(tmp_path)
    depth_record = EpisodeRecord(jobs["depth"].episode_id, None, 6, (), info=jobs["depth"].meta)
    assert record_problem(jobs["true"], depth_record, None) == "masks 'depth' is not the job's 'true'"
    true_record = EpisodeRecord(jobs["true"].episode_id, None, 6, (), info=jobs["true"].meta)
    assert record_problem(jobs["depth"], true_record, None) == "masks 'true' is not the job's 'depth'"


def test_a_record_without_a_mask_source_was_played_on_the_simulators_masks(tmp_path):
    jobs = jobs_by_source(tmp_path)
    legacy = EpisodeRecord(jobs["true"].episode_id, None, 6, (), info={k: v for k, v in jobs["true"].meta.items() if k != "masks"})
    assert record_key(legacy) == jobs["true"].key != jobs["depth"].key
    assert record_problem(jobs["true"], legacy, None) is None
    assert record_problem(jobs["depth"], legacy, None) == "masks 'true' is not the job's 'depth'"


def test_a_store_serves_each_mask_source_its_own_record(tmp_path):
    jobs = jobs_by_source(tmp_path)
    EpisodeStore(jobs["true"].store).append([_failed(jobs["true"], "played on true masks")])
    assert load_finished(jobs["true"]).error == "played on true masks"
    assert load_finished(jobs["depth"]) is None  # the same case and policy, but not on segmented masks
    EpisodeStore(jobs["depth"].store).append([_failed(jobs["depth"], "played on depth masks")])
    assert load_finished(jobs["depth"]).error == "played on depth masks" and load_finished(jobs["true"]).error == "played on true masks"


def test_an_unknown_mask_source_is_refused(tmp_path):
    with pytest.raises(ValueError, match="mask source must be one of true, segmenter, learned, depth, got 'sam'"):
        Job(POLICY, tmp_path / "case-1.json", tmp_path / "s.jsonl.gz", masks="sam")
    with pytest.raises(ValueError, match="mask source must be one of"):
        EvalPlan((POLICY,), (CONDITION,), 1, 6, shipped_cases(), masks="sam")


@pytest.mark.parametrize(
    "job_source, env",
    [
        ("depth", SimpleNamespace(mask_source="true")),
        ("depth", SimpleNamespace()),  # an env without a mask source has the simulator's masks
        ("true", SimpleNamespace(mask_source="depth")),
        ("learned", SimpleNamespace(mask_source="segmenter")),  # the same network, but another name: another job
    ],
)
def test_a_job_is_not_played_on_a_simulator_with_other_masks(tmp_path, job_source, env):
    job = Job(POLICY, tmp_path / "case-1.json", tmp_path / "s.jsonl.gz", masks=job_source)
    with pytest.raises(ValueError, match=f"played with masks from '{job_source}', but the simulator's come from"):
        play_job(job, env)


def test_the_plan_gives_its_mask_source_to_every_job(tmp_path):
    plan = EvalPlan((POLICY,), (CONDITION,), 2, 6, shipped_cases(), masks="depth")  # with the decomposition's oracle runs
    jobs = plan.jobs(tmp_path)
    assert len(jobs) > 2 and {job.masks for job in jobs} == {"depth"} and {job.meta["masks"] for job in jobs} == {"depth"}
    assert {job.masks for job in EvalPlan((POLICY,), (CONDITION,), 1, 6, shipped_cases()).jobs(tmp_path)} == {"true"}


def test_the_pool_builds_its_simulators_with_the_mask_source():
    setup = pickle.loads(pickle.dumps(simulator_pool(2, masks="depth").setup))  # what a worker process receives
    assert setup.keywords["masks"] == "depth"
    assert simulator_pool(1).setup.keywords["masks"] == "true"


EVAL = ["eval", "--policies", "heuristic+analytic", "--conditions", CONDITION.name, "--episodes", "1", "--no-decomposition"]


def test_eval_passes_its_mask_source_to_the_plan(planned, tmp_path):
    assert main([*EVAL, "--out", str(tmp_path)]) == 2
    for source in ("segmenter", "learned", "depth"):
        assert main([*EVAL, "--masks", source, "--out", str(tmp_path)]) == 2
    assert [plan.masks for plan in planned] == ["true", "segmenter", "learned", "depth"]


def test_eval_refuses_an_unknown_mask_source(capsys, tmp_path):
    with pytest.raises(SystemExit) as exit_info:
        main([*EVAL, "--masks", "bogus", "--out", str(tmp_path)])
    assert exit_info.value.code == 2
    assert "argument --masks: invalid choice: 'bogus'" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_the_eval_help_lists_the_mask_sources(capsys):
    with pytest.raises(SystemExit):
        main(["eval", "--help"])
    assert "--masks {true,segmenter,learned,depth}" in capsys.readouterr().out


@pytest.mark.sim
def test_run_jobs_plays_each_mask_source_on_its_own_simulator(tmp_path):
    case = sorted((shipped_cases() / CONDITION.name).glob("case-*.json"))[0]
    store = store_path(tmp_path, POLICY)  # one store: both sources' records of the case lie side by side
    jobs = [Job(POLICY, case, store, 1, {"condition": CONDITION.name}, masks=source) for source in ("depth", "true")]
    records = run_jobs(jobs, workers=1, progress=False)
    # No error: play_job found each simulator's mask source to be its job's (it refuses another).
    assert [r.error for r in records] == [None, None] and [r.info["masks"] for r in records] == ["depth", "true"]
    assert all(r.n_steps == 1 for r in records)
    again = run_jobs(jobs, workers=1, progress=False)
    assert again.summary.resumed == 2

    def played(record):
        return record.info, [(s["outcome"], s["selection"]["index"], s["plan"]["grasp"]) for s in record.to_dict()["steps"]]

    assert [played(r) for r in again] == [played(r) for r in records]  # taken from the store
