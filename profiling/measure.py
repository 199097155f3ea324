"""The independent measure of one training step: its own fresh process, no tracker, the kernel's count.

`measure_in_fresh_process` runs `python -m profiling.measure` with the case as JSON on stdin; the child
(`measure_step`) does, in order:

1. imports (torch, ghvae, this package) and `torch.set_num_threads` as the parent asks; then
   baseline 0 (`import_baseline_bytes`): RssAnon after `gc.collect()` + `malloc_trim(0)`;
2. setup: the stage built on the device as `profiling.step` builds it (real weights), AdamW, and one
   real warm-up step (`ghvae.train.stage_step` on its own batch), which leaves what every later step
   starts with (gradients, AdamW's state) and maps the kernels' code;
3. baseline 1 (`setup_baseline_bytes`), taken by `ghvae.memory.PeakRss` (collect, trim, reset VmHWM);
4. the profiled step: a new batch, then `stage_step`; its peak is read from VmHWM (`ghvae.memory`).

Two figures come back: `growth_bytes`, the step's peak over baseline 1 (what the step adds to the
state it starts with), and `peak_bytes`, its peak over baseline 0 (the state included, comparable to
the estimate's peak, which counts parameters, gradients and optimizer state too). On CUDA the same
order with `torch.cuda.max_memory_allocated` (and `max_memory_reserved` beside it), over
`memory_allocated` at each baseline.

On CPU the child runs twice. First with glibc's mmap threshold fixed at 1 MiB
(`MALLOC_MMAP_THRESHOLD_`): every tensor of 1 MiB or more is then mapped on its own and unmapped when
freed, so RSS follows what the step holds, the figure the estimate is compared with. Then with the
default allocator, whose dynamic threshold (up to 32 MiB) keeps freed activations below it in the heap:
what a training process really occupies. The difference is reported as `heap_retained_bytes` (0.7 GB
at paper K = 1), memory no tensor holds, so no estimate of tensors can contain it. Training stages keep
the default allocator: the fixed threshold made a demo step 1.7x slower (1.24 s against 0.74 s).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from ghvae.config import ModelConfig
from ghvae.errors import GhvaeError
from ghvae.precision import dtype_name
from ghvae.video_model import StepOptions
from profiling.step import Conditions, Variant

REPO = Path(__file__).resolve().parents[1]
MMAP_THRESHOLD_BYTES = 1 << 20
_MALLOC_ENV = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_", "MALLOC_ARENA_MAX")


def _dtype(name: str | None) -> torch.dtype | None:
    return None if name is None else getattr(torch, name)


def encode_case(
    config: ModelConfig, variant: Variant, conditions: Conditions, threads: int
) -> dict[str, Any]:
    options = asdict(variant.options)
    options["frozen_dtype"] = dtype_name(variant.options.frozen_dtype)
    cond = asdict(conditions)
    cond["autocast"] = dtype_name(conditions.autocast)
    return {
        "config": config.to_dict(),
        "variant": {**asdict(variant), "options": options},
        "conditions": cond,
        "threads": threads,
    }


def decode_case(case: dict[str, Any]) -> tuple[ModelConfig, Variant, Conditions]:
    v = dict(case["variant"])
    options = dict(v.pop("options"))
    options["frozen_dtype"] = _dtype(options["frozen_dtype"])
    cond = dict(case["conditions"])
    cond["autocast"] = _dtype(cond["autocast"])
    return (
        ModelConfig.from_dict(case["config"]),
        Variant(**v, options=StepOptions(**options)),
        Conditions(**cond),
    )


def measure_step(config: ModelConfig, variant: Variant, conditions: Conditions) -> dict[str, Any]:
    """Steps 1-4 of the module docstring, in this process (which must have done nothing else)."""
    from ghvae import memory as rss
    from ghvae.distributed import World
    from ghvae.train import stage_step
    from profiling.step import build_stage, make_batch

    device = torch.device(conditions.device)
    cuda = device.type == "cuda"
    if cuda and not torch.cuda.is_available():
        raise GhvaeError("measuring on cuda needs a CUDA device; none is available (use --device cpu)")
    if not cuda and (reason := rss.rss_unavailable()) is not None:
        raise GhvaeError(f"cannot measure peak memory on CPU: {reason}")
    rss.trim()
    import_baseline = torch.cuda.memory_allocated(device) if cuda else rss.rss_status()["RssAnon"]
    torch.manual_seed(0)
    with torch.device(device):
        model, params, cached = build_stage(config, variant)
    optimizer = torch.optim.AdamW(params, lr=1e-3, weight_decay=0.0)
    world = World(device=device)

    def step() -> None:
        stage_step(
            model,
            optimizer,
            params,
            make_batch(config, conditions, cached),
            context=conditions.context,
            options=variant.options,
            grad_clip=1.0,
            world=world,
            autocast_dtype=conditions.autocast,
            rollout=conditions.rollout,
            ssim_weight=conditions.ssim_weight,
            ema_decay=conditions.ema_decay,
        )

    step()
    result: dict[str, Any] = {"import_baseline_bytes": import_baseline, "threads": torch.get_num_threads()}
    if cuda:
        rss.trim()
        torch.cuda.synchronize(device)
        setup = torch.cuda.memory_allocated(device)
        torch.cuda.reset_peak_memory_stats(device)
        step()
        torch.cuda.synchronize(device)
        peak = torch.cuda.max_memory_allocated(device)
        result |= {
            "source": "cuda_allocator",
            "setup_baseline_bytes": setup,
            "peak_bytes": peak - import_baseline,
            "growth_bytes": peak - setup,
            "reserved_peak_bytes": torch.cuda.max_memory_reserved(device),
        }
    else:
        with rss.PeakRss() as region:
            step()
        result |= {
            "source": "process_rss_anon",
            "setup_baseline_bytes": region.baseline_bytes,
            "peak_bytes": region.peak_bytes - import_baseline,
            "growth_bytes": region.growth_bytes,
            "file_growth_bytes": region.file_growth_bytes,
        }
    return result


def measure_in_fresh_process(
    config: ModelConfig, variant: Variant, conditions: Conditions, threads: int | None = None
) -> dict[str, Any]:
    """`measure_step` in a new interpreter (nothing of this process's memory in its figures); on CPU
    once with a 1 MiB mmap threshold and once with the default allocator (module docstring)."""
    case = encode_case(config, variant, conditions, threads or torch.get_num_threads())
    label = f"{variant.name} at K = {config.num_modules}"
    if conditions.device == "cuda":
        return _run_child(case, {}, label)
    result = _run_child(case, {"MALLOC_MMAP_THRESHOLD_": str(MMAP_THRESHOLD_BYTES)}, label)
    default = _run_child(case, {}, label)
    return result | {
        "malloc_mmap_threshold_bytes": MMAP_THRESHOLD_BYTES,
        "default_allocator": {
            key: default[key] for key in ("peak_bytes", "growth_bytes", "setup_baseline_bytes")
        },
        "heap_retained_bytes": default["peak_bytes"] - result["peak_bytes"],
    }


def _run_child(case: dict[str, Any], malloc_env: dict[str, str], label: str) -> dict[str, Any]:
    """One `python -m profiling.measure` child; glibc's tunables are exactly `malloc_env`."""
    env = {key: value for key, value in os.environ.items() if key not in _MALLOC_ENV}
    env |= malloc_env
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))
    done = subprocess.run(
        [sys.executable, "-m", "profiling.measure"],
        input=json.dumps(case),
        capture_output=True,
        text=True,
        cwd=REPO,
        env=env,
    )
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise GhvaeError(f"measuring {label} failed: {last}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> int:
    case = json.loads(sys.stdin.read())
    torch.set_num_threads(int(case["threads"]))
    try:
        result = measure_step(*decode_case(case))
    except GhvaeError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
