"""Each tier plays with its gripper: the plan, its jobs and records, the simulator pool, the
executors a policy builds for the env, the experiment spec and the command line."""

import pickle
from pathlib import Path
from types import SimpleNamespace

import pytest

from unveiler.cli import main
from unveiler.core.geometry import GripperSpec, gripper_for
from unveiler.core.policy_spec import PolicySpec
from unveiler.core.records import EpisodeRecord
from unveiler.core.registry import check_component
from unveiler.core.types import ExecutionPlan
from unveiler.eval.cases import shipped_cases, tier_gripper
from unveiler.eval.conditions import Condition
from unveiler.eval.experiments import ExperimentError, load_experiment
from unveiler.eval.protocol import EvalPlan
from unveiler.eval.rollouts import Job, play_job, record_key, record_problem, run_jobs, store_path

COMPACT, HOUSEHOLD = gripper_for("compact"), gripper_for("household")
CONDITION = Condition.parse("9-12-partial")


def test_each_tier_has_its_gripper():
    assert (tier_gripper("compact"), tier_gripper("household")) == ("compact", "household")
    with pytest.raises(ValueError, match="tier must be one of"):
        tier_gripper("giant")


def test_the_plan_gives_its_gripper_to_every_job(tmp_path):
    policy = PolicySpec.parse("heuristic+analytic")
    plan = EvalPlan((policy,), (CONDITION,), 2, 6, shipped_cases("household"), decomposition=False, gripper="household")
    jobs = plan.jobs(tmp_path)
    assert len(jobs) == 2 and {job.gripper for job in jobs} == {"household"} and jobs[0].meta["gripper"] == "household"
    assert EvalPlan((policy,), (CONDITION,), 1, 6, shipped_cases()).gripper == "compact"
    with pytest.raises(ValueError, match="unknown gripper 'giant'; known grippers: compact, household"):
        EvalPlan((policy,), (CONDITION,), 1, 6, shipped_cases(), gripper="giant")
    with pytest.raises(ValueError, match="unknown gripper"):
        Job(policy, jobs[0].case, jobs[0].store, gripper="giant")


def test_a_record_counts_only_for_a_job_of_its_gripper(tmp_path):
    policy = PolicySpec.parse("heuristic+analytic")
    case = tmp_path / "case-7.json"
    compact, household = (Job(policy, case, tmp_path / "s.jsonl.gz", 6, {"condition": CONDITION.name}, gripper=g) for g in ("compact", "household"))
    record = EpisodeRecord(compact.episode_id, None, 6, (), info=compact.meta)
    assert record_problem(compact, record, None) is None
    assert record_problem(household, record, None) == "gripper 'compact' is not the job's 'household'"
    legacy = EpisodeRecord(compact.episode_id, None, 6, (), info={k: v for k, v in compact.meta.items() if k != "gripper"})
    assert record_problem(compact, legacy, None) is None  # written before there were several grippers: the compact one
    assert record_problem(household, legacy, None) is not None  # so it is not a household-gripper record
    assert record_key(legacy) == compact.key != household.key  # and a store may hold both grippers' records of a case


def test_a_job_is_not_played_with_another_gripper(tmp_path):
    job = Job(PolicySpec.parse("heuristic+analytic"), tmp_path / "case-1.json", tmp_path / "s.jsonl.gz", gripper="household")
    with pytest.raises(ValueError, match="played with the household gripper, but the simulator has"):
        play_job(job, SimpleNamespace(gripper_spec=COMPACT))


def test_a_built_executor_plans_for_the_envs_gripper():
    env = SimpleNamespace(gripper_spec=HOUSEHOLD)
    assert PolicySpec.parse("heuristic+analytic").build(env).executor.gripper == HOUSEHOLD
    assert PolicySpec.parse("heuristic+analytic[variant=sample]").build(env).executor.gripper == HOUSEHOLD
    assert PolicySpec.parse("heuristic+analytic").build(None).executor.gripper == COMPACT  # no env: the executor's default
    assert PolicySpec.parse("heuristic+analytic").build(SimpleNamespace()).executor.gripper == COMPACT  # an env without a gripper
    mine = GripperSpec(aperture_max=0.09)
    kept = PolicySpec("heuristic", "analytic", executor_config={"gripper": mine}).build(env)
    assert kept.executor.gripper == mine  # a gripper the user set is kept
    plain = PolicySpec.parse("heuristic+tests.fakes:CentroidExecutor").build(env)  # takes no gripper: built without one
    assert not hasattr(plain.executor, "gripper")
    with pytest.raises(TypeError, match="bad configuration"):  # a wrong option is still the registry's error
        PolicySpec.parse("heuristic+analytic[colour=red]").build(env)


def test_the_learned_executors_take_a_gripper():
    for name in ("analytic", "fcn", "ppg"):
        check_component("executor", name, gripper=HOUSEHOLD)  # binds to the constructor (ppg: through **kwargs to fcn's)


def _spec(tmp_path: Path, tier: str, gripper: str | None = None) -> Path:
    spec = tmp_path / "spec.toml"
    line = f'gripper = "{gripper}"\n' if gripper else ""
    spec.write_text(
        f'[experiment]\nname = "t"\ntable = "main"\nepisodes = 1\ntier = "{tier}"\n{line}conditions = ["9-12-partial"]\nout = "{(tmp_path / "out").as_posix()}"\n'
        '[[methods]]\nname = "Heur"\npolicy = "heuristic+analytic"\n'
    )
    return spec


def test_an_experiment_spec_may_name_a_gripper(tmp_path):
    assert load_experiment(_spec(tmp_path, "household")).gripper is None  # the tier's
    assert load_experiment(_spec(tmp_path, "household", "compact")).gripper == "compact"
    with pytest.raises(ExperimentError, match=r"gripper must be one of \('compact', 'household'\), got 'giant'"):
        load_experiment(_spec(tmp_path, "household", "giant"))


def test_the_command_line_plays_the_tiers_gripper_unless_told(planned, tmp_path):
    evaluate = ["eval", "--policies", "heuristic+analytic", "--conditions", "9-12-partial", "--episodes", "1", "--no-decomposition", "--out", str(tmp_path)]
    assert main(evaluate) == 2
    assert main([*evaluate, "--tier", "household"]) == 2
    assert main([*evaluate, "--tier", "household", "--gripper", "compact"]) == 2
    assert main([*evaluate, "--gripper", "household"]) == 2
    assert main(["experiment", str(_spec(tmp_path, "household"))]) == 2
    assert main(["experiment", str(_spec(tmp_path, "household", "compact"))]) == 2
    assert main(["experiment", str(_spec(tmp_path, "household", "compact")), "--gripper", "household"]) == 2
    assert main(["experiment", str(_spec(tmp_path, "household")), "--tier", "compact"]) == 2
    assert [p.gripper for p in planned] == ["compact", "household", "compact", "household", "household", "compact", "household", "compact"]
    with pytest.raises(SystemExit):
        main([*evaluate, "--gripper", "giant"])


def test_the_pool_builds_its_simulators_with_the_gripper():
    from unveiler.sim.pool import simulator_pool

    pool = simulator_pool(2, HOUSEHOLD)
    setup = pickle.loads(pickle.dumps(pool.setup))  # what a worker process receives
    assert setup.keywords == {"gripper": HOUSEHOLD, "masks": "true"}
    assert simulator_pool(1).setup.keywords == {"gripper": COMPACT, "masks": "true"}
    with pytest.raises(TypeError, match="must be a GripperSpec"):
        simulator_pool(1, "household")  # type: ignore[arg-type]


class ApertureEcho:
    """Plans nothing and says which gripper it was given (what the simulator's env passed)."""

    def __init__(self, gripper: GripperSpec | None = None) -> None:
        self.gripper = gripper or GripperSpec()

    def plan(self, obs, index):
        return ExecutionPlan.no_valid_action(f"aperture_max={self.gripper.aperture_max}")


@pytest.mark.sim
def test_run_jobs_plays_each_job_with_its_gripper(tmp_path):
    policy = PolicySpec.parse(f"heuristic+{__name__}:ApertureEcho", fallback=False)
    case = sorted((shipped_cases("household") / CONDITION.name).glob("case-*.json"))[0]
    store = store_path(tmp_path, policy)  # one store: the two grippers' records of the case lie side by side
    jobs = [Job(policy, case, store, 1, {"condition": CONDITION.name}, gripper=g) for g in ("household", "compact")]
    records = run_jobs(jobs, workers=1, progress=False)
    assert [r.error for r in records] == [None, None]
    assert [r.info["gripper"] for r in records] == ["household", "compact"]
    assert [r.steps[0].plan.info["reason"] for r in records] == ["aperture_max=0.12", "aperture_max=0.1"]
    again = run_jobs(jobs, workers=1, progress=False)
    assert again.summary.resumed == 2 and [r.info["gripper"] for r in again] == ["household", "compact"]
