"""Fields built from other fields: offsets that depend on where on the body a point is nearest
(garments, hair) and plane cuts restricted to body parts (limb differences)."""

from __future__ import annotations

from typing import Callable, Sequence

import torch

from humanfield.fields.base import Field, FieldSample

OffsetFn = Callable[[FieldSample], torch.Tensor]


class OffsetField(Field):
    """``sdf = base.sdf - offset(sample)``: the surface pushed outwards by a per-point amount
    (metres, >= 0) computed from the base field's semantics and part at the point.

    The offset is read at the query point's nearest body point, so it is constant along the
    normal: a garment of thickness ``offset`` over the parts where it is positive. Not exact
    (Lipschitz up to 1 + |grad offset|): extraction and tracing use their safety factors.
    """

    is_exact = False
    bounds_are_tight = False

    def __init__(self, base: Field, offset: OffsetFn, max_offset: float) -> None:
        self.base = base
        self.offset = offset
        self.max_offset = float(max_offset)

    @property
    def batch_size(self) -> int:
        return self.base.batch_size

    @property
    def bounds(self) -> torch.Tensor:
        b = self.base.bounds
        pad = torch.tensor([-self.max_offset, self.max_offset], dtype=b.dtype, device=b.device)
        return b + pad[None, :, None]

    def query(self, points: torch.Tensor, with_semantics: bool = True) -> FieldSample:
        s = self.base(points, with_semantics=True)
        off = self.offset(s).clamp(0.0, self.max_offset)
        return FieldSample(s.sdf - off, s.semantics if with_semantics else None, s.part if with_semantics else None)


class CutField(Field):
    """The base field with everything beyond a plane removed where the nearest body part is one
    of ``parts``: ``sdf = max(base.sdf, (p - point) . normal)`` there, else ``base.sdf``.
    The cut is capped (closed) by the plane. ``normal`` points into the removed side."""

    is_exact = False
    bounds_are_tight = False

    def __init__(self, base: Field, point: torch.Tensor, normal: torch.Tensor, parts: Sequence[int]) -> None:
        self.base = base
        self.point = point.reshape(1, 1, 3)
        self.normal = torch.nn.functional.normalize(normal.reshape(1, 1, 3), dim=-1)
        self.parts = torch.as_tensor(list(parts), dtype=torch.long)

    @property
    def batch_size(self) -> int:
        return self.base.batch_size

    @property
    def bounds(self) -> torch.Tensor:
        return self.base.bounds

    def query(self, points: torch.Tensor, with_semantics: bool = True) -> FieldSample:
        s = self.base(points, with_semantics=True)
        plane = ((points - self.point.to(points)) * self.normal.to(points)).sum(-1)
        cut = torch.isin(s.part, self.parts.to(s.part.device)) if s.part is not None else torch.ones_like(plane, dtype=torch.bool)
        sdf = torch.where(cut, torch.maximum(s.sdf, plane), s.sdf)
        return FieldSample(sdf, s.semantics if with_semantics else None, s.part if with_semantics else None)
