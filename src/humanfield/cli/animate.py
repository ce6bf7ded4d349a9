"""``humanfield animate``: a fitted person moved by a motion clip, as an animated glTF."""

from __future__ import annotations

import argparse


def add_parser(sub) -> None:
    p = sub.add_parser("animate", help="move a fitted person (a reconstruct / fit-scan / fit-points directory) by a BVH clip: an animated, rigged .glb")
    p.add_argument("dir", help="directory written by reconstruct, fit-scan or fit-points (params.json; dressed.ply is used when present)")
    p.add_argument("--motion", required=True, help="BVH clip (CMU/cgspeed or Anny skeleton), retargeted onto the person")
    p.add_argument("--out", required=True, help=".glb to write (one animation, a keyframe per kept frame)")
    p.add_argument("--fps", type=float, help="keep about this many frames per second (default: all of the clip's)")
    p.add_argument("--influences", type=int, default=4, choices=[4, 8, 12],
                   help="skinning weights per vertex: 4 (every viewer), 8 or 12 (further sets; 12 is Anny's own deformation exactly)")  # fmt: skip
    p.add_argument("--no-dressed", action="store_true", help="the body only, even when the directory has dressed.ply")
    p.add_argument("--in-place", action="store_true", help="keep the person where the fit put them: the clip's root path starts there")
    p.set_defaults(func=cmd_animate)


def cmd_animate(args: argparse.Namespace) -> None:
    import json
    import pathlib

    from humanfield.body import BodyParams, load_body_model
    from humanfield.cli.common import UserError
    from humanfield.data import mocap
    from humanfield.geometry.mesh import Mesh
    from humanfield.io import atomic_path, load_mesh
    from humanfield.io.gltf import write_rigged_body

    d = pathlib.Path(args.dir)
    if not (d / "params.json").is_file():
        raise UserError(f"{d}: no params.json (make the directory with reconstruct, fit-scan or fit-points)")
    if not args.out.lower().endswith(".glb"):
        raise UserError("--out must be a .glb file")
    if args.fps is not None and not args.fps > 0:
        raise UserError("--fps must be positive")
    person = BodyParams.load_json(d / "params.json")
    if person.batch_size != 1:
        raise UserError(f"{d}/params.json holds {person.batch_size} bodies; animate takes one person")
    model = load_body_model(person.model)
    model.check_params(person)
    clip = mocap.parse_bvh(args.motion)
    if args.fps is not None:
        clip = clip.subsample(max(1, int(round(clip.fps / args.fps))))
    motion = mocap.retarget(clip, model, shape=person.shape[0].double())
    frames = motion.params
    if args.in_place:
        frames = mocap.start_at(frames, person)
    dressed = None
    if not args.no_dressed and (d / "dressed.ply").is_file():
        from humanfield.geometry.transform import Similarity

        mesh = load_mesh(d / "dressed.ply")
        report = json.loads((d / "report.json").read_text()) if (d / "report.json").is_file() else {}
        if "to_body" in report:  # fit-scan / fit-points write dressed.ply in the input's frame
            to_body = Similarity.from_dict(report["to_body"])
            mesh = Mesh(to_body.apply(mesh.vertices.double()).float(), mesh.faces, colors=mesh.colors)
        dressed = mesh
    with atomic_path(args.out) as tmp:
        fig = write_rigged_body(tmp, model, person, dressed=dressed, influences=args.influences, motion=frames, fps=motion.fps)
    what = "body and dressed surface" if dressed is not None else "body"
    print(f"wrote {args.out}: {what}, {fig['joints']} joints, {fig['frames']} frames at {motion.fps:g} fps, {args.influences} weights per vertex")
