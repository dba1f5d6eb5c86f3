"""One small end-to-end run through ``main()`` of each command the other tests do not run:
export-scenes, collect, train, ship-weights, mdp-eval, selection-report. Tiny sizes; each test
checks what the command wrote."""

import hashlib
import json

import numpy as np
import pytest

from unveiler import FactorisedPolicy, make_executor, make_selector
from unveiler.cli import main
from unveiler.core.types import Outcome
from unveiler.synthetic import observe, random_scene
from unveiler.training.demonstrations import pack_step, save_shard

# A tiny SRE through --model-opt (the fields of SREConfig), so that training takes a second.
TINY_SRE = ["input_size=64", "resnet_width=4", "latent_dim=16", "mlp_hidden=16", "model_dim=16", "heads=2", "blocks=1", "ff_dim=16"]


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    """Twelve synthetic episodes (no simulator) of two heuristic + analytic decisions, as shards."""
    folder = tmp_path_factory.mktemp("demos")
    policy = FactorisedPolicy(make_selector("heuristic"), make_executor("analytic"), fallback=True)
    for seed in range(12):
        steps = []
        for k in range(2):
            obs = observe(*random_scene(np.random.default_rng([seed, k]), 5))
            decision = policy.act(obs)
            steps.append(pack_step(obs, decision, [decision.selection.index], Outcome.OBSTACLE_REMOVED, k))
        save_shard(folder / f"episode-{seed}.npz", steps, {"seed": seed, "kept": 2, "steps": 2, "occlusion": "partial"})
    return folder


@pytest.fixture(scope="module")
def trained(demos, tmp_path_factory):
    """``unveiler train sre`` for one epoch of the tiny SRE; returns the run folder."""
    out = tmp_path_factory.mktemp("train")
    argv = ["train", "sre", "--data", str(demos), "--epochs", "1", "--batch-size", "4", "--threads", "1", "--seed", "3"]
    assert main(argv + [a for option in TINY_SRE for a in ("--model-opt", option)] + ["--out", str(out)]) == 0
    return out


def test_train_writes_weights_curves_and_its_config(trained):
    curves = json.loads((trained / "curves.json").read_text())
    assert curves["epoch"] == [1] and np.isfinite(curves["train_loss"][0])
    recorded = json.loads((trained / "train_config.json").read_text())
    assert recorded["seed"] == 3 and recorded["epochs"] == 1 and recorded["model_config"]["model_dim"] == 16
    assert recorded["command"].startswith("unveiler train sre --data")
    assert (trained / "sre-compact.safetensors").stat().st_size > 0


def test_ship_weights_copies_into_dest_with_a_manifest(trained, tmp_path, capsys):
    from unveiler.nn.shipping import weights_folder

    shipped = json.loads((weights_folder() / "manifest.json").read_text())
    weights = trained / "sre-compact.safetensors"
    assert main(["ship-weights", str(weights), "--dest", str(tmp_path / "dest")]) == 0
    entry = json.loads((tmp_path / "dest" / "manifest.json").read_text())["files"]["sre-compact.safetensors"]
    assert entry["sha256"] == hashlib.sha256(weights.read_bytes()).hexdigest() == hashlib.sha256((tmp_path / "dest" / weights.name).read_bytes()).hexdigest()
    assert entry["bytes"] == weights.stat().st_size and f"sha256 {entry['sha256'][:16]}" in capsys.readouterr().out
    assert json.loads((weights_folder() / "manifest.json").read_text()) == shipped  # the package's own weights are untouched


def test_selection_report_scores_selectors_on_held_out_demonstrations(demos, tmp_path, capsys):
    assert main(["selection-report", "--data", str(demos), "--selectors", "heuristic", "proximity", "--out", str(tmp_path)]) == 0
    results = json.loads((tmp_path / "selection.json").read_text())["results"]
    assert set(results) == {"heuristic", "proximity"}
    # The demonstrations are the heuristic's own labels: it agrees with itself on every held-out one.
    assert results["heuristic"]["all"]["n"] == 4 and results["heuristic"]["all"]["top1_teacher"] == 1.0
    assert "4 held-out demonstrations" in (tmp_path / "selection.md").read_text()
    assert "| all | 4 |" in capsys.readouterr().out


@pytest.mark.sim
def test_collect_writes_shards_and_a_manifest(tmp_path, capsys):
    argv = "collect --teacher oracle --episodes 1 --n-objects 2 4 --occlusions partial --max-steps 3 --executor-opt variant=clearance --out".split()
    assert main([*argv, str(tmp_path)]) == 0
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["episodes"] == 1 and manifest["config"]["executor"] == {"variant": "clearance"} and manifest["config"]["n_objects"] == [2, 4]
    assert 1 <= manifest["steps"] <= 3 and manifest["errors"] == 0
    assert len(list(tmp_path.glob("episode-*.npz"))) == 1 and "1 episodes" in capsys.readouterr().out


@pytest.mark.sim
def test_export_scenes_writes_labelled_scene_folders(tmp_path, capsys):
    assert main(["export-scenes", "--per-condition", "1", "--conditions", "2-6-partial", "--out", str(tmp_path)]) == 0
    (folder,) = [p for p in tmp_path.iterdir() if p.is_dir()]
    spec = json.loads((folder / "scene.json").read_text())
    assert 2 <= spec["visible_objects_simulator"] <= 6 and spec["correct_next_world"] and spec["depth_units"] == "mm"
    assert (folder / "depth.png").stat().st_size > 0 and "1 scene folders" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="no case files"):
        main(["export-scenes", "--cases", str(tmp_path / "none"), "--conditions", "2-6-partial", "--out", str(tmp_path)])


@pytest.mark.sim
def test_mdp_eval_writes_greedy_returns(tmp_path, capsys):
    out = tmp_path / "mdp.json"
    argv = ["mdp-eval", "sre-compact.safetensors", "--episodes", "1", "--n-objects", "2", "3", "--occlusions", "partial", "--horizon", "2", "--out", str(out)]
    assert main(argv) == 0
    result = json.loads(out.read_text())
    row = result["rows"]["sre-compact.safetensors"]
    assert result["transition"] == "ideal" and result["mdp"]["mdp"]["horizon"] == 2 and result["mdp"]["mdp"]["n_objects"] == [2, 3]
    assert row["episodes"] == 1 and 1 <= row["lengths"][0] <= 2 and np.isfinite(row["mean_return"])
    assert result["command"].startswith("unveiler mdp-eval sre-compact.safetensors") and "sre-compact.safetensors: return" in capsys.readouterr().out
