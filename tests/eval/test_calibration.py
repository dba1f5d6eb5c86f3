"""Issue 19: the success head's calibration report (reliability bins, ECE and its bootstrap
interval, Brier, AUC) on hand-built arrays, and end to end on synthetic executed attempts with a
tiny random decoder (no simulator)."""

import functools
import itertools
import json

import numpy as np
import pytest

from unveiler import FactorisedPolicy, make_executor, make_selector
from unveiler.cli import main
from unveiler.core.types import Outcome
from unveiler.eval.calibration import calibration_report, ece_interval, load_success_decoder, plot_reliability, reliability
from unveiler.executors.fcn import FCNNetwork, fcn_config
from unveiler.nn.checkpoints import save_checkpoint, seeded_network
from unveiler.synthetic import observe, random_scene
from unveiler.training.data import load_demonstrations, split_by_scene
from unveiler.training.demonstrations import pack_step, save_shard
from unveiler.training.imitation import predicted_success, success_label

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

# What each synthetic attempt "did": the result, and the step outcome the simulator would report.
ATTEMPTS = (
    ("lifted_named", Outcome.OBSTACLE_REMOVED),
    ("missed", Outcome.GRASP_MISSED),
    ("lifted_other", Outcome.WRONG_OBJECT_REMOVED),
    ("collision", Outcome.COLLISION),
)
MODES = ("top", "sampled", "analytic")


# -- the numbers -------------------------------------------------------------------------------


def test_calibrated_predictions_have_a_small_ece_and_miscalibrated_ones_a_large_one():
    rng = np.random.default_rng(0)
    p = rng.random(20_000)
    y = rng.random(20_000) < p  # P(success | p) = p: calibrated
    calibrated = reliability(p, y)
    assert calibrated.ece < 0.02 and calibrated.n == 20_000 and sum(calibrated.counts) == 20_000
    assert calibrated.brier == pytest.approx(1 / 6, abs=0.01)  # E[p (1 - p)] for p uniform
    squared = reliability(p, rng.random(20_000) < p**2)  # the truth is p^2: over-confident
    assert squared.ece == pytest.approx(1 / 6, abs=0.02)  # E|p - p^2| for p uniform, less the binning
    assert squared.mce > 0.2


def test_a_constant_over_confident_predictor_has_ece_equal_to_its_gap():
    labels = np.array([1] * 3 + [0] * 7)
    r = reliability(np.full(10, 0.9), labels)
    assert r.ece == pytest.approx(0.6, abs=1e-12) and r.mce == pytest.approx(0.6, abs=1e-12)
    assert r.base_rate == pytest.approx(0.3) and r.brier == pytest.approx(0.3 * 0.1**2 + 0.7 * 0.9**2)
    assert r.counts == (0,) * 9 + (10,) and r.confidence[9] == pytest.approx(0.9) and r.accuracy[9] == pytest.approx(0.3)
    assert all(np.isnan(r.confidence[:9])) and all(np.isnan(r.accuracy[:9]))
    assert r.auc == 0.5  # every pair tied
    assert r.edges == pytest.approx(np.linspace(0, 1, 11))


def test_bins_hold_their_edges_and_one_goes_in_the_last_bin():
    r = reliability([0.0, 0.49, 0.5, 1.0], [0, 0, 1, 1], bins=2)
    assert r.counts == (2, 2) and r.confidence == pytest.approx((0.245, 0.75)) and r.accuracy == (0.0, 1.0)
    assert r.ece == pytest.approx((2 * 0.245 + 2 * 0.25) / 4)


def test_auc_is_one_for_a_perfect_ranker_zero_reversed_and_the_pairwise_share_with_ties():
    y = np.array([0, 0, 0, 1, 1])
    p = np.array([0.1, 0.2, 0.3, 0.8, 0.9])
    assert reliability(p, y).auc == 1.0
    assert reliability(1 - p, y).auc == 0.0
    assert np.isnan(reliability(p, np.ones(5)).auc) and np.isnan(reliability(p, np.zeros(5)).auc)
    rng = np.random.default_rng(1)
    q = rng.integers(0, 5, 200) / 4  # many ties
    z = rng.random(200) < q
    pos, neg = q[z], q[~z]
    pairwise = ((pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum()) / (len(pos) * len(neg))
    assert reliability(q, z).auc == pytest.approx(pairwise, abs=1e-12)


@pytest.mark.parametrize(
    ("probs", "labels", "bins", "message"),
    [
        ([0.1, 0.2], [1], 10, "same length"),
        ([[0.1, 0.2]], [[1, 0]], 10, "1-D"),
        ([], [], 10, "empty"),
        ([0.1, 1.2], [1, 0], 10, r"in \[0, 1\]"),
        ([0.1, -0.1], [1, 0], 10, r"in \[0, 1\]"),
        ([0.1, np.nan], [1, 0], 10, "finite"),
        ([0.1, 0.2], [1, 2], 10, "0 or 1"),
        ([0.1, 0.2], [1, np.nan], 10, "0 or 1"),
        ([0.1, 0.2], ["yes", "no"], 10, "0/1 or bool"),
        (["a", "b"], [1, 0], 10, "numbers"),
        ([0.1, 0.2], [1, 0], 0, "bins"),
        ([0.1, 0.2], [1, 0], 2.5, "bins"),
    ],
)
def test_bad_input_is_a_clear_error(probs, labels, bins, message):
    with pytest.raises(ValueError, match=message):
        reliability(probs, labels, bins)


def test_the_bootstrap_interval_covers_the_gap_and_is_reproducible():
    rng = np.random.default_rng(2)
    labels = rng.random(1000) < 0.3
    p = np.full(1000, 0.9)
    gap = reliability(p, labels).ece
    low, high = ece_interval(p, labels, 10, np.random.default_rng(5))
    assert low < gap < high and 0.02 < high - low < 0.08  # about 2 x 1.96 sqrt(0.21 / 1000) = 0.057 wide
    assert ece_interval(p, labels, 10, np.random.default_rng(5)) == (low, high)
    assert ece_interval(p, labels, 10, np.random.default_rng(6)) != (low, high)
    narrow = ece_interval(p, labels, 10, np.random.default_rng(5), level=0.5)
    assert low < narrow[0] < narrow[1] < high
    # N = 5000: the 500 resamples are drawn in two chunks of at most 400; calibrated data stays near 0
    big_p = np.random.default_rng(3).random(5000)
    big_y = np.random.default_rng(4).random(5000) < big_p
    assert ece_interval(big_p, big_y, 10, np.random.default_rng(0), resamples=500)[1] < 0.05
    for kwargs, message in (({"level": 1.0}, "level"), ({"resamples": 0}, "resamples")):
        with pytest.raises(ValueError, match=message):
            ece_interval(p, labels, 10, np.random.default_rng(0), **kwargs)
    with pytest.raises(ValueError, match="Generator"):
        ece_interval(p, labels, 10, 0)


def test_the_reliability_diagram_is_a_png_written_atomically(tmp_path):
    rng = np.random.default_rng(0)
    p = rng.random(300)
    curves = {"calibrated": reliability(p, rng.random(300) < p), "constant": reliability(np.full(300, 0.9), rng.random(300) < 0.3, bins=5)}
    path = plot_reliability(curves, tmp_path / "figs" / "reliability.png")
    assert path.read_bytes().startswith(PNG_MAGIC) and path.stat().st_size > 10_000
    assert [f.name for f in path.parent.iterdir()] == ["reliability.png"]  # no temporary file left
    with pytest.raises(ValueError, match="at least one curve"):
        plot_reliability({}, tmp_path / "empty.png")


# -- end to end --------------------------------------------------------------------------------


def write_attempts(folder, seeds, steps=3, dagger_seed=None):
    """One shard per seed of ``steps`` synthetic executed attempts (heuristic + analytic
    decisions), results and explore modes cycling; ``dagger_seed``'s shard gets one more,
    never-executed step. Returns the number of executed attempts."""
    policy = FactorisedPolicy(make_selector("heuristic"), make_executor("analytic"), fallback=True)
    folder.mkdir(parents=True)
    cycle = itertools.cycle(itertools.product(ATTEMPTS, MODES))
    executed = 0
    for seed in seeds:
        arrays = []
        for k in range(steps + (seed == dagger_seed)):
            obs = observe(*random_scene(np.random.default_rng([seed, k]), 5))
            decision = policy.act(obs)
            if k == steps:  # the DAgger step: labelled by a teacher, never executed
                step = pack_step(obs, decision, [decision.selection.index], "dagger", k)
                step.update(result=np.array(""), grasped_mask=np.array(-1, dtype=np.int32), explore=np.array("learner"))
            else:
                (result, outcome), mode = next(cycle)
                step = pack_step(obs, decision, [decision.selection.index], outcome, k)
                grasped = decision.selection.index if result == "lifted_named" else -1
                step.update(result=np.array(result), grasped_mask=np.array(grasped, dtype=np.int32), explore=np.array(mode))
                executed += 1
            arrays.append(step)
        save_shard(folder / f"episode-{seed}.npz", arrays, {"seed": seed, "kept": len(arrays), "steps": len(arrays)})
    return executed


@pytest.fixture(scope="module")
def attempts(tmp_path_factory):
    """Two folders of executed attempts (8 and 4 scenes, one DAgger step in the first) and two
    tiny random decoders with a success head, one object- and one target-conditioned."""
    root = tmp_path_factory.mktemp("calibration")
    counts = {"a": write_attempts(root / "a", range(8), dagger_seed=3), "b": write_attempts(root / "b", range(100, 104))}
    weights = {}
    for condition, seed in (("object", 0), ("target", 1)):
        config = fcn_config("compact", channels=(4, 8, 8), success_head=True, condition=condition)
        weights[condition] = root / f"fcn-{condition}.safetensors"
        save_checkpoint(weights[condition], seeded_network(functools.partial(FCNNetwork, config), seed), "fcn", config.to_dict())
    return root, counts, weights


def test_the_decoder_is_built_from_its_checkpoint_and_needs_a_success_head(attempts, tmp_path):
    root, _, weights = attempts
    network = load_success_decoder(str(weights["target"]))
    assert network.config.channels == (4, 8, 8) and network.config.condition == "target" and not network.training
    plain = tmp_path / "plain.safetensors"
    config = fcn_config("compact", channels=(4, 8, 8))
    save_checkpoint(plain, FCNNetwork(config), "fcn", config.to_dict())
    with pytest.raises(ValueError, match=r"plain\.safetensors.*no success head"):
        calibration_report([str(plain)], [str(root / "a")], tmp_path / "out", None)
    with pytest.raises(ValueError, match="not found"):
        load_success_decoder(str(tmp_path / "missing.safetensors"))
    assert not (tmp_path / "out").exists()  # nothing written before the inputs are checked


def test_the_report_on_every_example(attempts, tmp_path):
    root, counts, weights = attempts
    out = tmp_path / "out"
    report = calibration_report([str(weights["object"])], [str(root / "a"), str(root / "b")], out, None, bins=5, command="unveiler calibration-report ...")
    ((name, entry),) = report["checkpoints"].items()
    examples = [d for folder in ("a", "b") for d in load_demonstrations(root / folder)]
    executed = [d for d in examples if success_label(d, "object") is not None]
    assert len(examples) == counts["a"] + counts["b"] + 1 and len(executed) == counts["a"] + counts["b"]
    assert entry["unlabelled_dropped"] == 1 and report["split"] == {"kind": "all", "scenes": 12}
    # the numbers are reliability() of the head's probabilities at the executed starts
    expected = reliability(predicted_success(load_success_decoder(str(weights["object"])), executed), [success_label(d, "object") for d in executed], 5)
    overall = entry["overall"]
    assert overall["n"] == len(executed) and overall["counts"] == list(expected.counts)
    assert overall["ece"] == pytest.approx(expected.ece) and overall["brier"] == pytest.approx(expected.brier)
    assert overall["base_rate"] == pytest.approx(np.mean([d.result == "lifted_named" for d in executed]))
    low, high = overall["ece_ci"]
    assert 0 <= low <= high <= 1
    assert list(entry["by_explore"]) == ["top", "sampled", "analytic"]
    assert sum(s["n"] for s in entry["by_explore"].values()) == len(executed)
    assert {k: s["n"] for k, s in entry["by_data"].items()} == {str(root / "a"): counts["a"], str(root / "b"): counts["b"]}
    saved = json.loads((out / "calibration.json").read_text())
    assert saved["checkpoints"][name]["overall"]["ece"] == pytest.approx(overall["ece"])
    assert (out / "reliability.png").read_bytes().startswith(PNG_MAGIC)
    readme = (out / "README.md").read_text()
    assert readme.index("unveiler calibration-report ...") < readme.index("## ")
    assert f"| all | {len(executed)} |" in readme and "explore: sampled" in readme and "[0.80, 1.00]" in readme
    assert sorted(f.name for f in out.iterdir()) == ["README.md", "calibration.json", "reliability.png"]


def test_the_report_keeps_the_scenes_a_run_did_not_train_on(attempts, tmp_path):
    root, _, weights = attempts
    run = tmp_path / "run"
    run.mkdir()
    (run / "train_config.json").write_text(json.dumps({"data": [str(root / "a"), str(root / "b")], "val_fraction": 0.25, "seed": 0}))
    train, val = split_by_scene([d for f in ("a", "b") for d in load_demonstrations(root / f)], 0.25, 0)
    held = {d.seed for d in val}
    assert len(held) == 3
    # The same folders as the run: its validation part, exactly.
    both = calibration_report([str(weights["object"]), str(weights["target"])], [str(root / "a"), str(root / "b")], tmp_path / "both", str(run))
    object_entry, target_entry = both["checkpoints"].values()
    assert object_entry["overall"]["n"] == sum(success_label(d, "object") is not None for d in val)
    assert both["split"]["scenes"] == 3 and both["split"]["scenes_in_run_validation"] == 3 and both["split"]["val_fraction"] == 0.25
    # the target-conditioned decoder's label is whether the attempt made progress
    assert target_entry["condition"] == "target"
    assert target_entry["overall"]["base_rate"] == pytest.approx(np.mean([success_label(d, "target") for d in val if d.result]))
    # One of the run's folders: the same held-out scenes (the split is the run's, not this data's).
    only_b = calibration_report([str(weights["object"])], [str(root / "b")], tmp_path / "b", str(run))
    b_held = [d for d in load_demonstrations(root / "b") if d.seed in held]
    assert only_b["checkpoints"][str(weights["object"])]["overall"]["n"] == len(b_held) > 0
    readme = (tmp_path / "b" / "README.md").read_text()
    assert "did not train on" in readme and "val_fraction=0.25" in readme
    # a run whose data is not here cannot vouch for any split
    (run / "train_config.json").write_text(json.dumps({"data": [str(tmp_path / "gone")], "val_fraction": 0.25, "seed": 0}))
    with pytest.raises(ValueError, match="gone.*cannot be reproduced"):
        calibration_report([str(weights["object"])], [str(root / "b")], tmp_path / "c", str(run))
    with pytest.raises(ValueError, match="train_config.json"):
        calibration_report([str(weights["object"])], [str(root / "b")], tmp_path / "c", str(tmp_path))


def test_the_command(attempts, tmp_path, capsys):
    root, counts, weights = attempts
    out = tmp_path / "cli"
    argv = ["calibration-report", "--weights", str(weights["object"]), "--data", str(root / "b"), "--bins", "4", "--out", str(out)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert f"n={counts['b']}" in printed and "ECE" in printed and "README.md" in printed
    saved = json.loads((out / "calibration.json").read_text())
    assert saved["bins"] == 4 and saved["command"].startswith("unveiler calibration-report --weights")
    assert "unveiler calibration-report --weights" in (out / "README.md").read_text()
    assert main(["calibration-report", "--weights", str(tmp_path / "none.safetensors"), "--data", str(root / "b"), "--out", str(tmp_path / "x")]) == 2
    assert "not found" in capsys.readouterr().err


def test_planner_calibration_reads_the_probability_each_executed_plan_carried(tmp_path):
    from tests.fakes import observation_from_boxes, square
    from unveiler.core.episode_store import EpisodeStore
    from unveiler.core.records import EpisodeRecord, ObservationSummary, StepRecord
    from unveiler.core.types import ExecutionPlan, Outcome, PushGrasp, Selection, Timings
    from unveiler.eval.calibration import planner_calibration

    obs = observation_from_boxes([square((20, 20)), square((60, 60))], target=0)
    grasp = PushGrasp((0.0, 0.0), 0.0, 0.05, pixel=(50, 50), rotation_bin=0)

    def step(t, probability, outcome, grasped):
        plan = ExecutionPlan(grasp, info={} if probability is None else {"success_probability": probability})
        return StepRecord(t, ObservationSummary.of(obs), Selection([0.0, 1.0], 1), (1,), plan, outcome, Timings(0.0, 0.0), {"grasped_mask": grasped})

    steps = (
        step(0, 0.9, Outcome.OBSTACLE_REMOVED, 1),  # lifted the planned object: a success
        step(1, 0.8, Outcome.WRONG_OBJECT_REMOVED, 0),  # lifted another one: a failure
        step(2, 0.2, Outcome.GRASP_MISSED, None),
        step(3, None, Outcome.GRASP_MISSED, None),  # no prediction: not counted
    )
    store = EpisodeStore(tmp_path / "p.jsonl.gz")
    store.append([EpisodeRecord("e1", 1, 6, steps, info={"policy": "p+e", "condition": "9-12-full"})])
    report = planner_calibration([store.path], tmp_path / "out", bins=2, command="unveiler planner-calibration ...")
    overall = report["groups"]["p+e"]
    assert overall["n"] == 3 and overall["base_rate"] == pytest.approx(1 / 3)
    # bin [0, 0.5): 0.2 predicted, 0 observed; bin [0.5, 1]: 0.85 predicted, 0.5 observed
    assert overall["ece"] == pytest.approx((0.2 + 2 * 0.35) / 3)
    assert report["groups"]["p+e @ 9-12-full"]["n"] == 3
    assert (tmp_path / "out" / "planner.md").read_text().startswith("# Calibration of the planner's own success predictions")
    assert (tmp_path / "out" / "planner.png").stat().st_size > 0
    with pytest.raises(FileNotFoundError, match="no episode store"):
        planner_calibration([tmp_path / "missing.jsonl.gz"], tmp_path / "out")
    empty = EpisodeStore(tmp_path / "q.jsonl.gz")
    empty.append([EpisodeRecord("e2", 2, 6, (step(0, None, Outcome.GRASP_MISSED, None),), info={"policy": "q+e"})])
    with pytest.raises(ValueError, match="success_probability"):
        planner_calibration([empty.path], tmp_path / "out")
