"""`ghvae collect`, `ghvae import-mcap`, `ghvae export-mcap`: datasets in LeRobot v3 format."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from ghvae.errors import DataError


def _kv(text: str) -> tuple[str, Any]:
    """KEY=VALUE with VALUE parsed as JSON where it parses (numbers, lists, true), else kept as a string."""
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    key, value = text.split("=", 1)
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        return key, value


def _fields(text: str | None) -> list[str] | None:
    return [f.strip() for f in text.split(",") if f.strip()] if text else None


def register(subparsers: argparse._SubParsersAction) -> None:
    c = subparsers.add_parser(
        "collect",
        help="collect MuJoCo episodes into a LeRobot v3 dataset (new, or appended to)",
        description="Simulate episodes of --steps actions (steps + 1 frames) with a scripted policy and "
        "write "
        "them with lerobot's writer: camera video, actions, end-effector state, object poses and the exact "
        "physics state of every frame. Same --seed, same content, whatever --workers.",
    )
    c.add_argument(
        "--env",
        required=True,
        help="tabletop-push, metaworld/<task> (e.g. metaworld/push-v3), "
        "or a gymnasium id ('module:EnvId' imports module first)",
    )
    c.add_argument("--episodes", type=int, required=True)
    c.add_argument(
        "--steps",
        type=int,
        help="actions per episode (default: 20 for explore, as in the paper; 12 for goal, the length the "
        "planning references were calibrated on)",
    )
    c.add_argument("--workers", type=int, default=1, help="simulation processes (one each)")
    c.add_argument("--seed", type=int, default=0)
    c.add_argument(
        "--policy",
        choices=("explore", "goal"),
        default="explore",
        help="explore: biased random interaction; goal: scripted object moves (planning tasks)",
    )
    c.add_argument(
        "--action-stats",
        help="goal: record this dataset's action statistics for planning (default: the explore policy's, "
        "as docs/evaluation.md's references used)",
    )
    c.add_argument("--resolution", type=int, default=64)
    c.add_argument("--camera", default=None, help="camera name (default: the environment's)")
    c.add_argument(
        "--env-kwarg",
        type=_kv,
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="environment keyword argument (repeatable; VALUE is JSON where it parses)",
    )
    c.add_argument(
        "--out", type=Path, required=True, help="dataset directory (new, empty, or a ghvae dataset)"
    )
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    c.set_defaults(func=collect_command)

    i = subparsers.add_parser(
        "import-mcap",
        help="import MCAP recordings (ROS 2 or Foxglove images + an action topic) into a LeRobot dataset",
        description="Each file is an episode (or several, when written by `ghvae export-mcap`). Frames are "
        "resampled at --fps by log time (nearest image); actions and states are the last message at or "
        "before each frame. Without --action-topic the dataset has no actions.",
    )
    i.add_argument("files", nargs="+", type=Path, metavar="FILE")
    i.add_argument("--image-topic", required=True)
    i.add_argument("--action-topic", default=None)
    i.add_argument(
        "--action-fields",
        default=None,
        help="comma-separated field paths of the action message (default: data[], a Twist, or all numbers)",
    )
    i.add_argument("--state-topic", default=None)
    i.add_argument("--state-fields", default=None)
    i.add_argument(
        "--fps", type=float, default=None, help="frame rate (default: the image topic's median rate)"
    )
    i.add_argument(
        "--camera", default=None, help="camera name in observation.images.<camera> (default: from the topic)"
    )
    i.add_argument("--task", default="imported", help="LeRobot task string of the episodes")
    i.add_argument("--out", type=Path, required=True)
    i.add_argument("--quiet", action="store_true")
    i.set_defaults(func=import_command)

    e = subparsers.add_parser(
        "export-mcap",
        help="export dataset episodes as an MCAP file of Foxglove images, actions and states",
    )
    e.add_argument("dataset", help="dataset directory or Hub repo id already in the local cache")
    e.add_argument("--episodes", default=None, help="e.g. 0,3,5-7 (default: all)")
    e.add_argument("--image-key", default=None)
    e.add_argument("--image-format", choices=("png", "jpeg"), default="png")
    e.add_argument("--out", type=Path, required=True, help="FILE.mcap")
    e.set_defaults(func=export_command)


def collect_command(args: argparse.Namespace) -> int:
    from ghvae.data.collect import collect_dataset

    kwargs = dict(args.env_kwarg)
    if args.camera is not None:
        kwargs["camera"] = args.camera
    report = collect_dataset(
        args.env,
        args.out,
        episodes=args.episodes,
        steps=args.steps,
        workers=args.workers,
        seed=args.seed,
        policy=args.policy,
        resolution=args.resolution,
        env_kwargs=kwargs,
        progress=not args.quiet,
        action_stats=args.action_stats,
    )
    print(report.summary())
    if args.policy == "goal":
        from ghvae.data.calibration import read_calibration

        record = read_calibration(args.out)
        if record is not None:
            print(
                f"planning calibration recorded in {args.out}/meta/ghvae.json: max_steps {record['max_steps']}, "
                f"actions from {record['action_stats']['source']} (`ghvae eval plan` uses them by default)"
            )
    return 0


def import_command(args: argparse.Namespace) -> int:
    from ghvae.data.mcap_import import import_mcap

    report = import_mcap(
        args.files,
        args.out,
        image_topic=args.image_topic,
        action_topic=args.action_topic,
        action_fields=_fields(args.action_fields),
        state_topic=args.state_topic,
        state_fields=_fields(args.state_fields),
        fps=args.fps,
        camera=args.camera,
        task=args.task,
        progress=not args.quiet,
    )
    print(report.summary())
    return 0


def export_command(args: argparse.Namespace) -> int:
    from ghvae.data.mcap_export import export_dataset_mcap

    if args.out.suffix != ".mcap":
        raise DataError(f"--out should name an .mcap file, got {args.out}")
    result = export_dataset_mcap(
        args.dataset,
        args.out,
        episodes=args.episodes,
        image_key=args.image_key,
        image_format=args.image_format,
    )
    print(
        f"wrote {result['episodes']} episodes ({result['frames']} frames, {result['image_topic']}) "
        f"to {result['path']}"
    )
    return 0
