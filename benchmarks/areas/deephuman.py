"""DeepHuman: vol2vol on held-out engine people, its noise study, the real photo and its speed."""

from __future__ import annotations

import json
import pathlib
import sys
import time

import torch

from areas.common import TESTDATA


def _outer(v, f, outer: bool):
    """``f`` without the faces inside the mesh's own volume (``outer``), else ``f``."""
    from humanfield.metrics import outer_faces

    return f[outer_faces(v, f)] if outer else f


def _scaled_surface_distance(pred_v, pred_f, true_v, true_f, n: int = 20000, outer: bool = True) -> tuple[float, float, float]:
    """Mean distance both ways (pred -> true, true -> pred; metres) between two camera-frame
    meshes after the best scale s of the prediction about the camera centre (single-view depth
    and size are one unknown): golden-section search of s in [0.8, 1.25]. Exact point-to-mesh
    distances from surface samples; d(t, sP) = s d(t / s, P), so each mesh's field is built once.
    ``outer`` (default): each mesh's outer surface only (:func:`~humanfield.metrics.outer_faces`:
    the engine's dressed people are body meshes pushed out by their garments, and where the
    offsets overlap, at the crotch, the armpits, an arm against the torso, 6-20 % of their area
    lies inside the person); False: the meshes as they are (the figures before 2026-12-24's
    fifth session). Returns (pred -> true, true -> pred, s)."""
    from humanfield.fields import MeshField
    from humanfield.geometry import sample_surface

    pred_f, true_f = _outer(pred_v, pred_f, outer), _outer(true_v, true_f, outer)
    g = torch.Generator().manual_seed(0)
    pp = sample_surface(pred_v.double(), pred_f, n, generator=g)[0].float()
    tp = sample_surface(true_v.double(), true_f, n, generator=g)[0].float()
    ft, fp = MeshField(true_v.float(), true_f), MeshField(pred_v.float(), pred_f)

    def cost(s):  # unsigned distances (an outer surface has rims, where a sign would cost winding numbers)
        a = float(ft.march((s * pp)[None]).mean())
        b = s * float(fp.march((tp / s)[None]).mean())
        return a, b

    lo, hi = 0.8, 1.25
    r = (5**0.5 - 1) / 2
    for _ in range(16):
        m1, m2 = hi - r * (hi - lo), lo + r * (hi - lo)
        if sum(cost(m1)) < sum(cost(m2)):
            hi = m2
        else:
            lo = m1
    s = 0.5 * (lo + hi)
    a, b = cost(s)
    return a, b, s


def case_deephuman(count: int = 32, fine: bool = False, body_kind: str | None = None) -> dict:
    """DeepHuman's vol2vol against the floor and today's outline residual, on held-out dressed
    people (the engine's "test" mocap subjects, seed 7, the same perturbed body estimates as in
    training; yaw all round). Per variant: IoU with z-shift on the 64 x 96 x 64 grid, P2S and
    Chamfer-L1 (cm) to the true dressed surface, and the mean surface distance both ways after
    the best scale about the camera centre (cm); with a trained normal refinement also "full"
    (the same occupancy, its visible side moved by the refined normals) and the visible faces'
    angle to the refined map before and after the move. ``fine`` (``deephuman:N:fine``): the
    IoU also at the paper's 128 x 192 x 128 on the same box (the truth and the body voxelised
    there exactly; vol2vol's probability and the outline's signed distance, both sampled on
    the 64 x 96 x 64 grid, interpolated trilinearly). ``body_kind`` (``deephuman:N::fitted``): the
    body estimate vol2vol is given, instead of the checkpoint's training kind: "fitted" is the
    photo pipeline's own fit of each render (as on a real photo; the truth then scaled to the
    fit's depth). Checkpoint: $HUMANFIELD_DEEPHUMAN, else the shipped one."""
    import numpy as np

    from humanfield.body import BodyParams, load_body_model
    from humanfield.data.engine import EngineConfig, TrainingDataEngine
    from humanfield.fields import MeshField
    from humanfield.fields.residual import ResidualField
    from humanfield.fit.dressed import dressed_from_mask
    from humanfield.fit.reconstruct import default_detail_checkpoint
    from humanfield.metrics import chamfer_distance, iou_zshift
    from humanfield.models.deephuman_data import Detailer, examples_from_engine, unpack
    from humanfield.render.raster import parity_occupancy

    import os

    ckpt = os.environ.get("HUMANFIELD_DEEPHUMAN") or str(default_detail_checkpoint())
    det = Detailer.load(ckpt)
    cfg = det.data if body_kind is None else __import__("dataclasses").replace(det.data, body=body_kind)
    model = load_body_model("anny")
    outputs = ("mask", "vertices") + (("keypoints",) if cfg.body == "fitted" else ())
    eng = TrainingDataEngine(model, EngineConfig(width=cfg.width, height=cfg.height, outputs=outputs, batch_size=cfg.batch,
                                                 split="test", dressed=1.0, perturb=0.0), seed=7)  # fmt: skip
    dataclasses_replace = __import__("dataclasses").replace
    cfg_all_dressed = dataclasses_replace(cfg, dressed=1.0)
    faces = model.faces
    rows = []
    k = 0
    while len(rows) < count:
        for ex in examples_from_engine(model, eng, k, cfg_all_dressed, extras=True):
            if len(rows) >= count:
                break
            cam = ex["camera"]
            truth = unpack(ex["truth"], cfg.volume_shape)
            body = unpack(ex["body"], cfg.volume_shape)
            res = det.predict(ex["estimate"], faces, model.semantics, cam, ex["mask"], refine=det.has_refiner, parts=model.part, image=ex.get("photo"))
            # The Detailer re-derives the body's voxels from the world-frame estimate; the round
            # trip through the camera can flip a voxel where a parity ray grazes an edge.
            differ = int((res.body != body.numpy()).sum())
            assert differ <= 1e-3 * body.numel(), f"the Detailer's body differs from the example's in {differ} voxels"
            # Today's outline residual on the same body estimate and mask.
            with torch.no_grad():
                ep = ex["estimate_params"]
                rest = model(BodyParams(torch.zeros(1, 3), torch.zeros_like(ep.body_pose), torch.zeros(1, 3), ep.shape)).vertices[0]
            mlp, offsets, _ = dressed_from_mask(ex["estimate"], faces, model.semantics, rest, model.part, cam, ex["mask"])
            field = ResidualField(MeshField(ex["estimate"][None].float(), faces, model.semantics.float(), model.part), mlp)
            origin, voxel = torch.from_numpy(res.origin).float(), res.voxel
            idx = torch.stack(torch.meshgrid(*[torch.arange(n, dtype=torch.float32) for n in cfg.volume_shape], indexing="ij"), -1).reshape(-1, 3)
            pc = origin + voxel * idx
            pw = (pc - cam.t[0]) @ cam.R[0]
            with torch.no_grad():
                sdf = torch.cat([field.query(pw[i : i + 65536][None], with_semantics=False).sdf[0] for i in range(0, pw.shape[0], 65536)])
            outline = (sdf < 0).reshape(cfg.volume_shape)
            outline_sdf = sdf.reshape(cfg.volume_shape)
            pred = torch.from_numpy(res.occupancy)
            tw = ex["truth_vertices"].float()
            true_c = cam.world_to_camera(tw[None])[0]
            row = {"seed_batch": k, "body_voxels_differ": differ}
            # The erasure of thin parts (the first run's failure): the share of the input body's
            # voxels that vol2vol keeps, overall, in the body's lowest 30 % of rows (lower legs,
            # feet) and its top 10 % (the head). Y points down.
            ys = torch.nonzero(body.any(0).any(1))[:, 0]
            y0, y1 = int(ys.min()), int(ys.max())
            for part, sel in (("all", slice(None)), ("lower", slice(int(y0 + 0.7 * (y1 - y0)), None)), ("head", slice(0, int(y0 + 0.1 * (y1 - y0)) + 1))):
                b = body[:, sel]
                for name, occ in (("outline", outline), ("vol2vol", pred)):
                    row[f"{name}_body_kept_{part}"] = float((b & occ[:, sel]).sum()) / max(int(b.sum()), 1)
            from skimage.measure import marching_cubes

            def mesh_of(occ):
                p = np.pad(occ.numpy().astype(np.float32), 1)
                v, f, _, _ = marching_cubes(p, level=0.5, spacing=(voxel,) * 3, gradient_direction="ascent")
                return torch.from_numpy(v.copy()).float() + origin - voxel, torch.from_numpy(f.astype(np.int64))

            est_c = cam.world_to_camera(ex["estimate"][None].float())[0]
            if fine:  # the 128 grid: voxel / 2, centres at origin - voxel / 4 + j voxel / 2 (trilinear, align_corners=False)
                shape2 = tuple(2 * n for n in cfg.volume_shape)
                o2, v2 = origin - 0.25 * voxel, 0.5 * voxel
                up = lambda a: torch.nn.functional.interpolate(torch.as_tensor(a).float()[None, None], scale_factor=2, mode="trilinear", align_corners=False)[0, 0]  # noqa: E731
                truth2 = parity_occupancy((true_c - o2) / v2, faces, shape2)
                est_c2 = cam.world_to_camera(ex["estimate"][None].float())[0]
                for name, occ2 in (("body", parity_occupancy((est_c2 - o2) / v2, faces, shape2)), ("outline", up(outline_sdf) < 0),
                                   ("vol2vol", up(res.probability) >= res.threshold)):  # fmt: skip
                    row[f"{name}_iou_zshift_128"] = float(iou_zshift(occ2, truth2)[0])
            variants = [("body", body, (est_c, faces)), ("outline", outline, mesh_of(outline)), ("vol2vol", pred, mesh_of(pred))]
            if det.has_refiner:  # the same occupancy, its visible side moved by the refined normals
                fm = res.mesh()
                variants.append(("full", pred, (cam.world_to_camera(fm.vertices[None].float())[0], fm.faces)))
                row["full_normal_deg_before"], row["full_normal_deg_after"] = res.refine_info["normal_deg_before"], res.refine_info["normal_deg_after"]
            for name, occ, mesh in variants:
                row[f"{name}_iou_zshift"] = float(iou_zshift(occ, truth)[0])
                pv, pf = mesh
                g = torch.Generator().manual_seed(1)
                from humanfield.geometry import sample_surface

                ps = sample_surface(pv.double(), pf, 20000, generator=g)[0].float()
                ts = sample_surface(true_c.double(), faces, 20000, generator=g)[0].float()
                row[f"{name}_p2s_cm"] = 100 * float(MeshField(pv, pf).query(ts[None], with_semantics=False).sdf.abs().mean())
                row[f"{name}_chamfer_l1_cm"] = 100 * float(chamfer_distance(ps, ts, norm="l1"))
                a, b, sc = _scaled_surface_distance(pv, pf, true_c, faces, outer=False)  # issue 15's figures: the meshes as they are
                row[f"{name}_scaled_pred_to_true_cm"], row[f"{name}_scaled_true_to_pred_cm"], row[f"{name}_scale"] = 100 * a, 100 * b, sc
            rows.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
        k += 1
    res = {"case": f"deephuman-{count}" + (f"-{body_kind}" if body_kind else ""), "checkpoint": ckpt, "trained_on": det.data.body, "examples": len(rows), "threshold": float(det.meta.get("threshold", 0.5)),
           "data": __import__("dataclasses").asdict(cfg)}  # fmt: skip
    for key in rows[0]:
        if key != "seed_batch":
            res[f"mean_{key}"] = float(np.mean([r[key] for r in rows]))
    res["per_example"] = rows
    return res


def case_deephuman_noise(batches: int = 3) -> dict:
    """How far vol2vol's perturbed body estimates lie from the truth, per pose-noise level, in the
    photo benchmark's terms (COCO-17 PA-MPJPE and pelvis-aligned MPJPE, PA-PVE; mm), to match
    the training data's errors to the photo fit's measured ones: ``batches`` x 8 people of the
    engine's "test" subjects (seed 7), the phenotype noise fixed at 0.05."""
    import numpy as np

    from humanfield.body import BodyParams, load_body_model
    from humanfield.data.engine import EngineConfig, TrainingDataEngine
    from humanfield.metrics import pa_mpjpe
    from humanfield.models.deephuman_data import perturb_body
    from humanfield.models.imphmr import POSE_JOINTS

    model = load_body_model("anny")
    eng = TrainingDataEngine(model, EngineConfig(width=192, height=256, outputs=("mask",), batch_size=8, split="test", dressed=0.0, perturb=0.0), seed=7)
    joints = [model.joint_names.index(n) for n in POSE_JOINTS]
    data = [eng.batch(k) for k in range(batches)]
    res: dict = {"case": f"deephuman-noise-{batches}", "people": 8 * batches, "levels": {}}
    for noise in (0.03, 0.04, 0.05, 0.06, 0.08):
        g = torch.Generator().manual_seed(0)
        pa, pel, pv = [], [], []
        for b in data:
            p = BodyParams(b["global_orient"], b["body_pose"], b["transl"], b["shape"])
            with torch.no_grad():
                o, oe = model(p), model(perturb_body(p, g, joints, noise, 0.05))
            for i in range(p.body_pose.shape[0]):
                tj, ej = o.keypoints["coco17"][i].double(), oe.keypoints["coco17"][i].double()
                pa.append(1000 * float(pa_mpjpe(ej, tj)))
                pv.append(1000 * float(pa_mpjpe(oe.vertices[i].double(), o.vertices[i].double())))
                tp, ep = 0.5 * (tj[11] + tj[12]), 0.5 * (ej[11] + ej[12])
                pel.append(1000 * float(((ej - ep) - (tj - tp)).norm(dim=-1).mean()))
        res["levels"][str(noise)] = {"pa_mpjpe_mm": float(np.mean(pa)), "mpjpe_pelvis_mm": float(np.mean(pel)), "pa_pve_mm": float(np.mean(pv))}
        print(json.dumps({str(noise): res["levels"][str(noise)]}), file=sys.stderr, flush=True)
    return res


def case_deephuman_real() -> dict:
    """DeepHuman on the real photo with a hand-made mask (testdata's ryota): ``reconstruct`` with
    ``--detail`` none (the outline residual), vol2vol and, with a trained normal refinement,
    full. Per variant: the silhouette IoU against the hand mask of the dressed layer and of
    ``detailed.ply``, the stage seconds, and every output ($HUMANFIELD_CACHE_DIR/deephuman_real/VARIANT/).
    Checkpoint: $HUMANFIELD_DEEPHUMAN, else the shipped one."""
    import os

    import numpy as np
    from PIL import Image

    from humanfield.body import load_body_model
    from humanfield.fit.reconstruct import (ReconstructConfig, _upsample_mask, default_detail_checkpoint, mask_iou, reconstruct, render_camera,
                                            write_outputs)  # fmt: skip
    from humanfield.models.deephuman_data import Detailer
    from humanfield.observe.photo import MediapipeDetector, load_photo
    from humanfield.render.raster import render_mesh

    ckpt = os.environ.get("HUMANFIELD_DEEPHUMAN") or str(default_detail_checkpoint())
    model = load_body_model("anny")
    det = MediapipeDetector()
    photo = load_photo(TESTDATA / "photos" / "ryota.png")
    gt = np.asarray(Image.open(TESTDATA / "photos" / "ryota_mask.png"))
    gt = (gt[..., 0] if gt.ndim == 3 else gt) > 127
    from humanfield.paths import cache_dir

    out_dir = cache_dir() / "deephuman_real"
    res: dict = {"case": "deephuman-real", "checkpoint": ckpt, "photo": "ryota.png"}
    variants = ["none", "vol2vol"] + (["full"] if Detailer.load(ckpt).has_refiner else [])
    for detail in variants:
        t = time.perf_counter()
        rec = reconstruct(photo, model, det, ReconstructConfig(detail=detail, detail_checkpoint=ckpt))
        row = {"seconds": time.perf_counter() - t, "stage_seconds": rec.report["seconds"], "dressed_iou_vs_hand_mask": mask_iou(rec.dressed_hit, gt),
               "body_iou_vs_hand_mask": mask_iou(rec.body_hit, gt)}  # fmt: skip
        if rec.detail_mesh is not None:
            hit = render_mesh(rec.detail_mesh.vertices.float(), rec.detail_mesh.faces, render_camera(rec.camera)).hit[0].numpy()
            row["detailed_iou_vs_hand_mask"] = mask_iou(_upsample_mask(hit, rec.camera.width, rec.camera.height), gt)
            row["detail"] = rec.report["detail"]
        write_outputs(rec, out_dir / detail)
        res[detail] = row
        print(json.dumps({detail: row}, default=float), file=sys.stderr, flush=True)
    return res


def case_deephuman_speed(runs: int = 3) -> dict:
    """DeepHuman's networks at batch 1, untrained (timing needs no weights): vol2vol at the
    paper's 128 x 192 x 128 volume (target <= 1.5 s on this CPU; the paper: 147 ms on a TITAN X)
    and at the 64 x 96 x 64 training size, with and without the image fusion, and one training
    step (forward and backward) at 64 x 96 x 64; the normal refinement at 384 x 256. Median
    seconds of ``runs`` after a warm-up."""
    import numpy as np

    from humanfield.models.deephuman import DeepHuman, DeepHumanConfig, Vol2Vol, weighted_bce

    def median_s(fn):
        fn()
        ts = []
        for _ in range(runs):
            t = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t)
        return float(np.median(ts))

    res: dict = {"case": "deephuman-speed", "threads": torch.get_num_threads(), "runs": runs}
    for vft in (True, False):
        net = Vol2Vol(DeepHumanConfig(vft=vft)).eval()
        for X, Y, Z in ((128, 192, 128), (64, 96, 64)):
            vol, img = torch.zeros(1, 4, Z, Y, X), torch.zeros(1, 4, Y, X)
            with torch.no_grad():
                res[f"vol2vol_{'vft' if vft else 'plain'}_{X}x{Y}x{Z}_s"] = median_s(lambda: net(vol, img))
    net = Vol2Vol(DeepHumanConfig()).train()
    opt = torch.optim.Adam(net.parameters(), 2e-4)
    vol, img, y = torch.rand(1, 4, 64, 96, 64), torch.rand(1, 4, 96, 64), torch.rand(1, 64, 96, 64) > 0.9

    def step():
        loss = weighted_bce(net(vol, img)[:, 0], y)
        opt.zero_grad()
        loss.backward()
        opt.step()

    res["vol2vol_train_step_64x96x64_s"] = median_s(step)
    full = DeepHuman().eval()
    with torch.no_grad():
        res["normal_refiner_384x256_s"] = median_s(lambda: full.refiner(torch.zeros(1, 4, 384, 256), torch.zeros(1, 3, 384, 256)))
    res["parameters"] = sum(p.numel() for p in full.parameters())
    res.update(_detailer_speed(runs, median_s))
    return res


def _detailer_speed(runs: int, median_s) -> dict:
    """The whole detail step as ``reconstruct`` runs it, warm, on a held-out person rendered by
    the project (make_photo seed 503, its true mask): the outline layer's offsets
    (``outline_offsets``, blended in), the checkpoint's ``Detailer.predict``
    (inputs, vol2vol, a residual checkpoint's 128 x 192 x 128 output, the refinement's normal
    map when trained) and ``mesh()`` (marching cubes, the visible side's move). Checkpoint:
    $HUMANFIELD_DEEPHUMAN, else the shipped one."""
    import os

    from humanfield.body import BodyParams, load_body_model
    from humanfield.data.synthetic import make_photo
    from humanfield.fit.dressed import outline_offsets
    from humanfield.fit.reconstruct import default_detail_checkpoint
    from humanfield.models.deephuman_detail import Detailer

    ckpt = os.environ.get("HUMANFIELD_DEEPHUMAN") or str(default_detail_checkpoint())
    det = Detailer.load(ckpt)
    model = load_body_model("anny")
    sp = make_photo(model, 503, poses="mocap", split="test", yaw_range=0.0, outfit=("shirt", "trousers"))
    with torch.no_grad():
        out = model(sp.params)
    mask = sp.mask.astype("float32")
    refine = det.has_refiner
    last = {}

    with torch.no_grad():
        rest = model(BodyParams(torch.zeros(1, 3), torch.zeros_like(sp.params.body_pose), torch.zeros(1, 3), sp.params.shape)).vertices[0]

    def step():
        t = time.perf_counter()
        offsets, _ = outline_offsets(out.vertices[0], out.faces, rest, out.part, sp.camera, mask)  # as reconstruct blends it in
        t_outline = time.perf_counter() - t
        r = det.predict(out.vertices[0], out.faces, out.semantics, sp.camera, mask, refine=refine, parts=out.part, outline=offsets, image=sp.rgb)
        t = time.perf_counter()
        r.mesh()
        last.update(r.seconds, mesh=time.perf_counter() - t, outline_offsets=t_outline, grid=list(r.probability.shape))

    total = median_s(step)
    return {"detailer_checkpoint": ckpt, "detailer_refine": refine, "detailer_grid": last["grid"], "detailer_total_s": total,
            "detailer_last_run_s": {k: round(v, 3) for k, v in last.items() if k != "grid"}}  # fmt: skip


def case_mask_error() -> dict:
    """How far the detector's person mask falls short of a hand-made one, the visual hull's
    dilation (issue 36): for ryota.png (its hand mask) and every labelled person of photos_coco
    with a polygon (the detector run on the box, as ``regress`` does), the hand mask's pixels
    outside the detector's mask (>= 0.5) and their distance to it, over the person's height
    (the hand mask's rows). The hull must be dilated by about the 95th percentile."""
    import numpy as np
    from PIL import Image
    from scipy.ndimage import distance_transform_edt

    from areas.photo import _coco_mask
    from humanfield.observe.photo import MediapipeDetector, load_photo, observe_photo

    det = MediapipeDetector()
    cases = [("ryota.png", TESTDATA / "photos" / "ryota.png", np.asarray(Image.open(TESTDATA / "photos" / "ryota_mask.png")) > 127, None)]
    coco = json.loads((TESTDATA / "photos_coco" / "test_coco.json").read_text())
    files = {im["id"]: im["file_name"] for im in coco["images"]}
    for ann in coco["annotations"]:
        if not isinstance(ann.get("segmentation"), list) or ann.get("iscrowd") or ann["area"] < 4000:
            continue
        path = TESTDATA / "photos_coco" / files[ann["image_id"]]
        im = next(i for i in coco["images"] if i["id"] == ann["image_id"])
        x, y, w, h = ann["bbox"]
        cases.append((f"{path.name}#{ann['id']}", path, _coco_mask(ann, im["height"], im["width"]), (x, y, x + w, y + h)))
    rows = []
    for name, path, hand, box in cases:
        obs = observe_photo(load_photo(path), det, bbox=box)
        if obs.mask is None:
            rows.append({"photo": name, "detected": False})
            continue
        m = np.asarray(obs.mask) >= 0.5
        if m.shape != hand.shape:
            m = np.asarray(Image.fromarray(m.astype(np.uint8) * 255).resize(hand.shape[::-1], Image.NEAREST)) > 127
        rows_any = np.nonzero(hand.any(1))[0]
        height = float(rows_any.max() - rows_any.min() + 1)
        dist = distance_transform_edt(~m)[hand & ~m] / height
        rows.append({"photo": name, "detected": True, "hand_outside_detector": float((hand & ~m).sum() / hand.sum()),
                     "detector_outside_hand": float((m & ~hand).sum() / m.sum()),
                     "iou": float((hand & m).sum() / (hand | m).sum()),
                     "p50_over_height": float(np.percentile(dist, 50)) if dist.size else 0.0,
                     "p95_over_height": float(np.percentile(dist, 95)) if dist.size else 0.0, "height_px": height})  # fmt: skip
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    ok = [r for r in rows if r["detected"]]
    return {"case": "deephuman-mask-error", "rows": rows, "photos": len(ok),
            "mean_p95_over_height": float(np.mean([r["p95_over_height"] for r in ok])),
            "max_p95_over_height": float(np.max([r["p95_over_height"] for r in ok])),
            "mean_hand_outside_detector": float(np.mean([r["hand_outside_detector"] for r in ok]))}


LIMB_PARTS = ("lowerleg_l", "lowerleg_r", "foot_l", "foot_r", "head")


def _limb_voxels(model, est_c: torch.Tensor, body: torch.Tensor, origin: torch.Tensor, voxel: float) -> torch.Tensor:
    """(X, Y, Z) bool: the body's voxels whose nearest body point lies on the lower legs, feet or
    head (Anny's part labels, nearest corner of the closest triangle)."""
    from humanfield.body.parts import PART_NAMES
    from humanfield.fields import MeshField

    idx = body.nonzero()
    part = MeshField(est_c.float(), model.faces, None, model.part).query((origin + voxel * idx.float())[None], with_semantics=True).part[0]
    sel = torch.zeros(len(PART_NAMES), dtype=torch.bool)
    sel[[PART_NAMES.index(n) for n in LIMB_PARTS]] = True
    out = torch.zeros_like(body)
    out[tuple(idx[sel[part]].T)] = True
    return out


def case_deephuman_fine(count: int = 32, body: str = "fitted", outline: bool = True) -> dict:
    """Issue 36's held-out table: DeepHuman at 128 x 192 x 128 on held-out engine people (the
    "test" mocap subjects, seed 7, all dressed, outfits and views all round) given the photo
    pipeline's own fit of each render (``body="fitted"``: the fits are kept in
    benchmarks/results/deephuman_fits/, so reruns and other checkpoints see the same bodies),
    against the body (the floor) and the outline residual (``dressed_from_mask`` on the same
    fit and mask: today's ``--detail none``). Per variant: IoU with z-shift at 128 x 192 x 128
    (the truth and the body voxelised there exactly; the outline's field sampled on the
    64 x 96 x 64 grid and upsampled trilinearly; vol2vol: a residual checkpoint's own fine
    output, an older one's probability upsampled), the mean surface distance both ways after
    the best scale about the camera centre (cm), and the share of the body's lower-leg, foot
    and head voxels kept. ``body="truth"``: the same people given their true naked bodies
    instead of the fits (the network's own limit, apart from the fit's errors). ``outline``:
    the Detailer blends in the outline layer's offsets, as ``reconstruct`` does (False: the
    network alone, as before issue 36's fourth session). Checkpoint:
    $HUMANFIELD_DEEPHUMAN, else the shipped one."""
    import dataclasses
    import os

    import numpy as np
    from skimage.measure import marching_cubes

    from humanfield.body import BodyParams
    from humanfield.fields import MeshField
    from humanfield.fields.residual import ResidualField
    from humanfield.fit.dressed import dressed_from_mask, outline_offsets
    from humanfield.fit.reconstruct import default_detail_checkpoint
    from humanfield.metrics import iou_zshift
    from humanfield.models.deephuman_data import Detailer, examples_from_engine
    from humanfield.models.deephuman_detail import fine_grid
    from humanfield.render.raster import parity_occupancy

    ckpt = os.environ.get("HUMANFIELD_DEEPHUMAN") or str(default_detail_checkpoint())
    det = Detailer.load(ckpt)
    cfg, model, eng, fits = _held_out_fits(det)
    if body not in ("fitted", "truth"):
        raise ValueError(f"body must be 'fitted' or 'truth', got {body!r}")
    cfg = dataclasses.replace(cfg, body=body)
    faces = model.faces
    rows = []
    k = 0
    t_all = time.perf_counter()
    while len(rows) < count:
        for ex in examples_from_engine(model, eng, k, cfg, extras=True, fit_cache=fits):
            if len(rows) >= count:
                break
            cam = ex["camera"]
            with torch.no_grad():
                ep = ex["estimate_params"]
                rest = model(BodyParams(torch.zeros(1, 3), torch.zeros_like(ep.body_pose), torch.zeros(1, 3), ep.shape)).vertices[0]
            t0 = time.perf_counter()
            # As reconstruct runs it: the outline layer's offsets blended in (outline=).
            offsets, _ = outline_offsets(ex["estimate"], faces, rest, model.part, cam, ex["mask"])
            res = det.predict(ex["estimate"], faces, model.semantics, cam, ex["mask"], refine=det.has_refiner, parts=model.part, image=ex.get("photo"),
                              outline=offsets if outline else None)  # fmt: skip
            seconds = time.perf_counter() - t0
            level = res.threshold
            shape = cfg.volume_shape
            origin, voxel = torch.from_numpy(np.asarray(ex["origin"])).float(), float(ex["voxel"])
            o2, v2, shape2 = fine_grid(origin, voxel, shape, 2)
            est_c = cam.world_to_camera(ex["estimate"][None].float())[0]
            true_c = cam.world_to_camera(ex["truth_vertices"][None].float())[0]
            truth2 = parity_occupancy((true_c - o2) / v2, faces, shape2)
            body2 = parity_occupancy((est_c - o2) / v2, faces, shape2)
            if res.probability.shape == tuple(shape2):
                pred2 = torch.from_numpy(res.occupancy)
            else:
                up = torch.nn.functional.interpolate(torch.from_numpy(res.probability)[None, None], scale_factor=2, mode="trilinear", align_corners=False)[0, 0]
                pred2 = up >= res.threshold
            # The outline residual on the same fit and mask, its field on the coarse grid.
            mlp, _, _ = dressed_from_mask(ex["estimate"], faces, model.semantics, rest, model.part, cam, ex["mask"])
            field = ResidualField(MeshField(ex["estimate"][None].float(), faces, model.semantics.float(), model.part), mlp)
            idx = torch.stack(torch.meshgrid(*[torch.arange(n, dtype=torch.float32) for n in shape], indexing="ij"), -1).reshape(-1, 3)
            pw = (origin + voxel * idx - cam.t[0]) @ cam.R[0]
            with torch.no_grad():
                sdf = torch.cat([field.query(pw[i : i + 65536][None], with_semantics=False).sdf[0] for i in range(0, pw.shape[0], 65536)])
            out_sdf = torch.nn.functional.interpolate(sdf.reshape(shape)[None, None], scale_factor=2, mode="trilinear", align_corners=False)[0, 0]
            outline2 = out_sdf < 0

            def mesh_of(vol, level):
                p = np.pad(vol.numpy().astype(np.float32), 1, constant_values=float(vol.max()) if level == 0.0 else 0.0)
                v, f, _, _ = marching_cubes(p, level=level, spacing=(v2,) * 3, gradient_direction="descent" if level == 0.0 else "ascent")
                return torch.from_numpy(v.copy()).float() + o2 - v2, torch.from_numpy(f.astype(np.int64))

            fm = res.mesh()
            variants = [("body", body2, (est_c, faces)), ("outline", outline2, mesh_of(out_sdf, 0.0)),
                        ("vol2vol", pred2, (cam.world_to_camera(fm.vertices[None].float())[0], fm.faces))]  # fmt: skip
            limbs = _limb_voxels(model, est_c, body2, o2, v2)
            row = {"seed_batch": k, "dressed": bool(ex["dressed"]), "detail_seconds": seconds}
            for name, occ, (pv, pf) in variants:
                row[f"{name}_iou_zshift_128"] = float(iou_zshift(occ, truth2)[0])
                a, b, sc = _scaled_surface_distance(pv, pf, true_c, faces)
                row[f"{name}_scaled_pred_to_true_cm"], row[f"{name}_scaled_true_to_pred_cm"] = 100 * a, 100 * b
                if name == "vol2vol":  # also as measured before the outer surface (the meshes as they are)
                    a, b, _ = _scaled_surface_distance(pv, pf, true_c, faces, outer=False)
                    row[f"{name}_mesh_scaled_pred_to_true_cm"], row[f"{name}_mesh_scaled_true_to_pred_cm"] = 100 * a, 100 * b
                row[f"{name}_limbs_kept"] = float((occ & limbs).sum() / max(int(limbs.sum()), 1))
                row[f"{name}_body_kept"] = float((occ & body2).sum() / max(int(body2.sum()), 1))
            rows.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
        k += 1
    res = {"case": f"deephuman-fine-{count}" + ("" if body == "fitted" else f"-{body}") + ("" if outline else "-network-only"), "checkpoint": ckpt,
           "body": body, "outline_blend": outline, "examples": len(rows), "threshold": float(level),
           "residual": det.residual, "seconds": time.perf_counter() - t_all, "data": dataclasses.asdict(cfg)}  # fmt: skip
    for key in rows[0]:
        if key not in ("seed_batch", "dressed"):
            res[f"mean_{key}"] = float(np.mean([r[key] for r in rows]))
    res["vol2vol_beats_outline"] = int(sum(r["vol2vol_iou_zshift_128"] > r["outline_iou_zshift_128"] for r in rows))
    res["per_example"] = rows
    return res


def case_deephuman_train_gap(count: int = 32) -> dict:
    """What the shipped vol2vol makes of its own training examples against held-out ones, as the
    campaign's curve measures them (64 x 96 x 64, IoU with z-shift at the checkpoint's level
    and the best of the campaign's levels; no rules after the network): the first ``count``
    training examples (the photo fits committed in campaigns/deephuman_v2/fits) and the first
    ``count`` validation ones (the "test" mocap subjects). Training IoU far above held-out means
    more data would help; both low means the inputs leave the surface undetermined."""
    import dataclasses
    import os

    import numpy as np

    from humanfield.body import load_body_model
    from humanfield.fit.reconstruct import default_detail_checkpoint
    from humanfield.metrics import iou_zshift
    from humanfield.models.deephuman import load_network
    from humanfield.models.deephuman_data import load_examples, make_examples
    from humanfield.models.deephuman_train import THRESHOLDS, Vol2VolRun, _Inputs
    from humanfield.paths import cache_dir

    root = pathlib.Path(__file__).resolve().parents[2]
    run = Vol2VolRun.from_dict(json.loads((root / "campaigns" / "deephuman_v2" / "config.json").read_text()))
    ckpt = os.environ.get("HUMANFIELD_DEEPHUMAN") or str(default_detail_checkpoint())
    net, meta = load_network(ckpt)
    net.eval()
    level = float(meta.get("threshold", 0.5))  # the level the Detailer uses
    model = load_body_model("anny")
    data_dir = cache_dir() / "deephuman_v2_examples"
    fits = root / run.train.fit_cache
    res: dict = {"case": f"deephuman-train-gap-{count}", "checkpoint": ckpt, "level": level, "data": dataclasses.asdict(run.data)}
    for split, seed in (("train", run.train.data_seed), ("test", run.train.val_seed)):
        paths = make_examples(model, data_dir, count, split, seed, run.data, shard=16, fit_cache=fits)
        inputs = _Inputs(load_examples(paths)[:count], run.data.volume_shape, model.faces, model.semantics, True)
        ious = {t: [] for t in THRESHOLDS}
        with torch.no_grad():
            for i in range(len(inputs)):
                vol, img, truth = inputs.batch([i])
                p = torch.sigmoid(net.vol2vol(vol, img)[0, 0]).permute(2, 1, 0)
                t = truth[0].permute(2, 1, 0)
                for th in THRESHOLDS:
                    ious[th].append(float(iou_zshift(p >= th, t)[0]))
        mean = {th: float(np.mean(v)) for th, v in ious.items()}
        res[f"{split}_iou_zshift_at_level"] = mean.get(level, float("nan"))
        res[f"{split}_iou_zshift_best"] = max(mean.values())
        res[f"{split}_examples"] = len(inputs)
        print(json.dumps({split: mean}), file=sys.stderr, flush=True)
    return res


def case_deephuman_ceiling(count: int = 32) -> dict:
    """The residual design's ceiling on issue 36's held-out table (the same 32 people and fits
    as ``deephuman-fine``): the best occupancy any network output can give, the truth plus the
    body's core that no output removes (voxels deeper than the removal bound less the surface
    level's offset, 1.1 cm at 0.25; with and without the 1 cm part bounds), IoU with z-shift at
    128 x 192 x 128. Below 1 only where the fit's body pokes out of the true person."""
    import os

    import numpy as np

    from humanfield.fit.reconstruct import default_detail_checkpoint
    from humanfield.metrics import iou_zshift
    from humanfield.models.deephuman import SDF_CLAMP
    from humanfield.models.deephuman_data import Detailer, examples_from_engine
    from humanfield.models.deephuman_detail import PART_BOUNDS, body_sdf, fine_body_sdf, fine_grid, part_removal_scale
    from humanfield.render.raster import parity_occupancy

    ckpt = os.environ.get("HUMANFIELD_DEEPHUMAN") or str(default_detail_checkpoint())
    det = Detailer.load(ckpt)
    cfg, model, eng, fits = _held_out_fits(det)
    thr = float(det.meta.get("threshold", 0.5))
    bound, level = det.net.cfg.removal_bound, det.net.cfg.temperature * float(np.log((1 - thr) / thr))
    rows, k = [], 0
    while len(rows) < count:
        for ex in examples_from_engine(model, eng, k, cfg, extras=True, fit_cache=fits):
            if len(rows) >= count:
                break
            cam = ex["camera"]
            origin, voxel = torch.from_numpy(np.asarray(ex["origin"])).float(), float(ex["voxel"])
            o2, v2, shape2 = fine_grid(origin, voxel, cfg.volume_shape, 2)
            est_c = cam.world_to_camera(ex["estimate"][None].float())[0]
            true_c = cam.world_to_camera(ex["truth_vertices"][None].float())[0]
            truth2 = parity_occupancy((true_c - o2) / v2, model.faces, shape2)
            body = parity_occupancy((est_c - origin) / voxel, model.faces, cfg.volume_shape)
            body2 = parity_occupancy((est_c - o2) / v2, model.faces, shape2)
            sdf2 = fine_body_sdf(est_c, model.faces, body2, body_sdf(est_c, model.faces, body, origin, voxel, SDF_CLAMP), o2, v2)
            scale = part_removal_scale(est_c, model.faces, model.part, sdf2, o2, v2, PART_BOUNDS, bound)
            row = {"seed_batch": k, "body_iou_zshift_128": float(iou_zshift(body2, truth2)[0])}
            for name, b in (("ceiling", torch.full_like(sdf2, bound)), ("ceiling_part_bounds", bound * scale)):
                row[f"{name}_iou_zshift_128"] = float(iou_zshift(truth2 | (sdf2 < level - b), truth2)[0])
            rows.append(row)
        k += 1
    res = {"case": f"deephuman-ceiling-{count}", "checkpoint": ckpt, "examples": len(rows), "level_offset_m": level}
    for key in rows[0]:
        if key != "seed_batch":
            res[f"mean_{key}"] = float(np.mean([r[key] for r in rows]))
    res["per_example"] = rows
    return res


DRESSED_CASES = (("profile, shirt and trousers", ("shirt", "trousers"), 90.0), ("shirt and trousers, 20 degrees off", ("shirt", "trousers"), 20.0),
                 ("skirt, 30 degrees off", ("shirt", "skirt", "long_hair"), 30.0))  # fmt: skip


def case_deephuman_dressed(seed: int = 503) -> dict:
    """Issue 36's dressed people: one held-out person (the pose set's test subjects, a population
    shape, seed 503 as the photo benchmark's pair) rendered by the project in our own garments
    (seen in profile in shirt and trousers; shirt and trousers 20 degrees off the front; a
    skirt and long hair 30 degrees off), through ``reconstruct`` (the real detector, the true
    focal length) with ``--detail none`` and with the checkpoint's detail (``full`` when it has
    a trained refinement). Per output (``body.ply``, ``dressed.ply``, ``detailed.ply``): the
    mean distance to the true dressed surface both ways (cm), as it is and after the best scale
    about the camera centre (single-view depth and size are one unknown). Checkpoint:
    $HUMANFIELD_DEEPHUMAN, else the shipped one."""
    import math
    import os

    from humanfield.body import load_body_model
    from humanfield.data.synthetic import make_photo
    from humanfield.fields import MeshField
    from humanfield.fit.reconstruct import ReconstructConfig, default_detail_checkpoint, reconstruct
    from humanfield.geometry import sample_surface
    from humanfield.models.deephuman_data import Detailer
    from humanfield.observe.photo import MediapipeDetector, Photo

    ckpt = os.environ.get("HUMANFIELD_DEEPHUMAN") or str(default_detail_checkpoint())
    detail = "full" if Detailer.load(ckpt).has_refiner else "vol2vol"
    model = load_body_model("anny")
    det = MediapipeDetector()
    rows = []

    def raw_distances(pv, pf, tv, tf, outer=True):
        pf, tf = _outer(pv, pf, outer), _outer(tv, tf, outer)
        g = torch.Generator().manual_seed(0)
        ps = sample_surface(pv.double(), pf, 20000, generator=g)[0].float()
        ts = sample_surface(tv.double(), tf, 20000, generator=g)[0].float()
        a = float(MeshField(tv.float(), tf).march(ps[None]).mean())
        b = float(MeshField(pv.float(), pf).march(ts[None]).mean())
        return a, b

    for name, outfit, turn in DRESSED_CASES:
        sp = make_photo(model, seed, poses="mocap", split="test", yaw_range=0.0, turn=math.radians(turn), outfit=outfit)
        true_c = sp.camera.world_to_camera(sp.dressed_vertices[None].float())[0]
        row = {"case": name, "outfit": "+".join(outfit), "turn_deg": turn}
        for variant in ("none", detail):
            t = time.perf_counter()
            rec = reconstruct(Photo(sp.rgb), model, det, ReconstructConfig(detail=variant, detail_checkpoint=ckpt, focal=float(sp.camera.fx[0])))
            row[f"{variant}_seconds"] = time.perf_counter() - t
            cam = rec.camera.to(dtype=torch.float32)
            meshes = {"body": (rec.output.vertices[0], rec.output.faces), "dressed": (rec.dressed_mesh.vertices, rec.dressed_mesh.faces)}
            if rec.detail_mesh is not None:
                meshes["detailed"] = (rec.detail_mesh.vertices, rec.detail_mesh.faces)
            for mname, (v, f) in meshes.items():
                if variant != "none" and mname == "body":
                    continue
                pc = cam.world_to_camera(v[None].float())[0]
                key = f"{mname}" if variant == "none" else f"{variant}_{mname}"
                a, b = raw_distances(pc, f, true_c, model.faces)
                sa, sb, sc = _scaled_surface_distance(pc, f, true_c, model.faces)
                row.update({f"{key}_to_true_cm": 100 * a, f"{key}_true_to_cm": 100 * b, f"{key}_scaled_to_true_cm": 100 * sa,
                            f"{key}_scaled_true_to_cm": 100 * sb, f"{key}_scale": sc})  # fmt: skip
                # The meshes as they are (every figure before 2026-12-24's fifth session).
                a, b = raw_distances(pc, f, true_c, model.faces, outer=False)
                sa, sb, _ = _scaled_surface_distance(pc, f, true_c, model.faces, outer=False)
                row.update({f"{key}_mesh_to_true_cm": 100 * a, f"{key}_mesh_true_to_cm": 100 * b, f"{key}_mesh_scaled_to_true_cm": 100 * sa,
                            f"{key}_mesh_scaled_true_to_cm": 100 * sb})  # fmt: skip
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    return {"case": "deephuman-dressed", "checkpoint": ckpt, "detail": detail, "seed": seed, "rows": rows}


def hand_masked_people() -> list[tuple]:
    """Every real photo with a hand-made mask: ryota.png (its hand mask) and the labelled people
    of photos_coco (their polygons; area >= 4000 px): (name, photo path, (H, W) bool hand mask,
    the person's box (u0, v0, u1, v1) or None)."""
    import numpy as np
    from PIL import Image

    from areas.photo import _coco_mask

    hand = np.asarray(Image.open(TESTDATA / "photos" / "ryota_mask.png")) > 127
    cases = [("ryota.png", TESTDATA / "photos" / "ryota.png", hand[..., 0] if hand.ndim == 3 else hand, None)]
    coco = json.loads((TESTDATA / "photos_coco" / "test_coco.json").read_text())
    images = {im["id"]: im for im in coco["images"]}
    for ann in coco["annotations"]:
        if not isinstance(ann.get("segmentation"), list) or ann.get("iscrowd") or ann["area"] < 4000:
            continue
        im = images[ann["image_id"]]
        x, y, w, h = ann["bbox"]
        m = _coco_mask(ann, im["height"], im["width"])
        cases.append((f"{im['file_name']}#{ann['id']}", TESTDATA / "photos_coco" / im["file_name"], m[..., 0] if m.ndim == 3 else m, (x, y, x + w, y + h)))
    return cases


def _held_out_fits(det):
    """Issue 36's held-out people as ``deephuman-fine`` sees them: (data config, body model,
    engine, fit cache) for the "test" mocap subjects, seed 7, all dressed, the photo fits kept in
    benchmarks/results/deephuman_fits/."""
    import dataclasses

    from humanfield.body import load_body_model
    from humanfield.data.engine import EngineConfig, TrainingDataEngine

    cfg = dataclasses.replace(det.data, body="fitted", dressed=1.0)
    model = load_body_model("anny")
    eng = TrainingDataEngine(model, EngineConfig(width=cfg.width, height=cfg.height, outputs=("mask", "vertices", "keypoints") + (("image",) if cfg.rgb else ()),
                                                 batch_size=cfg.batch, split="test", dressed=1.0, perturb=0.0,
                                                 shading="garments" if cfg.rgb else "person"), seed=7)  # fmt: skip
    return cfg, model, eng, pathlib.Path(__file__).resolve().parents[1] / "results" / "deephuman_fits"


def case_deephuman_real_masks(detail: str = "") -> dict:
    """Issue 36's real-photo check: ``reconstruct`` with ``--detail none`` (the outline residual)
    and with the checkpoint's detail (``full`` when it has a trained refinement, else vol2vol)
    on every real photo with a hand-made mask: ryota.png (its hand mask) and the labelled people
    of photos_coco (their polygons; the box handed to the detector, as ``regress`` does). Per
    photo: the silhouette IoU against the hand mask and against the detector's mask of
    ``dressed.ply`` (both variants) and of ``detailed.ply``. Checkpoint: $HUMANFIELD_DEEPHUMAN,
    else the shipped one."""
    import os

    import numpy as np

    from humanfield.body import load_body_model
    from humanfield.fit.reconstruct import ReconstructConfig, _upsample_mask, default_detail_checkpoint, mask_iou, reconstruct, render_camera
    from humanfield.models.deephuman_detail import Detailer
    from humanfield.observe.photo import MediapipeDetector, load_photo
    from humanfield.render.raster import render_mesh

    ckpt = os.environ.get("HUMANFIELD_DEEPHUMAN") or str(default_detail_checkpoint())
    detail = detail or ("full" if Detailer.load(ckpt).has_refiner else "vol2vol")
    model = load_body_model("anny")
    det = MediapipeDetector()
    rows = []
    for name, path, hand, box in hand_masked_people():
        row = {"photo": name}
        for variant in ("none", detail):
            try:
                rec = reconstruct(load_photo(path), model, det, ReconstructConfig(detail=variant, detail_checkpoint=ckpt, bbox=box))
            except Exception as exc:  # no person found: the row says so
                row[f"{variant}_error"] = str(exc)
                continue
            W, H = rec.camera.width, rec.camera.height
            dm = np.asarray(rec.observation.mask) >= 0.5
            meshes = {"dressed": rec.dressed_hit}
            if rec.detail_mesh is not None:
                hit = render_mesh(rec.detail_mesh.vertices.float(), rec.detail_mesh.faces, render_camera(rec.camera)).hit[0].numpy()
                meshes["detailed"] = _upsample_mask(hit, W, H)
            for mname, hit in meshes.items():
                if hit is None:
                    continue
                hit = _upsample_mask(np.asarray(hit, bool), hand.shape[1], hand.shape[0])
                key = mname if variant == "none" else f"{variant}_{mname}"
                row[f"{key}_iou_vs_hand"] = mask_iou(hit, hand)
                row[f"{key}_iou_vs_detector"] = mask_iou(hit, _upsample_mask(dm, hand.shape[1], hand.shape[0]))
        rows.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    res = {"case": "deephuman-real-masks", "checkpoint": ckpt, "detail": detail, "rows": rows}
    keys = sorted({k for r in rows for k in r if k.endswith(("_hand", "_detector"))})
    for k in keys:
        vals = [r[k] for r in rows if k in r]
        res[f"mean_{k}"] = float(np.mean(vals))
        res[f"count_{k}"] = len(vals)
    return res
