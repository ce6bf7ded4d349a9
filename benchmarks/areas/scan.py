"""Fitting scans and point clouds with known truth (synthetic; naked, dressed, limb differences, hard poses, single views)."""

from __future__ import annotations

import json
import math
import pathlib
import sys
import time

import torch

from areas.common import RESULTS, _suffix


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


def case_fit(kind: str, count: int, poses: str = "mocap", prior: str = "hand", start: str = "search") -> dict:
    """Fit synthetic scans with known truth (humanfield.data.synthetic): ``kind`` naked scans,
    dressed scans (body under the clothes + residual surface), limb-difference scans (a
    forearm or lower leg cut off; PVE on the present parts), single-view partial clouds (view
    direction from the seed), repose. ``poses``: mocap (held-out test subjects with
    population shapes: the default), uniform (the hand-set sampler: the legacy case), hard
    (``count`` each of arms_up, knee_raised, crouch, sitting, lying from held-out subjects) or
    hard:KIND. ``start``: the fitter's start, search or learned (then each row also has the
    learned start's own PVE and seconds: the body fitted to the network's correspondences
    alone, before any data term). Rows go to results/rows/<case>.jsonl; a gross failure
    (PVE > 30 mm) also writes results/failures/<case>-<seed>.png."""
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
    name = (f"fit-{kind}-{count}{_suffix(poses.replace(':', '-'))}" + ("" if prior == "hand" else f"-{prior}")
            + ("" if start == "search" else f"-{start}"))  # fmt: skip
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
        watched: dict = {}

        def watch(stage, params, frame, scan=scan, watched=watched):
            if stage == "learned start":  # its own body: fitted to the correspondences alone, the one explaining the data best
                with torch.no_grad():
                    vv = model(params).vertices[0].double()
                back = scan.to_scan.inverse().compose(frame.inverse())
                watched["corr"] = 1000 * float((back.apply(vv) - scan.vertices).norm(dim=-1).mean())

        if kind == "naked" or space:
            obs = scan_observation(scan.mesh)
            fit = fit_body(model, obs, FitConfig(start=start), pose_prior=pose_prior, on_stage=watch)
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
            fit = fit_body(model, obs, FitConfig(partial=True, robust_scale=0.03, viewpoint=tuple(sensor.tolist()), start=start),
                           pose_prior=pose_prior, on_stage=watch)  # fmt: skip
            data_pts = scan.to_scan.inverse().apply(obs.points.double())
        else:
            obs = scan_observation(scan.mesh)
            full = fit_observation(model, obs, FitConfig(clothing=kind == "dressed", start=start), pose_prior=pose_prior, on_stage=watch)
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
        if "corr" in watched:
            row["start_pve_mm"] = watched["corr"]
            ls = fit.report.get("learned_start") or {}
            row["start_seconds"] = ls.get("seconds_network", 0.0) + ls.get("seconds_corr", 0.0)
            row["fallback"] = fit.report.get("fallback", {}).get("kept")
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
