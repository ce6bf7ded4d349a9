"""ImpHMR on Anny: one photo's detector outputs to body parameters through a neural feature field.

The network (ImpHMR, Cho et al. 2023; see docs/imphmr.md for every change from the paper):

* **Input**, what a real photo also yields: the detector's person mask and its 33 BlazePose
  landmarks as Gaussian heatmaps, in a square crop around the person (:func:`crop_inputs`),
  ``input_size`` pixels across. No RGB: the paper's ResNet-50 on RGB is replaced by a small
  convolutional encoder trained from scratch on synthetic people.
* **Encoder g** with CBAM's spatial attention A: z_fg = sum(A * features) / sum(A), then a
  linear layer to ``latent``.
* **Feature field h** (GIRAFFE's object field): an MLP of a point x (10 octaves of positional
  encoding) and a ray direction r (4 octaves), conditioned on z_fg, returning a density sigma
  and a feature. Its space is the canonical cube [-1, 1]^3 of the crop: x right, y down, z away
  from the camera, like the camera's own axes.
* **Volume rendering**: orthographic rays through a ``rays`` x ``rays`` grid (4 x 4 in the paper),
  ``samples`` midpoint samples each (32), from a viewing direction phi: the camera turned by phi
  about the y axis around the cube's centre (phi = 0: the photo's camera).
* **Regressor R** (SPIN/HMR's iterative error feedback, 3 iterations) from the feature map to the
  body in that view: the root orientation in the view's camera axes and 25 joints (the pose
  prior's 23 and the pelvis bones; 6D rotations), the 6 phenotypes, and a weak-perspective camera (s, tx, ty) in the crop's
  normalised coordinates (u = s (X + tx), v = s (Y + ty), root-centred X, Y in metres).
* **Geometric guidance**: 5 transposed convolutions + BN + ReLU from the seen view's feature map
  to a 128 x 128 silhouette logit.
* **Baseline-PTN** (``field="ptn"``): a 4 x 4 x 4 feature volume from z_fg, turned by phi and
  max-projected along the view, instead of the field.
* **Lifting path** (``keypoint_vector``; on in the shipped checkpoint, ``lifted_to_ief`` off): the
  landmarks' soft-argmax positions through a :class:`KeypointLifter` to root-centred 3D
  landmarks (and features into z_fg; with ``lifted_to_ief``, the 3D landmarks turned into each
  view also feed the regressor; docs/imphmr.md, "A fourth try").
* **Inverse kinematics** (:func:`lift_ik`, in :class:`Regressor`): the IEF body's rotations
  solved onto the lifted landmarks (HybrIK's idea), since the lifter generalises to new people
  far better than the IEF head does (docs/imphmr.md, "A fifth try").

Unseen views: for phi != 0 the prediction should be the body turned by -phi about the camera's
y axis (:func:`turn_orientation`): pose, shape and the turned orientation agree with phi = 0.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib

import torch
from torch import nn

from humanfield.models.pose_prior import PRIOR_JOINTS, sixd_to_rotmat

KEYPOINTS = 33
HIPS = (23, 24)  # BlazePose left_hip, right_hip: 3D landmarks are centred on their midpoint
# The pose prior's 23 joints and the two pelvis bones the mocap also drives (without them the
# true parameters miss the true landmarks by up to 8 cm; the toes left at rest cost < 1 cm).
POSE_JOINTS = PRIOR_JOINTS + ("pelvis.L", "pelvis.R")


@dataclasses.dataclass(frozen=True)
class ImpHMRConfig:
    """Network sizes (the shipped checkpoint records the ones it was trained with).

    ``feature`` is the rendered feature's width (2048 in the paper; sized for the CPU)."""

    input_size: int = 64
    heatmap_sigma: float = 1.5
    channels: tuple[int, ...] = (32, 64, 128, 256)
    latent: int = 256
    field_width: int = 128
    field_layers: int = 4
    feature: int = 64
    x_octaves: int = 10
    r_octaves: int = 4
    rays: int = 4
    samples: int = 32
    iterations: int = 3
    head_width: int = 512
    field: str = "field"  # "field" (ImpHMR) or "ptn" (Baseline-PTN)
    silhouette_size: int = 128
    keypoint_vector: bool = False  # the lifting path (see Encoder); off in the first checkpoints
    keypoint_width: int = 512  # its width (two residual blocks)
    lifted_to_ief: bool = False  # the lifted landmarks, turned into each view, also feed the IEF regressor
    world_input: bool = False  # the lifting path also reads the detector's metric (world) landmarks

    @classmethod
    def from_dict(cls, d: dict) -> "ImpHMRConfig":
        """From :func:`dataclasses.asdict`'s dict (JSON lists back to tuples)."""
        d = dict(d)
        if "channels" in d:
            d["channels"] = tuple(d["channels"])
        return cls(**d)

    def __post_init__(self) -> None:
        if self.field not in ("field", "ptn"):
            raise ValueError("field must be 'field' (ImpHMR) or 'ptn' (Baseline-PTN)")
        if self.lifted_to_ief and not self.keypoint_vector:
            raise ValueError("lifted_to_ief needs the lifting path (keypoint_vector)")
        if self.world_input and not self.keypoint_vector:
            raise ValueError("world_input needs the lifting path (keypoint_vector)")
        if self.input_size % (2 ** len(self.channels)):
            raise ValueError("input_size must be divisible by 2 ** len(channels)")


def _mirrors() -> tuple[list[int], list[int]]:
    from humanfield.data.mocap import _swap_side
    from humanfield.observe.photo import _MIRROR

    return list(_MIRROR), [POSE_JOINTS.index(_swap_side(n)) for n in POSE_JOINTS]


# Left-right mirror images: the index of each landmark's / regressed joint's other side.
MIRROR_LANDMARKS, MIRROR_JOINTS = _mirrors()


def mirror_rotations(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> M R M with M = diag(-1, 1, 1): a rotation seen in a mirror x -> -x. For
    Anny's symmetric skeleton this holds for the root in camera axes and for every joint's
    local rotation (its rotation vector (x, y, z) becomes (x, -y, -z)). Differentiable."""
    m = R.new_tensor([-1.0, 1.0, 1.0])
    return R * m[:, None] * m[None, :]


def mirror_prediction(p: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The parameters of :func:`split_params` for the mirror image (x -> -x) of the person:
    root and joints mirrored (left and right joints swapped), the phenotypes kept, the camera's
    tx negated."""
    cam = p["cam"] * p["cam"].new_tensor([1.0, -1.0, 1.0])
    return {"orient": mirror_rotations(p["orient"]), "pose": mirror_rotations(p["pose"][:, MIRROR_JOINTS]), "shape": p["shape"], "cam": cam}


def mirror_inputs(x: torch.Tensor) -> torch.Tensor:
    """(B, 1 + 33, S, S) network inputs of the horizontally flipped crop: the mask flipped,
    each landmark's heatmap flipped into its other side's channel. Exact: crop pixel i and
    S - 1 - i sit at u and -u."""
    order = [0] + [1 + k for k in MIRROR_LANDMARKS]
    return x[:, order].flip(-1)


def mirror_landmarks(lm: torch.Tensor) -> torch.Tensor:
    """(B, 33, 3) landmarks in camera axes -> those of the mirror image (x -> -x, sides swapped)."""
    return lm[:, MIRROR_LANDMARKS] * lm.new_tensor([-1.0, 1.0, 1.0])


def predict_params(net: "ImpHMR", x: torch.Tensor, flip: bool = False, world: torch.Tensor | None = None,
                   world_ok: torch.Tensor | None = None) -> dict[str, torch.Tensor]:  # fmt: skip
    """The seen view's parameters (:func:`split_params`) for inputs ``x`` (B, 34, S, S), no
    gradient; with the lifting path also "lifted", its (B, 33, 3) root-centred landmarks in
    metres, camera axes. ``flip``: averaged with the un-mirrored prediction for the mirrored crop.
    ``world``, ``world_ok``: the detector's metric landmarks (B, 33, 3) and (B,) whether given
    (networks with ``world_input``; ignored otherwise)."""
    with torch.no_grad():
        if not flip:
            out = net(x, world=world, world_ok=world_ok)
            p = split_params(out["params"][0])
            if out.get("lifted") is not None:
                p["lifted"] = out["lifted"]
            return p
        if world is not None:
            world, world_ok = torch.cat([world, mirror_landmarks(world)]), torch.cat([world_ok, world_ok])
        out = net(torch.cat([x, mirror_inputs(x)]), world=world, world_ok=world_ok)
        both = split_params(out["params"][0])
        B = x.shape[0]
        a = {k: v[:B] for k, v in both.items()}
        p = average_predictions(a, mirror_prediction({k: v[B:] for k, v in both.items()}))
        if out.get("lifted") is not None:
            p["lifted"] = 0.5 * (out["lifted"][:B] + mirror_landmarks(out["lifted"][B:]))
        return p


# Gauss-Newton iterations of lift_ik in Regressor, and their damping (m^2 per rad^2, which
# also keeps joints the landmarks barely see near the network's answer). On the 19 benchmark
# renders of held-out subjects PA-MPJPE went 82.0 mm (none) -> 44.5 / 43.5 / 43.3 / 43.3 mm
# at 2 / 3 / 4 / 6 iterations (damping 1.0: 45.8; 0.3: 43.7; 0.03: 43.3; docs/imphmr.md).
IK_STEPS = 4
IK_DAMPING = 0.1


def lift_ik(head, p: dict[str, torch.Tensor], steps: int = IK_STEPS, damping: float = IK_DAMPING) -> dict[str, torch.Tensor]:
    """Inverse kinematics onto the lifting path's landmarks (the idea of HybrIK: the network's
    3D joints, made a body by solving for rotations). The root and the 25 regressed joints of
    ``p`` (:func:`predict_params` with "lifted") are turned by per-joint rotation vectors
    (the root as exp(d) @ R, a joint as R @ exp(d)) found by ``steps`` damped Gauss-Newton
    iterations (Levenberg-Marquardt with a fixed ``damping``) on the squared distances between
    the body's root-centred landmarks (those of ``head``, a
    :class:`BodyHead`, camera axes) and ``p["lifted"]``. The
    landmarks and their Jacobian come in closed form from
    :class:`~humanfield.body.reduced.ReducedLandmarks`. Each body is solved on its own; shape
    and camera are kept. No image evidence enters: the photo is seen only through the network.
    Returns a new dict, without gradient."""
    from humanfield.body.reduced import ReducedLandmarks
    from humanfield.geometry.rotations import rotvec_to_rotmat

    if steps == 0:
        return dict(p)
    target = p["lifted"].detach()
    B, J = target.shape[0], p["pose"].shape[1]
    reduced = ReducedLandmarks(head.model, p["shape"], head.regressor, POSE_JOINTS)
    n = 3 * (J + 1)
    eye = torch.eye(n)
    orient, pose = p["orient"].detach(), p["pose"].detach()
    with torch.no_grad():
        for _ in range(steps):
            lm, jac = reduced.jacobian(orient, pose)  # (B, K, 3), (B, K, 3, n)
            lm = lm - lm[:, list(HIPS)].mean(1, keepdim=True)  # root-centred, like the target
            jac = (jac - jac[:, list(HIPS)].mean(1, keepdim=True)).reshape(B, -1, n)
            r = (lm - target).reshape(B, -1, 1)
            jt = jac.transpose(1, 2)
            d = -torch.linalg.solve(jt @ jac + damping * eye, jt @ r)[..., 0]  # (B, n)
            orient = rotvec_to_rotmat(d[:, :3]) @ orient
            pose = pose @ rotvec_to_rotmat(d[:, 3:].reshape(B, J, 3))
    return {**p, "orient": orient, "pose": pose}


def average_predictions(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The mean of two predictions: rotations by the chordal mean (the nearest rotation to the
    mean matrix, by SVD), phenotypes and camera by the arithmetic mean."""

    def rot_mean(R1, R2):
        U, _, Vh = torch.linalg.svd((R1 + R2) / 2)
        d = torch.det(U @ Vh)
        U = torch.cat([U[..., :2], U[..., 2:] * d[..., None, None]], -1)
        return U @ Vh

    return {"orient": rot_mean(a["orient"], b["orient"]), "pose": rot_mean(a["pose"], b["pose"]), "shape": (a["shape"] + b["shape"]) / 2, "cam": (a["cam"] + b["cam"]) / 2}


PARAM_SIZES = {"orient": 6, "pose": 6 * len(POSE_JOINTS), "shape": 6, "cam": 3}
NUM_PARAMS = sum(PARAM_SIZES.values())


# ---------------------------------------------------------------------- pure functions
def positional_encoding(x: torch.Tensor, octaves: int) -> torch.Tensor:
    """NeRF's encoding: (..., D) -> (..., D (1 + 2 octaves)) = [x, sin(2^k pi x), cos(2^k pi x)]
    for k = 0 .. octaves - 1, grouped by function then octave. Differentiable."""
    if octaves == 0:
        return x
    freq = (2.0 ** torch.arange(octaves, dtype=x.dtype, device=x.device)) * math.pi  # (O,)
    ang = x[..., None, :] * freq[:, None]  # (..., O, D)
    return torch.cat([x, torch.sin(ang).flatten(-2), torch.cos(ang).flatten(-2)], dim=-1)


def composite(sigma: torch.Tensor, features: torch.Tensor, delta: torch.Tensor | float) -> tuple[torch.Tensor, torch.Tensor]:
    """Volume rendering by quadrature along rays.

    Args:
        sigma: (..., S) densities at S samples; features: (..., S, C); delta: sample spacing.
    Returns:
        feature (..., C) = sum_i T_i alpha_i f_i with alpha_i = 1 - exp(-sigma_i delta_i) and
        T_i = prod_{j<i} (1 - alpha_j); and the transmittance left after the ray (..., ).
    """
    alpha = 1.0 - torch.exp(-sigma * delta)
    trans = torch.cumprod(torch.cat([torch.ones_like(alpha[..., :1]), 1.0 - alpha + 1e-10], dim=-1), dim=-1)
    w = alpha * trans[..., :-1]
    return (w[..., None] * features).sum(-2), trans[..., -1]


def yaw_matrix(phi: torch.Tensor) -> torch.Tensor:
    """(B,) radians -> (B, 3, 3) rotation about the y axis (camera axes: y down)."""
    c, s = torch.cos(phi), torch.sin(phi)
    z, o = torch.zeros_like(phi), torch.ones_like(phi)
    return torch.stack([torch.stack([c, z, s], -1), torch.stack([z, o, z], -1), torch.stack([-s, z, c], -1)], -2)


def view_rays(phi: torch.Tensor, rays: int, samples: int) -> tuple[torch.Tensor, torch.Tensor, float]:
    """Orthographic rays of the virtual camera turned by phi about y around the cube's centre.

    Returns points (B, rays*rays, samples, 3) at the samples' midpoints, unit directions
    (B, rays*rays, 3) and the sample spacing (the cube is [-1, 1]^3)."""
    B = phi.shape[0]
    g = (torch.arange(rays, dtype=phi.dtype, device=phi.device) + 0.5) / rays * 2 - 1
    t = (torch.arange(samples, dtype=phi.dtype, device=phi.device) + 0.5) / samples * 2 - 1
    v, u = torch.meshgrid(g, g, indexing="ij")
    local = torch.stack([u[..., None].expand(-1, -1, samples), v[..., None].expand(-1, -1, samples), t.expand(rays, rays, samples)], -1)
    local = local.reshape(1, rays * rays, samples, 3)
    R = yaw_matrix(phi)  # virtual camera axes -> canonical
    pts = local @ R.transpose(1, 2)[:, None]
    dirs = R[:, :, 2][:, None].expand(B, rays * rays, 3)
    return pts, dirs, 2.0 / samples


def turn_orientation(R_root: torch.Tensor, phi: torch.Tensor) -> torch.Tensor:
    """The root orientation (B, 3, 3) in camera axes seen by the camera turned by phi about y:
    R_y(phi)^T R_root (the virtual camera's axes are R_y(phi) in the photo camera's)."""
    return yaw_matrix(phi).transpose(1, 2) @ R_root


def rotmat_to_6d(R: torch.Tensor) -> torch.Tensor:
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def split_params(x: torch.Tensor) -> dict[str, torch.Tensor]:
    """(B, NUM_PARAMS) -> orient (B, 3, 3), pose (B, J, 3, 3), shape (B, 6) (the phenotypes:
    the sigmoid of their slots), cam (B, 3)."""
    B = x.shape[0]
    o, p, s = PARAM_SIZES["orient"], PARAM_SIZES["pose"], PARAM_SIZES["shape"]
    return {
        "orient": sixd_to_rotmat(x[:, :o]),
        "pose": sixd_to_rotmat(x[:, o : o + p].reshape(B, len(POSE_JOINTS), 6)),
        "shape": torch.sigmoid(x[:, o + p : o + p + s]),  # phenotypes stay in (0, 1), gradients flow
        "cam": x[:, o + p + s :],
    }


# ---------------------------------------------------------------------- the crop
def crop_box(mask: torch.Tensor, keypoints: torch.Tensor, confidence: torch.Tensor, margin: float = 1.2, min_confidence: float = 0.3) -> torch.Tensor:
    """(B, 3) square crops (centre u, centre v, side) in pixels around each person: the box of
    the mask's pixels and the confident keypoints, its longer side times ``margin``.

    mask: (B, H, W) bool; keypoints: (B, K, 2) pixels; confidence: (B, K)."""
    B, H, W = mask.shape
    boxes = []
    for b in range(B):
        ys, xs = torch.nonzero(mask[b], as_tuple=True)
        kp = keypoints[b][confidence[b] >= min_confidence]
        u = torch.cat([xs.float(), kp[:, 0]])
        v = torch.cat([ys.float(), kp[:, 1]])
        if u.numel() == 0:
            boxes.append(torch.tensor([W / 2, H / 2, float(max(W, H))]))
            continue
        lo_u, hi_u, lo_v, hi_v = u.min(), u.max(), v.min(), v.max()
        side = margin * torch.maximum(hi_u - lo_u, hi_v - lo_v).clamp_min(8.0)
        boxes.append(torch.stack([(lo_u + hi_u) / 2, (lo_v + hi_v) / 2, side]))
    return torch.stack(boxes).float()


def to_crop(uv: torch.Tensor, box: torch.Tensor) -> torch.Tensor:
    """(B, K, 2) pixels -> the crop's normalised coordinates in [-1, 1] (B, K, 2)."""
    return (uv - box[:, None, :2]) / (box[:, None, 2:3] / 2)


def crop_inputs(mask: torch.Tensor, keypoints: torch.Tensor, confidence: torch.Tensor, box: torch.Tensor, size: int, sigma: float = 1.5,
                min_confidence: float = 0.3) -> torch.Tensor:  # fmt: skip
    """The network's input (B, 1 + 33, size, size): the mask resampled into the crop (bilinear)
    and one Gaussian heatmap per landmark (``sigma`` crop pixels; empty under
    ``min_confidence``)."""
    B, H, W = mask.shape
    # grid_sample coordinates: pixel centres at -1 + (2 i + 1) / W (align_corners=False).
    lin = (torch.arange(size, dtype=torch.float32) + 0.5) / size * 2 - 1
    gv, gu = torch.meshgrid(lin, lin, indexing="ij")
    u = box[:, None, None, 0] + gu[None] * box[:, None, None, 2] / 2  # pixels
    v = box[:, None, None, 1] + gv[None] * box[:, None, None, 2] / 2
    grid = torch.stack([(2 * u + 1) / W - 1, (2 * v + 1) / H - 1], -1)
    m = torch.nn.functional.grid_sample(mask[:, None].float(), grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    return torch.cat([m, crop_heatmaps(to_crop(keypoints, box), confidence, size, sigma, min_confidence)], 1)


def crop_heatmaps(keypoints: torch.Tensor, confidence: torch.Tensor, size: int, sigma: float = 1.5, min_confidence: float = 0.3) -> torch.Tensor:
    """(B, K, size, size) Gaussian heatmaps (peak 1, ``sigma`` crop pixels) of (B, K, 2)
    keypoints in the crop's normalised coordinates; empty under ``min_confidence``."""
    kc = (keypoints + 1) / 2 * size - 0.5  # crop pixels
    c = torch.arange(size, dtype=torch.float32)
    gx = torch.exp(-((c[None, None] - kc[..., 0:1]) ** 2) / (2 * sigma**2))
    gy = torch.exp(-((c[None, None] - kc[..., 1:2]) ** 2) / (2 * sigma**2))
    return gy[..., :, None] * gx[..., None, :] * (confidence >= min_confidence)[..., None, None].float()


# ---------------------------------------------------------------------- the network
class SpatialAttention(nn.Module):
    """CBAM's spatial attention: sigmoid(conv7x7([mean_c, max_c]))."""

    def __init__(self) -> None:
        super().__init__()
        self.conv = nn.Conv2d(2, 1, 7, padding=3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.conv(torch.cat([x.mean(1, keepdim=True), x.amax(1, keepdim=True)], 1)))


def heatmap_keypoints(hm: torch.Tensor) -> torch.Tensor:
    """(B, K, S, S) heatmaps -> (B, K, 3): the soft-argmax (u, v) in the crop's [-1, 1]
    coordinates and 1 where the map holds a landmark (peak > 0.5), all 0 where it is empty."""
    S = hm.shape[-1]
    c = (torch.arange(S, dtype=hm.dtype, device=hm.device) + 0.5) / S * 2 - 1
    mass = hm.sum((2, 3)).clamp_min(1e-6)
    u = (hm.sum(2) * c).sum(-1) / mass
    v = (hm.sum(3) * c).sum(-1) / mass
    seen = (hm.amax((2, 3)) > 0.5).to(hm.dtype)
    return torch.stack([u * seen, v * seen, seen], -1)


class KeypointLifter(nn.Module):
    """The lifting path: (B, 33, 3) landmarks (soft-argmax u, v in the crop's [-1, 1] and a
    seen flag, :func:`heatmap_keypoints`) -> (B, width) features and (B, 33, 3) root-centred 3D
    landmarks in metres, camera axes (Martinez et al.'s simple baseline: linear, two residual
    blocks of linear + BN + ReLU + dropout). The 3D output is supervised on its own
    (``lambda_lift``) so that the features carry depth before the field has to route them.

    With ``world`` the input also holds the detector's metric landmarks (B, 33, 3) (mediapipe's
    world landmarks: about the hips, camera axes, metres, their depth order learnt from real
    people) and a flag (B,) of whether the detector gave them (zeros where not)."""

    def __init__(self, width: int, world: bool = False) -> None:
        super().__init__()
        self.world = world

        def block() -> nn.Sequential:
            return nn.Sequential(nn.Linear(width, width), nn.BatchNorm1d(width), nn.ReLU(inplace=True), nn.Dropout(0.2),
                                 nn.Linear(width, width), nn.BatchNorm1d(width), nn.ReLU(inplace=True), nn.Dropout(0.2))  # fmt: skip

        self.inp = nn.Sequential(nn.Linear(3 * KEYPOINTS + (3 * KEYPOINTS + 1 if world else 0), width), nn.BatchNorm1d(width), nn.ReLU(inplace=True))
        self.blocks = nn.ModuleList([block(), block()])
        self.head = nn.Linear(width, 3 * KEYPOINTS)

    def forward(self, kp: torch.Tensor, world: torch.Tensor | None = None, world_ok: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        x = kp.flatten(1)
        if self.world:  # the new columns last (a grown network's)
            B = x.shape[0]
            if world is None:
                world, world_ok = x.new_zeros(B, KEYPOINTS, 3), x.new_zeros(B)
            ok = world_ok.to(x.dtype).reshape(B, 1)
            x = torch.cat([x, world.flatten(1).to(x.dtype) * ok, ok], 1)
        h = self.inp(x)
        for b in self.blocks:
            h = h + b(h)
        return h, self.head(h).view(-1, KEYPOINTS, 3)


def keypoint_features(keypoints: torch.Tensor, confidence: torch.Tensor, size: int, sigma: float = 1.5, min_confidence: float = 0.3) -> torch.Tensor:
    """What :func:`heatmap_keypoints` reads from :func:`crop_heatmaps` of the same arguments,
    (B, K, 3), without drawing the maps: a heatmap is the outer product of two 1D Gaussians, so
    its soft-argmax and peak are those of each factor (O(size) per landmark, not size^2)."""
    kc = (keypoints + 1) / 2 * size - 0.5
    px = torch.arange(size, dtype=torch.float32)
    c = (px + 0.5) / size * 2 - 1
    g = torch.exp(-((px - kc[..., None]) ** 2) / (2 * sigma**2))  # (B, K, 2, S): x and y factors
    on = (confidence >= min_confidence).to(g.dtype)
    mass = g.sum(-1)  # (B, K, 2)
    # heatmap_keypoints divides by the map's mass, prod(mass) * on, clamped at 1e-6.
    total = (mass.prod(-1) * on).clamp_min(1e-6)
    uv = (g * c).sum(-1) * mass.flip(-1) * on[..., None] / total[..., None]
    seen = (g.amax(-1).prod(-1) * on > 0.5).to(g.dtype)
    return torch.cat([uv * seen[..., None], seen[..., None]], -1)


class Encoder(nn.Module):
    """(B, 34, S, S) -> z_fg (B, latent), the attention map (B, 1, S/2^L, S/2^L) and the lifted
    3D landmarks (B, 33, 3) (None without ``keypoint_vector``).

    With ``keypoint_vector`` the landmarks' soft-argmax positions (the same heatmaps, read
    out) go through a :class:`KeypointLifter` whose features join the attention-pooled ones
    before the latent: a lifting path, since the convolutions alone learn the 2D-to-3D step
    poorly from scratch (on the held-out subjects a plain lifter of the coordinates beat the
    convolutional network by about 38 mm, see docs/imphmr.md)."""

    def __init__(self, cfg: ImpHMRConfig) -> None:
        super().__init__()
        layers, c_in = [], 1 + KEYPOINTS
        for c in cfg.channels:
            layers += [nn.Conv2d(c_in, c, 3, stride=2, padding=1), nn.BatchNorm2d(c), nn.ReLU(inplace=True),
                       nn.Conv2d(c, c, 3, padding=1), nn.BatchNorm2d(c), nn.ReLU(inplace=True)]  # fmt: skip
            c_in = c
        self.convs = nn.Sequential(*layers)
        self.attention = SpatialAttention()
        self.kp = KeypointLifter(cfg.keypoint_width, cfg.world_input) if cfg.keypoint_vector else None
        self.out = nn.Linear(c_in + (cfg.keypoint_width if cfg.keypoint_vector else 0), cfg.latent)

    def forward(self, x: torch.Tensor, world: torch.Tensor | None = None, world_ok: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        f = self.convs(x)
        a = self.attention(f)
        pooled = (a * f).sum((2, 3)) / a.sum((2, 3)).clamp_min(1e-6)
        lifted = None
        if self.kp is not None:
            h, lifted = self.kp(heatmap_keypoints(x[:, 1:]), world, world_ok)
            pooled = torch.cat([pooled, h], 1)
        return self.out(pooled), a, lifted


class FeatureField(nn.Module):
    """h(gamma(x), gamma(r); z) -> density (softplus) and feature. The first layer's z part is
    computed once per example (concatenation = the sum of two linear maps)."""

    def __init__(self, cfg: ImpHMRConfig) -> None:
        super().__init__()
        dx, dr, w = 3 * (1 + 2 * cfg.x_octaves), 3 * (1 + 2 * cfg.r_octaves), cfg.field_width
        self.cfg = cfg
        self.inp_x = nn.Linear(dx, w)
        self.inp_z = nn.Linear(cfg.latent, w, bias=False)
        self.hidden = nn.ModuleList([nn.Linear(w, w) for _ in range(cfg.field_layers - 1)])
        self.sigma = nn.Linear(w, 1)
        self.feat = nn.Linear(w + dr, cfg.feature)

    def forward(self, pts: torch.Tensor, dirs: torch.Tensor, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """pts (B, R, S, 3), dirs (B, R, 3), z (B, L) -> sigma (B, R, S), features (B, R, S, C)."""
        cfg = self.cfg
        h = self.inp_x(positional_encoding(pts, cfg.x_octaves)) + self.inp_z(z)[:, None, None]
        h = torch.relu(h)
        for lin in self.hidden:
            h = torch.relu(lin(h))
        sigma = torch.nn.functional.softplus(self.sigma(h)[..., 0])
        r = positional_encoding(dirs, cfg.r_octaves)[:, :, None].expand(-1, -1, pts.shape[2], -1)
        return sigma, self.feat(torch.cat([h, r], -1))


class FeatureVolume(nn.Module):
    """Baseline-PTN: z -> a (C, 4, 4, 4) volume; a view turns it by phi (trilinear resampling,
    the perspective transformer's role) and max-projects it along the viewing direction."""

    def __init__(self, cfg: ImpHMRConfig) -> None:
        super().__init__()
        self.cfg = cfg
        n = cfg.rays
        self.lin = nn.Linear(cfg.latent, cfg.feature * n**3)

    def forward(self, z: torch.Tensor, phi: torch.Tensor) -> torch.Tensor:
        cfg, n, B = self.cfg, self.cfg.rays, z.shape[0]
        vol = self.lin(z).reshape(B, cfg.feature, n, n, n)  # (B, C, D=z, H=y, W=x)
        R = yaw_matrix(phi)
        theta = torch.cat([R, torch.zeros(B, 3, 1, dtype=z.dtype)], 2)  # view axes -> canonical (x, y, z)
        grid = torch.nn.functional.affine_grid(theta, (B, cfg.feature, n, n, n), align_corners=False)
        turned = torch.nn.functional.grid_sample(vol, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        return turned.amax(2).permute(0, 2, 3, 1).reshape(B, n * n, cfg.feature)


class Silhouette(nn.Module):
    """5 x (ConvTranspose k4 s2 + BN + ReLU), the last without BN/ReLU: (B, C, 4, 4) -> (B, 1, 128, 128)."""

    def __init__(self, cfg: ImpHMRConfig) -> None:
        super().__init__()
        chans = [cfg.feature, 64, 32, 32, 16, 1]
        layers = []
        for i in range(5):
            layers.append(nn.ConvTranspose2d(chans[i], chans[i + 1], 4, stride=2, padding=1))
            if i < 4:
                layers += [nn.BatchNorm2d(chans[i + 1]), nn.ReLU(inplace=True)]
        self.net = nn.Sequential(*layers)

    def forward(self, fmap: torch.Tensor) -> torch.Tensor:
        return self.net(fmap)


class ImpHMR(nn.Module):
    """The regressor (see the module doc). ``forward(x, phis)`` renders each viewing direction
    and regresses it; ``mean_params`` (NUM_PARAMS,) is the IEF start (the training data's mean)."""

    def __init__(self, cfg: ImpHMRConfig = ImpHMRConfig()) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder(cfg)
        self.field = FeatureField(cfg) if cfg.field == "field" else FeatureVolume(cfg)
        fdim = cfg.rays * cfg.rays * cfg.feature
        self.ief = nn.Sequential(
            nn.Linear(fdim + NUM_PARAMS + (3 * KEYPOINTS if cfg.lifted_to_ief else 0), cfg.head_width), nn.ReLU(inplace=True), nn.Dropout(0.2),
            nn.Linear(cfg.head_width, cfg.head_width), nn.ReLU(inplace=True), nn.Dropout(0.2),
            nn.Linear(cfg.head_width, NUM_PARAMS),
        )  # fmt: skip
        nn.init.xavier_uniform_(self.ief[-1].weight, gain=0.01)
        nn.init.zeros_(self.ief[-1].bias)
        self.silhouette = Silhouette(cfg)
        self.register_buffer("mean_params", default_mean_params())

    def metadata(self) -> dict[str, str]:
        """The checkpoint header: format and network configuration."""
        import json

        cfg = dataclasses.asdict(self.cfg)
        cfg["channels"] = list(cfg["channels"])
        return {"format": "humanfield.imphmr/1", "config": json.dumps(cfg)}

    def render(self, z: torch.Tensor, phi: torch.Tensor) -> torch.Tensor:
        """Feature maps (B, rays*rays, C) of the views phi (B,)."""
        cfg = self.cfg
        if cfg.field == "ptn":
            return self.field(z, phi)
        pts, dirs, delta = view_rays(phi, cfg.rays, cfg.samples)
        sigma, feats = self.field(pts, dirs, z)
        fmap, _ = composite(sigma, feats, delta)
        return fmap

    def regress(self, fmap: torch.Tensor, lifted: torch.Tensor | None = None) -> torch.Tensor:
        """IEF: (B, R, C) feature map -> (B, NUM_PARAMS) after ``iterations`` refinements.
        ``lifted``: (B, 33, 3) lifted landmarks in this view's axes (``lifted_to_ief`` only)."""
        flat = fmap.flatten(1)
        extra = [lifted.flatten(1)] if self.cfg.lifted_to_ief else []  # last: a grown network's new columns
        x = self.mean_params.expand(flat.shape[0], -1)
        for _ in range(self.cfg.iterations):
            x = x + self.ief(torch.cat([flat, x, *extra], 1))
        return x

    def view(self, z: torch.Tensor, lifted: torch.Tensor | None, phi: torch.Tensor, keep: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The view phi (B,): its feature map (B, R, C) and its parameters (B, NUM_PARAMS). The
        lifted landmarks (camera axes of the photo) enter the view turned like the body in it:
        row vectors times R_y(phi), as the unseen-view truth is made. ``keep`` (B,) 0/1: the
        feature map the regressor sees is zeroed where 0 (training's view dropout)."""
        fmap = self.render(z, phi)
        seen = fmap if keep is None else fmap * keep[:, None, None]
        return fmap, self.regress(seen, lifted @ yaw_matrix(phi) if self.cfg.lifted_to_ief else None)

    def forward(self, x: torch.Tensor, phis: list[torch.Tensor] | None = None, silhouette: bool = False, keep: torch.Tensor | None = None,
                world: torch.Tensor | None = None, world_ok: torch.Tensor | None = None) -> dict:  # fmt: skip
        """x: (B, 34, S, S) inputs; phis: viewing directions, each (B,) radians (default: the
        seen view only). Returns {"params": [(B, NUM_PARAMS) per view], "z", "attention",
        "silhouette": (B, 1, 128, 128) logits of the first view (when asked), "lifted": the
        lifting path's (B, 33, 3) landmarks or None}. ``keep``: see :meth:`view`. ``world``,
        ``world_ok``: the detector's metric landmarks (see :class:`KeypointLifter`)."""
        z, att, lifted = self.encoder(x, world, world_ok)
        phis = [torch.zeros(x.shape[0], dtype=x.dtype, device=x.device)] if phis is None else phis
        out, first = [], None
        for phi in phis:
            fmap, params = self.view(z, lifted, phi, keep)
            first = fmap if first is None else first
            out.append(params)
        res = {"params": out, "z": z, "attention": att, "lifted": lifted}
        if silhouette:
            n = self.cfg.rays
            res["silhouette"] = self.silhouette(first.transpose(1, 2).reshape(x.shape[0], self.cfg.feature, n, n))
        return res


# ---------------------------------------------------------------------- the body of a prediction, checkpoints
class BodyHead:
    """Predicted parameters -> root-centred 3D landmarks (camera axes) and their 2D projection
    in the crop, through Anny (the 23 joints set, the others at rest). Differentiable."""

    def __init__(self, model) -> None:
        from humanfield.body.regressor import default_landmarks

        self.model = model
        self.regressor = default_landmarks(model)
        self.index = torch.tensor([model.joint_names.index(n) for n in POSE_JOINTS])

    def body_params(self, p: dict[str, torch.Tensor]):
        from humanfield.body.params import BodyParams
        from humanfield.geometry.rotations import rotmat_to_rotvec

        B = p["shape"].shape[0]
        pose = torch.zeros(B, self.model.num_joints, 3, dtype=p["shape"].dtype)
        pose = pose.index_copy(1, self.index, rotmat_to_rotvec(p["pose"]))
        return BodyParams(rotmat_to_rotvec(p["orient"]), pose, torch.zeros(B, 3, dtype=pose.dtype), p["shape"])

    def landmarks(self, p: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        lm = self.model.landmarks(self.body_params(p), regressor=self.regressor).float()
        lm = lm - lm[:, list(HIPS)].mean(1, keepdim=True)
        s, t = p["cam"][:, 0:1], p["cam"][:, 1:3]
        uv = s[:, None] * (lm[..., :2] + t[:, None])
        return lm, uv


def save_network(path: pathlib.Path, net: ImpHMR, meta: dict) -> None:
    from safetensors.torch import save_file

    from humanfield.io import atomic_path

    tensors = {k: v.detach().contiguous().cpu() for k, v in net.state_dict().items()}
    m = net.metadata()
    m.update({k: str(v) for k, v in meta.items()})
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata=m)


def load_network(path: str | pathlib.Path) -> tuple[ImpHMR, dict]:
    """An :class:`ImpHMR` and the metadata from a :func:`save_network` file."""
    from safetensors import safe_open

    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no ImpHMR checkpoint there")
    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    if meta.get("format") != "humanfield.imphmr/1":
        raise ValueError(f"{path}: not an ImpHMR checkpoint (format {meta.get('format')!r})")
    cfg = ImpHMRConfig.from_dict(json.loads(meta["config"]))
    net = ImpHMR(cfg)
    net.load_state_dict(tensors)
    return net.eval(), meta


def default_mean_params() -> torch.Tensor:
    """The IEF start before the data's mean is known: upright, facing the camera (the body's
    Z up to -y, its front -Y to -z), rest pose, mean shape, the person filling the crop."""
    R0 = torch.tensor([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # columns: body X, Y, Z in camera axes
    pose = rotmat_to_6d(torch.eye(3)).repeat(len(POSE_JOINTS))
    return torch.cat([rotmat_to_6d(R0), pose, torch.zeros(6), torch.tensor([1.1, 0.0, 0.0])])  # shape logits 0: 0.5


# ---------------------------------------------------------------------- inference
def default_checkpoint():
    import pathlib

    return pathlib.Path(__file__).resolve().parent / "data" / "imphmr.safetensors"


PHENOTYPES_FROM_NETWORK = ("gender", "muscle", "weight")  # what a phenotype network gives the Regressor (see its __init__)


class Regressor:
    """A trained network as a function from detector outputs to bodies in a photo's camera.

    ``predict(observations, cameras)`` crops each person as in training, runs the network once
    for the batch, solves each body onto the network's lifted landmarks (:func:`lift_ik`,
    ``ik_steps``; networks with the lifting path only), and places each body in its camera's
    world frame: the root orientation from
    camera axes to the world, and the hips' midpoint at the depth the weak-perspective scale
    implies for the camera's focal length (Z = 2 f / (s * crop side)) under the pixel the
    camera's (tx, ty) point at."""

    def __init__(self, model, net: ImpHMR, meta: dict | None = None, flip: bool = False, ik_steps: int = IK_STEPS, phenotypes=None) -> None:
        from humanfield.body.regressor import default_landmarks

        if ik_steps < 0:
            raise ValueError(f"ik_steps {ik_steps} must be >= 0")
        self.model, self.net, self.meta, self.flip = model, net.eval(), meta or {}, flip
        self.landmarks = default_landmarks(model)
        self.index = torch.tensor([model.joint_names.index(n) for n in POSE_JOINTS])
        # Inverse kinematics onto the lifted landmarks needs the lifting path.
        self.ik_steps = ik_steps if net.cfg.keypoint_vector else 0
        self._head = None
        # The lifter's measured depth error per landmark (m, held-out people), for a fit's depth
        # term; a checkpoint without the figure gets 0.1 m everywhere.
        std = json.loads(self.meta.get("lifted_depth_std_m", "null") or "null")
        self.depth_std = torch.tensor(std, dtype=torch.float32) if std else torch.full((KEYPOINTS,), 0.1)
        # The phenotypes' measured error (RMS, held-out people); None: not measured (the fit
        # then keeps the population prior).
        rmse = json.loads(self.meta.get("shape_rmse", "null") or "null")
        self.shape_std = torch.tensor(rmse, dtype=torch.float32) if rmse else None
        # A phenotype network (models.phenotype_net) on the same inputs gives the phenotypes
        # instead, with its own measured error, when one is given.
        self.phenotypes, self.phenotype_meta = phenotypes if phenotypes is not None else (None, {})
        if self.phenotypes is not None and int(self.phenotype_meta.get("input_size", net.cfg.input_size)) != net.cfg.input_size:
            self.phenotypes, self.phenotype_meta = None, {}  # trained on crops of another size
        # Which phenotypes it gives (the others stay the ImpHMR network's): those a fit keeps
        # at a prior (muscle, weight, gender); age, height and proportions the fit reads from
        # the photo itself, and the network's weak estimates of them (held-out R^2 about 0.1)
        # made the 40-render benchmark's 3D error worse as starts.
        self.phenotype_use = torch.tensor([n in PHENOTYPES_FROM_NETWORK for n in ("gender", "age", "muscle", "weight", "height", "proportions")])
        if self.phenotypes is not None:
            from humanfield.models.phenotype_net import rmse_of

            r = rmse_of(self.phenotype_meta)
            own = self.shape_std if self.shape_std is not None else torch.full((6,), float("inf"))
            self.shape_std = None if r is None else torch.where(self.phenotype_use, r, own)

    @classmethod
    def load(cls, model, path=None, flip: bool = False, ik_steps: int = IK_STEPS, phenotypes: str | None = "default") -> "Regressor":
        """``flip``: also run the mirror image of each crop and average the two predictions
        (twice the network time). ``ik_steps``: :func:`lift_ik`'s Gauss-Newton iterations after
        the network (0: the network's body as it is; ignored for networks without the lifting
        path). ``phenotypes``: a phenotype network's file (:mod:`humanfield.models.phenotype_net`),
        "default" (the shipped one, when there is one) or None (the network's own phenotypes)."""
        from humanfield.models.phenotype_net import CHECKPOINT, load_phenotype_net

        net, meta = load_network(path or default_checkpoint())
        ph = None
        if phenotypes == "default":
            ph = load_phenotype_net(CHECKPOINT) if CHECKPOINT.is_file() else None
        elif phenotypes is not None:
            ph = load_phenotype_net(phenotypes)
        return cls(model, net, meta, flip, ik_steps, ph)

    def network(self, x: torch.Tensor, world: torch.Tensor | None = None, world_ok: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """The seen view's parameters (:func:`split_params`) of inputs ``x`` (no gradient);
        ``world``, ``world_ok``: :meth:`world` (networks with ``world_input``)."""
        return predict_params(self.net, x, self.flip, world, world_ok)

    @staticmethod
    def world(observations) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 33, 3) the detector's metric landmarks of Observation2D's about their hips'
        midpoint (zeros where the detector gave none) and (B,) whether it did."""
        from humanfield.body.keypoints import BLAZEPOSE33_NAMES

        ws, ok = [], []
        for obs in observations:
            if obs.world is None:
                ws.append(torch.zeros(len(BLAZEPOSE33_NAMES), 3))
                ok.append(False)
                continue
            w = torch.as_tensor(obs.world[[obs.names.index(n) for n in BLAZEPOSE33_NAMES]], dtype=torch.float32)
            ws.append(w - 0.5 * (w[HIPS[0]] + w[HIPS[1]]))
            ok.append(True)
        return torch.stack(ws), torch.tensor(ok)

    def refine(self, p: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """:func:`lift_ik` with this regressor's ``ik_steps`` (``p`` itself when 0)."""
        if not self.ik_steps or "lifted" not in p:
            return p
        if self._head is None:
            self._head = BodyHead(self.model)
        return lift_ik(self._head, p, self.ik_steps)

    def inputs(self, observations) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 34, S, S) network inputs and (B, 3) crop boxes of Observation2D's (BlazePose-33)."""
        from humanfield.body.keypoints import BLAZEPOSE33_NAMES

        xs, boxes = [], []
        for obs in observations:
            order = [obs.names.index(n) for n in BLAZEPOSE33_NAMES]
            kp = torch.as_tensor(obs.keypoints[order], dtype=torch.float32)[None]
            conf = torch.as_tensor(obs.confidence[order], dtype=torch.float32)[None]
            w, h = obs.image_size
            mask = torch.zeros(1, h, w, dtype=torch.bool) if obs.mask is None else torch.as_tensor(obs.mask > 0.5)[None]
            box = crop_box(mask, kp, conf)
            xs.append(crop_inputs(mask, kp, conf, box, self.net.cfg.input_size, self.net.cfg.heatmap_sigma))
            boxes.append(box)
        return torch.cat(xs), torch.cat(boxes)

    def predict(self, observations, cameras) -> tuple[list, dict]:
        """Bodies (BodyParams, one per observation, in the world of its camera) and timings
        ({"crop_ms", "network_ms", "ik_ms", "place_ms"}), with "lifted": the lifting path's
        (B, 33, 3) landmarks (metres about the hips, camera axes; None without the path).
        ``cameras``: one :class:`Camera` per observation."""
        import time

        from humanfield.body.params import BodyParams
        from humanfield.geometry.rotations import rotmat_to_rotvec

        t0 = time.perf_counter()
        x, boxes = self.inputs(observations)
        world, world_ok = self.world(observations) if self.net.cfg.world_input else (None, None)
        t1 = time.perf_counter()
        p = self.network(x, world, world_ok)
        if self.phenotypes is not None:
            with torch.no_grad():
                est = self.phenotypes(x)
            use = self.phenotype_use.to(est.device)
            p["shape"] = torch.where(use, est, p["shape"])
        t_net = time.perf_counter()
        p = self.refine(p)
        t2 = time.perf_counter()
        # One batched body forward for every photo's landmarks (the hips place each body).
        B = len(cameras)
        Rs = torch.stack([cam.R[0].float() for cam in cameras])
        pose = torch.zeros(B, self.model.num_joints, 3)
        pose[:, self.index] = rotmat_to_rotvec(p["pose"][:B])
        orient = rotmat_to_rotvec(Rs.transpose(1, 2) @ p["orient"][:B])
        shape = p["shape"][:B].clamp(0, 1)
        with torch.no_grad():
            lm = self.landmarks(self.model(BodyParams(orient, pose, torch.zeros(B, 3), shape))).float()
        bodies = []
        for i, cam in enumerate(cameras):
            R, t = Rs[i], cam.t[0].float()
            hips = 0.5 * (lm[i, 23] + lm[i, 24])
            s, tx, ty = (float(v) for v in p["cam"][i])
            u0, v0, side = (float(v) for v in boxes[i])
            fx, fy = float(cam.fx[0]), float(cam.fy[0])
            z = 2.0 * fx / max(s * side, 1e-6)
            u, v = u0 + s * tx * side / 2, v0 + s * ty * side / 2
            P = torch.tensor([(u - float(cam.cx[0])) * z / fx, (v - float(cam.cy[0])) * z / fy, z])
            world = R.T @ (P - t)
            bodies.append(BodyParams(orient[i : i + 1], pose[i : i + 1], (world - hips)[None], shape[i : i + 1]))
        t3 = time.perf_counter()
        return bodies, {"crop_ms": 1000 * (t1 - t0), "network_ms": 1000 * (t_net - t1), "ik_ms": 1000 * (t2 - t_net), "place_ms": 1000 * (t3 - t2),
                        "lifted": p.get("lifted")}  # fmt: skip
