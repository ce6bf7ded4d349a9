"""Motion capture: mocap import / preview."""

from __future__ import annotations

import argparse

from humanfield.cli.common import UserError, _shape_arg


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


def add_parsers(sub) -> None:
    """Add this group's commands to the ``humanfield`` subparsers."""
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
