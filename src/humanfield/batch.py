"""Batch jobs on Ray: one command (reconstruct, fit-scan, fit-points) over a folder of inputs.

A local Ray instance by default (this machine's cores), or an existing cluster by address.
Each worker is a Ray actor that imports humanfield and loads the body model once, then runs
the job (:func:`humanfield.jobs.run`, with the batch's options dataclass) per input, so a
batch does exactly what the single command does: the same checks, the same files, written
atomically (a result folder exists only when complete). A failing input is logged with the
job's one-line message and the batch goes on.

``OUT_DIR/batch.jsonl`` gets one line per input as it finishes: ``input``, ``output``,
``status`` ("ok", "error" or "skipped": done by an earlier run), ``seconds``, ``error``.
Re-running the same command skips the inputs whose result folder exists (resumable). On a
cluster, INPUT_DIR and OUT_DIR must be on a file system every worker sees.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import time
from typing import Callable, Iterator

KINDS = ("reconstruct", "fit-scan", "fit-points")


def input_suffixes(kind: str) -> tuple[str, ...]:
    """The file suffixes ``kind`` reads."""
    if kind == "reconstruct":
        from humanfield.io import IMAGE_SUFFIXES

        return IMAGE_SUFFIXES
    if kind == "fit-scan":
        from humanfield.io import MESH_SUFFIXES

        return MESH_SUFFIXES
    if kind == "fit-points":
        from humanfield.observe.scan import POINT_SUFFIXES

        return POINT_SUFFIXES
    raise ValueError(f"unknown batch kind {kind!r} (use {', '.join(KINDS)})")


@dataclasses.dataclass(frozen=True)
class Job:
    input: str  # the file
    output: str  # its result folder


def find_jobs(kind: str, input_dir: str | os.PathLike, out_dir: str | os.PathLike) -> list[Job]:
    """Every readable-looking input under ``input_dir`` (recursively, sorted), each with its
    result folder: ``out_dir`` / the relative path without its suffix (with ``_ext`` added
    when two inputs would share a folder). Raises ValueError when there is none."""
    root = pathlib.Path(input_dir)
    if not root.is_dir():
        raise ValueError(f"{root}: not a folder")
    out = pathlib.Path(out_dir)
    suffixes = input_suffixes(kind)
    files = sorted(p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in suffixes and not p.name.startswith("."))
    files = [p for p in files if out.resolve() not in p.resolve().parents]  # never our own results
    if not files:
        raise ValueError(f"{root}: no {kind} inputs ({', '.join(suffixes)})")
    stems = [p.relative_to(root).with_suffix("") for p in files]
    dup = {s for s in stems if stems.count(s) > 1}
    jobs = []
    for p, s in zip(files, stems):
        name = s.with_name(f"{s.name}_{p.suffix.lower().lstrip('.')}") if s in dup else s
        jobs.append(Job(str(p), str(out / name)))
    return jobs


def is_done(job: Job) -> bool:
    """A result folder with its report is complete (folders are renamed into place whole)."""
    return (pathlib.Path(job.output) / "report.json").is_file()


def run_job(kind: str, job: Job, options=None) -> dict:
    """One input through the job, in this process; never raises. ``options``: the job's
    options dataclass (None: its defaults). Returns the log record."""
    from humanfield.errors import is_bad_input, one_line
    from humanfield.jobs import runner

    t = time.perf_counter()
    error = None
    try:
        opts = options if options is not None else runner.JOBS[kind].options()
        runner.run(runner.Request(kind, [job.input], job.output, opts))
    except BaseException as exc:  # a crash in one input must not end the batch
        error = one_line(exc) if is_bad_input(exc) else f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}".rstrip(": ")
    return {"input": job.input, "output": job.output, "status": "ok" if error is None else "error", "seconds": round(time.perf_counter() - t, 3),
            "error": error}  # fmt: skip


class _Worker:
    """A Ray actor: humanfield imported and the body model loaded once, then one input a call."""

    def __init__(self, threads: int, verbose: bool) -> None:
        import torch

        from humanfield.body import load_body_model
        from humanfield.console import set_verbose

        set_verbose(verbose)
        torch.set_num_threads(max(1, threads))
        load_body_model()

    def run(self, kind: str, job: Job, options) -> dict:
        return run_job(kind, job, options)


@dataclasses.dataclass
class BatchSummary:
    ok: int
    failed: int
    skipped: int
    seconds: float
    workers: int
    log: str

    @property
    def per_minute(self) -> float:
        """Inputs finished (ok or failed) per minute of wall time."""
        return 60.0 * (self.ok + self.failed) / max(self.seconds, 1e-9)


def run_batch(
    kind: str,
    input_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    options=None,
    workers: int | None = None,
    address: str | None = None,
    progress: Callable[[str, float], None] | None = None,
    verbose: bool = False,
) -> BatchSummary:
    """Run ``kind`` over ``input_dir`` on Ray (see the module doc). ``options``: the job's
    options dataclass for every input (e.g. :class:`humanfield.jobs.ReconstructOptions`; None:
    the defaults). ``workers``: actors (default: this machine's cores for a local instance, the
    cluster's CPUs with ``address``)."""
    import logging

    jobs = find_jobs(kind, input_dir, out_dir)
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / "batch.jsonl"
    todo = [j for j in jobs if not is_done(j)]
    progress = progress or (lambda stage, f: None)
    t0 = time.perf_counter()
    counts = {"ok": 0, "error": 0, "skipped": 0}
    with open(log_path, "a") as log:

        def record(r: dict) -> None:
            counts[r["status"]] += 1
            log.write(json.dumps(r) + "\n")
            log.flush()
            progress(f"{kind} batch", (sum(counts.values())) / len(jobs))

        for j in jobs:
            if j not in todo:
                record({"input": j.input, "output": j.output, "status": "skipped", "seconds": 0.0, "error": None})
        n = 0
        if todo:
            import ray

            from humanfield.console import native_quiet

            cores = os.cpu_count() or 1
            started_here = not ray.is_initialized()
            if started_here:
                with native_quiet():
                    if address:
                        ray.init(address=address, logging_level=logging.ERROR, log_to_driver=verbose)
                    else:
                        ray.init(num_cpus=workers or cores, include_dashboard=False, logging_level=logging.ERROR, log_to_driver=verbose,
                                 object_store_memory=200 * 1024**2)  # fmt: skip
            try:
                n = max(1, min(workers or int(ray.cluster_resources().get("CPU", 1)), len(todo)))
                threads = 1 if address else max(1, cores // n)
                actor = ray.remote(num_cpus=1)(_Worker)
                pool = [actor.remote(threads, verbose) for _ in range(n)]
                pending: dict = {}  # future -> (actor, job)
                queue = list(todo)

                def submit(a) -> None:
                    if queue:
                        job = queue.pop(0)
                        pending[a.run.remote(kind, job, options)] = (a, job)

                for a in pool:
                    submit(a)
                while pending:
                    done, _ = ray.wait(list(pending), num_returns=1)
                    a, job = pending.pop(done[0])
                    try:
                        r = ray.get(done[0])
                    except Exception as exc:  # the worker process itself died (memory, a crash): log, replace it
                        r = {"input": job.input, "output": job.output, "status": "error", "seconds": 0.0,
                             "error": f"the worker died ({type(exc).__name__})"}  # fmt: skip
                        a = actor.remote(threads, verbose)
                    record(r)
                    submit(a)
            finally:
                if started_here:
                    ray.shutdown()
    return BatchSummary(counts["ok"], counts["error"], counts["skipped"], time.perf_counter() - t0, n, str(log_path))


def read_log(path: str | os.PathLike) -> Iterator[dict]:
    """The records of a batch.jsonl, oldest first."""
    with open(path) as f:
        for line in f:
            if line.strip():
                yield json.loads(line)
