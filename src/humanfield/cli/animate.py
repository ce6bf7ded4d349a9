"""``humanfield animate``: a fitted person moved by a motion clip, as an animated glTF."""

from __future__ import annotations

import argparse

from humanfield.cli.common import cmd_job


def add_parser(sub) -> None:
    p = sub.add_parser("animate", help="move a fitted person (a reconstruct / fit-scan / fit-points directory) by a motion clip: an animated, rigged .glb (or a .bvh)")
    p.add_argument("dir", help="directory written by reconstruct, fit-scan or fit-points (params.json; dressed.ply is used when present)")
    p.add_argument("--motion", required=True,
                   help="motion clip retargeted onto the person: .bvh of any humanoid rig (CMU, Mixamo, Rokoko, Unreal, Rigify, SMPL, Biped...), .glb/.gltf or .fbx")  # fmt: skip
    p.add_argument("--out", required=True, help=".glb to write (one animation, a keyframe per kept frame), or .bvh with --format bvh")
    p.add_argument("--format", choices=["glb", "bvh"], help="glb: the rigged, animated person; bvh: the retargeted motion on Anny's skeleton (default: from --out)")
    p.add_argument("--fps", type=float, help="keep about this many frames per second (default: all of the clip's)")
    p.add_argument("--influences", type=int, default=4, choices=[4, 8, 12],
                   help="skinning weights per vertex: 4 (every viewer), 8 or 12 (further sets; 12 is Anny's own deformation exactly)")  # fmt: skip
    p.add_argument("--no-dressed", action="store_true", help="the body only, even when the directory has dressed.ply")
    p.add_argument("--in-place", action="store_true", help="keep the person where the fit put them: the clip's root path starts there")
    p.set_defaults(func=cmd_job, request=request_animate)


def request_animate(args: argparse.Namespace):
    from humanfield.jobs import AnimateOptions, Request

    o = AnimateOptions(motion=args.motion, fps=args.fps, influences=args.influences, dressed=not args.no_dressed, in_place=args.in_place,
                       format=args.format)  # fmt: skip
    return Request("animate", [args.dir], args.out, o)
