"""Body jobs: :func:`sample` (random plausible bodies), :func:`mesh` (a body's field meshed),
:func:`render` (a body or mesh to an image), :func:`synthetic_scan` (a scan with known truth)."""

from __future__ import annotations

import dataclasses
import os
import time
from typing import Any

from humanfield.errors import InputError
from humanfield.jobs.common import Progress, body_field, field_of_params_file, load_camera, no_progress, numbered, pose_prior
from humanfield.jobs.options import MeshOptions, RenderOptions, SampleOptions, SyntheticScanOptions


# ---------------------------------------------------------------------- sample
@dataclasses.dataclass
class SampleResult:
    """``params`` (BodyParams, batch ``count``) and their ``output`` (BodyOutput)."""

    params: Any
    output: Any
    model: Any
    options: SampleOptions

    def write(self, out: str | os.PathLike) -> list[str]:
        """One mesh per body (``out``, or ``out``'s stem + ``_000``, ``_001``, ... when several),
        and the parameters JSON when ``params_out`` is set. Returns the paths written."""
        from humanfield.io import body_mesh, save_json, save_mesh

        count = self.params.batch_size
        outs = []
        for i in range(count):
            path = str(out) if count == 1 else numbered(str(out), i)
            save_mesh(body_mesh(self.output, i), path)
            outs.append(path)
        if self.options.params_out:
            save_json(self.params.to_dict(joint_names=self.model.joint_names, shape_names=self.model.shape_names), self.options.params_out)
        return outs

    def summary(self, written: list[str]) -> str:
        po = self.options.params_out
        return f"wrote {', '.join(written)}" + (f" and {po}" if po else "")


def sample(options: SampleOptions | None = None, **overrides) -> SampleResult:
    """Plausible random bodies: real CMU poses on population shapes by default."""
    import torch

    from humanfield.body import SamplerConfig, load_body_model, sample_bodies

    o = dataclasses.replace(options or SampleOptions(), **overrides)
    if o.count < 1:
        raise InputError("--count must be at least 1")
    model = load_body_model()
    shapes = o.shapes if o.shapes is not None else ("sampler" if o.poses == "uniform" else "population")
    if o.poses == "uniform" and shapes == "sampler":
        # The hand-set sampler alone (the distribution of the project's earlier benchmarks).
        config = SamplerConfig(adult_fraction=o.adult_fraction, pose_scale=o.pose_scale, yaw_range=o.yaw_range)
        params = sample_bodies(model, o.count, seed=o.seed, config=config)
    else:
        from humanfield.data.poses import sample_people

        prior = pose_prior("learned", model) if o.poses == "prior" else None
        split = None if o.split == "all" else o.split
        params = sample_people(model, o.count, seed=o.seed, poses=o.poses, shapes=shapes, split=split,
                               yaw_range=o.yaw_range, prior=prior, pose_scale=o.pose_scale)  # fmt: skip
    with torch.no_grad():
        output = model(params)
    return SampleResult(params, output, model, o)


# ---------------------------------------------------------------------- mesh
@dataclasses.dataclass
class MeshResult:
    """``mesh`` (a Mesh, metres) and ``stats`` (vertices, faces, watertight, field queries,
    seconds, method, resolution) of one extraction."""

    mesh: Any
    stats: dict
    field: str
    started: float

    def write(self, out: str | os.PathLike, report: str | None = None) -> None:
        """The mesh file ``out`` (.ply, .obj, .glb); ``report``: the figures as JSON."""
        from humanfield.io import save_json, save_mesh

        save_mesh(self.mesh, out)
        if report:
            figures = dict(self.stats)
            figures["field"] = self.field
            figures["total_seconds"] = time.perf_counter() - self.started
            save_json(figures, report)

    def summary(self, out: str) -> str:
        s = self.stats
        return (f"wrote {out}: {s['vertices']} vertices, {s['faces']} faces, watertight={s['watertight']}, "
                f"{s['field_queries']} field queries, {s['seconds']:.2f} s ({s['method']}, {s['resolution']}^3)")  # fmt: skip


def mesh(params, options: MeshOptions | None = None, *, progress: Progress | None = None, **overrides) -> MeshResult:
    """The surface of one body's implicit field (``params``: a parameters JSON file) at any
    resolution, by octree marching cubes (or the dense reference)."""
    from humanfield.extract import extract_mesh

    o = dataclasses.replace(options or MeshOptions(), **overrides)
    if not 8 <= o.resolution <= 2048:
        raise InputError("--resolution must lie in [8, 2048]")
    t0 = time.perf_counter()
    field = field_of_params_file(o.field, str(params), o.checkpoint)
    res = extract_mesh(field, o.resolution, method="dense" if o.dense else "octree", progress=progress or no_progress)
    return MeshResult(res.mesh, res.stats, o.field, t0)


# ---------------------------------------------------------------------- render
@dataclasses.dataclass
class RenderResult:
    """``image`` ((H, W, 3|4) uint8: one view, or the views side by side) and ``report`` (the
    seconds, the method, the cameras: pixel = K (R x + t))."""

    image: Any
    report: dict
    summary_text: str
    started: float
    seconds: float | None = None  # from the start to the PNG written (set by :meth:`write`)

    def write(self, out: str | os.PathLike, report: str | None = None) -> None:
        """The PNG ``out``; ``report``: the figures and cameras as JSON."""
        from humanfield.io import save_image, save_json

        save_image(self.image, out)
        self.seconds = time.perf_counter() - self.started
        if report:
            save_json({"seconds": self.seconds, **self.report}, report)

    def summary(self, out: str) -> str:
        seconds = self.seconds if self.seconds is not None else time.perf_counter() - self.started
        return f"wrote {out}: {self.summary_text}, {seconds:.2f} s"


def _render_field(o: RenderOptions):
    """The field to render: a body from ``params`` (default: the neutral body) or a mesh file."""
    from humanfield.body import BodyParams, load_body_model
    from humanfield.fields import MeshField

    if o.mesh:
        from humanfield.io import load_mesh

        if o.params:
            raise InputError("give --params or --mesh, not both")
        m = load_mesh(o.mesh)
        vertices = m.vertices
        if o.up == "y":
            from humanfield.geometry.camera import yup_to_zup

            vertices = yup_to_zup(vertices)
        return MeshField(vertices, m.faces)
    model = load_body_model()
    if o.params:
        params = BodyParams.load_json(o.params)
        model = load_body_model(params.model)
        model.check_params(params)
    else:
        params = model.neutral_params()
    if not 0 <= o.index < params.batch_size:
        raise InputError(f"--index {o.index} out of range: the file holds {params.batch_size} bodies")
    if o.mesh is None and o.field != "exact" and o.method == "raycast":
        raise InputError("--method raycast needs the exact field (a learnt field is sphere traced)")
    return body_field(o.field, model, params[o.index], o.checkpoint)


def render(options: RenderOptions | None = None, *, out_name: str = "", progress: Progress | None = None, **overrides) -> RenderResult:
    """A body (``params``; default the neutral body) or any mesh (``mesh``) as an image, by
    sphere tracing its field (or the exact ray cast): named views, a yaw, or a given camera,
    optionally over a photo. ``out_name``: the PNG's name, checked to end in .png when given."""
    import numpy as np

    from humanfield.render import render as render_field
    from humanfield.render.images import downsample, picture, strip
    from humanfield.render.views import VIEWS, view_cameras

    o = dataclasses.replace(options or RenderOptions(), **overrides)
    if not 8 <= o.size <= 8192:
        raise InputError("--size must lie in [8, 8192]")
    if not 1 <= o.supersample <= 4:
        raise InputError("--supersample must lie in [1, 4]")
    if not 1.0 <= o.fov <= 150.0:
        raise InputError("--fov must lie in [1, 150] degrees")
    if out_name and not str(out_name).lower().endswith(".png"):
        raise InputError(f"--out must be a .png file, got {out_name}")
    t0 = time.perf_counter()
    field = _render_field(o)
    if o.kind in ("semantics", "parts") and o.mesh:
        raise InputError(f"--kind {o.kind} needs a body (--params); a bare mesh has no semantics")
    if o.yaw is not None:
        yaws, names = [o.yaw], [f"yaw {o.yaw:g}"]
    elif o.view == "turntable":
        yaws, names = [VIEWS["front"], VIEWS["side"], VIEWS["back"]], ["front", "side", "back"]
    else:
        yaws, names = [VIEWS[o.view]], [o.view]
    ss = 1 if o.kind == "silhouette" else o.supersample
    photo = None
    if o.overlay and not o.camera:
        raise InputError("--overlay needs --camera (the photo's camera: K, R, t, width, height as JSON)")
    if o.camera:
        out_cams = load_camera(o.camera)
        if o.overlay:
            from humanfield.io import load_image

            photo = load_image(o.overlay)
            out_cams = out_cams.resized(photo.shape[1], photo.shape[0])
        names = ["camera"]
        cams = out_cams.resized(out_cams.width * ss, out_cams.height * ss)
    else:
        cams = view_cameras(field, yaws, pitch=o.pitch, fov=o.fov, width=o.size * ss)
        out_cams = cams.resized(o.size, o.size)
    res = render_field(field, cams, method=o.method, with_semantics=o.kind in ("semantics", "parts"), progress=progress or no_progress)
    background = None if o.transparent else (255, 255, 255)
    pics = [downsample(picture(res, o.kind, v, background=background), ss) for v in range(len(names))]
    if photo is not None:
        from humanfield.render.images import overlay

        mask = downsample(np.where(res.hit[0].numpy(), 255, 0).astype(np.uint8), ss) >= 128
        pics = [overlay(photo, pics[0], mask, alpha=o.alpha)]
    image = pics[0] if len(pics) == 1 else strip(pics)
    report = {
        "render_seconds": res.stats["seconds"],
        "method": res.stats["method"],
        "kind": o.kind,
        "views": names,
        "camera": out_cams.to_dict(0),
        "cameras": [dict(out_cams.to_dict(i), view=names[i], panel_x_offset=i * out_cams.width) for i in range(len(names))],
        "hit_pixels": [int(res.hit[i].sum()) // (ss * ss) for i in range(len(names))],
        "supersample": ss,
    }
    text = (f"{o.kind}{' over ' + o.overlay if photo is not None else ''}, {' / '.join(names)}, "
            f"{out_cams.width}x{out_cams.height}, {res.stats['method']}")  # fmt: skip
    return RenderResult(image, report, text, t0)


# ---------------------------------------------------------------------- synthetic scan
@dataclasses.dataclass
class SyntheticScanResult:
    """``scan`` (:class:`~humanfield.data.synthetic.SyntheticScan`: the mesh in its own frame
    and units, the true parameters, the body-to-scan transform)."""

    scan: Any
    model: Any
    kind: str
    truth: str | None

    def write(self, out: str | os.PathLike) -> None:
        from humanfield.io import save_json, save_mesh

        save_mesh(self.scan.mesh, out)
        if self.truth:
            truth = {
                "params": self.scan.params.to_dict(joint_names=self.model.joint_names, shape_names=self.model.shape_names),
                "to_scan": self.scan.to_scan.to_dict(),
                "kind": self.scan.kind,
                "outfit": self.scan.outfit,
            }
            save_json(truth, self.truth)

    def summary(self, out: str) -> str:
        s = self.scan
        return f"wrote {out}: {self.kind} {s.outfit or ''} scan, {s.mesh.num_vertices} vertices, units x{s.to_scan.scale:g}"


def synthetic_scan(options: SyntheticScanOptions | None = None, **overrides) -> SyntheticScanResult:
    """A synthetic scan of a random body with known truth, for trying the fitters."""
    from humanfield.body import load_body_model
    from humanfield.data.synthetic import make_scan

    o = dataclasses.replace(options or SyntheticScanOptions(), **overrides)
    if not 32 <= o.resolution <= 512:
        raise InputError("--resolution must lie in [32, 512]")
    model = load_body_model()
    scan = make_scan(model, o.seed, o.kind, resolution=o.resolution, noise=o.noise, holes=o.holes, frame=o.frame)
    return SyntheticScanResult(scan, model, o.kind, o.truth)
