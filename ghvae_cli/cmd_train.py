"""`ghvae train-stage` (one stage from a config: what a stage process runs) and `ghvae demo`."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "train-stage",
        help="train one stage (greedy k or end-to-end) from a YAML/JSON stage config",
        description="Train one stage from a config (see ghvae.train.StageConfig). Resumes from the stage's "
        "own latest checkpoint; a finished stage is reported, not redone. Runs under torchrun for DDP.",
    )
    p.add_argument("--config", type=Path, required=True, help="stage config file (YAML or JSON)")
    p.set_defaults(func=train_stage_command)

    d = subparsers.add_parser(
        "demo-synthetic",
        help="train a tiny 2-module GHVAE greedily on synthetic moving shapes and write a prediction grid",
    )
    d.add_argument("--out", type=Path, default=Path("runs/demo-synthetic"))
    d.add_argument("--steps", type=int, default=200)
    d.set_defaults(func=demo_synthetic_command)


def train_stage_command(args: argparse.Namespace) -> int:
    from ghvae.train import main_stage_process

    return leave_rank(main_stage_process(args.config))


def leave_rank(code: int) -> int:
    """Under torchrun, exit at once: gloo ranks can abort at interpreter exit after a clean shutdown (method.md)."""
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


def demo_synthetic_command(args: argparse.Namespace) -> int:
    import torch

    from ghvae.checkpoint import load_model
    from ghvae.config import load_model_config
    from ghvae.synthetic import SyntheticShapes
    from ghvae.train import StageConfig, train_stage
    from ghvae.visualize import prediction_grid, write_png

    data = {
        "kind": "synthetic",
        "episodes": 64,
        "episode_length": 16,
        "resolution": 32,
        "context": 2,
        "horizon": 6,
    }
    init = None
    for k in (1, 2):
        model = load_model_config("tiny", num_modules=k).to_dict()
        stage = StageConfig(
            output=str(args.out / f"stage-{k}"), model=model, data=data, init=init, steps=args.steps, lr=2e-3
        )
        result = train_stage(stage)
        print(
            json.dumps({"stage": k, "val_psnr": round(result["val_psnr"], 2), "val_loss": result["val_loss"]})
        )
        init = result["model"]
    model, _ = load_model(Path(init))
    val = SyntheticShapes(**{k: v for k, v in data.items() if k != "kind"}, split="val")
    item = val[0]
    frames = item["frames"].float() / 255.0
    samples = model.predict(
        frames[None, :2],
        item["actions"][None, 1:],
        num_samples=3,
        context_actions=item["actions"][None, :1],
        generator=torch.Generator().manual_seed(0),
    )
    write_png(args.out / "predictions.png", prediction_grid(frames[2:], samples[0]))
    print(f"prediction grid: {args.out / 'predictions.png'}")
    return 0
