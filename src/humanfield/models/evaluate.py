"""Evaluation of an imGHUM network against the exact bodies it represents.

For each held-out body (``sample_bodies(model, bodies, seed)``; training uses seeds 100000+):

* the network's mesh by octree marching cubes at ``resolution`` (and its extraction time);
* **IoU**: volumetric, by ``iou_samples`` uniform points in the exact body's box padded 5 cm;
* **Chamfer** (L2, imGHUM's ×10^-3 convention, m² × 10³) and **normal consistency** between
  ``samples`` area-uniform points on the network's mesh and on the exact mesh;
* **semantics error**: at exact surface points, |c_net - c_exact| in code units and in
  centimetres on the mean body (the code is a normalised rest position);
* **per part**: mean |sdf_net| (mm) at the exact surface points of each of the 16 parts, and the
  semantics error there.
"""

from __future__ import annotations

import math
import statistics
import time
from typing import Callable

import torch


def _mesh_samples(vertices, faces, count: int, seed: int):
    from humanfield.geometry.sampling import sample_surface

    g = torch.Generator().manual_seed(seed)
    pts, nrm, fidx, bary = sample_surface(vertices.double(), faces, count, generator=g)
    return pts, nrm, fidx, bary


def evaluate_body(net, model, params, resolution: int = 256, samples: int = 20_000, iou_samples: int = 100_000, seed: int = 0) -> dict:
    """Figures for one body (``params`` of batch 1)."""
    from humanfield.extract import extract_mesh
    from humanfield.fields import MeshField, NeuralField
    from humanfield.metrics import chamfer_distance, normal_consistency, volumetric_iou

    with torch.no_grad():
        out = model(params)
        exact = MeshField.from_body(out)
        neural = NeuralField(params, model, network=net)
        t0 = time.perf_counter()
        res = extract_mesh(neural, resolution, method="octree")
        seconds = time.perf_counter() - t0
        v = out.vertices[0]
        box = torch.stack([v.min(0).values - 0.05, v.max(0).values + 0.05]).double()
        iou = float(volumetric_iou(neural, exact, samples=iou_samples, seed=seed, bounds=box))
        ep, en, efi, ebary = _mesh_samples(v, out.faces, samples, seed)
        if res.mesh.faces.shape[0] == 0:
            return {"iou": iou, "chamfer_x1e3": math.inf, "nc": 0.0, "seconds": seconds, "failed": True}
        mp, mn, _, _ = _mesh_samples(res.mesh.vertices, res.mesh.faces, samples, seed + 1)
        chamfer = float(chamfer_distance(mp, ep)) * 1e3
        nc = float(normal_consistency(mp, mn, ep, en))
        corner = out.faces[efi]
        sem_gt = (ebary[..., None] * out.semantics[corner].double()).sum(1)
        part_gt = out.part[corner.gather(1, ebary.argmax(1, keepdim=True))[:, 0]]
        q = neural(ep[None].float())
        sdf_err = q.sdf[0].abs().double()
        dsem = q.semantics[0].double() - sem_gt
        extent = (net.sem_box[1] - net.sem_box[0]).double()
        sem_code = dsem.norm(dim=-1)
        sem_cm = (dsem * extent).norm(dim=-1) * 100
        parts = {}
        for p, name in enumerate(model.part_names):
            m = part_gt == p
            if m.any():
                parts[name] = {"sdf_mm": float(sdf_err[m].mean() * 1000), "semantics_cm": float(sem_cm[m].mean())}
    return {
        "iou": iou,
        "chamfer_x1e3": chamfer,
        "nc": nc,
        "surface_sdf_mm": float(sdf_err.mean() * 1000),
        "semantics_code": float(sem_code.mean()),
        "semantics_cm": float(sem_cm.mean()),
        "part_accuracy": float((q.part[0] == part_gt).double().mean()),
        "seconds": seconds,
        "field_queries": int(res.stats["field_queries"]),
        "watertight": bool(res.stats["watertight"]),
        "parts": parts,
    }


def evaluate_imghum(
    checkpoint=None, bodies: int = 100, seed: int = 7, resolution: int = 256, samples: int = 20_000,
    iou_samples: int = 100_000, model=None, progress: Callable[[str, float], None] | None = None, poses: str = "mocap",
) -> dict:
    """The evaluation report (JSON-ready): per body, per part, and summary means / medians.

    ``poses``: "mocap" (the pose set's held-out test subjects on population shapes:
    :func:`humanfield.data.poses.sample_people`) or "uniform" (the hand-set sampler's bodies,
    ``sample_bodies``: the legacy case)."""
    from humanfield.body import load_body_model, sample_bodies
    from humanfield.models.imghum import ImGHUM, default_checkpoint, parameter_count

    model = model or load_body_model()
    net = checkpoint if isinstance(checkpoint, ImGHUM) else ImGHUM.load(checkpoint or default_checkpoint())
    net = net.eval().requires_grad_(False)
    if poses == "mocap":
        from humanfield.data.poses import sample_people

        params = sample_people(model, bodies, seed=seed, poses="mocap", split="test")
    elif poses == "uniform":
        params = sample_bodies(model, bodies, seed=seed)
    else:
        raise ValueError(f"poses must be 'mocap' or 'uniform', got {poses!r}")
    per_body = []
    for i in range(bodies):
        per_body.append(evaluate_body(net, model, params[i], resolution, samples, iou_samples, seed=seed * 1000 + i))
        if progress:
            progress("evaluating", (i + 1) / bodies)
    keys = ["iou", "chamfer_x1e3", "nc", "surface_sdf_mm", "semantics_code", "semantics_cm", "part_accuracy", "seconds"]
    summary = {}
    for k in keys:
        vals = [b[k] for b in per_body if k in b]
        summary[k] = {"mean": statistics.fmean(vals), "median": statistics.median(vals), "min": min(vals), "max": max(vals)}
    part_names = model.part_names
    per_part = {}
    for name in part_names:
        rows = [b["parts"][name] for b in per_body if name in b.get("parts", {})]
        if rows:
            per_part[name] = {k: statistics.fmean(r[k] for r in rows) for k in ("sdf_mm", "semantics_cm")}
    meta = getattr(net, "checkpoint_metadata", {})
    return {
        "checkpoint": str(checkpoint or default_checkpoint()) if not isinstance(checkpoint, ImGHUM) else "<in memory>",
        "checkpoint_step": meta.get("step"),
        "network": net.config.to_dict(),
        "parameters": parameter_count(net),
        "bodies": bodies,
        "seed": seed,
        "poses": poses,
        "resolution": resolution,
        "samples": samples,
        "iou_samples": iou_samples,
        "threads": torch.get_num_threads(),
        "summary": summary,
        "per_part": per_part,
        "per_body": per_body,
    }


_POSE_WORDS = {"mocap": "test subjects' poses, population shapes", "uniform": "hand-set sampler"}


def summary_lines(report: dict) -> list[str]:
    s = report["summary"]
    lines = [
        f"imGHUM ({report['parameters']} parameters, step {report['checkpoint_step']}) on {report['bodies']} held-out bodies "
        f"({_POSE_WORDS.get(report.get('poses', 'uniform'), report.get('poses'))}, seed {report['seed']}, meshes at {report['resolution']}^3):",
        f"  IoU {s['iou']['mean']:.4f} mean / {s['iou']['median']:.4f} median",
        f"  Chamfer x1e-3 {s['chamfer_x1e3']['mean']:.4f} mean / {s['chamfer_x1e3']['median']:.4f} median",
        f"  normal consistency {s['nc']['mean']:.4f} mean",
        f"  |sdf| on the true surface {s['surface_sdf_mm']['mean']:.2f} mm; semantics error {s['semantics_cm']['mean']:.2f} cm "
        f"({s['semantics_code']['mean']:.4f} code units); part labels {100 * s['part_accuracy']['mean']:.1f} % right",
        f"  extraction {s['seconds']['median']:.2f} s median ({report['threads']} threads)",
        "  worst parts (|sdf| mm): "
        + ", ".join(f"{k} {v['sdf_mm']:.1f}" for k, v in sorted(report["per_part"].items(), key=lambda kv: -kv[1]["sdf_mm"])[:4]),
    ]
    return lines
