"""``unveiler eval --record-outcomes``: a played episode also writes its executed push-grasps as an
outcome shard, and training refuses outcomes of the evaluation scenes."""

from pathlib import Path

import pytest

from unveiler.core.policy_spec import PolicySpec
from unveiler.eval.cases import shipped_cases
from unveiler.eval.rollouts import Job, case_files, case_scene_id, play_job
from unveiler.training.data import load_demonstrations
from unveiler.training.imitation import TrainConfig, train

CONDITION = "9-12-full"


def test_a_case_names_its_scene_by_its_seed_or_a_stable_hash():
    assert case_scene_id(Path("cases/9-12-full/case-2000050003.json")) == 2000050003
    other = case_scene_id(Path("mine/kitchen-table.json"))
    assert other == case_scene_id(Path("elsewhere/kitchen-table.json")) and other >= 0


@pytest.mark.sim
def test_a_played_episode_writes_its_executed_attempts_and_training_refuses_them(tmp_path):
    from unveiler.sim.env import ClutterEnv

    case = case_files(shipped_cases() / CONDITION)[0]
    job = Job(PolicySpec.parse("heuristic+analytic"), case, tmp_path / "p.jsonl.gz", 3, {"condition": CONDITION}, outcomes=str(tmp_path / "outcomes"))
    env = ClutterEnv()
    try:
        record = play_job(job, env)
    finally:
        env.close()
    examples = load_demonstrations(tmp_path / "outcomes")
    executed = [s for s in record.steps if s.executed]
    assert len(examples) == len(executed) and examples
    assert {d.seed for d in examples} == {case_scene_id(case)}
    assert [d.grasp_bin for d in examples] == [s.plan.grasp.rotation_bin for s in executed]
    assert [d.result == "lifted_named" for d in examples] == [s.removed_selected for s in executed]
    assert all(d.explore == "policy" for d in examples)
    with pytest.raises(ValueError, match="evaluation-split seeds"):
        train(TrainConfig(component="decoder", epochs=1), [tmp_path / "outcomes"], tmp_path / "run", progress=False)
