"""``humanfield``: a thin command line over the library, one module per command group.

Bad input gives a one-line message on stderr and exit status 2, never a traceback, and no
partial output file (writers are atomic).
"""

from __future__ import annotations

import argparse
import sys

from humanfield.cli.common import UserError

__all__ = ["UserError", "build_parser", "main", "run_command"]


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
    """The command line. Called with no ``argv`` (the ``humanfield`` program), a file command
    goes to ``humanfield daemon`` when one is running (:mod:`humanfield.cli.daemon`); with an
    ``argv`` (tests, batch workers, the daemon itself) it always runs in this process."""
    import os

    if argv is None:
        from humanfield.cli.daemon import forward

        rc = forward(sys.argv[1:])
        if rc is not None:
            return rc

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
    rc, msg = _execute(args)
    if msg is not None:
        print(f"humanfield {args.command}: error: {msg}" if rc == 2 else f"humanfield: {msg}", file=sys.stderr)
    return rc


def _execute(args: argparse.Namespace) -> tuple[int, str | None]:
    """Run a parsed command: ``(0, None)``, ``(2, one-line message)`` for bad input, or
    ``(130, "interrupted")``. Anything else (a bug) propagates."""
    try:
        args.func(args)
    except (UserError, ValueError, FileNotFoundError, PermissionError, IsADirectoryError) as exc:
        return 2, (str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
    except KeyboardInterrupt:
        return 130, "interrupted"
    return 0, None


def run_command(argv: list[str], progress=None) -> tuple[int, str | None]:
    """One command in this process, for callers that show results themselves (the web app):
    returns ``(status, message)`` as :func:`_execute`, never printing an error. ``progress``:
    a ``(stage, fraction)`` callback that receives the command's stages instead of stderr.
    A malformed ``argv`` is ``(2, argparse's message)``."""
    import contextlib
    import io

    from humanfield.console import progress_sink, quiet_native_logs

    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            args = build_parser().parse_args(argv)
    except SystemExit:
        lines = [ln.split("error:", 1)[1].strip() for ln in err.getvalue().splitlines() if "error:" in ln]
        return 2, lines[-1] if lines else "bad arguments"
    quiet_native_logs()
    with progress_sink(progress):
        return _execute(args)


if __name__ == "__main__":
    sys.exit(main())
