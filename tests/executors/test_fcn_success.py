"""The decoder's success head (issue 19): shared scene features, batched planning over objects,
sampled starts, the ranking map, and checkpoints with and without the head."""

import math

import numpy as np
import pytest
import torch

from tests.fakes import observation_from_boxes, square
from unveiler.core.validation import OptionError
from unveiler.executors.fcn import FCNExecutor, FCNNetwork, fcn_config
from unveiler.synthetic import observe, random_scene

TINY = fcn_config("compact", channels=(4, 8, 8), dropout=0.0, success_head=True)
TINY_PLAIN = fcn_config("compact", channels=(4, 8, 8), dropout=0.0)


def tiny(tmp_path, **options):
    """A fresh tiny decoder with a success head and the same (seeded) random weights each time."""
    return FCNExecutor(config=TINY, allow_random=True, weights=tmp_path / "none.safetensors", **options)


def scene(seed=1, n=6):
    return observe(*random_scene(np.random.default_rng(seed), n))


def same_plan(a, b):
    assert a.grasp == b.grasp
    assert np.array_equal(a.score_maps, b.score_maps)
    assert a.info.get("success_probability") == b.info.get("success_probability")


# -- the network -------------------------------------------------------------------------------


def test_shared_scene_features_give_the_unshared_maps():
    torch.manual_seed(0)
    network = FCNNetwork(TINY).eval()
    scenes, objects = torch.rand(2, 1, 144, 144), torch.rand(6, 1, 144, 144)
    with torch.no_grad():
        shared = network.maps(scenes, objects, network.encode_scene(scenes))
        alone = network.maps(scenes.repeat(3, 1, 1, 1), objects)  # object j with scene j % 2
        logits, aperture = network(scenes.repeat(3, 1, 1, 1), objects)
    assert shared.success is not None and shared.success.shape == (6, 144, 144)
    for ours, theirs in zip(shared, alone):
        assert torch.allclose(ours, theirs, atol=1e-5)
    assert torch.equal(logits, alone.logits) and torch.equal(aperture, alone.aperture)  # forward: the first two maps
    assert float(aperture.min()) >= 0.0 and float(aperture.max()) <= 1.0
    with pytest.raises(ValueError, match="5 object inputs cannot share 2 scene features"):
        network.maps(scenes, objects[:5], network.encode_scene(scenes))


def test_without_a_head_forward_is_unchanged_and_maps_has_no_success():
    torch.manual_seed(0)
    network = FCNNetwork(TINY_PLAIN).eval()
    assert network.success is None
    with torch.no_grad():
        out = network(torch.rand(2, 1, 144, 144), torch.rand(2, 1, 144, 144))
        maps = network.maps(torch.rand(2, 1, 144, 144), torch.rand(2, 1, 144, 144))
    assert isinstance(out, tuple) and len(out) == 2 and out[0].shape == out[1].shape == (2, 144, 144)
    assert maps.success is None


def test_the_head_is_one_more_layer_and_the_rest_keeps_its_initialisation():
    with_head, without = FCNNetwork(TINY).state_dict(), FCNNetwork(TINY_PLAIN).state_dict()
    assert set(with_head) - set(without) == {"success.weight", "success.bias"} and set(without) <= set(with_head)
    assert with_head["success.weight"].shape == (1, 4, 1, 1)


# -- planning ----------------------------------------------------------------------------------


def test_plan_objects_gives_each_objects_own_plan(tmp_path):
    obs = scene()
    batched = tiny(tmp_path).plan_objects(obs, [4, 1, 2])
    for index, plan in zip([4, 1, 2], batched):
        same_plan(plan, tiny(tmp_path).plan(obs, index))  # a fresh executor: plan() remembers its start
        assert plan.is_valid and plan.info["rank_by"] == "product"  # the default with a success head
        assert 0.0 <= plan.info["success_probability"] <= 1.0
    assert len(tiny(tmp_path).plan_objects(obs, [])) == 0
    with pytest.raises(ValueError, match="object index"):
        tiny(tmp_path).plan_objects(obs, [0, 6])


def test_plan_objects_keeps_no_valid_action_plans_in_place(tmp_path):
    # Object 1 is lower than the grasp height (15 mm): the reach check has no push-grasp for it.
    obs = observation_from_boxes([square((30, 30), 5), square((50, 70), 5), square((75, 40), 5)], target=0, heights=[0.05, 0.01, 0.06])
    plans = tiny(tmp_path).plan_objects(obs, [0, 1, 2])
    assert [p.is_valid for p in plans] == [True, False, True]
    assert "no taller than the grasp height" in plans[1].info["reason"]
    same_plan(plans[0], tiny(tmp_path).plan(obs, 0))
    same_plan(plans[2], tiny(tmp_path).plan(obs, 2))


def test_plan_objects_reads_the_memory_and_note_executed_writes_it(tmp_path):
    executor = tiny(tmp_path)
    obs = scene()
    first = executor.plan_objects(obs, [2])[0]
    same_plan(executor.plan_objects(scene(), [2])[0], first)  # the next step on the same scene: nothing was remembered
    step = scene()
    executor.note_executed(step, executor.plan_objects(step, [2])[0])
    after = executor.plan_objects(scene(), [2])[0]  # the scene did not change: the executed start is vetoed
    assert after.grasp != first.grasp and after.info["tried_starts"] == 1
    no_memory = tiny(tmp_path, avoid_repeats=False)
    step = scene()
    no_memory.note_executed(step, no_memory.plan_objects(step, [2])[0])
    same_plan(no_memory.plan_objects(scene(), [2])[0], first)


def test_the_argmax_is_over_the_success_map_and_its_probability_is_reported(tmp_path):
    obs = scene(3, 8)
    for index in range(0, 8, 3):
        plan = tiny(tmp_path, rank_by="success").plan(obs, index)
        k, r, c = np.unravel_index(int(np.argmax(plan.score_maps)), plan.score_maps.shape)
        assert (plan.grasp.rotation_bin, plan.grasp.pixel) == (k, (r, c))
        # The ranking map holds the success logits: its maximum is the reported probability.
        assert plan.info["success_probability"] == pytest.approx(1.0 / (1.0 + math.exp(-float(plan.score_maps.max()))), rel=1e-5)


def test_rank_by_imitation_is_the_argmax_of_the_imitation_logits(tmp_path):
    obs = scene(2, 7)
    by_imitation = tiny(tmp_path, rank_by="imitation")
    by_success = tiny(tmp_path)
    # The same network without its head (the other tensors copied) ranks by the imitation logits.
    plain = FCNExecutor(config=TINY_PLAIN, allow_random=True, weights=tmp_path / "none.safetensors")
    plain.network.load_state_dict({k: v for k, v in by_imitation.network.state_dict().items() if not k.startswith("success.")})
    differ = 0
    for index in range(7):
        ours, reference = by_imitation.plan_objects(obs, [index])[0], plain.plan_objects(obs, [index])[0]
        assert ours.grasp == reference.grasp and np.array_equal(ours.score_maps, reference.score_maps)
        assert ours.info["rank_by"] == reference.info["rank_by"] == "imitation"
        assert 0.0 <= ours.info["success_probability"] <= 1.0 and "success_probability" not in reference.info
        differ += by_success.plan_objects(obs, [index])[0].grasp != ours.grasp
    assert differ > 0  # the two rankings are not the same map
    with pytest.raises(ValueError, match="rank_by"):
        tiny(tmp_path, rank_by="probability")


@pytest.mark.parametrize("rank_by", ["product", "success", "imitation"])
def test_the_ranking_at_the_starts_in_view_is_the_whole_maps_there(tmp_path, monkeypatch, rank_by):
    from unveiler.executors import fcn

    obs = scene(2, 7)
    at_starts = [tiny(tmp_path, rank_by=rank_by).plan(obs, index) for index in range(0, 7, 2)]
    whole = fcn._ranking_values
    # The whole map computed first, then read at the starts: what the checks saw before.
    monkeypatch.setattr(
        fcn, "_ranking_values", lambda rank, logits, success, at: whole(rank, logits, success, None).reshape(-1)[at if at is not None else slice(None)]
    )
    for index, plan in zip(range(0, 7, 2), at_starts):
        assert plan.is_valid
        same_plan(plan, tiny(tmp_path, rank_by=rank_by).plan(obs, index))
    with pytest.raises(ValueError, match="one per start"):
        fcn._Ranking(np.zeros(5, dtype=np.float32), fcn._in_view(obs.shape, 144, 4).starts, whole_map=False)


def test_the_scene_stream_runs_once_per_observation(tmp_path, monkeypatch):
    import dataclasses

    executor, obs = tiny(tmp_path), scene(2, 7)
    encoded = []
    encode = executor.network.encode_scene
    monkeypatch.setattr(executor.network, "encode_scene", lambda scenes: encoded.append(len(scenes)) or encode(scenes))
    first, second = executor.plan_objects(obs, [0])[0], executor.plan_objects(obs, [3, 5])
    assert encoded == [16]  # the second call on the same frame reused the features
    for index, plan in zip([0, 3, 5], [first, *second]):
        same_plan(plan, tiny(tmp_path).plan_objects(obs, [index])[0])
    executor.plan_objects(dataclasses.replace(obs), [0])  # a new frame: encoded anew
    assert encoded == [16, 16]


# -- sampling ----------------------------------------------------------------------------------


def test_sampled_starts_are_seeded_and_pass_every_check(tmp_path):
    obs = scene(4, 8)
    executor = tiny(tmp_path)
    for index, n in ((3, 5), (6, 2)):
        draws = [executor.sample(obs, index, np.random.default_rng(seed)) for seed in range(n)]
        assert [executor.sample(obs, index, np.random.default_rng(seed)).grasp for seed in (0, 1)] == [d.grasp for d in draws[:2]]
        assert len({d.grasp.pixel + (d.grasp.rotation_bin,) for d in draws}) > 1  # a distribution, not the argmax
        for plan in draws:
            k, (r, c) = plan.grasp.rotation_bin, plan.grasp.pixel
            assert np.isfinite(plan.score_maps[k, r, c])
            assert plan.info["sampled"] is True and plan.info["temperature"] == 1.0
            assert 0.0 <= plan.info["success_probability"] <= 1.0
            assert 0.02 <= plan.grasp.aperture <= 0.10
    # The memory is read, not written: sampling leaves the argmax where it was.
    same_plan(executor.plan_objects(obs, [3])[0], tiny(tmp_path).plan_objects(obs, [3])[0])


def test_a_cold_sample_is_the_argmax_and_bad_temperatures_are_refused(tmp_path):
    obs = scene(4, 8)
    executor = tiny(tmp_path)
    cold = executor.sample(obs, 5, np.random.default_rng(0), temperature=1e-6)
    assert cold.grasp == executor.plan_objects(obs, [5])[0].grasp
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(OptionError, match="temperature"):
            executor.sample(obs, 5, np.random.default_rng(0), temperature=bad)


def test_sampling_an_object_without_a_push_grasp_says_so(tmp_path):
    obs = observation_from_boxes([square((30, 30), 5), square((60, 60), 5)], target=0, heights=[0.05, 0.01])
    plan = tiny(tmp_path).sample(obs, 1, np.random.default_rng(0))
    assert not plan.is_valid and "no taller than the grasp height" in plan.info["reason"]


# -- checkpoints -------------------------------------------------------------------------------


def test_a_checkpoint_with_a_head_loads_by_name_without_naming_the_field(tmp_path):
    from unveiler import make_executor
    from unveiler.nn.checkpoints import save_checkpoint

    config = fcn_config("compact", success_head=True)
    torch.manual_seed(3)
    network = FCNNetwork(config)
    path = save_checkpoint(tmp_path / "fcn-outcomes.safetensors", network, "fcn", config.to_dict())
    executor = FCNExecutor(weights=path)
    assert executor.config.success_head is True and executor.network.success is not None
    assert torch.equal(executor.network.success.weight, network.success.weight)
    plan = executor.plan(scene(), 1)
    assert plan.info["rank_by"] == "product" and 0.0 <= plan.info["success_probability"] <= 1.0
    assert make_executor("fcn", weights=str(path)).config.success_head is True  # through the registry and a text path
    assert FCNExecutor(weights=path, success_head=True).config.success_head is True


def test_a_head_named_for_weights_without_one_is_refused(tmp_path):
    from unveiler.nn.checkpoints import CheckpointError, save_checkpoint

    config = fcn_config("compact")
    path = save_checkpoint(tmp_path / "plain.safetensors", FCNNetwork(config), "fcn", config.to_dict())
    assert FCNExecutor(weights=path).config.success_head is False
    with pytest.raises(CheckpointError, match="success_head"):
        FCNExecutor(weights=path, success_head=True)


def test_the_shipped_weights_still_load_without_a_head():
    executor = FCNExecutor()
    assert executor.config.success_head is False and executor.network.success is None
    plan = executor.plan(scene(), 0)
    assert plan.is_valid and plan.info["rank_by"] == "imitation" and "success_probability" not in plan.info
    assert FCNExecutor(rank_by="success").plan(scene(), 0).grasp == plan.grasp  # nothing to rank by but the imitation logits


def test_rank_by_product_adds_the_log_success_to_the_imitation_logits(tmp_path):
    """With every check off, the product ranking map is log sigmoid(success) + imitation logit
    at each start, turned back to the heightmap frame."""
    from unveiler.executors.fcn import rotated_inputs
    from unveiler.perception.rotation import unrotate_score_maps

    obs = scene(4, 7)
    checks_off = {"collision_check": False, "reach_check": False, "edge_margin": 0.0, "avoid_repeats": False}
    executor = tiny(tmp_path, rank_by="product", **checks_off)
    scenes, objects, padding = rotated_inputs(obs, 3, executor.config)
    with torch.inference_mode():
        maps = executor.network.maps(scenes, objects)
    expected = torch.nn.functional.logsigmoid(maps.success) + maps.logits
    expected_maps = padding.crop(unrotate_score_maps(expected.numpy(), fill=-np.inf))
    plan = executor.plan(obs, 3)
    assert plan.info["rank_by"] == "product"
    np.testing.assert_allclose(plan.score_maps, expected_maps, rtol=1e-4, atol=1e-4)
    assert plan.grasp.pixel == tuple(int(i) for i in np.unravel_index(int(np.argmax(expected_maps)), expected_maps.shape)[1:])


@pytest.mark.parametrize(
    "label,condition", [("sre+fcn[weights=fcn-compact-outcomes-r2.safetensors]", "object"), ("target+ppg[weights=fcn-ppg-outcomes-r2.safetensors]", "target")]
)
def test_the_round_two_decoders_ship_with_a_success_head_and_their_training_command(label, condition):
    from unveiler.core.policy_spec import PolicySpec

    executor = PolicySpec.parse(label).build().executor
    assert executor.predicts_success and executor.config.condition == condition
    assert "data/outcomes-compact-r2" in executor.metadata["train_command"]
    plan = executor.plan(scene(), 0)
    assert plan.is_valid and 0.0 <= plan.info["success_probability"] <= 1.0
