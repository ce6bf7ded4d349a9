"""``humanfield``: a thin command line over the library, one module per command group.

Bad input gives a one-line message on stderr and exit status 2, never a traceback, and no
partial output file (writers are atomic).
"""

from __future__ import annotations

import argparse
import sys

from humanfield.cli.common import UserError

__all__ = ["UserError", "build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    from humanfield.cli import animate, batch, body, fit, learn, motion, photo

    parser = argparse.ArgumentParser(prog="humanfield", description="3D humans as signed-distance fields (Anny body model).")
    sub = parser.add_subparsers(dest="command", required=True)
    for group in (learn, motion, photo, body, fit):
        group.add_parsers(sub)
    animate.add_parser(sub)
    batch.add_parser(sub)
    verbose = dict(action="store_true", default=argparse.SUPPRESS,
                   help="also show what warp, mediapipe and TensorFlow Lite print (hidden by default)")  # fmt: skip
    parser.add_argument("--verbose", **verbose)
    for p in sub.choices.values():
        p.add_argument("--verbose", **verbose)
    return parser


def main(argv: list[str] | None = None) -> int:
    import os

    from humanfield.console import quiet_native_logs, set_verbose

    parser = build_parser()
    args = parser.parse_args(argv)
    before = os.environ.get("HUMANFIELD_VERBOSE")
    if getattr(args, "verbose", False):
        set_verbose(True)
    else:
        quiet_native_logs()
    try:
        return _run(args)
    finally:  # main() called in-process (tests, notebooks): --verbose ends with the call
        if before is None:
            os.environ.pop("HUMANFIELD_VERBOSE", None)
        else:
            os.environ["HUMANFIELD_VERBOSE"] = before


def _run(args: argparse.Namespace) -> int:
    try:
        args.func(args)
    except (UserError, ValueError, FileNotFoundError, PermissionError, IsADirectoryError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"humanfield {args.command}: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("humanfield: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
