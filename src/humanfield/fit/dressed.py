"""A dressed surface from one photo: issue 4's residual layer fitted to the person mask.

The body fit explains the person without clothes; the mask shows clothes and hair too. From
the front, only the outline says how far the dressed surface lies off the body:

1. **Outline offsets.** Body vertices on the silhouette contour (normal nearly perpendicular
   to the view ray, and not hidden) are projected into the mask's signed distance transform:
   a contour vertex d pixels inside the mask means the dressed surface lies d pixels further
   out, z d / f metres at its depth.
2. **Spread over the body.** Every vertex takes the inverse-distance weighted offset of its
   nearest contour vertices *of the same body part*, measured on the rest-pose body (so a
   sleeve's thickness goes around the arm, a hoodie's around the torso: a cylinder assumption,
   the only one a single view allows).
   Then a visual-hull carve: offsets whose displaced points would project outside the mask
   are pulled back (spreading puts sleeve thickness on the shoulders' tops, say).
3. **Residual layer.** The MLP S^(s, c) is trained on samples around the body with targets
   s - offset(c) (a small network, 4 x 64 with Fourier features of c, 200 steps): the dressed
   field is ``ResidualField(body, mlp)``, which reposes and reshapes with the body like any
   residual layer.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import torch

from humanfield.fields.residual import ResidualMLP, ResidualTrainConfig, train_residual
from humanfield.geometry.camera import Camera
from humanfield.geometry.triangles import vertex_normals


@dataclasses.dataclass
class DressedConfig:
    """Options of :func:`dressed_from_mask`.

    Attributes:
        contour_cos: |n . view| below which a vertex is on the contour.
        max_out, max_in: clamp of the offsets (metres outward / inward).
        neighbours: contour vertices averaged per vertex.
        mask_threshold: mask probability counted as the person.
        carve_iters: passes pulling back offsets whose points project outside the mask.
        depth_falloff: offsets of vertices facing the camera (or away) are scaled down by up
            to this fraction (from 60 degrees off the view ray to facing it): clothes stand
            off less in depth than at the sides.
        smooth_iters: Laplacian smoothing passes over the spread offsets.
        train: the residual layer's training (a small, fast network by default).
        samples: training samples around the body.
    """

    contour_cos: float = 0.25
    max_out: float = 0.12
    max_in: float = 0.01
    neighbours: int = 12
    mask_threshold: float = 0.5
    carve_iters: int = 4
    depth_falloff: float = 0.5
    smooth_iters: int = 10
    samples: int = 40000
    train: ResidualTrainConfig = dataclasses.field(default_factory=lambda: ResidualTrainConfig(steps=200, batch=1024, width=64, lr=5e-3, fourier=4))


def _signed_distance_px(mask: np.ndarray) -> np.ndarray:
    """(H, W) signed distance (pixels) to the mask's boundary: negative inside, positive out."""
    from scipy.ndimage import distance_transform_edt

    inside = mask.astype(bool)
    if not inside.any():
        return distance_transform_edt(np.ones_like(inside))
    return distance_transform_edt(~inside) - distance_transform_edt(inside)


def _bilinear(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    h, w = img.shape
    u = np.clip(uv[:, 0], 0, w - 1.001)
    v = np.clip(uv[:, 1], 0, h - 1.001)
    u0, v0 = np.floor(u).astype(int), np.floor(v).astype(int)
    a, b = u - u0, v - v0
    return (
        img[v0, u0] * (1 - a) * (1 - b) + img[v0, u0 + 1] * a * (1 - b) + img[v0 + 1, u0] * (1 - a) * b + img[v0 + 1, u0 + 1] * a * b
    )


def _smooth(values: np.ndarray, faces: np.ndarray, n: int, iters: int) -> np.ndarray:
    """``iters`` passes of uniform Laplacian smoothing of per-vertex values over the mesh."""
    import scipy.sparse as sp

    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.concatenate([e, e[:, ::-1]])
    A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    A.data[:] = 1.0
    deg = np.asarray(A.sum(1)).ravel()
    W = sp.diags(1.0 / np.maximum(deg, 1)) @ A
    x = values.copy()
    for _ in range(iters):
        x = 0.5 * x + 0.5 * (W @ x)
    return x


def outline_offsets(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    rest_vertices: torch.Tensor,
    part: torch.Tensor,
    camera: Camera,
    mask: np.ndarray,
    config: DressedConfig = DressedConfig(),
    field=None,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-vertex outward offsets (V,) in metres from the mask's outline, and the contour
    vertex mask (V,) bool. ``vertices`` (V, 3) posed (world), ``rest_vertices`` (V, 3) the
    same body at rest, ``mask`` (H, W) at the camera's resolution; ``field``: the posed body's
    :class:`~humanfield.fields.MeshField` when the caller has one (made here otherwise). Not
    differentiable."""
    from scipy.spatial import cKDTree

    from humanfield.fields import MeshField

    cam = camera.to(dtype=torch.float32)[0:1]
    v = vertices.detach().float()
    n = vertex_normals(v, faces)
    uv, z = cam.project(v[None])
    uv, z = uv[0].numpy(), z[0].numpy()
    eye = cam.center[0] if cam.center.ndim == 2 else cam.center
    view = torch.nn.functional.normalize(v - eye, dim=-1)
    cos = (n * view).sum(-1).abs().numpy()
    h, w = mask.shape
    inside_img = (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1) & (z > 0)
    # Visible: the first hit along the ray from the camera is (about) the vertex itself.
    field = field if field is not None else MeshField(v, faces)
    dist = (v - eye).norm(dim=-1)
    t = field.ray_cast(eye.expand_as(v)[None].contiguous(), view[None].contiguous(), (dist + 1.0)[None])[0]
    visible = (t >= dist - 0.01).numpy()
    contour = (cos < config.contour_cos) & inside_img & visible
    sd = _signed_distance_px(mask >= config.mask_threshold)
    f = float(cam.fx[0])
    off = np.zeros(v.shape[0])
    off[contour] = -_bilinear(sd, uv[contour]) * z[contour] / f
    off = np.clip(off, -config.max_in, config.max_out)
    # Spread along each part on the rest body.
    rest = rest_vertices.detach().double().numpy()
    part_np = part.numpy()
    out = np.zeros(v.shape[0])
    for p in np.unique(part_np):
        sel = part_np == p
        src = sel & contour
        if src.sum() == 0:
            continue
        k = int(min(config.neighbours, src.sum()))
        d, j = cKDTree(rest[src]).query(rest[sel], k=k)
        d, j = d.reshape(-1, k), j.reshape(-1, k)
        wgt = 1.0 / (d + 0.01)
        out[sel] = (wgt * off[src][j]).sum(1) / wgt.sum(1)
    out[contour] = off[contour]
    # Facing the camera or away from it, clothes usually stand off the body less than the
    # outline shows at the sides (a garment hangs wider than deep): scale by the view angle.
    facing = np.clip((cos - 0.5) / 0.5, 0.0, 1.0)  # 0 up to 60 degrees from the view, 1 facing it
    out = np.where(contour, out, out * (1.0 - config.depth_falloff * facing))
    # Smooth across part boundaries (the spreading is per part) so that the residual layer
    # does not learn ridges there.
    if config.smooth_iters > 0:
        out = _smooth(out, faces.cpu().numpy(), v.shape[0], config.smooth_iters)
    # Silhouette consistency (a visual-hull carve): no dressed point may project outside the
    # mask. Spreading puts sleeve thickness on the shoulders' tops, say, where the outline
    # shows none; pull every such vertex back by its overshoot, a few times (moving along the
    # normal shifts the projection by less than the offset, so this converges from above).
    out = carve_offsets(out, v, n, cam, sd, config.carve_iters)
    return np.clip(out, -config.max_in, config.max_out), contour


def carve_offsets(offsets: np.ndarray, vertices: torch.Tensor, normals: torch.Tensor, camera: Camera, sd: np.ndarray, iters: int) -> np.ndarray:
    """The visual-hull carve of per-vertex outward ``offsets`` (V,): every vertex whose displaced
    point projects outside the mask (``sd`` its signed distance transform in pixels, > 0
    outside) is pulled back by its overshoot, ``iters`` times (moving along the normal shifts
    the projection by less than the offset, so this converges from above). Not differentiable."""
    cam = camera.to(dtype=torch.float32)[0:1]
    f = float(cam.fx[0])
    out = np.array(offsets, dtype=np.float64)
    nn_ = normals.detach().double().numpy()
    vv = vertices.detach().double().numpy()
    for _ in range(iters):
        moved = torch.from_numpy(vv + out[:, None] * nn_).float()
        uv2, z2 = cam.project(moved[None])
        uv2, z2 = uv2[0].numpy(), z2[0].numpy()
        over = np.maximum(_bilinear(sd, uv2) - 0.5, 0.0) * z2 / f
        shrink = (over > 0) & (out > 0)
        if not shrink.any():
            break
        out[shrink] = np.maximum(out[shrink] - over[shrink], 0.0)
    return out


def dressed_from_mask(
    body_vertices: torch.Tensor,
    faces: torch.Tensor,
    semantics: torch.Tensor,
    rest_vertices: torch.Tensor,
    part: torch.Tensor,
    camera: Camera,
    mask: np.ndarray,
    config: DressedConfig = DressedConfig(),
    progress=None,
    body_field=None,
) -> tuple[ResidualMLP, np.ndarray, dict]:
    """Fit a residual layer so that ``ResidualField(MeshField(body), mlp)`` follows the mask's
    outline (see module doc). ``body_field``: that MeshField (with semantics) when the caller
    has made it, so that its tree and sign tables are built once. Returns the layer, the
    per-vertex offsets (V,) and figures."""
    from humanfield.fields import MeshField

    t0 = time.perf_counter()
    body = body_field if body_field is not None else MeshField(body_vertices.detach().float(), faces, semantics=semantics.float())
    offsets, contour = outline_offsets(body_vertices, faces, rest_vertices, part, camera, mask, config, body)
    mlp, info = residual_from_offsets(body, body_vertices, faces, offsets, config, progress)
    info.update(
        {
            "seconds": time.perf_counter() - t0,
            "contour_vertices": int(contour.sum()),
            "offset_m": {"mean": float(offsets.mean()), "max": float(offsets.max()), "min": float(offsets.min())},
        }
    )
    return mlp, offsets, info


def residual_from_offsets(body, body_vertices: torch.Tensor, faces: torch.Tensor, offsets: np.ndarray, config: DressedConfig = DressedConfig(),
                          progress=None) -> tuple[ResidualMLP, dict]:  # fmt: skip
    """The residual layer of a body displaced by per-vertex ``offsets`` (V,) metres (outward >
    0): the MLP is trained on ``config.samples`` points spread around the body (1 and 4 cm) with
    targets s - offset(nearest vertex), so ``ResidualField(body, mlp)`` is that displaced body
    and reposes with it. ``body`` is the body's MeshField with semantics."""
    from scipy.spatial import cKDTree

    from humanfield.geometry import sample_surface

    g = torch.Generator().manual_seed(config.train.seed)
    v = body_vertices.detach().double()
    pts, _, _, _ = sample_surface(v, faces, config.samples, generator=g)
    # Samples spread from inside the body to past the furthest offset.
    sigma = torch.cat([torch.full((pts.shape[0] // 2,), 0.01), torch.full((pts.shape[0] - pts.shape[0] // 2,), 0.04)]).double()
    x = (pts + torch.randn(pts.shape, generator=g, dtype=torch.float64) * sigma[:, None]).float()
    with torch.no_grad():
        s = body.query(x[None], with_semantics=True)
    bs, bc = s.sdf[0].float(), s.semantics[0].float()
    _, j = cKDTree(v.numpy()).query(x.double().numpy())
    target = bs - torch.from_numpy(np.asarray(offsets)[j]).float()
    return train_residual(bs, bc, target, config.train, progress)
