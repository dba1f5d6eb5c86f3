"""Executed push-grasps as labelled examples (unveiler.training.outcomes): the result of an
attempt, what a shard keeps of it, the exploration configuration, and (simulator) a small
collection that resumes."""

import json
import math

import numpy as np
import pytest
import torch

from tests.fakes import CentroidExecutor, observation_from_boxes, square
from unveiler import FactorisedPolicy, make_executor, make_selector
from unveiler.core.geometry import GripperSpec
from unveiler.core.records import ObservationSummary, StepRecord
from unveiler.core.types import Decision, Outcome, Selection, Timings
from unveiler.executors.fcn import FCNNetwork, fcn_config
from unveiler.synthetic import observe, random_scene
from unveiler.training import imitation
from unveiler.training.data import iter_shard, load_demonstrations, shard_meta
from unveiler.training.demonstrations import pack_step, save_shard
from unveiler.training.outcomes import MODES, PROGRESS_OUTCOMES, RESULTS, ExploreConfig, attempt_result, collect_outcomes, pack_attempt

LIFTED = (Outcome.TARGET_RETRIEVED, Outcome.OBSTACLE_REMOVED, Outcome.WRONG_OBJECT_REMOVED)
NOT_LIFTED = {
    Outcome.MULTI_OBJECT_GRASP: "several_lifted",
    Outcome.GRASP_MISSED: "missed",
    Outcome.SLIPPED: "missed",
    Outcome.COLLISION: "collision",
    Outcome.TARGET_LOST: "target_lost",
}


def three_objects():
    return observation_from_boxes([square((20, 20)), square((50, 50)), square((80, 80))], target=1)


def decision_for(obs, index):
    probs = np.full(obs.n_objects, 0.1 / (obs.n_objects - 1))
    probs[index] = 0.9
    plan = CentroidExecutor().plan(obs, index)
    return Decision(Selection(probs, index), plan, Timings(0.0, 0.0))


def step_record(obs, decision, outcome, step=0, grasped=None):
    info = {} if grasped is None else {"grasped_mask": grasped}
    return StepRecord(step, ObservationSummary.of(obs), decision.selection, (0, 2), decision.plan, outcome, Timings(0.0, 0.0), info)


# -- attempt_result ----------------------------------------------------------------------------


@pytest.mark.parametrize("outcome", LIFTED)
def test_a_lifted_object_is_named_only_when_it_is_the_intended_mask(outcome):
    assert attempt_result(outcome, 2, 2) == "lifted_named"
    assert attempt_result(outcome, np.int64(2), 2) == "lifted_named"  # a mask index read from numpy
    assert attempt_result(outcome, 1, 2) == "lifted_other"
    assert attempt_result(outcome, None, 2) == "lifted_other"  # a lifted object without a mask was not the intended one


@pytest.mark.parametrize("outcome", list(NOT_LIFTED))
def test_attempts_that_lift_no_single_object_have_their_own_result(outcome):
    for grasped in (None, 0, 2):  # the mask says nothing once no single object left in the gripper
        assert attempt_result(outcome, grasped, 2) == NOT_LIFTED[outcome]


@pytest.mark.parametrize("outcome", [Outcome.NO_VALID_ACTION, Outcome.SIM_FAULT])
def test_steps_that_executed_nothing_have_no_result(outcome):
    assert attempt_result(outcome, None, 0) is None
    assert attempt_result(outcome, 0, 0) is None


def test_every_outcome_maps_into_the_results():
    seen = set()
    for outcome in Outcome:
        for grasped in (None, 0, 1):
            result = attempt_result(outcome, grasped, 0)
            assert result is None or result in RESULTS, (outcome, grasped, result)
            seen.add(result)
    assert seen - {None} == set(RESULTS)
    assert set(PROGRESS_OUTCOMES) == {Outcome.TARGET_RETRIEVED.value, Outcome.OBSTACLE_REMOVED.value}


# -- pack_attempt and the shards ---------------------------------------------------------------


@pytest.mark.parametrize("outcome", [Outcome.NO_VALID_ACTION, Outcome.SIM_FAULT])
def test_pack_attempt_skips_steps_that_executed_nothing(outcome):
    obs = three_objects()
    decision = decision_for(obs, 0)
    assert pack_attempt(obs, decision, step_record(obs, decision, outcome), "top") is None


def test_pack_attempt_skips_plans_off_the_heightmap():
    from unveiler.core.types import ExecutionPlan, PushGrasp

    obs = three_objects()
    selection = Selection(np.array([1.0, 0.0, 0.0]), 0)
    plan = ExecutionPlan(PushGrasp((0.0, 0.0), 0.0, 0.05))  # no pixel, no rotation bin
    decision = Decision(selection, plan, Timings(0.0, 0.0))
    assert pack_attempt(obs, decision, step_record(obs, decision, Outcome.OBSTACLE_REMOVED, grasped=0), "analytic") is None


def test_packed_attempts_round_trip_through_a_shard(tmp_path):
    obs = three_objects()
    cases = [
        (0, Outcome.OBSTACLE_REMOVED, 0, "top", "lifted_named", 0),
        (2, Outcome.WRONG_OBJECT_REMOVED, 1, "sampled", "lifted_other", 1),
        (1, Outcome.GRASP_MISSED, None, "analytic", "missed", -1),
        (0, Outcome.MULTI_OBJECT_GRASP, None, "top", "several_lifted", -1),
        (2, Outcome.COLLISION, None, "sampled", "collision", -1),
        (1, Outcome.TARGET_LOST, None, "analytic", "target_lost", -1),
    ]
    packed = []
    for step, (index, outcome, grasped, mode, _, _) in enumerate(cases):
        decision = decision_for(obs, index)
        arrays = pack_attempt(obs, decision, step_record(obs, decision, outcome, step, grasped), mode)
        assert arrays is not None
        packed.append(arrays)
    path = tmp_path / "episode-7.npz"
    save_shard(path, packed, {"seed": 7, "kept": len(packed), "steps": len(packed)})
    assert shard_meta(path)["kept"] == len(cases)
    read = list(iter_shard(path))
    assert [(d.label, d.outcome, d.explore, d.result, d.grasped_mask) for d in read] == [
        (index, outcome.value, mode, result, mask) for index, outcome, _, mode, result, mask in cases
    ]
    first = read[0]
    assert first.seed == 7 and [d.step for d in read] == list(range(len(cases)))
    assert np.array_equal(first.masks, obs.masks) and first.grasp_bin == 0 and tuple(first.grasp_pixel) == (20, 20)
    assert first.acceptable.tolist() == [0, 2]


def test_demonstration_shards_without_results_read_as_successes_and_dagger_as_unknown(tmp_path):
    obs = three_objects()
    demo = pack_step(obs, decision_for(obs, 2), [2], Outcome.OBSTACLE_REMOVED, 0)
    dagger = pack_step(obs, decision_for(obs, 1), [1], "dagger", 1)
    assert not {"result", "grasped_mask", "explore"} & set(demo)
    save_shard(tmp_path / "episode-3.npz", [demo], {"seed": 3, "kept": 1, "steps": 1})
    save_shard(tmp_path / "episode-4.npz", [dagger], {"seed": 4, "kept": 1, "steps": 1})
    taught, relabelled = load_demonstrations(tmp_path)
    assert (taught.result, taught.grasped_mask, taught.explore) == ("lifted_named", 2, "teacher")
    assert (relabelled.result, relabelled.grasped_mask, relabelled.explore) == ("", -1, "learner")


# -- ExploreConfig -----------------------------------------------------------------------------


def test_the_default_exploration_is_valid_and_seeds_follow_the_split():
    config = ExploreConfig(episodes=3, first_episode=5)
    assert abs(config.top + config.sampled - 0.75) < 1e-9 and config.split == "train"
    seeds = config.seeds()
    assert len(set(seeds)) == 3 and seeds[1:] == ExploreConfig(episodes=2, first_episode=6).seeds()
    assert not set(seeds) & set(ExploreConfig(split="val", episodes=3, first_episode=5).seeds())
    assert set(MODES) == {"top", "sampled", "analytic"}


@pytest.mark.parametrize(
    "kwargs,message",
    [
        ({"split": "eval"}, "evaluation seeds are never used"),
        ({"random_object": -0.1}, "random_object must be a probability"),
        ({"random_object": 1.5}, "random_object must be a probability"),
        ({"top": 1.1, "sampled": 0.0}, "top must be a probability"),
        ({"sampled": -0.01}, "sampled must be a probability"),
        ({"top": 0.6, "sampled": 0.5}, "top \\+ sampled must be at most 1"),
        ({"temperature": 0.0}, "temperature must be positive"),
        ({"max_steps": 0}, "max_steps must be in"),
        ({"episodes": 0}, "episodes must be >= 1"),
        ({"first_episode": -1}, "first_episode >= 0"),
    ],
)
def test_bad_exploration_configs_are_refused_naming_the_field(kwargs, message):
    with pytest.raises(ValueError, match=message):
        ExploreConfig(**kwargs)


def test_a_malformed_decoder_name_fails_in_the_config_not_in_every_worker():
    # DemoConfig parses its learner up front for the same reason: in a worker the error only
    # turns every episode into an "episode error" (the manifest keeps their count, not the message).
    with pytest.raises(ValueError, match="brackets"):
        ExploreConfig(decoder="fcn[rank_by=imitation")


def test_probabilities_at_the_bounds_are_accepted():
    assert ExploreConfig(top=1.0, sampled=0.0, random_object=0.0).top == 1.0
    assert ExploreConfig(top=0.3, sampled=0.7, random_object=1.0).sampled == 0.7


# -- the collection (simulator) ----------------------------------------------------------------


@pytest.mark.sim
def test_collect_outcomes_writes_shards_and_a_manifest_and_resumes(tmp_path):
    config = ExploreConfig(episodes=2, first_episode=11, n_objects=(3, 5), max_steps=3)
    manifest = collect_outcomes(config, tmp_path, workers=1, progress=False)
    shards = sorted(tmp_path.glob("episode-*.npz"))
    assert [int(p.stem.split("-")[1]) for p in shards] == sorted(config.seeds())
    assert manifest["kind"] == "outcomes" and manifest["episodes"] == 2 and manifest["seeds"] == config.seeds()
    assert manifest["errors"] == 0
    metas = [shard_meta(p) for p in shards]
    assert manifest["attempts"] == sum(m["kept"] for m in metas) > 0
    assert sum(manifest["results"].values()) == sum(manifest["modes"].values()) == manifest["attempts"]
    assert set(manifest["results"]) <= set(RESULTS) and set(manifest["modes"]) <= set(MODES)
    throughput = manifest["throughput"]
    assert throughput["episodes_this_run"] == 2 and throughput["executed_attempts_per_hour"] > 0
    assert json.loads((tmp_path / "manifest.json").read_text())["attempts"] == manifest["attempts"]
    examples = load_demonstrations(tmp_path)
    assert len(examples) == manifest["attempts"]
    for d in examples:
        assert d.result in RESULTS and d.explore in MODES
        if d.result.startswith("lifted"):
            assert (d.grasped_mask == d.label) == (d.result == "lifted_named")
        assert 0 <= d.grasp_bin < 16 and 0 <= d.label < d.masks.shape[0]
    # A rerun finds every shard and rewrites none of them.
    stamps = [p.stat().st_mtime_ns for p in shards]
    again = collect_outcomes(config, tmp_path, workers=1, progress=False)
    assert [p.stat().st_mtime_ns for p in shards] == stamps
    assert again["attempts"] == manifest["attempts"] and again["throughput"]["episodes_this_run"] == 0
    assert again["throughput"]["executed_attempts_per_hour"] is None
    with pytest.raises(ValueError, match="household-seen"):
        collect_outcomes(ExploreConfig(episodes=2, first_episode=11, object_set="household-seen"), tmp_path, workers=1, progress=False)
    assert [p.stat().st_mtime_ns for p in shards] == stamps


def test_a_demonstration_folder_is_not_taken_for_outcomes(tmp_path):
    (tmp_path / "manifest.json").write_text(json.dumps({"kind": "demonstrations", "config": {"object_set": "seen"}}))
    with pytest.raises(ValueError, match="not exploration outcomes"):
        collect_outcomes(ExploreConfig(episodes=1), tmp_path, workers=1, progress=False)
    (tmp_path / "manifest.json").write_text(json.dumps({"config": {"object_set": "seen"}}))  # a collection older than the kind field
    with pytest.raises(ValueError, match="'demonstration' collection"):
        collect_outcomes(ExploreConfig(episodes=1), tmp_path, workers=1, progress=False)


# -- learning from outcomes: the decoder's loss, its initialisation, its predictions -----------

HEAD = fcn_config("compact", channels=(4, 8, 8), dropout=0.0, success_head=True)
PLAIN = fcn_config("compact", channels=(4, 8, 8), dropout=0.0)
# (outcome, grasped mask: the intended one, another one or none): results lifted_named, missed,
# lifted_other, collision, lifted_named.
ATTEMPTS = [
    (Outcome.OBSTACLE_REMOVED, "intended"),
    (Outcome.GRASP_MISSED, None),
    (Outcome.OBSTACLE_REMOVED, "other"),
    (Outcome.COLLISION, None),
    (Outcome.TARGET_RETRIEVED, "intended"),
]


@pytest.fixture
def examples(tmp_path):
    """Five executed attempts (two successes) on synthetic scenes, then two DAgger labels."""
    policy = FactorisedPolicy(make_selector("heuristic"), make_executor("analytic"), fallback=True)
    attempts, labels = [], []
    for k, (outcome, grasped) in enumerate(ATTEMPTS):
        obs = observe(*random_scene(np.random.default_rng([5, k]), 5))
        decision = policy.act(obs)
        index = decision.selection.index
        mask = index if grasped == "intended" else (index + 1) % obs.n_objects if grasped == "other" else None
        attempts.append(pack_attempt(obs, decision, step_record(obs, decision, outcome, k, mask), "top"))
    for k in range(2):
        obs = observe(*random_scene(np.random.default_rng([6, k]), 5))
        labels.append(pack_step(obs, policy.act(obs), [0], "dagger", k))
    save_shard(tmp_path / "episode-1.npz", attempts, {"seed": 1, "kept": 5, "steps": 5})
    save_shard(tmp_path / "episode-2.npz", labels, {"seed": 2, "kept": 2, "steps": 2})
    return load_demonstrations(tmp_path)


def moved(batch, example, scores):
    """``batch`` with ``example``'s target start moved to the start where ``scores`` ((B, P, P),
    a map of the network) differs most from its value at the current one (an untrained
    network's map is flat away from the objects)."""
    targets = batch[2].clone()
    row, col = (int(v) for v in targets[example])
    own = scores[example]
    flat = int((own - own[row, col]).abs().argmax())
    targets[example] = torch.tensor([flat // own.shape[-1], flat % own.shape[-1]])
    assert (int(targets[example, 0]), int(targets[example, 1])) != (row, col)
    return (*batch[:2], targets, *batch[3:])


def test_success_labels_follow_the_result_and_the_conditioning(examples):
    assert [d.result for d in examples] == ["lifted_named", "missed", "lifted_other", "collision", "lifted_named", "", ""]
    assert [imitation.success_label(d, "object") for d in examples] == [True, False, False, False, True, None, None]
    # The target-conditioned decoder names no object: any obstacle that had to go (or the target) counts.
    assert [imitation.success_label(d, "target") for d in examples] == [True, False, True, False, True, None, None]
    batch = imitation.decoder_batch(examples, HEAD, GripperSpec())
    assert len(batch) == 7 and batch[6].dtype == torch.float32
    assert batch[6][:5].tolist() == [1.0, 0.0, 0.0, 0.0, 1.0] and torch.isnan(batch[6][5:]).all()


def test_failed_attempts_are_not_imitated(examples):
    batch = imitation.decoder_batch(examples, PLAIN, GripperSpec())
    network = FCNNetwork(PLAIN).eval()
    with torch.no_grad():
        loss, metrics = imitation.decoder_loss(network, batch)
        logits = network(batch[0], batch[1])[0]
        for failed in (1, 2, 3):  # missed, lifted another object, collided
            other, other_metrics = imitation.decoder_loss(network, moved(batch, failed, logits))
            assert float(other) == pytest.approx(float(loss), rel=1e-6) and other_metrics["pixel_error"] == pytest.approx(metrics["pixel_error"])
        for imitated in (0, 4, 5):  # successes and DAgger labels (never executed) are imitated
            assert abs(float(imitation.decoder_loss(network, moved(batch, imitated, logits))[0]) - float(loss)) > 1e-4
    assert "success_bce" not in metrics and "success_accuracy" not in metrics  # no head, no BCE


def test_the_success_head_learns_from_every_executed_attempt(examples):
    batch = imitation.decoder_batch(examples, HEAD, GripperSpec())
    torch.manual_seed(0)
    network = FCNNetwork(HEAD).eval()
    with torch.no_grad():
        imitation_only, metrics = imitation.decoder_loss(network, batch, success_weight=0.0)
        weighted, _ = imitation.decoder_loss(network, batch, success_weight=2.0)
        success = network.maps(batch[0], batch[1]).success
        at_start = success[torch.arange(7), batch[2][:, 0], batch[2][:, 1]]
        bce = torch.nn.functional.binary_cross_entropy_with_logits(at_start[:5], batch[6][:5])
        failed_moved, failed_metrics = imitation.decoder_loss(network, moved(batch, 1, success), success_weight=0.0)
    assert metrics["success_bce"] == pytest.approx(float(bce), rel=1e-5) and 0.0 <= metrics["success_accuracy"] <= 1.0
    assert float(weighted) == pytest.approx(float(imitation_only) + 2.0 * float(bce), rel=1e-5)
    # Moving a failed attempt's start leaves the imitation terms and moves the BCE.
    assert float(failed_moved) == pytest.approx(float(imitation_only), rel=1e-6)
    assert abs(failed_metrics["success_bce"] - metrics["success_bce"]) > 1e-4
    # Only DAgger labels: nothing executed, no BCE.
    _, unknown = imitation.decoder_loss(network, imitation.decoder_batch(examples[5:], HEAD, GripperSpec()))
    assert "success_bce" not in unknown


def test_a_batch_of_failures_only_still_trains_the_head(examples):
    network = FCNNetwork(HEAD)
    loss, metrics = imitation.decoder_loss(network, imitation.decoder_batch([examples[i] for i in (1, 2, 3)], HEAD, GripperSpec()))
    loss.backward()
    assert network.success.weight.grad is not None and float(network.success.weight.grad.abs().sum()) > 0
    assert float(network.out.weight.grad.abs().sum()) == 0.0  # no imitation term
    assert metrics["success_bce"] > 0 and math.isnan(metrics["pixel_error"])


def test_predicted_success_is_the_heads_probability_at_each_executed_start(examples):
    torch.manual_seed(1)
    network = FCNNetwork(HEAD).eval()
    probs = imitation.predicted_success(network, examples)
    assert probs.shape == (7,) and probs.dtype == np.float64 and np.all((probs > 0) & (probs < 1))
    assert np.allclose(imitation.predicted_success(network, examples, batch_size=3), probs, atol=1e-6)
    scene, obj, targets, *_ = imitation.decoder_batch(examples, HEAD, GripperSpec())
    with torch.no_grad():
        success = network.maps(scene, obj).success
    expected = torch.sigmoid(success[torch.arange(7), targets[:, 0], targets[:, 1]]).double().numpy()
    assert np.allclose(probs, expected, atol=1e-6)
    assert imitation.predicted_success(network, []).shape == (0,)
    with pytest.raises(ValueError, match="no success head"):
        imitation.predicted_success(FCNNetwork(PLAIN), examples)


def test_initialise_from_copies_every_tensor_but_the_new_head(tmp_path):
    from unveiler.nn.checkpoints import save_checkpoint

    torch.manual_seed(2)
    source = FCNNetwork(PLAIN)
    path = save_checkpoint(tmp_path / "plain.safetensors", source, "fcn", PLAIN.to_dict())
    torch.manual_seed(3)
    network = FCNNetwork(HEAD)
    head_before = {k: v.clone() for k, v in network.state_dict().items() if k.startswith("success.")}
    imitation.initialise_from(network, str(path), "fcn")
    own = network.state_dict()
    for name, tensor in source.state_dict().items():
        assert torch.equal(own[name], tensor), name
    assert set(head_before) == {"success.weight", "success.bias"}
    assert all(torch.equal(own[k], v) for k, v in head_before.items())  # the head keeps its initialisation
    with pytest.raises(ValueError, match="holds a 'sre' checkpoint, not 'fcn'"):
        imitation.initialise_from(FCNNetwork(HEAD), str(save_checkpoint(tmp_path / "sre.safetensors", source, "sre", {})), "fcn")
    wider = fcn_config("compact", channels=(4, 8, 16), dropout=0.0)
    wide = save_checkpoint(tmp_path / "wide.safetensors", FCNNetwork(wider), "fcn", wider.to_dict())
    with pytest.raises(ValueError, match="does not fit the model"):
        imitation.initialise_from(FCNNetwork(HEAD), str(wide), "fcn")
    with pytest.raises(ValueError, match="does not fit the model"):  # a tensor the model lacks: a head into a model without one
        imitation.initialise_from(FCNNetwork(PLAIN), str(save_checkpoint(tmp_path / "head.safetensors", FCNNetwork(HEAD), "fcn", HEAD.to_dict())), "fcn")


def test_initialise_from_a_shipped_name_fine_tunes_the_shipped_decoder():
    from safetensors.torch import load_file

    from unveiler.executors.fcn import default_weights

    network = FCNNetwork(fcn_config("compact", success_head=True))
    imitation.initialise_from(network, "fcn-compact.safetensors", "fcn")
    shipped = load_file(str(default_weights().with_name("fcn-compact.safetensors")))
    own = network.state_dict()
    assert set(own) - set(shipped) == {"success.weight", "success.bias"}
    assert all(torch.equal(own[k], v) for k, v in shipped.items())


def test_train_config_refuses_a_negative_success_weight():
    with pytest.raises(ValueError, match="success_weight must be >= 0"):
        imitation.TrainConfig(component="decoder", success_weight=-0.5)
    assert imitation.TrainConfig(component="decoder", success_weight=0.0, init="fcn-compact.safetensors").init == "fcn-compact.safetensors"


def test_the_collect_outcomes_command_reads_its_flags_and_refuses_bad_ones(tmp_path, monkeypatch, capsys):
    from unveiler.cli import main
    from unveiler.training import outcomes

    seen = []
    manifest = {"episodes": 3, "attempts": 7, "results": {"missed": 7}, "errors": 0, "throughput": {"executed_attempts_per_hour": 12.5}}
    monkeypatch.setattr(outcomes, "collect_outcomes", lambda config, out, workers=1: seen.append((config, out, workers)) or manifest)
    argv = ["collect-outcomes", "--split", "val", "--episodes", "3", "--n-objects", "3", "6", "--top", "0.5", "--sampled", "0.2"]
    assert main([*argv, "--temperature", "0.5", "--workers", "2", "--out", str(tmp_path)]) == 0
    config, out, workers = seen[0]
    assert (config.split, config.episodes, config.n_objects, config.top, config.sampled, config.temperature) == ("val", 3, (3, 6), 0.5, 0.2, 0.5)
    assert out == str(tmp_path) and workers == 2
    assert "7 executed attempts" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="top \\+ sampled must be at most 1"):
        main(["collect-outcomes", "--top", "0.8", "--sampled", "0.5", "--out", str(tmp_path)])
    with pytest.raises(SystemExit):
        main(["collect-outcomes", "--split", "eval", "--out", str(tmp_path)])
    assert len(seen) == 1
