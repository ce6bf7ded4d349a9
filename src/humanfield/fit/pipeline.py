"""From a scan or point cloud to a fitted body, a dressed residual surface and a report."""

from __future__ import annotations

import dataclasses
import time
from typing import Callable

import torch

from humanfield.fields import MeshField
from humanfield.fields.residual import ResidualField, ResidualMLP, ResidualTrainConfig, fit_residual, train_residual
from humanfield.fit.scan import FitConfig, FitResult, fit_body
from humanfield.geometry.mesh import Mesh
from humanfield.observe.scan import Observation3D

Progress = Callable[[str, float], None]


@dataclasses.dataclass
class ScanFit:
    """Everything a fit produces (body world unless said otherwise).

    Attributes:
        fit: the body fit (parameters, data->body frame, vertices).
        mlp: the residual layer, or None.
        dressed: the residual surface (body world), or None.
        report: seconds per stage, surface metrics, the frame, notes.
    """

    fit: FitResult
    mlp: ResidualMLP | None
    dressed: Mesh | None
    report: dict


def residual_from_points(body, points: torch.Tensor, normals: torch.Tensor, config: ResidualTrainConfig, progress=None):
    """Train a residual layer from an oriented point cloud (body world): targets are signed
    point-to-plane distances to the nearest data point near the data, and the body's own
    distance near body parts the data does not cover (so unseen parts stay the body)."""
    from scipy.spatial import cKDTree

    g = torch.Generator().manual_seed(config.seed)
    n = points.shape[0]
    reps = max(1, config.surface_samples // max(n, 1))
    base = points.repeat(reps, 1)
    nb = normals.repeat(reps, 1)
    off = torch.randn(base.shape[0], 1, generator=g, dtype=base.dtype) * 0.01
    near = base + off * nb
    # Body points away from the data: keep the body there.
    bv = body.vertices[0].detach().double()
    tree = cKDTree(points.numpy())
    d, _ = tree.query(bv.numpy())
    uncovered = bv[torch.from_numpy(d) > 0.03]
    extra = uncovered[torch.randint(max(1, uncovered.shape[0]), (min(20000, 4 * max(1, uncovered.shape[0])),), generator=g)] if uncovered.shape[0] else bv[:0]
    extra = extra + torch.randn(extra.shape, generator=g, dtype=extra.dtype) * 0.01
    x = torch.cat([near, extra]).float()
    _, j = tree.query(x[: near.shape[0]].double().numpy())
    j = torch.from_numpy(j)
    t_near = ((x[: near.shape[0]].double() - points[j]) * normals[j]).sum(-1).float()
    with torch.no_grad():
        s = body(x[None].to(body.bounds.dtype), with_semantics=True)
    target = torch.cat([t_near, s.sdf[0, near.shape[0]:].float()])
    return train_residual(s.sdf[0].float(), s.semantics[0].float(), target, config, progress)


def surface_metrics(a: Mesh | tuple, b: Mesh | tuple, samples: int = 50000, seed: int = 0) -> dict:
    """P2S (a's samples to b), S2P, Chamfer (L2, imGHUM x1e-3 convention, and L1) and normal
    consistency between two surfaces; each given as a Mesh or as (points, normals)."""
    from humanfield.geometry import sample_surface
    from humanfield.metrics import chamfer_distance, normal_consistency

    g = torch.Generator().manual_seed(seed)

    def pts(x):
        if isinstance(x, Mesh):
            p, n, _, _ = sample_surface(x.vertices.double(), x.faces, samples, generator=g)
            return p.float(), n.float()
        p, n = x
        if p.shape[0] > samples:
            k = torch.randperm(p.shape[0], generator=g)[:samples]
            p, n = p[k], None if n is None else n[k]
        return p.float(), None if n is None else n.float()

    pa, na = pts(a)
    pb, nb = pts(b)
    from humanfield.metrics import _nn

    # One neighbour search each way serves every figure (the same sums chamfer_distance and
    # normal_consistency make; tests/test_metrics.py holds those to naive loops).
    dab, iab = _nn(pa, pb)
    dba, iba = _nn(pb, pa)
    out = {
        "p2s_m": float(dab.mean()),
        "s2p_m": float(dba.mean()),
        "chamfer_l2_x1e-3": float(0.5 * ((dab**2).mean() + (dba**2).mean())) * 1e3,
        "chamfer_l1_m": float(0.5 * (dab.mean() + dba.mean())),
    }
    if na is not None and nb is not None:
        nc = 0.5 * ((na * nb[iab]).sum(-1).abs().mean() + (nb * na[iba]).sum(-1).abs().mean())
        out["normal_consistency"] = float(nc)
    return out


def fit_observation(
    model,
    obs: Observation3D,
    config: FitConfig = FitConfig(),
    residual: bool = True,
    residual_config: ResidualTrainConfig = ResidualTrainConfig(),
    resolution: int = 256,
    progress: Progress | None = None,
    pose_prior=None,
    on_stage=None,
) -> ScanFit:
    """Fit the body, then (``residual``) the residual layer, extract the dressed surface, and
    measure both against the data. Metrics are in metres in the body world. ``pose_prior``,
    ``on_stage``: see :func:`~humanfield.fit.scan.fit_body`.

    The report says ``converged`` (and ``failure`` when not): a body fit that leaves part of
    the data unexplained gets no residual layer. A residual surface farther from the data
    than the body (scan-to-surface) is dropped (``residual_kept`` False, with a note)."""
    from humanfield.extract import extract_mesh

    progress = progress or (lambda stage, fraction: None)
    t0 = time.perf_counter()
    fit = fit_body(model, obs, config, progress, on_stage=on_stage, pose_prior=pose_prior)
    frame = fit.to_body
    report = {"frame": fit.report["frame"], "to_body": frame.to_dict(), "notes": list(obs.notes), "source": obs.source}
    report["seconds"] = dict(fit.report["seconds"])
    # Per-stage steps, seconds, losses and kept hypotheses, and any limb repairs: what a user
    # needs to see why a fit went where it went.
    report["stages"] = [{k: v for k, v in st.items() if k != "terms"} for st in fit.report.get("stages", [])]
    # ... and which start placed the body, and whether the search had to step in.
    for key in ("repairs", "start", "learned_start", "fallback", "wide_search"):
        if key in fit.report:
            report[key] = fit.report[key]
    with torch.no_grad():
        out = model(fit.params)
    body_mesh = Mesh(out.vertices[0].detach().double(), out.faces)
    if obs.mesh is not None:
        data_mesh = Mesh(frame.apply(obs.mesh.vertices.double()), obs.mesh.faces)
        data = data_mesh
    else:
        pts = frame.apply(obs.points.double())
        nrm = frame.apply_vectors(obs.normals.double()) if obs.normals is not None else None
        data = (pts, nrm)
    mlp = dressed = None
    report["converged"] = fit.report["converged"]
    if not fit.report["converged"]:
        report["failure"] = fit.report["failure"]
        if residual:
            # A residual layer over a body that misses part of the data would grow a blob there.
            report.setdefault("notes", []).append("residual layer skipped: the body fit did not converge")
            residual = False
    if residual:
        t1 = time.perf_counter()
        body_field = MeshField.from_body(out)
        if obs.mesh is not None:
            mlp, info = fit_residual(body_field, data_mesh.vertices.float(), data_mesh.faces, residual_config, progress)
        else:
            grads = _orient(body_field, data[0], data[1])
            mlp, info = residual_from_points(body_field, data[0], grads, residual_config, progress)
        dressed = extract_mesh(ResidualField(body_field, mlp), resolution, progress=progress).mesh
        report["seconds"]["residual"] = time.perf_counter() - t1
        report["residual"] = info
    report["body_vs_data"] = surface_metrics(data, body_mesh)
    if dressed is not None:
        report["dressed_vs_data"] = surface_metrics(data, dressed)
        # Never hand out a dressed surface farther from the data than the body itself.
        worse = report["dressed_vs_data"]["p2s_m"] > report["body_vs_data"]["p2s_m"]
        report["residual_kept"] = not worse
        if worse:
            report["notes"].append(
                f"residual layer dropped: its surface is farther from the data (P2S {1000 * report['dressed_vs_data']['p2s_m']:.1f} mm) "
                f"than the body's ({1000 * report['body_vs_data']['p2s_m']:.1f} mm)"
            )
            mlp = dressed = None
    report["seconds"]["total"] = time.perf_counter() - t0
    return ScanFit(fit, mlp, dressed, report)


def _orient(field, points: torch.Tensor, normals: torch.Tensor | None) -> torch.Tensor:
    """Normals of points oriented to agree with the body field's gradient (estimated first
    when missing)."""
    from humanfield.fit.scan import _field_gradients
    from humanfield.observe.scan import estimate_normals

    grad = _field_gradients(field, points.float()).double()
    n = estimate_normals(points) if normals is None else normals.double()
    return torch.where(((n * grad).sum(-1) < 0)[:, None], -n, n)
