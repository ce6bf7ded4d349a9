"""3D-data jobs: :func:`fit_scan` (a triangle scan), :func:`fit_points` (a point cloud) and
:func:`repose` (a fit in a new pose or shape)."""

from __future__ import annotations

import dataclasses
import os
import pathlib
from typing import Any

from humanfield.errors import InputError
from humanfield.jobs.common import Echo, Progress, no_progress, pose_prior
from humanfield.jobs.options import FitOptions, FitPointsOptions, ReposeOptions


@dataclasses.dataclass
class FitResult:
    """What :func:`fit_scan` / :func:`fit_points` found. ``scan_fit`` holds the arrays
    (:class:`~humanfield.fit.pipeline.ScanFit`: the body fit with its data-to-body frame, the
    residual layer and dressed surface, the report); ``observation`` the input as loaded."""

    scan_fit: Any
    observation: Any
    model: Any
    source: str
    kind: str  # "scan" or "points"

    @property
    def params(self):
        """The fitted :class:`~humanfield.body.BodyParams` (the body world: metres, Z up)."""
        return self.scan_fit.fit.params

    @property
    def to_body(self):
        """The :class:`~humanfield.geometry.transform.Similarity` from the input's frame and
        units to the body world."""
        return self.scan_fit.fit.to_body

    @property
    def dressed(self):
        """The dressed residual surface (a Mesh in the body world), or None."""
        return self.scan_fit.dressed

    @property
    def report(self) -> dict:
        return self.scan_fit.report

    def body_mesh(self, frame: str = "data"):
        """The fitted body as a Mesh in the input's frame and units ("data") or the body world."""
        import torch

        from humanfield.io import body_mesh

        with torch.no_grad():
            out = self.model(self.params)
        bm = body_mesh(out, 0)
        if frame == "data":
            bm.vertices = self.to_body.inverse().apply(bm.vertices.double()).float()
        return bm

    def write(self, out: str | os.PathLike) -> list[str]:
        """``params.json``, ``body.ply`` (input frame), ``body.glb`` (rigged, body world),
        ``dressed.ply``/``.glb`` and ``residual.safetensors`` with a dressed layer,
        ``preview.png`` and ``report.json``, all at once. Returns the file names."""
        from humanfield.fields import MeshField
        from humanfield.geometry.mesh import Mesh
        from humanfield.io import atomic_dir, save_image, save_json, save_mesh
        from humanfield.io.gltf import write_rigged_body

        fit, model, obs = self.scan_fit, self.model, self.observation
        to_data = fit.fit.to_body.inverse()
        with atomic_dir(out) as tmp:
            fit.fit.params.save_json(tmp / "params.json", joint_names=model.joint_names, shape_names=model.shape_names)
            save_mesh(self.body_mesh("data"), tmp / "body.ply")
            write_rigged_body(tmp / "body.glb", model, fit.fit.params)  # rigged, in the body world (metres, glTF's Y up)
            if fit.dressed is not None:
                save_mesh(Mesh(to_data.apply(fit.dressed.vertices.double()).float(), fit.dressed.faces), tmp / "dressed.ply")
                write_rigged_body(tmp / "dressed.glb", model, fit.fit.params, dressed=fit.dressed, body=False)
                fit.mlp.save(tmp / "residual.safetensors")
            frame = fit.fit.to_body
            data_field = MeshField(frame.apply(obs.mesh.vertices.double()).float(), obs.mesh.faces) if obs.mesh is not None else None
            pts = None if obs.mesh is not None else frame.apply(obs.points.double())
            save_image(_preview(fit, data_field, pts), tmp / "preview.png")
            report = dict(fit.report)
            report["input"] = self.source
            report["kind"] = self.kind
            report["units_note"] = ("metrics in metres in the body world; body.ply and dressed.ply in the input's frame and units; "
                                    "body.glb and dressed.glb rigged, in the body world (metres, glTF's Y up)")
            save_json(report, tmp / "report.json")
            names = sorted(p.name for p in tmp.iterdir())
        return names

    def summary(self, out: str) -> list[str]:
        r = self.report
        s = r["seconds"]["total"]
        m = r["body_vs_data"]
        extra = f", dressed P2S {1000 * r['dressed_vs_data']['p2s_m']:.1f} mm" if self.dressed is not None else ""
        lines = [f"wrote {out}/: body P2S {1000 * m['p2s_m']:.1f} mm{extra}; frame {r['frame']}; {s:.0f} s"]
        if not r["converged"]:
            lines.append(f"warning: the fit did not converge: {r['failure']} (report.json says converged: false)")
        return lines


def _preview(fit, data_field, points=None, size: int = 384):
    """Front views side by side: the data (scan, or the cloud's points as dots), the fitted
    body, and the dressed surface when there is one."""
    from humanfield.fields import MeshField
    from humanfield.render import render
    from humanfield.render.images import points_picture, shaded_picture, strip
    from humanfield.render.views import view_cameras

    body = MeshField(fit.fit.vertices, fit.fit.faces)
    cam = view_cameras(body, 0.0, width=size, margin=0.12)
    panels = []
    if data_field is not None:
        panels.append(shaded_picture(render(data_field, cam, with_semantics=False), colour=(199, 180, 160)))
    if points is not None:
        panels.append(points_picture(cam, points))
    panels.append(shaded_picture(render(body, cam, with_semantics=False)))
    if fit.dressed is not None:
        dressed = MeshField(fit.dressed.vertices.float(), fit.dressed.faces)
        panels.append(shaded_picture(render(dressed, cam, with_semantics=False), colour=(170, 190, 170)))
    return strip(panels, gap=8)


def sensor_position(o: FitPointsOptions, obs, partial: bool, echo: Echo | None = None) -> tuple[float, float, float] | None:
    """The sensor position of a single view: ``o.viewpoint``, else the file's, else estimated
    from the cloud (``use_viewpoint=False``: none). Says where it came from in the
    observation's notes; an estimate is also told to ``echo``."""
    if not partial or not o.use_viewpoint:
        return None
    if o.viewpoint:
        obs.notes.append("sensor position from --viewpoint")
        return tuple(float(x) for x in o.viewpoint)
    if obs.viewpoint is not None:
        return tuple(float(x) for x in obs.viewpoint)
    from humanfield.observe.viewpoint import estimate_viewpoint

    est = estimate_viewpoint(obs.points)
    obs.notes.append(est.describe() + "; give --viewpoint X Y Z if you know it")
    if echo is not None:
        echo(est.describe())
    return tuple(float(x) for x in est.position)


def _fit(path, o: FitOptions, points_mode: bool, progress: Progress | None, echo: Echo | None) -> FitResult:
    from humanfield.body import load_body_model
    from humanfield.fields.residual import ResidualTrainConfig
    from humanfield.fit import FitConfig
    from humanfield.fit.pipeline import fit_observation
    from humanfield.observe import load_observation

    obs = load_observation(path, as_points=points_mode)
    if not points_mode and obs.mesh is None:
        raise InputError(f"{path}: has no triangles; use `humanfield fit-points` for point clouds")
    model = load_body_model("anny-local" if o.shape_space == "local" else "anny")
    partial = points_mode and not getattr(o, "complete", False)
    viewpoint = sensor_position(o, obs, partial, echo) if points_mode else None
    config = FitConfig(
        partial=partial,
        robust_scale=0.03 if points_mode else None,
        units=o.units,
        up=o.up,
        clothing=o.clothing,
        viewpoint=viewpoint,
        retries=max(0, o.retries),
        iters_pose=int(150 * o.effort),
        iters_full=int(100 * o.effort),
        seed=o.seed,
        body_field=o.body_field,
        start=o.start,
    )
    rconf = ResidualTrainConfig(steps=int(1500 * o.effort), seed=o.seed)
    fit = fit_observation(model, obs, config, residual=o.residual, residual_config=rconf, resolution=o.resolution,
                          progress=progress or no_progress, pose_prior=pose_prior(o.pose_prior, model))  # fmt: skip
    return FitResult(fit, obs, model, str(path), "points" if points_mode else "scan")


def fit_scan(scan, options: FitOptions | None = None, *, progress: Progress | None = None, **overrides) -> FitResult:
    """The body fitted to a scan (a triangle mesh file: PLY, OBJ, STL, OFF, GLB) in any frame
    and units (guessed, or ``units`` / ``up``), plus a dressed residual surface. Raises
    :class:`~humanfield.errors.InputError` for input it refuses."""
    o = dataclasses.replace(options or FitOptions(), **overrides)
    return _fit(scan, o, False, progress, None)


def fit_points(cloud, options: FitPointsOptions | None = None, *, progress: Progress | None = None, echo: Echo | None = None,
               **overrides) -> FitResult:  # fmt: skip
    """The body fitted to a point cloud (PLY, PCD, XYZ/TXT, NPY, NPZ): one view by default (its
    sensor position from ``viewpoint``, the file, or estimated: ``echo`` hears the estimate),
    or ``complete=True``. Raises :class:`~humanfield.errors.InputError`."""
    o = options or FitPointsOptions()
    if not isinstance(o, FitPointsOptions):  # plain FitOptions: a cloud with the defaults of the rest
        o = FitPointsOptions(**dataclasses.asdict(o))
    o = dataclasses.replace(o, **overrides)
    return _fit(cloud, o, True, progress, echo)


# ---------------------------------------------------------------------- repose
@dataclasses.dataclass
class ReposeResult:
    """The reposed surface (``mesh``: a Mesh in the ``frame`` asked for) and what was changed."""

    mesh: Any
    what: str  # "new pose and shape" or "new shape"
    frame: str
    has_residual: bool

    def write(self, out: str | os.PathLike) -> None:
        """The mesh file ``out`` (.ply, .obj or .glb)."""
        from humanfield.io import save_mesh

        save_mesh(self.mesh, out)

    def summary(self, out: str) -> str:
        return (f"wrote {out}: {self.mesh.num_vertices} vertices ({self.what}, {self.frame} frame"
                f"{'' if self.has_residual else '; body only: the fit has no residual layer'})")


def repose(fit_dir, options: ReposeOptions | None = None, *, progress: Progress | None = None, **overrides) -> ReposeResult:
    """A fit-scan / fit-points result folder in a new pose and shape (``params``) or new
    phenotypes (``shape``, pose kept): the body and its residual layer moved together."""
    import json

    import torch

    from humanfield.body import BodyParams, load_body_model
    from humanfield.extract import extract_mesh
    from humanfield.fields import MeshField
    from humanfield.fields.residual import ResidualField, ResidualMLP
    from humanfield.geometry.mesh import Mesh
    from humanfield.geometry.transform import Similarity

    o = dataclasses.replace(options or ReposeOptions(), **overrides)
    d = pathlib.Path(fit_dir)
    for name in ("params.json", "report.json"):
        if not (d / name).is_file():
            raise InputError(f"{d}: no {name} (make the directory with fit-scan or fit-points)")
    if not o.params and not o.shape:
        raise InputError("give --params NEW.json (a new pose and shape) or --shape (new phenotypes)")
    base = BodyParams.load_json(d / "params.json")
    model = load_body_model(base.model)
    if o.params:
        new = BodyParams.load_json(o.params)
        model.check_params(new)
        new = new[0] if new.batch_size > 1 else new
    else:
        new = base
    if o.shape:
        shape = new.shape.clone()
        values = o.shape
        if isinstance(values, str):
            text = pathlib.Path(values).read_text() if pathlib.Path(values).is_file() else values
            try:
                values = json.loads(text)
            except json.JSONDecodeError as exc:
                raise InputError(f"--shape: not JSON ({exc}); e.g. '{{\"weight\": 0.8}}'") from None
        if "shape" in values and isinstance(values["shape"], dict):
            values = values["shape"]
        for k, v in values.items():
            if k not in model.shape_names:
                raise InputError(f"--shape: unknown phenotype {k!r} (known: {', '.join(model.shape_names)})")
            shape[0, model.shape_names.index(k)] = float(v)
        new = BodyParams(new.global_orient, new.body_pose, new.transl, shape, new.model)
    with torch.no_grad():
        out = model(new)
    # A fit without a residual layer (not converged, or its surface was dropped as farther
    # from the data than the body) reposes the body alone.
    has_residual = (d / "residual.safetensors").is_file()
    if has_residual:
        field = ResidualField(MeshField.from_body(out), ResidualMLP.load(d / "residual.safetensors"))
        mesh = extract_mesh(field, o.resolution, progress=progress or no_progress).mesh
    else:
        from humanfield.io import body_mesh

        mesh = body_mesh(out, 0)
    if o.frame == "data":
        to_data = Similarity.from_dict(json.loads((d / "report.json").read_text())["to_body"]).inverse()
        mesh = Mesh(to_data.apply(mesh.vertices.double()).float(), mesh.faces, colors=mesh.colors)
    return ReposeResult(mesh, "new pose and shape" if o.params else "new shape", o.frame, has_residual)
