import json

import numpy as np
import pytest

from unveiler.training.data import load_demonstrations, shard_meta
from unveiler.training.demonstrations import DemoConfig, collect

pytestmark = pytest.mark.sim


def test_collect_keeps_successful_attempts_and_resumes(tmp_path):
    config = DemoConfig(teacher="oracle", episodes=3, n_objects=(2, 5), occlusions=("partial",), max_steps=5, executor={"variant": "clearance"})
    manifest = collect(config, tmp_path, workers=1, progress=False)
    assert manifest["episodes"] == 3 and manifest["kept"] > 0 and manifest["errors"] == 0
    assert manifest["seeds"] == config.seeds() and all(s < 1_000_000_000 for s in manifest["seeds"])  # training seeds
    demos = load_demonstrations(tmp_path)
    assert len(demos) == manifest["kept"]
    for d in demos:
        n = d.masks.shape[0]
        assert d.masks.dtype == np.bool_ and d.heightmap.shape == (100, 100)
        assert 0 <= d.label < n and np.isclose(d.teacher_probs.sum(), 1.0, atol=1e-5)
        assert d.label in d.acceptable  # the oracle teaches from its own acceptable set
        assert d.outcome in ("target_retrieved", "obstacle_removed", "wrong_object_removed")
        assert 0 <= d.grasp_bin < 16 and 0.02 <= d.grasp_aperture <= 0.10
    # Missing shards are collected again on resume (here by two worker processes, each with its
    # own simulator); the others are left alone.
    shards = sorted(tmp_path.glob("episode-*.npz"))
    stamp = shards[1].stat().st_mtime_ns
    shards[0].unlink()
    shards[2].unlink()
    again = collect(config, tmp_path, workers=2, progress=False)
    assert again["kept"] == manifest["kept"] and shards[1].stat().st_mtime_ns == stamp and again["errors"] == 0
    assert again["throughput"]["episodes_this_run"] == 2
    assert shard_meta(shards[0])["seed"] == config.seeds()[0]
    assert json.loads((tmp_path / "manifest.json").read_text())["config"]["teacher"] == "oracle"


def test_evaluation_seeds_and_unknown_teachers_are_refused():
    with pytest.raises(ValueError, match="evaluation seeds are never used"):
        DemoConfig(split="eval")
    with pytest.raises(ValueError, match="teacher"):
        DemoConfig(teacher="clip")


def test_dagger_keeps_teacher_labels_on_the_learners_states(tmp_path):
    config = DemoConfig(
        teacher="oracle", episodes=2, n_objects=(3, 5), occlusions=("partial",), max_steps=3, executor={"variant": "clearance"}, learner="random+analytic"
    )
    manifest = collect(config, tmp_path, workers=1, progress=False)
    demos = load_demonstrations(tmp_path)
    assert manifest["errors"] == 0 and len(demos) == manifest["kept"] > 0
    assert all(d.outcome == "dagger" and d.label in d.acceptable for d in demos)  # oracle labels, learner's states
    assert shard_meta(next(tmp_path.glob("episode-*.npz")))["learner"] == "random+analytic"
    with pytest.raises(ValueError, match="selector\\+executor"):
        DemoConfig(learner="sre")


@pytest.mark.parametrize("learner", [None, "random+analytic"], ids=["teacher", "dagger"])
def test_every_executed_push_grasp_of_a_collection_is_also_an_outcome(tmp_path, learner):
    """Issue 19, item 1: a demonstration or DAgger collection labels every attempt it executes,
    not only the kept successes."""
    from unveiler.training.outcomes import RESULTS

    outcomes = tmp_path / "outcomes"
    config = DemoConfig(
        teacher="oracle",
        episodes=2,
        n_objects=(3, 5),
        occlusions=("partial",),
        max_steps=4,
        executor={"variant": "clearance"},
        learner=learner,
        outcomes=str(outcomes),
    )
    manifest = collect(config, tmp_path / "demos", workers=1, progress=False)
    assert manifest["errors"] == 0
    shards = sorted(outcomes.glob("episode-*.npz"))
    assert sorted(int(p.stem.split("-")[1]) for p in shards) == sorted(config.seeds())
    attempts = load_demonstrations(outcomes)
    assert len(attempts) == sum(shard_meta(p)["kept"] for p in shards) > 0
    assert all(a.result in RESULTS and a.explore == ("analytic" if learner is None else "policy") for a in attempts)
    steps = sum(shard_meta(p)["steps"] for p in sorted((tmp_path / "demos").glob("episode-*.npz")))
    assert len(attempts) <= steps
    if learner is None:  # every kept demonstration is one of the attempts that lifted its object
        lifted = sum(a.result == "lifted_named" for a in attempts)
        assert lifted >= manifest["kept"]
