"""``NeuralField``: the learned imGHUM network as a :class:`~humanfield.fields.base.Field`.

Extraction, rendering, fitting and the metrics use it exactly like the exact ``MeshField``;
it needs no mesh at query time (the body model runs once, for the skeleton: bone frames,
routing capsules, pose and shape codes).
"""

from __future__ import annotations

import pathlib

import torch

from humanfield.fields.base import Field, FieldSample


class NeuralField(Field):
    """Signed distance and semantics of B bodies from the imGHUM network.

    Args:
        params: ``BodyParams`` (B bodies); may require grad: the field is differentiable
            w.r.t. pose and shape (through the skeleton) and w.r.t. the query points.
        model: the body model (default: ``load_body_model(params.model)``).
        network: an ``ImGHUM``, a checkpoint path, or None for the shipped checkpoint.
        chunk: points per network call (bounds memory for millions of points).

    The distance is learnt, not exact (``is_exact = False``): sphere tracing damps its steps.
    ``part`` is the body part whose network weighs most at the point.
    """

    is_exact = False
    bounds_are_tight = False

    def __init__(self, params, model=None, network=None, chunk: int = 1 << 16) -> None:
        from humanfield.body import load_body_model
        from humanfield.models.imghum import ImGHUM, default_checkpoint, skeleton_from_output

        if model is None:
            model = load_body_model(params.model)
        if network is None or isinstance(network, (str, pathlib.Path)):
            path = pathlib.Path(network) if network is not None else default_checkpoint()
            network = ImGHUM.load(path).requires_grad_(False)
        self.network = network.eval()
        self.params = params
        out = model(params)
        self.skeleton = skeleton_from_output(model, params, out, network.spec)
        v = out.vertices.detach()
        pad = 0.05  # metres: the learnt surface may stray a little outside the body's box
        self._bounds = torch.stack([v.min(1).values - pad, v.max(1).values + pad], dim=1)
        self.chunk = int(chunk)
        self.query_count = 0

    @property
    def batch_size(self) -> int:
        return self.skeleton.batch_size

    @property
    def bounds(self) -> torch.Tensor:
        return self._bounds

    def query(self, points: torch.Tensor, with_semantics: bool = True) -> FieldSample:
        n = points.shape[1]
        self.query_count += points.shape[0] * n
        sdf, sem, part = [], [], []
        grad = torch.is_grad_enabled()
        for s in range(0, max(n, 1), self.chunk):
            p = points[:, s : s + self.chunk]
            with torch.set_grad_enabled(grad):
                d, c, k = self.network(p, self.skeleton, with_semantics=with_semantics)
            sdf.append(d.to(points.dtype))
            if with_semantics:
                sem.append(c.clamp(0, 1).to(points.dtype))
                part.append(k)
        if not with_semantics:
            return FieldSample(torch.cat(sdf, dim=1))
        return FieldSample(torch.cat(sdf, dim=1), torch.cat(sem, dim=1), torch.cat(part, dim=1))

    def select(self, index: int) -> Field:
        if self.batch_size == 1 and index in (0, -1):
            return self
        sub = NeuralField.__new__(NeuralField)
        sub.network, sub.params = self.network, self.params[index]
        sub.skeleton = self.skeleton[index : index + 1 if index != -1 else None]
        sub._bounds = self._bounds[index : index + 1 if index != -1 else None]
        sub.chunk, sub.query_count = self.chunk, 0
        return sub
