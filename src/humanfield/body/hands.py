"""The body's hands as mediapipe's 21 hand landmarks, and finger angles to fit them with.

* Landmarks (:data:`HAND21_NAMES`, mediapipe's order): the wrist and the knuckles are bone heads
  of the rig (anny: ``wrist``, ``finger1-1..3`` for the thumb, ``finger2..5-1..3`` for the
  others); each fingertip is the vertex of the distal phalanx farthest along it, picked once on
  the mean rest body.
* Finger angles: per finger joint three angles (radians) about axes derived once from the rest
  skeleton, in the joint's rest frame (anny's ``local-ref`` rotations are world-aligned at rest):
  **flexion** about ``d x p`` (d the bone's direction, p the palm's normal on the palm side, so
  a positive angle curls the finger onto the palm), **abduction** about p (side to side) and
  **twist** about d. The rotation vector is their weighted sum of axes (exact for a pure
  flexion; the small abduction and twist a hand shows make the difference negligible).
* :data:`RELAXED`: the fingers of a relaxed hand (slightly curled), used where a photo shows no
  hand: a fitted body no longer holds its hands open and flat.
"""

from __future__ import annotations

import dataclasses

import torch

HAND21_NAMES: list[str] = [
    "wrist",
    "thumb_cmc", "thumb_mcp", "thumb_ip", "thumb_tip",
    "index_mcp", "index_pip", "index_dip", "index_tip",
    "middle_mcp", "middle_pip", "middle_dip", "middle_tip",
    "ring_mcp", "ring_pip", "ring_dip", "ring_tip",
    "pinky_mcp", "pinky_pip", "pinky_dip", "pinky_tip",
]  # fmt: skip

FINGERS = ("thumb", "index", "middle", "ring", "pinky")
_RIG_FINGER = {"thumb": "finger1", "index": "finger2", "middle": "finger3", "ring": "finger4", "pinky": "finger5"}

# The 20 segments (parent landmark, child landmark) of the 21-point hand.
HAND_SEGMENTS: list[tuple[int, int]] = [(0, 1 + 4 * f) for f in range(5)] + [
    (1 + 4 * f + k, 2 + 4 * f + k) for f in range(5) for k in range(3)
]

# Relaxed hand (flexion per joint, proximal to distal, radians): a hand hanging at rest.
RELAXED_FLEXION = {
    "thumb": (0.1, 0.25, 0.2),
    "index": (0.3, 0.45, 0.25),
    "middle": (0.35, 0.5, 0.3),
    "ring": (0.4, 0.55, 0.3),
    "pinky": (0.45, 0.6, 0.3),
}
FLEXION_RANGE = (-0.35, 1.9)  # radians: a little hyperextension, a full fist
# Prior spreads (radians) of (flexion, abduction, twist) per joint: proximal joints move sideways
# (the knuckles spread the fingers), the thumb's base in every direction.
_SPREAD_FINGER = ((0.8, 0.2, 0.08), (0.8, 0.05, 0.05), (0.8, 0.05, 0.05))
_SPREAD_THUMB = ((0.6, 0.4, 0.3), (0.6, 0.15, 0.1), (0.6, 0.1, 0.08))


def relaxed_angles(dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(15, 3) angles (flexion, abduction, twist) of the relaxed hand, fingers in FINGERS order."""
    a = torch.zeros(15, 3, dtype=dtype)
    for f, name in enumerate(FINGERS):
        a[3 * f : 3 * f + 3, 0] = torch.tensor(RELAXED_FLEXION[name], dtype=dtype)
    return a


def angle_spread(dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(15, 3) prior standard deviations of the angles."""
    rows = [_SPREAD_THUMB if f == "thumb" else _SPREAD_FINGER for f in FINGERS]
    return torch.tensor([r for spread in rows for r in spread], dtype=dtype)


@dataclasses.dataclass(frozen=True)
class HandRig:
    """One hand of a body model.

    Attributes:
        side: "left" or "right".
        joints: 15 indices into ``model.joint_names`` (thumb to pinky, proximal to distal).
        wrist: index into ``model.joint_names`` of the wrist bone.
        axes: (15, 3, 3) per joint the unit flexion, abduction and twist axes (rows), world
            rest frame.
        sources: the 21 landmarks as ("joint", index into ``BodyOutput.joints``) or
            ("vertex", index into ``BodyOutput.vertices``).
    """

    side: str
    joints: tuple[int, ...]
    wrist: int
    axes: torch.Tensor
    sources: tuple[tuple[str, int], ...]

    def pose(self, angles: torch.Tensor) -> torch.Tensor:
        """(B, 15, 3) angles -> (B, 15, 3) rotation vectors of ``joints``. Differentiable."""
        return torch.einsum("bjk,jkd->bjd", angles, self.axes.to(angles))

    def angles(self, rotvec: torch.Tensor) -> torch.Tensor:
        """The inverse of :meth:`pose` (the axes are orthonormal): (B, 15, 3) -> (B, 15, 3)."""
        return torch.einsum("bjd,jkd->bjk", rotvec, self.axes.to(rotvec))

    def points(self, joints: torch.Tensor, vertices: torch.Tensor, vertex_index: torch.Tensor | None = None) -> torch.Tensor:
        """(B, 21, 3) landmarks from a body's joints (B, J+1, 3) and vertices (B, V, 3).

        ``vertex_index`` maps this rig's vertex indices to rows of ``vertices`` when only some
        vertices were computed (a dict-like tensor: row of vertex v at ``vertex_index[v]``)."""
        out = []
        for kind, i in self.sources:
            if kind == "joint":
                out.append(joints[:, i])
            else:
                out.append(vertices[:, i if vertex_index is None else int(vertex_index[i])])
        return torch.stack(out, dim=1)

    @property
    def tip_vertices(self) -> list[int]:
        return [i for kind, i in self.sources if kind == "vertex"]


def _unit(x: torch.Tensor) -> torch.Tensor:
    return x / x.norm().clamp_min(1e-12)


def hand_rig(model, side: str) -> HandRig:
    """The ``side`` ("left" / "right") hand of an Anny-rigged ``model`` (cached on the model)."""
    if side not in ("left", "right"):
        raise ValueError(f"side must be 'left' or 'right', got {side!r}")
    cache = model.__dict__.setdefault("_hand_rigs", {})
    if side in cache:
        return cache[side]
    s = "L" if side == "left" else "R"
    labels = model.bone_labels
    heads = model.rest_joints.double()  # (J+1, 3), bone_labels order
    rest_v = model.rest_vertices.double()
    dominant = model.dominant_bone

    def head(bone: str) -> torch.Tensor:
        return heads[labels.index(f"{bone}.{s}")]

    wrist = head("wrist")
    index_mcp, pinky_mcp, middle_mcp = head("finger2-1"), head("finger5-1"), head("finger3-1")
    # The palm's normal on the palm side: (index - wrist) x (pinky - wrist) points to the back
    # of a left hand; a mirror image flips the cross product.
    n = _unit(torch.linalg.cross(index_mcp - wrist, pinky_mcp - wrist))
    palm = -n if side == "left" else n
    joints, axes, sources = [], [], [("joint", labels.index(f"wrist.{s}"))]
    for finger in FINGERS:
        bones = [f"{_RIG_FINGER[finger]}-{k}" for k in (1, 2, 3)]
        pts = [head(b) for b in bones]
        # The fingertip: the distal phalanx's vertex farthest along it.
        distal = labels.index(f"{bones[2]}.{s}")
        d_last = _unit(pts[2] - pts[1])
        mine = torch.nonzero(dominant == distal)[:, 0]
        if mine.numel() == 0:
            raise ValueError(f"no vertex follows bone {bones[2]}.{s}: cannot place the {side} {finger} tip")
        tip_vertex = int(mine[((rest_v[mine] - pts[2]) @ d_last).argmax()])
        ends = pts[1:] + [rest_v[tip_vertex]]
        # The thumb curls towards the middle finger's base rather than along the palm normal.
        for k, bone in enumerate(bones):
            d = _unit(ends[k] - pts[k])
            p = palm if finger != "thumb" else _unit(palm + _unit(middle_mcp - pts[k]))
            p = _unit(p - (p @ d) * d)
            flex = torch.linalg.cross(d, p)  # rotating d about d x p turns it towards p
            axes.append(torch.stack([flex, p, d]))
            joints.append(model.joint_names.index(f"{bone}.{s}"))
            sources.append(("joint", labels.index(f"{bone}.{s}")))
        sources.append(("vertex", tip_vertex))
    rig = HandRig(side, tuple(joints), model.joint_names.index(f"wrist.{s}"), torch.stack(axes).float(), tuple(sources))
    cache[side] = rig
    return rig


def set_fingers(body_pose: torch.Tensor, rig: HandRig, angles: torch.Tensor) -> torch.Tensor:
    """``body_pose`` (B, J, 3) with ``rig``'s 15 finger joints set from ``angles`` (B, 15, 3) or
    (15, 3). Not in place; differentiable in both."""
    if angles.ndim == 2:
        angles = angles[None].expand(body_pose.shape[0], -1, -1)
    idx = torch.tensor(rig.joints, device=body_pose.device)
    return body_pose.index_copy(1, idx, rig.pose(angles.to(body_pose)))


def relax_hands(body_pose: torch.Tensor, model, sides: tuple[str, ...] = ("left", "right")) -> torch.Tensor:
    """``body_pose`` with the fingers of ``sides`` in the relaxed pose."""
    for side in sides:
        body_pose = set_fingers(body_pose, hand_rig(model, side), relaxed_angles(body_pose.dtype))
    return body_pose


def hand_prior(angles: torch.Tensor) -> torch.Tensor:
    """(B,) penalty of (B, 15, 3) finger angles: squared deviation from the relaxed hand in units
    of the prior spreads, plus a steep wall outside the flexion range. Differentiable."""
    rel, spread = relaxed_angles(angles.dtype).to(angles.device), angle_spread(angles.dtype).to(angles.device)
    e = (((angles - rel) / spread) ** 2).sum((1, 2))
    lo, hi = FLEXION_RANGE
    flex = angles[..., 0]
    return e + 100.0 * (torch.relu(lo - flex) ** 2 + torch.relu(flex - hi) ** 2).sum(1)


def hand_keypoints(model, output) -> torch.Tensor:
    """(B, 42, 3) the left then the right hand's 21 landmarks of a BodyOutput."""
    return torch.cat([hand_rig(model, s).points(output.joints, output.vertices) for s in ("left", "right")], dim=1)
