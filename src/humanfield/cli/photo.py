"""Photos: reconstruct, regress."""

from __future__ import annotations

import argparse

from humanfield.cli.common import UserError, _progress, PRIORS, _pose_prior, _output_dir


def cmd_reconstruct(args: argparse.Namespace) -> None:
    import pathlib

    from humanfield.fit.reconstruct import ReconstructConfig, reconstruct, write_outputs
    from humanfield.observe.photo import NoPersonError, load_photo

    if args.height is not None and not 0.4 <= args.height <= 2.6:
        raise UserError(f"--height {args.height} m is not a person's height (0.4 to 2.6 m)")
    if args.fov is not None and not 1.0 <= args.fov <= 170.0:
        raise UserError(f"--fov {args.fov} must lie between 1 and 170 degrees")
    out = pathlib.Path(args.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} exists and is not a directory")
    if args.init == "regress":
        from humanfield.models.imphmr import default_checkpoint

        ckpt = pathlib.Path(args.checkpoint) if args.checkpoint else default_checkpoint()
        if not ckpt.is_file():
            raise UserError(f"--init regress: no regressor checkpoint at {ckpt} (train one: humanfield train imphmr --out RUN)")
        if args.shape_space != "phenotypes":
            raise UserError("--init regress works with --shape-space phenotypes (the regressor predicts Anny's six phenotypes)")
    if args.detail in ("vol2vol", "full"):
        from humanfield.fit.reconstruct import default_detail_checkpoint

        dck = pathlib.Path(args.detail_checkpoint) if args.detail_checkpoint else default_detail_checkpoint()
        if not dck.is_file():
            raise UserError(f"--detail {args.detail}: no vol2vol checkpoint at {dck} (train one: humanfield train deephuman --out RUN, "
                            "then --detail-checkpoint RUN/model.safetensors)")
        if args.detail == "full":
            from safetensors import safe_open

            try:
                with safe_open(str(dck), framework="pt") as f:
                    trained = "refiner_val" in (f.metadata() or {})
            except Exception as exc:  # not a safetensors file
                raise UserError(f"--detail-checkpoint {dck}: {exc}") from None
            if not trained:
                raise UserError(f"--detail full: {dck} has no trained normal refinement (train one: humanfield train deephuman-normals "
                                f"--from {dck} --out RUN; or use --detail vol2vol)")
    photo = load_photo(args.photo)
    config = ReconstructConfig(fov=args.fov, focal=args.focal, height=args.height, bbox=args.bbox, dressed=not args.no_dressed, hands=not args.no_hands,
                              shape_space=args.shape_space, init=args.init, regressor=args.checkpoint, detail=args.detail,
                              detail_checkpoint=args.detail_checkpoint)
    with _progress() as progress:
        try:
            rec = reconstruct(photo, config=config, progress=progress, pose_prior=_pose_prior(args.pose_prior))
        except NoPersonError as exc:
            raise UserError(f"{args.photo}: {exc}") from None
        progress("write files", 0.0)
        with _output_dir(args.out) as tmp:
            names = write_outputs(rec, tmp)
        progress("write files", 1.0)
    r = rec.report
    iou = r["mask_iou_vs_detector"]
    person = r["person"]
    kp = r["fit"]["keypoint_error_px"]
    extra = f", {person['people_found']} people found, fitted the {person['chosen_by']}" if person["people_found"] > 1 or args.bbox else ""
    dressed = f", dressed {iou['dressed']:.3f}" if iou["dressed"] is not None else ""
    print(
        f"wrote {args.out}/ ({len(names)} files): keypoint error {kp['mean_confident']} px mean, "
        f"mask IoU body {iou['body']:.3f}{dressed}{extra}, {r['seconds']['total']:.1f} s"
    )


def cmd_regress(args: argparse.Namespace) -> None:
    """humanfield regress PHOTO...: the learned regressor alone (ImpHMR), the batch in one pass."""
    import json
    import pathlib
    import time

    from humanfield.body import load_body_model
    from humanfield.fit.photo import photo_camera
    from humanfield.fit.reconstruct import _resize_rgb, render_camera
    from humanfield.io import body_mesh, save_image, save_json, save_mesh
    from humanfield.models.imphmr import IK_STEPS, Regressor, default_checkpoint
    from humanfield.observe.photo import MediapipeDetector, NoPersonError, load_photo, observe_photos

    if args.fov is not None and not 1.0 <= args.fov <= 170.0:
        raise UserError(f"--fov {args.fov} must lie between 1 and 170 degrees")
    out = pathlib.Path(args.out)
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} exists and is not a directory")
    ckpt = pathlib.Path(args.checkpoint) if args.checkpoint else default_checkpoint()
    if not ckpt.is_file():
        raise UserError(f"no regressor checkpoint at {ckpt} (train one: humanfield train imphmr --out RUN)")
    stems = [pathlib.Path(p).stem for p in args.photos]
    if len(set(stems)) != len(stems):
        raise UserError("two photos share a file name; their output folders would collide")
    t0 = time.perf_counter()
    model = load_body_model()
    if args.ik_steps is not None and args.ik_steps < 0:
        raise UserError(f"--ik-steps {args.ik_steps} must be 0 or more")
    reg = Regressor.load(model, ckpt, ik_steps=IK_STEPS if args.ik_steps is None else args.ik_steps)
    t_load = time.perf_counter() - t0
    # --quick: one detector pass per photo (no mirrored second pass, the first person found).
    photos = [load_photo(path) for path in args.photos]
    # Photos are detected on every core, one detector per thread.
    # One photo: its mirrored pass on the second core; several: the cores are the photos'.
    obs = observe_photos(photos, lambda: MediapipeDetector(flip=not args.quick, parallel=len(photos) == 1), max_people=1 if args.quick else 4)
    for path, o in zip(args.photos, obs):
        if isinstance(o, NoPersonError):
            raise UserError(f"{path}: {o}")
    t_detect = [o.seconds for o in obs]
    cams, sources = [], []
    for photo in photos:
        cam, src = photo_camera(photo, args.fov, args.focal)
        cams.append(cam)
        sources.append(src)
    t = time.perf_counter()
    bodies, timing = reg.predict(obs, cams)
    t_regress = time.perf_counter() - t
    import torch

    from humanfield.body.params import BodyParams
    from humanfield.render.images import overlay, shaded_picture
    from humanfield.render.raster import render_mesh

    with torch.no_grad():  # every body in one forward pass
        outputs = model(BodyParams.cat(bodies))
    with _output_dir(args.out) as tmp:
        for i, (photo, body, cam) in enumerate(zip(photos, bodies, cams)):
            d = tmp if len(photos) == 1 else tmp / stems[i]
            d.mkdir(parents=True, exist_ok=True)
            save_json({"body": body.to_dict(), "camera": {**cam.to_dict(), "focal_source": sources[i]}}, d / "params.json")
            save_mesh(body_mesh(outputs, i), d / "body.ply")
            rcam = render_camera(cam)
            res = render_mesh(outputs.vertices[i], outputs.faces, rcam)  # rasterised: no field to build
            save_image(overlay(_resize_rgb(photo.rgb, rcam.width, rcam.height), shaded_picture(res), res.hit[0].numpy()), d / "overlay.png")
            mask = obs[i].mask
            iou = None
            if mask is not None:
                hit = _resize_mask(res.hit[0].numpy(), mask.shape)
                m = mask > 0.5
                iou = float((hit & m).sum() / max((hit | m).sum(), 1))
            report = {
                "checkpoint": {"path": str(ckpt), "step": reg.meta.get("step")},
                "seconds": {"load_model": round(t_load, 3), "detect": round(t_detect[i], 3), "regress_batch": round(t_regress, 3)},
                "network_ms_batch": round(timing["network_ms"], 2), "ik_ms_batch": round(timing["ik_ms"], 2), "ik_steps": reg.ik_steps,
                "photos_in_batch": len(photos),
                "mask_iou_vs_detector": None if iou is None else round(iou, 4),
                "person": obs[i].report(),
            }  # fmt: skip
            save_json(json.loads(json.dumps(report, default=float)), d / "report.json")
    total = time.perf_counter() - t0
    print(f"wrote {args.out}/: {len(photos)} photo{'s' if len(photos) > 1 else ''}, network {timing['network_ms']:.1f} ms and inverse kinematics "
          f"{timing['ik_ms']:.0f} ms for the batch, {total:.1f} s in all")


def _resize_mask(hit, shape):
    import numpy as np
    from PIL import Image

    if hit.shape == tuple(shape):
        return hit
    return np.asarray(Image.fromarray(hit.astype(np.uint8) * 255).resize((shape[1], shape[0]), Image.NEAREST)) > 127


def add_parsers(sub) -> None:
    """Add this group's commands to the ``humanfield`` subparsers."""
    p = sub.add_parser("reconstruct", help="one photo to a 3D human: body fit, dressed surface, semantic map and volume")
    p.add_argument("photo", help="photo of one person (PNG, JPEG, WebP, TIFF; any size)")
    p.add_argument("--out", required=True, help="directory for params.json, body.ply/.glb, dressed.ply, overlay.png, views.png, "
                   "silhouette.png, keypoints_2d.json, semantic_map.png, semantic_volume.npz, report.json")
    p.add_argument("--fov", type=float, help="camera field of view across the longer side, degrees (default: EXIF, else 55)")
    p.add_argument("--focal", type=float, help="focal length in pixels (overrides --fov and EXIF)")
    p.add_argument("--height", type=float, help="the person's height in metres (a metric scale cue)")
    p.add_argument("--bbox", type=float, nargs=4, metavar=("U0", "V0", "U1", "V1"), help="box around the person to fit (pixels), when the photo shows several")
    p.add_argument("--no-dressed", action="store_true", help="fit the body only (no dressed surface)")
    p.add_argument("--no-hands", action="store_true", help="do not look for the hands (fingers are left relaxed)")
    p.add_argument("--shape-space", default="phenotypes", choices=["phenotypes", "proportions"],
                   help="proportions: also fit limb lengths, shoulder and hip width, torso length (the anny-proportions model)")
    p.add_argument("--pose-prior", default="hand", choices=PRIORS, help="hand: joint ranges; learned: the VAE trained on real motion (CMU)")
    p.add_argument("--init", default="fit", choices=["fit", "regress"],
                   help="the fit's start: fit (facing and seated starts) or regress (the learned regressor's body, the starts as a fallback)")
    p.add_argument("--checkpoint", help="with --init regress: an ImpHMR model.safetensors (default: the shipped one)")
    p.add_argument("--detail", default="none", choices=["none", "vol2vol", "full"],
                   help="vol2vol: DeepHuman's learned dressed occupancy (detailed.ply, occupancy.npz); full: its visible side moved to agree with the normal refinement")
    p.add_argument("--detail-checkpoint", help="with --detail vol2vol: a vol2vol model.safetensors (humanfield train deephuman)")
    p.set_defaults(func=cmd_reconstruct)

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
    p.set_defaults(func=cmd_regress)
