"""Rotation conversions: roma's, and a fused Rodrigues (``rotvec_to_rotmat``, tested against roma).

Rotation vectors are axis * angle (radians), right-handed; rotation matrices act on column
vectors (x' = R x). All functions accept any leading batch shape and are differentiable.
"""

from __future__ import annotations

import roma
import torch


# Rows of the cross-product matrix [v]x read from (vx, vy, vz, 0) with signs: a gather and a
# multiply instead of nine stacked expressions.
_SKEW_INDEX = (3, 2, 1, 2, 3, 0, 1, 0, 3)
_SKEW_SIGN = (0.0, -1.0, 1.0, 1.0, 0.0, -1.0, -1.0, 1.0, 0.0)
_CONSTANTS: dict = {}


def _constants(dtype: torch.dtype, device: torch.device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The gather index, signs and identity for one dtype and device, made once."""
    key = (dtype, device)
    if key not in _CONSTANTS:
        _CONSTANTS[key] = (
            torch.tensor(_SKEW_INDEX, device=device),
            torch.tensor(_SKEW_SIGN, dtype=dtype, device=device),
            torch.eye(3, dtype=dtype, device=device),
        )
    return _CONSTANTS[key]


def rotvec_to_rotmat(rotvec: torch.Tensor, epsilon: float = 1e-6) -> torch.Tensor:
    """(..., 3) rotation vectors -> (..., 3, 3) rotation matrices. Differentiable (also at 0).

    Rodrigues' formula R = cos t I + sin t [k]x + (1 - cos t) k k^T (t = |r|, k = r / t), and
    I + [r]x below ``epsilon`` radians, as ``roma.rotvec_to_rotmat`` computes it (tested
    against it) in about a third of the tensor operations: a fit builds these for a hundred
    joints at every step, where the operations' overhead, not their arithmetic, is the cost.
    """
    shape = rotvec.shape[:-1]
    r = rotvec.reshape(-1, 3)
    index, sign, eye = _constants(r.dtype, r.device)
    skew_r = (torch.cat([r, torch.zeros_like(r[:, :1])], dim=1).index_select(1, index) * sign).view(-1, 3, 3)
    theta = torch.linalg.vector_norm(r, dim=-1, keepdim=True)  # (N, 1)
    inv = 1.0 / theta.clamp_min(epsilon)
    k = r * inv
    cos, sin = torch.cos(theta)[..., None], torch.sin(theta)[..., None]
    rodrigues = cos * eye + (sin * inv[..., None]) * skew_r + (1 - cos) * (k[:, :, None] * k[:, None, :])
    R = torch.where((theta < epsilon)[..., None], eye + skew_r, rodrigues)
    return R.reshape(*shape, 3, 3)


def rotmat_to_rotvec(rotmat: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation matrices -> (..., 3) rotation vectors with angle in [0, pi]."""
    return roma.rotmat_to_rotvec(rotmat)


def rigid_to_homogeneous(rotmat: torch.Tensor, translation: torch.Tensor | None = None) -> torch.Tensor:
    """(..., 3, 3) rotation and optional (..., 3) translation -> (..., 4, 4) homogeneous matrix."""
    shape = rotmat.shape[:-2]
    t = torch.zeros(*shape, 3, 1, dtype=rotmat.dtype, device=rotmat.device) if translation is None else translation[..., None]
    bottom = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=rotmat.dtype, device=rotmat.device).expand(*shape, 1, 4)
    return torch.cat([torch.cat([rotmat, t.expand(*shape, 3, 1)], dim=-1), bottom], dim=-2)
