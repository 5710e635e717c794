"""The ``calibbev`` command.

Sub-commands register themselves with :func:`command`; each handler imports what it needs lazily so that
``calibbev --help`` stays fast and does not load torch.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from dataclasses import dataclass

from calibbev import __version__
from calibbev.errors import CalibBEVError


@dataclass(frozen=True)
class _Command:
    name: str
    help: str
    configure: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


_COMMANDS: dict[str, _Command] = {}


def command(name: str, help: str, configure: Callable[[argparse.ArgumentParser], None]):
    """Register ``run(args) -> exit code`` as the sub-command ``name``."""

    def wrap(run: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
        if name in _COMMANDS:
            raise RuntimeError(f"sub-command {name!r} registered twice")
        _COMMANDS[name] = _Command(name, help, configure, run)
        return run

    return wrap


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="calibbev",
        description="LiDAR-camera calibration by BEV alignment: simulate, train, evaluate, calibrate, serve.",
    )
    parser.add_argument("--version", action="version", version=f"calibbev {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for cmd in _COMMANDS.values():
        p = sub.add_parser(cmd.name, help=cmd.help, description=cmd.help)
        cmd.configure(p)
        p.set_defaults(_run=cmd.run)
    return parser


def _load_commands() -> None:
    # Importing the command modules registers their sub-commands.
    from calibbev import commands  # noqa: F401


def main(argv: list[str] | None = None) -> int:
    _load_commands()
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 0
    try:
        return int(args._run(args) or 0)
    except CalibBEVError as exc:
        print(f"calibbev {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"calibbev {args.command}: interrupted", file=sys.stderr)
        return 130
