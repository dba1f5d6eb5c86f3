import json
import re
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

from unveiler.cli import main
from unveiler.core.episode_store import EpisodeStore

README = Path(__file__).resolve().parents[1] / "README.md"


def test_decide_prints_a_decision(capsys, tmp_path):
    image = tmp_path / "out" / "decision.png"
    assert main(["decide", "--seed", "1", "--objects", "12", "--image", str(image)]) == 0
    out = capsys.readouterr().out
    assert "Selector 'heuristic': remove object" in out
    assert re.search(r"push-grasp at \([+-]\d\.\d{3}, [+-]\d\.\d{3}\) m, angle [\d.]+ deg \(bin \d+\), aperture [\d.]+ mm", out)
    assert cv2.imread(str(image)).shape == (600, 600, 3)


def test_decide_with_hidden_target_and_options(capsys):
    assert main(["decide", "--hidden", "--seed", "2", "--selector", "proximity", "--executor", "analytic[variant=sample]"]) == 0
    out = capsys.readouterr().out
    assert "target hidden" in out and "Selector 'proximity'" in out and "Executor 'analytic[variant=sample]'" in out


def test_decide_reads_component_options_in_brackets(capsys):
    assert main(["decide", "--seed", "1", "--selector", "heuristic[temperature=0.25]"]) == 0
    assert "Selector 'heuristic[temperature=0.25]'" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="not key=value"):
        main(["decide", "--selector", "heuristic[temperature]"])


def test_components_lists_the_registry(capsys):
    assert main(["components"]) == 0
    out = capsys.readouterr().out
    assert "heuristic" in out and "analytic" in out


def test_console_script_runs():
    result = subprocess.run([sys.executable, "-m", "unveiler.cli", "decide", "--objects", "6"], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "Executor 'analytic'" in result.stdout


def test_readme_example_runs_as_written():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "the README has a python example"
    result = subprocess.run([sys.executable, "-c", blocks[0]], capture_output=True, text=True, cwd=README.parent)
    assert result.returncode == 0, result.stderr
    assert "remove object" in result.stdout


@pytest.mark.sim
def test_demo_runs_simulated_episodes(capsys, tmp_path):
    assert main(["demo", "--episodes", "2", "--max-steps", "4", "--selector", "heuristic", "--executor", "analytic", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "episode 0 [2-6-partial" in out and "| heuristic+analytic | 2-6-full |" in out
    records = EpisodeStore(tmp_path / "episodes.jsonl.gz").read()
    assert [r.info["condition"] for r in records] == ["2-6-partial", "2-6-full"] and list((tmp_path / "episode-0").glob("step-*.png"))
    # A rerun into the same folder resumes: nothing is run again and no record is duplicated.
    assert main(["demo", "--episodes", "3", "--max-steps", "4", "--selector", "heuristic", "--executor", "analytic", "--out", str(tmp_path)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert sum("(already in" in line for line in lines) == 2
    assert any(line.startswith("episode 2 [6-9-partial") and "(already in" not in line for line in lines)
    contents = EpisodeStore(tmp_path / "episodes.jsonl.gz").scan()
    assert contents.members == 1 and [r.info["condition"] for r in contents.records] == ["2-6-partial", "2-6-full", "6-9-partial"]
    assert [r.to_dict() for r in contents.records[:2]] == [r.to_dict() for r in records]


@pytest.mark.sim
def test_demo_defaults_to_the_default_planner(capsys, tmp_path):
    from unveiler.core.policy_spec import DEFAULT_PLANNERS

    assert main(["demo", "--episodes", "1", "--max-steps", "2", "--out", str(tmp_path)]) == 0
    assert f"| {DEFAULT_PLANNERS['compact']} | 2-6-partial |" in capsys.readouterr().out
    (record,) = (r.to_dict() for r in EpisodeStore(tmp_path / "episodes.jsonl.gz").read())
    step = record["steps"][0]
    assert step["plan"]["info"]["executor"] == "fcn" and step["plan"]["info"]["collision_check"]
    assert step["selection"]["info"]["decided"] == "joint"


def test_make_cases_passes_the_named_conditions(monkeypatch, tmp_path, capsys):
    import unveiler.eval.cases as cases

    calls = []
    monkeypatch.setattr(cases, "generate_grid_cases", lambda folder, n, conditions, **kw: calls.append((n, [c.name for c in conditions])) or {"9-12-full": 0.5})
    assert main(["make-cases", "--out", str(tmp_path), "--per-condition", "100", "--conditions", "9-12-full", "9-12-partial"]) == 0
    assert calls == [(100, ["9-12-full", "9-12-partial"])] and "9-12-full: acceptance rate 0.50" in capsys.readouterr().out
    calls.clear()
    monkeypatch.setattr(cases, "generate_grid_cases", lambda folder, n, conditions, **kw: calls.append(kw["split"]) or {})
    assert main(["make-cases", "--out", str(tmp_path), "--split", "val", "--object-set", "seen"]) == 0 and calls == ["val"]
    with pytest.raises(ValueError, match="named like '9-12-full'"):
        main(["make-cases", "--out", str(tmp_path), "--conditions", "dense"])


def test_ppo_passes_its_options_and_names_unknown_ones(monkeypatch, tmp_path, capsys):
    import unveiler.training.ppo as ppo

    seen = []
    monkeypatch.setattr(ppo, "train_ppo", lambda config, out, init=None, command=None: seen.append(config) or {"iteration": [1], "env_steps": [10]})
    args = "ppo --iterations 3 --transition physical --step-penalty -0.1 --gae-lambda 0.8 --episodes 40 --horizon 6 --out".split()
    assert main([*args, str(tmp_path)]) == 0
    config = seen[0]
    assert (config.iterations, config.transition, config.reward.step_penalty, config.gae_lambda) == (3, "physical", -0.1, 0.8)
    assert (config.episodes_per_iteration, config.mdp.horizon, config.mdp.n_objects, config.reward.alpha) == (40, 6, (2, 12), 1.0)
    assert "1 iterations, 10 environment steps" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["ppo", "--out", str(tmp_path), "--gamma-bonus", "1"])
    assert "unrecognized arguments: --gamma-bonus" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="step_penalty must be negative"):
        main(["ppo", "--out", str(tmp_path), "--step-penalty", "0.1"])


def test_tiny_clip_writes_a_model_the_clip_selector_loads(tmp_path, capsys):
    pytest.importorskip("transformers")
    from unveiler import make_selector

    assert main(["tiny-clip", "--out", str(tmp_path / "clip")]) == 0
    assert "no grounding ability" in capsys.readouterr().out
    assert make_selector("clip", model_dir=str(tmp_path / "clip")).network.config.projection_dim == 16


@pytest.mark.sim
def test_segmentation_report_scores_the_depth_segmenter_on_rendered_scenes(tmp_path, capsys):
    assert main(["segmentation-report", "--scenes", "2", "--conditions", "2-6-partial", "--out", str(tmp_path)]) == 0
    result = json.loads((tmp_path / "segmentation.json").read_text())["results"]["depth"]["2-6-partial"]
    assert result["scenes"] == 2 and 0 <= result["precision"] <= 1 and result["true_masks"] >= 4
    with pytest.raises(SystemExit, match="edge_stp"):
        main(["segmentation-report", "--segmenter-opt", "edge_stp=0.1", "--out", str(tmp_path)])


def test_readme_rgbd_example_runs_as_written():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    rgbd = [b for b in blocks if "RGBDPlanner" in b]
    assert rgbd, "the README has an RGB-D planner example"
    result = subprocess.run([sys.executable, "-c", rgbd[0]], capture_output=True, text=True, cwd=README.parent)
    assert result.returncode == 0, result.stderr
    assert "remove object" in result.stdout
