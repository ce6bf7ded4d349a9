"""What humanfield prints: one line per stage, and nothing from the native libraries under it.

warp's C++ runtime writes "Warp CUDA warning: ..." on a machine without a GPU, and mediapipe's
TensorFlow Lite and absl loggers write INFO/W0000 lines from their own threads; none of it goes
through Python, so :func:`native_quiet` points file descriptor 2 at /dev/null around the calls
that make it. ``HUMANFIELD_VERBOSE=1`` (the CLI's ``--verbose``) lets all of it through.

:func:`stage_reporter` is the ``(stage, fraction)`` progress callback the library's long calls
take: a progress bar per stage on a terminal (rich), one plain line per finished stage
otherwise (logs, pipes, CI). Inside :func:`progress_sink` (the web app's jobs) it hands the
calls to the given callback instead and prints nothing.
"""

from __future__ import annotations

import contextlib
import contextvars
import os
import sys
import threading
import time
from typing import Callable, Iterator, TextIO

Progress = Callable[[str, float], None]

_lock = threading.Lock()
_depth = 0
_saved_fd: int | None = None
_sink: contextvars.ContextVar[Progress | None] = contextvars.ContextVar("humanfield_progress_sink", default=None)


def verbose() -> bool:
    """True when the native libraries' own messages should be shown (``HUMANFIELD_VERBOSE``)."""
    return os.environ.get("HUMANFIELD_VERBOSE", "").strip() not in ("", "0", "false", "no")


def set_verbose(on: bool) -> None:
    """Turn the native libraries' messages on or off for this process (and its children).
    Also sets their own log levels, which they read when first imported."""
    os.environ["HUMANFIELD_VERBOSE"] = "1" if on else "0"
    quiet_native_logs(force=True)


def quiet_native_logs(force: bool = False) -> None:
    """Set glog / TensorFlow's log-level variables (read once, when mediapipe is imported) to
    errors only, unless verbose. ``force``: overwrite values already set."""
    level = {"GLOG_minloglevel": "2", "TF_CPP_MIN_LOG_LEVEL": "2"}
    for k, v in level.items():
        if force:
            os.environ[k] = "0" if verbose() else v
        elif not verbose():
            os.environ.setdefault(k, v)


@contextlib.contextmanager
def native_quiet() -> Iterator[None]:
    """Discard what C/C++ code writes to stderr (fd 2) inside the block, unless verbose.

    Python exceptions still propagate (they are raised, not printed). Re-entrant and
    thread-safe: the first block in redirects, the last one out restores, so detectors running
    on several threads share one redirect. Python's own ``sys.stderr`` is flushed first so that
    nothing written before the block is lost.
    """
    global _depth, _saved_fd
    if verbose():
        yield
        return
    with _lock:
        if _depth == 0:
            try:
                sys.stderr.flush()
                _saved_fd = os.dup(2)
                devnull = os.open(os.devnull, os.O_WRONLY)
                os.dup2(devnull, 2)
                os.close(devnull)
            except OSError:  # no fd 2 (an embedded interpreter): nothing to silence
                _saved_fd = None
        _depth += 1
    try:
        yield
    finally:
        with _lock:
            _depth -= 1
            if _depth == 0 and _saved_fd is not None:
                os.dup2(_saved_fd, 2)
                os.close(_saved_fd)
                _saved_fd = None


class _PlainStages:
    """One line per stage (``  stage ........ 1.2 s``) when it finishes: at fraction 1, when the
    next stage starts, or at the end. For streams that are not a terminal."""

    def __init__(self, stream: TextIO):
        self.stream = stream
        self.current: str | None = None
        self.done: str | None = None  # the stage just printed: its late updates are not a new stage
        self.start = 0.0

    def _finish(self) -> None:
        if self.current is not None:
            print(f"  {self.current:<22} {time.perf_counter() - self.start:6.1f} s", file=self.stream, flush=True)
            self.done, self.current = self.current, None

    def __call__(self, stage: str, fraction: float) -> None:
        if self.current is None and stage == self.done:
            return
        if stage != self.current:
            self._finish()
            self.current, self.start = stage, time.perf_counter()
        if fraction >= 1.0:
            self._finish()


@contextlib.contextmanager
def progress_sink(callback: Progress | None) -> Iterator[None]:
    """Within the block (this thread / context only), :func:`stage_reporter` yields ``callback``
    instead of drawing bars or printing: how the web app shows a command's stages. ``None``
    leaves the reporter as it is."""
    token = _sink.set(callback) if callback is not None else None
    try:
        yield
    finally:
        if token is not None:
            _sink.reset(token)


@contextlib.contextmanager
def stage_reporter(stream: TextIO | None = None, interactive: bool | None = None) -> Iterator[Progress]:
    """A ``(stage, fraction)`` callback for the duration of the block: rich bars (one line per
    stage, kept at the end, with the time each took) when ``stream`` is a terminal, else plain
    lines (:class:`_PlainStages`). ``interactive`` overrides the terminal test."""
    sink = _sink.get()
    if sink is not None:
        yield sink
        return
    stream = stream or sys.stderr
    if interactive is None:
        interactive = bool(getattr(stream, "isatty", lambda: False)())
    if not interactive:
        plain = _PlainStages(stream)
        try:
            yield plain
        finally:
            plain._finish()
        return
    from rich.console import Console
    from rich.progress import BarColumn, Progress as Bars, TaskProgressColumn, TextColumn, TimeElapsedColumn

    cols = [TextColumn("  {task.description:<22}"), BarColumn(bar_width=30), TaskProgressColumn(), TimeElapsedColumn()]
    with Bars(*cols, console=Console(file=stream), redirect_stdout=False) as bars:
        tasks: dict[str, int] = {}
        last: list[str] = []

        def update(stage: str, fraction: float) -> None:
            if stage not in tasks:
                if last:  # the previous stage is over once another starts: stop its clock
                    bars.update(tasks[last[0]], completed=1.0)
                    bars.stop_task(tasks[last[0]])
                tasks[stage] = bars.add_task(stage, total=1.0)
                last[:] = [stage]
            bars.update(tasks[stage], completed=min(max(fraction, 0.0), 1.0))
            if fraction >= 1.0:
                bars.stop_task(tasks[stage])

        yield update
        for t in tasks.values():
            bars.update(t, completed=1.0)
