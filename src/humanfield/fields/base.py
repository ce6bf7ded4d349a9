"""The ``Field`` interface: signed distance (negative inside) plus semantics, anywhere in space."""

from __future__ import annotations

import abc
import dataclasses

import torch


@dataclasses.dataclass
class FieldSample:
    """Field values at B x N query points.

    Attributes:
        sdf: (B, N) signed distance in metres, negative inside the surface.
        semantics: (B, N, 3) semantics code in [0, 1]^3 at the nearest surface point, or None.
        part: (B, N) long body-part label at the nearest surface point, or None.
    """

    sdf: torch.Tensor
    semantics: torch.Tensor | None = None
    part: torch.Tensor | None = None


class Field(abc.ABC):
    """A batch of B signed-distance fields.

    ``field(points)`` with points (B, N, 3) in metres returns a :class:`FieldSample`; it is
    differentiable with respect to the points and to whatever tensors built the field.
    Consumers (extraction, rendering, fitting, metrics) use only this interface.
    """

    #: True when ``sdf`` is an exact Euclidean distance (1-Lipschitz); approximate fields set
    #: False and consumers use safety factors and damping.
    is_exact: bool = False

    @property
    @abc.abstractmethod
    def batch_size(self) -> int:
        """Number of fields B."""

    @property
    @abc.abstractmethod
    def bounds(self) -> torch.Tensor:
        """(B, 2, 3) axis-aligned box (min corner, max corner), metres, containing the surface."""

    #: True when ``bounds`` is tight around the surface; otherwise extractors probe for it.
    bounds_are_tight: bool = False

    @abc.abstractmethod
    def query(self, points: torch.Tensor, with_semantics: bool = True) -> FieldSample:
        """Evaluate at (B, N, 3) points; ``with_semantics=False`` may skip semantics and part."""

    def __call__(self, points: torch.Tensor, with_semantics: bool = True) -> FieldSample:
        if points.ndim != 3 or points.shape[-1] != 3:
            raise ValueError(f"points must have shape (B, N, 3), got {tuple(points.shape)}")
        if points.shape[0] != self.batch_size:
            raise ValueError(f"points batch {points.shape[0]} does not match field batch {self.batch_size}")
        return self.query(points, with_semantics=with_semantics)

    def sdf_and_normal(self, points: torch.Tensor, unsigned: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """sdf (B, N) and unit outward normals (B, N, 3) at points near the surface, both
        differentiable w.r.t. the field's parameters (for normal-alignment losses).

        ``unsigned``: the caller uses only |sdf|, so a field may return the unsigned distance
        where the sign costs extra (mesh fields: the winding number); here it is ignored.

        Default: the normalised autograd gradient, built with ``create_graph``. Mesh fields
        return the closest triangle's normal instead, which equals the gradient wherever the
        closest point is inside a triangle and stays well conditioned at edges."""
        with torch.enable_grad():
            p = points if points.requires_grad else points.detach().clone().requires_grad_(True)
            sdf = self(p, with_semantics=False).sdf
            (g,) = torch.autograd.grad(sdf.sum(), p, create_graph=True)
        return sdf, torch.nn.functional.normalize(g, dim=-1)

    def query_outside(self, points: torch.Tensor, with_semantics: bool = True) -> FieldSample:
        """:meth:`query` for (B, N, 3) points known to lie outside the surface or on it (ray
        hits, sphere-tracing positions of exact fields): fields may skip the sign there and
        return the unsigned distance, whose gradient outside is the same. Default: query."""
        return self(points, with_semantics=with_semantics)

    def smooth_normals(self, points: torch.Tensor) -> torch.Tensor | None:
        """Optional shading normals (B, N, 3) at surface points, smoother than the gradient of a
        faceted field (e.g. interpolated vertex normals of a mesh); None when the field has
        none. Pictures only: geometry uses the gradient."""
        return None

    def march(self, points: torch.Tensor, cap: float | None = None) -> torch.Tensor:
        """Step sizes for sphere tracing at (B, N, 3) points: (B, N), no gradient.

        Outside the surface a value no larger than the distance to it (times the Lipschitz
        bound for approximate fields), and no larger than ``cap`` metres (fields use the cap to
        skip work far from the surface); may be the unsigned distance when that is cheaper,
        since tracing starts outside. The default is the detached sdf, clamped.
        """
        with torch.no_grad():
            s = self(points, with_semantics=False).sdf.detach()
        return s if cap is None else s.clamp_max(cap)

    #: True when :meth:`ray_cast` gives exact first hits (a fast path for rendering).
    supports_ray_cast: bool = False

    def ray_cast(self, origins: torch.Tensor, dirs: torch.Tensor, t_max: torch.Tensor) -> torch.Tensor:
        """Distance t (B, N) along unit rays (B, N, 3) to the first surface hit, inf on a miss
        or beyond ``t_max`` (B, N). Only fields with ``supports_ray_cast``; no gradient."""
        raise NotImplementedError(f"{type(self).__name__} has no ray-cast fast path; use sphere tracing")

    def select(self, index: int) -> "Field":
        """The field of one batch element (batch size 1)."""
        if self.batch_size == 1 and index in (0, -1):
            return self
        return _Selected(self, index)


class _Selected(Field):
    """View of one element of a batched field (queries the parent with a batch of one)."""

    def __init__(self, parent: Field, index: int) -> None:
        self.parent = parent
        self.index = index % parent.batch_size
        self.is_exact = parent.is_exact
        self.bounds_are_tight = parent.bounds_are_tight

    @property
    def batch_size(self) -> int:
        return 1

    @property
    def bounds(self) -> torch.Tensor:
        return self.parent.bounds[self.index : self.index + 1]

    @property
    def supports_ray_cast(self) -> bool:  # type: ignore[override]
        return self.parent.supports_ray_cast

    def query_outside(self, points: torch.Tensor, with_semantics: bool = True) -> FieldSample:
        if hasattr(self.parent, "query_one"):
            return self.parent.query_one(self.index, points, with_semantics, outside=True)
        return super().query_outside(points, with_semantics)

    def smooth_normals(self, points: torch.Tensor) -> torch.Tensor | None:
        if hasattr(self.parent, "smooth_normals_one"):
            return self.parent.smooth_normals_one(self.index, points)
        return None

    def march(self, points: torch.Tensor, cap: float | None = None) -> torch.Tensor:
        if hasattr(self.parent, "march_one"):
            return self.parent.march_one(self.index, points, cap)
        return super().march(points, cap)

    def ray_cast(self, origins: torch.Tensor, dirs: torch.Tensor, t_max: torch.Tensor) -> torch.Tensor:
        return self.parent.ray_cast_one(self.index, origins, dirs, t_max)

    def query(self, points: torch.Tensor, with_semantics: bool = True) -> FieldSample:
        if hasattr(self.parent, "query_one"):
            return self.parent.query_one(self.index, points, with_semantics)
        full = points.new_zeros(self.parent.batch_size, points.shape[1], 3)
        full[self.index] = points[0]
        s = self.parent.query(full, with_semantics)
        pick = slice(self.index, self.index + 1)
        return FieldSample(
            s.sdf[pick],
            None if s.semantics is None else s.semantics[pick],
            None if s.part is None else s.part[pick],
        )


class SphereField(Field):
    """Analytic field of B spheres: sdf = |p - c| - r; semantics = direction mapped to [0, 1]^3.

    A reference for tests (exact values, known surface) and a cheap example of the interface.
    """

    is_exact = True
    bounds_are_tight = True

    def __init__(self, center: torch.Tensor, radius: torch.Tensor) -> None:
        self.center = center.reshape(-1, 3)
        self.radius = radius.reshape(-1)

    @property
    def batch_size(self) -> int:
        return self.center.shape[0]

    @property
    def bounds(self) -> torch.Tensor:
        r = self.radius[:, None]
        return torch.stack([self.center - r, self.center + r], dim=1)

    def query(self, points: torch.Tensor, with_semantics: bool = True) -> FieldSample:
        rel = points - self.center[:, None]
        dist = rel.norm(dim=-1)
        sdf = dist - self.radius[:, None]
        if not with_semantics:
            return FieldSample(sdf)
        sem = 0.5 * (torch.nn.functional.normalize(rel, dim=-1) + 1)
        return FieldSample(sdf, sem, torch.zeros_like(sdf, dtype=torch.long))
