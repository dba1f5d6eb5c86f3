"""Imitation training on demonstrations built from synthetic scenes (no simulator)."""

import json

import numpy as np
import pytest
import torch

from unveiler import FactorisedPolicy, make_executor, make_selector
from unveiler.core.types import Outcome
from unveiler.executors.fcn import FCNExecutor, fcn_config
from unveiler.selectors.sre import SRESelector, sre_config
from unveiler.synthetic import observe, random_scene
from unveiler.training import imitation
from unveiler.training.demonstrations import pack_step, save_shard

TINY_SRE = sre_config("compact", input_size=64, resnet_width=4, latent_dim=16, mlp_hidden=16, model_dim=16, heads=2, blocks=1, ff_dim=16)
TINY_FCN = fcn_config("compact", channels=(4, 8, 8))


@pytest.fixture
def demo_folder(tmp_path, monkeypatch):
    """Twelve synthetic episodes of two heuristic + analytic decisions each, as shards."""
    monkeypatch.setitem(imitation.__dict__, "sre_config", lambda name: TINY_SRE)
    monkeypatch.setitem(imitation.__dict__, "fcn_config", lambda name: TINY_FCN)
    policy = FactorisedPolicy(make_selector("heuristic"), make_executor("analytic"), fallback=True)
    folder = tmp_path / "demos"
    folder.mkdir()
    for seed in range(12):
        steps = []
        for k in range(2):
            obs = observe(*random_scene(np.random.default_rng([seed, k]), 5))
            decision = policy.act(obs)
            steps.append(pack_step(obs, decision, [decision.selection.index], Outcome.OBSTACLE_REMOVED, k))
        save_shard(folder / f"episode-{seed}.npz", steps, {"seed": seed, "kept": 2, "steps": 2})
    return folder


@pytest.mark.parametrize("component", ["sre", "decoder"])
def test_training_writes_weights_curves_and_resumes(demo_folder, tmp_path, component):
    out = tmp_path / component
    config = imitation.TrainConfig(component=component, epochs=2, batch_size=4, threads=1, feasibility=component == "decoder")
    curves = imitation.train(config, [demo_folder], out, progress=False)
    assert curves["epoch"] == [1, 2] and all(np.isfinite(curves["train_loss"]))
    assert (out / "curves.png").exists() and json.loads((out / "curves.json").read_text())["epoch"] == [1, 2]
    weights = out / imitation.weights_name(config)
    if component == "sre":
        assert SRESelector(weights=weights, config=TINY_SRE).metadata["kind"] == "sre"
    else:
        assert FCNExecutor(weights=weights, config=TINY_FCN).metadata["kind"] == "fcn"
    # A longer run in the same folder resumes after epoch 2 instead of starting again.
    more = imitation.train(
        imitation.TrainConfig(component=component, epochs=3, batch_size=4, threads=1, feasibility=component == "decoder"), [demo_folder], out, progress=False
    )
    assert more["epoch"] == [1, 2, 3] and more["train_loss"][:2] == curves["train_loss"]
    assert torch.load(out / "state.pt", weights_only=True)["epoch"] == 3
    with pytest.raises(ValueError, match="another training configuration"):
        imitation.train(
            imitation.TrainConfig(component=component, epochs=3, batch_size=8, threads=1, feasibility=component == "decoder"),
            [demo_folder],
            out,
            progress=False,
        )


def test_split_is_by_scene(demo_folder):
    from unveiler.training.data import load_demonstrations

    train, val = imitation.split_by_scene(load_demonstrations(demo_folder), 0.25, seed=0)
    assert {d.seed for d in train}.isdisjoint({d.seed for d in val}) and len(val) == 6


def test_symmetric_views_keep_the_heuristics_choice(demo_folder):
    from unveiler.training.data import load_demonstrations

    heuristic = make_selector("heuristic")
    for d in load_demonstrations(demo_folder)[:4]:
        choice = heuristic.select(imitation.as_observation(d)).index
        for k in range(4):
            for mirror in (False, True):
                view = imitation.symmetric_view(d, k, mirror)
                assert heuristic.select(imitation.as_observation(view)).index == choice


def test_the_placed_target_turns_with_the_scene(demo_folder):
    from unveiler.perception import placed_target
    from unveiler.training.data import load_demonstrations

    d = load_demonstrations(demo_folder)[0]
    placed = placed_target(d.target_reference, d.heightmap.shape, d.target_prior_px, size=100)
    for k in range(4):
        for mirror in (False, True):
            view = imitation.symmetric_view(d, k, mirror)
            turned = np.rot90(placed, k)
            expected = turned[:, ::-1] if mirror else turned
            assert np.array_equal(placed_target(view.target_reference, view.heightmap.shape, view.target_prior_px, size=100), expected)


def test_cosine_learning_rate_falls_from_lr_to_zero():
    cosine = imitation.TrainConfig(epochs=4, lr=1e-3, lr_schedule="cosine")
    assert imitation.learning_rate(cosine, 0.0) == pytest.approx(1e-3)
    assert imitation.learning_rate(cosine, 2.0) == pytest.approx(5e-4)
    assert imitation.learning_rate(cosine, 4.0) == pytest.approx(0.0, abs=1e-12)
    assert imitation.learning_rate(imitation.TrainConfig(epochs=4, lr=1e-3), 3.0) == 1e-3
    with pytest.raises(ValueError, match="lr_schedule"):
        imitation.TrainConfig(lr_schedule="step")


def test_collision_mask_ranks_only_free_starts(demo_folder):
    from unveiler.core.geometry import GripperSpec
    from unveiler.training.data import load_demonstrations

    demos = load_demonstrations(demo_folder)[:4]
    batch = imitation.decoder_batch(demos, TINY_FCN, GripperSpec(), collision_mask=True)
    allowed, targets = batch[5], batch[2]
    assert allowed.shape == (4, 144, 144) and 0 < allowed.float().mean() < 1
    assert all(allowed[i, r, c] for i, (r, c) in enumerate(targets.tolist()))  # the demonstrated start stays in
    network = imitation.FCNNetwork(TINY_FCN).eval()
    masked, _ = imitation.decoder_loss(network, batch)
    unmasked, _ = imitation.decoder_loss(network, (*batch[:5], torch.zeros(0), batch[6]))
    assert float(masked.detach()) < float(unmasked.detach())  # fewer competitors for the demonstrated start
    config = imitation.TrainConfig(component="decoder", epochs=1, batch_size=4, threads=1, collision_mask=True)
    assert imitation.train(config, [demo_folder], demo_folder.parent / "masked", progress=False)["epoch"] == [1]


def test_decoder_augmentation_mirrors_inputs_and_target_across_the_push_axis(demo_folder):
    from unveiler.core.geometry import GripperSpec
    from unveiler.training.data import load_demonstrations

    demos = load_demonstrations(demo_folder)[:8]
    plain = imitation.decoder_batch(demos, TINY_FCN, GripperSpec(), collision_mask=True)
    rng = np.random.default_rng(3)
    flips = np.random.default_rng(3).random(8) < 0.5
    assert flips.any() and not flips.all()
    mirrored = imitation.decoder_batch(demos, TINY_FCN, GripperSpec(), collision_mask=True, rng=rng)
    size = plain[0].shape[-1]
    for i, flipped in enumerate(flips):
        expect = (lambda t: t.flip(-2)) if flipped else (lambda t: t)
        assert torch.equal(mirrored[0][i], expect(plain[0][i])) and torch.equal(mirrored[1][i], expect(plain[1][i]))
        assert torch.equal(mirrored[5][i], expect(plain[5][i]))
        row, col = plain[2][i].tolist()
        assert mirrored[2][i].tolist() == ([size - 1 - row, col] if flipped else [row, col])
        assert mirrored[5][i][tuple(mirrored[2][i].tolist())]  # the demonstrated start stays allowed
    assert torch.equal(mirrored[3], plain[3])


def test_other_rotations_join_the_decoder_cross_entropy(demo_folder):
    from unveiler.core.geometry import GripperSpec
    from unveiler.training.data import load_demonstrations

    assert imitation.contrast_bins(3, 3, None) == [7, 11, 15] and imitation.contrast_bins(3, 15, None) == sorted(
        set(range(16)) - {3}, key=lambda k: (k - 3) % 16
    )
    drawn = imitation.contrast_bins(3, 5, np.random.default_rng(0))
    assert len(set(drawn)) == 5 and 3 not in drawn
    demos = load_demonstrations(demo_folder)[:4]
    single = imitation.decoder_batch(demos, TINY_FCN, GripperSpec())
    batch = imitation.decoder_batch(demos, TINY_FCN, GripperSpec(), other_bins=3)
    assert batch[0].shape == (16, 1, 144, 144) and torch.equal(batch[2], single[2])
    assert torch.equal(batch[0][::4], single[0])  # each demonstration's own rotation comes first
    network = imitation.FCNNetwork(TINY_FCN).eval()
    with torch.no_grad():
        joint, metrics = imitation.decoder_loss(network, batch)
        alone, alone_metrics = imitation.decoder_loss(network, single)
    assert float(joint) > float(alone)  # more competitors for the demonstrated start
    assert 0.0 <= metrics["rotation_accuracy"] <= 1.0 and "rotation_accuracy" not in alone_metrics
    assert metrics["pixel_error"] == pytest.approx(alone_metrics["pixel_error"])
    with pytest.raises(ValueError, match="other_bins cannot be combined"):
        imitation.decoder_batch(demos, TINY_FCN, GripperSpec(), collision_mask=True, other_bins=3)
    with pytest.raises(ValueError, match="other_bins must be in"):
        imitation.TrainConfig(component="decoder", other_bins=16)
    config = imitation.TrainConfig(component="decoder", epochs=1, batch_size=4, threads=1, other_bins=2)
    curves = imitation.train(config, [demo_folder], demo_folder.parent / "contrast", progress=False)
    assert "val_rotation_accuracy" in curves


def test_model_options_reach_the_model_config_and_unknown_ones_are_named(demo_folder, tmp_path, monkeypatch):
    from dataclasses import replace

    from unveiler.executors.ppg import PPGExecutor

    monkeypatch.setitem(imitation.__dict__, "fcn_config", lambda name, **kw: replace(TINY_FCN, **kw))
    config = imitation.TrainConfig(component="decoder", epochs=1, batch_size=4, threads=1, model_options={"condition": "target"})
    imitation.train(config, [demo_folder], tmp_path / "ppg", progress=False)
    weights = tmp_path / "ppg" / imitation.weights_name(config)
    assert PPGExecutor(weights=weights, config=TINY_FCN).config.condition == "target"
    with pytest.raises(Exception, match="condition='target' \\(model 'object'\\)"):
        FCNExecutor(weights=weights, config=TINY_FCN)
    with pytest.raises(ValueError, match="unknown FCNConfig field\\(s\\) \\['bogus'\\]"):
        imitation.model_config_of(imitation.TrainConfig(component="decoder", model_options={"bogus": 1}))
    with pytest.raises(ValueError, match="model_options must be a dict"):
        imitation.TrainConfig(model_options=[("binary_masks", True)])


def test_training_runs_on_its_threads_and_seed_and_leaves_torchs_settings_as_they_were(demo_folder, tmp_path, monkeypatch):
    threads = torch.get_num_threads()
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    config = imitation.TrainConfig(component="sre", epochs=1, batch_size=8, threads=threads + 1)
    seen = []
    original = imitation.sre_loss

    def loss(network, batch):
        seen.append(torch.get_num_threads())
        return original(network, batch)

    monkeypatch.setitem(imitation.__dict__, "sre_loss", loss)
    first = imitation.train(config, [demo_folder], tmp_path / "a", progress=False)
    assert set(seen) == {threads + 1}  # the run's own threads
    assert torch.get_num_threads() == threads and torch.equal(torch.rand(3), expected)  # the caller's, as they were
    assert imitation.train(config, [demo_folder], tmp_path / "b", progress=False)["train_loss"] == first["train_loss"]  # the seed decides
