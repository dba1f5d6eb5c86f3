import numpy as np
import pytest
import torch

from unveiler import make_selector
from unveiler.nn.checkpoints import CheckpointError, load_checkpoint, save_checkpoint, verified
from unveiler.nn.resnet import ResNet18, load_torchvision_weights
from unveiler.nn.shipping import ship
from unveiler.selectors.sre import SRENetwork, SRESelector, sre_config, sre_inputs
from unveiler.synthetic import observe, random_scene

TINY = sre_config("compact", input_size=64, resnet_width=4, latent_dim=16, mlp_hidden=16, model_dim=16, heads=2, blocks=1, ff_dim=16, dropout=0.0)


def scene(n=6, seed=0):
    return observe(*random_scene(np.random.default_rng(seed), n))


def test_parameter_counts_of_the_two_configurations():
    with torch.device("meta"):
        paper = sum(p.numel() for p in SRENetwork(sre_config("paper")).parameters())
        compact = sum(p.numel() for p in SRENetwork(sre_config("compact")).parameters())
    assert 75e6 < paper < 85e6  # the paper's "about 80 M"
    assert compact < 3e6


def test_logits_are_equivariant_to_object_order():
    torch.manual_seed(0)
    network = SRENetwork(TINY).eval()
    scene_in, target, objects = sre_inputs(scene(), TINY)
    valid = torch.ones(1, objects.shape[1], dtype=torch.bool)
    perm = torch.tensor([3, 0, 5, 1, 4, 2])
    with torch.no_grad():
        logits, value = network(scene_in, target, objects, valid)
        permuted, value_p = network(scene_in, target, objects[:, perm], valid)
    assert torch.allclose(permuted[0], logits[0, perm], atol=1e-5)
    assert torch.allclose(value, value_p, atol=1e-5)


def test_padded_objects_are_masked_and_change_nothing():
    torch.manual_seed(0)
    network = SRENetwork(TINY).eval()
    scene_in, target, objects = sre_inputs(scene(), TINY)
    n = objects.shape[1]
    padded = torch.cat([objects, torch.randn(1, 3, *objects.shape[2:])], dim=1)
    valid = torch.tensor([[True] * n + [False] * 3])
    with torch.no_grad():
        plain, _ = network(scene_in, target, objects, torch.ones(1, n, dtype=torch.bool))
        masked, _ = network(scene_in, target, padded, valid)
    assert torch.isinf(masked[0, n:]).all() and (masked[0, n:] < 0).all()
    assert torch.allclose(masked[0, :n], plain[0], atol=1e-5)


def test_the_target_input_says_where_the_target_is_or_only_what_it_looks_like():
    obs = scene()
    _, placed, _ = sre_inputs(obs, TINY)
    _, centred, _ = sre_inputs(obs, sre_config("compact", input_size=64, target_input="reference"))
    moved = obs.__class__(obs.heightmap, obs.masks, obs.target_reference, (10.0, 12.0), obs.target_index)
    _, placed_moved, _ = sre_inputs(moved, TINY)
    _, centred_moved, _ = sre_inputs(moved, sre_config("compact", input_size=64, target_input="reference"))
    assert not torch.equal(placed, placed_moved) and torch.equal(centred, centred_moved)
    assert not torch.equal(placed, centred)
    with pytest.raises(ValueError, match="target_input"):
        sre_config("compact", target_input="mask")


def test_resnet_has_torchvision_names_and_loads_their_state_dict(tmp_path):
    model = ResNet18(width=64)
    names = set(model.state_dict())
    for expected in (
        "conv1.weight",
        "bn1.running_mean",
        "layer1.0.conv1.weight",
        "layer2.0.downsample.0.weight",
        "layer2.0.downsample.1.num_batches_tracked",
        "layer4.1.bn2.bias",
        "fc.weight",
    ):
        assert expected in names
    assert len(names) == 122  # torchvision's resnet18 state dict holds 122 entries
    torch.save(model.state_dict(), tmp_path / "resnet18.pth")
    fresh = ResNet18(width=64, num_classes=0)
    assert load_torchvision_weights(fresh, tmp_path / "resnet18.pth") == ["fc.weight", "fc.bias"]
    assert torch.equal(fresh.conv1.weight, model.conv1.weight)
    with pytest.raises(ValueError, match="width 16"):
        load_torchvision_weights(ResNet18(width=16), tmp_path / "resnet18.pth")


def test_checkpoints_check_kind_configuration_and_damage(tmp_path):
    network = SRENetwork(TINY)
    path = save_checkpoint(tmp_path / "sre.safetensors", network, "sre", TINY.to_dict(), seed=3)
    other = SRENetwork(TINY)
    assert load_checkpoint(path, other, "sre", TINY.to_dict())["seed"] == 3
    assert all(torch.equal(a, b) for a, b in zip(network.state_dict().values(), other.state_dict().values()))
    with pytest.raises(CheckpointError, match="'sre' checkpoint, not 'fcn'"):
        load_checkpoint(path, other, "fcn", TINY.to_dict())
    with pytest.raises(CheckpointError, match="model_dim=16 \\(model 32\\)"):
        load_checkpoint(path, other, "sre", {**TINY.to_dict(), "model_dim": 32})
    damaged = tmp_path / "damaged.safetensors"
    damaged.write_bytes(path.read_bytes()[:200])
    with pytest.raises(CheckpointError, match="damaged"):
        load_checkpoint(damaged, other, "sre", TINY.to_dict())
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "missing.safetensors", other, "sre", TINY.to_dict())


def test_a_checkpoint_older_than_the_placed_target_loads_only_as_a_reference_sre(tmp_path):
    old_config = {k: v for k, v in TINY.to_dict().items() if k != "target_input"}  # written before the field existed
    path = save_checkpoint(tmp_path / "old.safetensors", SRENetwork(TINY), "sre", old_config)
    selector = SRESelector(weights=path, config=TINY, target_input="reference")
    assert selector.config.target_input == "reference"
    with pytest.raises(CheckpointError, match="target_input='reference' \\(model 'placed'\\)"):
        SRESelector(weights=path, config=TINY)
    with pytest.raises(ValueError, match="unknown SRE option"):
        SRESelector(weights=path, target="reference")


def test_shipped_weights_are_hash_checked(tmp_path):
    path = save_checkpoint(tmp_path / "src" / "sre-tiny.safetensors", SRENetwork(TINY), "sre", TINY.to_dict())
    manifest = ship([path], tmp_path / "weights")
    shipped = tmp_path / "weights" / "sre-tiny.safetensors"
    assert manifest["files"]["sre-tiny.safetensors"]["metadata"]["kind"] == "sre"
    assert verified(shipped) == shipped
    data = bytearray(shipped.read_bytes())
    data[-1] ^= 0xFF
    shipped.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="SHA-256"):
        verified(shipped)


def test_selector_answers_and_refuses_missing_weights(tmp_path):
    selector = make_selector("sre", config=TINY, allow_random=True, weights=tmp_path / "none.safetensors")
    obs = scene(8)
    selection = selector.select(obs)
    assert selection.probs.shape == (obs.n_objects,) and np.isclose(selection.probs.sum(), 1.0)
    assert selection.index == int(np.argmax(selection.probs))
    assert selector.select(obs).probs.tolist() == selection.probs.tolist()  # eval mode: deterministic
    with pytest.raises(CheckpointError, match="no sre weights at .*unveiler train sre"):
        SRESelector(weights=tmp_path / "none.safetensors", config=TINY)


def test_a_bare_file_name_loads_a_file_shipped_beside_the_default(tmp_path, monkeypatch):
    from unveiler.nn.checkpoints import load_for_inference

    folder = tmp_path / "weights"
    save_checkpoint(folder / "sre-other.safetensors", SRENetwork(TINY), "sre", TINY.to_dict(), stage="other")
    monkeypatch.chdir(tmp_path)  # no sre-other.safetensors in the working directory
    meta = load_for_inference(SRENetwork(TINY), "sre-other.safetensors", folder / "sre-default.safetensors", "sre", TINY.to_dict(), False, "train")
    assert meta["stage"] == "other"
    with pytest.raises(CheckpointError, match="no sre weights at sre-missing.safetensors"):
        load_for_inference(SRENetwork(TINY), "sre-missing.safetensors", folder / "sre-default.safetensors", "sre", TINY.to_dict(), False, "train")


def test_a_network_loaded_for_inference_is_channels_last_folded_and_not_saved_again(tmp_path):
    from unveiler.nn.checkpoints import load_for_inference

    trained = SRENetwork(TINY).eval()
    save_checkpoint(tmp_path / "sre.safetensors", trained, "sre", TINY.to_dict())
    loaded = SRENetwork(TINY)
    load_for_inference(loaded, tmp_path / "sre.safetensors", tmp_path / "default.safetensors", "sre", TINY.to_dict(), False, "train")
    kernels = [p for p in loaded.parameters() if p.dim() == 4]
    assert kernels and all(p.is_contiguous(memory_format=torch.channels_last) for p in kernels)
    assert not all(p.is_contiguous() for p in kernels)  # 1 x 1 kernels are both
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in loaded.modules())
    obs = observe(*random_scene(np.random.default_rng(4), 5))
    inputs = (*sre_inputs(obs, TINY), torch.ones(1, obs.n_objects, dtype=torch.bool))
    with torch.inference_mode():
        assert torch.allclose(loaded(*inputs)[0], trained(*inputs)[0], atol=1e-4)  # the layout and the folding, not the function, changed
    with pytest.raises(CheckpointError, match="folded"):
        save_checkpoint(tmp_path / "again.safetensors", loaded, "sre", TINY.to_dict())


def test_building_the_selector_leaves_torchs_random_state_and_threads_alone(tmp_path):
    threads = torch.get_num_threads()
    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    first = SRESelector(weights=tmp_path / "none.safetensors", config=TINY, allow_random=True, seed=5)
    assert torch.equal(torch.rand(3), expected) and torch.get_num_threads() == threads
    again = SRESelector(weights=tmp_path / "none.safetensors", config=TINY, allow_random=True, seed=5)
    assert all(torch.equal(a, b) for a, b in zip(first.network.state_dict().values(), again.network.state_dict().values()))


def test_a_wrong_shaped_tensor_and_non_json_metadata_are_named(tmp_path):
    """Issue 17, finding 10: a tensor of another shape and metadata that is not JSON are a
    CheckpointError naming the file and the tensor or field, not a torch or json error."""
    import json

    from safetensors.torch import save_file

    from unveiler.nn.checkpoints import read_metadata

    network = SRENetwork(TINY)
    tensors = {name: t.detach().clone().contiguous() for name, t in network.state_dict().items()}
    name = next(n for n, t in tensors.items() if t.ndim == 2)
    tensors[name] = torch.zeros(tensors[name].shape[0] + 1, tensors[name].shape[1])
    resized = tmp_path / "resized.safetensors"
    save_file(tensors, str(resized), metadata={"kind": "sre", "config": json.dumps(TINY.to_dict())})
    with pytest.raises(CheckpointError, match=f"resized.safetensors does not fit the model: 1 tensor\\(s\\) of another shape: {name}"):
        load_checkpoint(resized, SRENetwork(TINY), "sre", TINY.to_dict())

    good = {n: t.detach().contiguous() for n, t in network.state_dict().items()}
    not_json = tmp_path / "not-json.safetensors"
    save_file(good, str(not_json), metadata={"kind": "sre", "config": "{model_dim: 16"})
    with pytest.raises(CheckpointError, match="not-json.safetensors: metadata field 'config' is not JSON"):
        read_metadata(not_json)
    listed = tmp_path / "listed.safetensors"
    save_file(good, str(listed), metadata={"kind": "sre", "config": "[1, 2]"})
    with pytest.raises(CheckpointError, match="'config' must be a JSON object"):
        load_checkpoint(listed, SRENetwork(TINY), "sre", TINY.to_dict())


def test_a_damaged_manifest_is_named(tmp_path):
    """Issue 17, finding 10: a manifest that is not JSON is a CheckpointError naming it."""
    path = save_checkpoint(tmp_path / "sre-tiny.safetensors", SRENetwork(TINY), "sre", TINY.to_dict())
    (tmp_path / "manifest.json").write_bytes(b"\xff{not json")
    with pytest.raises(CheckpointError, match="manifest.json is damaged"):
        verified(path)


@pytest.mark.parametrize(
    "options, message",
    [
        ({"weights": 123}, "weights must be a file path"),
        ({"seed": "x"}, "seed must be an integer"),
        ({"allow_random": "yes"}, "allow_random must be true or false"),
        ({"dropout": "hot"}, "SRE option dropout must be a finite number"),
        ({"heads": 0}, "SRE option heads must be an integer >= 1"),
        ({"binary_masks": 1}, "SRE option binary_masks must be true or false"),
    ],
)
def test_sre_option_type_errors_name_the_option(options, message):
    """Issue 17, finding 10: `weights=123` and options of the wrong type raise a ValueError naming
    the option and what it takes (they crashed inside pathlib, int() or a comparison)."""
    with pytest.raises(ValueError, match=message):
        make_selector("sre", config=TINY, **options)


def test_load_for_inference_refuses_a_weights_value_that_is_not_a_path(tmp_path):
    """Issue 17, finding 10: the loader itself names `weights` (not a pathlib TypeError)."""
    from unveiler.nn.checkpoints import load_for_inference

    with pytest.raises(CheckpointError, match="weights must be a file path"):
        load_for_inference(SRENetwork(TINY), 123, tmp_path / "sre.safetensors", "sre", TINY.to_dict(), True, "train")  # type: ignore[arg-type]
