"""Similarity transforms between a data frame (a scan's units and axes) and the body world."""

from __future__ import annotations

import dataclasses

import torch


@dataclasses.dataclass
class Similarity:
    """x_out = scale * R x_in + t.

    Attributes:
        scale: positive float; R: (3, 3) rotation; t: (3,) translation (output units).
    """

    scale: float
    R: torch.Tensor
    t: torch.Tensor

    @classmethod
    def identity(cls, dtype=torch.float64) -> "Similarity":
        return cls(1.0, torch.eye(3, dtype=dtype), torch.zeros(3, dtype=dtype))

    def apply(self, x: torch.Tensor) -> torch.Tensor:
        """(..., 3) points; differentiable in x."""
        return self.scale * x @ self.R.to(x).T + self.t.to(x)

    def apply_vectors(self, n: torch.Tensor) -> torch.Tensor:
        """Rotate (..., 3) direction vectors (normals); no scale or translation."""
        return n @ self.R.to(n).T

    def inverse(self) -> "Similarity":
        Rt = self.R.T
        return Similarity(1.0 / self.scale, Rt, -(Rt @ self.t) / self.scale)

    def compose(self, first: "Similarity") -> "Similarity":
        """self after ``first``: x -> self(first(x))."""
        R = self.R @ first.R.to(self.R)
        return Similarity(self.scale * first.scale, R, self.scale * (self.R @ first.t.to(self.R)) + self.t)

    def to_dict(self) -> dict:
        return {"scale": float(self.scale), "R": self.R.double().tolist(), "t": self.t.double().tolist()}

    @classmethod
    def from_dict(cls, d: dict) -> "Similarity":
        try:
            return cls(float(d["scale"]), torch.tensor(d["R"], dtype=torch.float64), torch.tensor(d["t"], dtype=torch.float64))
        except (KeyError, TypeError) as exc:
            raise ValueError(f"a similarity needs scale, R and t: {exc}") from None


def rotation_about(axis: torch.Tensor | tuple, angle: float) -> torch.Tensor:
    """(3, 3) float64 rotation by ``angle`` radians about a unit ``axis`` (Rodrigues)."""
    from humanfield.geometry.rotations import rotvec_to_rotmat

    a = torch.nn.functional.normalize(torch.as_tensor(axis, dtype=torch.float64).reshape(3), dim=0)
    return rotvec_to_rotmat((a * angle)[None])[0]
