"""The one ``trocarpose`` command.

Each pipeline package contributes its subcommands through a ``cli`` module exposing
``register(subparsers)``; a subcommand stores its handler with
``parser.set_defaults(func=handler)``, where ``handler(args) -> int``.  Handlers import
heavy dependencies lazily so that ``trocarpose --help`` stays fast.

Errors the user can fix (bad files, wrong sizes, unknown ids) are raised as
:class:`trocarpose.errors.TrocarposeError` and printed as one line, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from ..errors import TrocarposeError

# Order is the order of `trocarpose --help`.
SUBCOMMAND_MODULES = [
    "trocarpose.synth.cli",  # synth
    "trocarpose.detect.cli",  # train detector / train pose / export / predict
    "trocarpose.evaluate.cli",  # eval / compare
    "trocarpose.track.cli",  # track / demo / bench
    "trocarpose.markers.cli",  # markers ...
    "trocarpose.annotate.cli",  # calibrate / board-pose / annotate
]


def build_parser() -> argparse.ArgumentParser:
    from .. import __version__

    parser = argparse.ArgumentParser(
        prog="trocarpose",
        description="Where are the trocars? 5-DoF trocar pose estimation, tracking, "
        "marker-based localisation and dataset tools.",
    )
    parser.add_argument("--version", action="version", version=f"trocarpose {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:  # that part of the package is not built yet
                continue
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except TrocarposeError as exc:
        print(f"trocarpose {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a missing or unwritable path (e.g. --out inside a file): name it, no traceback
        where = f": {exc.filename}" if exc.filename else ""
        print(f"trocarpose {args.command}: error: {exc.strerror or exc}{where}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"trocarpose {args.command}: interrupted", file=sys.stderr)
        return 130
