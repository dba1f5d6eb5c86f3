import numpy as np
import pytest

from unveiler import make_executor
from unveiler.executors.fcn import FCNNetwork, fcn_config
from unveiler.perception import pad_for_rotation, rotate_to_bin
from unveiler.synthetic import observe, random_scene
from unveiler.training.imitation import _rotated_pixel

TINY = fcn_config("compact", channels=(4, 8, 8), dropout=0.0)


def test_plans_cover_16_rotations_and_are_deterministic(tmp_path):
    obs = observe(*random_scene(np.random.default_rng(1), 6))
    executor = make_executor("fcn", config=TINY, allow_random=True, weights=tmp_path / "none.safetensors")
    plan = executor.plan(obs, 2)
    assert plan.score_maps.shape == (16, 100, 100) and plan.is_valid
    k, r, c = np.unravel_index(int(np.argmax(plan.score_maps)), plan.score_maps.shape)
    assert (plan.grasp.rotation_bin, plan.grasp.pixel) == (k, (r, c))
    assert 0.02 <= plan.grasp.aperture <= 0.10
    again = executor.plan(obs, 2)
    assert np.array_equal(again.score_maps, plan.score_maps)  # no dropout at inference
    with pytest.raises(ValueError, match="object index"):
        executor.plan(obs, 6)


def test_rotated_training_targets_match_the_rotation_of_the_maps():
    heights = np.zeros((100, 100), dtype=np.float32)
    heights[30, 70] = 1.0
    padded, padding = pad_for_rotation(heights)
    for k in range(16):
        rotated = rotate_to_bin(padded, k)
        row, col = _rotated_pixel(np.array([30, 70]), k, padding.top, padding.left, padding.size)
        rr, cc = np.unravel_index(np.argmax(rotated), rotated.shape)
        assert abs(rr - row) <= 1 and abs(cc - col) <= 1, k


def test_parameter_counts():
    import torch

    with torch.device("meta"):
        paper = sum(p.numel() for p in FCNNetwork(fcn_config("paper")).parameters())
        compact = sum(p.numel() for p in FCNNetwork(fcn_config("compact")).parameters())
    assert 10e6 < paper < 14e6 and compact < 0.5e6


def test_collision_check_keeps_the_fingers_off_neighbours(tmp_path):
    from tests.executors.test_analytic import SPEC, WORKSPACE, finger_centres, heights_at

    checked = make_executor("fcn", config=TINY, allow_random=True, weights=tmp_path / "none.safetensors", avoid_repeats=False)
    unchecked = make_executor("fcn", config=TINY, allow_random=True, weights=tmp_path / "none.safetensors", collision_check=False)
    collided = 0
    for seed in range(4):
        obs = observe(*random_scene(np.random.default_rng(seed), 12))
        for index in range(0, obs.n_objects, 3):
            plan = checked.plan(obs, index)
            assert plan.is_valid and 0 < plan.info["vetoed_fraction"] < 1
            assert np.all(heights_at(obs, finger_centres(plan.grasp)) < SPEC.grasp_height)  # descent free
            fingers = finger_centres(unchecked.plan(obs, index).grasp)
            px = WORKSPACE.world_to_pixel(np.array(fingers))
            off_table = px.min() < 0 or px.max() >= 100
            collided += int(off_table or np.any(heights_at(obs, fingers) >= SPEC.grasp_height))
    assert collided > 0  # the untrained network alone puts fingers on objects or off the table
    with pytest.raises(ValueError, match="collision_check"):
        make_executor("fcn", config=TINY, allow_random=True, weights=tmp_path / "none.safetensors", collision_check="yes")


def test_testing_only_the_starts_in_view_changes_nothing(tmp_path, monkeypatch):
    from unveiler.executors import fcn

    executor = make_executor("fcn", config=TINY, allow_random=True, weights=tmp_path / "none.safetensors", avoid_repeats=False)
    obs = observe(*random_scene(np.random.default_rng(5), 10))
    in_view = [executor.plan(obs, i) for i in range(3)]
    assert all(len(used) < 0.75 * 144 * 144 for used in fcn._starts_in_view(obs.shape))  # a real saving
    # Every check reads its starts from _in_view (the in-view starts of every bin at once), the
    # collision check those of them whose fingers can stay on the workspace (_collision_view).
    monkeypatch.setattr(fcn, "_in_view", lambda shape, size, margin: fcn._in_view_of(np.arange(16 * size * size), shape, size, margin))
    monkeypatch.setattr(fcn, "_collision_view", lambda view, *args: view)
    everywhere = [executor.plan(obs, i) for i in range(3)]
    for a, b in zip(in_view, everywhere):
        assert a.grasp == b.grasp and np.array_equal(a.score_maps, b.score_maps)


def test_config_fields_can_be_overridden_by_name_and_unknown_ones_are_refused(tmp_path):
    executor = make_executor("fcn", config="compact", allow_random=True, weights=tmp_path / "none.safetensors", stem_stride=2)
    assert executor.config.stem_stride == 2 and executor.config.channels == (12, 24, 48)
    with pytest.raises(ValueError, match="unknown decoder option"):
        make_executor("fcn", allow_random=True, weights=tmp_path / "none.safetensors", stride=2)


def test_objects_near_an_edge_are_not_pushed_toward_it():
    from unveiler.executors.fcn import bins_toward_near_edges

    near_plus_x = np.zeros((100, 100), dtype=bool)
    near_plus_x[40:50, 92:98] = True  # 1 px (5 mm) from the last column
    assert np.flatnonzero(bins_toward_near_edges(near_plus_x, 0.005, 0.03)).tolist() == [0, 1, 2, 14, 15]
    near_plus_y = np.zeros((100, 100), dtype=bool)
    near_plus_y[1:8, 40:50] = True  # row 0 is the +y edge: pushes at 45-135 degrees point off it
    assert np.flatnonzero(bins_toward_near_edges(near_plus_y, 0.005, 0.03)).tolist() == [2, 3, 4, 5, 6]
    assert not bins_toward_near_edges(near_plus_y, 0.005, 0.0).any()
    assert not bins_toward_near_edges(near_plus_y, 0.005, 0.005).any()  # exactly at the margin is allowed


def test_the_decoder_never_pushes_a_near_edge_object_toward_the_edge(tmp_path):
    from unveiler.perception.masks import boundary_distance, mask_centroids

    obs = observe(*random_scene(np.random.default_rng(3), 8))
    index = int(np.argmin(boundary_distance(mask_centroids(obs.masks), obs.shape)))  # the object nearest an edge
    guarded = make_executor("fcn", config=TINY, allow_random=True, weights=tmp_path / "none.safetensors", edge_margin=0.25)
    plan = guarded.plan(obs, index)
    vetoed = plan.info["edge_vetoed_bins"]
    assert vetoed and plan.grasp.rotation_bin not in vetoed
    assert not np.isfinite(plan.score_maps[vetoed]).any()


@pytest.mark.parametrize("upsample", ["bilinear", "bicubic"])
def test_only_cubic_upsampling_lets_the_start_fall_between_the_stride_4_nodes(upsample):
    """A bilinear interpolant peaks at its nodes: with stride-4 maps every argmax lies on rows
    and columns 1 or 2 modulo 4 (the pixels next to a node); a cubic one can peak anywhere."""
    import torch

    torch.manual_seed(0)
    network = FCNNetwork(fcn_config("compact", channels=(4, 8, 8), dropout=0.0, upsample=upsample)).eval()
    with torch.no_grad():
        logits, _ = network(torch.rand(32, 1, 144, 144), torch.rand(32, 1, 144, 144))
    flat = logits.reshape(32, -1).argmax(dim=1)
    phases = {(int(i) // 144 % 4, int(i) % 144 % 4) for i in flat}
    if upsample == "bilinear":
        assert phases <= {(1, 1), (1, 2), (2, 1), (2, 2)}
    else:
        assert phases - {(1, 1), (1, 2), (2, 1), (2, 2)}


def test_a_checkpoint_older_than_the_upsample_field_loads_only_as_bilinear(tmp_path):
    from unveiler.nn.checkpoints import CheckpointError, save_checkpoint

    old_config = {k: v for k, v in TINY.to_dict().items() if k != "upsample"}  # written before the field existed
    path = save_checkpoint(tmp_path / "old.safetensors", FCNNetwork(TINY), "fcn", old_config)
    assert make_executor("fcn", weights=path, config=TINY, upsample="bilinear").config.upsample == "bilinear"
    with pytest.raises(CheckpointError, match="upsample='bilinear' \\(model 'bicubic'\\)"):
        make_executor("fcn", weights=path, config=TINY)
    with pytest.raises(ValueError, match="FCNConfig.upsample must be one of"):
        fcn_config("compact", upsample="nearest")


def test_the_target_guard_vetoes_exactly_the_starts_whose_fingers_sweep_a_target_at_the_edge(tmp_path):
    from unveiler.executors.fcn import edge_gaps
    from unveiler.perception.masks import boundary_distance, mask_centroids
    from unveiler.perception.rotation import unrotate_score_maps

    objects, _ = random_scene(np.random.default_rng(3), 8)
    probe = observe(objects, 0)
    target = int(np.argmin(boundary_distance(mask_centroids(probe.masks), probe.shape)))  # nearest an edge
    obs = observe(objects, target)
    assert obs.target_index is not None
    gap = min(edge_gaps(obs.masks[obs.target_index], obs.pixel_size))
    selected = (obs.target_index + 1) % len(obs.masks)
    options = dict(config=TINY, allow_random=True, weights=tmp_path / "none.safetensors", edge_margin=0.0)
    before = make_executor("fcn", **options).plan(obs, selected)
    guard = make_executor("fcn", **options, target_guard_margin=gap + 0.01)
    after = guard.plan(obs, selected)
    assert after.info["target_guard"] and after.is_valid
    # Far from the edge by the guard's measure: nothing changes.
    assert np.array_equal(make_executor("fcn", **options, target_guard_margin=gap).plan(obs, selected).score_maps, before.score_maps)
    # The maps lose exactly the starts the sweep test flags (at the apertures the network predicts).
    import torch

    from unveiler.executors.fcn import rotated_inputs

    scenes, objs, padding = rotated_inputs(obs, selected, guard.config)
    with torch.no_grad():
        _, aperture = guard.network(scenes, objs)
    g = guard.gripper
    widths = (g.aperture_min + aperture.numpy() * (g.aperture_max - g.aperture_min)).astype(np.float32)
    sweeps = guard._sweeps_over(obs.masks[obs.target_index] & (obs.heightmap > g.grasp_height), widths, obs.pixel_size)
    swept = padding.crop(unrotate_score_maps(np.where(sweeps, 1.0, 0.0), fill=0.0)) > 0.5
    assert swept.any()
    assert np.array_equal(np.isfinite(after.score_maps), np.isfinite(before.score_maps) & ~swept)


@pytest.mark.parametrize("size_in,size_out", [(36, 144), (9, 36), (5, 17)])
def test_the_matrix_bicubic_upsampling_is_pytorchs(size_in, size_out):
    import torch
    import torch.nn.functional as F

    from unveiler.executors.fcn import upsample

    maps = torch.randn(3, 2, size_in, size_in, generator=torch.Generator().manual_seed(0))
    expected = F.interpolate(maps, size=(size_out, size_out), mode="bicubic", align_corners=False)
    assert torch.allclose(upsample(maps, (size_out, size_out), "bicubic"), expected, atol=1e-5)
    assert torch.equal(upsample(maps, (size_out, size_out), "bilinear"), F.interpolate(maps, size=(size_out, size_out), mode="bilinear", align_corners=False))


def test_upsampling_made_while_planning_can_train_afterwards():
    import torch

    from unveiler.executors.fcn import upsample

    with torch.inference_mode():
        upsample(torch.zeros(1, 1, 6, 6), (24, 24), "bicubic")
    maps = torch.ones(1, 1, 6, 6, requires_grad=True)
    upsample(maps, (24, 24), "bicubic").sum().backward()
    assert maps.grad is not None and torch.isfinite(maps.grad).all()


def test_the_target_conditioned_decoder_sees_the_target_whatever_the_index(tmp_path):
    from dataclasses import replace

    from unveiler.executors.fcn import rotated_inputs

    obs = observe(*random_scene(np.random.default_rng(3), 6))
    t = obs.target_index
    other = (t + 1) % obs.n_objects
    target_config = replace(TINY, condition="target")
    _, seen_for_other, _ = rotated_inputs(obs, other, target_config, bins=[0, 5])
    _, seen_for_target, _ = rotated_inputs(obs, t, TINY, bins=[0, 5])
    assert np.array_equal(seen_for_other.numpy(), seen_for_target.numpy())
    ppg = make_executor("ppg", weights=tmp_path / "none.safetensors", config=TINY, allow_random=True, edge_margin=0.0, avoid_repeats=False)
    assert np.array_equal(ppg.plan(obs, other).score_maps, ppg.plan(obs, t).score_maps)
    with pytest.raises(ValueError, match="target-conditioned"):
        make_executor("ppg", condition="object", allow_random=True)


def test_a_hidden_target_is_seen_as_its_reference_at_the_prior():
    from unveiler.executors.fcn import conditioning_heights

    obs = observe(*random_scene(np.random.default_rng(4), 6, hidden_target=True))
    assert obs.target_index is None
    seen = conditioning_heights(obs, 0, "target")
    r, c = (int(round(v)) for v in obs.target_prior_px)
    assert seen.shape == obs.shape and seen[r, c] > 0
    assert seen.sum() == pytest.approx(float(obs.target_reference.sum()), rel=0.05)  # the whole reference, unless it leaves the frame
    assert np.array_equal(conditioning_heights(obs, 0, "object"), np.where(obs.masks[0], obs.heightmap, 0.0))


def test_building_the_decoder_leaves_torchs_random_state_and_threads_alone(tmp_path):
    import torch

    from unveiler.executors.fcn import FCNExecutor

    threads = torch.get_num_threads()
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    first = FCNExecutor(config=TINY, allow_random=True, weights=tmp_path / "none.safetensors", seed=5)
    assert torch.equal(torch.rand(3), expected) and torch.get_num_threads() == threads
    again = FCNExecutor(config=TINY, allow_random=True, weights=tmp_path / "none.safetensors", seed=5)
    other = FCNExecutor(config=TINY, allow_random=True, weights=tmp_path / "none.safetensors", seed=6)
    weights = [next(e.network.parameters()).detach() for e in (first, again, other)]
    assert torch.equal(weights[0], weights[1]) and not torch.equal(weights[0], weights[2])  # the seed decides
    with pytest.raises(ValueError, match="unknown decoder option"):
        FCNExecutor(config=TINY, allow_random=True, weights=tmp_path / "none.safetensors", threads=2)  # threads are the caller's


def test_a_decoder_checkpoint_with_a_wrong_shaped_tensor_is_named(tmp_path):
    """Issue 17, finding 10: a tensor of another shape in a decoder checkpoint is a CheckpointError
    naming the file and the tensor (it was a torch size-mismatch RuntimeError), and `weights=123`
    names the option."""
    import json

    import torch
    from safetensors.torch import save_file

    from unveiler.nn.checkpoints import CheckpointError

    tensors = {name: t.detach().clone().contiguous() for name, t in FCNNetwork(TINY).state_dict().items()}
    name = next(n for n, t in tensors.items() if t.ndim == 4)
    tensors[name] = torch.zeros(tensors[name].shape[0] + 2, *tensors[name].shape[1:])
    path = tmp_path / "fcn-resized.safetensors"
    save_file(tensors, str(path), metadata={"kind": "fcn", "config": json.dumps(TINY.to_dict())})
    with pytest.raises(CheckpointError, match=f"fcn-resized.safetensors does not fit the model: .*{name}"):
        make_executor("fcn", weights=path, config=TINY)
    with pytest.raises(ValueError, match="weights must be a file path"):
        make_executor("fcn", weights=123, config=TINY)
