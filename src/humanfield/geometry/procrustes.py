"""Similarity Procrustes alignment (used by PA-MPJPE)."""

from __future__ import annotations

import torch


def procrustes_align(source: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Best similarity transform (scale, rotation, translation) of ``source`` onto ``target``.

    Args:
        source, target: (..., N, 3) corresponding point sets.
    Returns:
        (..., N, 3) aligned source, minimising the sum of squared distances (Umeyama 1991).
    Differentiable (SVD), except at degenerate configurations.
    """
    mu_s = source.mean(-2, keepdim=True)
    mu_t = target.mean(-2, keepdim=True)
    xs = source - mu_s
    xt = target - mu_t
    var_s = (xs**2).sum((-1, -2))
    cov = xt.transpose(-1, -2) @ xs  # (..., 3, 3)
    u, s, vh = torch.linalg.svd(cov)
    d = torch.sign(torch.det(u @ vh))
    diag = torch.ones_like(s)
    diag[..., -1] = d
    rot = u @ torch.diag_embed(diag) @ vh
    scale = (s * diag).sum(-1) / var_s
    return scale[..., None, None] * xs @ rot.transpose(-1, -2) + mu_t


def rigid_fit(source: torch.Tensor, target: torch.Tensor, weights: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Weighted least-squares rotation and translation (Kabsch) with ``R @ s + t ~ target``.

    Args:
        source, target: (N, 3) corresponding points; weights: (N,) non-negative (default 1).
    Returns:
        R (3, 3) proper rotation, t (3,).
    """
    w = torch.ones(source.shape[0], dtype=source.dtype) if weights is None else weights.to(source.dtype)
    w = w / w.sum().clamp_min(1e-12)
    mu_s, mu_t = (w[:, None] * source).sum(0), (w[:, None] * target).sum(0)
    cov = ((target - mu_t) * w[:, None]).T @ (source - mu_s)
    u, _, vh = torch.linalg.svd(cov)
    d = torch.sign(torch.det(u @ vh))
    rot = u @ torch.diag(torch.stack([torch.ones_like(d), torch.ones_like(d), d])) @ vh
    return rot, mu_t - rot @ mu_s
