"""Data parallelism under torchrun: gloo on CPU, NCCL on GPU.

Gradients are averaged by one all-reduce over a flat buffer of the trainable parameters only, so frozen
modules and unused latent heads need no special treatment (as they would under DistributedDataParallel).
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class World:
    rank: int = 0
    size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_world(device: str = "auto") -> World:
    """Join the process group torchrun set up (RANK/WORLD_SIZE in the environment), if any.

    device: "auto" (CUDA when present), "cpu" or "cuda"; with several processes each takes cuda:LOCAL_RANK.
    """
    kind = ("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" else device
    size = int(os.environ.get("WORLD_SIZE", "1"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    torch_device = torch.device(f"cuda:{local_rank}") if kind == "cuda" else torch.device("cpu")
    if kind == "cuda":
        torch.cuda.set_device(torch_device)
    if size == 1:
        return World(device=torch_device)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if kind == "cuda" else "gloo")
    return World(dist.get_rank(), dist.get_world_size(), local_rank, torch_device)


def broadcast_parameters(params: list[torch.nn.Parameter], world: World) -> None:
    if world.size > 1:
        for p in params:
            dist.broadcast(p.data, src=0)


def average_gradients(params: list[torch.nn.Parameter], world: World) -> None:
    if world.size == 1:
        return
    grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat)
    flat /= world.size
    offset = 0
    for p, g in zip(params, grads, strict=True):
        n = g.numel()
        p.grad = flat[offset : offset + n].view_as(p).clone()
        offset += n


def all_true(flag: bool, world: World) -> bool:
    if world.size == 1:
        return flag
    value = torch.tensor([1.0 if flag else 0.0], device=world.device)
    dist.all_reduce(value, op=dist.ReduceOp.MIN)
    return bool(value.item() == 1.0)


def replicas_identical(params: list[torch.nn.Parameter], world: World) -> bool:
    """True when every rank holds bit-identical trainable weights (a 64-bit digest of their bytes)."""
    if world.size == 1:
        return True
    digest = hashlib.sha256()
    for p in params:
        digest.update(p.detach().cpu().contiguous().view(torch.uint8).numpy().tobytes())
    mine = torch.tensor(
        [int.from_bytes(digest.digest()[:7], "little")], dtype=torch.int64, device=world.device
    )
    gathered = [torch.zeros_like(mine) for _ in range(world.size)]
    dist.all_gather(gathered, mine)
    return all(bool((g == mine).all()) for g in gathered)


def shutdown(world: World) -> None:
    """Barrier and destroy: without it gloo ranks can abort at interpreter exit (see method.md)."""
    if world.size > 1 and dist.is_initialized():
        dist.barrier()
        dist.destroy_process_group()
