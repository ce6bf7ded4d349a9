"""The web app's job queue: long work (a fit, an animation) runs on worker threads, in order,
never two at once for the same session.

A session submits a job and gets its place in the queue at once; ``workers`` jobs from
different sessions run side by side (default 1: on a 2-core machine one fit already uses both
cores). A job's ``(stage, fraction)`` progress and its end (result or error message) reach the
session through the callbacks it gave; the queue itself knows nothing of the GUI.
"""

from __future__ import annotations

import dataclasses
import itertools
import threading
import time
import traceback
from typing import Any, Callable


@dataclasses.dataclass
class Job:
    session: str
    label: str  # shown to the person: "reconstruct ryota.png"
    run: Callable[[Callable[[str, float], None]], Any]  # run(progress) -> result; raises JobError for bad input
    on_progress: Callable[[str, float], None] | None = None
    on_done: Callable[["Job"], None] | None = None
    id: int = 0
    state: str = "queued"  # queued, running, done, failed, cancelled
    result: Any = None
    error: str | None = None
    queued_at: float = 0.0
    started_at: float | None = None
    ended_at: float | None = None

    @property
    def seconds(self) -> float | None:
        return None if self.started_at is None or self.ended_at is None else self.ended_at - self.started_at


class JobError(Exception):
    """A job that ends on bad input: its message is shown as it is (no traceback)."""


class JobQueue:
    """FIFO across sessions, at most one running job per session, ``workers`` threads."""

    def __init__(self, workers: int = 1, max_per_session: int = 4) -> None:
        if workers < 1:
            raise ValueError("workers must be at least 1")
        self.max_per_session = max_per_session
        self._cv = threading.Condition()
        self._pending: list[Job] = []
        self._running: dict[str, Job] = {}  # session -> its running job
        self._ids = itertools.count(1)
        self._closed = False
        self._threads = [threading.Thread(target=self._work, name=f"humanfield-job-{i}", daemon=True) for i in range(workers)]
        for t in self._threads:
            t.start()

    def submit(self, job: Job) -> Job:
        """Queue ``job``; raises JobError when the session already has ``max_per_session``
        jobs waiting or running."""
        with self._cv:
            if self._closed:
                raise JobError("the server is shutting down")
            mine = sum(j.session == job.session for j in self._pending) + (job.session in self._running)
            if mine >= self.max_per_session:
                raise JobError(f"this session already has {mine} jobs queued or running; wait for one to finish")
            job.id, job.state, job.queued_at = next(self._ids), "queued", time.time()
            self._pending.append(job)
            self._cv.notify_all()
        return job

    def position(self, job: Job) -> int:
        """Jobs ahead of a queued ``job``: those running and those queued before it (0 once it
        runs)."""
        with self._cv:
            if job.state != "queued" or job not in self._pending:
                return 0
            return len(self._running) + self._pending.index(job)

    def cancel_session(self, session: str) -> int:
        """Drop a session's queued jobs (its running job finishes); returns how many."""
        with self._cv:
            gone = [j for j in self._pending if j.session == session]
            self._pending = [j for j in self._pending if j.session != session]
            for j in gone:
                j.state = "cancelled"
            return len(gone)

    def busy(self, session: str) -> bool:
        with self._cv:
            return session in self._running or any(j.session == session for j in self._pending)

    def close(self, timeout: float = 0.0) -> None:
        with self._cv:
            self._closed = True
            for j in self._pending:
                j.state = "cancelled"
            self._pending.clear()
            self._cv.notify_all()
        for t in self._threads:
            t.join(timeout)

    def _next(self) -> Job | None:
        # The first queued job whose session has nothing running.
        for j in self._pending:
            if j.session not in self._running:
                return j
        return None

    def _work(self) -> None:
        while True:
            with self._cv:
                while not self._closed and self._next() is None:
                    self._cv.wait()
                if self._closed:
                    return
                job = self._next()
                self._pending.remove(job)
                self._running[job.session] = job
                job.state, job.started_at = "running", time.time()
            try:
                job.result = job.run(job.on_progress or (lambda stage, fraction: None))
                job.state = "done"
            except JobError as exc:
                job.state, job.error = "failed", str(exc)
            except Exception as exc:  # a bug: the person gets one line, the server log the traceback
                traceback.print_exc()
                job.state, job.error = "failed", f"internal error ({type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}); see the server's log"
            job.ended_at = time.time()
            with self._cv:
                self._running.pop(job.session, None)
                self._cv.notify_all()
            if job.on_done is not None:
                try:
                    job.on_done(job)
                except Exception:
                    traceback.print_exc()
