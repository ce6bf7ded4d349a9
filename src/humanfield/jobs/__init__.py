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

and :func:`sample`, :func:`synthetic_scan`, :func:`mocap_import`, :func:`mocap_preview`.
:class:`Request` and :func:`run` are a job as data, for the CLI, the daemon, the batch
runner and the web app. This module imports nothing heavy: torch and the models load when a
job runs.
"""

from humanfield.errors import HumanfieldError, InputError
from humanfield.jobs.body import MeshResult, RenderResult, SampleResult, SyntheticScanResult, mesh, render, sample, synthetic_scan
from humanfield.jobs.motion import AnimateResult, MocapResult, PreviewResult, animate, mocap_import, mocap_preview
from humanfield.jobs.options import (
    AnimateOptions,
    FitOptions,
    FitPointsOptions,
    MeshOptions,
    MocapImportOptions,
    MocapPreviewOptions,
    ReconstructOptions,
    RegressOptions,
    RenderOptions,
    ReposeOptions,
    SampleOptions,
    SyntheticScanOptions,
)
from humanfield.jobs.photo import PhotoResult, RegressResult, reconstruct, regress
from humanfield.jobs.runner import JOBS, Request, run
from humanfield.jobs.scan import FitResult, ReposeResult, fit_points, fit_scan, repose

__all__ = [
    "HumanfieldError", "InputError", "JOBS", "Request", "run",
    "reconstruct", "regress", "fit_scan", "fit_points", "repose", "animate", "mesh", "render",
    "sample", "synthetic_scan", "mocap_import", "mocap_preview",
    "ReconstructOptions", "RegressOptions", "FitOptions", "FitPointsOptions", "ReposeOptions", "AnimateOptions",
    "MeshOptions", "RenderOptions", "SampleOptions", "SyntheticScanOptions", "MocapImportOptions", "MocapPreviewOptions",
    "PhotoResult", "RegressResult", "FitResult", "ReposeResult", "AnimateResult", "MeshResult", "RenderResult",
    "SampleResult", "SyntheticScanResult", "MocapResult", "PreviewResult",
]  # fmt: skip
