"""``humanfield``: a thin command line over the library.

Bad input gives a one-line message on stderr and exit status 2, never a traceback, and no
partial output file (writers are atomic).
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import time


class UserError(Exception):
    """A problem with the user's input: reported in one line, exit status 2."""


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


FIELDS = ("exact", "neural")
PRIORS = ("hand", "learned")


def _pose_prior(kind: str, model=None):
    """--pose-prior: None for the hand-set joint ranges (the fitters' default), or the learned
    prior (a VAE trained on CMU motion, shipped)."""
    if kind not in PRIORS:
        raise UserError(f"unknown pose prior {kind!r} (available: {', '.join(PRIORS)})")
    if kind == "hand":
        return None
    from humanfield.body import load_body_model
    from humanfield.models.pose_prior import load_pose_prior

    return load_pose_prior(model or load_body_model())


def _body_field(kind: str, model, params, checkpoint: str | None = None):
    """The field of one body: exact (MeshField of the posed mesh) or neural (imGHUM network)."""
    import torch

    from humanfield.fields import MeshField, NeuralField

    if kind not in FIELDS:
        raise UserError(f"unknown field {kind!r} (available: {', '.join(FIELDS)})")
    with torch.no_grad():
        if kind == "neural":
            return NeuralField(params, model, network=checkpoint)
        if checkpoint:
            raise UserError("--checkpoint applies to --field neural only")
        return MeshField.from_body(model(params))


def _build_field(kind: str, params_path: str, checkpoint: str | None = None):
    from humanfield.body import BodyParams, load_body_model

    params = BodyParams.load_json(params_path)
    model = load_body_model(params.model)
    model.check_params(params)
    if params.batch_size != 1:
        raise UserError(f"{params_path}: holds {params.batch_size} bodies; mesh takes one")
    return _body_field(kind, model, params, checkpoint)


def cmd_sample(args: argparse.Namespace) -> None:
    import torch

    from humanfield.body import SamplerConfig, load_body_model, sample_bodies
    from humanfield.io import body_mesh, save_json, save_mesh

    if args.count < 1:
        raise UserError("--count must be at least 1")
    model = load_body_model()
    if args.shapes is None:
        args.shapes = "sampler" if args.poses == "uniform" else "population"
    if args.poses == "uniform" and args.shapes == "sampler":
        # The hand-set sampler alone (the distribution of the project's earlier benchmarks).
        config = SamplerConfig(adult_fraction=args.adult_fraction, pose_scale=args.pose_scale, yaw_range=args.yaw_range)
        params = sample_bodies(model, args.count, seed=args.seed, config=config)
    else:
        from humanfield.data.poses import sample_people

        prior = _pose_prior("learned", model) if args.poses == "prior" else None
        split = None if args.split == "all" else args.split
        params = sample_people(model, args.count, seed=args.seed, poses=args.poses, shapes=args.shapes, split=split,
                               yaw_range=args.yaw_range, prior=prior, pose_scale=args.pose_scale)  # fmt: skip
    with torch.no_grad():
        out = model(params)
    outs = []
    for i in range(args.count):
        path = args.out if args.count == 1 else _numbered(args.out, i)
        save_mesh(body_mesh(out, i), path)
        outs.append(path)
    if args.params_out:
        save_json(params.to_dict(joint_names=model.joint_names, shape_names=model.shape_names), args.params_out)
    print(f"wrote {', '.join(outs)}" + (f" and {args.params_out}" if args.params_out else ""))


def _numbered(path: str, i: int) -> str:
    import pathlib

    p = pathlib.Path(path)
    return str(p.with_name(f"{p.stem}_{i:03d}{p.suffix}"))


def cmd_mesh(args: argparse.Namespace) -> None:
    from humanfield.extract import extract_mesh
    from humanfield.io import save_json, save_mesh

    if not 8 <= args.resolution <= 2048:
        raise UserError("--resolution must lie in [8, 2048]")
    t0 = time.perf_counter()
    field = _build_field(args.field, args.params, args.checkpoint)
    with _progress() as progress:
        res = extract_mesh(field, args.resolution, method="dense" if args.dense else "octree", progress=progress)
    save_mesh(res.mesh, args.out)
    if args.report:
        report = dict(res.stats)
        report["field"] = args.field
        report["total_seconds"] = time.perf_counter() - t0
        save_json(report, args.report)
    s = res.stats
    print(
        f"wrote {args.out}: {s['vertices']} vertices, {s['faces']} faces, watertight={s['watertight']}, "
        f"{s['field_queries']} field queries, {s['seconds']:.2f} s ({s['method']}, {s['resolution']}^3)"
    )


def _render_field(args: argparse.Namespace):
    """The field to render: a body from --params (default: the neutral body) or a mesh file."""
    from humanfield.body import BodyParams, load_body_model
    from humanfield.fields import MeshField

    if args.mesh:
        from humanfield.io import load_mesh

        if args.params:
            raise UserError("give --params or --mesh, not both")
        mesh = load_mesh(args.mesh)
        vertices = mesh.vertices
        if args.up == "y":
            from humanfield.geometry.camera import yup_to_zup

            vertices = yup_to_zup(vertices)
        return MeshField(vertices, mesh.faces)
    model = load_body_model()
    if args.params:
        params = BodyParams.load_json(args.params)
        model = load_body_model(params.model)
        model.check_params(params)
    else:
        params = model.neutral_params()
    if not 0 <= args.index < params.batch_size:
        raise UserError(f"--index {args.index} out of range: the file holds {params.batch_size} bodies")
    if args.mesh is None and args.field != "exact" and args.method == "raycast":
        raise UserError("--method raycast needs the exact field (a learnt field is sphere traced)")
    return _body_field(args.field, model, params[args.index], args.checkpoint)


def cmd_render(args: argparse.Namespace) -> None:
    import numpy as np

    from humanfield.io import save_image, save_json
    from humanfield.render import render
    from humanfield.render.images import downsample, picture, strip
    from humanfield.render.views import VIEWS, view_cameras

    if not 8 <= args.size <= 8192:
        raise UserError("--size must lie in [8, 8192]")
    if not 1 <= args.supersample <= 4:
        raise UserError("--supersample must lie in [1, 4]")
    if not 1.0 <= args.fov <= 150.0:
        raise UserError("--fov must lie in [1, 150] degrees")
    if not str(args.out).lower().endswith(".png"):
        raise UserError(f"--out must be a .png file, got {args.out}")
    t0 = time.perf_counter()
    field = _render_field(args)
    if args.kind in ("semantics", "parts") and args.mesh:
        raise UserError(f"--kind {args.kind} needs a body (--params); a bare mesh has no semantics")
    if args.yaw is not None:
        yaws, names = [args.yaw], [f"yaw {args.yaw:g}"]
    elif args.view == "turntable":
        yaws, names = [VIEWS["front"], VIEWS["side"], VIEWS["back"]], ["front", "side", "back"]
    else:
        yaws, names = [VIEWS[args.view]], [args.view]
    ss = 1 if args.kind == "silhouette" else args.supersample
    photo = None
    if args.overlay and not args.camera:
        raise UserError("--overlay needs --camera (the photo's camera: K, R, t, width, height as JSON)")
    if args.camera:
        out_cams = _load_camera(args.camera)
        if args.overlay:
            from humanfield.io import load_image

            photo = load_image(args.overlay)
            out_cams = out_cams.resized(photo.shape[1], photo.shape[0])
        names = ["camera"]
        cams = out_cams.resized(out_cams.width * ss, out_cams.height * ss)
    else:
        cams = view_cameras(field, yaws, pitch=args.pitch, fov=args.fov, width=args.size * ss)
        out_cams = cams.resized(args.size, args.size)
    with _progress() as progress:
        res = render(field, cams, method=args.method, with_semantics=args.kind in ("semantics", "parts"), progress=progress)
    background = None if args.transparent else (255, 255, 255)
    pics = [downsample(picture(res, args.kind, v, background=background), ss) for v in range(len(names))]
    if photo is not None:
        from humanfield.render.images import overlay

        mask = downsample(np.where(res.hit[0].numpy(), 255, 0).astype(np.uint8), ss) >= 128
        pics = [overlay(photo, pics[0], mask, alpha=args.alpha)]
    save_image(pics[0] if len(pics) == 1 else strip(pics), args.out)
    seconds = time.perf_counter() - t0
    if args.report:
        report = {
            "seconds": seconds,
            "render_seconds": res.stats["seconds"],
            "method": res.stats["method"],
            "kind": args.kind,
            "views": names,
            "camera": out_cams.to_dict(0),
            "cameras": [dict(out_cams.to_dict(i), view=names[i], panel_x_offset=i * out_cams.width) for i in range(len(names))],
            "hit_pixels": [int(res.hit[i].sum()) // (ss * ss) for i in range(len(names))],
            "supersample": ss,
        }
        save_json(report, args.report)
    print(
        f"wrote {args.out}: {args.kind}{' over ' + args.overlay if photo is not None else ''}, {' / '.join(names)}, "
        f"{out_cams.width}x{out_cams.height}, {res.stats['method']}, {seconds:.2f} s"
    )


def _load_camera(path: str):
    """A camera from JSON: {K, R, t, width, height}, or a report holding one under "camera"."""
    import json
    import pathlib

    from humanfield.geometry.camera import Camera

    try:
        data = json.loads(pathlib.Path(path).read_text())
    except json.JSONDecodeError as exc:
        raise UserError(f"{path}: not JSON ({exc})") from None
    if isinstance(data, dict) and isinstance(data.get("camera"), dict):
        data = data["camera"]
    if not isinstance(data, dict):
        raise UserError(f"{path}: expected a JSON object with K, R, t, width, height")
    return Camera.from_dict(data)


@contextlib.contextmanager
def _output_dir(path: str):
    """A temporary directory next to ``path`` whose files move into ``path`` only on success."""
    import pathlib
    import shutil
    import tempfile

    out = pathlib.Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = pathlib.Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        yield tmp
        out.mkdir(exist_ok=True)
        for f in tmp.iterdir():
            f.replace(out / f.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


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


def _sensor(args: argparse.Namespace, obs, partial: bool) -> tuple[float, float, float] | None:
    """The sensor position of a single view: --viewpoint, else the file's, else estimated from
    the cloud (--no-viewpoint: none). Says where it came from in the observation's notes."""
    if not partial or args.no_viewpoint:
        return None
    if args.viewpoint:
        obs.notes.append("sensor position from --viewpoint")
        return tuple(float(x) for x in args.viewpoint)
    if obs.viewpoint is not None:
        return tuple(float(x) for x in obs.viewpoint)
    from humanfield.observe.viewpoint import estimate_viewpoint

    est = estimate_viewpoint(obs.points)
    obs.notes.append(est.describe() + "; give --viewpoint X Y Z if you know it")
    print(est.describe())
    return tuple(float(x) for x in est.position)


def cmd_fit(args: argparse.Namespace) -> None:
    import torch

    from humanfield.body import load_body_model
    from humanfield.fields import MeshField
    from humanfield.fields.residual import ResidualTrainConfig
    from humanfield.fit import FitConfig
    from humanfield.fit.pipeline import fit_observation
    from humanfield.geometry.mesh import Mesh
    from humanfield.io import body_mesh, save_image, save_json, save_mesh
    from humanfield.observe import load_observation

    points_mode = args.command == "fit-points"
    obs = load_observation(args.input, as_points=points_mode)
    if not points_mode and obs.mesh is None:
        raise UserError(f"{args.input}: has no triangles; use `humanfield fit-points` for point clouds")
    model = load_body_model("anny-local" if args.shape_space == "local" else "anny")
    partial = points_mode and not args.complete
    viewpoint = _sensor(args, obs, partial)
    config = FitConfig(
        partial=partial,
        robust_scale=0.03 if points_mode else None,
        units=args.units,
        up=args.up,
        clothing=args.dressed,
        viewpoint=viewpoint,
        retries=max(0, args.retries),
        iters_pose=int(150 * args.effort),
        iters_full=int(100 * args.effort),
        seed=args.seed,
        body_field=args.body_field,
    )
    rconf = ResidualTrainConfig(steps=int(1500 * args.effort), seed=args.seed)
    with _progress() as progress:
        fit = fit_observation(model, obs, config, residual=not args.no_residual, residual_config=rconf, resolution=args.resolution,
                              progress=progress, pose_prior=_pose_prior(args.pose_prior, model))
    to_data = fit.fit.to_body.inverse()
    with torch.no_grad():
        out = model(fit.fit.params)
    with _output_dir(args.out) as tmp:
        fit.fit.params.save_json(tmp / "params.json", joint_names=model.joint_names, shape_names=model.shape_names)
        bm = body_mesh(out, 0)
        bm.vertices = to_data.apply(bm.vertices.double()).float()
        save_mesh(bm, tmp / "body.ply")
        from humanfield.io.gltf import write_rigged_body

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
        report["input"] = str(args.input)
        report["kind"] = "points" if points_mode else "scan"
        report["units_note"] = ("metrics in metres in the body world; body.ply and dressed.ply in the input's frame and units; "
                                "body.glb and dressed.glb rigged, in the body world (metres, glTF's Y up)")
        save_json(report, tmp / "report.json")
    s = fit.report["seconds"]["total"]
    m = fit.report["body_vs_data"]
    extra = f", dressed P2S {1000 * fit.report['dressed_vs_data']['p2s_m']:.1f} mm" if fit.dressed is not None else ""
    print(f"wrote {args.out}/: body P2S {1000 * m['p2s_m']:.1f} mm{extra}; frame {fit.report['frame']}; {s:.0f} s")
    if not fit.report["converged"]:
        print(f"warning: the fit did not converge: {fit.report['failure']} (report.json says converged: false)")


def cmd_repose(args: argparse.Namespace) -> None:
    import json
    import pathlib

    import torch

    from humanfield.body import BodyParams, load_body_model
    from humanfield.extract import extract_mesh
    from humanfield.fields import MeshField
    from humanfield.fields.residual import ResidualField, ResidualMLP
    from humanfield.geometry.mesh import Mesh
    from humanfield.geometry.transform import Similarity
    from humanfield.io import save_mesh

    d = pathlib.Path(args.dir)
    for name in ("params.json", "report.json"):
        if not (d / name).is_file():
            raise UserError(f"{d}: no {name} (make the directory with fit-scan or fit-points)")
    if not args.params and not args.shape:
        raise UserError("give --params NEW.json (a new pose and shape) or --shape (new phenotypes)")
    base = BodyParams.load_json(d / "params.json")
    model = load_body_model(base.model)
    if args.params:
        new = BodyParams.load_json(args.params)
        model.check_params(new)
        new = new[0] if new.batch_size > 1 else new
    else:
        new = base
    if args.shape:
        shape = new.shape.clone()
        text = pathlib.Path(args.shape).read_text() if pathlib.Path(args.shape).is_file() else args.shape
        try:
            values = json.loads(text)
        except json.JSONDecodeError as exc:
            raise UserError(f"--shape: not JSON ({exc}); e.g. '{{\"weight\": 0.8}}'") from None
        if "shape" in values and isinstance(values["shape"], dict):
            values = values["shape"]
        for k, v in values.items():
            if k not in model.shape_names:
                raise UserError(f"--shape: unknown phenotype {k!r} (known: {', '.join(model.shape_names)})")
            shape[0, model.shape_names.index(k)] = float(v)
        new = BodyParams(new.global_orient, new.body_pose, new.transl, shape, new.model)
    with torch.no_grad():
        out = model(new)
    # A fit without a residual layer (not converged, or its surface was dropped as farther
    # from the data than the body) reposes the body alone.
    has_residual = (d / "residual.safetensors").is_file()
    if has_residual:
        field = ResidualField(MeshField.from_body(out), ResidualMLP.load(d / "residual.safetensors"))
        with _progress() as progress:
            mesh = extract_mesh(field, args.resolution, progress=progress).mesh
    else:
        from humanfield.io import body_mesh

        mesh = body_mesh(out, 0)
    if args.frame == "data":
        to_data = Similarity.from_dict(json.loads((d / "report.json").read_text())["to_body"]).inverse()
        mesh = Mesh(to_data.apply(mesh.vertices.double()).float(), mesh.faces, colors=mesh.colors)
    save_mesh(mesh, args.out)
    what = "new pose and shape" if args.params else "new shape"
    print(f"wrote {args.out}: {mesh.num_vertices} vertices ({what}, {args.frame} frame{'' if has_residual else '; body only: the fit has no residual layer'})")


def cmd_synthetic_scan(args: argparse.Namespace) -> None:
    from humanfield.body import load_body_model
    from humanfield.data.synthetic import make_scan
    from humanfield.io import save_json, save_mesh

    if not 32 <= args.resolution <= 512:
        raise UserError("--resolution must lie in [32, 512]")
    model = load_body_model()
    scan = make_scan(model, args.seed, args.kind, resolution=args.resolution, noise=args.noise, holes=args.holes, frame=args.frame)
    save_mesh(scan.mesh, args.out)
    if args.truth:
        truth = {
            "params": scan.params.to_dict(joint_names=model.joint_names, shape_names=model.shape_names),
            "to_scan": scan.to_scan.to_dict(),
            "kind": scan.kind,
            "outfit": scan.outfit,
        }
        save_json(truth, args.truth)
    print(f"wrote {args.out}: {args.kind} {scan.outfit or ''} scan, {scan.mesh.num_vertices} vertices, units x{scan.to_scan.scale:g}")


def cmd_reconstruct(args: argparse.Namespace) -> None:
    import pathlib

    from humanfield.fit.reconstruct import ReconstructConfig, reconstruct, write_outputs
    from humanfield.observe.photo import NoPersonError, load_photo

    if args.height is not None and not 0.4 <= args.height <= 2.6:
        raise UserError(f"--height {args.height} m is not a person's height (0.4 to 2.6 m)")
    if args.fov is not None and not 1.0 <= args.fov <= 170.0:
        raise UserError(f"--fov {args.fov} must lie between 1 and 170 degrees")
    out = pathlib.Path(args.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} exists and is not a directory")
    if args.init == "regress":
        from humanfield.models.imphmr import default_checkpoint

        ckpt = pathlib.Path(args.checkpoint) if args.checkpoint else default_checkpoint()
        if not ckpt.is_file():
            raise UserError(f"--init regress: no regressor checkpoint at {ckpt} (train one: humanfield train imphmr --out RUN)")
        if args.shape_space != "phenotypes":
            raise UserError("--init regress works with --shape-space phenotypes (the regressor predicts Anny's six phenotypes)")
    if args.detail in ("vol2vol", "full"):
        from humanfield.fit.reconstruct import default_detail_checkpoint

        dck = pathlib.Path(args.detail_checkpoint) if args.detail_checkpoint else default_detail_checkpoint()
        if not dck.is_file():
            raise UserError(f"--detail {args.detail}: no vol2vol checkpoint at {dck} (train one: humanfield train deephuman --out RUN, "
                            "then --detail-checkpoint RUN/model.safetensors)")
        if args.detail == "full":
            from safetensors import safe_open

            try:
                with safe_open(str(dck), framework="pt") as f:
                    trained = "refiner_val" in (f.metadata() or {})
            except Exception as exc:  # not a safetensors file
                raise UserError(f"--detail-checkpoint {dck}: {exc}") from None
            if not trained:
                raise UserError(f"--detail full: {dck} has no trained normal refinement (train one: humanfield train deephuman-normals "
                                f"--from {dck} --out RUN; or use --detail vol2vol)")
    photo = load_photo(args.photo)
    config = ReconstructConfig(fov=args.fov, focal=args.focal, height=args.height, bbox=args.bbox, dressed=not args.no_dressed, hands=not args.no_hands,
                              shape_space=args.shape_space, init=args.init, regressor=args.checkpoint, detail=args.detail,
                              detail_checkpoint=args.detail_checkpoint)
    with _progress() as progress:
        try:
            rec = reconstruct(photo, config=config, progress=progress, pose_prior=_pose_prior(args.pose_prior))
        except NoPersonError as exc:
            raise UserError(f"{args.photo}: {exc}") from None
        progress("write files", 0.0)
        with _output_dir(args.out) as tmp:
            names = write_outputs(rec, tmp)
        progress("write files", 1.0)
    r = rec.report
    iou = r["mask_iou_vs_detector"]
    person = r["person"]
    kp = r["fit"]["keypoint_error_px"]
    extra = f", {person['people_found']} people found, fitted the {person['chosen_by']}" if person["people_found"] > 1 or args.bbox else ""
    dressed = f", dressed {iou['dressed']:.3f}" if iou["dressed"] is not None else ""
    print(
        f"wrote {args.out}/ ({len(names)} files): keypoint error {kp['mean_confident']} px mean, "
        f"mask IoU body {iou['body']:.3f}{dressed}{extra}, {r['seconds']['total']:.1f} s"
    )


def cmd_regress(args: argparse.Namespace) -> None:
    """humanfield regress PHOTO...: the learned regressor alone (ImpHMR), the batch in one pass."""
    import json
    import pathlib
    import time

    from humanfield.body import load_body_model
    from humanfield.fit.photo import photo_camera
    from humanfield.fit.reconstruct import _resize_rgb, render_camera
    from humanfield.io import body_mesh, save_image, save_json, save_mesh
    from humanfield.models.imphmr import IK_STEPS, Regressor, default_checkpoint
    from humanfield.observe.photo import MediapipeDetector, NoPersonError, load_photo, observe_photos

    if args.fov is not None and not 1.0 <= args.fov <= 170.0:
        raise UserError(f"--fov {args.fov} must lie between 1 and 170 degrees")
    out = pathlib.Path(args.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} exists and is not a directory")
    ckpt = pathlib.Path(args.checkpoint) if args.checkpoint else default_checkpoint()
    if not ckpt.is_file():
        raise UserError(f"no regressor checkpoint at {ckpt} (train one: humanfield train imphmr --out RUN)")
    stems = [pathlib.Path(p).stem for p in args.photos]
    if len(set(stems)) != len(stems):
        raise UserError("two photos share a file name; their output folders would collide")
    t0 = time.perf_counter()
    model = load_body_model()
    if args.ik_steps is not None and args.ik_steps < 0:
        raise UserError(f"--ik-steps {args.ik_steps} must be 0 or more")
    reg = Regressor.load(model, ckpt, ik_steps=IK_STEPS if args.ik_steps is None else args.ik_steps)
    t_load = time.perf_counter() - t0
    # --quick: one detector pass per photo (no mirrored second pass, the first person found).
    photos = [load_photo(path) for path in args.photos]
    # Photos are detected on every core, one detector per thread.
    # One photo: its mirrored pass on the second core; several: the cores are the photos'.
    obs = observe_photos(photos, lambda: MediapipeDetector(flip=not args.quick, parallel=len(photos) == 1), max_people=1 if args.quick else 4)
    for path, o in zip(args.photos, obs):
        if isinstance(o, NoPersonError):
            raise UserError(f"{path}: {o}")
    t_detect = [o.seconds for o in obs]
    cams, sources = [], []
    for photo in photos:
        cam, src = photo_camera(photo, args.fov, args.focal)
        cams.append(cam)
        sources.append(src)
    t = time.perf_counter()
    bodies, timing = reg.predict(obs, cams)
    t_regress = time.perf_counter() - t
    import torch

    from humanfield.body.params import BodyParams
    from humanfield.render.images import overlay, shaded_picture
    from humanfield.render.raster import render_mesh

    with torch.no_grad():  # every body in one forward pass
        outputs = model(BodyParams.cat(bodies))
    with _output_dir(args.out) as tmp:
        for i, (photo, body, cam) in enumerate(zip(photos, bodies, cams)):
            d = tmp if len(photos) == 1 else tmp / stems[i]
            d.mkdir(parents=True, exist_ok=True)
            save_json({"body": body.to_dict(), "camera": {**cam.to_dict(), "focal_source": sources[i]}}, d / "params.json")
            save_mesh(body_mesh(outputs, i), d / "body.ply")
            rcam = render_camera(cam)
            res = render_mesh(outputs.vertices[i], outputs.faces, rcam)  # rasterised: no field to build
            save_image(overlay(_resize_rgb(photo.rgb, rcam.width, rcam.height), shaded_picture(res), res.hit[0].numpy()), d / "overlay.png")
            mask = obs[i].mask
            iou = None
            if mask is not None:
                hit = _resize_mask(res.hit[0].numpy(), mask.shape)
                m = mask > 0.5
                iou = float((hit & m).sum() / max((hit | m).sum(), 1))
            report = {
                "checkpoint": {"path": str(ckpt), "step": reg.meta.get("step")},
                "seconds": {"load_model": round(t_load, 3), "detect": round(t_detect[i], 3), "regress_batch": round(t_regress, 3)},
                "network_ms_batch": round(timing["network_ms"], 2), "ik_ms_batch": round(timing["ik_ms"], 2), "ik_steps": reg.ik_steps,
                "photos_in_batch": len(photos),
                "mask_iou_vs_detector": None if iou is None else round(iou, 4),
                "person": obs[i].report(),
            }  # fmt: skip
            save_json(json.loads(json.dumps(report, default=float)), d / "report.json")
    total = time.perf_counter() - t0
    print(f"wrote {args.out}/: {len(photos)} photo{'s' if len(photos) > 1 else ''}, network {timing['network_ms']:.1f} ms and inverse kinematics "
          f"{timing['ik_ms']:.0f} ms for the batch, {total:.1f} s in all")


def _resize_mask(hit, shape):
    import numpy as np
    from PIL import Image

    if hit.shape == tuple(shape):
        return hit
    return np.asarray(Image.fromarray(hit.astype(np.uint8) * 255).resize((shape[1], shape[0]), Image.NEAREST)) > 127


def _shape_arg(text: str | None, model):
    """--shape: a JSON object of phenotypes ({"height": 0.8}) or a list of S values; None: mean."""
    import json

    import torch

    shape = torch.full((model.num_shape,), 0.5)
    if not text:
        return shape
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise UserError(f"--shape is not JSON ({exc})") from None
    if isinstance(value, dict):
        for k, v in value.items():
            if k not in model.shape_names:
                raise UserError(f"--shape: unknown phenotype {k!r} (known: {', '.join(model.shape_names)})")
            shape[model.shape_names.index(k)] = float(v)
    elif isinstance(value, list) and len(value) == model.num_shape:
        shape = torch.tensor([float(v) for v in value])
    else:
        raise UserError(f"--shape must be an object of phenotypes or a list of {model.num_shape} numbers")
    if (shape < 0).any() or (shape > 1).any():
        raise UserError("--shape: phenotypes must lie in [0, 1]")
    return shape


def cmd_mocap(args: argparse.Namespace) -> None:
    import numpy as np

    from humanfield.body import load_body_model
    from humanfield.data import mocap
    from humanfield.io import atomic_path, save_image

    if args.action == "import":
        if not args.out.endswith(".npz"):
            raise UserError("--out must be an .npz file")
        clip = mocap.parse_bvh(args.input)
        if args.fps is not None:
            if args.fps <= 0:
                raise UserError("--fps must be positive")
            step = max(1, int(round(clip.fps / args.fps)))
            clip = clip.subsample(step)
        model = load_body_model()
        motion = mocap.retarget(clip, model, shape=_shape_arg(args.shape, model))
        with atomic_path(args.out) as tmp:
            mocap.save_motion(motion, tmp)
        print(f"wrote {args.out}: {clip.num_frames} frames at {motion.fps:g} fps, {len(motion.driven)} joints driven")
    else:
        model = load_body_model()
        motion = mocap.load_motion(args.input, model)
        frames = args.frames if args.frames else args.count
        pic = mocap.preview_strip(model, motion.params, frames, size=args.size)
        save_image(pic, args.out)
        print(f"wrote {args.out}: {np.asarray(pic).shape[1]} x {np.asarray(pic).shape[0]} px")


def cmd_train(args: argparse.Namespace) -> None:
    """humanfield train imghum: train (or resume) the network; data are generated when missing."""
    import pathlib

    import torch

    from humanfield.body import load_body_model
    from humanfield.models.train import RunConfig, train
    from humanfield.paths import cache_dir

    if args.what == "pose-prior":
        return _train_pose_prior(args)
    if args.what == "imphmr":
        return _train_imphmr(args)
    if args.what == "deephuman":
        return _train_deephuman(args)
    if args.what == "deephuman-normals":
        return _train_deephuman_normals(args)
    if args.what != "imghum":
        raise UserError(f"unknown model {args.what!r} (available: imghum, pose-prior, imphmr, deephuman, deephuman-normals)")
    run = RunConfig.load(args.config) if args.config else RunConfig()
    if args.threads:
        torch.set_num_threads(args.threads)
    data_dir = pathlib.Path(args.data) if args.data else cache_dir() / "imghum_data"
    with _training_progress("count") as bar:
        data_task = bar.add_task("training data", total=run.data.shards, terms="")
        stop = min(args.iterations or run.train.iterations, run.train.iterations)
        train_task = bar.add_task("training", total=stop, terms="")

        def on_data(stage: str, fraction: float) -> None:
            bar.update(data_task, completed=round(fraction * run.data.shards))

        def on_log(rec: dict) -> None:
            terms = " ".join(f"{k} {rec[k]:.4f}" for k in ("o1", "o2", "e", "l", "s", "d"))
            bar.update(train_task, completed=rec["step"], terms=terms)

        path = train(
            load_body_model(), run, args.out, data_dir, device=args.device, iterations=args.iterations,
            max_seconds=args.max_minutes * 60 if args.max_minutes else None, on_log=on_log, on_data=on_data,
            snapshot_every=args.snapshot_every,
        )
    print(f"wrote {path} (resumable state in {pathlib.Path(args.out) / 'last.safetensors'})")


def _train_imphmr(args: argparse.Namespace) -> None:
    """humanfield train imphmr: the regressor on the engine's synthetic people (resumable)."""
    import json
    import pathlib

    import torch

    from humanfield.body import load_body_model
    from humanfield.models.imphmr_train import ImpHMRRun, train
    from humanfield.paths import cache_dir

    run = ImpHMRRun()
    if args.config:
        try:
            run = ImpHMRRun.from_dict(json.loads(pathlib.Path(args.config).read_text()))
        except (OSError, json.JSONDecodeError, TypeError, ValueError) as exc:
            raise UserError(f"--config {args.config}: {exc}") from None
    if args.threads:
        torch.set_num_threads(args.threads)
    data_dir = pathlib.Path(args.data) if args.data else cache_dir() / "imphmr_data"
    with _training_progress("percent") as bar:
        data_task = bar.add_task("training data", total=1.0, terms="")
        stop = min(args.iterations or run.train.iterations, run.train.iterations)
        train_task = bar.add_task("training", total=stop, terms="") if stop else None  # none: a run of the lifting path alone

        lift_task = None

        def on_log(rec: dict) -> None:
            nonlocal lift_task
            if "lift_step" in rec:  # the lifting path trained alone first
                if lift_task is None:
                    lift_task = bar.add_task("lifting path", total=run.train.lift_pretrain, terms="")
                val = f" val {rec['lift_val']:.4f}" if "lift_val" in rec else ""
                bar.update(lift_task, completed=rec["lift_step"], terms=f"lift {rec['lift']:.4f}{val}")
                return
            terms = " ".join(f"{k} {rec[k]:.4f}" for k in ("kp2d", "kp3d", "pose", "shape", "silhouette", "unseen", "lift"))
            if train_task is not None:
                bar.update(train_task, completed=rec["step"], terms=terms)

        path = train(
            load_body_model(), run, args.out, data_dir, iterations=args.iterations, max_seconds=args.max_minutes * 60 if args.max_minutes else None,
            on_log=on_log, on_data=lambda stage, f: bar.update(data_task, completed=f, description=stage),
        )
    last = pathlib.Path(args.out) / "last.safetensors"
    print(f"wrote {path}" + (f" (resumable state in {last})" if last.is_file() else " (a run of the lifting path alone: nothing to resume)"))


def _train_deephuman(args: argparse.Namespace) -> None:
    """humanfield train deephuman: vol2vol on the engine's dressed people (resumable)."""
    import dataclasses
    import json
    import pathlib

    import torch

    from humanfield.body import load_body_model
    from humanfield.models.deephuman_train import Vol2VolRun, train
    from humanfield.paths import cache_dir

    run = Vol2VolRun()
    if args.config:
        try:
            run = Vol2VolRun.from_dict(json.loads(pathlib.Path(args.config).read_text()))
        except (OSError, json.JSONDecodeError, TypeError, ValueError) as exc:
            raise UserError(f"--config {args.config}: {exc}") from None
    if args.iterations:
        run = dataclasses.replace(run, train=dataclasses.replace(run.train, steps=min(args.iterations, run.train.steps)))
    if args.threads:
        torch.set_num_threads(args.threads)
    data_dir = pathlib.Path(args.data) if args.data else cache_dir() / "deephuman_data"
    with _training_progress("percent") as bar:
        data_task = bar.add_task("training data", total=1.0, terms="")
        train_task = bar.add_task("training", total=run.train.steps, terms="")

        def on_log(rec: dict) -> None:
            bar.update(train_task, completed=rec["step"], terms=" ".join(f"{k} {rec[k]:.4f}" for k in ("occupancy", "front", "side")))

        path = train(
            load_body_model(), run, args.out, data_dir, max_seconds=args.max_minutes * 60 if args.max_minutes else None,
            on_log=on_log, on_data=lambda stage, f: bar.update(data_task, completed=f, description=stage), data_workers=max(1, args.data_workers),
        )
    val = json.loads((pathlib.Path(args.out) / "model.json").read_text())["val"]
    print(f"wrote {path}: held-out IoU (z-shift) {val['iou_zshift']:.3f}, the body estimate's {val['body_iou_zshift']:.3f} "
          f"({val['examples']} examples; resumable state in {pathlib.Path(args.out) / 'last.safetensors'})")


def _train_deephuman_normals(args: argparse.Namespace) -> None:
    """humanfield train deephuman-normals --from VOL2VOL: DeepHuman's normal refinement R on a
    trained, frozen vol2vol (resumable)."""
    import dataclasses
    import json
    import pathlib

    import torch

    from humanfield.body import load_body_model
    from humanfield.models.deephuman_train import RefinerTrainConfig, train_refiner
    from humanfield.paths import cache_dir

    if not args.from_checkpoint:
        raise UserError("train deephuman-normals needs --from VOL2VOL.safetensors (a trained vol2vol: humanfield train deephuman)")
    if not pathlib.Path(args.from_checkpoint).is_file():
        raise UserError(f"--from {args.from_checkpoint}: no such file")
    cfg = RefinerTrainConfig()
    if args.config:
        try:
            cfg = dataclasses.replace(cfg, **json.loads(pathlib.Path(args.config).read_text()).get("train", {}))
        except (OSError, json.JSONDecodeError, TypeError, ValueError) as exc:
            raise UserError(f"--config {args.config}: {exc}") from None
    if args.iterations:
        cfg = dataclasses.replace(cfg, steps=min(args.iterations, cfg.steps))
    if args.threads:
        torch.set_num_threads(args.threads)
    data_dir = pathlib.Path(args.data) if args.data else cache_dir() / "deephuman_data"
    with _training_progress("percent") as bar:
        data_task = bar.add_task("training data", total=1.0, terms="")
        train_task = bar.add_task("training", total=cfg.steps, terms="")
        path = train_refiner(
            load_body_model(), args.from_checkpoint, cfg, args.out, data_dir, max_seconds=args.max_minutes * 60 if args.max_minutes else None,
            on_log=lambda rec: bar.update(train_task, completed=rec["step"], terms=f"normal {rec['normal']:.4f}"),
            on_data=lambda stage, f: bar.update(data_task, completed=f, description=stage),
        )
    val = json.loads((pathlib.Path(args.out) / "model.json").read_text())["refiner_val"]
    print(f"wrote {path}: held-out normal error {val['refined_deg']:.1f} degrees with the refinement, {val['coarse_deg']:.1f} without "
          f"({val['examples']} examples)")


def _train_pose_prior(args: argparse.Namespace) -> None:
    """humanfield train pose-prior: the VAE on the pose set's training subjects."""
    import dataclasses
    import json

    import torch

    from humanfield.body import load_body_model
    from humanfield.models.pose_prior import PosePriorConfig, train_pose_prior

    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = PosePriorConfig()
    if args.config:
        try:
            cfg = dataclasses.replace(cfg, **json.loads(open(args.config).read()))
        except (OSError, json.JSONDecodeError, TypeError) as exc:
            raise UserError(f"--config {args.config}: {exc}") from None
    if args.iterations:
        cfg = dataclasses.replace(cfg, iterations=args.iterations)
    with _training_progress("count") as bar:
        task = bar.add_task("pose prior", total=cfg.iterations, terms="")
        meta = train_pose_prior(
            load_body_model(), args.out, cfg, max_minutes=args.max_minutes,
            progress=lambda step, r: bar.update(task, completed=step, terms=f"rec {r['rec']:.3f} kl {r['kl']:.2f} val_rec {r['val_rec']:.3f}"),
        )
    print(f"wrote {args.out}/pose_prior.safetensors: {meta['steps']} steps, {meta['seconds']:.0f} s, sigma {meta['sigma']:.4f}")


def cmd_eval(args: argparse.Namespace) -> None:
    """humanfield eval imghum: the network's meshes against the exact bodies of held-out samples."""
    from humanfield.io import save_json
    from humanfield.models.evaluate import evaluate_imghum, summary_lines

    if args.what == "pose-prior":
        from humanfield.body import load_body_model
        from humanfield.models.pose_prior import evaluate_pose_prior, load_pose_prior

        model = load_body_model()
        prior = load_pose_prior(model, args.checkpoint)
        report = {s: evaluate_pose_prior(model, prior, s) for s in ("val", "test")}
        if args.report:
            save_json(report, args.report)
        for s, r in report.items():
            m = r["mpjpe_mm"]
            print(f"{s} subjects ({r['poses']} poses): AUC vs uniform sampler {r['auc_vs_uniform_sampler']:.4f}, "
                  f"encode-decode MPJPE {m['mean']:.1f} mm mean, {m['p95']:.1f} mm p95")
        return
    if args.what == "imphmr":
        return _eval_imphmr(args)
    if args.what != "imghum":
        raise UserError(f"unknown model {args.what!r} (available: imghum, pose-prior, imphmr)")
    if args.bodies < 1:
        raise UserError("--bodies must be at least 1")
    if not 16 <= args.resolution <= 1024:
        raise UserError("--resolution must lie in [16, 1024]")
    with _progress() as progress:
        report = evaluate_imghum(args.checkpoint, bodies=args.bodies, seed=args.seed, resolution=args.resolution, progress=progress)
    if args.report:
        save_json(report, args.report)
    for line in summary_lines(report):
        print(line)


def _eval_imphmr(args: argparse.Namespace) -> None:
    """humanfield eval imphmr: the regressor on the validation shards (held-out mocap subjects)."""
    import json
    import pathlib

    from humanfield.body import load_body_model
    from humanfield.io import save_json
    from humanfield.models.imphmr import default_checkpoint
    from humanfield.models.imphmr_train import BodyHead, evaluate_regressor, load, load_network
    from humanfield.paths import cache_dir

    ckpt = pathlib.Path(args.checkpoint) if args.checkpoint else default_checkpoint()
    if not ckpt.is_file():
        raise UserError(f"no regressor checkpoint at {ckpt}")
    net, meta = load_network(ckpt)
    data = pathlib.Path(args.data) if args.data else cache_dir() / "imphmr_data"
    model = load_body_model()
    paths = sorted(data.glob(f"val-*-{net.cfg.input_size}-*.safetensors"))
    if not paths:
        if args.data:
            raise UserError(f"no validation shards in {data} (humanfield train imphmr makes them)")
        # Make the checkpoint's own validation set (held-out subjects, its data seed + 1).
        from humanfield.models.imphmr_train import ImpHMRRun, generate

        run = ImpHMRRun.from_dict(json.loads(meta["run"])) if "run" in meta else ImpHMRRun()
        print(f"making {run.train.val_examples} validation examples of the held-out subjects in {data} (once)")
        paths = generate(model, data, run.train, net.cfg.input_size, splits=("val",))["val"]
    report = {}
    for flip in (False, True) if args.flip else (False,):
        r = evaluate_regressor(net, BodyHead(model), load(paths), esv_subjects=args.esv_subjects, flip=flip)
        report["flip" if flip else "plain"] = r
        print(f"{'mirror-averaged' if flip else 'plain'}: PA-MPJPE {r['pa_mpjpe_mm']:.1f} mm (median {r['median_pa_mpjpe_mm']:.1f}), "
              f"MPJPE about the hips {r['mpjpe_hips_mm']:.1f} mm, root {r['orient_deg']:.1f} deg, phenotype MAE {r['shape_mae']:.3f} "
              f"(the mean's {r['shape_mae_of_mean']:.3f})" + (f", ESV {r['esv']:.4f}" if "esv" in r else "")
              + (f"; the lifting path's own landmarks {r['lifted_pa_mpjpe_mm']:.1f} mm" if "lifted_pa_mpjpe_mm" in r else "")
              + (f"; the body after inverse kinematics onto them (what `regress` gives) {r['ik_pa_mpjpe_mm']:.1f} mm, about the hips {r['ik_mpjpe_hips_mm']:.1f} mm" if "ik_pa_mpjpe_mm" in r else "")
              + (f"; the body with the feature map hidden {r['view_hidden_pa_mpjpe_mm']:.1f} mm" if "view_hidden_pa_mpjpe_mm" in r else ""))  # fmt: skip
    if args.report:
        save_json({"checkpoint": str(ckpt), "step": meta.get("step"), **report}, args.report)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="humanfield", description="3D humans as signed-distance fields (Anny body model).")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("train", help="train a learned model (imghum: the implicit body network, resumable; pose-prior: the VAE over real poses; imphmr: the image regressor, resumable; deephuman: vol2vol, resumable; deephuman-normals: its normal refinement, resumable)")
    p.add_argument("what", choices=["imghum", "pose-prior", "imphmr", "deephuman", "deephuman-normals"])
    p.add_argument("--from", dest="from_checkpoint", help="deephuman-normals: the trained vol2vol checkpoint whose H stays frozen")
    p.add_argument("--config", help="JSON or TOML with sections model, data, train (default: the built-in defaults)")
    p.add_argument("--out", required=True, help="run directory (checkpoints, log); an existing one is resumed")
    p.add_argument("--data", help="training-data cache (default: $HUMANFIELD_CACHE_DIR/imghum_data)")
    p.add_argument("--device", default="cpu", help="cpu or cuda (under torchrun: one GPU per process)")
    p.add_argument("--iterations", type=int, help="stop after this many steps in total (the schedule keeps the config's length)")
    p.add_argument("--max-minutes", type=float, help="checkpoint and stop after this much wall time")
    p.add_argument("--threads", type=int, help="CPU threads for torch")
    p.add_argument("--data-workers", type=int, default=1, help="deephuman: processes that make the missing training examples (one torch thread each)")
    p.add_argument("--snapshot-every", type=int, help="also keep snapshots/model-STEP.safetensors every N steps (learning curves)")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("eval", help="evaluate a learned model (imghum: IoU, Chamfer, NC, semantics on held-out bodies; pose-prior: AUC and MPJPE on held-out subjects; imphmr: 3D errors on held-out subjects' renders)")
    p.add_argument("what", choices=["imghum", "pose-prior", "imphmr"])
    p.add_argument("--data", help="imphmr: the training-data cache holding the validation shards (default: $HUMANFIELD_CACHE_DIR/imphmr_data)")
    p.add_argument("--flip", action="store_true", help="imphmr: also evaluate the mirror-averaged prediction")
    p.add_argument("--esv-subjects", type=int, default=0, help="imphmr: ESV over the phenotypes from 360 rendered views of this many examples")
    p.add_argument("--checkpoint", help="model.safetensors / pose_prior.safetensors (default: the shipped checkpoint)")
    p.add_argument("--bodies", type=int, default=100)
    p.add_argument("--seed", type=int, default=7, help="sampler seed of the held-out bodies (training uses 100000+)")
    p.add_argument("--resolution", type=int, default=256, help="octree marching-cubes resolution of the network's meshes")
    p.add_argument("--report", help="write the full report (per body, per part) as JSON")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("mocap", help="motion capture: import a BVH clip onto Anny, preview a pose file")
    msub = p.add_subparsers(dest="action", required=True)
    q = msub.add_parser("import", help="retarget a BVH clip (CMU/cgspeed or Anny skeleton) to Anny body parameters per frame")
    q.add_argument("input", help="BVH file")
    q.add_argument("--out", required=True, help=".npz with global_orient (T,3), body_pose (T,J,3), transl (T,3), shape (T,S), fps, joint_names")
    q.add_argument("--fps", type=float, help="keep about this many frames per second (default: all frames)")
    q.add_argument("--shape", help='phenotypes as JSON, e.g. \'{"height": 0.8, "gender": 1}\' (default: the mean body)')
    q.set_defaults(func=cmd_mocap)
    q = msub.add_parser("preview", help="a few frames of a pose file side by side")
    q.add_argument("input", help=".npz from mocap import")
    q.add_argument("--out", required=True, help="PNG to write")
    q.add_argument("--count", type=int, default=6, help="frames spread evenly over the clip")
    q.add_argument("--frames", type=int, nargs="+", help="these frame indices instead")
    q.add_argument("--size", type=int, default=256, help="panel size in pixels")
    q.set_defaults(func=cmd_mocap)

    p = sub.add_parser("reconstruct", help="one photo to a 3D human: body fit, dressed surface, semantic map and volume")
    p.add_argument("photo", help="photo of one person (PNG, JPEG, WebP, TIFF; any size)")
    p.add_argument("--out", required=True, help="directory for params.json, body.ply/.glb, dressed.ply, overlay.png, views.png, "
                   "silhouette.png, keypoints_2d.json, semantic_map.png, semantic_volume.npz, report.json")
    p.add_argument("--fov", type=float, help="camera field of view across the longer side, degrees (default: EXIF, else 55)")
    p.add_argument("--focal", type=float, help="focal length in pixels (overrides --fov and EXIF)")
    p.add_argument("--height", type=float, help="the person's height in metres (a metric scale cue)")
    p.add_argument("--bbox", type=float, nargs=4, metavar=("U0", "V0", "U1", "V1"), help="box around the person to fit (pixels), when the photo shows several")
    p.add_argument("--no-dressed", action="store_true", help="fit the body only (no dressed surface)")
    p.add_argument("--no-hands", action="store_true", help="do not look for the hands (fingers are left relaxed)")
    p.add_argument("--shape-space", default="phenotypes", choices=["phenotypes", "proportions"],
                   help="proportions: also fit limb lengths, shoulder and hip width, torso length (the anny-proportions model)")
    p.add_argument("--pose-prior", default="hand", choices=PRIORS, help="hand: joint ranges; learned: the VAE trained on real motion (CMU)")
    p.add_argument("--init", default="fit", choices=["fit", "regress"],
                   help="the fit's start: fit (facing and seated starts) or regress (the learned regressor's body, the starts as a fallback)")
    p.add_argument("--checkpoint", help="with --init regress: an ImpHMR model.safetensors (default: the shipped one)")
    p.add_argument("--detail", default="none", choices=["none", "vol2vol", "full"],
                   help="vol2vol: DeepHuman's learned dressed occupancy (detailed.ply, occupancy.npz); full: its visible side moved to agree with the normal refinement")
    p.add_argument("--detail-checkpoint", help="with --detail vol2vol: a vol2vol model.safetensors (humanfield train deephuman)")
    p.set_defaults(func=cmd_reconstruct)

    p = sub.add_parser("regress", help="photos to bodies with the learned regressor alone (ImpHMR; no fitting), in one batch")
    p.add_argument("photos", nargs="+", help="image files (one person each; the largest is taken)")
    p.add_argument("--out", required=True, help="directory for params.json, body.ply, overlay.png, report.json (one folder per photo when several)")
    p.add_argument("--checkpoint", help="an ImpHMR model.safetensors (default: the shipped one)")
    p.add_argument("--quick", action="store_true",
                   help="one detector pass per photo (no mirrored second pass; the most prominent person only): about 4x faster detection, noisier landmarks")
    p.add_argument("--ik-steps", type=int,
                   help="Gauss-Newton iterations of inverse kinematics onto the network's lifted 3D landmarks (default 4; 0: the network's body as it is)")
    p.add_argument("--fov", type=float, help="camera field of view across the longer side (degrees); default EXIF or 55")
    p.add_argument("--focal", type=float, help="focal length in pixels")
    p.set_defaults(func=cmd_regress)

    p = sub.add_parser("sample", help="draw plausible random bodies and write their meshes")
    p.add_argument("--seed", type=int, default=0, help="random seed (same seed, same bodies)")
    p.add_argument("--count", type=int, default=1, help="number of bodies (files get _000, _001, ... suffixes)")
    p.add_argument("--out", required=True, help="mesh file to write (.ply, .obj or .glb), semantic vertex colours")
    p.add_argument("--params-out", help="JSON file for the body parameters")
    p.add_argument("--poses", default="mocap", choices=["mocap", "prior", "uniform"],
                   help="mocap: real poses (CMU clips on Anny); prior: drawn from the learned pose prior; uniform: hand-set joint ranges")
    p.add_argument("--shapes", default=None, choices=["population", "sampler"],
                   help="population: Anny's WHO-calibrated population model (default); sampler: the hand-set phenotype sampler "
                        "(the default with --poses uniform, as before)")
    p.add_argument("--split", default="all", choices=["all", "train", "val", "test"], help="mocap subjects to draw from (the pose set's split)")
    p.add_argument("--adult-fraction", type=float, default=0.75, help="probability of an adult body (--shapes sampler)")
    p.add_argument("--pose-scale", type=float, default=1.0, help="scale of the joint ranges (0 = rest pose; --poses uniform)")
    p.add_argument("--yaw-range", type=float, default=0.0, help="half-range of random yaw, radians")
    p.set_defaults(func=cmd_sample)

    p = sub.add_parser("mesh", help="extract a mesh from a body's implicit field at any resolution")
    p.add_argument("--params", required=True, help="body parameters JSON (from sample or a fit)")
    p.add_argument("--resolution", type=int, default=256, help="cells per axis of the cube grid")
    p.add_argument("--out", required=True, help="mesh file to write (.ply, .obj or .glb)")
    p.add_argument("--field", default="exact", choices=FIELDS, help="exact: the posed body's exact SDF; neural: the imGHUM network")
    p.add_argument("--checkpoint", help="imGHUM network for --field neural (default: the shipped checkpoint)")
    p.add_argument("--dense", action="store_true", help="use the dense reference (full grid + scikit-image)")
    p.add_argument("--report", help="JSON file for figures: resolution, seconds, field_queries, vertices, faces, watertight")
    p.set_defaults(func=cmd_mesh)

    p = sub.add_parser("render", help="render a body (or any mesh) to a PNG by sphere tracing its field")
    p.add_argument("--params", help="body parameters JSON (default: the neutral body)")
    p.add_argument("--mesh", help="render this mesh file instead of a body (normal, depth, silhouette)")
    p.add_argument("--up", default="z", choices=["z", "y"], help="up axis of a --mesh file (y: Y-up data facing +z, e.g. glTF)")
    p.add_argument("--index", type=int, default=0, help="which body of a multi-body parameter file")
    p.add_argument("--field", default="exact", choices=FIELDS, help="exact: the posed body's exact SDF; neural: the imGHUM network")
    p.add_argument("--checkpoint", help="imGHUM network for --field neural (default: the shipped checkpoint)")
    p.add_argument("--out", required=True, help="PNG file to write")
    p.add_argument("--size", type=int, default=512, help="image width and height in pixels (per view)")
    p.add_argument(
        "--kind",
        default="normal",
        choices=["normal", "normalmap", "depth", "semantics", "parts", "silhouette"],
        help="normal: shaded surface; normalmap: normals as RGB; depth; semantics: DeepHuman code as RGB; "
        "parts: body-part colours; silhouette: 255 on the body, 0 elsewhere",
    )
    p.add_argument("--view", default="front", choices=["front", "side", "back", "turntable"], help="named view (turntable: front, side and back in one strip)")
    p.add_argument("--yaw", type=float, help="camera yaw in degrees instead of --view (0 front, 90 the body's left, 180 back)")
    p.add_argument("--pitch", type=float, default=0.0, help="camera pitch in degrees (positive looks down)")
    p.add_argument("--fov", type=float, default=30.0, help="vertical field of view in degrees")
    p.add_argument("--method", default="auto", choices=["auto", "sphere", "raycast"], help="sphere tracing, or the exact ray cast of mesh fields (auto: ray cast when available)")
    p.add_argument("--supersample", type=int, default=1, help="render at N times the size and average (anti-aliasing)")
    p.add_argument("--transparent", action="store_true", help="transparent background (RGBA PNG)")
    p.add_argument("--camera", help="render through this camera (JSON: K, R, t, width, height; e.g. another --report) instead of a named view")
    p.add_argument("--overlay", help="photo to draw the render over (needs --camera; the camera is rescaled to the photo's size)")
    p.add_argument("--alpha", type=float, default=0.6, help="opacity of the render in --overlay")
    p.add_argument("--report", help="JSON file with seconds and the camera (K, R, t, width, height; pixel = K (R x + t))")
    p.set_defaults(func=cmd_render)

    for name, what in (("fit-scan", "a scan (triangle mesh: PLY, OBJ, STL, OFF, GLB)"), ("fit-points", "a point cloud (PLY, XYZ/TXT, NPY, NPZ)")):
        p = sub.add_parser(name, help=f"fit the body to {what} in any frame and units, plus a dressed residual surface")
        p.add_argument("input", help=what)
        p.add_argument("--out", required=True, help="directory for params.json, body.ply, dressed.ply, residual.safetensors, report.json, preview.png")
        p.add_argument("--units", choices=["m", "cm", "mm"], help="the input's units (default: guessed from its size)")
        p.add_argument("--up", help="the input's up axis: x, y, z, -x, -y or -z (default: tried)")
        p.add_argument("--dressed", action="store_true", help="the person wears clothes: keep the body inside them")
        p.add_argument("--no-residual", action="store_true", help="fit the body only (no dressed surface)")
        p.add_argument("--resolution", type=int, default=256, help="marching-cubes resolution of dressed.ply")
        p.add_argument("--effort", type=float, default=1.0, help="scale the optimisation steps (0.3 quick, 2 thorough)")
        p.add_argument("--seed", type=int, default=0, help="random seed of the data subsets")
        p.add_argument("--retries", type=int, default=2, help="further frame hypotheses to try when the fit stays far from the data")
        p.add_argument("--pose-prior", default="hand", choices=PRIORS, help="hand: joint ranges; learned: the VAE trained on real motion (CMU)")
        p.add_argument("--shape-space", default="phenotypes", choices=["phenotypes", "local"],
                       help="phenotypes: Anny's 6; local: also 36 MakeHuman local modifiers (limb lengths and girths, torso, hips, ...)")
        p.add_argument("--body-field", default="exact", choices=FIELDS, help="the body's field in the final data terms: exact (posed mesh) or neural (imGHUM network)")
        if name == "fit-points":
            p.add_argument("--complete", action="store_true", help="the cloud covers the whole body (default: one view, unseen parts unpenalised)")
            p.add_argument("--viewpoint", type=float, nargs=3, metavar=("X", "Y", "Z"),
                           help="sensor position in the cloud's frame (a depth camera's own frame: 0 0 0); tells front from back "
                                "(default: a .pcd file's VIEWPOINT, else estimated from the cloud)")  # fmt: skip
            p.add_argument("--no-viewpoint", action="store_true", help="fit a single view without a sensor position (no free-space term)")
        p.set_defaults(func=cmd_fit, complete=False, viewpoint=None, no_viewpoint=False)

    p = sub.add_parser("synthetic-scan", help="write a synthetic scan of a random body (known truth), for trying the fitters")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--kind", default="naked", choices=["naked", "dressed", "limb"])
    p.add_argument("--out", required=True, help="mesh file to write")
    p.add_argument("--truth", help="JSON file for the true body parameters and the body-to-scan transform")
    p.add_argument("--resolution", type=int, default=160, help="marching-cubes resolution")
    p.add_argument("--noise", type=float, default=0.001, help="vertex noise along the normals (metres)")
    p.add_argument("--holes", type=int, default=0, help="number of holes")
    p.add_argument("--frame", default="random", choices=["random", "body"], help="random units / up axis / yaw / offset, or the body world")
    p.set_defaults(func=cmd_synthetic_scan)

    from humanfield.cli import animate, batch

    animate.add_parser(sub)
    batch.add_parser(sub)

    p = sub.add_parser("repose", help="repose or reshape a dressed fit (a fit-scan / fit-points directory)")
    p.add_argument("dir", help="directory written by fit-scan or fit-points")
    p.add_argument("--params", help="new body parameters JSON (pose and shape)")
    p.add_argument("--shape", help='new phenotypes, JSON or a JSON file, e.g. \'{"weight": 0.8}\' (pose kept)')
    p.add_argument("--out", required=True, help="mesh file to write (.ply, .obj, .glb)")
    p.add_argument("--resolution", type=int, default=256, help="marching-cubes resolution")
    p.add_argument("--frame", choices=["data", "body"], default="data", help="write in the input's frame and units (data) or the body world (metres, Z up)")
    p.set_defaults(func=cmd_repose)
    verbose = dict(action="store_true", default=argparse.SUPPRESS,
                   help="also show what warp, mediapipe and TensorFlow Lite print (hidden by default)")  # fmt: skip
    parser.add_argument("--verbose", **verbose)
    for p in sub.choices.values():
        p.add_argument("--verbose", **verbose)
    return parser


def main(argv: list[str] | None = None) -> int:
    import os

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
    try:
        args.func(args)
    except (UserError, ValueError, FileNotFoundError, PermissionError, IsADirectoryError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        print(f"humanfield {args.command}: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("humanfield: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
