"""Seeded sampler of plausible random bodies (phenotypes and poses with per-joint limits).

Distribution (documented in docs/sampler.md; every synthetic test and training set uses it):

* **Phenotypes** (Anny, each in [0, 1]):
  gender ~ Beta(0.4, 0.4) (0 male, 1 female; mostly near either end, some in between);
  age: an adult with probability ``adult_fraction`` ~ U[0.62, 0.97] (anny anchors: 2/3 young
  adult, 1 old), otherwise a child or teenager ~ U[0.2, 0.62] (1/3 is anny's child anchor);
  muscle, weight, height ~ Beta(2.5, 2.5); proportions ~ Beta(2, 2).
* **Pose**: joints left at rest stay at rest (fingers, toes, eyes, twist bones). Ball joints
  (hips, shoulders, spine, neck, head, clavicles, wrists, ankles) draw each rotation-vector
  component uniformly inside a per-joint box (radians, anatomical directions written below for
  the left side; the right side mirrors it), scaled by ``pose_scale``. Elbows and knees are
  hinges: a flexion angle about the anatomical hinge axis (derived from the rest skeleton) in
  [0, max_flexion] so they never bend backwards.
* **Global**: upright, facing -Y, yaw ~ U[-yaw_range, yaw_range]; no translation.
"""

from __future__ import annotations

import dataclasses
import math

import torch

from humanfield.body.params import BodyParams

# Box limits (min, max) per rotation-vector component in the joint's (world-aligned at rest)
# frame, for the LEFT side. +x bends the spine forward and swings a hanging limb backwards;
# for the left leg -y abducts; for the left arm -y raises it sideways.
_BALL_LIMITS: dict[str, tuple[tuple[float, float], tuple[float, float], tuple[float, float]]] = {
    "upperleg01.L": ((-1.4, 0.35), (-0.6, 0.2), (-0.5, 0.5)),
    "foot.L": ((-0.45, 0.3), (-0.2, 0.2), (-0.2, 0.2)),
    "upperarm01.L": ((-1.3, 0.5), (-1.5, 0.45), (-0.6, 0.6)),
    "clavicle.L": ((-0.08, 0.08), (-0.15, 0.08), (-0.1, 0.1)),
    "wrist.L": ((-0.5, 0.5), (-0.3, 0.3), (-0.5, 0.5)),
    "spine05": ((-0.06, 0.12), (-0.06, 0.06), (-0.1, 0.1)),
    "spine04": ((-0.06, 0.12), (-0.06, 0.06), (-0.1, 0.1)),
    "spine03": ((-0.06, 0.12), (-0.06, 0.06), (-0.1, 0.1)),
    "spine02": ((-0.06, 0.12), (-0.06, 0.06), (-0.1, 0.1)),
    "spine01": ((-0.06, 0.12), (-0.06, 0.06), (-0.1, 0.1)),
    "neck01": ((-0.12, 0.15), (-0.1, 0.1), (-0.2, 0.2)),
    "neck02": ((-0.12, 0.15), (-0.1, 0.1), (-0.2, 0.2)),
    "head": ((-0.2, 0.25), (-0.15, 0.15), (-0.3, 0.3)),
}

# Hinges: bone -> (child bone whose head ends the segment, parent segment start, bend direction
# of the distal segment in the rest frame, maximum flexion in radians).
_HINGES: dict[str, tuple[str, str, tuple[float, float, float], float]] = {
    "lowerarm01.L": ("wrist.L", "upperarm01.L", (0.0, -1.0, 0.0), 2.4),
    "lowerleg01.L": ("foot.L", "upperleg01.L", (0.0, 1.0, 0.0), 2.3),
}


def _mirror(name: str) -> str:
    return name[:-2] + ".R" if name.endswith(".L") else name


@dataclasses.dataclass(frozen=True)
class SamplerConfig:
    """Options of :func:`sample_bodies`.

    Attributes:
        adult_fraction: probability that a body is an adult (else child or teenager).
        pose_scale: scales every joint range (0 gives the rest pose, 1 the full ranges).
        yaw_range: half-width (radians) of the uniform yaw about the vertical axis.
    """

    adult_fraction: float = 0.75
    pose_scale: float = 1.0
    yaw_range: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.adult_fraction <= 1.0:
            raise ValueError("adult_fraction must lie in [0, 1]")
        if not 0.0 <= self.pose_scale <= 1.0:
            raise ValueError("pose_scale must lie in [0, 1]")
        if not 0.0 <= self.yaw_range <= math.pi:
            raise ValueError("yaw_range must lie in [0, pi]")


def hinge_axes(joint_names: list[str], rest_joints: torch.Tensor) -> dict[str, tuple[torch.Tensor, float]]:
    """Hinge axis (unit, rest frame) and rest flexion angle of each elbow and knee.

    Args:
        joint_names: bone labels *including* the root first (length J + 1).
        rest_joints: (J + 1, 3) rest bone heads of the mean body.
    """
    out = {}
    for left, (child, start, bend, _) in _HINGES.items():
        for bone in (left, _mirror(left)):
            mirror = bone != left
            head = rest_joints[joint_names.index(bone)]
            d = head - rest_joints[joint_names.index(_mirror(start) if mirror else start)]
            e = rest_joints[joint_names.index(_mirror(child) if mirror else child)] - head
            d, e = torch.nn.functional.normalize(d, dim=0), torch.nn.functional.normalize(e, dim=0)
            axis = torch.nn.functional.normalize(torch.linalg.cross(d, torch.tensor(bend, dtype=d.dtype)), dim=0)
            rest_angle = math.atan2(float(torch.linalg.cross(d, e) @ axis), float(d @ e))
            out[bone] = (axis, rest_angle)
    return out


def sample_bodies(
    model, count: int, seed: int = 0, config: SamplerConfig = SamplerConfig(), dtype: torch.dtype = torch.float32
) -> BodyParams:
    """Draw ``count`` plausible random bodies for ``model`` (an ``AnnyBody``), reproducibly.

    Returns BodyParams of batch ``count``; the same seed and config give the same bodies.
    """
    if count < 1:
        raise ValueError("count must be at least 1")
    g = torch.Generator().manual_seed(int(seed))

    def uniform(lo: float, hi: float, n: int = count) -> torch.Tensor:
        return lo + (hi - lo) * torch.rand(n, generator=g, dtype=torch.float64)

    def beta(a: float, b: float) -> torch.Tensor:
        # Beta via two Gammas, drawn from our generator (torch.distributions takes no generator).
        x = _gamma(a, count, g)
        y = _gamma(b, count, g)
        return x / (x + y)

    names = model.shape_names
    shape = torch.zeros(count, len(names), dtype=torch.float64)
    adult = torch.rand(count, generator=g, dtype=torch.float64) < config.adult_fraction
    age = torch.where(adult, uniform(0.62, 0.97), uniform(0.2, 0.62))
    columns = {
        "gender": beta(0.4, 0.4),
        "age": age,
        "muscle": beta(2.5, 2.5),
        "weight": beta(2.5, 2.5),
        "height": beta(2.5, 2.5),
        "proportions": beta(2.0, 2.0),
    }
    for i, n in enumerate(names):
        shape[:, i] = columns.get(n, torch.full((count,), 0.5, dtype=torch.float64))

    joints = model.joint_names
    pose = torch.zeros(count, len(joints), 3, dtype=torch.float64)
    s = config.pose_scale
    for left, limits in _BALL_LIMITS.items():
        for bone in dict.fromkeys((left, _mirror(left))):  # ordered: same draws in every process
            sign = (1.0, -1.0, -1.0) if bone != left else (1.0, 1.0, 1.0)
            j = joints.index(bone)
            for k, (lo, hi) in enumerate(limits):
                lo_k, hi_k = (lo, hi) if sign[k] > 0 else (-hi, -lo)
                pose[:, j, k] = uniform(lo_k * s, hi_k * s)
    axes = hinge_axes(["root"] + joints, model.rest_joints.double())
    for left, (_, _, _, max_flex) in _HINGES.items():
        for bone in (left, _mirror(left)):
            axis, rest_angle = axes[bone]
            flex = uniform(0.0, max_flex)
            # Keep about a third of the limbs near straight: common in real poses.
            straight = torch.rand(count, generator=g, dtype=torch.float64) < 0.35
            flex = torch.where(straight, flex * 0.15, flex)
            # pose_scale interpolates between the rest flexion and the sampled one.
            theta = s * (flex - rest_angle)
            pose[:, joints.index(bone)] = theta[:, None] * axis[None]
    yaw = uniform(-config.yaw_range, config.yaw_range)
    global_orient = torch.zeros(count, 3, dtype=torch.float64)
    global_orient[:, 2] = yaw
    return BodyParams(
        global_orient=global_orient.to(dtype),
        body_pose=pose.to(dtype),
        transl=torch.zeros(count, 3, dtype=dtype),
        shape=shape.clamp(0, 1).to(dtype),
        model=model.name,
    )


def _gamma(alpha: float, n: int, g: torch.Generator) -> torch.Tensor:
    """Gamma(alpha, 1) samples from generator ``g`` (Marsaglia-Tsang, with the alpha < 1 boost)."""
    boost = alpha < 1.0
    a = alpha + 1.0 if boost else alpha
    d = a - 1.0 / 3.0
    c = 1.0 / math.sqrt(9.0 * d)
    out = torch.empty(n, dtype=torch.float64)
    filled = torch.zeros(n, dtype=torch.bool)
    while not filled.all():
        x = torch.randn(n, generator=g, dtype=torch.float64)
        u = torch.rand(n, generator=g, dtype=torch.float64)
        v = (1 + c * x) ** 3
        ok = (v > 0) & (torch.log(u.clamp_min(1e-300)) < 0.5 * x**2 + d - d * v + d * torch.log(v.clamp_min(1e-300)))
        take = ok & ~filled
        out[take] = (d * v)[take]
        filled |= ok
    if boost:
        u = torch.rand(n, generator=g, dtype=torch.float64)
        out = out * u ** (1.0 / alpha)
    return out


def pose_limits(model) -> tuple[list[int], torch.Tensor, torch.Tensor]:
    """The joints the sampler poses and their plausible ranges, for pose priors in fitting.

    Returns (joint indices into ``body_pose``, lo (K, 3), hi (K, 3)): box limits per rotation-
    vector component. Hinges (elbows, knees) get their flexion range along the hinge axis and
    +-0.15 rad off it, expressed as a box in a rotated frame; see :class:`humanfield.body.priors.PosePrior`.
    """
    joints = model.joint_names
    idx, lo, hi = [], [], []
    for left, limits in _BALL_LIMITS.items():
        for bone in dict.fromkeys((left, _mirror(left))):
            sign = (1.0, -1.0, -1.0) if bone != left else (1.0, 1.0, 1.0)
            box = [(l, h) if sg > 0 else (-h, -l) for (l, h), sg in zip(limits, sign)]
            idx.append(joints.index(bone))
            lo.append([b[0] for b in box])
            hi.append([b[1] for b in box])
    return idx, torch.tensor(lo), torch.tensor(hi)


def hinge_limits(model) -> list[tuple[int, torch.Tensor, float, float]]:
    """(joint index, unit hinge axis (3,), min angle, max angle) of each elbow and knee."""
    joints = model.joint_names
    axes = hinge_axes(["root"] + joints, model.rest_joints.double())
    out = []
    for left, (_, _, _, max_flex) in _HINGES.items():
        for bone in (left, _mirror(left)):
            axis, rest_angle = axes[bone]
            out.append((joints.index(bone), axis.float(), -rest_angle, max_flex - rest_angle))
    return out
