"""``humanfield``: a thin command line over the library's jobs (:mod:`humanfield.jobs`), one
module per command group: argv is parsed into a job's options, the job runs, its lines print.

Bad input gives a one-line message on stderr and exit status 2, never a traceback, and no
partial output file (writers are atomic).
"""

from __future__ import annotations

import argparse
import sys

from humanfield.cli.common import UserError

__all__ = ["UserError", "build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    from humanfield.cli import animate, batch, body, daemon, fit, learn, motion, photo, serve

    parser = argparse.ArgumentParser(prog="humanfield", description="3D humans as signed-distance fields (Anny body model).")
    sub = parser.add_subparsers(dest="command", required=True)
    for group in (learn, motion, photo, body, fit):
        group.add_parsers(sub)
    animate.add_parser(sub)
    batch.add_parser(sub)
    serve.add_parser(sub)
    daemon.add_parser(sub)
    verbose = dict(action="store_true", default=argparse.SUPPRESS,
                   help="also show what warp, mediapipe and TensorFlow Lite print (hidden by default)")  # fmt: skip
    parser.add_argument("--verbose", **verbose)
    for p in sub.choices.values():
        p.add_argument("--verbose", **verbose)
    return parser


def main(argv: list[str] | None = None) -> int:
    """The command line. Called with no ``argv`` (the ``humanfield`` program), a job command
    goes to ``humanfield daemon`` when one is running (:mod:`humanfield.daemon`); with an
    ``argv`` (tests, notebooks) it always runs in this process."""
    import os

    from humanfield.console import quiet_native_logs, set_verbose

    parser = build_parser()
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    args.forward = argv is None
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
    rc, msg = _execute(args)
    if msg is not None:
        print(f"humanfield {args.command}: error: {msg}" if rc == 2 else f"humanfield: {msg}", file=sys.stderr)
    return rc


def _execute(args: argparse.Namespace) -> tuple[int, str | None]:
    """Run a parsed command: ``(0, None)``, ``(2, one-line message)`` for bad input
    (:func:`humanfield.errors.is_bad_input`), or ``(130, "interrupted")``. Anything else (a bug)
    propagates."""
    from humanfield.errors import BAD_INPUT, one_line

    try:
        rc = args.func(args)
    except BAD_INPUT as exc:
        return 2, one_line(exc)
    except KeyboardInterrupt:
        return 130, "interrupted"
    return int(rc or 0), None


if __name__ == "__main__":
    sys.exit(main())
