"""The shared reference workload (``../shared/bench/ref_fcn.py``: a Kiatos-shaped ResFCN over 16
rotations of 144 x 144 on 2 threads), timed in the same run as the other benchmarks so that their
times can be read as ratios to it (these machines differ 2-3x from day to day). Skipped where the
shared folder is not beside the checkout."""

import importlib.util
from pathlib import Path

import pytest
import torch

REFERENCE = Path(__file__).resolve().parents[2] / "shared" / "bench" / "ref_fcn.py"


@pytest.mark.skipif(not REFERENCE.is_file(), reason=f"no reference workload at {REFERENCE}")
def test_reference_fcn_pass(benchmark):
    spec = importlib.util.spec_from_file_location("ref_fcn", REFERENCE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    torch.set_num_threads(2)
    net, x = module.reference_net(), torch.randn(16, 1, 144, 144)
    with torch.inference_mode():
        out = benchmark.pedantic(net, args=(x,), rounds=3, iterations=1, warmup_rounds=1)
    assert out.shape == (16, 1, 144, 144)
