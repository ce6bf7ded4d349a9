"""Benchmarks (not tests): extraction, MeshField throughput, body forward/backward, rendering.

    .venv/bin/python benchmarks/run.py [--quick] [--out benchmarks/results/latest.json]

Each extraction case runs in a fresh subprocess so its peak memory (ru_maxrss) is its own.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import platform
import resource
import subprocess
import sys
import time

import torch


def _bodies(model, seed: int, poses: str = "uniform", count: int = 1):
    """Benchmark bodies: "uniform" (the hand-set sampler; the cases as first published) or
    "mocap" (held-out test-subject mocap poses, population shapes; case names end in -mocap)."""
    from humanfield.body import sample_bodies

    if poses == "uniform":
        return sample_bodies(model, count, seed=seed)
    from humanfield.data.poses import sample_people

    return sample_people(model, count, seed=seed, poses="mocap", split="test", yaw_range=0.0)


def _suffix(poses: str) -> str:
    return "" if poses == "uniform" else f"-{poses}"


def _body_field(seed: int = 0, poses: str = "uniform"):
    from humanfield.body import load_body_model
    from humanfield.fields import MeshField

    model = load_body_model()
    with torch.no_grad():
        out = model(_bodies(model, seed, poses))
    return MeshField.from_body(out), out


def case_extract(method: str, resolution: int, poses: str = "uniform") -> dict:
    from humanfield.extract import extract_mesh

    field, _ = _body_field(0, poses)
    extract_mesh(field, 32, method="octree")  # warm up kernels and tables
    field.query_count = 0
    t = time.perf_counter()
    r = extract_mesh(field, resolution, method=method)
    seconds = time.perf_counter() - t
    return {
        "case": f"extract-{method}-{resolution}{_suffix(poses)}",
        "seconds": seconds,
        "field_queries": r.stats["field_queries"],
        "vertices": r.stats["vertices"],
        "watertight": r.stats["watertight"],
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def case_meshfield(points: int) -> dict:
    import numpy as np
    import open3d as o3d

    from humanfield.geometry import sample_surface

    field, out = _body_field(seed=3)
    v = out.vertices[0]
    g = torch.Generator().manual_seed(0)
    pts, _, _, _ = sample_surface(v, out.faces, points, generator=g)
    pts = pts + torch.randn(pts.shape, generator=g) * 0.01
    res = {"case": f"meshfield-{points}", "points": points, "noise_m": 0.01}
    for mode in ("hybrid", "winding", "normal"):
        field.sign = mode
        field(pts[None, :5000], with_semantics=False)
        t = time.perf_counter()
        field(pts[None], with_semantics=False)
        res[f"humanfield_{mode}_s"] = time.perf_counter() - t
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.numpy().astype(np.float32)), o3d.core.Tensor(out.faces.numpy().astype(np.uint32)))
    q = o3d.core.Tensor(pts.numpy())
    scene.compute_signed_distance(q[:1000])
    t = time.perf_counter()
    scene.compute_signed_distance(q)
    res["open3d_s"] = time.perf_counter() - t
    res["speedup_hybrid_vs_open3d"] = res["open3d_s"] / res["humanfield_hybrid_s"]
    return res


def case_signs(seeds: int) -> dict:
    """Sign agreement of the hybrid and pseudo-normal signs with the winding number's, around
    2 x ``seeds`` posed bodies (uniform and mocap poses): 200k near points (2 cm noise) and 100k
    in the box 30 cm around each; points within 10 um of the surface are not counted."""
    from humanfield.fields import MeshField
    from humanfield.geometry import sample_surface

    res = {"case": f"signs-{seeds}", "points": 0, "hybrid_disagree": 0, "normal_disagree": 0}
    for seed in range(seeds):
        for poses in ("uniform", "mocap"):
            _, out = _body_field(seed=seed, poses=poses)
            v = out.vertices[0]
            g = torch.Generator().manual_seed(seed)
            p, _, _, _ = sample_surface(v, out.faces, 200_000, generator=g)
            near = p + torch.randn(p.shape, generator=g) * 0.02
            lo, hi = v.min(0).values - 0.3, v.max(0).values + 0.3
            pts = torch.cat([near, lo + (hi - lo) * torch.rand(100_000, 3, generator=g)])[None]
            w = MeshField.from_body(out, sign="winding")(pts, with_semantics=False).sdf[0]
            counted = w.abs() > 1e-5
            res["points"] += int(counted.sum())
            for mode in ("hybrid", "normal"):
                s = MeshField.from_body(out, sign=mode)(pts, with_semantics=False).sdf[0]
                res[f"{mode}_disagree"] += int(((torch.sign(s) != torch.sign(w)) & counted).sum())
    return res


def case_imphmr_speed(photos: int = 50) -> dict:
    """ImpHMR timings: the network from its input to body parameters at batch 1 (frames per
    second, median of 50 runs after 5) for feature maps of 1, 2, 4 and 6 rays a side (the
    seed's speed table; timing needs no trained weights), Baseline-PTN at 4; and ``regress``
    end to end on ``photos`` renders (detector included, the model loaded once)."""
    import dataclasses

    import numpy as np

    from humanfield.models.imphmr import ImpHMR, ImpHMRConfig, default_checkpoint

    torch.manual_seed(0)
    res: dict = {"case": f"imphmr-speed-{photos}", "threads": torch.get_num_threads()}
    base = ImpHMRConfig()
    x = torch.randn(1, 34, base.input_size, base.input_size)
    for field, rays in (("field", 1), ("field", 2), ("field", 4), ("field", 6), ("ptn", 4)):
        net = ImpHMR(dataclasses.replace(base, rays=rays, field=field)).eval()
        with torch.no_grad():
            for _ in range(5):
                net(x)
            ts = []
            for _ in range(50):
                t = time.perf_counter()
                net(x)
                ts.append(time.perf_counter() - t)
        res[f"{field}_rays{rays}_fps"] = 1.0 / float(np.median(ts))
    if default_checkpoint().is_file():
        # The shipped network (its lifting path included) and the regressor's inverse kinematics
        # onto the lifted landmarks, at batch 1 (median of 20 after 3).
        from humanfield.body import load_body_model
        from humanfield.models.imphmr import IK_STEPS, lift_ik, predict_params
        from humanfield.models.imphmr_train import BodyHead, load_network

        net, _ = load_network(default_checkpoint())
        head = BodyHead(load_body_model())
        xs = torch.rand(1, 34, net.cfg.input_size, net.cfg.input_size)
        tn, ti = [], []
        for k in range(23):
            t = time.perf_counter()
            p = predict_params(net, xs)
            t1 = time.perf_counter()
            if "lifted" in p:
                lift_ik(head, p, IK_STEPS)
            if k >= 3:
                tn.append(t1 - t)
                ti.append(time.perf_counter() - t1)
        res["shipped_network_fps"] = 1.0 / float(np.median(tn))
        res["shipped_ik_steps"], res["shipped_ik_ms_batch1"] = IK_STEPS, 1000 * float(np.median(ti))
        res["shipped_regressor_fps_batch1"] = 1.0 / (float(np.median(tn)) + float(np.median(ti)))
    if default_checkpoint().is_file() and photos:
        from humanfield.body import load_body_model
        from humanfield.data.synthetic import make_photo
        from humanfield.fit.photo import photo_camera
        from humanfield.models.imphmr import Regressor
        from humanfield.observe.photo import MediapipeDetector, NoPersonError, Photo, observe_photo

        from humanfield.metrics import pa_mpjpe

        model = load_body_model()
        reg = Regressor.load(model, __import__("os").environ.get("HUMANFIELD_IMPHMR"))
        sps = [make_photo(model, 500 + i, poses="mocap", split="test") for i in range(photos)]
        # "full": the default detector (the mirrored second pass, up to 4 people); "quick":
        # regress --quick (one pass, the first person found).
        # Detection as regress does it: every core, one detector per thread.
        from humanfield.observe.photo import observe_photos

        for mode, flip, people in (("full", True, 4), ("quick", False, 1)):
            t = time.perf_counter()
            found = observe_photos([Photo(sp.rgb) for sp in sps], lambda: MediapipeDetector(flip=flip, parallel=False), max_people=people)
            obs = [o for o in found if not isinstance(o, NoPersonError)]
            kept = [sp for sp, o in zip(sps, found) if not isinstance(o, NoPersonError)]
            t_det = time.perf_counter() - t
            cams = [photo_camera((sp.rgb.shape[1], sp.rgb.shape[0]), fov=55.0)[0] for sp in kept]
            t = time.perf_counter()
            bodies, timing = reg.predict(obs, cams)
            t_reg = time.perf_counter() - t
            errs = []
            with torch.no_grad():
                for sp, body, cam in zip(kept, bodies, cams):
                    rj = cam.world_to_camera(model(body).keypoints["coco17"].float())[0].double()
                    errs.append(1000 * float(pa_mpjpe(rj, sp.camera.world_to_camera(sp.coco17[None].float())[0].double())))
            res[mode] = {"photos": photos, "photos_without_a_person": photos - len(kept), "detect_s": t_det, "regress_s": t_reg,
                         "network_ms_batch": timing["network_ms"], "ik_steps": reg.ik_steps, "ik_ms_batch": timing["ik_ms"], "photos_per_second_end_to_end": photos / (t_det + t_reg),
                         "photos_per_second_without_detector": photos / t_reg, "regressor_pa_mpjpe_mm_mean": float(np.mean(errs))}  # fmt: skip
        # The CLI on the same photos as files, in-process (model loaded once): detection,
        # regression and every output written (params.json, body.ply, the overlay render).
        import tempfile

        from PIL import Image

        from humanfield.cli.main import main as cli

        with tempfile.TemporaryDirectory() as tmp:
            files = []
            for k, sp in zip(range(len(kept)), kept):
                files.append(f"{tmp}/p{k:03d}.png")
                Image.fromarray(sp.rgb).save(files[-1])
            t = time.perf_counter()
            rc = cli(["regress", *files, "--out", f"{tmp}/out", "--quick"])
            dt = time.perf_counter() - t
            res["cli_quick"] = {"photos": len(files), "exit": rc, "seconds": dt, "photos_per_second": len(files) / dt}
    return res


def _scaled_surface_distance(pred_v, pred_f, true_v, true_f, n: int = 20000) -> tuple[float, float, float]:
    """Mean distance both ways (pred -> true, true -> pred; metres) between two camera-frame
    meshes after the best scale s of the prediction about the camera centre (single-view depth
    and size are one unknown): golden-section search of s in [0.8, 1.25]. Exact point-to-mesh
    distances from surface samples; d(t, sP) = s d(t / s, P), so each mesh's field is built once.
    Returns (pred -> true, true -> pred, s)."""
    from humanfield.fields import MeshField
    from humanfield.geometry import sample_surface

    g = torch.Generator().manual_seed(0)
    pp = sample_surface(pred_v.double(), pred_f, n, generator=g)[0].float()
    tp = sample_surface(true_v.double(), true_f, n, generator=g)[0].float()
    ft, fp = MeshField(true_v.float(), true_f), MeshField(pred_v.float(), pred_f)

    def cost(s):
        a = float(ft.query((s * pp)[None], with_semantics=False).sdf.abs().mean())
        b = s * float(fp.query((tp / s)[None], with_semantics=False).sdf.abs().mean())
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
            res = det.predict(ex["estimate"], faces, model.semantics, cam, ex["mask"], refine=det.has_refiner)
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
                a, b, sc = _scaled_surface_distance(pv, pf, true_c, faces)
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
    return res


def case_body(batch: int) -> dict:
    from humanfield.body import load_body_model, sample_bodies

    model = load_body_model()
    p = sample_bodies(model, batch, seed=0)
    for n in ("global_orient", "body_pose", "transl", "shape"):
        getattr(p, n).requires_grad_(True)
    model(p).vertices.sum().backward()
    reps = 5
    t = time.perf_counter()
    for _ in range(reps):
        model(p)
    fwd = (time.perf_counter() - t) / reps
    t = time.perf_counter()
    for _ in range(reps):
        model(p).vertices.square().sum().backward()
    fb = (time.perf_counter() - t) / reps
    return {"case": f"body-{batch}", "batch": batch, "forward_s": fwd, "forward_backward_s": fb}


def _median_time(fn, reps: int = 5) -> float:
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return sorted(times)[len(times) // 2]


def case_render(size: int, poses: str = "uniform") -> dict:
    """A normal (shaded) picture of a posed body: ray-cast fast path and general sphere tracing."""
    from humanfield.body import load_body_model, sample_bodies
    from humanfield.fields import MeshField
    from humanfield.render import render
    from humanfield.render.images import shaded_picture
    from humanfield.render.views import view_cameras

    model = load_body_model()
    params = _bodies(model, 3, poses)
    with torch.no_grad():
        out = model(params)
    field = MeshField.from_body(out)
    cam = view_cameras(field, 30.0, width=size)
    shaded_picture(render(field, cam, method="raycast"))  # warm up kernels

    def fresh(method):
        # From parameters to picture: body, field (BVH), render, shading.
        with torch.no_grad():
            f = MeshField.from_body(model(params))
        return shaded_picture(render(f, cam, method=method))

    res = {"case": f"render-normal-{size}{_suffix(poses)}", "pixels": size * size}
    r = render(field, cam, method="raycast")
    res["hit_pixels"] = int(r.hit.sum())
    res["raycast_render_s"] = _median_time(lambda: render(field, cam, method="raycast"))
    res["raycast_params_to_picture_s"] = _median_time(lambda: fresh("raycast"))
    res["seconds"] = res["raycast_params_to_picture_s"]
    res["sphere_render_s"] = _median_time(lambda: render(field, cam, method="sphere"), reps=3)
    res["sphere_params_to_picture_s"] = _median_time(lambda: fresh("sphere"), reps=3)
    rs = render(field, cam, method="sphere")
    res["sphere_field_queries"] = rs.stats["queries"]
    res["sphere_unfinished_rays"] = rs.stats["unfinished"]
    # Accuracy against open3d's ray caster through the same rays.
    import numpy as np
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(out.vertices[0].numpy().astype(np.float32)), o3d.core.Tensor(out.faces.numpy().astype(np.uint32)))
    o, d = cam.rays()
    t_hit = torch.from_numpy(scene.cast_rays(o3d.core.Tensor(torch.cat([o[0], d[0]], -1).numpy()))["t_hit"].numpy()).double()
    ref_hit = torch.isfinite(t_hit).reshape(size, size)
    p = o[0].double() + torch.where(torch.isfinite(t_hit), t_hit, 0)[:, None] * d[0].double()
    ref_depth = (p @ cam.R[0].double().T + cam.t[0].double())[:, 2].reshape(size, size)
    for name, rr in (("raycast", r), ("sphere", rs)):
        hit = rr.hit[0]
        both = hit & ref_hit
        err = (rr.depth[0].double() - ref_depth).abs()[both]
        res[f"{name}_iou_vs_open3d"] = float((both.sum() / (hit | ref_hit).sum()))
        res[f"{name}_median_depth_error_m"] = float(err.median())
        res[f"{name}_p99_depth_error_m"] = float(err.quantile(0.99))
    return res


def case_silhouette(size: int) -> dict:
    """Differentiable silhouette and its backward pass to BodyParams (one fitting iteration)."""
    from humanfield.body import load_body_model, sample_bodies
    from humanfield.fields import MeshField
    from humanfield.render import render, soft_silhouette
    from humanfield.render.views import view_cameras

    model = load_body_model()
    params = sample_bodies(model, 1, seed=3)
    with torch.no_grad():
        target_field = MeshField.from_body(model(params))
    cam = view_cameras(target_field, 0.0, width=size)
    target = render(target_field, cam, with_semantics=False).hit.double()
    leaves = [params.global_orient, params.body_pose, params.transl, params.shape]
    for x in leaves:
        x.requires_grad_(True)
    parts = {}

    def step():
        for x in leaves:
            x.grad = None
        t0 = time.perf_counter()
        field = MeshField.from_body(model(params))
        t1 = time.perf_counter()
        b = soft_silhouette(field, cam)
        t2 = time.perf_counter()
        ((b - target) ** 2).mean().backward()
        t3 = time.perf_counter()
        parts.setdefault("body_and_field", []).append(t1 - t0)
        parts.setdefault("silhouette", []).append(t2 - t1)
        parts.setdefault("backward", []).append(t3 - t2)

    step()
    parts.clear()
    seconds = _median_time(step, reps=7)
    res = {"case": f"soft-silhouette-{size}", "seconds": seconds, "steps": 15, "eta": 5000.0}
    for k, v in parts.items():
        res[f"{k}_s"] = sorted(v)[len(v) // 2]
    # How the soft outline (b > 0.5) compares with the hard silhouette (docs/rendering.md).
    hard = target[0] > 0.5
    res["hard_pixels"] = int(hard.sum())
    with torch.no_grad():
        for steps, at in ((15, "last"), (15, "min"), (30, "last")):
            soft = soft_silhouette(target_field, cam, steps=steps, at=at)[0] > 0.5
            key = f"T{steps}_{at}"
            res[f"iou_{key}"] = float((soft & hard).sum() / (soft | hard).sum())
            res[f"extra_pixels_{key}"] = int((soft & ~hard).sum())
            res[f"missing_pixels_{key}"] = int((~soft & hard).sum())
    return res


RESULTS = pathlib.Path(__file__).parent / "results"


def _failure_picture(path: pathlib.Path, truth_v, fit_v, faces, data_pts=None, size: int = 256) -> None:
    """Front and side views of the truth (grey), the data (dots, single views) and the fit
    (blue), for looking at a gross failure."""
    from humanfield.fields import MeshField
    from humanfield.io import save_image
    from humanfield.render import render
    from humanfield.render.images import points_picture, shaded_picture, strip
    from humanfield.render.views import view_cameras

    truth = MeshField(truth_v.float(), faces)
    fit = MeshField(fit_v.float(), faces)
    panels = []
    for yaw in (0.0, 90.0):
        cam = view_cameras(truth, yaw, width=size, margin=0.2)
        panels.append(shaded_picture(render(truth, cam, with_semantics=False), colour=(199, 180, 160)))
        if data_pts is not None:
            panels.append(points_picture(cam, data_pts))
        panels.append(shaded_picture(render(fit, cam, with_semantics=False)))
    path.parent.mkdir(parents=True, exist_ok=True)
    save_image(strip(panels, gap=6), path)


def case_fit(kind: str, count: int, poses: str = "uniform", prior: str = "hand") -> dict:
    """Fit synthetic scans with known truth (humanfield.data.synthetic): ``kind`` naked scans,
    dressed scans (body under the clothes + residual surface), limb-difference scans (a
    forearm or lower leg cut off; PVE on the present parts), single-view partial clouds (view
    direction from the seed), repose. ``poses``: uniform (the hand-set sampler), mocap
    (held-out test subjects), hard (``count`` each of arms_up, knee_raised, crouch, sitting,
    lying from held-out subjects) or hard:KIND. Rows go to results/rows/<case>.jsonl; a
    gross failure (PVE > 30 mm) also writes results/failures/<case>-<seed>.png."""
    from humanfield.body import load_body_model, sample_bodies
    from humanfield.body.sampler import SamplerConfig
    from humanfield.data.poses import HARD_POSES
    from humanfield.data.synthetic import make_scan, partial_view
    from humanfield.extract import extract_mesh
    from humanfield.fields import MeshField
    from humanfield.fields.residual import ResidualField
    from humanfield.fit import FitConfig, fit_body
    from humanfield.fit.pipeline import fit_observation
    from humanfield.geometry.mesh import Mesh
    from humanfield.metrics import point_to_surface
    from humanfield.observe import points_observation, scan_observation

    # "offspace" / "offspace-local": naked scans of bodies with random local modifiers
    # (outside the phenotypes' space, as a real person or another body model is), fitted with
    # the phenotypes alone / with the local modifiers too (--shape-space local).
    space = {"offspace": "phenotypes", "offspace-local": "local"}.get(kind)
    model = load_body_model("anny-local" if space == "local" else "anny")
    truth_model = load_body_model("anny-local") if space else model
    pose_prior = None
    if prior == "learned":
        from humanfield.models.pose_prior import load_pose_prior

        pose_prior = load_pose_prior(model)
    name = f"fit-{kind}-{count}{_suffix(poses.replace(':', '-'))}" + ("" if prior == "hand" else f"-{prior}")
    if poses == "hard":
        jobs = [(seed, f"hard:{k}") for k in HARD_POSES for seed in range(100, 100 + count)]
    else:
        jobs = [(seed, poses) for seed in range(100, 100 + count)]
    rows_path = RESULTS / "rows" / f"{name}.jsonl"
    rows_path.parent.mkdir(parents=True, exist_ok=True)
    rows_file = rows_path.open("w")
    rows = []
    for seed, pose_kind in jobs:
        scan_kind = {"dressed": "dressed", "limb": "limb"}.get(kind, "naked")
        scan = make_scan(truth_model, seed, scan_kind, poses=pose_kind, local_spread=0.15 if space else 0.0)
        t = time.perf_counter()
        row = {"seed": seed, "poses": pose_kind}
        data_pts = None
        if kind == "naked" or space:
            obs = scan_observation(scan.mesh)
            fit = fit_body(model, obs, FitConfig(), pose_prior=pose_prior)
        elif kind in ("partial", "partial-est"):
            yaw = float((seed * 37) % 360)
            pts, sensor = partial_view(scan, yaw_deg=yaw, seed=seed)
            row["view_yaw"] = yaw
            obs = points_observation(pts)
            if kind == "partial-est":  # the sensor estimated from the cloud, as fit-points does
                from humanfield.observe.viewpoint import estimate_viewpoint

                est = estimate_viewpoint(pts)
                c = 0.5 * (pts.min(0).values + pts.max(0).values)
                a, b = sensor - c, est.position - c
                row["sensor_angle_error_deg"] = math.degrees(math.acos(max(-1.0, min(1.0, float(a @ b / (a.norm() * b.norm()))))))
                row["sensor_confident"] = est.confident
                sensor = est.position
            fit = fit_body(model, obs, FitConfig(partial=True, robust_scale=0.03, viewpoint=tuple(sensor.tolist())), pose_prior=pose_prior)
            data_pts = scan.to_scan.inverse().apply(obs.points.double())
        else:
            obs = scan_observation(scan.mesh)
            full = fit_observation(model, obs, FitConfig(clothing=kind == "dressed"), pose_prior=pose_prior)
            fit = full.fit
            row["outfit"] = scan.outfit
            row["body_p2s_mm_residual_case"] = 1000 * full.report["body_vs_data"]["p2s_m"]
            if "dressed_vs_data" in full.report:  # the residual layer was trained
                row["dressed_p2s_mm"] = 1000 * full.report["dressed_vs_data"]["p2s_m"]
                row["raw_residual_worse_than_body"] = bool(row["dressed_p2s_mm"] > row["body_p2s_mm_residual_case"])
            row["residual_kept"] = full.dressed is not None
            # what a user gets: dressed.ply when written (it is dropped when worse), else nothing
            row["dressed_worse_than_body"] = bool(full.dressed is not None and row["dressed_p2s_mm"] > row["body_p2s_mm_residual_case"])
            if kind == "dressed" and "dressed_vs_data" in full.report:
                row["dressed_chamfer_l2_x1e-3"] = full.report["dressed_vs_data"]["chamfer_l2_x1e-3"]
                row["body_chamfer_l2_x1e-3"] = full.report["body_vs_data"]["chamfer_l2_x1e-3"]
                # Repose: the garment stays within its thickness of the reposed body.
                new = sample_bodies(model, 1, seed=seed + 1000, config=SamplerConfig(pose_scale=0.6))
                new = type(new)(new.global_orient, new.body_pose, new.transl, fit.params.shape)
                with torch.no_grad():
                    nb = MeshField.from_body(model(new))
                if full.mlp is not None:
                    moved = extract_mesh(ResidualField(nb, full.mlp), 128).mesh
                    sd = nb(moved.vertices[None].float(), with_semantics=False).sdf[0]
                    row["repose_within_garment"] = float(((sd > -0.005) & (sd < scan.max_offset + 0.01)).double().mean())
        row["seconds"] = time.perf_counter() - t
        back = scan.to_scan.inverse().compose(fit.to_body.inverse())
        v = back.apply(fit.vertices.double())
        with torch.no_grad():
            j = back.apply(model(fit.params).joints[0].double())
        err = (v - scan.vertices).norm(dim=-1)
        if kind == "limb":
            # present parts: true body vertices on the scan's surface (within 1 cm)
            from humanfield.metrics import _nn
            from humanfield.geometry import sample_surface

            sv = scan.to_scan.inverse().apply(scan.mesh.vertices.double())
            dense, _, _, _ = sample_surface(sv, scan.mesh.faces, 200000, generator=torch.Generator().manual_seed(0))
            dv, _ = _nn(scan.vertices.float(), dense.float())
            present = dv < 0.01
            row["present_fraction"] = float(present.double().mean())
            row["pve_present_mm"] = 1000 * float(err[present].mean())
        row["pve_mm"] = 1000 * float(err.mean())
        row["mpjpe_mm"] = 1000 * float((j - scan.joints).norm(dim=-1).mean())
        data = scan.to_scan.inverse().apply(obs.points.double()).float()
        row["p2s_mm"] = 1000 * float(point_to_surface(data, v.float(), fit.faces))
        row["frame"] = fit.report["frame"]
        row["converged"] = fit.report["converged"]
        row["repairs"] = [r["tried"] for r in fit.report.get("repairs", []) if r["loss_after"] < 0.95 * r["loss_before"]]
        row["fit_seconds"] = fit.report["seconds"]
        if row["pve_mm"] > 30:
            pic = RESULTS / "failures" / f"{name}-{pose_kind.replace(':', '_')}-{seed}.png"
            _failure_picture(pic, scan.vertices, v, fit.faces, data_pts)
            row["picture"] = str(pic.relative_to(RESULTS.parent.parent))
        rows.append(row)
        rows_file.write(json.dumps(row) + "\n")
        rows_file.flush()
        print(json.dumps(row), file=sys.stderr, flush=True)
    rows_file.close()

    def med(k):
        vals = sorted(r[k] for r in rows if k in r)
        return vals[len(vals) // 2] if vals else None

    def mean(k):
        vals = [r[k] for r in rows if k in r]
        return sum(vals) / len(vals) if vals else None

    keys = [k for k in rows[0] if isinstance(rows[0][k], float) and k != "view_yaw"]
    res = {"case": name, "prior": prior, "scans": len(rows), "seconds": mean("seconds")}
    for k in keys:
        res[f"mean_{k}"] = mean(k)
        res[f"median_{k}"] = med(k)
    res["max_pve_mm"] = max(r["pve_mm"] for r in rows)
    if kind == "limb":
        res["max_pve_present_mm"] = max(r["pve_present_mm"] for r in rows)
    res["not_converged"] = sum(1 for r in rows if not r["converged"])
    res["gross_failures_over_30mm"] = sum(1 for r in rows if r["pve_mm"] > 30)
    if "dressed_worse_than_body" in rows[0]:
        res["dressed_worse_than_body"] = sum(1 for r in rows if r["dressed_worse_than_body"])
        res["raw_residual_worse_than_body"] = sum(1 for r in rows if r.get("raw_residual_worse_than_body"))
        res["residual_dropped_or_skipped"] = sum(1 for r in rows if not r["residual_kept"])
    if poses == "hard":
        for k in HARD_POSES:
            sel = [r["pve_mm"] for r in rows if r["poses"] == f"hard:{k}"]
            res[f"mean_pve_mm_{k}"] = sum(sel) / len(sel)
            res[f"max_pve_mm_{k}"] = max(sel)
    res["rows"] = str(rows_path.relative_to(RESULTS.parent.parent))
    return res


TESTDATA = pathlib.Path(__file__).resolve().parents[2] / "shared" / "testdata"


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
    from humanfield.fit.reconstruct import ReconstructConfig, mask_iou, reconstruct
    from humanfield.observe.photo import MediapipeDetector, NoPersonError, Photo, load_photo

    model = load_body_model("anny-proportions" if shape == "proportions" else "anny")
    det = MediapipeDetector()
    reg = None
    ckpt = os.environ.get("HUMANFIELD_IMPHMR")
    if init == "regress":
        from humanfield.models.imphmr import Regressor

        reg = Regressor.load(model, ckpt)
    if kind == "real":
        rows = []
        photo = load_photo(TESTDATA / "photos" / "ryota.png")
        gt = np.asarray(Image.open(TESTDATA / "photos" / "ryota_mask.png"))
        gt = (gt[..., 0] if gt.ndim == 3 else gt) > 127
        t = time.perf_counter()
        rec = reconstruct(photo, model, det, ReconstructConfig(init=init, regressor=ckpt))
        ryota = {
            "seconds": time.perf_counter() - t,
            "stage_seconds": rec.report["seconds"],
            "body_iou_vs_hand_mask": mask_iou(rec.body_hit, gt),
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
                rec = reconstruct(photo, model, det, ReconstructConfig(bbox=(x, y, x + w, y + h), init=init, regressor=ckpt))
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
            if reg is not None:
                row["regressor_alone_iou_vs_coco_mask"] = mask_iou(_regressor_hit(reg, model, photo, rec.observation), gt_c)
            rows.append(row)
            print(json.dumps(row), file=sys.stderr, flush=True)
        others = []
        for name in ("coco1.png", "coco2.png", "coco3.png", "coco4.png", "random.jpg", "pexels-anete-lusina-4793258.jpg"):
            photo = load_photo(TESTDATA / "photos" / name)
            t = time.perf_counter()
            rec = reconstruct(photo, model, det, ReconstructConfig(init=init, regressor=ckpt))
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
    for seed in range(500, 500 + count):
        sp = make_photo(model, seed, poses="mocap" if kind == "mocap" else "uniform", split="test")
        t = time.perf_counter()
        try:
            obs = observe_photo(Photo(sp.rgb), det)
        except NoPersonError:
            rows.append({"seed": seed, "found": False})
            continue
        cam, _ = photo_camera((sp.rgb.shape[1], sp.rgb.shape[0]), fov=55.0)
        start, reg_row = None, {}
        if reg is not None:
            (start,), timing = reg.predict([obs], [cam])
            with torch.no_grad():
                ro = model(start)
            rj = cam.world_to_camera(ro.keypoints["coco17"].float())[0].double()
            tj0 = sp.camera.world_to_camera(sp.coco17[None].float())[0].double()
            rp, tp = 0.5 * (rj[11] + rj[12]), 0.5 * (tj0[11] + tj0[12])
            reg_row = {"reg_pa_mpjpe_mm": 1000 * float(pa_mpjpe(rj, tj0)), "reg_mpjpe_pelvis_mm": 1000 * float(((rj - rp) - (tj0 - tp)).norm(dim=-1).mean()),
                       "reg_network_ms": timing["network_ms"], "reg_depth_m": float(rj[:, 2].mean())}  # fmt: skip
        fit = fit_photo(model, obs, cam, landmarks=lm, pose_prior=pose_prior, init=start)
        secs = time.perf_counter() - t
        with torch.no_grad():
            out = model(fit.params)
        # Compare in the camera frame (the fit may have moved a tilt into its camera).
        pj = fit.camera.world_to_camera(out.keypoints["coco17"].float())[0].double()
        pv = fit.camera.world_to_camera(out.vertices.float())[0].double()
        tj = sp.camera.world_to_camera(sp.coco17[None].float())[0].double()
        tv = sp.camera.world_to_camera(sp.vertices[None].float())[0].double()
        pel_p, pel_t = 0.5 * (pj[11] + pj[12]), 0.5 * (tj[11] + tj[12])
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
        })
        print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    ok = [r for r in rows if r["found"]]

    def stat(k, f):
        return float(f([r[k] for r in ok])) if ok else None

    res = {"case": f"photo-{kind}-{count}" + ("" if prior == "hand" else f"-{prior}") + ("" if shape == "phenotypes" else f"-{shape}") + ("" if init == "fit" else f"-{init}"),
           "prior": prior, "init": init, "renders": count, "found": len(ok), "seconds": stat("seconds", np.mean)}  # fmt: skip
    keys = ["pa_mpjpe_mm", "pa_pve_mm", "mpjpe_pelvis_mm", "pve_pelvis_mm"] + (["reg_pa_mpjpe_mm", "reg_mpjpe_pelvis_mm", "reg_network_ms"] if reg else [])
    if reg:
        res["regressor_start_kept"] = sum(1 for r in ok if r["init"] == "regressor")
    for k in keys:
        res[f"mean_{k}"] = stat(k, np.mean)
        res[f"median_{k}"] = stat(k, np.median)
        res[f"max_{k}"] = stat(k, np.max)
    res["fits_over_3pct_keypoint_residual"] = sum(1 for r in ok if (r["keypoint_error_over_height_max"] or 0) > 0.03)
    res["per_render"] = rows
    return res


def case_esv(subjects: int = 4, views: int = 12) -> dict:
    """ESV (the mean over the 6 phenotypes of their std over viewing directions), two ways, on
    ``subjects`` people in held-out (test-subject) mocap poses with population shapes:

    - photo views (every method): the person photographed from ``views`` directions around
      them (make_photo's ``turn``), each photo through the detector and then each regressor
      alone, and the fit-only pipeline (fit_photo from its usual starts);
    - rendered views (the networks only, the seed's definition): the feature field (or PTN
      volume) of the first photo rendered from 360 directions, each regressed.

    Regressors: $HUMANFIELD_ESV_NETS, comma-separated name=checkpoint (default: the shipped
    ImpHMR). A constant shape has ESV 0, so each row also holds the phenotypes' mean absolute
    error against the truth."""
    import math
    import os

    import numpy as np

    from humanfield.body import load_body_model
    from humanfield.body.regressor import default_landmarks
    from humanfield.data.synthetic import make_photo
    from humanfield.fit.photo import fit_photo, photo_camera
    from humanfield.metrics import esv
    from humanfield.models.imphmr import Regressor, default_checkpoint, split_params
    from humanfield.observe.photo import MediapipeDetector, NoPersonError, Photo, observe_photo

    model = load_body_model()
    det = MediapipeDetector()
    lm = default_landmarks(model)
    spec = os.environ.get("HUMANFIELD_ESV_NETS") or f"imphmr={default_checkpoint()}"
    regs = {}
    for item in spec.split(","):
        name, path = item.split("=", 1)
        regs[name] = Regressor.load(model, path)
    methods = list(regs) + ["fit-only"]
    photo_shapes = {m: [] for m in methods}
    rendered = {m: [] for m in regs}
    truth, per_subject = [], []
    t0 = time.perf_counter()
    for seed in range(600, 600 + subjects):
        got = {m: [] for m in methods}
        rend = {}
        for k in range(views):
            sp = make_photo(model, seed, poses="mocap", split="test", turn=2 * math.pi * k / views)
            try:
                obs = observe_photo(Photo(sp.rgb), det)
            except NoPersonError:
                continue
            cam, _ = photo_camera((sp.rgb.shape[1], sp.rgb.shape[0]), fov=55.0)
            for name, reg in regs.items():
                (body,), _ = reg.predict([obs], [cam])
                got[name].append(body.shape[0].float())
                if name not in rend:  # the subject's first photo, rendered from 360 directions
                    x, _ = reg.inputs([obs])
                    with torch.no_grad():
                        z, _, lifted = reg.net.encoder(x)
                        phi = 2 * math.pi * torch.arange(360) / 360
                        lifted = lifted.expand(360, -1, -1) if lifted is not None else None
                        rend[name] = split_params(reg.net.view(z.expand(360, -1), lifted, phi)[1])["shape"]
            fit = fit_photo(model, obs, cam, landmarks=lm)
            got["fit-only"].append(fit.params.shape[0].detach().float())
        if min(len(v) for v in got.values()) < 2:
            continue
        truth.append(sp.params.shape[0].float())
        for name in regs:
            rendered[name].append(rend[name])
        row = {"seed": seed, "views_found": len(got["fit-only"])}
        for m in methods:
            S = torch.stack(got[m])
            photo_shapes[m].append(S)
            row[f"{m}_esv"] = float(esv(S[None]))
            row[f"{m}_shape_mae"] = float((S - truth[-1]).abs().mean())
        for name in regs:
            row[f"{name}_rendered_esv"] = float(esv(rend[name][None]))
        per_subject.append(row)
        print(json.dumps(row), file=sys.stderr, flush=True)
    res = {"case": f"esv-{subjects}-{views}", "seconds": time.perf_counter() - t0, "subjects": len(truth), "views": views,
           "networks": {k: str(v) for k, v in (i.split("=", 1) for i in spec.split(","))}}  # fmt: skip
    for m in methods:
        res[f"photo_esv_{m}"] = float(np.mean([float(esv(S[None])) for S in photo_shapes[m]])) if photo_shapes[m] else None
        res[f"shape_mae_{m}"] = float(np.mean([float((S - t).abs().mean()) for S, t in zip(photo_shapes[m], truth)])) if truth else None
    for m in regs:
        res[f"rendered_esv_{m}"] = float(esv(torch.stack(rendered[m]))) if truth else None
    res["per_subject"] = per_subject
    return res


def case_imghum(bodies: int, resolution: int = 256) -> dict:
    """The shipped imGHUM checkpoint on held-out bodies (full report: results/imghum_eval.json)."""
    from humanfield.models.evaluate import evaluate_imghum

    rep = evaluate_imghum(bodies=bodies, seed=7, resolution=resolution)
    (pathlib.Path(__file__).parent / "results" / "imghum_eval.json").write_text(json.dumps(rep, indent=1))
    s = rep["summary"]
    row = {"case": f"imghum-{bodies}-{resolution}", "seconds": s["seconds"]["median"], "parameters": rep["parameters"]}
    for k in ("iou", "chamfer_x1e3", "nc", "surface_sdf_mm", "semantics_cm", "part_accuracy"):
        row[f"mean_{k}"] = s[k]["mean"]
        row[f"median_{k}"] = s[k]["median"]
    row["max_seconds"] = s["seconds"]["max"]
    row["worst_part_sdf_mm"] = max(rep["per_part"].items(), key=lambda kv: kv[1]["sdf_mm"])
    return row


def _sub(name: str, *args) -> dict:
    cmd = [sys.executable, __file__, "--case", name, *map(str, args)]
    out = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--case", nargs="+")
    ap.add_argument("--only", nargs="+", help="run only these cases, e.g. render:512 silhouette:128 (writes --out too)")
    ap.add_argument("--quick", action="store_true", help="skip the slow dense 256 and 1M-point cases")
    ap.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results" / "latest.json"))
    args = ap.parse_args()
    if args.case:
        name, *rest = args.case
        fn = {
            "extract": lambda m, r, poses="uniform": case_extract(m, int(r), poses),
            "meshfield": lambda n: case_meshfield(int(n)),
            "signs": lambda n=6: case_signs(int(n)),
            "imphmr-speed": lambda n=50: case_imphmr_speed(int(n)),
            "deephuman-speed": lambda n=3: case_deephuman_speed(int(n)),
            "deephuman": lambda n=32, fine="", body="": case_deephuman(int(n), fine == "fine", body or None),
            "deephuman-real": case_deephuman_real,
            "deephuman-noise": lambda n=3: case_deephuman_noise(int(n)),
            "body": lambda b: case_body(int(b)),
            "render": lambda n, poses="uniform": case_render(int(n), poses),
            "silhouette": lambda n: case_silhouette(int(n)),
            "fit": lambda k, n, poses="uniform", prior="hand": case_fit(k, int(n), poses, prior),
            "photo": lambda k, n=20, prior="hand", shape="phenotypes", init="fit": case_photo(k, int(n), prior, shape, init),
            "imghum": lambda n=100, r=256: case_imghum(int(n), int(r)),
            "esv": lambda s=4, v=12: case_esv(int(s), int(v)),
        }[name]
        print(json.dumps(fn(*rest)))
        return
    rows = []
    if args.only:
        for spec in args.only:
            name, *rest = spec.split(":")
            rows.append(_sub(name, *rest))
            print(rows[-1], flush=True)
    for res in () if args.only else (128, 256, 512):
        rows.append(_sub("extract", "octree", res))
        print(rows[-1], flush=True)
    for res in () if args.only else (128,) if args.quick else (128, 256):
        rows.append(_sub("extract", "dense", res))
        print(rows[-1], flush=True)
    if not args.only:
        rows.append(_sub("meshfield", 100_000 if args.quick else 1_000_000))
        print(rows[-1], flush=True)
    for b in () if args.only else (1, 16, 64):
        rows.append(_sub("body", b))
        print(rows[-1], flush=True)
    if not args.only:
        for name, arg in (("render", 512), ("silhouette", 128)):
            rows.append(_sub(name, arg))
            print(rows[-1], flush=True)
        for kind, n in (("naked", 20), ("partial", 5), ("dressed", 3)):
            rows.append(_sub("fit", kind, n))
            print(rows[-1], flush=True)
        for kind, n in (("real", 0), ("synthetic", 20)):
            rows.append(_sub("photo", kind, n))
            print(rows[-1], flush=True)
        rows.append(_sub("imghum", 100, 256))
        print(rows[-1], flush=True)
    meta = {"python": platform.python_version(), "torch": torch.__version__, "cpus": __import__("os").cpu_count(), "machine": platform.machine()}
    path = pathlib.Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    if args.only and path.exists():
        # Partial runs update their rows of the existing file and keep the others.
        old = json.loads(path.read_text())
        fresh = {r["case"] for r in rows}
        rows = [r for r in old.get("rows", []) if r["case"] not in fresh] + rows
    path.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    from rich.console import Console
    from rich.table import Table

    table = Table(title="humanfield benchmarks")
    for col in ("case", "seconds", "field_queries", "peak_rss_mb", "other"):
        table.add_column(col)
    for r in rows:
        other = {k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items() if k not in ("case", "seconds", "field_queries", "peak_rss_mb")}
        table.add_row(r["case"], f"{r.get('seconds', float('nan')):.3f}", str(r.get("field_queries", "")), f"{r.get('peak_rss_mb', 0):.0f}", json.dumps(other))
    Console().print(table)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
