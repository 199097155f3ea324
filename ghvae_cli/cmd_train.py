"""`ghvae train-stage`: one stage from a config, what a stage process runs."""

from __future__ import annotations

import argparse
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
