"""DeepHuman's detail at inference: a trained vol2vol (:mod:`humanfield.models.deephuman`) as
a function of a fitted body and the photo's person mask (:class:`Detailer`), and what it gives
(:class:`DetailResult`). The input geometry (the grid around the body, the image sampled at
its columns) is shared with the training examples of :mod:`humanfield.models.deephuman_data`,
which import it from here: inference never imports training code.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch
from torch import nn

from humanfield.geometry.camera import Camera


@dataclasses.dataclass(frozen=True)
class Vol2VolDataConfig:
    """What :func:`~humanfield.models.deephuman_data.make_examples` makes, and the grid a
    :class:`Detailer` builds at inference (``volume_shape``, ``margin``).

    Attributes:
        volume_shape: (X, Y, Z) voxels; sides multiples of 32.
        width, height: the engine's render (pixels) before resampling onto the columns.
        margin: the grid's padding around the estimate's box (fraction of its largest side).
        body: "perturbed", "truth" or "fitted" (see the module doc).
        pose_noise: rotation noise of the driven joints (radians, per axis).
        shape_noise: phenotype noise (clamped to [0, 1]).
        scale_noise: log-normal std of the scale about the camera centre.
        world_noise: with "fitted", the metric landmarks' error (metres, per axis).
        dressed: share of dressed people.
        batch: engine batch size.
        rgb: the examples also carry the photo's colours at the columns (the engine's garment
            shading, ``EngineConfig(shading="garments")``, through :func:`photo_colours`), and
            a :class:`Detailer` of such a checkpoint needs the photo.
    """

    volume_shape: tuple[int, int, int] = (64, 96, 64)
    width: int = 192
    height: int = 256
    margin: float = 0.08
    body: str = "perturbed"
    pose_noise: float = 0.08
    shape_noise: float = 0.05
    scale_noise: float = 0.03
    world_noise: float = 0.04
    dressed: float = 0.9
    batch: int = 8
    rgb: bool = False

    @classmethod
    def from_dict(cls, d: dict) -> "Vol2VolDataConfig":
        """From :func:`dataclasses.asdict`'s dict (JSON lists back to tuples)."""
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})

    def __post_init__(self) -> None:
        if self.body not in ("perturbed", "truth", "fitted"):
            raise ValueError(f"body must be 'perturbed', 'truth' or 'fitted', got {self.body!r}")
        if any(s % 32 for s in self.volume_shape):
            raise ValueError(f"volume sides {self.volume_shape} must be multiples of 32")


# ---------------------------------------------------------------------- the input geometry
def grid_around(vertices_c: torch.Tensor, shape: tuple[int, int, int], margin: float) -> tuple[torch.Tensor, float]:
    """Origin (3,) (the centre of voxel [0, 0, 0]) and voxel size of a cubic-voxel grid of
    ``shape`` (X, Y, Z) centred on camera-space vertices' (V, 3) box, the box grown by
    ``margin`` x its largest side on every side fitting along every axis."""
    lo, hi = vertices_c.amin(0), vertices_c.amax(0)
    n = torch.tensor(shape, dtype=torch.float32)
    pad = margin * float((hi - lo).max())
    voxel = float(((hi - lo + 2 * pad) / (n - 1)).max())
    origin = 0.5 * (lo + hi) - 0.5 * (n - 1) * voxel
    return origin.float(), voxel


def columns_image(image: torch.Tensor, camera: Camera, origin: torch.Tensor, voxel: float, shape: tuple[int, int, int],
                  depth: float, scale: int = 1) -> torch.Tensor:  # fmt: skip
    """The image's channels (C, H, W) sampled at the grid's columns: (C, Y scale, X scale).

    Column (x, y)'s centre at camera-space depth ``depth`` (the body's mean depth) is
    projected with ``camera``'s intrinsics and the image is sampled bilinearly there (zero
    outside). ``scale`` > 1 samples scale x scale points per column (at the sub-column
    centres), for the normal refinement's finer grid. Differentiable in the image."""
    X, Y, _ = shape
    cam = camera.to(dtype=torch.float32)
    fx, fy, cx, cy = (float(v[0]) for v in (cam.fx, cam.fy, cam.cx, cam.cy))
    sx = (torch.arange(X * scale, dtype=torch.float32) + 0.5) / scale - 0.5  # column index coordinates
    sy = (torch.arange(Y * scale, dtype=torch.float32) + 0.5) / scale - 0.5
    px = float(origin[0]) + voxel * sx
    py = float(origin[1]) + voxel * sy
    u = fx * px / depth + cx
    v = fy * py / depth + cy
    C, H, W = image.shape
    # grid_sample's normalised coordinates, align_corners=True: -1 at pixel 0, +1 at pixel W - 1.
    gu = (2 * u / max(W - 1, 1) - 1)[None, :].expand(Y * scale, -1)
    gv = (2 * v / max(H - 1, 1) - 1)[:, None].expand(-1, X * scale)
    grid = torch.stack([gu, gv], -1)[None]
    return torch.nn.functional.grid_sample(image[None].float(), grid, mode="bilinear", padding_mode="zeros", align_corners=True)[0]


def photo_colours(rgb: np.ndarray | torch.Tensor, mask: np.ndarray | torch.Tensor) -> torch.Tensor:
    """The photo's colours as the network sees them: (H, W, 3) uint8 (or 0-255 float) and the
    person mask (H, W) probability -> (3, H, W) float in [0, 1], the colours times the mask,
    divided by twice the mean luminance (Rec. 601) of the person's pixels (mask >= 0.5), so that
    the person's mean grey is 0.5 whatever the exposure. Zero where the mask is. Differentiable
    in ``rgb``."""
    c = (rgb if torch.is_tensor(rgb) else torch.tensor(np.asarray(rgb))).float().permute(2, 0, 1) / 255.0  # (a copy: photos may be read-only)
    m = (mask if torch.is_tensor(mask) else torch.tensor(np.asarray(mask))).float()
    if tuple(c.shape[1:]) != tuple(m.shape) or c.shape[0] != 3:
        raise ValueError(f"the photo must be (H, W, 3) with the mask's (H, W) = {tuple(m.shape)}, got {tuple(c.shape[1:]) + (c.shape[0],)}")
    lum = 0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2]
    on = m >= 0.5
    mean = lum[on].mean() if bool(on.any()) else lum.new_tensor(0.5)
    return (0.5 * c * m / mean.clamp_min(1e-3)).clamp(0, 1)


def _unsigned_distance(vertices_c: torch.Tensor, faces: torch.Tensor, points: torch.Tensor, cap: float | None = None, field=None) -> torch.Tensor:
    """(N, 3) points -> (N,) distance (m) to the mesh's closest triangle (warp's BVH), at most
    ``cap``: the BVH descent then skips every node farther than it (the band of a clamped
    distance costs a tenth of an uncapped query; the same values below the cap)."""
    from humanfield.fields import MeshField

    if points.shape[0] == 0:
        return torch.zeros(0)
    field = MeshField(vertices_c.float(), faces) if field is None else field
    return field.march(points[None].float(), cap)[0]


def _grid_points(origin: torch.Tensor, voxel: float, index: torch.Tensor) -> torch.Tensor:
    return origin.float() + voxel * index.float()


def _dilate_axis(m: torch.Tensor, n: int, axis: int) -> torch.Tensor:
    """Bool ``m`` dilated by ``n`` cells either way along ``axis`` (a running count over a
    window of 2n + 1 from a cumulative sum: O(1) a cell, unlike a wide max-pool)."""
    c = nn.functional.pad(m.to(torch.int32).movedim(axis, -1), (n + 1, n)).cumsum(-1)
    return (c[..., 2 * n + 1 :] - c[..., : -(2 * n + 1)] > 0).movedim(-1, axis)


def body_sdf(vertices_c: torch.Tensor, faces: torch.Tensor, occ: torch.Tensor, origin: torch.Tensor, voxel: float, clamp: float = 0.127,
             field=None) -> torch.Tensor:  # fmt: skip
    """The body's signed distance at the grid's voxel centres: (X, Y, Z) float32 metres, > 0
    outside, clamped to +-``clamp``; the sign is ``occ``'s (the parity occupancy the volume
    holds), the magnitude the exact distance to the mesh, computed only within ``clamp`` of
    the occupancy's boundary (beyond it the value is the clamp). ``field``: a
    :class:`~humanfield.fields.MeshField` of the same mesh, when one is built already. Not
    differentiable."""
    n = int(math.ceil(clamp / voxel)) + 1
    o = occ.float()[None, None]
    # Boundary voxels (a 6-neighbour of the other kind), grown by n along each axis in turn.
    edge = (nn.functional.max_pool3d(o, 3, 1, 1) > 0.5) & (-nn.functional.max_pool3d(-o, 3, 1, 1) < 0.5)
    band = edge[0, 0]
    for axis in range(3):
        band = _dilate_axis(band, n, axis)
    idx = band.nonzero()
    d = torch.full(occ.shape, clamp, dtype=torch.float32)
    d[band] = _unsigned_distance(vertices_c, faces, _grid_points(origin, voxel, idx), clamp, field)
    return torch.where(occ.bool(), -d, d)


def fine_grid(origin: torch.Tensor, voxel: float, shape: tuple[int, int, int], scale: int = 2) -> tuple[torch.Tensor, float, tuple[int, int, int]]:
    """The grid ``scale`` x finer over the same box: its origin (voxel [0, 0, 0]'s centre), voxel
    size and shape. Cell-centred, so a coarse voxel's ``scale``^3 sub-voxels are its fine ones
    and trilinear upsampling (``align_corners=False``) maps one onto the other."""
    return origin - 0.5 * voxel * (1.0 - 1.0 / scale), voxel / scale, tuple(scale * s for s in shape)


def fine_body_sdf(vertices_c: torch.Tensor, faces: torch.Tensor, occ_fine: torch.Tensor, coarse_sdf: torch.Tensor, origin_f: torch.Tensor,
                  voxel_f: float, scale: int = 2, band: float = 2.5, field=None) -> torch.Tensor:  # fmt: skip
    """The body's signed distance on the fine grid (:func:`fine_grid`): exact (and signed by
    ``occ_fine``, the fine parity occupancy) within ``band`` coarse voxels of the surface and
    wherever the upsampled coarse distance disagrees with that sign; elsewhere the coarse
    :func:`body_sdf` upsampled trilinearly (smooth there: a distance field is 1-Lipschitz).
    (sX, sY, sZ) float32 metres. ``field``: as :func:`body_sdf`'s. Not differentiable."""
    up = nn.functional.interpolate(coarse_sdf[None, None], scale_factor=scale, mode="trilinear", align_corners=False)[0, 0]
    inside = occ_fine.bool()
    near = (up.abs() < band * voxel_f * scale) | ((up < 0) != inside)
    idx = near.nonzero()
    clamp = float(coarse_sdf.abs().max()) if coarse_sdf.numel() else 0.127
    d = _unsigned_distance(vertices_c, faces, _grid_points(origin_f, voxel_f, idx), clamp, field)
    out = up.clone()
    out[near] = torch.where(inside[near], -d, d)
    return out


# ---------------------------------------------------------------------- the outline's layer
# The blend of the network's growth and removal with the outline layer's (issue 36, fourth
# session), chosen on the campaign's 32 validation people (benchmarks/deephuman_outline_blend.py):
# IoU 0.695 for the network alone, 0.707 with 0.3 of the outline at level 0.35 (a flat optimum:
# 0.4 at 0.4 gives the same).
OUTLINE_WEIGHT = 0.3
OUTLINE_LEVEL = 0.35


def outline_residual(vertices_c: torch.Tensor, offsets: torch.Tensor, origin: torch.Tensor, voxel: float, sdf: torch.Tensor,
                     bound: float) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """The body displaced by per-vertex outward ``offsets`` (V,) metres, as a residual H's two
    channels on its grid: every voxel within the signed distance's clamp band of the body
    (``sdf`` (X, Y, Z) metres, :func:`body_sdf`) takes its nearest vertex's offset o (camera
    frame ``vertices_c`` (V, 3), voxel centres ``origin + voxel * index``); growth max(o, 0),
    removal min(max(-o, 0), ``bound``), each (1, 1, Z, Y, X) like
    :func:`~humanfield.models.deephuman.growth_removal`'s (0 outside the band). Then s = d + R - A
    is d - o there: the offset body's signed distance to first order. Not differentiable."""
    from scipy.spatial import cKDTree

    band = sdf.abs() < float(sdf.abs().max())  # the band body_sdf computed exactly
    off = torch.zeros(sdf.shape, dtype=torch.float32)
    idx = band.nonzero()
    if idx.shape[0]:
        _, j = cKDTree(vertices_c.detach().double().numpy()).query(_grid_points(origin, voxel, idx).double().numpy(), workers=-1)
        off[band] = offsets.float()[torch.from_numpy(np.asarray(j))]
    off = off.permute(2, 1, 0)[None, None]
    return off.clamp_min(0.0), (-off).clamp(0.0, bound)


# ---------------------------------------------------------------------- the photo's silhouette
# The removal bound on the thin or far parts (metres; the network's own is 3 cm): at the
# surface level 0.25 (s = 1.1 cm at a 1 cm temperature) a bound of 1 cm keeps every body voxel
# there, so the lower legs, feet and head cannot thin away (issue 36's "limbs kept"); at a
# higher level (the outline blend's 0.35: s = 0.62 cm) Detailer.predict caps the bounds 1 mm
# inside the level's s.
PART_BOUNDS: dict[str, float] = {"lowerleg_l": 0.01, "lowerleg_r": 0.01, "foot_l": 0.01, "foot_r": 0.01, "head": 0.01}
RAY_GRAZE = 0.2  # rays this close below the level get the least raise (fill_photo_rays' graze): no seam of bumps at the rim
HULL_MARGIN = 0.01  # the detector's median boundary error, a share of the person's height (deephuman-mask-error: 0.0086)


def part_removal_scale(vertices_c: torch.Tensor, faces: torch.Tensor, parts: torch.Tensor, sdf: torch.Tensor, origin: torch.Tensor,
                       voxel: float, part_bounds: dict[str, float], bound: float, field=None, ramp: float | None = None) -> torch.Tensor:  # fmt: skip
    """(X, Y, Z) float in [0, 1]: each voxel's removal bound as a share of ``bound``, from the
    body part nearest it (``parts`` (V,) Anny's part index per vertex, nearest corner of the
    closest triangle): ``part_bounds[name] / bound`` on the named parts, 1 elsewhere, inside
    the body by less than ``bound`` (by ``sdf`` (X, Y, Z) metres: the voxels the removal can
    reach); outside, the share ramps linearly back to 1 over ``ramp`` metres (default two
    voxels), so that the signed field s = d + R - A stays continuous across the body's surface.
    (A cap inside only made s jump there from the cap to the full removal, and where H removes,
    the surface became the body's voxel staircase: scales on the lower legs, feet and head.)
    ``field``: a :class:`~humanfield.fields.MeshField` of the same mesh with ``parts``, when
    one is built already. Not differentiable."""
    from humanfield.body.parts import PART_NAMES
    from humanfield.fields import MeshField

    unknown = sorted(set(part_bounds) - set(PART_NAMES))
    if unknown:
        raise ValueError(f"unknown body parts {unknown}; the parts are {PART_NAMES}")
    out = torch.ones(sdf.shape, dtype=torch.float32)
    ramp = 2.0 * voxel if ramp is None else float(ramp)
    shell = (sdf > -bound) & (sdf < ramp)
    idx = shell.nonzero()
    if idx.shape[0] == 0 or not part_bounds:
        return out
    table = torch.ones(len(PART_NAMES))
    for name, b in part_bounds.items():
        table[PART_NAMES.index(name)] = min(max(float(b) / bound, 0.0), 1.0)
    # Only the closest triangle matters, not the sign: the unsigned query (no winding number).
    field = MeshField(vertices_c.float(), faces, None, parts) if field is None else field
    part = field.query_outside(_grid_points(origin, voxel, idx)[None], with_semantics=True).part[0]
    cap = table[part.long()]
    t = (sdf[shell] / max(ramp, 1e-9)).clamp(0.0, 1.0)  # 0 inside, 1 at ``ramp`` outside
    out[shell] = cap + (1.0 - cap) * t
    return out


def mask_pixels(mask: np.ndarray | torch.Tensor, radius: int) -> torch.Tensor:
    """(H, W) person probability -> (H, W) bool, the mask (>= 0.5) dilated (``radius`` > 0) or
    eroded (< 0) by ``|radius|`` pixels (a square neighbourhood)."""
    m = (torch.as_tensor(np.asarray(mask), dtype=torch.float32) >= 0.5).float()[None, None]
    r = abs(int(radius))
    if r:
        m = nn.functional.max_pool2d(m if radius > 0 else -m, 2 * r + 1, 1, r)
        m = m if radius > 0 else -m
    return m[0, 0] > 0.5


def margin_pixels(mask: np.ndarray | torch.Tensor, margin: float) -> int:
    """``margin`` (a share of the person's height) in pixels of ``mask``: the rows the mask
    (>= 0.5) spans times ``margin``, rounded (0 for an empty mask)."""
    rows = np.flatnonzero((np.asarray(mask) >= 0.5).any(1))
    return int(round(margin * (rows[-1] - rows[0] + 1))) if rows.size else 0


def grid_pixels(camera: Camera, origin: torch.Tensor, voxel: float, shape: tuple[int, int, int]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Where each voxel centre of a camera-frame grid (``origin + voxel * index``, ``shape``
    (X, Y, Z)) projects through ``camera``'s intrinsics: the nearest pixel's (u, v) and whether
    it lies on the image in front of the camera, each (X, Y, Z) (long, long, bool)."""
    cam = camera.to(dtype=torch.float32)
    fx, fy, cx, cy = (float(v[0]) for v in (cam.fx, cam.fy, cam.cx, cam.cy))
    ax = [float(origin[i]) + voxel * torch.arange(n, dtype=torch.float32) for i, n in enumerate(shape)]
    z = ax[2].clamp_min(1e-6)[None, None, :]
    u = torch.round(fx * ax[0][:, None, None] / z + cx).long()  # (X, 1, Z)
    v = torch.round(fy * ax[1][None, :, None] / z + cy).long()  # (1, Y, Z)
    u, v = torch.broadcast_tensors(u, v)
    ok = (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height) & (ax[2] > 0)[None, None, :]
    return u, v, ok


def photo_hull(inside: torch.Tensor, camera: Camera, origin: torch.Tensor, voxel: float, shape: tuple[int, int, int],
               pixels: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:  # fmt: skip
    """The visual hull of one view, voxel by voxel, in perspective: (X, Y, Z) bool, True where
    the voxel centre (camera frame, ``origin + voxel * index``) projects through ``camera``'s
    intrinsics onto a True pixel of ``inside`` (H, W) bool (at the camera's size); centres behind
    the camera or off the image are outside. Unlike :func:`~humanfield.models.deephuman.hull_columns`
    (one depth per column) it is exact for limbs nearer or farther than the body's mean depth.
    ``pixels``: :func:`grid_pixels` of the same grid, when already known. Not differentiable."""
    u, v, ok = pixels if pixels is not None else grid_pixels(camera, origin, voxel, shape)
    if tuple(inside.shape) != (camera.height, camera.width):
        raise ValueError(f"the mask is {tuple(inside.shape)}, the camera {camera.height} x {camera.width}")
    # A gather at clamped pixels, masked by ``ok`` (cheaper than boolean indexing of the grid).
    return inside[v.clamp(0, camera.height - 1), u.clamp(0, camera.width - 1)] & ok


def fill_photo_rays(prob: torch.Tensor, camera: Camera, origin: torch.Tensor, voxel: float, inside: torch.Tensor, threshold: float,
                    max_rays: int = 120_000, chunk: int = 4096, half_depth_px: torch.Tensor | None = None,
                    with_pixels: bool = False, graze: float = 0.0) -> tuple:  # fmt: skip
    """Every camera ray through a True pixel of ``inside`` (H, W) bool meets the surface:
    ``prob`` (X, Y, Z) occupancy probability (camera frame, ``origin + voxel * index``) is
    sampled trilinearly along each pixel's ray at half-voxel steps across the grid; where the
    largest sample stays below ``threshold``, the 8 voxels of the cell holding that sample
    (where the network hedged most: for a residual H, next to the body) are raised to
    ``threshold + 0.05``, so the ray then meets the ``threshold`` surface there, in a wall one
    cell thick that reaches no further than the pixel's own ray cell. ``half_depth_px`` (H, W)
    gives the wall a depth instead: the cells of every sample within that many pixels' worth of
    metres at the peak's depth (``half_depth_px * z / fx``) before and after the peak are raised
    too (e.g. each pixel's distance to the mask's edge: a lens thickest next to the body, thin at
    the outline, where a sleeve or a skirt would be, instead of a fin seen edge-on). ``graze``:
    a ray whose largest sample is within ``graze`` of the level (one that grazes the surface, at
    the outline's rim) gets the least raise instead: its peak cell's 8 voxels go up by what the
    sample lacks of ``threshold + 0.05``, so its trilinear sample meets the level and the surface moves by a
    fraction of a cell, not a cell-sized bump per ray (a seam of bumps along the sides). Pixels
    are thinned by a stride to at most ``max_rays``. Returns the new probability and the number
    of rays filled (and, ``with_pixels``, the (H, W) bool pixels whose rays were filled). Not
    differentiable (a rule after the network)."""
    cam = camera.to(dtype=torch.float32)
    fx, fy, cx, cy = (float(v[0]) for v in (cam.fx, cam.fy, cam.cx, cam.cy))
    X, Y, Z = prob.shape
    pix = inside.nonzero()  # (N, 2) v, u
    done = torch.zeros(inside.shape, dtype=torch.bool)
    if pix.shape[0] == 0:
        return (prob, 0, done) if with_pixels else (prob, 0)
    pix = pix[:: max(1, -(-pix.shape[0] // max_rays))]
    z0, z1 = float(origin[2]), float(origin[2]) + voxel * (Z - 1)
    zs = torch.linspace(max(z0, 1e-3), max(z1, 2e-3), max(2, 2 * Z))
    vol = prob.permute(2, 1, 0)[None, None].float()  # (1, 1, Z, Y, X) for grid_sample
    n = torch.tensor([X - 1, Y - 1, Z - 1], dtype=torch.float32).clamp_min(1)
    raise_to = min(1.0, threshold + 0.05)
    out = prob.clone(memory_format=torch.contiguous_format)  # (flat indices below)
    filled = 0
    for i in range(0, pix.shape[0], chunk):
        p = pix[i : i + chunk].float()
        d = torch.stack([(p[:, 1] - cx) / fx, (p[:, 0] - cy) / fy, torch.ones(p.shape[0])], 1)  # (R, 3), z = 1
        pts = d[:, None, :] * zs[None, :, None]  # (R, K, 3) camera frame
        idx = (pts - origin.float()) / voxel
        g = 2 * idx / n - 1
        val = nn.functional.grid_sample(vol, g[None, None], mode="bilinear", padding_mode="zeros", align_corners=True)[0, 0, 0]  # (R, K)
        top, arg = val.max(1)
        empty = (top < threshold) & (top > 0)
        if not bool(empty.any()):
            continue
        off = torch.stack(torch.meshgrid(*[torch.arange(0, 2)] * 3, indexing="ij"), -1).reshape(-1, 3)
        lim = torch.tensor([X - 1, Y - 1, Z - 1])
        near = empty & (top >= threshold - graze) if graze > 0 else torch.zeros_like(empty)
        if bool(near.any()):
            # The least raise: every corner of the peak cell up by what the sample lacks (the
            # most any ray through it asks), so the trilinear sample reaches the level.
            corner = torch.floor(idx[near, arg[near]]).long()
            cells = torch.minimum((corner[:, None] + off[None]).clamp_min(0), lim).reshape(-1, 3)
            need = (raise_to - top[near]).repeat_interleave(8)
            flat = (cells[:, 0] * Y + cells[:, 1]) * Z + cells[:, 2]
            hit, which = torch.unique(flat, return_inverse=True)
            inc = torch.zeros(hit.shape[0]).scatter_reduce_(0, which, need, "amax")  # per touched voxel, not the grid
            o = out.view(-1)
            o[hit] = (o[hit] + inc).clamp_max(1.0)
            filled += int(near.sum())
            done[pix[i : i + chunk][near, 0], pix[i : i + chunk][near, 1]] = True
            empty = empty & ~near
            if not bool(empty.any()):
                continue
        if half_depth_px is None:
            corner = torch.floor(idx[empty, arg[empty]]).long()  # (E, 3) the cell's lowest corner
        else:
            pe = p[empty].long()
            z_peak = zs[arg[empty]]  # (E,)
            h = half_depth_px[pe[:, 0], pe[:, 1]].float() * z_peak / fx  # metres
            span = (zs[None, :] - z_peak[:, None]).abs() <= h[:, None] + 1e-9  # (E, K), the peak included
            corner = torch.floor(idx[empty][span]).long()
        filled += int(empty.sum())
        done[pix[i : i + chunk][empty, 0], pix[i : i + chunk][empty, 1]] = True
        cells = (corner[:, None] + off[None]).reshape(-1, 3)
        cells = torch.minimum(cells.clamp_min(0), lim)
        cur = out[cells[:, 0], cells[:, 1], cells[:, 2]]
        out[cells[:, 0], cells[:, 1], cells[:, 2]] = torch.clamp_min(cur, raise_to)
    return (out, filled, done) if with_pixels else (out, filled)


def drop_floaters(prob: torch.Tensor, body: torch.Tensor, threshold: float) -> tuple[torch.Tensor, int]:
    """``prob`` (X, Y, Z) with every piece of its ``threshold`` occupancy that touches no voxel
    of ``body`` (X, Y, Z) bool (the body estimate's occupancy) lowered just below the level: the
    pieces (26-connected) not joined to the person, e.g. a ray-rule wall where the detector's
    mask took in a shadow. Nothing joined to the body changes; with no piece on the body, the
    largest is kept. Returns the new probability and the number of voxels dropped. Not
    differentiable."""
    from scipy import ndimage

    occ = (prob >= threshold).numpy()
    if not occ.any():
        return prob, 0
    idx = np.argwhere(occ)
    lo, hi = idx.min(0), idx.max(0) + 1
    box = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi))
    lab, n = ndimage.label(occ[box], structure=np.ones((3, 3, 3), dtype=bool))
    if n <= 1:
        return prob, 0
    keep = np.zeros(n + 1, dtype=bool)
    keep[np.unique(lab[body.numpy()[box] & occ[box]])] = True
    keep[0] = False
    if not keep.any():
        keep[int(np.argmax(np.bincount(lab.ravel())[1:])) + 1] = True
    drop = torch.from_numpy(~keep[lab] & occ[box])
    count = int(drop.sum())
    if count == 0:
        return prob, 0
    out = prob.clone()
    sub = out[box]
    sub[drop] = torch.clamp_max(sub[drop], float(np.nextafter(np.float32(threshold), np.float32(0))))
    out[box] = sub
    return out, count


# ---------------------------------------------------------------------- inference
@dataclasses.dataclass
class DetailResult:
    """vol2vol's output for one photo.

    Attributes:
        probability: (X, Y, Z) float32 occupancy probability, index [x, y, z] in camera space
            (voxel centre = origin + voxel * index), the layout of
            :class:`~humanfield.extract.volume.SemanticVolume`.
        body: (X, Y, Z) bool, the body estimate's occupancy on the same grid (the input).
        origin, voxel: the grid; camera: the photo's camera.
        seconds: {"inputs", "network", "mesh"}.
        threshold: the probability level of the surface (the checkpoint's, chosen on its
            held-out validation subjects; 0.5 when it records none).
        normals: None, or (3, 2Y, 2X) the normal refinement's camera-space normal map of the
            visible side (``full``); :meth:`mesh` then moves the visible side to agree with it.
        refine_info: after :meth:`mesh` with normals, what the move did.
        rays_filled: the camera rays through the mask that the ray rule made meet the surface
            (the network's output left them empty), or None when the rule did not run.
        floaters_dropped: the voxels of the pieces joined to no body voxel that were dropped
            (:func:`drop_floaters`), or None when the rule did not run.
        outline_weight: the share of the outline layer blended into the network's growth and
            removal (None: the network alone).
    """

    probability: np.ndarray
    body: np.ndarray
    origin: np.ndarray
    voxel: float
    camera: Camera
    seconds: dict
    threshold: float = 0.5
    normals: np.ndarray | None = None
    refine_info: dict = dataclasses.field(default_factory=dict)
    rays_filled: int | None = None
    outline_weight: float | None = None
    floaters_dropped: int | None = None

    @property
    def occupancy(self) -> np.ndarray:
        return self.probability >= self.threshold

    def mesh(self):
        """The ``threshold`` level set as a :class:`~humanfield.geometry.mesh.Mesh` in the *world* frame
        (like ``body.ply``), outward-facing triangles. Not differentiable."""
        from skimage.measure import marching_cubes

        from humanfield.geometry.mesh import Mesh

        # Only the box around the occupied voxels (one voxel of air kept on each side, so every
        # edge the surface crosses is inside it): the same triangles, a fraction of the grid.
        occ = self.probability >= self.threshold
        lo = np.zeros(3, dtype=int)
        prob = self.probability
        if occ.any():
            idx = np.argwhere(occ)
            lo = np.maximum(idx.min(0) - 1, 0)
            hi = np.minimum(idx.max(0) + 2, np.array(prob.shape))
            prob = prob[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]
        p = np.pad(prob, 1)  # closed at the grid's sides
        verts, faces, _, _ = marching_cubes(p, level=self.threshold, spacing=(self.voxel,) * 3, gradient_direction="ascent")  # higher inside
        origin = torch.from_numpy(self.origin).float()
        pc = torch.from_numpy(verts.copy()).float() + origin - self.voxel + self.voxel * torch.from_numpy(lo).float()
        faces_t = torch.from_numpy(faces.astype(np.int64))
        if self.normals is not None:
            from humanfield.models.deephuman import refine_visible_surface

            occ = self.occupancy  # [x, y, z]
            front = torch.from_numpy(np.where(occ.any(2), occ.argmax(2), occ.shape[2]).T.copy())
            pc, self.refine_info = refine_visible_surface(pc, faces_t, torch.from_numpy(self.normals), origin, self.voxel, front)
        cam = self.camera.to(dtype=torch.float32)
        world = (pc - cam.t[0]) @ cam.R[0]
        return Mesh(world, faces_t)

    def save(self, path) -> None:
        """Compressed .npz like the semantic volume's: occupancy (uint8, p >= threshold),
        probability (uint8, x 255), threshold, origin, voxel_size, the camera and the axes."""
        from humanfield.io import atomic_path

        cam = self.camera.to_dict()
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                np.savez_compressed(
                    fh, occupancy=self.occupancy.astype(np.uint8), probability=np.round(self.probability * 255).astype(np.uint8),
                    threshold=np.float64(self.threshold),
                    origin=self.origin.astype(np.float64), voxel_size=np.float64(self.voxel), K=np.array(cam["K"]), R=np.array(cam["R"]),
                    t=np.array(cam["t"]), image_size=np.array([cam["width"], cam["height"]]),
                    axes=np.array("index [x, y, z]; voxel centre = origin + voxel_size * index, in camera space "
                                  "(OpenCV: x right, y down, z forward; world = R^T (p - t)); probability = p * 255"),
                )  # fmt: skip


class Detailer:
    """A trained vol2vol as a function of a fitted body and the photo's person mask:
    ``predict(vertices, faces, semantics, camera, mask)`` -> :class:`DetailResult`, built the way
    the training examples are (:func:`~humanfield.models.deephuman_data.examples_from_engine`): the grid around the body, its
    semantic volume, the mask and the body's semantic map resampled at the grid's columns."""

    def __init__(self, net, data: Vol2VolDataConfig, meta: dict | None = None) -> None:
        self.net, self.data, self.meta = net.eval(), data, meta or {}

    @classmethod
    def load(cls, path) -> "Detailer":
        import json

        from humanfield.models.deephuman import load_network

        net, meta = load_network(path)
        data = json.loads(meta["run"]).get("data", {})
        return cls(net, Vol2VolDataConfig.from_dict(data), meta)

    @property
    def has_refiner(self) -> bool:
        """Whether the checkpoint's normal refinement was trained (``train_refiner``)."""
        return "refiner_val" in self.meta

    @property
    def residual(self) -> bool:
        """Whether the checkpoint's H is a residual of the body (issue 36), with its fine output."""
        return self.net.cfg.output == "residual"

    @torch.no_grad()
    def predict(self, vertices: torch.Tensor, faces: torch.Tensor, semantics: torch.Tensor, camera: Camera, mask: np.ndarray,
                refine: bool = False, scale: int | None = None, silhouette: str = "photo", hull_margin: float = HULL_MARGIN,
                parts: torch.Tensor | None = None, part_bounds: dict[str, float] | None = None, fill_depth: bool = True,
                smooth_fill: bool = True, outline: np.ndarray | torch.Tensor | None = None, outline_weight: float | None = None,
                threshold: float | None = None, keep_connected: bool = True, ray_graze: float = RAY_GRAZE,
                image: np.ndarray | torch.Tensor | None = None) -> DetailResult:  # fmt: skip
        """``vertices`` (V, 3) world; ``mask`` (H, W) person probability at the camera's size;
        ``image`` (H, W, 3) uint8 the photo, needed by a checkpoint trained on its colours
        (``data.rgb``; :func:`photo_colours`) and ignored by the others.
        ``refine``: also the normal refinement's map (the checkpoint must have a trained one).
        ``parts`` (V,) the body's part index per vertex (Anny's ``part``): with it, a residual
        H's removal bound is ``part_bounds`` (default :data:`PART_BOUNDS`) on those parts.
        ``scale``: a residual H's output grid is ``scale`` x its own (default 2: 128 x 192 x 128
        from the 64 x 96 x 64 network; the body's exact signed distance there, H's growth and
        removal upsampled, the hull from the mask at those columns); a correction H has only
        its own grid. ``silhouette`` (a residual H): ``"photo"`` clamps to the photo's hull in
        perspective, voxel by voxel (:func:`photo_hull`: the mask dilated by ``hull_margin`` of
        the person's height: the detector's measured error), and makes every camera ray through
        the mask (eroded by a pixel) meet the surface (:func:`fill_photo_rays`); ``"columns"`` does both on the grid's columns at
        the body's mean depth, as training does (:func:`~humanfield.models.deephuman.hull_columns`,
        :func:`~humanfield.models.deephuman.fill_rays`).

        ``outline`` (V,): the body's per-vertex outward offsets (metres) from the mask's outline
        (:func:`~humanfield.fit.dressed.outline_offsets`, the ``--detail none`` layer's): a
        residual H's growth and removal are blended with that displaced body's
        (:func:`outline_residual`), ``outline_weight`` of it (default :data:`OUTLINE_WEIGHT`),
        before the bounds, the hull and the ray rule (which hold as without it); the surface
        level is then :data:`OUTLINE_LEVEL` unless ``threshold`` is given (default: the
        checkpoint's level).

        ``ray_graze``: the ray rule's ``graze`` (:func:`fill_photo_rays`; 0: every empty ray
        gets a wall). ``keep_connected`` (a residual H): the pieces of the surface joined to no body voxel are
        dropped last (:func:`drop_floaters`; ``DetailResult.floaters_dropped`` counts their
        voxels)."""
        if silhouette not in ("photo", "columns"):
            raise ValueError(f"silhouette must be 'photo' or 'columns', got {silhouette!r}")
        if self.data.rgb and image is None:
            raise ValueError("this DeepHuman checkpoint reads the photo's colours: pass image=(H, W, 3) uint8")
        if refine and not self.has_refiner:
            raise ValueError("this DeepHuman checkpoint has no trained normal refinement "
                             "(train one: humanfield train deephuman-normals --from CKPT --out RUN)")  # fmt: skip
        import time

        from humanfield.data.engine import volume_semantics
        from humanfield.models.deephuman import volume_tensor
        from humanfield.render.raster import parity_occupancy, rasterize

        t0 = time.perf_counter()
        shape = self.data.volume_shape
        cam = camera.to(dtype=torch.float32)[0:1]
        v = vertices.detach().float().reshape(-1, 3)
        pc = cam.world_to_camera(v[None])[0]
        origin, voxel = grid_around(pc, shape, self.data.margin)
        occ = parity_occupancy((pc - origin) / voxel, faces, shape)
        sem = volume_semantics(occ, pc, faces, semantics, origin, voxel, 2)
        ras = rasterize(v, faces, cam, attributes=True)
        sem_map = ras.interpolate(semantics.float(), faces)[0]
        img = torch.cat([torch.tensor(np.asarray(mask), dtype=torch.float32)[None], sem_map.permute(2, 0, 1)], 0)
        if self.data.rgb:
            img = torch.cat([img, photo_colours(image, mask)], 0)
        depth = float(pc[:, 2].mean())
        col = columns_image(img, cam, origin, voxel, shape, depth)
        # The column image as the training examples stored it (uint8).
        col = (col.clamp(0, 1) * 255).round() / 255
        t1 = time.perf_counter()
        vol = volume_tensor(occ, sem)[None]
        w = OUTLINE_WEIGHT if outline_weight is None else float(outline_weight)
        if threshold is None:
            threshold = OUTLINE_LEVEL if (outline is not None and self.residual) else float(self.meta.get("threshold", 0.5))
        scale = (2 if scale is None else int(scale)) if self.residual else 1
        out_origin, out_voxel, out_body = origin, voxel, occ
        if not self.residual:
            logits = self.net.vol2vol(vol, col[None])[0, 0]  # (Z, Y, X)
            coarse_logits = logits[None]
            t2 = time.perf_counter()
            mask_cols = col[0]
        else:
            from humanfield.models.deephuman import SDF_CLAMP, growth_removal

            from humanfield.fields import MeshField

            mfield = MeshField(pc, faces, None, parts)  # one BVH for every distance and part query below
            sdf = body_sdf(pc, faces, occ, origin, voxel, SDF_CLAMP, mfield)
            sdf = (sdf * 1000).round().clamp(-127, 127) / 1000  # as the examples store it (int8 mm)
            vol = torch.cat([vol, (sdf / SDF_CLAMP).permute(2, 1, 0)[None, None]], 1)
            t1 = time.perf_counter()
            growth, removal = growth_removal(self.net.vol2vol.raw(vol, col[None]), self.net.cfg)
            t2 = time.perf_counter()
            if outline is not None:
                go, ro = outline_residual(pc, torch.as_tensor(np.asarray(outline), dtype=torch.float32), origin, voxel, sdf, self.net.cfg.removal_bound)
                growth, removal = (1 - w) * growth + w * go, (1 - w) * removal + w * ro
            mask_cols = col[0]
            hull = col[:1] if self.net.cfg.hull else None
            coarse_logits = self.net.vol2vol.logits_from(vol[:, -1:] * SDF_CLAMP, growth, removal, hull, 1)[:, 0]  # as its forward gives
            if scale > 1:
                out_origin, out_voxel, fshape = fine_grid(origin, voxel, shape, scale)
                out_body = parity_occupancy((pc - out_origin) / out_voxel, faces, fshape)
                sdf = fine_body_sdf(pc, faces, out_body, sdf, out_origin, out_voxel, scale, field=mfield)
                mask_cols = columns_image(img[:1], cam, origin, voxel, shape, depth, scale=scale)[0]
            hull_mask = mask_cols[None] if self.net.cfg.hull else None
            vhull = grid_px = None
            if self.net.cfg.hull and silhouette == "photo":
                radius = max(1, margin_pixels(mask, hull_margin))
                out_shape = tuple(out_body.shape)
                grid_px = grid_pixels(cam, out_origin, out_voxel, out_shape)
                vhull = photo_hull(mask_pixels(mask, radius), cam, out_origin, out_voxel, out_shape, grid_px).permute(2, 1, 0)[None]
            rscale = None
            bounds = PART_BOUNDS if part_bounds is None else part_bounds
            if bounds:
                # A part bound keeps every body voxel of the part only if it lies inside the
                # surface level's signed distance (1.1 cm at 0.25, 0.62 cm at 0.35): capped 1 mm
                # below it.
                s_level = self.net.cfg.temperature * math.log((1.0 - threshold) / threshold) if 0.0 < threshold < 1.0 else 0.0
                bounds = {k: min(float(b), max(s_level - 0.001, 0.0)) for k, b in bounds.items()}
            if parts is not None and bounds:
                rscale = part_removal_scale(pc, faces, parts, sdf, out_origin, out_voxel, bounds, self.net.cfg.removal_bound, mfield)
                rscale = rscale.permute(2, 1, 0)[None, None]
            logits = self.net.vol2vol.logits_from(sdf.permute(2, 1, 0)[None, None], growth, removal, hull_mask, scale, hull=vhull,
                                                  removal_scale=rscale)[0, 0]  # fmt: skip
        p = torch.sigmoid(logits)
        filled = None
        if self.residual and silhouette == "photo":  # issue 36's rule; issue 15's checkpoints keep their output
            from scipy.ndimage import distance_transform_edt

            inside = mask_pixels(mask, -1)
            depth_px = torch.from_numpy(distance_transform_edt(inside.numpy())).float() if fill_depth else None
            before = p.permute(2, 1, 0)
            p, filled, rays = fill_photo_rays(before, cam, out_origin, out_voxel, inside, threshold, half_depth_px=depth_px, with_pixels=True,
                                              graze=ray_graze)  # fmt: skip
            if smooth_fill and filled:
                # The walls come in whole cells (boxes seen from the side): blur them into their
                # neighbourhood inside the mask, never below the network's own output, then make
                # the few rays the blur emptied meet the surface again with one-cell walls.
                # (Within the box of the raised cells: the rest of the grid is untouched.)
                idx = (p != before).nonzero()
                lo, hi = (idx.amin(0) - 2).clamp_min(0), torch.minimum(idx.amax(0) + 3, torch.tensor(p.shape))
                box = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi))
                pb, bb = p[box], before[box]
                near = nn.functional.max_pool3d((pb != bb).float()[None, None], 3, 1, 1)[0, 0] > 0
                px = tuple(t[box] for t in grid_px) if grid_px is not None else None
                near &= photo_hull(inside, cam, out_origin + out_voxel * lo.float(), out_voxel, tuple(pb.shape), px)  # within the mask
                blur = nn.functional.avg_pool3d(pb[None, None], 3, 1, 1, count_include_pad=False)[0, 0]
                p = p.clone()
                p[box] = torch.where(near, torch.maximum(blur, bb), pb)
                # Only the rays filled above can have been emptied (elsewhere the blur never lowers).
                p, again = fill_photo_rays(p, cam, out_origin, out_voxel, rays, threshold, graze=ray_graze)
                filled += again
            p = p.permute(2, 1, 0)
        elif self.residual:
            from humanfield.models.deephuman import fill_rays

            inside = -torch.nn.functional.max_pool2d(-(mask_cols >= 0.5).float()[None, None], 3, 1, 1)[0] > 0.5  # eroded by a column
            p = fill_rays(p[None], inside, threshold)[0]
        prob_t, dropped = p.permute(2, 1, 0).contiguous(), None  # (X, Y, Z), as out_body
        if self.residual and keep_connected:
            prob_t, dropped = drop_floaters(prob_t, out_body, threshold)
        prob = prob_t.numpy()
        seconds = {"inputs": t1 - t0, "network": t2 - t1, "output": time.perf_counter() - t2}
        normals = None
        if refine:
            from humanfield.models.deephuman import coarse_and_refined

            fine = (columns_image(img[: self.net.refiner.channels], cam, origin, voxel, shape, depth, scale=2).clamp(0, 1) * 255).round() / 255
            _, ref = coarse_and_refined(self.net, vol, col[None], fine[None], coarse_logits)
            normals = ref[0].numpy()
            seconds["refiner"] = time.perf_counter() - t2
        return DetailResult(prob, out_body.numpy(), out_origin.numpy(), out_voxel, cam, seconds, threshold, normals, rays_filled=filled,
                            outline_weight=w if outline is not None and self.residual else None, floaters_dropped=dropped)  # fmt: skip
