"""Photos: real photos with hand-made masks and keypoints, renders of the engine's people with known truth."""

from __future__ import annotations

import json
import sys
import time

import torch

from areas.common import TESTDATA


def _coco_pck(rec, ann: dict, threshold: float = 0.1) -> tuple[int, int, list[float]]:
    """(correct, labelled-visible, errors as fractions of the box) of the fitted COCO-17."""
    from humanfield.fit.reconstruct import coco17_pixels

    kp = coco17_pixels(rec)
    gt = ann["keypoints"]
    size = max(ann["bbox"][2], ann["bbox"][3])
    ok = n = 0
    errs = []
    for i, name in enumerate(kp):
        x, y, v = gt[3 * i : 3 * i + 3]
        if v != 2:
            continue
        e = ((kp[name]["u"] - x) ** 2 + (kp[name]["v"] - y) ** 2) ** 0.5 / size
        errs.append(e)
        n += 1
        ok += e <= threshold
    return ok, n, errs


def _resized(hit, shape):
    """A boolean mask resized (nearest) to ``shape`` (H, W)."""
    import numpy as np
    from PIL import Image

    hit = np.asarray(hit, bool)
    if hit.shape == tuple(shape):
        return hit
    return np.asarray(Image.fromarray(hit.astype(np.uint8) * 255).resize((shape[1], shape[0]), Image.NEAREST)) > 127


def _coco_mask(ann: dict, height: int, width: int):
    """The annotation's hand-drawn polygons as an (H, W) boolean mask."""
    import numpy as np
    from PIL import Image, ImageDraw

    img = Image.new("L", (width, height), 0)
    draw = ImageDraw.Draw(img)
    for poly in ann["segmentation"] if isinstance(ann["segmentation"], list) else []:
        draw.polygon([(poly[i], poly[i + 1]) for i in range(0, len(poly) - 1, 2)], fill=255)
    return np.asarray(img) > 127


def _regressor_hit(reg, model, photo, obs):
    """The regressor's body alone (no fitting) rendered over the photo: (H, W) bool."""
    from humanfield.fields import MeshField
    from humanfield.fit.photo import photo_camera
    from humanfield.fit.reconstruct import render_camera
    from humanfield.render import render

    cam, _ = photo_camera(photo)
    (body,), _ = reg.predict([obs], [cam])
    with torch.no_grad():
        out = model(body)
    res = render(MeshField.from_body(out), render_camera(cam), with_semantics=False)
    return _resized(res.hit[0].numpy(), (photo.height, photo.width))


def _hand_rows(rec) -> dict:
    """Per side of a reconstruction: whether a hand was found and fitted, and the fitted
    hand's landmark error (relative to its wrist) over the hand's size in pixels."""
    h = rec.report["fit"].get("hands") or {}
    return {s: ({"error_over_hand_size": h[s]["error_over_hand_size"], "size_px": round(rec.observation.hands[s].size_px, 1)} if h.get(s, {}).get("fitted") else None)
            for s in ("left", "right")}  # fmt: skip


def case_photo(kind: str, count: int = 20, prior: str = "hand", shape: str = "phenotypes", init: str = "fit") -> dict:
    """Photo reconstruction. ``real``: ryota.png against its hand-made mask (body and dressed
    IoU), every labelled person of photos_coco (PCK@0.1 of the box, keypoints labelled
    visible, the person picked by its box), seconds per photo. ``synthetic``: ``count``
    renders of random bodies from the hand-set sampler (yaw within +-90 deg), the real
    detector, the fit; PA-MPJPE (COCO-17) and PA-PVE against the truth, pelvis-aligned MPJPE
    and PVE beside them. ``mocap``: the same on renders of people in held-out (test-subject)
    mocap poses with population shapes. ``prior``: the fit's pose prior, "hand" or "learned".
    ``shape``: "phenotypes" or "proportions" (the anny-proportions body model; e.g.
    ``photo:real:0:hand:proportions``). ``init``: "fit" (the fitter's starts) or "regress" (the
    ImpHMR regressor's start, checkpoint $HUMANFIELD_IMPHMR or the shipped one; the renders'
    rows then also hold the regressor alone: ``reg_*``)."""
    import os
    import numpy as np
    from PIL import Image

    from humanfield.body import load_body_model
    from humanfield.fit.reconstruct import ReconstructConfig, mask_iou, outside_share, reconstruct
    from humanfield.observe.photo import MediapipeDetector, NoPersonError, Photo, load_photo

    model = load_body_model("anny-proportions" if shape == "proportions" else "anny")
    det = MediapipeDetector()
    reg = None
    ckpt = os.environ.get("HUMANFIELD_IMPHMR")
    if init == "regress":
        from humanfield.models.imphmr import Regressor

        # The fit's start as reconstruct makes it (ReconstructConfig.regressor_phenotypes); "default" or a file: the phenotype network's.
        reg = Regressor.load(model, ckpt, phenotypes=os.environ.get("HUMANFIELD_REGRESSOR_PHENOTYPES") or None)
    if kind == "real":
        rows = []
        photo = load_photo(TESTDATA / "photos" / "ryota.png")
        gt = np.asarray(Image.open(TESTDATA / "photos" / "ryota_mask.png"))
        gt = (gt[..., 0] if gt.ndim == 3 else gt) > 127
        t = time.perf_counter()
        rec = reconstruct(photo, model, det, ReconstructConfig(init=init, regressor=ckpt, fit=_photo_config()))
        ryota = {
            "seconds": time.perf_counter() - t,
            "stage_seconds": rec.report["seconds"],
            "body_iou_vs_hand_mask": mask_iou(rec.body_hit, gt),
            "body_outside_hand_mask": outside_share(rec.body_hit, gt),
            "dressed_iou_vs_hand_mask": mask_iou(rec.dressed_hit, gt),
            "detector_mask_iou_vs_hand_mask": mask_iou(rec.observation.mask >= 0.5, gt),
            "keypoint_error_over_height_max": rec.report["fit"]["keypoint_error_px"]["max_confident_over_height"],
            "hands": _hand_rows(rec),
        }
        if reg is not None:
            ryota["regressor_alone_iou_vs_hand_mask"] = mask_iou(_regressor_hit(reg, model, photo, rec.observation), gt)
        print(json.dumps({"ryota": ryota}), file=sys.stderr, flush=True)
        coco = json.loads((TESTDATA / "photos_coco" / "test_coco.json").read_text())
        files = {im["id"]: im["file_name"] for im in coco["images"]}
        total_ok = total_n = found = labelled = 0
        for ann in coco["annotations"]:
            if sum(1 for i in range(17) if ann["keypoints"][3 * i + 2] == 2) == 0:
                continue
            labelled += 1
            x, y, w, h = ann["bbox"]
            photo = load_photo(TESTDATA / "photos_coco" / files[ann["image_id"]])
            t = time.perf_counter()
            try:
                rec = reconstruct(photo, model, det, ReconstructConfig(bbox=(x, y, x + w, y + h), init=init, regressor=ckpt, fit=_photo_config()))
            except NoPersonError:
                rows.append({"image": files[ann["image_id"]], "bbox": ann["bbox"], "found": False})
                continue
            found += 1
            ok, n, errs = _coco_pck(rec, ann)
            total_ok += ok
            total_n += n
            row = {
                "image": files[ann["image_id"]], "bbox": [round(v, 1) for v in ann["bbox"]], "found": True, "pck": ok / max(n, 1), "visible": n,
                "max_err_over_box": max(errs) if errs else None, "seconds": time.perf_counter() - t,
                "keypoint_error_over_height_max": rec.report["fit"]["keypoint_error_px"]["max_confident_over_height"],
                "body_iou_vs_detector": rec.report["mask_iou_vs_detector"]["body"],
                "hands": _hand_rows(rec),
            }
            gt_c = _coco_mask(ann, photo.height, photo.width)
            row["body_iou_vs_coco_mask"] = mask_iou(_resized(rec.body_hit, gt_c.shape), gt_c)
            row["body_outside_coco_mask"] = outside_share(_resized(rec.body_hit, gt_c.shape), gt_c)
            row["dressed_iou_vs_coco_mask"] = mask_iou(_resized(rec.dressed_hit, gt_c.shape), gt_c) if rec.dressed_hit is not None else None
            if reg is not None:
                row["regressor_alone_iou_vs_coco_mask"] = mask_iou(_regressor_hit(reg, model, photo, rec.observation), gt_c)
            rows.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
        others = []
        for name in ("coco1.png", "coco2.png", "coco3.png", "coco4.png", "random.jpg", "pexels-anete-lusina-4793258.jpg"):
            photo = load_photo(TESTDATA / "photos" / name)
            t = time.perf_counter()
            rec = reconstruct(photo, model, det, ReconstructConfig(init=init, regressor=ckpt, fit=_photo_config()))
            others.append({
                "image": name, "seconds": time.perf_counter() - t, "size": [photo.width, photo.height],
                "keypoint_error_over_height_max": rec.report["fit"]["keypoint_error_px"]["max_confident_over_height"],
                "body_iou_vs_detector": rec.report["mask_iou_vs_detector"]["body"],
                "dressed_iou_vs_detector": rec.report["mask_iou_vs_detector"]["dressed"],
                "people_found": rec.report["person"]["people_found"],
                "hands": _hand_rows(rec),
            })
            print(json.dumps(others[-1]), file=sys.stderr, flush=True)
        secs = [ryota["seconds"]] + [r["seconds"] for r in rows if r.get("found")]
        fitted = [h["error_over_hand_size"] for r in [ryota] + rows + others for h in (r.get("hands") or {}).values() if h]
        return {
            "hands_fitted": len(fitted), "hands_of_people": 2 * (1 + found + len(others)),
            "hand_error_over_size_mean": float(np.mean(fitted)) if fitted else None,
            "hand_error_over_size_max": float(np.max(fitted)) if fitted else None,
            "case": "photo-real" + ("" if shape == "phenotypes" else f"-{shape}") + ("" if init == "fit" else f"-{init}"), "seconds": float(np.median(secs)), "ryota": ryota,
            "coco_pck_at_0.1": total_ok / max(total_n, 1), "coco_people_labelled": labelled, "coco_people_found": found,
            "coco_body_iou_vs_coco_mask_mean": float(np.mean([r["body_iou_vs_coco_mask"] for r in rows if r.get("found")])) if found else None,
            "coco_body_outside_coco_mask_max": float(np.max([r["body_outside_coco_mask"] for r in rows if r.get("found")])) if found else None,
            "coco_dressed_iou_vs_coco_mask_mean": float(np.mean([r["dressed_iou_vs_coco_mask"] for r in rows if r.get("found") and r["dressed_iou_vs_coco_mask"] is not None])) if found else None,
            "coco_regressor_alone_iou_vs_coco_mask_mean": float(np.mean([r["regressor_alone_iou_vs_coco_mask"] for r in rows if r.get("found")])) if found and reg else None,
            "coco": rows, "other_photos": others,
        }
    from humanfield.data.synthetic import make_photo
    from humanfield.fit.photo import PhotoFitConfig, fit_photo, photo_camera
    from humanfield.body.regressor import default_landmarks
    from humanfield.metrics import pa_mpjpe
    from humanfield.observe.photo import observe_photo

    lm = default_landmarks(model)
    pose_prior = None
    if prior == "learned":
        from humanfield.models.pose_prior import load_pose_prior

        pose_prior = load_pose_prior(model)
    rows = []
    if kind == "pair":
        return _case_pair(model, det, reg, lm, pose_prior)
    from humanfield.data.engine import OUTFITS

    for seed in range(500, 500 + count):
        outfit = OUTFITS[seed % len(OUTFITS)] if kind == "dressed" and seed % 3 else None
        sp = make_photo(model, seed, poses="uniform" if kind == "synthetic" else "mocap", split="test", outfit=outfit)
        t = time.perf_counter()
        try:
            obs = observe_photo(Photo(sp.rgb), det)
        except NoPersonError:
            rows.append({"seed": seed, "found": False})
            continue
        cam, _ = photo_camera((sp.rgb.shape[1], sp.rgb.shape[0]), fov=55.0)
        start, reg_row, lifted, lifted_std = None, {}, None, None
        if reg is not None:
            (start,), timing = reg.predict([obs], [cam])
            if timing.get("lifted") is not None:
                lifted, lifted_std = timing["lifted"][0], reg.depth_std
            with torch.no_grad():
                ro = model(start)
            rj = cam.world_to_camera(ro.keypoints["coco17"].float())[0].double()
            tj0 = sp.camera.world_to_camera(sp.coco17[None].float())[0].double()
            rp, tp = 0.5 * (rj[11] + rj[12]), 0.5 * (tj0[11] + tj0[12])
            reg_row = {"reg_pa_mpjpe_mm": 1000 * float(pa_mpjpe(rj, tj0)), "reg_mpjpe_pelvis_mm": 1000 * float(((rj - rp) - (tj0 - tp)).norm(dim=-1).mean()),
                       "reg_network_ms": timing["network_ms"], "reg_depth_m": float(rj[:, 2].mean())}  # fmt: skip
        fit = fit_photo(model, obs, cam, _photo_config(), landmarks=lm, pose_prior=pose_prior, init=start, lifted=lifted, lifted_std=lifted_std,
                        shape_std=None if reg is None else reg.shape_std)  # fmt: skip
        secs = time.perf_counter() - t
        with torch.no_grad():
            out = model(fit.params)
        # Compare in the camera frame (the fit may have moved a tilt into its camera).
        pj = fit.camera.world_to_camera(out.keypoints["coco17"].float())[0].double()
        pv = fit.camera.world_to_camera(out.vertices.float())[0].double()
        tj = sp.camera.world_to_camera(sp.coco17[None].float())[0].double()
        tv = sp.camera.world_to_camera(sp.vertices[None].float())[0].double()
        pel_p, pel_t = 0.5 * (pj[11] + pj[12]), 0.5 * (tj[11] + tj[12])
        lm_rows = _landmark_rows(lm, sp, fit, out, obs, lifted)
        h_true = float(sp.vertices[:, 2].max() - sp.vertices[:, 2].min())
        rows.append({
            "seed": seed, "found": True, "seconds": secs,
            "pa_mpjpe_mm": 1000 * float(pa_mpjpe(pj, tj)),
            "pa_pve_mm": 1000 * float(pa_mpjpe(pv, tv)),
            "mpjpe_pelvis_mm": 1000 * float(((pj - pel_p) - (tj - pel_t)).norm(dim=-1).mean()),
            "pve_pelvis_mm": 1000 * float(((pv - pel_p) - (tv - pel_t)).norm(dim=-1).mean()),
            "height_ratio": float(out.vertices[0, :, 2].max() - out.vertices[0, :, 2].min()) / h_true,
            "keypoint_error_over_height_max": fit.report["keypoint_error_px"]["max_confident_over_height"],
            "depth_true_m": float(tj[:, 2].mean()), "depth_fit_m": float(pj[:, 2].mean()), **reg_row,
            "init": (fit.report.get("init") or {}).get("used", "starts"),
            "outfit": "+".join(sp.outfit) or "naked", **_body_rows(model, sp, fit, out), **lm_rows,
        })
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    ok = [r for r in rows if r["found"]]

    def stat(k, f):
        return float(f([r[k] for r in ok])) if ok else None

    res = {"case": f"photo-{kind}-{count}" + ("" if prior == "hand" else f"-{prior}") + ("" if shape == "phenotypes" else f"-{shape}") + ("" if init == "fit" else f"-{init}"),
           "prior": prior, "init": init, "renders": count, "found": len(ok), "seconds": stat("seconds", np.mean)}  # fmt: skip
    keys = ["pa_mpjpe_mm", "pa_pve_mm", "mpjpe_pelvis_mm", "pve_pelvis_mm", "pve_scaled_mm", "outside_share", "fit_lm33_pa_mm"] + (["reg_pa_mpjpe_mm", "reg_mpjpe_pelvis_mm", "reg_network_ms"] if reg else [])
    keys += [k for k in ("detector_world_lm33_pa_mm", "lifted_lm33_pa_mm") if all(r.get(k) is not None for r in ok)]
    if reg:
        res["regressor_start_kept"] = sum(1 for r in ok if r["init"] == "regressor")
    for k in keys:
        res[f"mean_{k}"] = stat(k, np.mean)
        res[f"median_{k}"] = stat(k, np.median)
        res[f"max_{k}"] = stat(k, np.max)
    res["fits_over_3pct_keypoint_residual"] = sum(1 for r in ok if (r["keypoint_error_over_height_max"] or 0) > 0.03)
    res["per_render"] = rows
    return res


def _photo_config():
    """The fit's options, with $HUMANFIELD_PHOTO_FIT ("key=value,...", PhotoFitConfig fields)
    for ablations (e.g. ``clothing=0,phenotype_prior=0``: the fit before issue 35)."""
    import dataclasses
    import os

    from humanfield.fit.photo import PhotoFitConfig

    cfg = PhotoFitConfig()
    spec = os.environ.get("HUMANFIELD_PHOTO_FIT", "")
    for item in filter(None, spec.split(",")):
        k, v = item.split("=")
        cur = getattr(cfg, k)
        if v in ("None", ""):
            val = None
        elif isinstance(cur, bool):
            val = bool(int(v))
        elif isinstance(cur, str):
            val = v
        elif isinstance(cur, tuple) or k == "silhouette_moves":
            val = tuple(v.split("+"))
        elif isinstance(cur, int):
            val = int(v)
        else:
            val = float(v)
        cfg = dataclasses.replace(cfg, **{k: val})
    return cfg


def _landmark_rows(lm, sp, fit, out, obs, lifted) -> dict:
    """PA-MPJPE (mm) over the 33 BlazePose landmarks against the true body's (the
    detector-calibrated regressor on the true vertices): of the fit, of the detector's own
    metric (world) landmarks and of the regressor's lifted ones, so that the fit can be held
    against the 3D that the detector and the network give by themselves."""
    from humanfield.metrics import pa_mpjpe

    true = sp.camera.world_to_camera((sp.vertices[lm.indices] * lm.weights[..., None]).sum(1)[None].float())[0].double()
    fit33 = fit.camera.world_to_camera(lm(out).float())[0].double()
    row = {"fit_lm33_pa_mm": 1000 * float(pa_mpjpe(fit33, true)), "detector_world_lm33_pa_mm": None, "lifted_lm33_pa_mm": None}
    if getattr(obs, "world", None) is not None:
        row["detector_world_lm33_pa_mm"] = 1000 * float(pa_mpjpe(torch.as_tensor(obs.world).double(), true))
    if lifted is not None:
        row["lifted_lm33_pa_mm"] = 1000 * float(pa_mpjpe(torch.as_tensor(lifted).reshape(-1, 3).double(), true))
    return row


def _body_rows(model, sp, fit, out) -> dict:
    """The body under the clothes against the truth, in the camera frame: PVE after the best
    scale about the camera (the depth a photo cannot fix), the share of the fitted body's
    silhouette outside the person's true mask, and (scaled) the two-way surface distance to
    the true naked body and the share of the body more than 2 cm outside the true dressed
    surface."""
    import numpy as np
    from scipy.spatial import cKDTree

    from humanfield.fields import MeshField
    from humanfield.fit.reconstruct import outside_share
    from humanfield.render.raster import render_mesh

    pv = fit.camera.world_to_camera(out.vertices.float())[0].double()
    tv = sp.camera.world_to_camera(sp.vertices[None].float())[0].double()
    s = float((pv * tv).sum() / (pv * pv).sum())
    pvs = s * pv
    hit = render_mesh(out.vertices[0], out.faces, fit.camera).hit[0].numpy()
    a, b = pvs.numpy(), tv.numpy()
    d_fit = cKDTree(b).query(a)[0]
    d_true = cKDTree(a).query(b)[0]
    # Outside the true clothes: the scaled body back in the world of the true camera.
    R, t = sp.camera.R[0].double(), sp.camera.t[0].double()
    world = (pvs - t) @ R
    dv = sp.dressed_vertices if sp.dressed_vertices is not None else sp.vertices
    sdf = MeshField(dv.float(), model.faces)(world.float()[None], with_semantics=False).sdf[0]
    return {
        "pve_scaled_mm": 1000 * float((pvs - tv).norm(dim=-1).mean()), "depth_scale": s,
        "outside_share": outside_share(hit, sp.mask),
        "surface_fit_to_true_mm": 1000 * float(np.mean(d_fit)), "surface_true_to_fit_mm": 1000 * float(np.mean(d_true)),
        "outside_clothes_2cm_share": float((sdf > 0.02).float().mean()),
    }


def _case_pair(model, det, reg, lm, pose_prior) -> dict:
    """One held-out person (test subject's pose, population shape) in shirt and trousers, and
    in a skirt, turned 20 and 30 degrees off the camera, fitted with the true focal length."""
    import math

    import numpy as np

    from humanfield.data.synthetic import make_photo
    from humanfield.fit.photo import fit_photo, photo_camera
    from humanfield.observe.photo import Photo, observe_photo

    rows = []
    for outfit in (("shirt", "trousers"), ("shirt", "skirt", "long_hair")):
        for turn in (20.0, 30.0):
            sp = make_photo(model, 503, poses="mocap", split="test", yaw_range=0.0, turn=math.radians(turn), outfit=outfit)
            obs = observe_photo(Photo(sp.rgb), det)
            cam, _ = photo_camera((sp.rgb.shape[1], sp.rgb.shape[0]), focal=float(sp.camera.fx[0]))
            start = lifted = std = None
            if reg is not None:
                (start,), info = reg.predict([obs], [cam])
                lifted, std = (info["lifted"][0], reg.depth_std) if info.get("lifted") is not None else (None, None)
            fit = fit_photo(model, obs, cam, _photo_config(), landmarks=lm, pose_prior=pose_prior, init=start, lifted=lifted, lifted_std=std,
                            shape_std=None if reg is None else reg.shape_std)  # fmt: skip
            with torch.no_grad():
                out = model(fit.params)
            rows.append({"outfit": "+".join(outfit), "turn_deg": turn, **_body_rows(model, sp, fit, out)})
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    res = {"case": "photo-pair" + ("" if reg is None else "-regress"), "rows": rows}
    for name in ("shirt+trousers", "shirt+skirt+long_hair"):
        r = [x for x in rows if x["outfit"] == name]
        res[name] = {k: float(np.mean([x[k] for x in r])) for k in ("surface_fit_to_true_mm", "surface_true_to_fit_mm", "outside_clothes_2cm_share", "outside_share")}
    return res
