"""A fast triangle rasteriser (warp kernels, CPU or CUDA) for masks, depth, normal, semantic
maps, and ray-parity voxelisation: the training-data engine's renderer.

Sphere tracing (:mod:`humanfield.render.trace`) renders any field; meshes are faster to
rasterise: one kernel thread per triangle visits the pixel centres inside its projected box,
keeps the nearest depth per pixel (``atomic_min``), and a second pass of the same kernel records
which triangle won. Attributes are then interpolated with perspective-correct barycentrics in torch. Pixel
centres sit at integer coordinates (the project's camera convention), a pixel is covered when its centre lies inside the
projected triangle (top-left ties are not resolved: a centre exactly on a shared edge may be
written by both triangles, which is harmless for the depth test).

Not differentiable (use :func:`humanfield.render.silhouette.soft_silhouette` for gradients).
"""

from __future__ import annotations

import dataclasses
import functools

import torch

from humanfield.fields._warp import warp
from humanfield.geometry.camera import Camera


@functools.lru_cache(maxsize=1)
def _kernels():
    wp = warp()

    @wp.func
    def edge(ax: float, ay: float, bx: float, by: float, px: float, py: float) -> float:
        return (bx - ax) * (py - ay) - (by - ay) * (px - ax)

    @wp.kernel
    def raster_pass(
        uvz: wp.array(dtype=wp.vec3), faces: wp.array(dtype=wp.vec3i), nf: int, nv: int, width: int, height: int, near: float,
        ids: int, zbuf: wp.array3d(dtype=wp.float32), fid: wp.array3d(dtype=wp.int32),
    ):
        # ids 0: keep the nearest depth per pixel; ids 1 (after a depth pass): record the
        # triangle that reaches that depth.
        tid = wp.tid()
        img = tid / nf
        f = tid - img * nf
        tri = faces[f]
        o = img * nv
        a = uvz[o + tri[0]]
        b = uvz[o + tri[1]]
        c = uvz[o + tri[2]]
        if a[2] < near or b[2] < near or c[2] < near:
            return
        area = edge(a[0], a[1], b[0], b[1], c[0], c[1])
        if wp.abs(area) < 1.0e-12:
            return
        x0 = wp.max(int(wp.ceil(wp.min(a[0], wp.min(b[0], c[0])))), 0)
        x1 = wp.min(int(wp.floor(wp.max(a[0], wp.max(b[0], c[0])))), width - 1)
        y0 = wp.max(int(wp.ceil(wp.min(a[1], wp.min(b[1], c[1])))), 0)
        y1 = wp.min(int(wp.floor(wp.max(a[1], wp.max(b[1], c[1])))), height - 1)
        for y in range(y0, y1 + 1):
            for x in range(x0, x1 + 1):
                px = float(x)
                py = float(y)
                w0 = edge(b[0], b[1], c[0], c[1], px, py) / area
                w1 = edge(c[0], c[1], a[0], a[1], px, py) / area
                w2 = 1.0 - w0 - w1
                if w0 >= 0.0 and w1 >= 0.0 and w2 >= 0.0:
                    # perspective-correct depth: 1/z is affine in screen space
                    z = 1.0 / (w0 / a[2] + w1 / b[2] + w2 / c[2])
                    if ids == 0:
                        wp.atomic_min(zbuf, img, y, x, z)
                    elif z <= zbuf[img, y, x]:
                        fid[img, y, x] = f

    @wp.kernel
    def parity_pass(
        xyz: wp.array(dtype=wp.vec3), faces: wp.array(dtype=wp.vec3i), nx: int, ny: int, nz: int,
        delta: wp.array3d(dtype=wp.int32),
    ):
        # Orthographic columns along +z through voxel centres (x, y integers); a crossing at
        # depth z adds +1 (entering: the face looks towards -z) or -1 at the first voxel
        # centre beyond it; a running sum along z is then the winding count.
        f = wp.tid()
        tri = faces[f]
        a = xyz[tri[0]]
        b = xyz[tri[1]]
        c = xyz[tri[2]]
        area = edge(a[0], a[1], b[0], b[1], c[0], c[1])
        if wp.abs(area) < 1.0e-12:
            return
        # outward normal's z is the signed area (right-handed, counter-clockwise faces): a face
        # looking towards -z is where a +z column enters the body
        s = -1
        if area < 0.0:
            s = 1
        x0 = wp.max(int(wp.ceil(wp.min(a[0], wp.min(b[0], c[0])))), 0)
        x1 = wp.min(int(wp.floor(wp.max(a[0], wp.max(b[0], c[0])))), nx - 1)
        y0 = wp.max(int(wp.ceil(wp.min(a[1], wp.min(b[1], c[1])))), 0)
        y1 = wp.min(int(wp.floor(wp.max(a[1], wp.max(b[1], c[1])))), ny - 1)
        for y in range(y0, y1 + 1):
            for x in range(x0, x1 + 1):
                px = float(x)
                py = float(y)
                w0 = edge(b[0], b[1], c[0], c[1], px, py) / area
                w1 = edge(c[0], c[1], a[0], a[1], px, py) / area
                w2 = 1.0 - w0 - w1
                # half-open rule on shared edges so a column through an edge counts once
                inside = (w0 > 0.0 or (w0 == 0.0 and w1 > 0.0)) and (w1 > 0.0 or (w1 == 0.0 and w2 > 0.0)) and (w2 > 0.0 or (w2 == 0.0 and w0 > 0.0))
                if inside:
                    z = w0 * a[2] + w1 * b[2] + w2 * c[2]
                    k = wp.max(int(wp.ceil(z)), 0)
                    if k < nz:
                        wp.atomic_add(delta, x, y, k, s)

    return raster_pass, parity_pass


@dataclasses.dataclass
class Raster:
    """Rasterised views (batch-first, B images).

    Attributes:
        face: (B, H, W) long triangle index per pixel, -1 where nothing is seen (None when only
            depth was asked for).
        depth: (B, H, W) camera-space z (metres), inf on the background.
        bary: (B, H, W, 3) perspective-correct barycentric weights of the visible triangle, or
            None.
    """

    face: torch.Tensor | None
    depth: torch.Tensor
    bary: torch.Tensor | None

    @property
    def mask(self) -> torch.Tensor:
        return torch.isfinite(self.depth)

    def interpolate(self, attr: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
        """Per-vertex attributes (V, C) or (B, V, C) -> (B, H, W, C) images (0 on the background)."""
        if self.face is None or self.bary is None:
            raise ValueError("rasterize(..., attributes=True) is needed to interpolate")
        B = self.face.shape[0]
        attr = attr.expand(B, *attr.shape[-2:]) if attr.ndim == 2 else attr
        f = self.face.clamp_min(0)  # (B, H, W)
        corner = faces[f]  # (B, H, W, 3)
        bidx = torch.arange(B).view(B, 1, 1, 1).expand_as(corner)
        vals = attr[bidx, corner]  # (B, H, W, 3, C)
        out = (vals * self.bary[..., None].to(attr.dtype)).sum(-2)
        hit = (self.face >= 0)[..., None]
        return torch.where(hit, out, torch.zeros_like(out))


def rasterize(vertices: torch.Tensor, faces: torch.Tensor, camera: Camera, near: float = 1e-3, attributes: bool = True) -> Raster:
    """Rasterise B meshes ((B, V, 3) or (V, 3) world, metres; shared faces (F, 3)), mesh b
    through camera b (C = B cameras, or one camera for all). Triangles with a vertex nearer
    than ``near`` are skipped (no clipping). ``attributes`` False gives depth (and mask) only."""
    wp = warp()
    cam = camera.to(dtype=torch.float32)
    v = vertices.detach().float()
    v = v[None] if v.ndim == 2 else v
    B, V = v.shape[:2]
    if cam.batch_size not in (1, B):
        raise ValueError(f"{cam.batch_size} cameras for {B} meshes")
    uv, z = cam.project(v if cam.batch_size == B else v.reshape(1, -1, 3))
    uvz = torch.cat([uv, z[..., None]], -1).reshape(B * V, 3).contiguous()
    W, H = int(cam.width), int(cam.height)
    f32 = faces.to(torch.int32).contiguous()
    F = f32.shape[0]
    raster_pass, _ = _kernels()
    zbuf = torch.full((B, H, W), float("inf"))
    fid = torch.full((B, H, W) if attributes else (1, 1, 1), -1, dtype=torch.int32)
    args = [wp.from_torch(uvz, dtype=wp.vec3), wp.from_torch(f32, dtype=wp.vec3i), F, V, W, H, float(near)]
    out = [wp.from_torch(zbuf), wp.from_torch(fid)]
    wp.launch(raster_pass, dim=B * F, inputs=args + [0] + out, device="cpu")
    if not attributes:
        return Raster(face=None, depth=zbuf, bary=None)
    wp.launch(raster_pass, dim=B * F, inputs=args + [1] + out, device="cpu")
    face = fid.long()
    # Perspective-correct barycentrics of each pixel centre in its triangle (torch, vectorised).
    hit = face >= 0
    bary = torch.zeros(B, H, W, 3)
    if hit.any():
        bs, ys, xs = torch.nonzero(hit, as_tuple=True)
        tri = f32[face[bs, ys, xs]].long() + (bs * V)[:, None]
        p = uvz[tri]  # (N, 3, 3)
        px, py = xs.float(), ys.float()
        a, b, c = p[:, 0], p[:, 1], p[:, 2]

        def e(p0, p1, qx, qy):
            return (p1[:, 0] - p0[:, 0]) * (qy - p0[:, 1]) - (p1[:, 1] - p0[:, 1]) * (qx - p0[:, 0])

        area = e(a, b, c[:, 0], c[:, 1])
        w0 = e(b, c, px, py) / area
        w1 = e(c, a, px, py) / area
        w = torch.stack([w0, w1, 1 - w0 - w1], -1) / p[:, :, 2]
        bary[bs, ys, xs] = w / w.sum(-1, keepdim=True)
    return Raster(face=face, depth=zbuf, bary=bary)


def parity_occupancy(vertices_grid: torch.Tensor, faces: torch.Tensor, shape: tuple[int, int, int]) -> torch.Tensor:
    """(X, Y, Z) bool occupancy of a closed mesh whose vertices (V, 3) are given in *voxel
    index coordinates* (voxel centre (i, j, k) at point (i, j, k)): signed ray crossings along z
    through every voxel column, summed; inside where the count is positive (overlapping closed
    shells, e.g. an arm pressed into the torso, stay filled). Exact for watertight meshes up to
    columns that graze an edge or vertex exactly."""
    wp = warp()
    _, parity_pass = _kernels()
    nx, ny, nz = (int(s) for s in shape)
    delta = torch.zeros(nx, ny, nz, dtype=torch.int32)
    xyz = vertices_grid.detach().float().contiguous()
    f32 = faces.to(torch.int32).contiguous()
    wp.launch(parity_pass, dim=f32.shape[0], inputs=[wp.from_torch(xyz, dtype=wp.vec3), wp.from_torch(f32, dtype=wp.vec3i), nx, ny, nz,
                                                   wp.from_torch(delta)], device="cpu")  # fmt: skip
    return delta.cumsum(2, dtype=torch.int32) > 0


def render_mesh(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    camera: Camera,
    near: float = 1e-3,
    semantics: torch.Tensor | None = None,
    part: torch.Tensor | None = None,
):
    """A :class:`~humanfield.render.trace.RenderResult` of one mesh ((V, 3) world, metres)
    through C cameras by rasterising instead of sphere tracing: the same pictures
    (:func:`~humanfield.render.images.shaded_picture`, overlays, semantic maps) at a fraction
    of the cost, without building a field. ``normals`` are the visible triangles' (outward for
    Anny's winding), ``shading_normals`` the interpolated vertex normals. ``semantics`` (V, 3)
    and ``part`` (V,) per vertex give the result's semantics (interpolated) and part (the
    label of the triangle corner nearest the hit), as :class:`~humanfield.fields.MeshField`
    gives them at a surface point. Agrees with :func:`~humanfield.render.trace.render` of the
    mesh's field pixel for pixel except along the outline (tested). Not differentiable."""
    import time

    from humanfield.geometry.triangles import face_normals, vertex_normals
    from humanfield.render.trace import RenderResult

    t0 = time.perf_counter()
    v = vertices.detach().float()
    C = camera.batch_size
    r = rasterize(v.expand(C, *v.shape), faces, camera, near)
    hit = r.face >= 0
    # Attributes at the hit pixels only (a person covers a fraction of the frame).
    where = torch.nonzero(hit, as_tuple=True)
    face = r.face[where]
    w = r.bary[where][..., None]  # (N, 3, 1)
    corner = faces.long()[face]  # (N, 3)

    def scatter(values: torch.Tensor) -> torch.Tensor:
        img = torch.zeros(*hit.shape, 3)
        img[where] = values
        return img

    pts = scatter((v[corner] * w).sum(1))
    normals = scatter(face_normals(v, faces)[face])
    smooth = scatter(torch.nn.functional.normalize((vertex_normals(v, faces)[corner] * w).sum(1), dim=-1))
    sem = lab = None
    if semantics is not None:
        sem = scatter((semantics.detach().float()[corner] * w).sum(1))
    if part is not None:
        lab = torch.full(hit.shape, -1, dtype=torch.long)
        lab[where] = part.long()[corner.gather(1, w[..., 0].argmax(-1, keepdim=True))[:, 0]]
    stats = {"seconds": time.perf_counter() - t0, "method": "raster", "rays": int(hit.numel()), "queries": 0, "steps": 0}
    return RenderResult(camera, hit, r.depth, pts, normals, sem, lab, stats, smooth)
