"""Entry point of the `ghvae` program: one subcommand module per area, each with `register(subparsers)`."""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from ghvae.errors import GhvaeError

# Each module defines `register(subparsers)`; every subcommand it adds sets `func(args) -> int`.
COMMAND_MODULES = [
    "ghvae_cli.cmd_train",
    "ghvae_cli.cmd_data",
    "ghvae_cli.cmd_orchestrator",
    "ghvae_cli.cmd_memory",
    "ghvae_cli.cmd_eval",
    "ghvae_cli.cmd_report",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ghvae", description=__doc__)
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as error:
            if error.name == name:
                continue  # that area is not installed in this tree
            raise
        module.register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("MUJOCO_GL", "egl")
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (GhvaeError, FileNotFoundError) as error:
        print(f"ghvae {args.command}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
