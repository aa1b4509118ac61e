"""The ``fes-station`` command line.

Each sub-command group lives in its own module and registers itself on the parser; a command
returns its exit status. Bad input ends with one line on stderr and exit status 2. Building the
parser imports no command's machinery (scipy, matplotlib, viser, FastAPI, SQLAlchemy, the
emulators): each command imports what it uses when it runs, so ``--help`` answers at once.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from control_core.errors import ParameterError
from fes_station import serve_command
from server.cli import devices, identify, simulate, users
from server.input_error import InputError

EXIT_BAD_INPUT = 2


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fes-station",
        description="FES Station: closed-loop FES of an antagonistic muscle pair "
        "(linearizing torque control on lambda-controlled muscles).",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    simulate.register(commands)
    users.register(commands)
    devices.register(commands)
    identify.register(commands)
    serve_command.register(commands)
    return parser


def command_paths(
    parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()
) -> list[tuple[str, ...]]:
    """Every command of ``parser`` as the words that name it: ``()``, ``("simulate",)``, …"""
    paths = [prefix]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                paths += command_paths(sub, (*prefix, name))
    return paths


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.run(args))
    except (InputError, ParameterError) as error:
        print(f"fes-station: error: {error}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
