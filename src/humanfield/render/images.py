"""Pictures people look at, from a :class:`RenderResult`: shaded, depth, semantic, part, masks.

Every function returns uint8 numpy arrays, (H, W, 3) RGB (or (H, W, 4) RGBA when
``background`` is None, transparent off the body), one view at a time (``view`` index).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from humanfield.body.parts import PART_COLORS
from humanfield.render.trace import RenderResult

Colour = tuple[int, int, int]
WHITE: Colour = (255, 255, 255)

# Lights in camera coordinates (x right, y down, z forward), pointing from the surface to the
# light: a key light from the upper left and a weaker fill from the right, plus ambient.
_LIGHTS = [((-0.45, -0.65, -1.0), 0.65), ((0.7, -0.1, -0.6), 0.25)]
_AMBIENT = 0.22

# Perceptually ordered colour map (a short version of matplotlib's viridis), for depth.
_VIRIDIS = np.array(
    [[68, 1, 84], [72, 40, 120], [62, 74, 137], [49, 104, 142], [38, 130, 142],
     [31, 158, 137], [53, 183, 121], [110, 206, 88], [181, 222, 43], [253, 231, 37]],
    dtype=np.float64,
)


def _camera_normals(res: RenderResult, view: int, smooth: bool = True, hit_only: bool = False) -> np.ndarray:
    """(H, W, 3) normals in camera axes, or (N, 3) at the hit pixels only with ``hit_only``."""
    src = res.shading_normals if smooth and res.shading_normals is not None else res.normals
    src = src[view][res.hit[view]] if hit_only else src[view]
    return (src.double() @ res.camera.R[view].double().T).numpy()


def lighting(res: RenderResult, view: int = 0, specular: float = 0.18) -> np.ndarray:
    """(H, W) shading factor in [0, ~1.1] from the normals: ambient + two Lambert lights +
    a Blinn highlight of the key light (viewer along -z in camera space)."""
    # Only the hit pixels are lit (missed ones have zero normals: the ambient term alone).
    hit = res.hit[view].numpy()
    n = _camera_normals(res, view, hit_only=True)
    # Rays point away from the camera, so the view vector at a pixel is -ray direction; for
    # shading we use the camera axis (a distant viewer), good enough at these fields of view.
    lit = np.full(n.shape[0], _AMBIENT)
    for direction, power in _LIGHTS:
        l = np.asarray(direction) / np.linalg.norm(direction)
        lit += power * np.clip(n @ l, 0, None)
    key = np.asarray(_LIGHTS[0][0]) / np.linalg.norm(_LIGHTS[0][0])
    half = key + np.array([0.0, 0.0, -1.0])
    half /= np.linalg.norm(half)
    lit += specular * np.clip(n @ half, 0, None) ** 24
    shade = np.full(hit.shape, _AMBIENT)
    shade[hit] = lit
    return shade


def _compose(rgb: np.ndarray, hit: np.ndarray, background: Colour | None) -> np.ndarray:
    rgb = np.clip(rgb, 0, 255).round()
    if background is None:
        alpha = np.where(hit, 255, 0)[..., None]
        return np.concatenate([np.where(hit[..., None], rgb, 0), alpha], axis=-1).astype(np.uint8)
    return np.where(hit[..., None], rgb, np.asarray(background, dtype=np.float64)).astype(np.uint8)


def shaded_picture(
    res: RenderResult,
    view: int = 0,
    colour: Colour = (178, 186, 199),
    background: Colour | None = WHITE,
) -> np.ndarray:
    """Clay-style shaded surface (normals lit by a key and a fill light)."""
    shade = lighting(res, view)[..., None]
    return _compose(shade * np.asarray(colour, dtype=np.float64), res.hit[view].numpy(), background)


def points_picture(camera, points: torch.Tensor, colour: Colour = (150, 90, 60), background: Colour = WHITE) -> np.ndarray:
    """(H, W, 3) picture of points (N, 3) as one-pixel dots seen by ``camera`` (a point
    cloud beside shaded surfaces, in the same view). Points behind the camera or outside the
    picture are left out."""
    w, h = int(camera.width), int(camera.height)
    img = np.empty((h, w, 3), np.uint8)
    img[:] = background
    uv, z = camera.project(points[None].float())
    px = uv[0].round().long()
    ok = (z[0] > 0) & (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
    img[px[ok, 1].numpy(), px[ok, 0].numpy()] = colour
    return img


def normal_picture(res: RenderResult, view: int = 0, background: Colour | None = WHITE) -> np.ndarray:
    """Normal map of the field's gradient: camera-space normal (x right, y up, z towards the
    viewer) as RGB = 255 (n + 1) / 2."""
    n = _camera_normals(res, view, smooth=False) * np.array([1.0, -1.0, -1.0])
    return _compose(127.5 * (n + 1.0), res.hit[view].numpy(), background)


def depth_picture(res: RenderResult, view: int = 0, background: Colour | None = WHITE) -> np.ndarray:
    """Depth coloured with viridis, yellow near to purple far over the visible range."""
    hit = res.hit[view].numpy()
    depth = res.depth[view].double().numpy()
    if not hit.any():
        return _compose(np.zeros(hit.shape + (3,)), hit, background)
    lo, hi = depth[hit].min(), depth[hit].max()
    x = 1.0 - (depth - lo) / max(hi - lo, 1e-9)
    x = np.clip(np.where(hit, x, 0.0), 0, 1) * (len(_VIRIDIS) - 1)
    i = np.minimum(x.astype(int), len(_VIRIDIS) - 2)
    w = (x - i)[..., None]
    rgb = (1 - w) * _VIRIDIS[i] + w * _VIRIDIS[i + 1]
    return _compose(rgb, hit, background)


def semantic_picture(res: RenderResult, view: int = 0, background: Colour | None = (0, 0, 0)) -> np.ndarray:
    """DeepHuman's semantic map: the semantics code in [0, 1]^3 as RGB, unshaded (data, not art)."""
    if res.semantics is None:
        raise ValueError("this field has no semantics (render a body, not a bare mesh)")
    return _compose(255.0 * res.semantics[view].double().numpy(), res.hit[view].numpy(), background)


def part_picture(res: RenderResult, view: int = 0, background: Colour | None = WHITE, shade: bool = True) -> np.ndarray:
    """Body parts in :data:`PART_COLORS`, lightly shaded so the shape stays readable."""
    if res.part is None:
        raise ValueError("this field has no part labels (render a body, not a bare mesh)")
    table = np.asarray(PART_COLORS + [(0, 0, 0)], dtype=np.float64)
    rgb = table[res.part[view].numpy()]  # -1 (background) picks the last row
    if shade:
        rgb = rgb * (0.45 + 0.55 * lighting(res, view, specular=0.0)[..., None])
    return _compose(rgb, res.hit[view].numpy(), background)


def silhouette_picture(mask: torch.Tensor | np.ndarray) -> np.ndarray:
    """(H, W) uint8 mask: 255 where the body is, 0 elsewhere (bool or soft values > 0.5)."""
    m = mask.detach().cpu().numpy() if isinstance(mask, torch.Tensor) else np.asarray(mask)
    if m.dtype != bool:
        m = m > 0.5
    return np.where(m, 255, 0).astype(np.uint8)


def picture(res: RenderResult, kind: str, view: int = 0, background: Colour | None = WHITE) -> np.ndarray:
    """One of the pictures by name: normal (shaded), normalmap, depth, semantics, parts, silhouette."""
    if kind == "normal":
        return shaded_picture(res, view, background=background)
    if kind == "normalmap":
        return normal_picture(res, view, background=background)
    if kind == "depth":
        return depth_picture(res, view, background=background)
    if kind == "semantics":
        return semantic_picture(res, view, background=(0, 0, 0) if background == WHITE else background)
    if kind == "parts":
        return part_picture(res, view, background=background)
    if kind == "silhouette":
        return silhouette_picture(res.hit[view])
    raise ValueError(f"unknown picture kind {kind!r} (normal, normalmap, depth, semantics, parts, silhouette)")


def downsample(image: np.ndarray, factor: int) -> np.ndarray:
    """Box-filter an (H*f, W*f[, C]) uint8 image by ``factor`` (anti-aliasing of supersampled
    renders); RGBA colours are averaged with alpha weights."""
    if factor == 1:
        return image
    h, w = image.shape[0] // factor, image.shape[1] // factor
    x = image[: h * factor, : w * factor].astype(np.float64)
    x = x.reshape(h, factor, w, factor, *image.shape[2:])
    if image.ndim == 3 and image.shape[2] == 4:
        a = x[..., 3:4]
        rgb = (x[..., :3] * a).sum(axis=(1, 3)) / np.maximum(a.sum(axis=(1, 3)), 1e-9)
        return np.concatenate([rgb, a.mean(axis=(1, 3))], axis=-1).round().astype(np.uint8)
    return x.mean(axis=(1, 3)).round().astype(np.uint8)


def outline(mask: np.ndarray, width: int = 2) -> np.ndarray:
    """(H, W) bool band of ``width`` pixels just inside the boundary of a bool mask."""
    m = np.asarray(mask, dtype=bool)
    eroded = m.copy()
    for _ in range(width):
        e = eroded.copy()
        e[1:] &= eroded[:-1]
        e[:-1] &= eroded[1:]
        e[:, 1:] &= eroded[:, :-1]
        e[:, :-1] &= eroded[:, 1:]
        eroded = e
    return m & ~eroded


def overlay(
    photo: np.ndarray,
    render: np.ndarray,
    mask: np.ndarray,
    alpha: float = 0.6,
    line: Colour = (255, 80, 40),
    width: int = 2,
) -> np.ndarray:
    """Blend a render (H, W, 3|4) over a photo (H, W, 3) where ``mask`` (H, W) is set, then draw
    the mask's outline in ``line``. Greyscale or RGBA photos are converted."""
    ph = np.asarray(photo)
    if ph.ndim == 2:
        ph = np.repeat(ph[..., None], 3, axis=-1)
    ph = ph[..., :3].astype(np.float64)
    rd = np.asarray(render)[..., :3].astype(np.float64)
    m = np.asarray(mask, dtype=bool)
    if ph.shape[:2] != rd.shape[:2] or m.shape != ph.shape[:2]:
        raise ValueError(f"photo {ph.shape[:2]}, render {rd.shape[:2]} and mask {m.shape} sizes differ")
    out = np.where(m[..., None], (1 - alpha) * ph + alpha * rd, ph)
    out[outline(m, width)] = line
    return out.round().astype(np.uint8)


def strip(images: Sequence[np.ndarray], gap: int = 0, background: Colour = WHITE) -> np.ndarray:
    """Images of equal height side by side (e.g. front / side / back), ``gap`` pixels apart."""
    if not images:
        raise ValueError("strip needs at least one image")
    h = images[0].shape[0]
    if any(im.shape[0] != h for im in images):
        raise ValueError("strip images must share one height")
    channels = max(im.shape[2] if im.ndim == 3 else 3 for im in images)
    parts = []
    for k, im in enumerate(images):
        if im.ndim == 2:
            im = np.repeat(im[..., None], 3, axis=-1)
        if im.shape[2] < channels:
            im = np.concatenate([im, np.full(im.shape[:2] + (1,), 255, np.uint8)], axis=-1)
        parts.append(im)
        if gap and k < len(images) - 1:
            fill = list(background) + ([255] if channels == 4 else [])
            parts.append(np.broadcast_to(np.asarray(fill, np.uint8), (h, gap, channels)))
    return np.concatenate(parts, axis=1)
