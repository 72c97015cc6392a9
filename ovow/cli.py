"""The ``ovow`` command. The only place that prints for the user and chooses exit codes.

Exit codes: 0 success, 2 bad input (an :class:`OvowError`), 1 internal failure.
Each subcommand is one ``_add_<name>`` function that registers its parser; the work
itself lives in the library.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from ovow import __version__
from ovow.errors import OvowError


# --------------------------------------------------------------------------- inspect


def _run_inspect(args) -> int:
    from ovow.io.bundle import is_bundle

    path = Path(args.path)
    if is_bundle(path):
        from ovow import load

        print(load(path).summary())
    else:
        from ovow.io.inspect import describe_sequence
        from ovow.io.sequence import open_sequence

        seq = open_sequence(path, intrinsics=args.intrinsics, depth_scale=args.depth_scale)
        print(describe_sequence(seq))
    return 0


def _add_inspect(sub) -> None:
    p = sub.add_parser("inspect", help="summarise a scene bundle or an input sequence")
    p.add_argument("path", help="scene bundle folder, RGB-D folder, TUM folder, video file or image(s)")
    _add_input_options(p)
    p.set_defaults(func=_run_inspect)


def _add_input_options(p) -> None:
    """Options every command that reads an input sequence accepts."""
    p.add_argument(
        "--intrinsics",
        metavar="fx,fy,cx,cy|cam_K.txt",
        help="camera intrinsics when the input has no cam_K.txt",
    )
    p.add_argument("--depth-scale", type=float, metavar="S", help="metres per depth unit (default 0.001, TUM 1/5000)")


_COMMANDS = [_add_inspect]


# --------------------------------------------------------------------------- entry point


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ovow",
        description="Turn a video of a real scene into a simulation-ready 4D scene (MJCF, URDF, USD).",
    )
    parser.add_argument("--version", action="version", version=f"ovow {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for add in _COMMANDS:
        add(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    level = [logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)]
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except OvowError as exc:
        print(f"ovow {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"ovow {args.command}: interrupted; nothing was written at the output path", file=sys.stderr)
        return 130
    except Exception as exc:  # an internal failure: say so and how to report it
        if args.verbose >= 2:
            raise
        print(
            f"ovow {args.command}: internal error: {type(exc).__name__}: {exc} "
            "(run again with -vv for the traceback and report it)",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
