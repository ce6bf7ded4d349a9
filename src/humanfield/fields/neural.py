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
        output: ``model(params)`` when the caller has it already (saves a forward pass).

    The distance is learnt, not exact (``is_exact = False``): sphere tracing damps its steps.
    ``part`` is the label of the body vertex whose semantics code (a rest-pose position) is
    nearest the predicted code, i.e. the part at the nearest surface point as the network sees it.
    """

    is_exact = False
    bounds_are_tight = False

    def __init__(self, params, model=None, network=None, chunk: int = 1 << 16, output=None) -> None:
        from humanfield.body import load_body_model
        from humanfield.models.imghum import ImGHUM, default_checkpoint, skeleton_from_output

        if model is None:
            model = load_body_model(params.model)
        if network is None or isinstance(network, (str, pathlib.Path)):
            path = pathlib.Path(network) if network is not None else default_checkpoint()
            network = ImGHUM.load(path).requires_grad_(False)
        self.network = network.eval()
        self.params = params
        out = output if output is not None else model(params)
        self.skeleton = skeleton_from_output(model, params, out, network.spec)
        v = out.vertices.detach()
        pad = 0.05  # metres: the learnt surface may stray a little outside the body's box
        self._bounds = torch.stack([v.min(1).values - pad, v.max(1).values + pad], dim=1)
        self.chunk = int(chunk)
        self.query_count = 0
        self._labels = _PartLookup.of(model, network)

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
                c = c.clamp(0, 1)
                sem.append(c.to(points.dtype))
                part.append(self._labels(c.detach()))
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
        sub.chunk, sub.query_count, sub._labels = self.chunk, 0, self._labels
        return sub


class _PartLookup:
    """Semantics code -> part label of the body vertex with the nearest code (k-d tree in
    metres on the mean body, built once per model)."""

    _cache: dict[int, "_PartLookup"] = {}

    def __init__(self, semantics: torch.Tensor, part: torch.Tensor, extent: torch.Tensor) -> None:
        from scipy.spatial import cKDTree

        self.extent = extent.double().cpu()
        self.tree = cKDTree((semantics.double().cpu() * self.extent).numpy())
        self.part = part.cpu()

    @classmethod
    def of(cls, model, network) -> "_PartLookup":
        key = id(model)
        if key not in cls._cache:
            cls._cache[key] = cls(model.semantics, model.part, network.sem_box[1] - network.sem_box[0])
        return cls._cache[key]

    def __call__(self, codes: torch.Tensor) -> torch.Tensor:
        flat = (codes.reshape(-1, 3).double().cpu() * self.extent).numpy()
        _, idx = self.tree.query(flat, workers=-1)
        return self.part[torch.from_numpy(idx)].view(codes.shape[:-1]).to(codes.device)
