"""Objective terms for fitting a body field to 3D evidence (imGHUM supplementary eqs. 2-7).

Small pure functions of a field and data; each returns a scalar (mean over points) and is
differentiable with respect to whatever built the field (body vertices, hence BodyParams).
"""

from __future__ import annotations

import torch

from humanfield.fields.base import Field


def robust(x: torch.Tensor, scale: float | None) -> torch.Tensor:
    """Geman-McClure rho(x) = x^2 / (x^2 + scale^2) * scale (behaves like |x|^2/scale near 0,
    saturates at ``scale`` for outliers); ``scale=None`` gives |x|."""
    if scale is None:
        return x.abs()
    return scale * x * x / (x * x + scale * scale)


def surface_terms(
    field: Field,
    points: torch.Tensor,
    normals: torch.Tensor | None,
    robust_scale: float | None = None,
    outside_weight: float = 1.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """imGHUM eq. 2-3: (mean rho(S(v_i)), mean ||grad S(v_i) - n_i||) over (N, 3) data points.

    The field's normal comes from :meth:`Field.sdf_and_normal` (differentiable; for meshes the
    closest triangle's normal, which is the gradient away from edges). The normal term is 0
    when ``normals`` is None. Points farther than 3 robust scales count with weight 0 in it
    (they are probably outliers). ``outside_weight`` < 1 discounts data points outside the body
    (S > 0): clothing may lie off the skin, the skin may not lie outside the clothing.
    """
    p = points.detach()

    def weighted(s: torch.Tensor) -> torch.Tensor:
        r = robust(s, robust_scale)
        if outside_weight != 1.0:
            r = torch.where(s.detach() > 0, outside_weight * r, r)
        return r.mean()

    if normals is None:
        s = field(p[None], with_semantics=False).sdf[0]
        return weighted(s), s.new_zeros(())
    # Only |S| enters unless outside points are discounted: skip the sign (a mesh field's
    # winding number is three quarters of a query's cost).
    s, g = field.sdf_and_normal(p[None], unsigned=outside_weight == 1.0)
    s, g = s[0], g[0]
    dist = weighted(s)
    err = (g - normals.to(g)).norm(dim=-1)
    if robust_scale is not None:
        w = (s.detach().abs() < 3 * robust_scale).to(err)
        return dist, (w * err).sum() / w.sum().clamp_min(1)
    return dist, err.mean()


def sign_terms(
    field: Field, points: torch.Tensor, normals: torch.Tensor, gamma: torch.Tensor, k: float = 200.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """imGHUM eq. 4-5: points pushed out along the normal must be outside, pushed in inside:
    (mean (phi(k S(v + gamma n)) - 1)^2, mean phi(k S(v - gamma n))^2), phi the sigmoid,
    gamma (N,) metres (|Gaussian| clipped to [0, 0.05])."""
    off = gamma[:, None] * normals
    s = field(torch.cat([points + off, points - off])[None], with_semantics=False).sdf[0]
    n = points.shape[0]
    out, inside = torch.sigmoid(k * s[:n]), torch.sigmoid(k * s[n:])
    return ((out - 1) ** 2).mean(), (inside**2).mean()


def sample_gamma(n: int, generator: torch.Generator | None = None, sigma: float = 0.02, limit: float = 0.05, dtype=torch.float64) -> torch.Tensor:
    """(n,) offsets |N(0, sigma)| clipped to [0, limit] metres."""
    return (torch.randn(n, generator=generator, dtype=dtype) * sigma).abs().clamp_max(limit)


def joint_landmark_term(joints: torch.Tensor, landmarks: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
    """imGHUM eq. 6: mean squared distance between model joints (K, 3) and 3D landmarks (K, 3)."""
    d = ((joints - landmarks.to(joints)) ** 2).sum(-1)
    if weights is None:
        return d.mean()
    w = weights.to(d)
    return (w * d).sum() / w.sum().clamp_min(1e-12)


def semantic_vertices(semantics: torch.Tensor, codes: torch.Tensor) -> torch.Tensor:
    """Indices (K,) of the body vertices whose semantics code (V, 3) is nearest to each of the
    landmark codes (K, 3): surface landmarks are named by where they are on the canonical body."""
    return torch.cdist(codes.to(semantics), semantics).argmin(dim=1)


def surface_landmark_term(vertices: torch.Tensor, semantics: torch.Tensor, codes: torch.Tensor, landmarks: torch.Tensor) -> torch.Tensor:
    """imGHUM eq. 7 through semantics: the body point carrying each landmark's code must lie
    at the landmark. vertices (V, 3), semantics (V, 3), codes (K, 3), landmarks (K, 3)."""
    idx = semantic_vertices(semantics, codes)
    return ((vertices[idx] - landmarks.to(vertices)) ** 2).sum(-1).mean()


def free_space_term(
    field: Field, sensor: torch.Tensor, points: torch.Tensor, margin: float = 0.02, depth: float = 0.3, per_ray: int = 2,
    generator: torch.Generator | None = None, scale: float = 0.03,
) -> torch.Tensor:
    """Visibility: the sensor at ``sensor`` (3,) saw the points (N, 3), so the space it looked
    through just before each of them is empty. Samples q = x - u (x - sensor)/|x - sensor|,
    u uniform in [margin, margin + depth] metres (``per_ray`` per point), must be outside the
    body: the mean robust depth rho(max(0, -S(q))) (Geman-McClure, ``scale``). Zero when no
    body part lies between the sensor and what it saw; differentiable w.r.t. the field."""
    p = points.detach()
    d = torch.nn.functional.normalize(p - sensor.to(p), dim=-1)
    n = p.shape[0]
    u = margin + depth * torch.rand(n, per_ray, generator=generator, dtype=p.dtype)
    q = (p[:, None] - u[..., None] * d[:, None]).reshape(-1, 3)
    s = field(q[None], with_semantics=False).sdf[0]
    return robust(torch.relu(-s), scale).mean()
