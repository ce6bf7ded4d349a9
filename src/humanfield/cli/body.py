"""Bodies: sample, mesh, render, synthetic-scan."""

from __future__ import annotations

import argparse
import time

from humanfield.cli.common import UserError, _progress, FIELDS, _pose_prior, _body_field, _build_field, _numbered, _load_camera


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


def add_parsers(sub) -> None:
    """Add this group's commands to the ``humanfield`` subparsers."""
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
