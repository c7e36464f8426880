"""Console entry point: imports the command modules (each registers on `cli.app.app`), runs the app,
and turns a UserError into one line on stderr with exit status 2."""

from __future__ import annotations

import importlib
import sys

import typer

from cli.app import app
from cmaskill.errors import UserError

# One module per pipeline stage; each defines its commands with @app.command().
COMMAND_MODULES: tuple[str, ...] = (
    "cli.data",  # collect, info, replay
    "cli.train",  # train
    "cli.analysis",  # attend, segment
    "cli.skills",  # train-skills
    "cli.rollout",  # rollout [--hierarchical], compare
    "cli.improve",  # improve
    "cli.study",  # reproduce
    "cli.info_version",  # version
)


def load_commands() -> None:
    """Import every command module, so each registers its commands on `cli.app.app`."""
    for name in COMMAND_MODULES:
        importlib.import_module(name)


def run(argv: list[str] | None = None) -> int:
    """Run the CLI with ``argv`` (default: sys.argv[1:]) and return the exit status.

    Click handles usage errors itself (exit 2 with a usage line); a UserError raised by the library
    becomes ``error: <message>`` on stderr and exit 2, with no traceback.
    """
    load_commands()
    try:
        app(args=argv, prog_name="cmaskill")
    except UserError as exc:
        typer.echo(f"error: {exc}", err=True)
        return 2
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    return 0


def main() -> None:
    sys.exit(run())


if __name__ == "__main__":
    main()
