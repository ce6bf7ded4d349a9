"""A job as data: :class:`Request` (which job, its inputs, where it writes, its options) and
:func:`run`, which does the job, writes its files and says what it wrote.

This is what every face of humanfield calls: the CLI builds a Request from argv, the daemon
receives one as JSON, the batch runner sends one per input to a Ray actor, the web app makes
one per upload. All of them get the same files and the same lines.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable

from humanfield.jobs import options as opts
from humanfield.jobs.common import Echo, Progress, check_out_dir, no_progress


@dataclasses.dataclass(frozen=True)
class JobSpec:
    name: str  # the CLI's command ("mocap-import" for ``mocap import``)
    options: type
    execute: Callable[["Request", Progress, Echo], Any]
    progress: bool  # the CLI shows stage lines for it


@dataclasses.dataclass
class Request:
    """One job to run. ``inputs``: its input files (none for sample, synthetic-scan, render;
    the parameters file for mesh); ``out``: the file or folder it writes, as the user wrote
    it; ``options``: the job's options dataclass."""

    job: str
    inputs: list[str]
    out: str
    options: Any

    def to_dict(self) -> dict:
        return {"job": self.job, "inputs": list(self.inputs), "out": self.out, "options": opts.to_dict(self.options)}

    @classmethod
    def from_dict(cls, d: dict) -> "Request":
        spec = JOBS.get(d.get("job"))
        if spec is None:
            raise ValueError(f"unknown job {d.get('job')!r} (known: {', '.join(JOBS)})")
        return cls(spec.name, [str(x) for x in d.get("inputs", [])], str(d["out"]), opts.from_dict(spec.options, d.get("options", {})))


def _reconstruct(r: Request, progress: Progress, echo: Echo):
    from humanfield.jobs.photo import _check_camera, reconstruct

    _check_camera(r.options)
    check_out_dir(r.out)
    res = reconstruct(r.inputs[0], r.options, progress=progress)
    names = res.write(r.out, progress=progress)
    echo(res.summary(r.out, len(names)))
    return res


def _regress(r: Request, progress: Progress, echo: Echo):
    from humanfield.jobs.photo import _check_camera, regress

    _check_camera(r.options)
    check_out_dir(r.out)
    return _said(regress(r.inputs, r.options, progress=progress), r, echo)


def _fit(r: Request, progress: Progress, echo: Echo):
    from humanfield.jobs.scan import fit_points, fit_scan

    if r.job == "fit-points":
        res = fit_points(r.inputs[0], r.options, progress=progress, echo=echo)
    else:
        res = fit_scan(r.inputs[0], r.options, progress=progress)
    res.write(r.out)
    for line in res.summary(r.out):
        echo(line)
    return res


def _said(res, r: Request, echo: Echo, **write_options):
    """Write ``res`` to the request's ``out`` and echo its summary line."""
    res.write(r.out, **write_options)
    echo(res.summary(r.out))
    return res


def _repose(r: Request, progress: Progress, echo: Echo):
    from humanfield.jobs.scan import repose

    return _said(repose(r.inputs[0], r.options, progress=progress), r, echo)


def _animate(r: Request, progress: Progress, echo: Echo):
    from humanfield.jobs.motion import animate

    return _said(animate(r.inputs[0], r.options, out_name=r.out), r, echo)


def _mesh(r: Request, progress: Progress, echo: Echo):
    from humanfield.jobs.body import mesh

    return _said(mesh(r.inputs[0], r.options, progress=progress), r, echo, report=r.options.report)


def _render(r: Request, progress: Progress, echo: Echo):
    from humanfield.jobs.body import render

    return _said(render(r.options, out_name=r.out, progress=progress), r, echo, report=r.options.report)


def _sample(r: Request, progress: Progress, echo: Echo):
    from humanfield.jobs.body import sample

    res = sample(r.options)
    echo(res.summary(res.write(r.out)))
    return res


def _synthetic_scan(r: Request, progress: Progress, echo: Echo):
    from humanfield.jobs.body import synthetic_scan

    return _said(synthetic_scan(r.options), r, echo)


def _mocap_import(r: Request, progress: Progress, echo: Echo):
    from humanfield.jobs.motion import mocap_import

    res = _said(mocap_import(r.inputs[0], r.options, out_name=r.out), r, echo)
    if r.options.report:
        for line in res.report.lines():
            echo(line)
    return res


def _mocap_export(r: Request, progress: Progress, echo: Echo):
    from humanfield.jobs.motion import mocap_export

    return _said(mocap_export(r.inputs[0], r.options, out_name=r.out), r, echo)


def _mocap_preview(r: Request, progress: Progress, echo: Echo):
    from humanfield.jobs.motion import mocap_preview

    return _said(mocap_preview(r.inputs[0], r.options), r, echo)


def _evaluate(r: Request, progress: Progress, echo: Echo):
    from humanfield.jobs.learn import evaluate

    res = evaluate(r.options, progress=progress, echo=echo)
    if r.options.report:
        res.write(r.options.report)
    for line in res.summary():
        echo(line)
    return res


JOBS: dict[str, JobSpec] = {s.name: s for s in (
    JobSpec("reconstruct", opts.ReconstructOptions, _reconstruct, True),
    JobSpec("regress", opts.RegressOptions, _regress, False),
    JobSpec("fit-scan", opts.FitOptions, _fit, True),
    JobSpec("fit-points", opts.FitPointsOptions, _fit, True),
    JobSpec("repose", opts.ReposeOptions, _repose, True),
    JobSpec("animate", opts.AnimateOptions, _animate, False),
    JobSpec("mesh", opts.MeshOptions, _mesh, True),
    JobSpec("render", opts.RenderOptions, _render, True),
    JobSpec("sample", opts.SampleOptions, _sample, False),
    JobSpec("synthetic-scan", opts.SyntheticScanOptions, _synthetic_scan, False),
    JobSpec("mocap-import", opts.MocapImportOptions, _mocap_import, False),
    JobSpec("mocap-export", opts.MocapExportOptions, _mocap_export, False),
    JobSpec("mocap-preview", opts.MocapPreviewOptions, _mocap_preview, False),
    JobSpec("eval", opts.EvalOptions, _evaluate, True),
)}  # fmt: skip


def run(request: Request, progress: Progress | None = None, echo: Echo | None = None):
    """Do ``request``'s job and write its files: ``progress`` gets ``(stage, fraction)``,
    ``echo`` each line the CLI prints (what was written, warnings). Returns the job's result.
    Raises :class:`~humanfield.errors.InputError` (or ValueError / a file error) for input it
    refuses; nothing is written then."""
    spec = JOBS.get(request.job)
    if spec is None:
        raise ValueError(f"unknown job {request.job!r} (known: {', '.join(JOBS)})")
    if not isinstance(request.options, spec.options):
        raise TypeError(f"job {request.job}: options must be {spec.options.__name__}, got {type(request.options).__name__}")
    return spec.execute(request, progress or no_progress, echo or (lambda line: None))
