"""Differentiable silhouettes by fixed-step sphere tracing (imGHUM supplementary §4.3).

Each ray takes ``steps`` (T = 15) sphere-tracing steps from where it enters the field's box;
the field is then evaluated, with gradients, at the final point p_T and the pixel value is
b = 1 / (eta * S(p_T)^2 + 1), eta = 5000: ~1 on the surface, 0.5 at 1.4 cm, ~0 far away.
"""

from __future__ import annotations

from typing import Literal

import torch

from humanfield.fields.base import Field
from humanfield.geometry.camera import Camera
from humanfield.render.trace import padded_bounds, pair_views, ray_box

At = Literal["last", "min"]


def soft_silhouette(
    field: Field,
    camera: Camera,
    steps: int = 15,
    eta: float = 5000.0,
    at: At = "last",
    unroll: bool = False,
    cutoff: float = 0.1,
) -> torch.Tensor:
    """Soft silhouettes (V, H, W) in [0, 1] of B fields seen by C cameras (B == C, or one of them 1).

    Args:
        steps: sphere-tracing steps T per ray.
        eta: sharpness; b = 1/(eta S^2 + 1).
        at: "last" evaluates S at p_T (the paper); "min" at the step with the smallest distance,
            which keeps grazing rays that passed close to the surface before step T.
        unroll: False (default, fast) treats the traced positions as constants, so gradients
            flow only through the final evaluation S(p_T), as in the paper; True differentiates
            through every step (the exact derivative of the traced image; T times the cost).
        cutoff: metres; rays are traced only inside the field's box grown by ``cutoff``, steps
            are capped at it (so far-away rays cost almost nothing), and pixels whose final
            point is ``cutoff`` or farther from the surface are exactly 0 (default 0.1 m, where
            b = 0.02 for eta = 5000).

    Differentiable with respect to whatever built the field (e.g. ``MeshField`` vertices, hence
    ``BodyParams``) and, with ``unroll``, the cameras. Works in float32 and float64.
    """
    if steps < 1:
        raise ValueError("steps must be at least 1")
    if at not in ("last", "min"):
        raise ValueError(f"at must be 'last' or 'min', got {at!r}")
    views = pair_views(field, camera)
    dtype = field.bounds.dtype
    cam = camera.to(dtype=dtype)
    # Unrolled, the box entry where tracing starts is differentiated too (it moves with the body).
    boxes = padded_bounds(field, cutoff, keep_grad=unroll)
    images = []
    for bi, ci in views:
        fb = field.select(bi)
        o, d = cam[ci].rays()
        o, d = o[0], d[0]
        with torch.set_grad_enabled(unroll and torch.is_grad_enabled()):
            near, far = ray_box(o, d, boxes[bi])
        idx = torch.nonzero(far > near).flatten()
        img = torch.zeros(o.shape[0], dtype=dtype)
        if idx.numel():
            p, close = _trace_fixed(fb, o[idx], d[idx], near[idx], far[idx], steps, at, unroll, cutoff)
            idx, p = idx[close], p[close]
            # Tracing an exact field from outside never crosses the surface: p_T is outside.
            s = (fb.query_outside if fb.is_exact else fb)(p[None], with_semantics=False).sdf[0]
            img = img.index_put((idx,), 1.0 / (eta * s * s + 1.0))
        images.append(img.reshape(cam.height, cam.width))
    return torch.stack(images)


def _trace_fixed(fb: Field, o, d, near, far, steps: int, at: str, unroll: bool, cutoff: float):
    """Final points (N, 3) after ``steps`` sphere-tracing steps (clamped to the box exit) and
    a mask (N,) of those closer than ``cutoff`` to the surface."""
    if unroll:
        t = near
        best_t, best_s = t, None
        for _ in range(steps):
            s = (fb.query_outside if fb.is_exact else fb)(o[None] + t[None, :, None] * d[None], with_semantics=False).sdf[0]
            if at == "min":
                better = s.abs() < best_s.abs() if best_s is not None else torch.ones_like(s, dtype=torch.bool)
                best_t = torch.where(better, t, best_t)
                best_s = s if best_s is None else torch.where(better, s, best_s)
            t = torch.minimum(t + s, far)
        t = best_t if at == "min" else t
        p = o + t[:, None] * d
        with torch.no_grad():
            close = fb.march(p.detach()[None], cutoff)[0] < cutoff
        return p, close
    with torch.no_grad():
        od, dd = o.detach(), d.detach()
        t = near.clone()
        best_t, best_s = t.clone(), torch.full_like(t, float("inf"))
        for _ in range(steps):
            s = fb.march((od + t[:, None] * dd)[None], cutoff)[0]
            if at == "min":
                better = s.abs() < best_s
                best_t = torch.where(better, t, best_t)
                best_s = torch.where(better, s.abs(), best_s)
            t = torch.minimum(t + s, far)
        s = fb.march((od + t[:, None] * dd)[None], cutoff)[0]
        if at == "min":  # the final position counts too
            t = torch.where(s.abs() < best_s, t, best_t)
            s = torch.minimum(s.abs(), best_s)
    return o + t[:, None] * d, s.abs() < cutoff
