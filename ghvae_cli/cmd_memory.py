"""`ghvae memory`: the end-to-end vs greedy memory table of the paper (appendix A.1), from a real step.

Every number comes from one real training step (`ghvae.train.stage_step`) of the project's model,
profiled by counting live tensor storages; `estimate` runs it under FakeTensorMode, so nothing is
allocated and the paper's 28 GB configuration profiles on a laptop.
"""

from __future__ import annotations

import argparse
import json
import re
import resource
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

from ghvae.errors import GhvaeError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "memory",
        help="peak training memory per K: end-to-end vs greedy (and variants), beside the paper's table",
        description="Profile one real training step per K and variant and print the paper's memory table "
        "(appendix A.1) for our model, with where the bytes go. Defaults are the paper's conditions: batch 1, "
        "horizon 10, two context frames, 64x64x3 frames. Give a plan to profile its model and data, or a run "
        "directory to set each finished stage's estimate beside the peak it measured.",
    )
    p.add_argument(
        "target", nargs="?", type=Path, help="a plan (YAML) or a run directory (default: --preset)"
    )
    p.add_argument("--preset", help="a model preset (default: paper)")
    p.add_argument(
        "--finetune",
        action="store_true",
        help="for a plan: profile under its fine-tuning's conditions (batch, rollout, SSIM term, weight "
        "average) instead of its last greedy stage's",
    )
    p.add_argument("--modules", help="K to profile: a number, a range or a list (1-6, 3, 2,4,6); default all")
    p.add_argument("--batch", type=int, help="batch size (default 1, or the plan's stages.batch_size)")
    p.add_argument("--horizon", type=int, help="rollout horizon (default 10, or the plan's)")
    p.add_argument("--context", type=int, help="context frames (default 2, or the plan's)")
    p.add_argument("--resolution", type=int, help="frame size (default 64, or the plan's)")
    p.add_argument(
        "--mode",
        choices=("estimate", "measure"),
        default="estimate",
        help="estimate: the step under FakeTensorMode, nothing allocated (default); measure: the estimate "
        "beside an independent measure of the same step, run for real in a fresh process, one at a time "
        "(CPU: peak anonymous RSS from /proc with glibc's mmap threshold at 1 MiB, then with the default "
        "allocator to show what its heap retains; CUDA: torch.cuda.max_memory_allocated, reserved beside it)",
    )
    p.add_argument(
        "--device",
        choices=("auto", "cpu", "cuda"),
        default="auto",
        help="whose training step: cuda when available (auto), else cpu; without a GPU, `--device cuda` "
        "estimates a CUDA step emulated on CPU (foreach AdamW as on CUDA)",
    )
    p.add_argument(
        "--autocast",
        choices=("none", "bf16"),
        default="none",
        help="mixed precision of the step (the paper's table is fp32; ghvae.train uses bf16 on CUDA)",
    )
    p.add_argument(
        "--rollout",
        action="store_true",
        help="profile a step on the model's own rollouts, as a stage with `rollout: true` (the demo's "
        "fine-tuning) trains; the feature-cache variants are left out (the cache holds true frames only)",
    )
    p.add_argument(
        "--ssim-weight",
        type=float,
        help="the stage's SSIM term, as its `ssim_weight` (default 0, or the plan's)",
    )
    p.add_argument(
        "--ema-decay",
        type=float,
        help="the stage's weight average, as its `ema_decay` (default 0, or the plan's): one more "
        "copy of the trainable weights, in the optimizer's state",
    )
    p.add_argument(
        "--variants", help="comma-separated variants (default all): " + ", ".join(_variant_names())
    )
    p.add_argument(
        "--jobs",
        type=int,
        help="worker processes for estimates (default: the usable CPUs); measure runs one at a time",
    )
    p.add_argument("--json", action="store_true", help="print a JSON list of rows instead of the tables")
    p.add_argument("--plot", type=Path, help="draw both curves and the paper's into this PNG")
    p.set_defaults(func=memory_command)


def _variant_names() -> list[str]:
    from profiling.step import VARIANTS

    return list(VARIANTS)


def parse_modules(text: str | None, available: int) -> list[int]:
    """'1-6', '3', '2,4,6', '1-3,5' -> sorted K values, each within 1..available."""
    if text is None:
        return list(range(1, available + 1))
    ks: set[int] = set()
    for part in text.split(","):
        match = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
        if not match:
            raise GhvaeError(f"--modules {text!r}: expected K, a range like 1-6 or a list like 2,4,6")
        low, high = int(match[1]), int(match[2] or match[1])
        if low > high:
            raise GhvaeError(f"--modules {text!r}: range {low}-{high} runs backwards")
        ks.update(range(low, high + 1))
    bad = sorted(k for k in ks if not 1 <= k <= available)
    if bad:
        raise GhvaeError(
            f"--modules {text!r}: K = {bad} outside 1..{available} (the model has {available} modules)"
        )
    return sorted(ks)


def _device(args: argparse.Namespace) -> str:
    import torch

    if args.device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return args.device


def memory_command(args: argparse.Namespace) -> int:
    started = time.perf_counter()
    if args.target is not None and args.preset is not None:
        raise GhvaeError("give a plan or run directory, or --preset, not both")
    if args.target is not None and not args.target.exists():
        raise GhvaeError(f"{args.target}: no such plan file or run directory")
    if args.jobs is not None and args.jobs < 1:
        raise GhvaeError(f"--jobs must be >= 1, got {args.jobs}")
    if args.finetune and (args.target is None or args.target.is_dir()):
        raise GhvaeError(
            "--finetune profiles a plan's fine-tuning: give a plan (a run directory's stages "
            "are each profiled as they trained already)"
        )
    if args.target is not None and args.target.is_dir():
        return _run_dir_command(args, started)
    return _table_command(args, started)


def _conditions(args: argparse.Namespace, base: Any) -> Any:
    import torch

    return replace(
        base,
        batch_size=args.batch if args.batch is not None else base.batch_size,
        context=args.context if args.context is not None else base.context,
        horizon=args.horizon if args.horizon is not None else base.horizon,
        device=_device(args),
        autocast=torch.bfloat16 if args.autocast == "bf16" else None,
        rollout=args.rollout or base.rollout,
        ssim_weight=args.ssim_weight if args.ssim_weight is not None else base.ssim_weight,
        ema_decay=args.ema_decay if args.ema_decay is not None else base.ema_decay,
    )


def _table_command(args: argparse.Namespace, started: float) -> int:
    from ghvae.config import load_model_config
    from ghvae.precision import dtype_name
    from profiling.report import (
        build_rows,
        default_jobs,
        format_breakdown,
        format_comparison,
        format_table,
        plot_rows,
    )
    from profiling.step import PAPER_CONDITIONS, VARIANTS

    if args.target is not None:
        plan = plan_target(args.target, finetune=args.finetune)
        full = plan.config
        if args.resolution is not None:
            full = replace(full, resolution=args.resolution)
        conditions = _conditions(args, plan.conditions)
        stage = "its fine-tuning's conditions" if args.finetune else "its last stage's conditions"
        title = f"plan {args.target} (preset {plan.preset}, {stage}), {full.resolution}x{full.resolution}x3 frames"
        if plan.sweep_ignored:
            print(f"note: {args.target} has a sweep; profiling its base model", file=sys.stderr)
    else:
        preset = args.preset or "paper"
        resolution = args.resolution if args.resolution is not None else 64
        full = load_model_config(preset, {"resolution": resolution})
        conditions = _conditions(args, PAPER_CONDITIONS)
        title = f"preset {preset}, {resolution}x{resolution}x3 frames"
    ks = parse_modules(args.modules, full.num_modules)
    configs = {k: full.truncated(k) for k in ks}
    for config in configs.values():
        config.validate()
    if args.variants:
        variants = [v.strip() for v in args.variants.split(",")]
    else:
        variants = [name for name, v in VARIANTS.items() if v.fits(conditions)]
    jobs = args.jobs or (default_jobs() if args.mode == "estimate" else 1)
    progress = (lambda line: print(line, file=sys.stderr, flush=True)) if sys.stderr.isatty() else None
    rows = build_rows(configs, variants, conditions, args.mode, jobs=jobs, progress=progress)
    seconds = time.perf_counter() - started
    if args.plot:
        plot_rows(rows, args.plot, title=f"GHVAE training memory, {title}")
    if args.json:
        what = {
            "batch_size": conditions.batch_size,
            "context": conditions.context,
            "horizon": conditions.horizon,
            "autocast": dtype_name(conditions.autocast),
            "rollout": conditions.rollout,
            "ssim_weight": conditions.ssim_weight,
            "ema_decay": conditions.ema_decay,
        }
        out = [{**row.to_dict(), **what, "config": configs[row.modules].to_dict()} for row in rows]
        print(json.dumps(out, indent=2))
        return 0
    steps = len({id(p) for r in rows for p in r.profiles.values()})
    print(format_table(rows, conditions, title=f"ghvae memory: {title}, mode {args.mode}"))
    print()
    print(format_breakdown(rows))
    print()
    if args.mode == "measure":
        print(format_comparison(rows))
        print()
    print(
        f"{steps} training steps profiled ({args.mode}) in {seconds:.1f} s; peak resident memory of this "
        f"command {_peak_rss_gb():.2f} GB" + (f"; plot: {args.plot}" if args.plot else "")
    )
    return 0


def plan_target(path: Path, finetune: bool = False) -> Any:
    """What `ghvae memory PLAN` profiles: the model and conditions of the plan's last training stage (or,
    with `finetune`, of its fine-tuning), as the orchestrator's jobs for the plan (`orchestrator.jobs.expand`)
    train it. A sweep's base plan (without its members' overrides) is profiled; every member is validated
    first, as `ghvae submit` does, except against the disk: a paper plan is sized on a machine without its
    dataset.
    """
    from ghvae.config import ModelConfig
    from orchestrator.jobs import expand
    from orchestrator.plan import load_plan, validate_plan_mapping
    from profiling.sources import PlanTarget
    from profiling.step import Conditions

    raw, _ = load_plan(path, on_disk=False)
    plan = validate_plan_mapping({k: v for k, v in raw.items() if k != "sweep"}, str(path))
    kind = "finetune" if finetune else "train"
    jobs = [job for job in expand(plan) if job.kind == kind]
    if not jobs:
        raise GhvaeError(f"--finetune: {path} has no finetune section to profile; drop --finetune")
    stage = jobs[-1].spec
    model = ModelConfig.from_dict(stage["model"])
    conditions = Conditions(
        batch_size=stage["batch_size"],
        context=stage["data"]["context"],
        horizon=stage["data"]["horizon"],
        rollout=stage["rollout"],
        ssim_weight=stage["ssim_weight"],
        ema_decay=stage["ema_decay"],
    )
    return PlanTarget(plan.model.preset, model, conditions, sweep_ignored=bool(raw.get("sweep")))


def _peak_rss_gb() -> float:
    """Largest resident set of this process or a worker: the proof that an estimate allocated nothing."""
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return max(own, children) * 1024 / 1e9


def _run_dir_command(args: argparse.Namespace, started: float) -> int:
    from profiling.sources import estimate_stage, find_stages, format_stages, stage_dict
    from profiling.step import PAPER_CONDITIONS

    if args.plot:
        raise GhvaeError("--plot draws the table per K; for a run directory use --json")
    if args.mode != "estimate":
        raise GhvaeError("a run directory is compared with estimates; its stages already measured themselves")
    defaults = replace(
        PAPER_CONDITIONS,
        batch_size=args.batch or PAPER_CONDITIONS.batch_size,
        context=args.context or PAPER_CONDITIONS.context,
        horizon=args.horizon or PAPER_CONDITIONS.horizon,
    )
    records = find_stages(args.target)
    estimates = [estimate_stage(record, defaults) for record in records]
    if args.json:
        print(json.dumps([stage_dict(r, e) for r, e in zip(records, estimates, strict=True)], indent=2))
        return 0
    print(format_stages(records, estimates))
    print(f"\n{len(records)} stages estimated in {time.perf_counter() - started:.1f} s")
    return 0
