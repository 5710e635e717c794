"""Inference-only rewrites of a loaded network: same function, less work per frame on a CPU.

- :func:`fold_batchnorm` folds every eval-mode ``BatchNorm2d`` that follows a convolution into that convolution's
  weight and bias (``torch.nn.utils.fuse_conv_bn_eval``) and replaces the norm by ``Identity``. The ResNets of the
  image encoder and of both alignment decoders are built from ``convN``/``bnN`` pairs and ``downsample =
  Sequential(conv, bn)``, so the pairs are found by name; anything else is left alone.
- :func:`optimize_for_inference` applies the fold and puts the 4-D weights in channels-last layout, which oneDNN
  runs faster on x86 CPUs.

:func:`fast_bf16` says whether a device runs bfloat16 layers natively (a CUDA GPU with bf16, or an x86 CPU with AMX
or AVX512-BF16), where the engine runs the network under bf16 autocast by default; the measured effect on accuracy is
in docs/BENCHMARKS.md ("Engine").

The result is for inference only (no BatchNorm statistics left to train) and matches the original up to float
round-off; ``tests/calibbev/model/test_optimize.py`` checks that on the whole network.
"""

from __future__ import annotations

import functools
from pathlib import Path

import torch
from torch import nn
from torch.nn.utils import fuse_conv_bn_eval

_PAIRS = (("conv1", "bn1"), ("conv2", "bn2"), ("conv3", "bn3"))


def _fold_pair(parent: nn.Module, conv_name: str, bn_name: str) -> bool:
    conv, bn = getattr(parent, conv_name, None), getattr(parent, bn_name, None)
    if not (isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d)):
        return False
    setattr(parent, conv_name, fuse_conv_bn_eval(conv, bn))
    setattr(parent, bn_name, nn.Identity())
    return True


def fold_batchnorm(model: nn.Module) -> int:
    """Fold conv → BatchNorm pairs of ``model`` (in eval mode) in place; returns how many were folded."""
    if model.training:
        raise ValueError("fold_batchnorm needs a model in eval mode (it bakes in the running statistics)")
    folded = 0
    for module in list(model.modules()):
        for conv_name, bn_name in _PAIRS:
            folded += _fold_pair(module, conv_name, bn_name)
        if (isinstance(module, nn.Sequential) and len(module) == 2 and isinstance(module[0], nn.Conv2d)
                and isinstance(module[1], nn.BatchNorm2d)):
            module[0] = fuse_conv_bn_eval(module[0], module[1])
            module[1] = nn.Identity()
            folded += 1
    return folded


def optimize_for_inference(model: nn.Module, channels_last: bool = True) -> nn.Module:
    """Eval mode, BatchNorm folded, channels-last weights; in place, returns ``model``. Gradients are turned off."""
    model.eval()
    fold_batchnorm(model)
    for p in model.parameters():
        p.requires_grad_(False)
    if channels_last:
        model.to(memory_format=torch.channels_last)
    return model


@functools.cache
def _cpu_flags() -> frozenset[str]:
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:  # not Linux: assume no native bf16 (fp32 is always correct, only slower)
        return frozenset()
    line = next((ln for ln in text.splitlines() if ln.startswith("flags")), "")
    return frozenset(line.partition(":")[2].split())


def fast_bf16(device: torch.device | str) -> bool:
    """Whether ``device`` has native bfloat16 matrix units (so bf16 autocast is faster than float32 there)."""
    dev = torch.device(device)
    if dev.type == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    if dev.type == "cpu":
        return bool(_cpu_flags() & {"amx_bf16", "avx512_bf16"})
    return False
