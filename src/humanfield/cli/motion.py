"""Motion capture: mocap import / preview."""

from __future__ import annotations

import argparse

from humanfield.cli.common import cmd_job


def request_mocap(args: argparse.Namespace):
    from humanfield.jobs import MocapExportOptions, MocapImportOptions, MocapPreviewOptions, Request

    if args.action == "import":
        return Request("mocap-import", [args.input], args.out, MocapImportOptions(fps=args.fps, shape=args.shape, report=args.report))
    if args.action == "export":
        return Request("mocap-export", [args.input], args.out, MocapExportOptions(fps=args.fps, shape=args.shape))
    o = MocapPreviewOptions(count=args.count, frames=args.frames, size=args.size)
    return Request("mocap-preview", [args.input], args.out, o)


def add_parsers(sub) -> None:
    """Add this group's commands to the ``humanfield`` subparsers."""
    p = sub.add_parser("mocap", help="motion capture: import a clip (BVH, glTF, FBX) onto Anny, export a BVH, preview a pose file")
    msub = p.add_subparsers(dest="action", required=True)
    q = msub.add_parser("import", help="retarget a motion clip (any humanoid rig) to Anny body parameters per frame")
    q.add_argument("input", help=".bvh (CMU, Mixamo, Rokoko, Unreal, Rigify, SMPL, Biped or unnamed joints), .glb/.gltf or .fbx")
    q.add_argument("--out", required=True, help=".npz with global_orient (T,3), body_pose (T,J,3), transl (T,3), shape (T,S), fps, joint_names")
    q.add_argument("--fps", type=float, help="keep about this many frames per second (default: all frames)")
    q.add_argument("--shape", help='phenotypes as JSON, e.g. \'{"height": 0.8, "gender": 1}\' (default: the mean body)')
    q.add_argument("--report", action="store_true", help="say which joint went where, the units and the rest pose found")
    q.set_defaults(func=cmd_job, request=request_mocap)
    q = msub.add_parser("export", help="a motion as a BVH on Anny's skeleton (metres, Y up): mocap import's .npz, or any clip retargeted")
    q.add_argument("input", help=".npz from mocap import, or a clip (.bvh, .glb/.gltf, .fbx)")
    q.add_argument("--out", required=True, help=".bvh to write")
    q.add_argument("--fps", type=float, help="keep about this many frames per second (default: all frames)")
    q.add_argument("--shape", help="for a clip: the phenotypes of the body it drives, as JSON (default: the mean body)")
    q.set_defaults(func=cmd_job, request=request_mocap)
    q = msub.add_parser("preview", help="a few frames of a pose file side by side")
    q.add_argument("input", help=".npz from mocap import")
    q.add_argument("--out", required=True, help="PNG to write")
    q.add_argument("--count", type=int, default=6, help="frames spread evenly over the clip")
    q.add_argument("--frames", type=int, nargs="+", help="these frame indices instead")
    q.add_argument("--size", type=int, default=256, help="panel size in pixels")
    q.set_defaults(func=cmd_job, request=request_mocap)
