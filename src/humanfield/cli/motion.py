"""Motion capture: mocap import / preview."""

from __future__ import annotations

import argparse

from humanfield.cli.common import cmd_job


def request_mocap(args: argparse.Namespace):
    from humanfield.jobs import MocapImportOptions, MocapPreviewOptions, Request

    if args.action == "import":
        return Request("mocap-import", [args.input], args.out, MocapImportOptions(fps=args.fps, shape=args.shape))
    o = MocapPreviewOptions(count=args.count, frames=args.frames, size=args.size)
    return Request("mocap-preview", [args.input], args.out, o)


def add_parsers(sub) -> None:
    """Add this group's commands to the ``humanfield`` subparsers."""
    p = sub.add_parser("mocap", help="motion capture: import a BVH clip onto Anny, preview a pose file")
    msub = p.add_subparsers(dest="action", required=True)
    q = msub.add_parser("import", help="retarget a BVH clip (CMU/cgspeed or Anny skeleton) to Anny body parameters per frame")
    q.add_argument("input", help="BVH file")
    q.add_argument("--out", required=True, help=".npz with global_orient (T,3), body_pose (T,J,3), transl (T,3), shape (T,S), fps, joint_names")
    q.add_argument("--fps", type=float, help="keep about this many frames per second (default: all frames)")
    q.add_argument("--shape", help='phenotypes as JSON, e.g. \'{"height": 0.8, "gender": 1}\' (default: the mean body)')
    q.set_defaults(func=cmd_job, request=request_mocap)
    q = msub.add_parser("preview", help="a few frames of a pose file side by side")
    q.add_argument("input", help=".npz from mocap import")
    q.add_argument("--out", required=True, help="PNG to write")
    q.add_argument("--count", type=int, default=6, help="frames spread evenly over the clip")
    q.add_argument("--frames", type=int, nargs="+", help="these frame indices instead")
    q.add_argument("--size", type=int, default=256, help="panel size in pixels")
    q.set_defaults(func=cmd_job, request=request_mocap)
