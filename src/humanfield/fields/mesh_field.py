"""The exact signed-distance field of triangle meshes (a posed body, or any watertight mesh)."""

from __future__ import annotations

import concurrent.futures
import os
from typing import Literal

import numpy as np
import torch

from humanfield.fields._warp import (
    PseudoNormals,
    PseudoQuery,
    build_mesh,
    buried_faces,
    cast_rays,
    closest_faces,
    closest_pseudo,
    edge_neighbours,
    morton_order,
    unsigned_distances,
)
from humanfield.fields.base import Field, FieldSample
from humanfield.geometry.triangles import closest_point_on_triangles, vertex_normals

SignMode = Literal["hybrid", "winding", "normal"]


def _threads() -> int:
    return max(1, min(8, os.cpu_count() or 1))


_MIN_SPLIT = 2048  # points per thread below which one launch beats splitting
_POOL: concurrent.futures.ThreadPoolExecutor | None = None


def _pool() -> concurrent.futures.ThreadPoolExecutor:
    """One pool for every field's launches (made on first use; a pool per call cost ~0.1 ms)."""
    global _POOL
    if _POOL is None:
        _POOL = concurrent.futures.ThreadPoolExecutor(_threads(), thread_name_prefix="humanfield-warp")
    return _POOL


class MeshField(Field):
    """Exact SDF of B meshes sharing one topology.

    * distance: to the closest triangle, found with warp's BVH (``wp.Mesh``), then rebuilt in
      torch from that triangle so it is differentiable w.r.t. query points and vertices (by
      Danskin's theorem the gradient through the fixed closest triangle is the true one);
    * sign: the generalised winding number (threshold 0.5; robust to holes and to the
      self-intersections of posed bodies). ``sign='winding'`` evaluates it at every point;
      ``sign='hybrid'`` (default) gives the same signs faster: the angle-weighted pseudo-normal
      of the closest feature (face, edge or vertex) where the closest face is exposed (winding
      ~0 outside, ~1 inside, checked once per field, with two rings of neighbours, and every
      face next to a hole's rim), the winding number elsewhere; ``sign='normal'`` is the
      pseudo-normal only (exact for closed, non-self-intersecting meshes);
    * semantics and part: interpolated at the closest point (part: the closest corner's label).

    Queries are processed in chunks of ``chunk`` points so 10M points run in bounded memory,
    spread over CPU threads (warp releases the GIL inside kernels).

    Args:
        vertices: (B, V, 3) or (V, 3) metres; may require grad.
        faces: (F, 3) long, counter-clockwise from outside.
        semantics: (V, 3) per-vertex code or None; part: (V,) long labels or None.
        sign: "hybrid" (default), "winding" or "normal".
        chunk: points per warp launch (launches run on parallel threads).
        accuracy: Barnes-Hut accuracy of the winding number (warp's beta; higher is exacter).
        hybrid_accuracy: the same for the winding numbers the hybrid sign takes on a closed mesh
            (buried faces and the one-off face check): 1.0 gave the signs of 2.0 on all of 45k
            points next to a posed body's buried faces, 3x faster. Meshes with holes use
            ``accuracy`` there.
        refine: recompute the closest point on the found triangle in torch (exact in float64 and
            differentiable through the barycentrics); None means: when the dtype is float64.
    """

    is_exact = True
    bounds_are_tight = True
    supports_ray_cast = True

    def __init__(
        self,
        vertices: torch.Tensor,
        faces: torch.Tensor,
        semantics: torch.Tensor | None = None,
        part: torch.Tensor | None = None,
        sign: SignMode = "hybrid",
        chunk: int = 1 << 16,
        accuracy: float = 2.0,
        refine: bool | None = None,
        hybrid_accuracy: float = 1.0,
    ) -> None:
        if vertices.ndim == 2:
            vertices = vertices[None]
        if vertices.ndim != 3 or vertices.shape[-1] != 3:
            raise ValueError(f"vertices must have shape (B, V, 3), got {tuple(vertices.shape)}")
        if faces.ndim != 2 or faces.shape[1] != 3 or faces.shape[0] == 0:
            raise ValueError(f"faces must have shape (F, 3) with F > 0, got {tuple(faces.shape)}")
        faces = faces.long()
        if faces.min() < 0 or faces.max() >= vertices.shape[1]:
            raise ValueError("faces index vertices out of range")
        if not torch.isfinite(vertices.detach()).all():
            raise ValueError("vertices contain NaN or infinite values")
        if sign not in ("hybrid", "winding", "normal"):
            raise ValueError(f"sign must be 'hybrid', 'winding' or 'normal', got {sign!r}")
        self.vertices = vertices
        self.faces = faces
        self.semantics = semantics
        self.part = part
        self.sign = sign
        self.chunk = int(chunk)
        self.accuracy = float(accuracy)
        self.hybrid_accuracy = float(hybrid_accuracy)
        self.refine = refine
        dev = "cuda:0" if vertices.is_cuda else "cpu"
        v_np = vertices.detach().float().cpu().numpy()
        f_np = faces.cpu().numpy()
        self._meshes = [build_mesh(v_np[b], f_np, device=dev) for b in range(vertices.shape[0])]
        self._v_np, self._f_np, self._dev = v_np, f_np, dev
        self._tables: dict[tuple[int, str], PseudoNormals] = {}
        self._neighbours: np.ndarray | None = None  # topology, shared with moved() fields
        self.query_count = 0  # number of points evaluated so far (for reports)

    def moved(self, vertices: torch.Tensor) -> "MeshField":
        """The same triangles at new vertex positions (the shape of ``self.vertices``).

        The BVHs are refitted in place instead of rebuilt (about 5.5 against 16 ms for Anny's
        27k triangles): the tree keeps its topology, which stays efficient for the small moves
        between optimisation steps; the answers are exact whatever the move. ``self`` gives
        its BVHs away: querying it afterwards raises RuntimeError."""
        import copy

        if vertices.ndim == 2:
            vertices = vertices[None]
        if vertices.shape != self.vertices.shape:
            raise ValueError(f"moved() needs vertices of shape {tuple(self.vertices.shape)}, got {tuple(vertices.shape)}")
        if not torch.isfinite(vertices.detach()).all():
            raise ValueError("vertices contain NaN or infinite values")
        new = copy.copy(self)
        v_np = vertices.detach().float().cpu().numpy()
        for b, mesh in enumerate(self._meshes):
            mesh.points.assign(np.ascontiguousarray(v_np[b]))
            mesh.refit()
        new.vertices, new._v_np, new._tables, new.query_count = vertices, v_np, {}, 0
        self._meshes = _MovedAway()
        return new

    @classmethod
    def from_body(cls, output, **kwargs) -> "MeshField":
        """Field of a ``BodyOutput`` batch, with its semantics and part labels."""
        return cls(output.vertices, output.faces, output.semantics, output.part, **kwargs)

    @property
    def batch_size(self) -> int:
        return self.vertices.shape[0]

    @property
    def bounds(self) -> torch.Tensor:
        """(B, 2, 3) vertex bounding boxes; differentiable w.r.t. the vertices."""
        v = self.vertices
        return torch.stack([v.min(dim=1).values, v.max(dim=1).values], dim=1)

    # ------------------------------------------------------------------ queries
    def _pseudo_tables(self, b: int, mode: str) -> PseudoNormals:
        """The pseudo-normal tables of field ``b``: in "hybrid" mode with the faces that need the
        winding number flagged (buried ones, and those at a hole's rim), in "normal" none."""
        key = (b, mode)
        if key not in self._tables:
            if self._neighbours is None:
                self._neighbours = edge_neighbours(self._f_np)
            if mode == "hybrid":
                rim = (self._neighbours < 0).any(axis=1)
                flags = buried_faces(
                    self._meshes[b], self._v_np[b], self._f_np, self._fallback_accuracy(), parallel=self._parallel, closed=not rim.any(), also=rim
                )
            else:
                flags = np.zeros(len(self._f_np), dtype=bool)
            sharp = 0.3 if mode == "hybrid" else 0.0
            self._tables[key] = PseudoNormals(self._v_np[b], self._f_np, self._neighbours, flags, self._dev, sharp=sharp)
            if mode == "normal":
                self._tables[key].near = float("inf")  # the pseudo-normal only, as asked
        return self._tables[key]

    def _fallback_accuracy(self) -> float:
        """The winding number's accuracy where the hybrid needs it: near-integer values on a
        closed mesh tolerate ``hybrid_accuracy``; next to a hole they are fractional, and the
        signs of 1.0 and 2.0 differ there (0.04 % of points around a body with an 8 cm hole)."""
        if self._neighbours is None:
            self._neighbours = edge_neighbours(self._f_np)
        return self.hybrid_accuracy if (self._neighbours >= 0).all() else self.accuracy

    def _locate(self, b: int, points: torch.Tensor, outside: bool = False):
        """Closest face (N,), warp barycentrics (N, 2), sign (N,) and the float32 distance (N,)
        or None, for (N, 3) points, chunked and threaded (``outside``: the caller knows the
        points are outside; the sign is +1)."""
        n = points.shape[0]
        mesh = self._meshes[b]
        mode = "outside" if outside else self.sign
        accuracy = self.accuracy
        if mode == "hybrid" and n < self.faces.shape[0] and (b, "hybrid") not in self._tables:
            # Flagging the buried faces costs ~2F winding queries at the hybrid's accuracy and
            # saves most of one per point: not worth it for fewer than ~F points (e.g. the
            # queries of one fitting step). The winding number then runs at the hybrid's
            # accuracy, which a closed mesh tolerates (2.5x faster on a posed body; the same
            # signs as 2.0 on 4,000 points 0-5 cm off it).
            mode, accuracy = "winding", self._fallback_accuracy()
        # The pseudo-normal kernel writes through CPU tensors; CUDA meshes take warp's own
        # pseudo-normal ("normal") or the winding number.
        tables = self._pseudo_tables(b, mode) if mode in ("hybrid", "normal") and not self.vertices.is_cuda else None
        if mode == "hybrid" and tables is None:
            mode, accuracy = "winding", self._fallback_accuracy()

        if tables is not None:
            # Spatially coherent queries traverse the BVH faster (~25 %): visit them along a
            # z-order curve; the kernel writes each answer in place.
            order = morton_order(points) if n > 4 * self.chunk else torch.arange(n)
            out = PseudoQuery(points, order)
            acc = self._fallback_accuracy()
            self._parallel(n, lambda s, e: closest_pseudo(mesh, out, s, e, tables, acc))
            dev = points.device
            return out.face.long().to(dev), out.bary.to(dev), out.sign.to(dev), out.dist.to(dev)

        order = None
        if n > 4 * self.chunk and not points.is_cuda:
            order = morton_order(points)
            points = points[order]

        # Float32 and contiguous here, on the calling thread: the workers then slice without a
        # torch op (one there gives each worker its own OpenMP team, and libgomp then throttles
        # every team's spin-waits: small torch ops on the main thread ran 2x slower after).
        points32 = points.detach().to(torch.float32).contiguous()

        def run(s: int, e: int):
            p = points32[s:e]
            if mode == "outside":
                f, uv, _ = closest_faces(mesh, p, "normal")
                return f, uv, None
            return closest_faces(mesh, p, mode, accuracy)

        parts = self._parallel(n, run)
        face = torch.cat([p[0] for p in parts]).to(points.device).long()  # (int32 from the workers: no torch op there)
        bary = torch.cat([p[1] for p in parts]).to(points.device)
        sign = torch.ones_like(face, dtype=torch.float32) if outside else torch.cat([p[2] for p in parts]).to(points.device)
        if order is not None:
            inv = torch.empty_like(order)
            inv[order] = torch.arange(n, device=order.device)
            face, bary, sign = face[inv], bary[inv], sign[inv]
        return face, bary, sign, None

    def query_one(self, b: int, points: torch.Tensor, with_semantics: bool = True, outside: bool = False) -> FieldSample:
        """Query field ``b`` at (1, N, 3) points (``outside``: see :meth:`Field.query_outside`)."""
        s = self._query_single(b, points[0], with_semantics, outside)
        return FieldSample(s.sdf[None], None if s.semantics is None else s.semantics[None], None if s.part is None else s.part[None])

    def _query_single(self, b: int, p: torch.Tensor, with_semantics: bool, outside: bool = False) -> FieldSample:
        self.query_count += p.shape[0]
        dtype = p.dtype
        with torch.no_grad():
            face, uv, sign, kdist = self._locate(b, p, outside)
        if (face < 0).any():
            raise RuntimeError("BVH query found no closest triangle (empty mesh?)")
        self._last_face = face
        refine = self.refine if self.refine is not None else dtype == torch.float64
        needs_grad = torch.is_grad_enabled() and (p.requires_grad or self.vertices.requires_grad)
        if kdist is not None and not refine and not needs_grad and not with_semantics:
            # The kernel's float32 distance is the one torch would rebuild: skip the gathers.
            return FieldSample(sign.to(dtype) * kdist.to(dtype))
        verts = self.vertices[b].to(dtype)
        tri_idx = self.faces[face]  # (N, 3)
        a, bb, c = verts[tri_idx[:, 0]], verts[tri_idx[:, 1]], verts[tri_idx[:, 2]]
        if refine:
            cp, bary = closest_point_on_triangles(p, a, bb, c)
        else:
            u, v = uv[:, 0].to(dtype), uv[:, 1].to(dtype)
            bary = torch.stack([u, v, 1 - u - v], dim=-1)
            cp = bary[:, 0:1] * a + bary[:, 1:2] * bb + bary[:, 2:3] * c
        diff = p - cp
        dist = torch.sqrt((diff * diff).sum(-1) + torch.finfo(dtype).tiny)
        sdf = sign.to(dtype) * dist
        if not with_semantics:
            return FieldSample(sdf)
        sem = part = None
        if self.semantics is not None:
            s = self.semantics.to(dtype)[tri_idx]  # (N, 3, 3)
            sem = (bary[..., None] * s).sum(1)
        if self.part is not None:
            corner = bary.detach().argmax(dim=-1, keepdim=True)
            part = self.part[tri_idx.gather(1, corner)[:, 0]]
        return FieldSample(sdf, sem, part)

    def _parallel(self, n: int, run) -> list:
        """``run(start, end)`` over consecutive ranges covering n items, in order: at most
        ``self.chunk`` items each, and for CPU meshes split further so that every core gets
        a share (warp runs a CPU launch on one thread; the launches release the GIL), down to
        ``_MIN_SPLIT`` items per range."""
        pieces = max(1, -(-n // self.chunk))
        if not self.vertices.is_cuda:
            pieces = max(pieces, min(_threads(), n // _MIN_SPLIT))
        size = max(1, -(-n // pieces))
        starts = list(range(0, max(n, 1), size))
        if len(starts) == 1 or self.vertices.is_cuda:
            return [run(s, min(s + size, n)) for s in starts]
        return list(_pool().map(lambda s: run(s, min(s + size, n)), starts))

    def smooth_normals_one(self, b: int, points: torch.Tensor) -> torch.Tensor:
        """(1, N, 3) vertex normals interpolated at the closest points of (1, N, 3) points
        (Phong shading normals for pictures; not the field's gradient). No gradient."""
        with torch.no_grad():
            face, uv, _, _ = self._locate(b, points[0].detach(), outside=True)
            vn = vertex_normals(self.vertices[b].detach().to(points.dtype), self.faces)
            u, v = uv[:, 0].to(points.dtype), uv[:, 1].to(points.dtype)
            tri = vn[self.faces[face]]
            n = u[:, None] * tri[:, 0] + v[:, None] * tri[:, 1] + (1 - u - v)[:, None] * tri[:, 2]
        return torch.nn.functional.normalize(n, dim=-1)[None]

    def smooth_normals(self, points: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.smooth_normals_one(b, points[b : b + 1]) for b in range(self.batch_size)])

    def march_one(self, b: int, points: torch.Tensor, cap: float | None = None) -> torch.Tensor:
        """Unsigned distance (1, N), at most ``cap``, of field ``b`` at (1, N, 3) points."""
        p = points[0].detach().to(torch.float32).contiguous()  # no torch op on the workers (see _locate)
        self.query_count += p.shape[0]
        c = 1.0e6 if cap is None else float(cap)
        parts = self._parallel(p.shape[0], lambda s, e: unsigned_distances(self._meshes[b], p[s:e], c))
        return torch.cat(parts).to(device=points.device, dtype=points.dtype)[None]

    def march(self, points: torch.Tensor, cap: float | None = None) -> torch.Tensor:
        return torch.cat([self.march_one(b, points[b : b + 1], cap) for b in range(self.batch_size)])

    def ray_cast_one(self, b: int, origins: torch.Tensor, dirs: torch.Tensor, t_max: torch.Tensor) -> torch.Tensor:
        """First-hit distance (1, N) along (1, N, 3) unit rays of field ``b`` (inf on a miss)."""
        # (float32 and contiguous on this thread: no torch op on the workers, see _locate)
        o, d, tm = (x[0].detach().to(torch.float32).contiguous() for x in (origins, dirs, t_max))
        parts = self._parallel(
            o.shape[0], lambda s, e: cast_rays(self._meshes[b], o[s:e], d[s:e], tm[s:e])[0]
        )
        t = torch.cat(parts).to(device=origins.device, dtype=origins.dtype)
        return torch.where(t >= 0, t, torch.full_like(t, float("inf")))[None]

    def ray_cast(self, origins: torch.Tensor, dirs: torch.Tensor, t_max: torch.Tensor) -> torch.Tensor:
        return torch.cat([self.ray_cast_one(b, origins[b : b + 1], dirs[b : b + 1], t_max[b : b + 1]) for b in range(self.batch_size)])

    def sdf_and_normal(self, points: torch.Tensor, unsigned: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """sdf (B, N) and the closest triangle's outward normal (B, N, 3), differentiable in the
        vertices (and the sdf in the points). ``unsigned``: |sdf| without the winding-number
        sign (about a quarter of the cost of a signed query)."""
        sdfs, normals = [], []
        for b in range(self.batch_size):
            p = points[b]
            sdfs.append(self._query_single(b, p, False, outside=unsigned).sdf)
            face = self._last_face
            verts = self.vertices[b].to(p.dtype)
            tri = verts[self.faces[face]]
            n = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            normals.append(torch.nn.functional.normalize(n, dim=-1))
        return torch.stack(sdfs), torch.stack(normals)

    def query_outside(self, points: torch.Tensor, with_semantics: bool = True) -> FieldSample:
        return self.query(points, with_semantics, outside=True)

    def query(self, points: torch.Tensor, with_semantics: bool = True, outside: bool = False) -> FieldSample:
        samples = [self._query_single(b, points[b], with_semantics, outside) for b in range(self.batch_size)]
        sdf = torch.stack([s.sdf for s in samples])
        sem = None if samples[0].semantics is None else torch.stack([s.semantics for s in samples])
        part = None if samples[0].part is None else torch.stack([s.part for s in samples])
        return FieldSample(sdf, sem, part)


class _MovedAway:
    """Stands in for the BVHs of a MeshField whose BVHs went to :meth:`MeshField.moved`."""

    def __getitem__(self, b):
        raise RuntimeError("this MeshField's BVHs were moved to the field moved() returned; query that one")

    def __iter__(self):
        return self.__getitem__(0)
