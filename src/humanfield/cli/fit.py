"""Fitting to 3D data: fit-scan, fit-points, repose."""

from __future__ import annotations

import argparse

from humanfield.cli.common import UserError, _progress, FIELDS, PRIORS, _pose_prior, _output_dir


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


def add_parsers(sub) -> None:
    """Add this group's commands to the ``humanfield`` subparsers."""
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

    p = sub.add_parser("repose", help="repose or reshape a dressed fit (a fit-scan / fit-points directory)")
    p.add_argument("dir", help="directory written by fit-scan or fit-points")
    p.add_argument("--params", help="new body parameters JSON (pose and shape)")
    p.add_argument("--shape", help='new phenotypes, JSON or a JSON file, e.g. \'{"weight": 0.8}\' (pose kept)')
    p.add_argument("--out", required=True, help="mesh file to write (.ply, .obj, .glb)")
    p.add_argument("--resolution", type=int, default=256, help="marching-cubes resolution")
    p.add_argument("--frame", choices=["data", "body"], default="data", help="write in the input's frame and units (data) or the body world (metres, Z up)")
    p.set_defaults(func=cmd_repose)
