"""Photos: reconstruct, regress."""

from __future__ import annotations

import argparse

from humanfield.cli.common import PRIORS, cmd_job


def request_reconstruct(args: argparse.Namespace):
    from humanfield.jobs import ReconstructOptions, Request

    o = ReconstructOptions(fov=args.fov, focal=args.focal, height=args.height, gender=args.gender, age=args.age, bbox=args.bbox,
                           dressed=not args.no_dressed, hands=not args.no_hands,
                           shape_space=args.shape_space, pose_prior=args.pose_prior, init=args.init, checkpoint=args.checkpoint,
                           detail=args.detail, detail_checkpoint=args.detail_checkpoint)  # fmt: skip
    return Request("reconstruct", [args.photo], args.out, o)


def request_regress(args: argparse.Namespace):
    """humanfield regress PHOTO...: the learned regressor alone (ImpHMR), the batch in one pass."""
    from humanfield.jobs import RegressOptions, Request

    o = RegressOptions(checkpoint=args.checkpoint, quick=args.quick, ik_steps=args.ik_steps, fov=args.fov, focal=args.focal)
    return Request("regress", list(args.photos), args.out, o)


def add_parsers(sub) -> None:
    """Add this group's commands to the ``humanfield`` subparsers."""
    p = sub.add_parser("reconstruct", help="one photo to a 3D human: body fit, dressed surface, semantic map and volume")
    p.add_argument("photo", help="photo of one person (PNG, JPEG, WebP, TIFF; any size)")
    p.add_argument("--out", required=True, help="directory for params.json, body.ply/.glb, detailed.ply, occupancy.npz, dressed.ply/.glb, overlay.png, "
                   "views.png, silhouette.png, keypoints_2d.json, semantic_map.png, semantic_volume.npz, report.json")
    p.add_argument("--fov", type=float, help="camera field of view across the longer side, degrees (default: EXIF, else 55)")
    p.add_argument("--focal", type=float, help="focal length in pixels (overrides --fov and EXIF)")
    p.add_argument("--height", type=float, help="the person's height in metres (a metric scale cue)")
    p.add_argument("--gender", help="the person's gender when known: female, male, or Anny's value 0 (male) .. 1 (female); kept exactly "
                   "(default: the population's prior, not read from the photo)")
    p.add_argument("--age", type=float, help="the person's age in years when known, kept exactly (default: the prior of an adult, adjusted by the photo)")
    p.add_argument("--bbox", type=float, nargs=4, metavar=("U0", "V0", "U1", "V1"), help="box around the person to fit (pixels), when the photo shows several")
    p.add_argument("--no-dressed", action="store_true", help="fit the body only (no dressed surface)")
    p.add_argument("--no-hands", action="store_true", help="do not look for the hands (fingers are left relaxed)")
    p.add_argument("--shape-space", default="phenotypes", choices=["phenotypes", "proportions"],
                   help="proportions: also fit limb lengths, shoulder and hip width, torso length (the anny-proportions model)")
    p.add_argument("--pose-prior", default="hand", choices=PRIORS, help="hand: joint ranges; learned: the VAE trained on real motion (CMU)")
    p.add_argument("--init", default="auto", choices=["auto", "fit", "regress"],
                   help="the fit's start: regress (the learned regressor's body and its depth, the starts as a fallback), fit (facing and "
                   "seated starts only); auto (default): regress with --shape-space phenotypes, else fit")
    p.add_argument("--checkpoint", help="with --init regress: an ImpHMR model.safetensors (default: the shipped one)")
    p.add_argument("--detail", default="full", choices=["none", "vol2vol", "full"],
                   help="full (default): DeepHuman's learned dressed surface (detailed.ply, occupancy.npz; dressed.ply fitted to it) with its visible side moved to agree with the normal refinement; vol2vol: without the refinement; none: the dressed layer from the mask's outline only")
    p.add_argument("--detail-checkpoint", help="with --detail vol2vol or full: a DeepHuman model.safetensors (humanfield train deephuman; default: the shipped one)")
    p.set_defaults(func=cmd_job, request=request_reconstruct)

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
    p.set_defaults(func=cmd_job, request=request_regress)
