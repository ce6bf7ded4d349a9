"""Images of any ``Field`` by sphere tracing (or an exact ray cast where the field offers one)."""

from __future__ import annotations

import dataclasses
import time
from typing import Callable, Literal

import torch

from humanfield.fields.base import Field
from humanfield.geometry.camera import Camera

Method = Literal["auto", "sphere", "raycast"]


@dataclasses.dataclass
class RenderResult:
    """Per-pixel outputs for C views (images are H x W, row-major, pixel centres at integers).

    Attributes:
        camera: the C cameras.
        hit: (C, H, W) bool, the ray met the surface.
        depth: (C, H, W) camera z of the hit in metres, ``inf`` where missed.
        points: (C, H, W, 3) world hit points (zero where missed).
        normals: (C, H, W, 3) unit outward normals from the field's gradient (zero where missed).
        semantics: (C, H, W, 3) semantics code at the hit (zero where missed), or None.
        part: (C, H, W) long part label, -1 where missed, or None.
        stats: seconds, method, rays traced, field queries, steps.
        shading_normals: (C, H, W, 3) smoother normals for pictures where the field offers them
            (:meth:`Field.smooth_normals`, e.g. a mesh's interpolated vertex normals), or None.
    All tensors are detached (use :func:`soft_silhouette` for gradients).
    """

    camera: Camera
    hit: torch.Tensor
    depth: torch.Tensor
    points: torch.Tensor
    normals: torch.Tensor
    semantics: torch.Tensor | None
    part: torch.Tensor | None
    stats: dict
    shading_normals: torch.Tensor | None = None


def pair_views(field: Field, camera: Camera) -> list[tuple[int, int]]:
    """(field index, camera index) of each output view: B == C pairs them, B or C == 1 broadcasts."""
    b, c = field.batch_size, camera.batch_size
    if b == c:
        return [(i, i) for i in range(b)]
    if b == 1:
        return [(0, i) for i in range(c)]
    if c == 1:
        return [(i, 0) for i in range(b)]
    raise ValueError(f"cannot pair {b} fields with {c} cameras (need equal counts, or one of either)")


def ray_box(origins: torch.Tensor, dirs: torch.Tensor, box: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Entry and exit distances (N,) of rays (N, 3) through an axis-aligned ``box`` (2, 3);
    a ray misses when exit <= entry. Entry is clamped at 0 (rays start at their origin)."""
    inv = 1.0 / torch.where(dirs.abs() < 1e-12, torch.full_like(dirs, 1e-12), dirs)
    t0 = (box[0] - origins) * inv
    t1 = (box[1] - origins) * inv
    near = torch.minimum(t0, t1).amax(dim=-1).clamp_min(0)
    far = torch.maximum(t0, t1).amin(dim=-1)
    return near, far


def padded_bounds(field: Field, pad: float, keep_grad: bool = False) -> torch.Tensor:
    """(B, 2, 3) bounds of the field grown by ``pad`` metres (plus 1 % for non-tight bounds);
    detached unless ``keep_grad``."""
    box = field.bounds if keep_grad else field.bounds.detach()
    extra = pad + (0.0 if field.bounds_are_tight else 0.01 * float((box[:, 1] - box[:, 0]).detach().max()))
    return box + torch.tensor([-extra, extra], dtype=box.dtype, device=box.device)[None, :, None]


def sphere_trace(
    field: Field,
    origins: torch.Tensor,
    dirs: torch.Tensor,
    t_near: torch.Tensor,
    t_far: torch.Tensor,
    max_steps: int = 128,
    hit_eps: float = 3e-5,
    damping: float | None = None,
    refine_steps: int = 12,
    cap: float | None = 0.1,
) -> tuple[torch.Tensor, dict]:
    """First zero crossing along N rays of a one-element ``field``: t (N,), ``inf`` on a miss.

    Marches t += damping * step(p) from ``t_near`` while t <= ``t_far``, where step is
    ``field.march`` (the distance itself for exact fields); a ray hits once its step falls below
    ``hit_eps`` metres. Approximate fields (damping < 1 by default) may overshoot: a negative
    step marks a crossing, located by bisection between the last two positions. Only the rays
    still marching are queried at each step; steps are capped at ``cap`` metres so that fields
    can skip work far from the surface. Not differentiable.
    """
    if damping is None:
        damping = 1.0 if field.is_exact else 0.8
    n = origins.shape[0]
    t = t_near.clone()
    t_last = t.clone()
    result = torch.full_like(t, float("inf"))
    alive = torch.nonzero(t < t_far).flatten()
    queries = steps = 0
    for _ in range(max_steps):
        if alive.numel() == 0:
            break
        steps += 1
        ta = t[alive]
        s = field.march((origins[alive] + ta[:, None] * dirs[alive])[None], cap)[0]
        queries += alive.numel()
        hit = s < hit_eps
        crossed = s < 0
        if crossed.any() and not field.is_exact:
            idx = alive[crossed]
            lo, hi = t_last[idx], ta[crossed]
            for _ in range(refine_steps):
                mid = 0.5 * (lo + hi)
                sm = field.march((origins[idx] + mid[:, None] * dirs[idx])[None])[0]
                queries += idx.numel()
                inside = sm < 0
                hi = torch.where(inside, mid, hi)
                lo = torch.where(inside, lo, mid)
            ta = ta.clone()
            ta[crossed] = hi
        result[alive[hit]] = ta[hit]
        t_last[alive] = ta
        t[alive] = ta + damping * s
        keep = ~hit & (t[alive] <= t_far[alive])
        alive = alive[keep]
    return result, {"queries": queries, "steps": steps, "rays": n, "unfinished": int(alive.numel())}


def render(
    field: Field,
    camera: Camera,
    method: Method = "auto",
    max_steps: int = 128,
    hit_eps: float = 3e-5,
    damping: float | None = None,
    with_semantics: bool = True,
    normal_offset: float = 1e-3,
    progress: Callable[[str, float], None] | None = None,
) -> RenderResult:
    """Render ``field`` (B fields) from ``camera`` (C cameras; B == C, or either is 1).

    ``method``: "sphere" traces the field (works for any field); "raycast" uses the field's exact
    ray cast (``MeshField``); "auto" takes the ray cast when available. Both give the same
    outputs: after the hit distance is found, semantics and part are read from the field at the
    hit, and the normal is the normalised field gradient ``normal_offset`` metres back along the
    ray (where an exact distance field is differentiable). Rays are clipped to the field's
    bounds first. Detached outputs; see :func:`soft_silhouette` for a differentiable image.
    """
    if method not in ("auto", "sphere", "raycast"):
        raise ValueError(f"method must be 'auto', 'sphere' or 'raycast', got {method!r}")
    if method == "raycast" and not field.supports_ray_cast:
        raise ValueError(f"{type(field).__name__} has no ray-cast fast path; use method='sphere'")
    use_cast = method == "raycast" or (method == "auto" and field.supports_ray_cast)
    t0 = time.perf_counter()
    views = pair_views(field, camera)
    dtype = field.bounds.dtype
    cam = camera.to(dtype=dtype)
    h, w = cam.height, cam.width
    boxes = padded_bounds(field, 1e-3)
    outs = []
    stats = {"method": "raycast" if use_cast else "sphere", "rays": 0, "queries": 0, "steps": 0, "unfinished": 0}
    for k, (bi, ci) in enumerate(views):
        fb = field.select(bi)
        o, d = cam[ci].rays()
        o, d = o[0], d[0]
        near, far = ray_box(o, d, boxes[bi])
        idx = torch.nonzero(far > near).flatten()
        oi, di = o[idx], d[idx]
        if use_cast:
            ti = fb.ray_cast(oi[None], di[None], far[idx][None])[0] if idx.numel() else far[idx]
            st = {"rays": int(idx.numel()), "queries": 0, "steps": 1, "unfinished": 0}
        else:
            ti, st = sphere_trace(fb, oi, di, near[idx], far[idx], max_steps, hit_eps, damping)
        for key in ("rays", "queries", "unfinished"):
            stats[key] += st[key]
        stats["steps"] = max(stats["steps"], st["steps"])
        outs.append(_shade(fb, cam[ci], o, d, idx, ti, with_semantics, normal_offset))
        if progress is not None:
            progress("render", (k + 1) / len(views))
    stack = lambda i: None if outs[0][i] is None else torch.stack([x[i] for x in outs])  # noqa: E731
    cams = Camera(
        cam.fx[[c for _, c in views]], cam.fy[[c for _, c in views]], cam.cx[[c for _, c in views]],
        cam.cy[[c for _, c in views]], cam.R[[c for _, c in views]], cam.t[[c for _, c in views]], w, h,
    )
    stats["seconds"] = time.perf_counter() - t0
    res = RenderResult(cams, *(stack(i) for i in range(6)), stats, stack(6))
    shape = (len(views), h, w)
    res.hit, res.depth = res.hit.reshape(shape), res.depth.reshape(shape)
    res.points, res.normals = res.points.reshape(*shape, 3), res.normals.reshape(*shape, 3)
    if res.semantics is not None:
        res.semantics = res.semantics.reshape(*shape, 3)
    if res.part is not None:
        res.part = res.part.reshape(shape)
    if res.shading_normals is not None:
        res.shading_normals = res.shading_normals.reshape(*shape, 3)
    return res


def _shade(fb: Field, cam: Camera, o, d, idx, ti, with_semantics: bool, normal_offset: float):
    """Per-pixel outputs (flat) of one view from hit distances ``ti`` of the rays ``idx``."""
    n = o.shape[0]
    hit_i = torch.isfinite(ti)
    rays = idx[hit_i]
    th = ti[hit_i]
    p = o[rays] + th[:, None] * d[rays]
    hit = torch.zeros(n, dtype=torch.bool)
    hit[rays] = True
    depth = torch.full((n,), float("inf"), dtype=o.dtype)
    depth[rays] = (p @ cam.R[0].T + cam.t[0])[:, 2]
    points = torch.zeros(n, 3, dtype=o.dtype)
    points[rays] = p
    normals = torch.zeros(n, 3, dtype=o.dtype)
    sem = torch.zeros(n, 3, dtype=o.dtype) if with_semantics else None
    part = torch.full((n,), -1, dtype=torch.long) if with_semantics else None
    shading = None
    if rays.numel():
        normals[rays] = field_normals(fb, p - normal_offset * d[rays])
        smooth = fb.smooth_normals(p[None])
        if smooth is not None:
            shading = normals.clone()
            shading[rays] = smooth[0].to(o.dtype)
            # Face the viewer (a hole may show a mesh's inside).
            flip = (shading[rays] * d[rays]).sum(-1) > 0
            shading[rays[flip]] *= -1
        if with_semantics:
            with torch.no_grad():
                s = fb.query_outside(p[None], with_semantics=True)
            if s.semantics is not None:
                sem[rays] = s.semantics[0].detach().to(o.dtype)
            else:
                sem = None
            if s.part is not None:
                part[rays] = s.part[0].detach()
            else:
                part = None
    return hit, depth, points, normals, sem, part, shading


def field_normals(field: Field, points: torch.Tensor) -> torch.Tensor:
    """Unit gradients (N, 3) of a one-element field's sdf at (N, 3) points outside it (detached)."""
    with torch.enable_grad():
        p = points.detach().clone().requires_grad_(True)
        sdf = field.query_outside(p[None], with_semantics=False).sdf
        (g,) = torch.autograd.grad(sdf.sum(), p)
    return torch.nn.functional.normalize(g.detach(), dim=-1)
