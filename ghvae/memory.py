"""Peak memory of this process: the CUDA allocator's peak on GPU, the resident-set peak on CPU."""

from __future__ import annotations

import resource

import torch


def peak_memory(device: torch.device) -> dict[str, int | str]:
    if device.type == "cuda":
        return {
            "peak_memory_bytes": int(torch.cuda.max_memory_allocated(device)),
            "peak_memory_source": "cuda_allocator",
        }
    return {
        "peak_memory_bytes": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
        "peak_memory_source": "process_rss",
    }
