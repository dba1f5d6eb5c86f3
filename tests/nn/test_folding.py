import numpy as np
import pytest
import torch
from torch import nn

from unveiler.executors.fcn import FCNNetwork, fcn_config
from unveiler.nn.checkpoints import CheckpointError, load_checkpoint, save_checkpoint
from unveiler.nn.folding import fold_batch_norms, is_folded, trained_parameter_count
from unveiler.nn.resnet import ResNet18
from unveiler.perception.learned_segmenter import IN_CHANNELS, SegmenterNetConfig, build_network


def _randomised_statistics(network: nn.Module, seed: int) -> nn.Module:
    """Give every batch norm running statistics and an affine map far from the identity, so
    that a fold that drops or misplaces one changes the output."""
    generator = torch.Generator().manual_seed(seed)
    for module in network.modules():
        if isinstance(module, nn.BatchNorm2d):
            n = module.num_features
            module.running_mean.copy_(torch.randn(n, generator=generator))
            module.running_var.copy_(torch.rand(n, generator=generator) * 2 + 0.2)
            with torch.no_grad():
                module.weight.copy_(torch.randn(n, generator=generator))
                module.bias.copy_(torch.randn(n, generator=generator))
    return network.eval()


def test_a_folded_resnet_computes_what_it_did_and_has_no_batch_norm_left():
    plain = _randomised_statistics(ResNet18(width=8, num_classes=0), seed=1)
    folded = ResNet18(width=8, num_classes=0)
    folded.load_state_dict(plain.state_dict())
    folded.eval()
    # The stem, two norms per block and the three downsampling branches.
    assert fold_batch_norms(folded) == 1 + 2 * 8 + 3
    assert not any(isinstance(m, nn.BatchNorm2d) for m in folded.modules()) and is_folded(folded)
    images = torch.randn(3, 3, 64, 64, generator=torch.Generator().manual_seed(2))
    with torch.inference_mode():
        assert torch.allclose(folded(images), plain(images), rtol=1e-4, atol=1e-4)


def test_the_decoder_and_the_segmenter_fold_every_norm_and_keep_their_outputs():
    config = fcn_config("compact", channels=(4, 8, 8), dropout=0.0, success_head=True)
    decoder = _randomised_statistics(FCNNetwork(config), seed=3)
    folded_decoder = FCNNetwork(config)
    folded_decoder.load_state_dict(decoder.state_dict())
    folded_decoder.eval()
    segmenter_config = SegmenterNetConfig()
    segmenter = _randomised_statistics(build_network(segmenter_config), seed=4)
    folded_segmenter = build_network(segmenter_config)
    folded_segmenter.load_state_dict(segmenter.state_dict())
    folded_segmenter.eval()
    for network in (folded_decoder, folded_segmenter):
        fold_batch_norms(network)
        assert not any(isinstance(m, nn.BatchNorm2d) for m in network.modules())
    generator = torch.Generator().manual_seed(5)
    scene, obj = torch.rand(16, 1, 96, 96, generator=generator), torch.rand(16, 1, 96, 96, generator=generator)
    heights = torch.rand(2, IN_CHANNELS, 64, 64, generator=generator)
    with torch.inference_mode():
        before, after = decoder.maps(scene, obj), folded_decoder.maps(scene, obj)
        for a, b in ((before.logits, after.logits), (before.aperture, after.aperture), (before.success, after.success)):
            assert torch.allclose(a, b, rtol=1e-4, atol=1e-4)
        assert torch.allclose(segmenter(heights), folded_segmenter(heights), rtol=1e-4, atol=1e-4)


def test_a_norm_whose_input_is_not_the_convolution_before_it_is_left_alone():
    class Elsewhere(nn.Module):
        """A norm defined after a convolution in a Sequential-less module, applied to its input."""

        def __init__(self) -> None:
            super().__init__()
            self.conv = nn.Conv2d(2, 2, 3, padding=1, bias=False)
            self.norm = nn.BatchNorm2d(2)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return self.conv(self.norm(x))

    network = _randomised_statistics(Elsewhere(), seed=6)
    assert fold_batch_norms(network) == 0 and not is_folded(network)
    assert isinstance(network.norm, nn.BatchNorm2d)


def test_folding_needs_eval_mode():
    with pytest.raises(ValueError, match="eval mode"):
        fold_batch_norms(ResNet18(width=4, num_classes=0).train())


def test_a_folded_network_is_neither_saved_nor_loaded_into(tmp_path):
    network = ResNet18(width=4, num_classes=0).eval()
    save_checkpoint(tmp_path / "plain.safetensors", network, "resnet", {})
    fold_batch_norms(network)
    with pytest.raises(CheckpointError, match="cannot save resnet weights to .*folded into its convolutions"):
        save_checkpoint(tmp_path / "folded.safetensors", network, "resnet", {})
    assert not (tmp_path / "folded.safetensors").exists()
    with pytest.raises(CheckpointError, match="cannot load .*plain.safetensors.*folded"):
        load_checkpoint(tmp_path / "plain.safetensors", network, "resnet", {})
    assert np.isfinite(network(torch.zeros(1, 3, 32, 32)).detach().numpy()).all()


def test_a_folded_network_still_counts_the_parameters_it_was_trained_with():
    from unveiler.eval.efficiency import parameter_count
    from unveiler.executors.fcn import FCNExecutor

    network = ResNet18(width=4, num_classes=0).eval()
    trained = sum(p.numel() for p in network.parameters())
    fold_batch_norms(network)
    fold_batch_norms(network)  # a second fold finds nothing and keeps the first count
    assert sum(p.numel() for p in network.parameters()) < trained == trained_parameter_count(network)
    executor = FCNExecutor()
    assert parameter_count(executor) == sum(p.numel() for p in FCNNetwork(executor.config).parameters())
