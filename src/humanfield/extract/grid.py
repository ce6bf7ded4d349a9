"""The regular grid an extraction runs on (shared by the octree and the dense reference)."""

from __future__ import annotations

import dataclasses

import torch

from humanfield.fields.base import Field


@dataclasses.dataclass(frozen=True)
class Grid:
    """A cube of ``resolution`` cells per axis: corner (i, j, k) sits at origin + voxel * (i, j, k)."""

    origin: torch.Tensor  # (3,) metres
    voxel: float  # metres
    resolution: int  # cells per axis

    @property
    def corners_per_axis(self) -> int:
        return self.resolution + 1

    def points(self, index: torch.Tensor) -> torch.Tensor:
        """(..., 3) integer or fractional grid coordinates -> metres."""
        return self.origin + index.to(self.origin.dtype) * self.voxel


def probe_bounds(field: Field, box: torch.Tensor, samples: int = 32) -> torch.Tensor:
    """Tighten a (2, 3) box around a field's surface by probing a ``samples``^3 grid: keeps the
    cells that the surface can cross (|sdf| within the half-diagonal, doubled for inexact fields)."""
    lo, hi = box[0], box[1]
    step = (hi - lo) / (samples - 1)
    axes = [torch.linspace(float(lo[k]), float(hi[k]), samples, dtype=box.dtype) for k in range(3)]
    pts = torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(1, -1, 3)
    with torch.no_grad():
        sdf = field(pts, with_semantics=False).sdf[0]
    reach = step.norm() * (1.0 if field.is_exact else 2.0)
    near = pts[0][sdf.abs() <= reach]
    if near.shape[0] == 0:
        raise ValueError("the field has no surface inside its stated bounds")
    return torch.stack([near.min(0).values - step, near.max(0).values + step])


def make_grid(field: Field, resolution: int, padding_cells: int = 2) -> Grid:
    """The cube grid around a single field's surface with ``padding_cells`` free cells per side."""
    if field.batch_size != 1:
        raise ValueError("extraction works on one field at a time: use field.select(i)")
    if resolution < 8:
        raise ValueError(f"resolution must be at least 8, got {resolution}")
    box = field.bounds[0].detach().to(torch.float64)
    if not torch.isfinite(box).all() or (box[1] < box[0]).any():
        raise ValueError("the field's bounds are not a valid box")
    if not field.bounds_are_tight:
        box = probe_bounds(field, box)
    return grid_around(box, resolution, padding_cells)


def grid_around(box: torch.Tensor, resolution: int, padding_cells: int = 2) -> Grid:
    """The cube grid of ``resolution`` cells per axis centred on a (2, 3) box (metres) that it
    holds with ``padding_cells`` free cells per side (for a surface known to lie in the box)."""
    box = box.detach().to(torch.float64)
    extent = float((box[1] - box[0]).max())
    extent = max(extent, 1e-6)
    voxel = extent / (resolution - 2 * padding_cells)
    center = (box[0] + box[1]) / 2
    origin = center - voxel * resolution / 2
    return Grid(origin=origin, voxel=voxel, resolution=resolution)
