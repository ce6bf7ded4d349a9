"""DeepHuman's learned half on Anny: from the semantic volume and the photo to a dressed occupancy
volume (vol2vol), and a refined normal map of its visible side.

The networks (DeepHuman, Zheng et al. 2019, supplementary Table 1; docs/deephuman.md lists every
change):

* **Image encoder G**: 5 convolutions (kernel 4, stride 2) with leaky ReLU, features 8-16-32-64-128,
  on the image resampled onto the volume's columns (:func:`columns_image`): (B, C, Y, X), 192 x
  128 at the paper's size. The channels are what a real photo also yields (the person mask and
  the semantic map of the fitted body; see docs/deephuman.md).
* **vol2vol H**: the semantic volume (B, 4, Z, Y, X) (occupancy + code) through 5 convolutions
  down (8-16-32-64-128) and 5 transposed convolutions up with skip connections, to occupancy
  logits (B, 1, Z, Y, X), as a correction of the input body's occupancy (an untrained H
  returns the body). At every encoder level the matching image level is fused in by the
  volumetric feature transformation (:class:`VolumetricFeatureTransform`): per pixel a scale and
  a shift, carried along the depth axis and applied to every voxel of that column.
* **Normal refinement R**: a U-Net from the image and the normal map of the predicted volume's
  visible side (:func:`front_depth_normals`), at twice the column grid (384 x 256), to a refined
  normal map (tanh, then unit length).

Axes: a volume tensor is (B, C, Z, Y, X) with Z the camera's depth (+z away), Y down and X right,
the layout of :class:`~humanfield.extract.volume.SemanticVolume` ([x, y, z]) permuted so that the
last two axes are the image's rows and columns (:func:`volume_tensor`). Everything here is
differentiable unless its docstring says otherwise.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import torch
from torch import nn

ENCODER = (8, 16, 32, 64, 128)
SDF_CLAMP = 0.127  # metres: the body's signed distance is stored and given clamped to this (int8 mm)
OUTPUTS = ("correction", "residual")


@dataclasses.dataclass(frozen=True)
class DeepHumanConfig:
    """Network sizes (a shipped checkpoint records the ones it was trained with).

    Attributes:
        image_channels: channels of the column image H sees (default 4: mask + semantic map
            code; 7 with the photo's colours after them, :func:`~humanfield.models.deephuman_detail.photo_colours`).
        refiner_channels: the first channels of the (fine) column image R sees (None: all
            ``image_channels``).
        volume_channels: channels of the input volume (occupancy + the 3 semantic codes).
        features: the encoders' widths per level (the paper's 8-16-32-64-128).
        vft: fuse the image into the volume at every level (False: the image is not used).
        mask_volume: also give H's first convolution the column image's mask channel carried
            along depth (the visual hull at full resolution; the VFT's first level is at half
            resolution, where a leg is two voxels wide).
        normal_features: the normal refinement U-Net's widths per level.
        output: "correction" (issues 15's H: free logits added to +-6 on the body's occupancy)
            or "residual" (issue 36: the input body's signed distance d, from the volume's
            last channel, plus what H adds (growth A >= 0) and removes (0 <= R < bound):
            s = d + R - A, logits -s / temperature; every voxel deeper than ``removal_bound``
            inside the body stays occupied whatever the network says; see
            :func:`residual_logits`).
        removal_bound: the most H may remove from the body (metres): the body estimate's
            measured error, not a limb's radius.
        temperature: metres of signed distance per logit unit.
        growth_scale: metres of growth per softplus unit of H's first output.
        hull: clamp to the visual hull: outside the (dilated) mask's columns nothing is added
            and the removal is the bound (the body's core stays).
        hull_dilation: the hull's dilation in columns of this grid (the mask's measured error).
    """

    image_channels: int = 4
    refiner_channels: int | None = None
    volume_channels: int = 4
    features: tuple[int, ...] = ENCODER
    vft: bool = True
    mask_volume: bool = False
    normal_features: tuple[int, ...] = (16, 32, 64, 128)
    output: str = "correction"
    removal_bound: float = 0.03
    temperature: float = 0.01
    growth_scale: float = 0.05
    hull: bool = True
    hull_dilation: int = 1

    def __post_init__(self) -> None:
        if self.output not in OUTPUTS:
            raise ValueError(f"output must be one of {OUTPUTS}, got {self.output!r}")
        if self.output == "residual" and self.volume_channels != 5:
            raise ValueError("a residual vol2vol needs volume_channels=5 (occupancy, 3 codes, the body's signed distance)")

    @classmethod
    def from_dict(cls, d: dict) -> "DeepHumanConfig":
        """From :func:`dataclasses.asdict`'s dict (JSON lists back to tuples)."""
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})

    @property
    def multiple(self) -> int:
        """Every volume and image side must be a multiple of this (2 ^ levels)."""
        return 2 ** len(self.features)


# ---------------------------------------------------------------------- pure functions
def volume_tensor(occupancy: torch.Tensor, semantics: torch.Tensor | None = None) -> torch.Tensor:
    """(X, Y, Z) occupancy (bool or float) and (X, Y, Z, 3) codes in [0, 1] (or uint8 x 255) ->
    the network's (1 + 3, Z, Y, X) float32 volume (codes zero outside). Batched inputs
    (B, X, Y, Z) give (B, 4, Z, Y, X)."""
    occ = occupancy.float()
    batched = occ.ndim == 4
    if not batched:
        occ = occ[None]
    chans = [occ[:, None]]
    if semantics is not None:
        sem = semantics.float() / 255.0 if semantics.dtype == torch.uint8 else semantics.float()
        if not batched:
            sem = sem[None]
        chans.append(sem.permute(0, 4, 1, 2, 3) * occ[:, None])
    vol = torch.cat(chans, 1).permute(0, 1, 4, 3, 2).contiguous()  # (B, C, X, Y, Z) -> (B, C, Z, Y, X)
    return vol if batched else vol[0]


def occupancy_xyz(vol: torch.Tensor) -> torch.Tensor:
    """(B, Z, Y, X) or (Z, Y, X) -> the [x, y, z] layout of SemanticVolume (a view)."""
    return vol.transpose(-1, -3)


def weighted_bce(logits: torch.Tensor, target: torch.Tensor, gamma: float = 0.7) -> torch.Tensor:
    """DeepHuman's occupancy loss: mean of -(gamma y log p + (1 - gamma) (1 - y) log(1 - p)),
    p = sigmoid(logits); occupied voxels weigh gamma, empty ones 1 - gamma (a body fills a few
    percent of its grid). Computed from the logits (stable)."""
    y = target.float()
    log_p = nn.functional.logsigmoid(logits)
    log_q = nn.functional.logsigmoid(-logits)
    return -(gamma * y * log_p + (1.0 - gamma) * (1.0 - y) * log_q).mean()


def soft_projection(p: torch.Tensor, dim: int) -> torch.Tensor:
    """Silhouette of an occupancy probability volume along ``dim``: 1 - prod (1 - p) (a soft
    "any voxel on the line"), computed in log space. Equals the max for binary volumes."""
    return -torch.expm1(torch.log1p(-p.clamp(0.0, 1.0 - 1e-6)).sum(dim))


def silhouette_losses(logits: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The front (along depth Z) and side (along X) silhouette losses: binary cross-entropy of
    the predicted volume's soft projections (B, Y, X) and (B, Z, Y) against the true volume's.
    ``logits``, ``target``: (B, Z, Y, X)."""
    p = torch.sigmoid(logits)
    y = target.float()
    out = []
    for dim in (1, 3):
        sp = soft_projection(p, dim).clamp(1e-6, 1 - 1e-6)
        st = y.amax(dim)
        out.append(nn.functional.binary_cross_entropy(sp, st))
    return out[0], out[1]


def front_depth_normals(p: torch.Tensor, voxel: float = 1.0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The visible side of an occupancy probability volume p (B, Z, Y, X), seen along +Z.

    The depth of the first surface is the expectation of each line's first-occupied voxel, with
    weights w_z = p_z prod_{z' < z} (1 - p_z') (volume rendering's). Returns the depth (B, Y, X)
    in voxels (times ``voxel``), the coverage (B, Y, X) = sum w, and camera-space unit normals
    (B, 3, Y, X) of the depth map by central differences (facing the camera: n_z < 0), zero
    where the coverage is below 0.5."""
    B, Z, Y, X = p.shape
    p = p.clamp(0.0, 1.0)
    trans = torch.cumprod(torch.cat([torch.ones_like(p[:, :1]), 1.0 - p[:, :-1]], 1), 1)
    w = p * trans
    cover = w.sum(1)
    z = torch.arange(Z, dtype=p.dtype, device=p.device)[None, :, None, None]
    depth = (w * z).sum(1) / cover.clamp_min(1e-6) * voxel
    pad = nn.functional.pad(depth[:, None], (1, 1, 1, 1), mode="replicate")[:, 0]
    dzdx = 0.5 * (pad[:, 1:-1, 2:] - pad[:, 1:-1, :-2]) / voxel
    dzdy = 0.5 * (pad[:, 2:, 1:-1] - pad[:, :-2, 1:-1]) / voxel
    n = torch.stack([dzdx, dzdy, -torch.ones_like(depth)], 1)
    n = nn.functional.normalize(n, dim=1) * (cover >= 0.5)[:, None].to(n.dtype)
    return depth, cover, n


def normal_loss(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean squared difference of (B, 3, H, W) normal maps over the (B, H, W) mask's pixels."""
    m = mask.to(pred.dtype)[:, None]
    return ((pred - target) ** 2 * m).sum() / (3.0 * m.sum()).clamp_min(1.0)


def refine_visible_surface(vertices: torch.Tensor, faces: torch.Tensor, normals: torch.Tensor, origin: torch.Tensor, voxel: float,
                           front: torch.Tensor, steps: int = 60, max_move: float = 1.5, w_smooth: float = 0.2, w_anchor: float = 0.05,
                           lr: float = 0.1) -> tuple[torch.Tensor, dict]:  # fmt: skip
    """Move the visible side of a volume's mesh along depth to agree with a (refined) normal map:
    DeepHuman's last step, as a small optimisation of the visible vertices' depths.

    Args:
        vertices: (V, 3) camera-space mesh vertices (m); faces: (F, 3) outward triangles.
        normals: (3, s Y, s X) camera-space unit normals (zero where undefined) at ``s`` x the
            grid's columns (sub-column centres, as :func:`columns_image` samples them).
        origin, voxel: the grid (voxel [0, 0, 0]'s centre, the cubic voxel's side).
        front: (Y, X) the first occupied voxel's depth index per column (Z where empty):
            vertices within 1.5 voxels of it, facing the camera, are the visible side.
        max_move: the largest depth change, in voxels (it refines, it does not reshape).
        w_smooth, w_anchor: weights of the depth changes' differences along edges and of the
            changes themselves (both in voxels, squared) against the normal term 1 - cos.
        steps, lr: Adam's iterations and rate (60 at 0.1 reach what 150 at 0.05 did on the
            voxelised ball of the tests, 8.6 degrees from 21, in 40 % of the time).
    Returns:
        (V, 3) vertices (only visible ones move, along z) and {"moved", "normal_deg_before",
        "normal_deg_after"} (the mean angle of the visible faces to the map). Not
        differentiable (an optimisation inside)."""
    v0 = vertices.detach().float()
    f = faces.long()
    S = normals.shape[1] // front.shape[0]
    Y, X = front.shape
    idx = (v0 - origin.float()) / voxel  # index coordinates
    col = idx[:, :2].round().long()
    inside = (col[:, 0] >= 0) & (col[:, 0] < X) & (col[:, 1] >= 0) & (col[:, 1] < Y)
    zf = front.float()[col[:, 1].clamp(0, Y - 1), col[:, 0].clamp(0, X - 1)]
    tri = v0[f]
    fn = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    vn = torch.zeros_like(v0).index_add_(0, f.reshape(-1), fn.repeat_interleave(3, 0))
    vn = nn.functional.normalize(vn, dim=1)
    visible = inside & (idx[:, 2] <= zf + 1.5) & (vn[:, 2] < -0.2)
    fvis = visible[f].all(1)

    def target_at(points: torch.Tensor) -> torch.Tensor:  # (N, 3) camera -> (N, 3) map normals, bilinear
        q = (points - origin.float()) / voxel
        u, w = (q[:, 0] + 0.5) * S - 0.5, (q[:, 1] + 0.5) * S - 0.5  # fine pixel coordinates
        grid = torch.stack([2 * u / (S * X - 1) - 1, 2 * w / (S * Y - 1) - 1], -1)[None, None]
        t = nn.functional.grid_sample(normals[None].float(), grid, mode="bilinear", align_corners=True)[0, :, 0].T
        return t

    centroids = tri.mean(1)
    target = target_at(centroids)
    has = fvis & (target.norm(dim=1) > 0.5)
    target = nn.functional.normalize(target, dim=1)
    # Only the vertices of the faces with a target move (the others have no term but the anchor,
    # which keeps them where they are): optimise on that sub-mesh; the same minimiser, less work.
    fh = f[has]
    used, fsub = torch.unique(fh, return_inverse=True)
    edges = torch.cat([fsub[:, [0, 1]], fsub[:, [1, 2]], fsub[:, [2, 0]]])
    target_has = target[has]
    n_visible = int(visible.sum())

    def face_normals(v, faces_):
        # index_select, not v[faces_]: its backward is an index_add (advanced indexing's is a
        # much slower accumulate on the CPU)
        t = v.index_select(0, faces_.reshape(-1)).view(-1, 3, 3)
        return nn.functional.normalize(torch.linalg.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), dim=1)

    def mean_deg(v):
        if not bool(has.any()):
            return float("nan")
        return float(torch.rad2deg(torch.acos((face_normals(v, fh) * target_has).sum(1).clamp(-1, 1))).mean())

    before = mean_deg(v0)
    if not bool(has.any()):
        return v0.clone(), {"moved": 0, "normal_deg_before": before, "normal_deg_after": before}
    vs = v0[used]
    dz = torch.zeros(used.shape[0], requires_grad=True)
    opt = torch.optim.Adam([dz], lr=lr)
    with torch.no_grad():
        for _ in range(steps):
            _, grad = visible_move_loss(dz, vs, fsub, target_has, edges, voxel, max_move, w_smooth, w_anchor, n_visible)
            dz.grad = grad  # the closed-form gradient (autograd's, 3x the time on the CPU)
            opt.step()
    with torch.no_grad():
        out = v0.clone()
        out[used, 2] += max_move * torch.tanh(dz / max_move) * voxel
    return out, {"moved": n_visible, "normal_deg_before": before, "normal_deg_after": mean_deg(out)}


def visible_move_loss(dz: torch.Tensor, vertices: torch.Tensor, faces: torch.Tensor, target: torch.Tensor, edges: torch.Tensor, voxel: float,
                      max_move: float, w_smooth: float, w_anchor: float, n_anchor: int) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """:func:`refine_visible_surface`'s objective and its gradient in closed form. ``dz`` (U,) the
    free depth changes of ``vertices`` (U, 3) (the move is z = max_move tanh(dz / max_move)
    voxels); ``faces`` (F, 3) into them with unit ``target`` normals (F, 3); ``edges`` (E, 2).
    Loss: mean over faces of 1 - n.t (n the moved face's unit normal) + w_smooth mean over edges
    of (z_i - z_j)^2 + w_anchor sum z^2 / n_anchor. Returns (loss, d loss / d dz (U,)); equals
    autograd's (tests/test_deephuman.py)."""
    th = torch.tanh(dz / max_move)
    z = max_move * th
    p = vertices.clone()
    p[:, 2] = p[:, 2] + z * voxel
    a, b, c = p.index_select(0, faces[:, 0]), p.index_select(0, faces[:, 1]), p.index_select(0, faces[:, 2])
    e1, e2 = b - a, c - a
    n = torch.linalg.cross(e1, e2)
    norm = n.norm(dim=1).clamp_min(1e-12)
    nh = n / norm[:, None]
    cos = (nh * target).sum(1)
    F = faces.shape[0]
    zi, zj = z.index_select(0, edges[:, 0]), z.index_select(0, edges[:, 1])
    E = max(edges.shape[0], 1)
    loss = (1.0 - cos).mean() + w_smooth * ((zi - zj) ** 2).sum() / E + w_anchor * (z**2).sum() / n_anchor
    g = -(target - cos[:, None] * nh) / (norm[:, None] * F)  # d loss / d n
    d1 = (-g[:, 0] * e2[:, 1] + g[:, 1] * e2[:, 0]) * voxel  # d loss / d z_b (through e1's z)
    d2 = (g[:, 0] * e1[:, 1] - g[:, 1] * e1[:, 0]) * voxel  # d loss / d z_c (through e2's z)
    gz = torch.zeros_like(z)
    gz.index_add_(0, faces[:, 1], d1).index_add_(0, faces[:, 2], d2).index_add_(0, faces[:, 0], -(d1 + d2))
    ds = 2.0 * w_smooth * (zi - zj) / E
    gz.index_add_(0, edges[:, 0], ds).index_add_(0, edges[:, 1], -ds)
    gz = gz + 2.0 * w_anchor * z / n_anchor
    return loss, gz * (1.0 - th**2)


def growth_removal(raw: torch.Tensor, cfg: "DeepHumanConfig") -> tuple[torch.Tensor, torch.Tensor]:
    """H's two raw output channels (B, 2, Z, Y, X) -> growth A = growth_scale softplus(raw_0 - 3)
    >= 0 and removal R = removal_bound sigmoid(raw_1 - 3) in [0, bound), each (B, 1, Z, Y, X) in
    metres. The offsets make a zero output (an untrained H) add 2.4 mm and remove 1.4 mm."""
    a = cfg.growth_scale * nn.functional.softplus(raw[:, :1] - 3.0)
    r = cfg.removal_bound * torch.sigmoid(raw[:, 1:2] - 3.0)
    return a, r


def hull_columns(mask: torch.Tensor, dilation: int) -> torch.Tensor:
    """The visual hull of one view on the grid's columns: (B, Y, X) mask probability -> bool
    (B, Y, X), the mask (>= 0.5) dilated by ``dilation`` columns (a square neighbourhood). Not
    differentiable."""
    m = (mask >= 0.5).float()[:, None]
    if dilation > 0:
        m = nn.functional.max_pool2d(m, 2 * dilation + 1, 1, dilation)
    return m[:, 0] > 0.5


def residual_logits(sdf: torch.Tensor, growth: torch.Tensor, removal: torch.Tensor, temperature: float, bound: float | torch.Tensor,
                    hull: torch.Tensor | None = None) -> torch.Tensor:  # fmt: skip
    """Occupancy logits of the dressed person as the body plus clothing: s = d + R - A, logits
    = -s / temperature, with d the body's signed distance (B, 1, Z, Y, X) (metres, > 0 outside),
    A >= 0 what is added and R in [0, bound] what is removed (same shape). With ``hull`` (B, Y, X)
    bool, columns outside it get A = 0 and R = bound: nothing is added there, and only the body's
    outer ``bound`` goes (a float, or a tensor of ``removal``'s shape: a bound per voxel); a
    (B, Z, Y, X) ``hull`` does the same voxel by voxel (the photo's
    perspective hull, :func:`~humanfield.models.deephuman_detail.photo_hull`). Whatever A and R
    are, a voxel with d < -bound has s < 0: the body's core never vanishes. Differentiable in A
    and R."""
    if hull is not None:
        h = hull[:, None, None] if hull.dim() == 3 else hull[:, None]
        growth = growth * h
        removal = torch.where(h, removal, torch.as_tensor(bound, dtype=removal.dtype).expand_as(removal))
    return -(sdf + removal - growth) / temperature


def fill_rays(prob: torch.Tensor, inside: torch.Tensor, threshold: float, share: float = 0.6, half_width: int = 1) -> torch.Tensor:
    """Every ray inside the mask meets the surface: in each column of ``inside`` (B, Y, X) bool
    whose probabilities (B, Z, Y, X) all stay below ``threshold``, the voxels within ``share`` of
    the column's largest probability, and the ``half_width`` voxels either side of that largest
    one (at least a thin wall, not a sheet), are raised to the threshold: where the network
    hedged most (a residual H: nearest the body). Other columns are unchanged. Not
    differentiable (a rule after the network)."""
    top, arg = prob.max(1, keepdim=True)
    empty = inside[:, None] & (top < threshold) & (top > 0)
    z = torch.arange(prob.shape[1], device=prob.device).view(1, -1, 1, 1)
    lift = empty & ((prob >= share * top) | ((z - arg).abs() <= half_width))
    return torch.where(lift, torch.clamp_min(prob, threshold), prob)


def vft_reference(volume: torch.Tensor, scale: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """The volumetric feature transformation voxel by voxel (for tests): v * (1 + scale) + shift
    with the pixel's (B, C, Y, X) scale and shift applied to every depth of its column."""
    out = torch.empty_like(volume)
    B, C, Z, Y, X = volume.shape
    for z in range(Z):
        out[:, :, z] = volume[:, :, z] * (1.0 + scale) + shift
    return out


# ---------------------------------------------------------------------- networks
class ImageEncoder(nn.Module):
    """G: (B, C, Y, X) -> one feature map per level, (B, F_l, Y / 2^(l+1), X / 2^(l+1))."""

    def __init__(self, cfg: DeepHumanConfig) -> None:
        super().__init__()
        chans = (cfg.image_channels,) + tuple(cfg.features)
        self.convs = nn.ModuleList(nn.Conv2d(a, b, 4, 2, 1) for a, b in zip(chans[:-1], chans[1:]))
        self.act = nn.LeakyReLU(0.2)

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        feats, x = [], image
        for conv in self.convs:
            x = self.act(conv(x))
            feats.append(x)
        return feats


class VolumetricFeatureTransform(nn.Module):
    """DeepHuman's VFT: a pixel's image feature f gives a per-channel scale and shift (1 x 1
    convolutions) applied to every voxel of the volume's column under that pixel:
    v' = v (1 + scale(f)) + shift(f). Starts as the identity (zero-initialised)."""

    def __init__(self, image_features: int, volume_features: int) -> None:
        super().__init__()
        self.affine = nn.Conv2d(image_features, 2 * volume_features, 1)
        nn.init.zeros_(self.affine.weight)
        nn.init.zeros_(self.affine.bias)

    def forward(self, volume: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
        """volume (B, C, Z, Y, X), image (B, F, Y, X) -> (B, C, Z, Y, X)."""
        scale, shift = self.affine(image).chunk(2, dim=1)
        return volume * (1.0 + scale[:, :, None]) + shift[:, :, None]


class Vol2Vol(nn.Module):
    """H: semantic volume (B, Cv, Z, Y, X) and column image (B, Ci, Y, X) -> occupancy logits
    (B, 1, Z, Y, X). Sides must be multiples of ``cfg.multiple`` (32)."""

    def __init__(self, cfg: DeepHumanConfig = DeepHumanConfig()) -> None:
        super().__init__()
        self.cfg = cfg
        f = tuple(cfg.features)
        chans = (cfg.volume_channels + int(cfg.mask_volume),) + f
        self.down = nn.ModuleList(nn.Conv3d(a, b, 4, 2, 1) for a, b in zip(chans[:-1], chans[1:]))
        self.image = ImageEncoder(cfg) if cfg.vft else None
        self.vft = nn.ModuleList(VolumetricFeatureTransform(c, c) for c in f) if cfg.vft else None
        # Up: level l's output joins the encoder's level l - 1 (U-Net skips).
        ups = []
        for lvl in range(len(f) - 1, -1, -1):
            c_in = f[lvl] if lvl == len(f) - 1 else 2 * f[lvl]
            c_out = f[lvl - 1] if lvl > 0 else (2 if cfg.output == "residual" else 1)
            ups.append(nn.ConvTranspose3d(c_in, c_out, 4, 2, 1))
        self.up = nn.ModuleList(ups)
        # A correction of the body: the logits start at +-prior on the input's occupancy
        # (the last layer zero-initialised), so an untrained H returns the body estimate
        # itself (the floor of the benchmark) and the silhouette losses start small.
        nn.init.zeros_(self.up[-1].weight)
        nn.init.zeros_(self.up[-1].bias)
        self.prior = 6.0
        self.act = nn.LeakyReLU(0.2)

    def check(self, volume: torch.Tensor, image: torch.Tensor | None) -> None:
        m = self.cfg.multiple
        if volume.ndim != 5 or volume.shape[1] != self.cfg.volume_channels:
            raise ValueError(f"volume must be (B, {self.cfg.volume_channels}, Z, Y, X), got {tuple(volume.shape)}")
        if any(s % m for s in volume.shape[2:]):
            raise ValueError(f"volume sides {tuple(volume.shape[2:])} must be multiples of {m}")
        if self.cfg.vft or self.cfg.mask_volume or self.cfg.output == "residual":
            if image is None or image.shape[1] != self.cfg.image_channels or tuple(image.shape[2:]) != tuple(volume.shape[3:]):
                raise ValueError(
                    f"image must be (B, {self.cfg.image_channels}, Y, X) = {tuple(volume.shape[3:])} matching the volume's columns, "
                    f"got {None if image is None else tuple(image.shape)}"
                )

    def forward(self, volume: torch.Tensor, image: torch.Tensor | None = None) -> torch.Tensor:
        """Occupancy logits (B, 1, Z, Y, X) on the input's grid."""
        raw = self.raw(volume, image)
        if self.cfg.output == "correction":
            return raw + self.prior * (2.0 * volume[:, :1] - 1.0)
        growth, removal = growth_removal(raw, self.cfg)
        return self.logits_from(volume[:, -1:] * SDF_CLAMP, growth, removal, image[:, 0] if self.cfg.hull else None, 1)

    def logits_from(self, sdf: torch.Tensor, growth: torch.Tensor, removal: torch.Tensor, mask: torch.Tensor | None, scale: int,
                    hull: torch.Tensor | None = None, removal_scale: torch.Tensor | None = None) -> torch.Tensor:  # fmt: skip
        """A residual H's logits on a grid ``scale`` x finer than its own (1: its own): ``sdf``
        (B, 1, sZ, sY, sX) the body's signed distance there, ``growth`` and ``removal`` on H's grid
        (upsampled trilinearly, cell-centred), ``mask`` (B, sY, sX) the mask on those columns
        (None: no hull clamp), or ``hull`` (B, sZ, sY, sX) bool a voxel hull given directly
        (then ``mask`` is ignored). ``removal_scale`` (B, 1, sZ, sY, sX) in [0, 1] scales the
        removal and its bound voxel by voxel (a smaller bound on thin parts)."""
        if scale > 1:
            up = nn.functional.interpolate(torch.cat([growth, removal], 1), scale_factor=scale, mode="trilinear", align_corners=False)
            growth, removal = up[:, :1], up[:, 1:]
        if hull is None and mask is not None:
            hull = hull_columns(mask, self.cfg.hull_dilation * scale)
        bound: float | torch.Tensor = self.cfg.removal_bound
        if removal_scale is not None:
            removal, bound = removal * removal_scale, bound * removal_scale.expand_as(removal)
        return residual_logits(sdf, growth, removal, self.cfg.temperature, bound, hull)

    def raw(self, volume: torch.Tensor, image: torch.Tensor | None = None) -> torch.Tensor:
        """The U-Net's raw output (B, 1 or 2, Z, Y, X): the correction logits, or (residual) the
        growth and removal channels before :func:`growth_removal`."""
        self.check(volume, image)
        img = self.image(image) if self.image is not None else None
        skips, x = [], volume
        if self.cfg.mask_volume:
            x = torch.cat([volume, image[:, :1, None].expand(-1, -1, volume.shape[2], -1, -1)], 1)
        for lvl, conv in enumerate(self.down):
            x = self.act(conv(x))
            if self.vft is not None:
                x = self.vft[lvl](x, img[lvl])
            skips.append(x)
        n = len(self.up)
        for k, up in enumerate(self.up):
            if k > 0:
                x = torch.cat([x, skips[n - 1 - k]], 1)
            x = up(x)
            if k < n - 1:
                x = self.act(x)
        return x


class NormalRefiner(nn.Module):
    """R: (B, Ci + 3, H, W) image and coarse normal map -> refined unit normals (B, 3, H, W)
    (a U-Net; H and W multiples of 2 ^ levels). The network predicts a correction of the coarse
    normals (tanh), so an untrained refiner returns them unchanged where they are defined."""

    def __init__(self, cfg: DeepHumanConfig = DeepHumanConfig()) -> None:
        super().__init__()
        f = tuple(cfg.normal_features)
        self.channels = cfg.image_channels if cfg.refiner_channels is None else cfg.refiner_channels
        chans = (self.channels + 3,) + f
        self.down = nn.ModuleList(nn.Conv2d(a, b, 4, 2, 1) for a, b in zip(chans[:-1], chans[1:]))
        ups = []
        for lvl in range(len(f) - 1, -1, -1):
            c_in = f[lvl] if lvl == len(f) - 1 else 2 * f[lvl]
            c_out = f[lvl - 1] if lvl > 0 else 16
            ups.append(nn.ConvTranspose2d(c_in, c_out, 4, 2, 1))
        self.up = nn.ModuleList(ups)
        self.out = nn.Conv2d(16 + chans[0], 3, 3, 1, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        self.act = nn.LeakyReLU(0.2)
        self.multiple = 2 ** len(f)

    def forward(self, image: torch.Tensor, coarse: torch.Tensor) -> torch.Tensor:
        if any(s % self.multiple for s in image.shape[2:]):
            raise ValueError(f"image sides {tuple(image.shape[2:])} must be multiples of {self.multiple}")
        x0 = torch.cat([image[:, : self.channels], coarse], 1)
        skips, x = [], x0
        for conv in self.down:
            x = self.act(conv(x))
            skips.append(x)
        n = len(self.up)
        for k, up in enumerate(self.up):
            if k > 0:
                x = torch.cat([x, skips[n - 1 - k]], 1)
            x = torch.relu(up(x))
        delta = torch.tanh(self.out(torch.cat([x, x0], 1)))
        return nn.functional.normalize(coarse + delta, dim=1)


class DeepHuman(nn.Module):
    """H and R together: ``forward(volume, image, fine_image=None)`` -> {"logits" (B, Z, Y, X),
    "coarse_normals" (B, 3, Y, X), and with ``fine_image`` (B, Ci, 2Y, 2X) "normals" (B, 3, 2Y, 2X)}."""

    def __init__(self, cfg: DeepHumanConfig = DeepHumanConfig()) -> None:
        super().__init__()
        self.cfg = cfg
        self.vol2vol = Vol2Vol(cfg)
        self.refiner = NormalRefiner(cfg)

    def metadata(self) -> dict[str, str]:
        """safetensors metadata: the format and the network's sizes."""
        import json

        return {"format": "humanfield.deephuman/1", "config": json.dumps(dataclasses.asdict(self.cfg))}

    def forward(self, volume: torch.Tensor, image: torch.Tensor | None = None, fine_image: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        logits = self.vol2vol(volume, image)[:, 0]
        _, _, coarse = front_depth_normals(torch.sigmoid(logits))
        out = {"logits": logits, "coarse_normals": coarse}
        if fine_image is not None:
            up = nn.functional.interpolate(coarse, size=fine_image.shape[2:], mode="bilinear", align_corners=False)
            out["normals"] = self.refiner(fine_image, up)
        return out


# ---------------------------------------------------------------------- checkpoints and inference
def save_network(path: pathlib.Path, net: DeepHuman, meta: dict) -> None:
    from safetensors.torch import save_file

    from humanfield.io import atomic_path

    m = net.metadata()
    m.update({k: str(v) for k, v in meta.items()})
    with atomic_path(path) as tmp:
        save_file({k: v.detach().contiguous().cpu() for k, v in net.state_dict().items()}, str(tmp), metadata=m)


def load_network(path: str | pathlib.Path) -> tuple[DeepHuman, dict]:
    """A :class:`DeepHuman` and its metadata from a :func:`save_network` file."""
    from safetensors import safe_open

    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no DeepHuman checkpoint there")
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata() or {}
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    if meta.get("format") != "humanfield.deephuman/1":
        raise ValueError(f"{path}: not a DeepHuman checkpoint (format {meta.get('format')!r})")
    net = DeepHuman(DeepHumanConfig.from_dict(json.loads(meta["config"])))
    net.load_state_dict(tensors)
    return net.eval(), meta


def coarse_and_refined(net: DeepHuman, vol: torch.Tensor, img: torch.Tensor, fine: torch.Tensor,
                       logits: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """H's coarse normal map (frozen, no gradient) upsampled to the fine grid, and R's refined
    map (differentiable in R): each (B, 3, 2Y, 2X). ``logits``: H's (B, Z, Y, X) output on
    ``vol`` when the caller has it already (not run twice)."""
    with torch.no_grad():
        p = torch.sigmoid(net.vol2vol(vol, img)[:, 0] if logits is None else logits)
        _, _, coarse = front_depth_normals(p)
        up = torch.nn.functional.interpolate(coarse, size=fine.shape[2:], mode="nearest")
    return up, net.refiner(fine, up)
