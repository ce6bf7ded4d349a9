"""Shared pieces of the command line: the error type, progress, running a job."""

from __future__ import annotations

import argparse

from humanfield.errors import InputError
from humanfield.jobs.common import FIELDS, PRIORS

# The CLI's name for the library's refusal (kept for code that imported it from here).
UserError = InputError

__all__ = ["FIELDS", "PRIORS", "UserError", "cmd_job", "run_job", "_progress", "_training_progress"]


def _progress():
    """The library's ``(stage, fraction)`` callback for one command: a bar per stage on a
    terminal, one plain line per finished stage otherwise (:func:`humanfield.console.stage_reporter`)."""
    from humanfield.console import stage_reporter

    return stage_reporter()


def _training_progress(done: str = "percent"):
    """The training commands' rich progress bar (stderr): stage, bar, ``done`` ("percent" or
    "count" of the total), elapsed and remaining time, and the task's ``terms`` field."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    shown = TextColumn("{task.completed}/{task.total}" if done == "count" else "{task.percentage:>3.0f}%")
    cols = [TextColumn("{task.description}"), BarColumn(), shown, TimeElapsedColumn(), TimeRemainingColumn(), TextColumn("{task.fields[terms]}")]
    return Progress(*cols, redirect_stdout=False)


def cmd_job(args: argparse.Namespace) -> int:
    """A job command: ``args.request(args)`` (the command's options as a
    :class:`humanfield.jobs.Request`), run by :func:`run_job`."""
    return run_job(args, args.request(args))


def run_job(args: argparse.Namespace, request) -> int:
    """Run a job (:class:`humanfield.jobs.Request`) for the command line: on the daemon when
    the ``humanfield`` program was started with one running (``args.forward``), else here, with
    the stage lines on stderr and the job's lines on stdout. Returns the exit status."""
    from humanfield.jobs.runner import JOBS, run

    if getattr(args, "forward", False):
        from humanfield.daemon import forward

        rc = forward(request)
        if rc is not None:
            return rc
    if JOBS[request.job].progress:
        with _progress() as progress:
            run(request, progress=progress, echo=print)
    else:
        run(request, echo=print)
    return 0
