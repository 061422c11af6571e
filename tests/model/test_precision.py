"""Which arithmetic runs: bf16 only where the CPU multiplies it natively, fp32 elsewhere, fp16 AMP on CUDA."""

import pytest
import torch

import xray6d.model.precision as precision
from xray6d.errors import ConfigError


@pytest.mark.parametrize("flags, isa, auto", [
    ({"avx2", "fma"}, "avx2", "fp32"),
    ({"avx2", "avx512f"}, "avx512", "fp32"),
    ({"avx2", "avx512f", "avx512_bf16"}, "avx512_bf16", "bf16"),
    ({"avx2", "avx512f", "amx_tile", "amx_bf16"}, "amx", "bf16"),
    (set(), "basic", "fp32"),
])
def test_auto_picks_bf16_only_where_it_is_native(monkeypatch, flags, isa, auto):
    monkeypatch.setattr(precision, "cpu_flags", lambda: frozenset(flags))
    assert precision.cpu_isa() == isa
    assert precision.resolve("auto", torch.device("cpu")) == auto
    assert precision.resolve("fp32", torch.device("cpu")) == "fp32"
    assert precision.resolve("bf16", torch.device("cpu")) == "bf16"  # asked for: honoured (emulated if need be)
    assert precision.resolve("auto", torch.device("cuda")) == "amp"


def test_bad_precision_is_refused():
    with pytest.raises(ConfigError, match="allowed: auto, fp32, bf16"):
        precision.resolve("fp8", torch.device("cpu"))
    with pytest.raises(ConfigError, match="fp16 AMP"):
        precision.resolve("bf16", torch.device("cuda"))


def test_bf16_autocast_runs_convolutions_in_bf16():
    conv = torch.nn.Conv2d(1, 4, 3)
    with precision.autocast("bf16"):
        y = conv(torch.rand(1, 1, 8, 8))
    assert y.dtype == torch.bfloat16
    with precision.autocast("fp32"):
        assert conv(torch.rand(1, 1, 8, 8)).dtype == torch.float32
