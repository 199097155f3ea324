"""Entry point of the `ghvae` program: one subcommand module per area, each with `register(subparsers)`."""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import tempfile
import time
import traceback
from pathlib import Path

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
    parser.add_argument("--debug", action="store_true", help=DEBUG_HELP)
    for command in subparsers.choices.values():  # also after the command: `ghvae submit x --debug`
        command.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=DEBUG_HELP)
    return parser


DEBUG_HELP = "print the traceback of an internal error (also: GHVAE_DEBUG=1)"


def crash_log(command: str) -> Path:
    """Where an internal error's traceback goes when it is not printed."""
    folder = Path(os.environ.get("GHVAE_LOG_DIR") or Path(tempfile.gettempdir()) / "ghvae-errors")
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{time.strftime('%Y%m%d-%H%M%S')}-{command}-{os.getpid()}.log"
    path.write_text(f"ghvae {' '.join(sys.argv[1:])}\n{traceback.format_exc()}")
    return path


def one_line(text: object) -> str:
    return " ".join(part.strip() for part in str(text).splitlines() if part.strip())


def main(argv: list[str] | None = None) -> int:
    """The one error path: a user error (GhvaeError, a missing file) is one line and exit 2; an internal
    error is one line saying where its traceback is (printed with --debug) and exit 1; Ctrl-C exits 130."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("MUJOCO_GL", "egl")
    args = build_parser().parse_args(argv)
    debug = args.debug or os.environ.get("GHVAE_DEBUG", "") not in ("", "0")
    try:
        return int(args.func(args) or 0)
    except (GhvaeError, FileNotFoundError) as error:
        print(f"ghvae {args.command}: error: {one_line(error)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"ghvae {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as error:
        if debug:
            raise
        try:
            where = f"the traceback is in {crash_log(args.command)}"
        except OSError:
            where = "no log could be written"
        print(
            f"ghvae {args.command}: internal error: {type(error).__name__}: {one_line(error)} "
            f"({where}; --debug or GHVAE_DEBUG=1 prints it)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    sys.exit(main())
