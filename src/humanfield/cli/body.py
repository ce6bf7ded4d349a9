"""Bodies: sample, mesh, render, synthetic-scan."""

from __future__ import annotations

import argparse

from humanfield.cli.common import FIELDS, cmd_job


def request_sample(args: argparse.Namespace):
    from humanfield.jobs import Request, SampleOptions

    o = SampleOptions(seed=args.seed, count=args.count, poses=args.poses, shapes=args.shapes, split=args.split, adult_fraction=args.adult_fraction,
                      pose_scale=args.pose_scale, yaw_range=args.yaw_range, params_out=args.params_out)  # fmt: skip
    return Request("sample", [], args.out, o)


def request_mesh(args: argparse.Namespace):
    from humanfield.jobs import MeshOptions, Request

    o = MeshOptions(resolution=args.resolution, field=args.field, checkpoint=args.checkpoint, dense=args.dense, report=args.report)
    return Request("mesh", [args.params], args.out, o)


def request_render(args: argparse.Namespace):
    from humanfield.jobs import RenderOptions, Request

    o = RenderOptions(params=args.params, mesh=args.mesh, up=args.up, index=args.index, field=args.field, checkpoint=args.checkpoint, size=args.size,
                      kind=args.kind, view=args.view, yaw=args.yaw, pitch=args.pitch, fov=args.fov, method=args.method, supersample=args.supersample,
                      transparent=args.transparent, camera=args.camera, overlay=args.overlay, alpha=args.alpha, report=args.report)  # fmt: skip
    return Request("render", [], args.out, o)


def request_synthetic_scan(args: argparse.Namespace):
    from humanfield.jobs import Request, SyntheticScanOptions

    o = SyntheticScanOptions(seed=args.seed, kind=args.kind, resolution=args.resolution, noise=args.noise, holes=args.holes, frame=args.frame,
                             truth=args.truth)  # fmt: skip
    return Request("synthetic-scan", [], args.out, o)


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
    p.set_defaults(func=cmd_job, request=request_sample)

    p = sub.add_parser("mesh", help="extract a mesh from a body's implicit field at any resolution")
    p.add_argument("--params", required=True, help="body parameters JSON (from sample or a fit)")
    p.add_argument("--resolution", type=int, default=256, help="cells per axis of the cube grid")
    p.add_argument("--out", required=True, help="mesh file to write (.ply, .obj or .glb)")
    p.add_argument("--field", default="exact", choices=FIELDS, help="exact: the posed body's exact SDF; neural: the imGHUM network")
    p.add_argument("--checkpoint", help="imGHUM network for --field neural (default: the shipped checkpoint)")
    p.add_argument("--dense", action="store_true", help="use the dense reference (full grid + scikit-image)")
    p.add_argument("--report", help="JSON file for figures: resolution, seconds, field_queries, vertices, faces, watertight")
    p.set_defaults(func=cmd_job, request=request_mesh)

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
    p.set_defaults(func=cmd_job, request=request_render)

    p = sub.add_parser("synthetic-scan", help="write a synthetic scan of a random body (known truth), for trying the fitters")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--kind", default="naked", choices=["naked", "dressed", "limb"])
    p.add_argument("--out", required=True, help="mesh file to write")
    p.add_argument("--truth", help="JSON file for the true body parameters and the body-to-scan transform")
    p.add_argument("--resolution", type=int, default=160, help="marching-cubes resolution")
    p.add_argument("--noise", type=float, default=0.001, help="vertex noise along the normals (metres)")
    p.add_argument("--holes", type=int, default=0, help="number of holes")
    p.add_argument("--frame", default="random", choices=["random", "body"], help="random units / up axis / yaw / offset, or the body world")
    p.set_defaults(func=cmd_job, request=request_synthetic_scan)
