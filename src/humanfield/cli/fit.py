"""Fitting to 3D data: fit-scan, fit-points, repose."""

from __future__ import annotations

import argparse

from humanfield.cli.common import FIELDS, PRIORS, cmd_job


def fit_options(args: argparse.Namespace):
    """fit-scan / fit-points arguments as the job's options."""
    from humanfield.jobs import FitOptions, FitPointsOptions

    common = dict(units=args.units, up=args.up, clothing=args.dressed, residual=not args.no_residual, resolution=args.resolution,
                  effort=args.effort, seed=args.seed, retries=args.retries, pose_prior=args.pose_prior, shape_space=args.shape_space,
                  body_field=args.body_field, start=args.start)  # fmt: skip
    if args.command == "fit-points":
        return FitPointsOptions(**common, complete=args.complete, viewpoint=args.viewpoint, use_viewpoint=not args.no_viewpoint)
    return FitOptions(**common)


def request_fit(args: argparse.Namespace):
    from humanfield.jobs import Request

    return Request(args.command, [args.input], args.out, fit_options(args))


def request_repose(args: argparse.Namespace):
    from humanfield.jobs import ReposeOptions, Request

    o = ReposeOptions(params=args.params, shape=args.shape, resolution=args.resolution, frame=args.frame)
    return Request("repose", [args.dir], args.out, o)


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
        p.add_argument("--pose-prior", default="hand", choices=PRIORS, help="hand: joint ranges (hand-set, widened to real motion's); learned: the VAE trained on real motion (CMU)")
        p.add_argument("--shape-space", default="phenotypes", choices=["phenotypes", "local"],
                       help="phenotypes: Anny's 6; local: also 36 MakeHuman local modifiers (limb lengths and girths, torso, hips, ...)")
        p.add_argument("--body-field", default="exact", choices=FIELDS, help="the body's field in the final data terms: exact (posed mesh) or neural (imGHUM network)")
        p.add_argument("--start", default="learned", choices=["search", "learned"],
                       help="search: the hypotheses and staged search; learned: the scan-start network places the body first "
                            "(per-point parts and correspondences), the search is its fallback (default: learned)")  # fmt: skip
        if name == "fit-points":
            p.add_argument("--complete", action="store_true", help="the cloud covers the whole body (default: one view, unseen parts unpenalised)")
            p.add_argument("--viewpoint", type=float, nargs=3, metavar=("X", "Y", "Z"),
                           help="sensor position in the cloud's frame (a depth camera's own frame: 0 0 0); tells front from back "
                                "(default: a .pcd file's VIEWPOINT, else estimated from the cloud)")  # fmt: skip
            p.add_argument("--no-viewpoint", action="store_true", help="fit a single view without a sensor position (no free-space term)")
        p.set_defaults(func=cmd_job, request=request_fit, complete=False, viewpoint=None, no_viewpoint=False)

    p = sub.add_parser("repose", help="repose or reshape a dressed fit (a fit-scan / fit-points directory)")
    p.add_argument("dir", help="directory written by fit-scan or fit-points")
    p.add_argument("--params", help="new body parameters JSON (pose and shape)")
    p.add_argument("--shape", help='new phenotypes, JSON or a JSON file, e.g. \'{"weight": 0.8}\' (pose kept)')
    p.add_argument("--out", required=True, help="mesh file to write (.ply, .obj, .glb)")
    p.add_argument("--resolution", type=int, default=256, help="marching-cubes resolution")
    p.add_argument("--frame", choices=["data", "body"], default="data", help="write in the input's frame and units (data) or the body world (metres, Z up)")
    p.set_defaults(func=cmd_job, request=request_repose)
