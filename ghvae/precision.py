"""Which precision a device computes in: bfloat16 autocast where the hardware has it natively, else fp32.

CUDA GPUs, and CPUs with AVX512-BF16 or AMX (Intel Sapphire Rapids and later), run bfloat16
convolutions in hardware: on the 2-core Xeon this project is measured on, a demo training step took
0.35 s instead of 0.62 s and a 140 x 10 planning prediction 7 s instead of 15 s. Elsewhere bfloat16 is
emulated and slower, so fp32 stays. `GHVAE_PRECISION=fp32` forces fp32 everywhere (exact comparisons).
"""

from __future__ import annotations

import contextlib
import functools
import os
from collections.abc import Callable

import torch

ENV = "GHVAE_PRECISION"


def autocast_dtype(device: torch.device | str) -> torch.dtype | None:
    """bfloat16 where `device` computes it natively, None (fp32) otherwise or when GHVAE_PRECISION=fp32."""
    if os.environ.get(ENV, "auto") == "fp32":
        return None
    device = torch.device(device)
    if device.type == "cuda":
        return torch.bfloat16
    if device.type == "cpu" and _cpu_has_bf16():
        return torch.bfloat16
    return None


def precision_name(device: torch.device | str) -> str:
    """'bfloat16' or 'fp32': what `device` computes in, as recorded in results and cache keys."""
    return dtype_name(autocast_dtype(device)) or "fp32"


def dtype_name(dtype: torch.dtype | None) -> str | None:
    """'bfloat16' for torch.bfloat16 (None for None): how results, keys and reports name a dtype."""
    return None if dtype is None else str(dtype).removeprefix("torch.")


def _cpu_has_bf16() -> bool:
    try:
        return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
    except AttributeError:  # a torch without these probes: assume emulation
        return False


def autocast(device: torch.device | str) -> contextlib.AbstractContextManager:
    """The autocast context of `device`'s precision (a no-op in fp32)."""
    return autocast_with(device, autocast_dtype(device))


def autocast_with(device: torch.device | str, dtype: torch.dtype | None) -> contextlib.AbstractContextManager:
    """Autocast to `dtype` on `device`'s type, a no-op for None (fp32): a stage's step, or a profiled one."""
    return torch.autocast(torch.device(device).type, dtype=dtype or torch.bfloat16, enabled=dtype is not None)


def predicts_in_autocast(predict: Callable[..., torch.Tensor]) -> Callable[..., torch.Tensor]:
    """A model's `predict(self, context, ...)` run under its context's device precision, returned in fp32."""

    @functools.wraps(predict)
    def wrapped(self: object, context: torch.Tensor, *args: object, **kwargs: object) -> torch.Tensor:
        with autocast(context.device):
            return predict(self, context, *args, **kwargs).float()

    return wrapped
