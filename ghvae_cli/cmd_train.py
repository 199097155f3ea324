"""`ghvae train-stage`: one stage from a config, what a stage process runs."""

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


def train_stage_command(args: argparse.Namespace) -> int:
    """The same stage and exit codes as a plan's `train` job (ghvae_cli.jobs), from a hand-written config."""
    from ghvae.train import StageConfig, train_stage
    from ghvae_cli.jobs import exit_code

    def body() -> None:
        print(json.dumps({"result": train_stage(StageConfig.from_file(args.config))}))

    return leave_rank(exit_code(body))


def leave_rank(code: int) -> int:
    """Under torchrun, exit at once: gloo ranks can abort at interpreter exit after a clean shutdown (method.md)."""
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code
