"""humanfield's library layer: one function per job, typed options in, a typed result out.

Every job takes its input (a path, or an object of the layer below), an options dataclass
with the CLI's defaults (its fields may also be given as keywords), and ``progress``, a
``(stage, fraction)`` callback. It returns a result that holds the arrays (parameters, meshes,
images, reports) and can ``write`` its files. Bad input raises
:class:`humanfield.errors.InputError` (the lower rooms' ``ValueError`` and file errors mean the
same); nothing is written then.

===================  ===========================  ====================================
job                  options                      result
===================  ===========================  ====================================
:func:`reconstruct`  :class:`ReconstructOptions`  :class:`PhotoResult` (a folder)
:func:`regress`      :class:`RegressOptions`      :class:`RegressResult` (a folder)
:func:`fit_scan`     :class:`FitOptions`          :class:`FitResult` (a folder)
:func:`fit_points`   :class:`FitPointsOptions`    :class:`FitResult` (a folder)
:func:`repose`       :class:`ReposeOptions`       :class:`ReposeResult` (a mesh file)
:func:`animate`      :class:`AnimateOptions`      :class:`AnimateResult` (a .glb)
:func:`mesh`         :class:`MeshOptions`         :class:`MeshResult` (a mesh file)
:func:`render`       :class:`RenderOptions`       :class:`RenderResult` (a PNG)
===================  ===========================  ====================================

and :func:`sample`, :func:`synthetic_scan`, :func:`mocap_import`, :func:`mocap_preview`,
:func:`evaluate` (the learned models against held-out data).
:class:`Request` and :func:`run` are a job as data, for the CLI, the daemon, the batch
runner and the web app. This module imports nothing heavy: torch and the models load when a
job runs.
"""

import importlib

# Where each public name lives; loaded on first use, so that the CLI (which builds a Request
# before it knows whether the daemon will run it) imports only the options.
_WHERE = {
    "HumanfieldError": "humanfield.errors", "InputError": "humanfield.errors",
    "JOBS": "humanfield.jobs.runner", "Request": "humanfield.jobs.runner", "run": "humanfield.jobs.runner",
    **dict.fromkeys(("reconstruct", "regress", "PhotoResult", "RegressResult"), "humanfield.jobs.photo"),
    **dict.fromkeys(("fit_scan", "fit_points", "repose", "FitResult", "ReposeResult"), "humanfield.jobs.scan"),
    **dict.fromkeys(("mesh", "render", "sample", "synthetic_scan", "MeshResult", "RenderResult", "SampleResult", "SyntheticScanResult"),
                    "humanfield.jobs.body"),
    **dict.fromkeys(("animate", "mocap_import", "mocap_export", "mocap_preview", "AnimateResult", "MocapResult", "ExportResult",
                     "PreviewResult"), "humanfield.jobs.motion"),
    **dict.fromkeys(("ReconstructOptions", "RegressOptions", "FitOptions", "FitPointsOptions", "ReposeOptions", "AnimateOptions",
                     "MeshOptions", "RenderOptions", "SampleOptions", "SyntheticScanOptions", "MocapImportOptions",
                     "MocapExportOptions", "MocapPreviewOptions", "EvalOptions"), "humanfield.jobs.options"),
    **dict.fromkeys(("evaluate", "EvalResult"), "humanfield.jobs.learn"),
}  # fmt: skip


def __getattr__(name: str):
    if name in _WHERE:
        value = getattr(importlib.import_module(_WHERE[name]), name)
        globals()[name] = value  # the next lookup is a plain attribute
        return value
    raise AttributeError(f"module 'humanfield.jobs' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_WHERE))


__all__ = [
    "HumanfieldError", "InputError", "JOBS", "Request", "run",
    "reconstruct", "regress", "fit_scan", "fit_points", "repose", "animate", "mesh", "render",
    "sample", "synthetic_scan", "mocap_import", "mocap_export", "mocap_preview", "evaluate",
    "ReconstructOptions", "RegressOptions", "FitOptions", "FitPointsOptions", "ReposeOptions", "AnimateOptions",
    "MeshOptions", "RenderOptions", "SampleOptions", "SyntheticScanOptions", "MocapImportOptions", "MocapExportOptions", "MocapPreviewOptions",
    "EvalOptions", "PhotoResult", "RegressResult", "FitResult", "ReposeResult", "AnimateResult", "MeshResult", "RenderResult",
    "SampleResult", "SyntheticScanResult", "MocapResult", "ExportResult", "PreviewResult", "EvalResult",
]  # fmt: skip
