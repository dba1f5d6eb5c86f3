"""``--tier`` picks the shipped cases of a tier, and the step-cap flags' defaults are the paper's
protocol (no simulation: the evaluation stops at its configuration check)."""

from pathlib import Path

import pytest

from unveiler.cli import build_parser, main
from unveiler.core.policy_spec import DEFAULT_PLANNERS
from unveiler.eval.cases import shipped_cases

EVAL = ["eval", "--policies", "heuristic+analytic", "proximity+analytic", "--conditions", "9-12-partial", "--episodes", "1", "--no-decomposition"]


def test_eval_plays_the_shipped_cases_of_its_tier(planned, tmp_path, capsys):
    assert main([*EVAL, "--out", str(tmp_path)]) == 2 and "stopped by the test" in capsys.readouterr().err
    assert main([*EVAL, "--tier", "household", "--out", str(tmp_path)]) == 2
    assert main([*EVAL, "--tier", "household", "--cases", str(tmp_path / "mine"), "--out", str(tmp_path)]) == 2
    assert [p.cases for p in planned] == [shipped_cases("compact"), shipped_cases("household"), tmp_path / "mine"]
    assert shipped_cases("household") == shipped_cases() / "household"
    with pytest.raises(SystemExit):
        main([*EVAL, "--tier", "giant"])


def test_eval_runs_at_6_steps_and_at_the_largest_extra_cap(planned, tmp_path):
    main([*EVAL, "--out", str(tmp_path)])
    main([*EVAL, "--extra-caps", "15", "--out", str(tmp_path)])
    default, extra = planned
    assert (default.max_steps, default.extra_caps, default.run_cap) == (6, (), 6)
    assert (extra.max_steps, extra.extra_caps, extra.run_cap, extra.caps) == (6, (15,), 15, (6, 15))
    assert {job.max_steps for job in extra.jobs(tmp_path)} == {15}  # the store holds records at the run cap
    assert main([*EVAL, "--extra-caps", "6", "--out", str(tmp_path)]) == 2  # a cap twice is a configuration error


def _spec(tmp_path: Path, tier: str | None) -> Path:
    spec = tmp_path / "spec.toml"
    line = f'tier = "{tier}"\n' if tier else ""
    spec.write_text(
        f'[experiment]\nname = "t"\ntable = "main"\nepisodes = 1\nextra_caps = [15]\n{line}conditions = ["9-12-partial"]\nout = "{tmp_path / "out"}"\n'
        '[[methods]]\nname = "Heur"\npolicy = "heuristic+analytic"\n'
    )
    return spec


def test_experiment_takes_its_tier_from_the_spec_and_the_flag(planned, tmp_path):
    assert main(["experiment", str(_spec(tmp_path, None))]) == 2
    assert main(["experiment", str(_spec(tmp_path, "household"))]) == 2
    assert main(["experiment", str(_spec(tmp_path, "household")), "--tier", "compact"]) == 2
    assert main(["experiment", str(_spec(tmp_path, None)), "--tier", "household"]) == 2
    assert [p.cases for p in planned] == [shipped_cases(), shipped_cases("household"), shipped_cases(), shipped_cases("household")]
    assert all((p.max_steps, p.extra_caps) == (6, (15,)) for p in planned)


def test_experiment_overrides_the_specs_caps(planned, tmp_path):
    main(["experiment", str(_spec(tmp_path, None)), "--max-steps", "15"])  # the extra cap equal to the new max is dropped
    main(["experiment", str(_spec(tmp_path, None)), "--extra-caps", "10", "20"])
    assert [(p.max_steps, p.extra_caps, p.run_cap) for p in planned] == [(15, (), 15), (6, (10, 20), 20)]


def test_demo_plays_the_shipped_cases_of_its_tier(monkeypatch, tmp_path):
    calls = []

    def fake_run_demo(policy, episodes, max_steps, cases, out, fallback=True, tier="compact"):
        calls.append((policy, max_steps, Path(cases), tier))
        return "summary"

    monkeypatch.setattr("unveiler.eval.demo.run_demo", fake_run_demo)
    assert main(["demo", "--out", str(tmp_path)]) == 0
    assert main(["demo", "--tier", "household", "--out", str(tmp_path)]) == 0
    assert calls == [
        (DEFAULT_PLANNERS["compact"], 6, shipped_cases(), "compact"),
        (DEFAULT_PLANNERS["household"], 6, shipped_cases("household"), "household"),
    ]
    calls.clear()
    assert main(["demo", "--selector", "heuristic", "--out", str(tmp_path)]) == 0
    assert main(["demo", "--policy", "sre+fcn+joint[top_k=2]", "--out", str(tmp_path)]) == 0
    assert [c[0] for c in calls] == ["heuristic+fcn", "sre+fcn+joint[top_k=2]"]
    with pytest.raises(SystemExit, match="not both"):
        main(["demo", "--policy", "sre+fcn", "--executor", "analytic", "--out", str(tmp_path)])


@pytest.mark.parametrize("command", ["eval", "demo", "experiment"])
def test_the_step_cap_help_names_the_papers_protocol(command, capsys):
    with pytest.raises(SystemExit):
        build_parser(only=command).parse_args([command, "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "6, the paper's protocol; 15 is an option" in text and "--tier {compact,household}" in text


def test_experiment_conditions_run_a_part_of_the_spec(planned, tmp_path, capsys):
    spec = Path(__file__).resolve().parents[2] / "baselines" / "benchmark_household.toml"
    assert main(["experiment", str(spec), "--conditions", "9-12-partial", "9-12-full", "--out", str(tmp_path)]) == 2
    assert [c.name for c in planned[0].conditions] == ["9-12-partial", "9-12-full"] and planned[0].cases == shipped_cases("household")
    assert main(["experiment", str(spec), "--conditions", "9-13-full", "--out", str(tmp_path)]) == 2
    assert "not all among the spec's conditions" in capsys.readouterr().err
