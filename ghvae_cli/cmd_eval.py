"""`ghvae eval plan` (visual-foresight planning trials) and `ghvae eval video` (prediction metrics)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from ghvae.config import read_mapping
from ghvae.errors import GhvaeError
from orchestrator.run_record import resolve_checkpoint


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("eval", help="evaluate a model: planning success in MuJoCo, or video metrics")
    sub = p.add_subparsers(dest="eval_command", required=True, metavar="WHAT")

    plan = sub.add_parser(
        "plan",
        help="visual-foresight planning trials on goal tasks (success rate ± s.e.)",
        description="Plan towards the last frame of each goal episode with a checkpoint (random shooting as "
        "in the paper's appendix B.2, or CEM), or with a reference: --model oracle (the simulator as the "
        "model: the ceiling of planner and cost) or --model random (random actions: the floor).",
    )
    plan.add_argument("checkpoint", nargs="?", help="a checkpoint directory or a run directory (run.json)")
    plan.add_argument("--model", choices=("oracle", "random"), help="a reference instead of a checkpoint")
    plan.add_argument("--env", help="environment name (default: the tasks'; checked against them)")
    plan.add_argument(
        "--tasks", required=True, help="LeRobot dataset of goal episodes (ghvae collect --policy goal)"
    )
    plan.add_argument("--trials", type=int, help="number of trials (default: one per task)")
    plan.add_argument("--planner", choices=("shooting", "cem"), help="planner (default shooting)")
    plan.add_argument("--planner-config", type=Path, help="YAML/JSON mapping of planner fields (the plan's)")
    plan.add_argument("--samples", type=int, help="action sequences per sampling round (default 140)")
    plan.add_argument("--horizon", type=int, help="planning horizon T (default 10)")
    plan.add_argument(
        "--hold",
        action="store_true",
        help="one sequence per round holds still (zero actions), so the planner can stay once nothing "
        "sampled is predicted to do better (not in the paper)",
    )
    plan.add_argument(
        "--min-prefix",
        type=int,
        help="shortest prefix a re-plan executes (default 1: the paper's best prefix of any length)",
    )
    plan.add_argument("--iterations", type=int, help="CEM rounds per re-plan (default 3)")
    plan.add_argument("--elites", type=int, help="CEM elites (default 14)")
    plan.add_argument(
        "--max-steps",
        type=int,
        help="actions per trial (default: the task set's calibration, 20; 50 for task sets without one)",
    )
    plan.add_argument(
        "--paper",
        action="store_true",
        help="the paper's settings (appendix B.2): 50 actions per trial instead of the calibrated 20 (the "
        "planner's defaults, 140 x 10 random shooting, are the paper's already)",
    )
    plan.add_argument("--tolerance", type=float, default=0.03, help="success radius in metres (default 0.03)")
    plan.add_argument(
        "--min-move", type=float, help="tasks: an object must have moved at least this far (m; default 0.04)"
    )
    plan.add_argument(
        "--context", type=int, help="context frames of a checkpoint (default: training's, else 2)"
    )
    plan.add_argument(
        "--resolution", type=int, help="references: planning resolution (default: the goal images')"
    )
    plan.add_argument(
        "--action-stats",
        help="references: a training dataset whose action mean/std to sample from, or 'uniform' (default: "
        "the task set's calibration, else uniform in the bounds; a checkpoint uses its own)",
    )
    plan.add_argument(
        "--goal",
        choices=("stored", "render"),
        default="stored",
        help="goal image: the dataset's last frame (stored, decoded video) or that frame re-rendered from "
        "its exact physics state, free of compression noise (render)",
    )
    plan.add_argument("--seed", type=int, default=0)
    plan.add_argument("--workers", type=int, help="parallel trial processes (default: one per core)")
    plan.add_argument("--record", type=Path, help="write each trial as MP4 and MCAP into this directory")
    plan.add_argument("--json", action="store_true", help="print the result as JSON")
    plan.add_argument("--out", type=Path, help="write the result JSON here (atomically)")
    plan.set_defaults(func=plan_command)

    video = sub.add_parser(
        "video",
        help="PSNR/SSIM (LPIPS/FVD where weights are local) over held-out windows, best of N samples",
    )
    video.add_argument("checkpoint", help="a checkpoint directory or a run directory (run.json)")
    video.add_argument(
        "--dataset",
        required=True,
        help="LeRobot dataset (root or repo id), or 'synthetic[:key=value,...]' for the in-memory shapes",
    )
    video.add_argument(
        "--samples", type=int, default=5, help="samples per window; the best counts (default 5)"
    )
    video.add_argument("--windows", type=int, default=64, help="held-out windows to score (default 64)")
    video.add_argument("--horizon", type=int, default=10, help="predicted frames per window (default 10)")
    video.add_argument("--context", type=int, help="context frames (default: training's, else 2)")
    video.add_argument("--split", default="val", help="dataset split (default val)")
    video.add_argument("--image-key", help="the dataset's camera key (default: its only/first image key)")
    video.add_argument("--batch-size", type=int, default=8)
    video.add_argument("--seed", type=int, default=0)
    video.add_argument(
        "--grid-dir", type=Path, help="where the PNG/GIF grids go (default: beside --out, else ./)"
    )
    video.add_argument("--json", action="store_true", help="print the result as JSON")
    video.add_argument("--out", type=Path, help="write the result JSON here (atomically)")
    video.set_defaults(func=video_command)


# -- plan ---------------------------------------------------------------------------------------------
def planner_config_from_args(args: argparse.Namespace) -> Any:
    """The plan's planner mapping (--planner-config), then the command-line flags over it."""
    from ghvae.planning.planners import PlannerConfig

    fields: dict[str, Any] = {}
    if args.planner_config is not None:
        data = read_mapping(Path(args.planner_config), "--planner-config")
        fields.update(data.get("planner", data))
    for flag, name in (("planner", "kind"), ("samples", "samples"), ("horizon", "horizon")):
        if getattr(args, flag) is not None:
            fields[name] = getattr(args, flag)
    for name in ("iterations", "elites", "min_prefix"):
        if getattr(args, name) is not None:
            fields[name] = getattr(args, name)
    if args.hold:
        fields["hold"] = True
    return PlannerConfig.from_dict(fields)


def load_planning_tasks(source: str, min_move: float | None) -> list[Any]:
    try:
        from ghvae.data.tasks import load_tasks
    except ModuleNotFoundError as error:
        raise GhvaeError(
            f"planning tasks need ghvae.data.tasks, which is not installed here ({error})"
        ) from None
    kwargs: dict[str, Any] = {}
    if min_move is not None:
        kwargs["min_distance"] = min_move
    return list(load_tasks(source, **kwargs))


@dataclass(frozen=True)
class PlanEvaluation:
    """One `ghvae eval plan`: the command's flags, or an `eval-plan` job's spec (`ghvae_cli.jobs`)."""

    tasks: str
    planner: Any  # ghvae.planning.planners.PlannerConfig
    checkpoint: str | None = None  # a checkpoint or run directory ...
    model: str | None = None  # ... or a reference: "oracle" | "random"
    env: str | None = None
    trials: int | None = None
    seed: int = 0
    max_steps: int | None = None
    paper: bool = False
    action_stats: str | None = None
    tolerance: float = 0.03
    min_move: float | None = None
    context: int | None = None
    resolution: int | None = None
    goal: str = "stored"
    workers: int | None = None
    record: Path | None = None

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> PlanEvaluation:
        names = [f.name for f in fields(cls) if f.name != "planner"]
        return cls(planner=planner_config_from_args(args), **{name: getattr(args, name) for name in names})


def plan_settings(request: PlanEvaluation, tasks: list[Any]) -> Any:
    """Trial length and action statistics: flags, --paper, the model's own, the task set's calibration."""
    import warnings

    from ghvae.data.calibration import read_calibration, resolve_plan_settings

    settings = resolve_plan_settings(
        tasks=request.tasks,
        checkpoint=request.checkpoint is not None,
        max_steps=request.max_steps,
        action_stats=request.action_stats,
        paper=request.paper,
    )
    record = read_calibration(request.tasks)
    if record is not None:
        frames = int(record["episode_steps"]) + 1
        other = sorted({t.length for t in tasks if t.length != frames})
        if other:
            warnings.warn(
                f"{request.tasks} was calibrated for goal episodes of {frames} frames, but holds episodes of "
                f"{other} frames: docs/evaluation.md's reference rates need `ghvae collect --policy goal` "
                "at its default --steps",
                stacklevel=2,
            )
    return settings


def plan_command(args: argparse.Namespace) -> int:
    result, settings = evaluate_plan(PlanEvaluation.from_args(args))
    _emit(result, args, lambda r: f"{plan_summary(r)}\n{settings.summary()}")
    return 0


def evaluate_plan(request: PlanEvaluation) -> tuple[dict[str, Any], Any]:
    """Planning trials of a checkpoint or a reference: the result, and the settings it used."""
    import os

    # Mesa's software rasteriser would start a thread per core for each 64x64 frame; one is faster here.
    os.environ.setdefault("LP_NUM_THREADS", "1")
    from ghvae.planning.evaluation import PlanSpec, evaluate_planning

    if (request.checkpoint is None) == (request.model is None):
        raise GhvaeError("give either a checkpoint/run directory or --model oracle|random (exactly one)")
    model = request.model if request.model is not None else str(resolve_checkpoint(request.checkpoint))
    tasks = load_planning_tasks(request.tasks, request.min_move)
    if not tasks:
        raise GhvaeError(
            f"{request.tasks} holds no goal task (no episode in which an object moved far enough)"
        )
    env = request.env or tasks[0].env
    settings = plan_settings(request, tasks)
    spec = PlanSpec(
        model=model,
        env=env,
        planner=request.planner,
        seed=request.seed,
        max_steps=settings.max_steps,
        tolerance=request.tolerance,
        context=request.context,
        resolution=request.resolution,
        action_stats=settings.action_stats,
        record_dir=str(request.record) if request.record else None,
        goal=request.goal,
    )
    result = evaluate_planning(spec, tasks, trials=request.trials, workers=request.workers)
    result["tasks"] = str(request.tasks)
    result["settings"] = settings.to_dict()
    if request.checkpoint is not None:
        result["source"] = str(request.checkpoint)
    return result, settings


def plan_summary(r: dict[str, Any]) -> str:
    from ghvae.planning.evaluation import model_label

    env = "" if r["env_success_rate"] is None else f", env success {r['env_success_rate']:.0%}"
    return (
        f"{model_label(r['model'])} on {r['env']}: success {r['success_rate']:.1%} ± {r['stderr']:.1%} over "
        f"{r['trials']} trials{env}; mean final distance {r['mean_final_distance'] * 100:.1f} cm "
        f"(from {r['mean_initial_distance'] * 100:.1f} cm); {r['replan_seconds']:.2f} s per re-plan"
    )


# -- video --------------------------------------------------------------------------------------------
def open_video_dataset(
    spec: str, *, resolution: int, context: int, horizon: int, split: str, image_key: str | None
) -> Any:
    if spec == "synthetic" or spec.startswith("synthetic:"):
        from ghvae.synthetic import SyntheticShapes

        fields: dict[str, Any] = {}
        for part in filter(None, spec.partition(":")[2].split(",")):
            key, _, value = part.partition("=")
            if not value:
                raise GhvaeError(
                    f"--dataset {spec}: expected key=value pairs after 'synthetic:', got {part!r}"
                )
            fields[key.strip()] = int(value)
        fields.setdefault("episode_length", max(20, context + horizon))
        try:
            return SyntheticShapes(
                resolution=resolution, context=context, horizon=horizon, split=split, **fields
            )
        except (TypeError, ValueError) as error:
            raise GhvaeError(f"--dataset {spec}: {error}") from None
    from ghvae.data.windows import WindowDataset

    return WindowDataset(
        spec, image_key=image_key, resolution=resolution, context=context, horizon=horizon, split=split
    )


def video_command(args: argparse.Namespace) -> int:
    grid_dir = args.grid_dir or (args.out.parent if args.out else Path("."))

    def open_windows(resolution: int, context: int) -> Any:
        return open_video_dataset(
            args.dataset,
            resolution=resolution,
            context=context,
            horizon=args.horizon,
            split=args.split,
            image_key=args.image_key,
        )

    result = evaluate_video_checkpoint(
        args.checkpoint,
        open_windows,
        label=args.dataset,
        split=args.split,
        samples=args.samples,
        windows=args.windows,
        context=args.context,
        batch_size=args.batch_size,
        seed=args.seed,
        grid_dir=Path(grid_dir),
    )
    _emit(result, args, video_summary)
    return 0


def evaluate_video_checkpoint(
    checkpoint: str,
    open_windows: Callable[[int, int], Any],
    *,
    label: str,
    split: str,
    samples: int,
    windows: int,
    context: int | None,
    batch_size: int = 8,
    seed: int = 0,
    grid_dir: Path,
) -> dict[str, Any]:
    """`ghvae eval video` and the `eval-video` job: metrics of a checkpoint over held-out windows, which
    `open_windows(resolution, context)` opens for the checkpoint's resolution and context."""
    from ghvae.checkpoint import checkpoint_context, load_model
    from ghvae.video_eval import evaluate_video

    path = resolve_checkpoint(checkpoint)
    model, manifest = load_model(path)
    context = checkpoint_context(manifest, context)
    dataset = open_windows(int(model.config.resolution), context)
    stem = f"video-{path.parent.name}-{path.name}" if path.name == "model" else f"video-{path.name}"
    result = evaluate_video(
        model,
        dataset,
        context=context,
        samples=samples,
        windows=windows,
        batch_size=batch_size,
        seed=seed,
        grid_path=grid_dir / f"{stem}.png",
        gif_path=grid_dir / f"{stem}.gif",
    )
    result.update({"model": str(path), "dataset": label, "split": split, "source": checkpoint})
    return result


def video_summary(r: dict[str, Any]) -> str:
    lines = [
        f"{r['windows']} windows, best of {r['samples']}: PSNR {r['psnr']:.2f} ± {r['psnr_stderr']:.2f} dB, "
        f"SSIM {r['ssim']:.3f} ± {r['ssim_stderr']:.3f}",
        f"copy the last context frame (same windows): PSNR {r['copy_last_psnr']:.2f} dB, "
        f"SSIM {r['copy_last_ssim']:.3f}",
    ]
    if r.get("ssim_moving") is not None:
        lines.append(
            f"SSIM on pixels whose 7x7 window sees motion ({r['moving_share']:.1%} of them): "
            f"{r['ssim_moving']:.3f} (copy {r['copy_last_ssim_moving']:.3f}); elsewhere "
            f"{r['ssim_static']:.3f} (copy {r['copy_last_ssim_static']:.3f})"
        )
    if r.get("action_sensitivity") is not None:
        truth = r.get("action_sensitivity_truth")
        lines.append(
            f"action sensitivity {r['action_sensitivity']:.4f}"
            + (f" (simulator {truth:.4f})" if truth is not None else "")
        )
    if r["lpips"] is not None:
        lines.append(f"LPIPS {r['lpips']:.4f} ± {r['lpips_stderr']:.4f}")
    if r["fvd"] is not None:
        lines.append(f"FVD {r['fvd']:.1f}")
    lines += r["messages"]
    if "grid" in r:
        lines.append(f"grid: {r['grid']}  gif: {r.get('gif')}")
    return "\n".join(lines)


def _emit(result: dict[str, Any], args: argparse.Namespace, summary: Any) -> None:
    from ghvae.fileio import atomic_write_json

    if args.out is not None:
        atomic_write_json(args.out, result)
    if args.json:
        print(json.dumps(result, indent=2, sort_keys=True, default=float))
    else:
        print(summary(result))
        if args.out is not None:
            print(f"result: {args.out}", file=sys.stderr)
