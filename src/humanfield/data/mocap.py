"""Motion capture in: BVH parsing, forward kinematics and retargeting onto Anny.

* :func:`parse_bvh` reads any BVH hierarchy (any joint set, any channel order, End Sites) and
  its MOTION block; malformed files raise :class:`BvhError` (a ``ValueError``) with one line
  saying what is wrong and where.
* :func:`forward_kinematics` gives every joint's world rotation and position per frame, in the
  file's own axes and units (BVH convention: a joint's local transform is its OFFSET plus any
  position channels, then its rotation channels composed in the order listed, R = R_1 R_2 R_3).
* :func:`retarget` turns a clip into Anny ``BodyParams`` per frame: each mapped Anny bone (or
  chain of bones) takes the world rotation of its source joint, composed with a fixed rest
  alignment that turns Anny's rest bone direction onto the source skeleton's rest bone direction
  (carried down the chain, so a limb's twist follows its parent's). Anny's bone directions then
  follow the clip's exactly wherever the source bone has a length; rotations are handled as
  matrices throughout (BVH Euler angles wrap at +-180 deg). Joints the clip lacks (fingers,
  toes, eyes, the twist bones) stay at rest, inside every joint limit.

Frames: BVH files of the CMU kind are Y up with the person facing +Z; Anny is Z up facing -Y.
:data:`Y_UP_TO_ANNY` maps one to the other (a right-handed rotation, +90 deg about X).
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import re

import numpy as np
import torch

from humanfield.body.params import BodyParams


class BvhError(ValueError):
    """A malformed BVH file (the message says what and where, in one line)."""


ROTATION_CHANNELS = ("Xrotation", "Yrotation", "Zrotation")
POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")

# BVH (Y up, facing +Z, left +X)  ->  Anny (Z up, facing -Y, left +X).
Y_UP_TO_ANNY = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])

# CMU database length unit in metres: the ASF declares ``length 0.45`` and inches.
CMU_UNIT_M = (1.0 / 0.45) * 2.54 / 100.0


@dataclasses.dataclass
class BvhClip:
    """A parsed BVH clip.

    Attributes:
        names: J joint names, parents before children (file order).
        parents: (J,) parent index per joint, -1 for the root(s).
        offsets: (J, 3) OFFSET of each joint from its parent, file units and axes.
        channels: per joint, its channel names in file order.
        end_sites: joint index -> (3,) End Site offset.
        motion: (T, C) channel values per frame (degrees, file units), C = sum of channels.
        frame_time: seconds per frame.
        rest_source: where the rest pose came from (BVH: the offsets; glTF/FBX: a bind pose,
            the nodes' own transforms or the first frame), for reports.
    """

    names: list[str]
    parents: np.ndarray
    offsets: np.ndarray
    channels: list[list[str]]
    end_sites: dict[int, np.ndarray]
    motion: np.ndarray
    frame_time: float
    rest_source: str = "the file's offsets"

    @property
    def num_frames(self) -> int:
        return int(self.motion.shape[0])

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"the clip has no joint {name!r}") from None

    def channel_slices(self) -> list[slice]:
        out, k = [], 0
        for ch in self.channels:
            out.append(slice(k, k + len(ch)))
            k += len(ch)
        return out

    def subsample(self, step: int) -> "BvhClip":
        """Every ``step``-th frame (frame time scaled accordingly)."""
        if step < 1:
            raise ValueError("step must be at least 1")
        return dataclasses.replace(self, motion=self.motion[::step].copy(), frame_time=self.frame_time * step)


_TOKEN = re.compile(r"\S+")


def parse_bvh(source: str | pathlib.Path, *, text: str | None = None) -> BvhClip:
    """Parse a BVH file (or ``text``, with ``source`` naming it in errors).

    Raises:
        BvhError: missing HIERARCHY or MOTION section, unbalanced braces, unknown channel names,
            a motion line with the wrong number of values, NaN or infinite values, a bad
            ``Frames:`` count.
    """
    label = str(source)
    if text is None:
        path = pathlib.Path(source)
        if not path.exists():
            raise BvhError(f"{label}: no such file")
        try:
            text = path.read_text()
        except UnicodeDecodeError:
            raise BvhError(f"{label}: not a text file (a BVH file is plain text)") from None
    lines = text.splitlines()
    try:
        start = next(i for i, ln in enumerate(lines) if ln.strip())
    except StopIteration:
        raise BvhError(f"{label}: empty file") from None
    if lines[start].strip().upper() != "HIERARCHY":
        raise BvhError(f"{label}: line {start + 1}: expected HIERARCHY, got {lines[start].strip()[:40]!r}")
    motion_at = next((i for i, ln in enumerate(lines) if ln.strip().upper() == "MOTION"), None)
    if motion_at is None:
        raise BvhError(f"{label}: no MOTION section")

    names: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[list[str]] = []
    end_sites: dict[int, np.ndarray] = {}
    stack: list[int] = []  # joint index per open brace; -2 marks an End Site
    pending: int | None = None  # joint declared, brace not yet opened
    for i in range(start + 1, motion_at):
        tok = _TOKEN.findall(lines[i])
        if not tok:
            continue
        key = tok[0].upper()
        where = f"{label}: line {i + 1}"
        if key in ("ROOT", "JOINT"):
            if len(tok) < 2:
                raise BvhError(f"{where}: {tok[0]} without a name")
            if key == "JOINT" and not stack:
                raise BvhError(f"{where}: JOINT outside any ROOT")
            parent = stack[-1] if stack else -1
            if parent == -2:
                raise BvhError(f"{where}: a JOINT inside an End Site")
            names.append(" ".join(tok[1:]))
            parents.append(parent)
            offsets.append([0.0, 0.0, 0.0])
            channels.append([])
            pending = len(names) - 1
        elif key == "END":
            if not stack or stack[-1] < 0:
                raise BvhError(f"{where}: End Site outside a joint")
            pending = -2
        elif key == "{":
            if pending is None:
                raise BvhError(f"{where}: '{{' without a ROOT, JOINT or End Site")
            stack.append(pending)
            pending = None
        elif key == "}":
            if not stack:
                raise BvhError(f"{where}: unbalanced '}}'")
            stack.pop()
        elif key == "OFFSET":
            if len(tok) != 4:
                raise BvhError(f"{where}: OFFSET needs 3 numbers, got {len(tok) - 1}")
            try:
                off = [float(x) for x in tok[1:]]
            except ValueError:
                raise BvhError(f"{where}: OFFSET values are not numbers") from None
            if not all(math.isfinite(x) for x in off):
                raise BvhError(f"{where}: OFFSET has NaN or infinite values")
            if not stack:
                raise BvhError(f"{where}: OFFSET outside a joint")
            if stack[-1] == -2:
                end_sites[stack[-2]] = np.array(off)
            else:
                offsets[stack[-1]] = off
        elif key == "CHANNELS":
            if not stack or stack[-1] < 0:
                raise BvhError(f"{where}: CHANNELS outside a joint")
            try:
                n = int(tok[1])
            except (IndexError, ValueError):
                raise BvhError(f"{where}: CHANNELS needs a count") from None
            chans = tok[2:]
            if len(chans) != n:
                raise BvhError(f"{where}: CHANNELS says {n} but lists {len(chans)}")
            for c in chans:
                if c not in ROTATION_CHANNELS + POSITION_CHANNELS:
                    raise BvhError(f"{where}: unknown channel {c!r} (expected X/Y/Z position or rotation)")
            channels[stack[-1]] = chans
        else:
            raise BvhError(f"{where}: unexpected {tok[0]!r} in HIERARCHY")
    if stack or pending is not None:
        raise BvhError(f"{label}: HIERARCHY ends with unbalanced braces")
    if not names:
        raise BvhError(f"{label}: HIERARCHY declares no joints")

    # MOTION: "Frames: N", "Frame Time: t", N lines of values.
    rest = [(i, ln) for i, ln in enumerate(lines[motion_at + 1 :], start=motion_at + 1) if ln.strip()]
    if len(rest) < 2:
        raise BvhError(f"{label}: MOTION lacks the Frames and Frame Time lines")
    (i0, l0), (i1, l1) = rest[0], rest[1]
    m0 = re.match(r"\s*Frames\s*:\s*(\d+)\s*$", l0, re.I)
    m1 = re.match(r"\s*Frame\s+Time\s*:\s*(\S+)\s*$", l1, re.I)
    if not m0:
        raise BvhError(f"{label}: line {i0 + 1}: expected 'Frames: N'")
    if not m1:
        raise BvhError(f"{label}: line {i1 + 1}: expected 'Frame Time: seconds'")
    frames = int(m0.group(1))
    try:
        frame_time = float(m1.group(1))
    except ValueError:
        raise BvhError(f"{label}: line {i1 + 1}: Frame Time is not a number") from None
    if not (math.isfinite(frame_time) and frame_time > 0):
        raise BvhError(f"{label}: line {i1 + 1}: Frame Time must be a positive number")
    count = sum(len(c) for c in channels)
    data = rest[2:]
    if len(data) != frames:
        raise BvhError(f"{label}: Frames says {frames} but {len(data)} motion lines follow")
    motion = np.empty((frames, count))
    for k, (i, ln) in enumerate(data):
        vals = ln.split()
        if len(vals) != count:
            raise BvhError(f"{label}: line {i + 1}: {len(vals)} values, the hierarchy has {count} channels")
        try:
            motion[k] = [float(v) for v in vals]
        except ValueError:
            raise BvhError(f"{label}: line {i + 1}: a motion value is not a number") from None
    if not np.isfinite(motion).all():
        k = int(np.nonzero(~np.isfinite(motion).all(1))[0][0])
        raise BvhError(f"{label}: line {data[k][0] + 1}: NaN or infinite motion value")
    return BvhClip(
        names=names,
        parents=np.array(parents, dtype=np.int64),
        offsets=np.array(offsets, dtype=np.float64).reshape(-1, 3),
        channels=channels,
        end_sites=end_sites,
        motion=motion,
        frame_time=frame_time,
    )


def format_bvh(clip: BvhClip, precision: int = 6) -> str:
    """The clip as BVH text (tabs, ``precision`` decimals); :func:`parse_bvh` reads it back."""
    children: dict[int, list[int]] = {i: [] for i in range(len(clip.names))}
    for j, p in enumerate(clip.parents):
        if p >= 0:
            children[int(p)].append(j)
    out = ["HIERARCHY"]
    fmt = f"%.{precision}f"

    def emit(j: int, depth: int) -> None:
        pad = "\t" * depth
        out.append(f"{pad}{'ROOT' if clip.parents[j] < 0 else 'JOINT'} {clip.names[j]}")
        out.append(f"{pad}{{")
        out.append(f"{pad}\tOFFSET " + " ".join(fmt % x for x in clip.offsets[j]))
        if clip.channels[j]:
            out.append(f"{pad}\tCHANNELS {len(clip.channels[j])} " + " ".join(clip.channels[j]))
        for c in children[j]:
            emit(c, depth + 1)
        if j in clip.end_sites:
            out.append(f"{pad}\tEnd Site")
            out.append(f"{pad}\t{{")
            out.append(f"{pad}\t\tOFFSET " + " ".join(fmt % x for x in clip.end_sites[j]))
            out.append(f"{pad}\t}}")
        out.append(f"{pad}}}")

    for j in range(len(clip.names)):
        if clip.parents[j] < 0:
            emit(j, 0)
    out += ["MOTION", f"Frames: {clip.num_frames}", f"Frame Time: {clip.frame_time:.7f}"]
    out += [" ".join(fmt % x for x in row) for row in clip.motion]
    return "\n".join(out) + "\n"


def _axis_rotation(axis: str, degrees: np.ndarray) -> np.ndarray:
    """(T,) angles -> (T, 3, 3) right-handed rotations about a coordinate axis."""
    a = np.radians(degrees)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    i = "XYZ".index(axis)
    j, k = (i + 1) % 3, (i + 2) % 3
    R[..., i, i] = 1.0
    R[..., j, j] = c
    R[..., k, k] = c
    R[..., k, j] = s
    R[..., j, k] = -s
    return R


def local_transforms(clip: BvhClip) -> tuple[np.ndarray, np.ndarray]:
    """Per frame and joint, the local rotation (T, J, 3, 3) and translation (T, J, 3)."""
    T, J = clip.num_frames, len(clip.names)
    rot = np.broadcast_to(np.eye(3), (T, J, 3, 3)).copy()
    trans = np.broadcast_to(clip.offsets, (T, J, 3)).copy()
    for j, sl in enumerate(clip.channel_slices()):
        vals = clip.motion[:, sl]
        for c, name in enumerate(clip.channels[j]):
            axis = name[0]
            if name.endswith("rotation"):
                rot[:, j] = rot[:, j] @ _axis_rotation(axis, vals[:, c])
            else:
                trans[:, j, "XYZ".index(axis)] += vals[:, c]
    return rot, trans


def forward_kinematics(clip: BvhClip) -> tuple[np.ndarray, np.ndarray]:
    """World rotations (T, J, 3, 3) and positions (T, J, 3) of every joint, file axes and units.

    Float64, not differentiable (numpy). A joint's position is its parent's position plus the
    parent's world rotation applied to its local translation.
    """
    rot, trans = local_transforms(clip)
    world_r = np.empty_like(rot)
    world_p = np.empty_like(trans)
    for j, p in enumerate(clip.parents):
        if p < 0:
            world_r[:, j] = rot[:, j]
            world_p[:, j] = trans[:, j]
        else:
            world_r[:, j] = world_r[:, p] @ rot[:, j]
            world_p[:, j] = world_p[:, p] + np.einsum("tab,tb->ta", world_r[:, p], trans[:, j])
    return world_r, world_p


def rest_positions(clip: BvhClip) -> np.ndarray:
    """(J, 3) joint positions with every channel at zero (the skeleton's rest pose)."""
    out = np.zeros((len(clip.names), 3))
    for j, p in enumerate(clip.parents):
        out[j] = clip.offsets[j] + (out[p] if p >= 0 else 0.0)
    return out


# --------------------------------------------------------------------------- retargeting
@dataclasses.dataclass(frozen=True)
class BoneMap:
    """One Anny bone chain driven by one source joint.

    Attributes:
        bones: Anny bones of the chain, parent first. Their summed local rotation is the source
            joint's; ``split`` spreads it evenly over the chain (a spine), otherwise the first
            bone takes it all and the rest (twist bones) stay at rest.
        source: the source (BVH) joint.
        source_child: the source joint whose rest offset gives the bone's rest direction
            (``END_SITE``: the source joint's End Site); None when that offset is zero or absent
            (the alignment is then the parent's).
        anny_end: the Anny bone whose head ends the chain's rest direction (with source_child).
        anny_dir: instead of ``anny_end``, a fixed rest direction in Anny's axes.
        split: see ``bones``.
    """

    bones: tuple[str, ...]
    source: str
    source_child: str | None = None
    anny_end: str | None = None
    split: bool = False
    anny_dir: tuple[float, float, float] | None = None


END_SITE = "<End Site>"


def _limbs(side: str, s: str) -> list[BoneMap]:
    """CMU (cgspeed names) -> Anny maps for one side ("Left"/"L" or "Right"/"R")."""
    h = "L" if side == "Left" else "R"
    return [
        BoneMap((f"pelvis.{s}",), f"{h}HipJoint"),
        BoneMap((f"upperleg01.{s}",), f"{side}UpLeg", f"{side}Leg", f"lowerleg01.{s}"),
        BoneMap((f"lowerleg01.{s}",), f"{side}Leg", f"{side}Foot", f"foot.{s}"),
        BoneMap((f"foot.{s}",), f"{side}Foot", f"{side}ToeBase", f"toe3-1.{s}"),
        *[BoneMap((f"toe{k}-1.{s}",), f"{side}ToeBase") for k in range(1, 6)],
        BoneMap((f"clavicle.{s}", f"shoulder01.{s}"), f"{side}Shoulder", f"{side}Arm", f"upperarm01.{s}"),
        BoneMap((f"upperarm01.{s}",), f"{side}Arm", f"{side}ForeArm", f"lowerarm01.{s}"),
        BoneMap((f"lowerarm01.{s}",), f"{side}ForeArm", f"{side}Hand", f"wrist.{s}"),
        BoneMap((f"wrist.{s}",), f"{side}Hand"),
    ]


#: The CMU "cgspeed" skeleton (anny's ``cmu_mb`` rig has the same names) on Anny's default rig.
CMU_MAP: tuple[BoneMap, ...] = (
    BoneMap(("spine05", "spine04"), "LowerBack", "Spine", "spine03", split=True),
    BoneMap(("spine03", "spine02"), "Spine", "Spine1", "spine01", split=True),
    BoneMap(("spine01",), "Spine1"),
    BoneMap(("neck01",), "Neck", "Neck1", "neck02"),
    BoneMap(("neck02", "neck03"), "Neck1", "Head", "head", split=True),
    # Anny's rest head looks straight ahead (its up axis vertical); the neck's rest lean differs
    # from the source's, so the head takes its own alignment, not the neck's.
    BoneMap(("head",), "Head", END_SITE, anny_dir=(0.0, 0.0, 1.0)),
    *_limbs("Left", "L"),
    *_limbs("Right", "R"),
)
CMU_ROOT = "Hips"
CMU_JOINTS = (
    "Hips", "LHipJoint", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase", "RHipJoint", "RightUpLeg", "RightLeg",
    "RightFoot", "RightToeBase", "LowerBack", "Spine", "Spine1", "Neck", "Neck1", "Head", "LeftShoulder", "LeftArm",
    "LeftForeArm", "LeftHand", "LeftFingerBase", "LeftHandIndex1", "LThumb", "RightShoulder", "RightArm",
    "RightForeArm", "RightHand", "RightFingerBase", "RightHandIndex1", "RThumb",
)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class SkeletonMap:
    """How a source skeleton drives Anny: the root joint, bone chains, and the leg used to
    scale the root translation (source hip joint, source ankle joint)."""

    root: str
    bones: tuple[BoneMap, ...]
    leg: tuple[str, str]
    axes: np.ndarray = dataclasses.field(default_factory=lambda: Y_UP_TO_ANNY.copy())
    own: bool = False  # Anny's own skeleton (every bone drives itself)

    def driven(self, model) -> list[str]:
        """Anny joints (``model.joint_names``) whose rotation a clip sets (the ``split`` chains'
        bones and the first bone of every other chain)."""
        out = []
        for m in self.bones:
            out += list(m.bones) if m.split else [m.bones[0]]
        return [n for n in model.joint_names if n in set(out)]


CMU_SKELETON = SkeletonMap(root=CMU_ROOT, bones=CMU_MAP, leg=("LeftUpLeg", "LeftFoot"))


def anny_skeleton_map(model) -> SkeletonMap:
    """The map for BVH files written on Anny's own skeleton (:func:`anny_to_bvh`): every bone
    drives itself."""
    parent = _anny_parents(model)
    names = ["root"] + list(model.joint_names)
    first_child = {}
    for j in range(1, len(names)):
        first_child.setdefault(parent[j], j)
    bones = []
    for j in range(1, len(names)):
        c = first_child.get(j)
        bones.append(BoneMap((names[j],), names[j], names[c] if c else None, names[c] if c else None))
    return SkeletonMap(root="root", bones=tuple(bones), leg=("upperleg01.L", "foot.L"), own=True)


def detect_skeleton(clip: BvhClip, model) -> SkeletonMap:
    """The map for a clip's skeleton: Anny's own bone names drive themselves; any other humanoid
    (CMU, Mixamo, Rokoko, Unreal, Rigify, SMPL, Biped, or names that say nothing) is recognised
    by :func:`humanfield.data.rigs.identify`. Raises :class:`BvhError` for a non-humanoid."""
    if {"root", *model.joint_names} <= set(clip.names):
        return anny_skeleton_map(model)
    from humanfield.data import rigs

    return rigs.skeleton_map(rigs.identify(clip))


def _own_rest_alignment(model, shape, clip: BvhClip, M: np.ndarray, src_rest: np.ndarray, heads: np.ndarray, Q: dict) -> dict:
    """An Anny-skeleton clip whose rest is Anny's bind pose (our own glTF: its skin's bind
    matrices) rather than Anny's zero pose (a BVH from :func:`anny_to_bvh`): the two differ by a
    known rotation per bone (bind R_c to reference U_c), which aligns the bones exactly, twist
    included, where directions alone would leave it free. Returns Q unchanged otherwise."""
    rest, U = model.rest_frames(shape)
    names = ["root"] + list(model.joint_names)
    src = src_rest[[clip.index(n) for n in names]]
    src = src - src[0]
    scale = np.linalg.norm(src) or 1.0
    bind = rest[:, :3, 3] - rest[0, :3, 3]
    zero = heads - heads[0]
    d_bind = np.abs(src / scale * np.linalg.norm(bind) - bind).max()
    d_zero = np.abs(src / scale * np.linalg.norm(zero) - zero).max()
    if not d_bind < min(0.5 * d_zero, 1e-3):
        return Q
    return {j: rest[j, :3, :3] @ U[j].T for j in range(len(names))}


def _anny_parents(model) -> list[int]:
    """Parent index (into ['root'] + joint_names) per Anny bone, -1 for the root."""
    return list(model.bone_parents)


def _min_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(3, 3) smallest rotation taking unit vector a onto unit vector b."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    v = np.cross(a, b)
    c = float(a @ b)
    s = np.linalg.norm(v)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        # Opposite: a half turn about any axis orthogonal to a.
        ortho = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        ortho /= np.linalg.norm(ortho)
        return 2.0 * np.outer(ortho, ortho) - np.eye(3)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K * ((1 - c) / s**2)


@dataclasses.dataclass
class Motion:
    """A clip on Anny.

    Attributes:
        params: T frames of ``BodyParams`` (float32; Z up, ground at z = 0 for a clip whose
            floor is the source's y = 0).
        fps: frames per second.
        joint_names: Anny's joint names (``body_pose`` order).
        driven: the Anny joints the clip sets (the others stay at rest).
        scale: metres per source unit used for the root translation.
    """

    params: BodyParams
    fps: float
    joint_names: list[str]
    driven: list[str]
    scale: float


def _rotmat_power(R: np.ndarray, f: float) -> np.ndarray:
    """R^f for (..., 3, 3) rotations (through the rotation vector)."""
    from scipy.spatial.transform import Rotation

    rv = rotmat_to_rotvec(R) * f
    return Rotation.from_rotvec(rv.reshape(-1, 3)).as_matrix().reshape(R.shape)


def retarget(
    clip: BvhClip,
    model,
    shape: torch.Tensor | None = None,
    skeleton: SkeletonMap | None = None,
    scale: float | None = None,
    ground: bool = True,
) -> Motion:
    """Retarget a BVH clip onto Anny (see the module doc).

    Args:
        clip: the parsed clip.
        model: an ``AnnyBody``.
        shape: (S,) or (T, S) phenotypes of the person (default: the mean body, 0.5).
        skeleton: the joint map (default: detected from the joint names).
        scale: metres per source unit for the root translation (default: Anny's leg length over
            the source's, so that steps keep their length on the person).
        ground: shift the clip vertically so that its lowest skin point over all frames lies at
            z = 0 (Anny's feet are not where the source's were; a climbing clip keeps its
            heights relative to that lowest point).

    Returns a :class:`Motion` (vectorised over frames; float64 inside, float32 out).
    """
    skeleton = skeleton or detect_skeleton(clip, model)
    T = clip.num_frames
    if T < 1:
        raise BvhError("the clip has no frames")
    S = model.num_shape
    if shape is None:
        shape = torch.full((S,), 0.5, dtype=torch.float64)
    shape = torch.as_tensor(shape, dtype=torch.float64)
    if shape.ndim == 1:
        shape = shape[None].expand(T, S)
    if tuple(shape.shape) != (T, S):
        raise ValueError(f"shape must be ({S},) or ({T}, {S}), got {tuple(shape.shape)}")

    names = ["root"] + list(model.joint_names)
    idx = {n: i for i, n in enumerate(names)}
    parent = _anny_parents(model)
    with torch.no_grad():
        rest = model(BodyParams(
            torch.zeros(1, 3, dtype=torch.float64), torch.zeros(1, model.num_joints, 3, dtype=torch.float64),
            torch.zeros(1, 3, dtype=torch.float64), shape[:1].contiguous(), model=model.name,
        ))  # fmt: skip
    heads = rest.joints[0].numpy()  # (J+1, 3) rest bone heads of this person

    M = skeleton.axes
    world_r, world_p = forward_kinematics(clip)
    A = M @ world_r @ M.T  # source world rotations in Anny axes
    src_rest = rest_positions(clip) @ M.T

    # Rest alignment per chain, carried down from the nearest mapped ancestor.
    owner: dict[int, int] = {}  # Anny bone -> index of the chain that starts at it
    for k, m in enumerate(skeleton.bones):
        for b in m.bones:
            if b not in idx:
                raise ValueError(f"skeleton map names an unknown Anny bone {b!r}")
        for s_name in (m.source, m.source_child):
            if s_name == END_SITE and clip.index(m.source) not in clip.end_sites:
                raise BvhError(f"the clip's joint {m.source!r} has no End Site (needed to align {m.bones[0]})")
            if s_name is not None and s_name != END_SITE and s_name not in clip.names:
                raise BvhError(f"the clip lacks the joint {s_name!r} that drives {m.bones[0]}")
        owner[idx[m.bones[0]]] = k
    Q: dict[int, np.ndarray] = {0: np.eye(3)}  # per Anny bone: its rest alignment
    for j in range(1, len(names)):
        q_parent = Q[parent[j]]
        if j in owner:
            m = skeleton.bones[owner[j]]
            q = q_parent
            if m.source_child is not None and (m.anny_end is not None or m.anny_dir is not None):
                if m.source_child == END_SITE:
                    src_dir = M @ clip.end_sites[clip.index(m.source)]
                else:
                    src_dir = src_rest[clip.index(m.source_child)] - src_rest[clip.index(m.source)]
                anny_dir = np.array(m.anny_dir) if m.anny_dir is not None else heads[idx[m.anny_end]] - heads[j]
                if np.linalg.norm(src_dir) > 1e-9 and np.linalg.norm(anny_dir) > 1e-9:
                    q = _min_rotation(q_parent @ anny_dir, src_dir) @ q_parent
            Q[j] = q
            for b in m.bones[1:]:
                Q[idx[b]] = q
        elif j not in Q:
            Q[j] = q_parent
    if skeleton.own:
        Q = _own_rest_alignment(model, shape[0], clip, M, src_rest, heads, Q)

    # Top-down: world rotation G per bone; local (world-aligned, anny "local-ref") D = G_p^T G.
    G = {0: A[:, clip.index(skeleton.root)]}
    D: dict[int, np.ndarray] = {}  # driven bones only (the others stay at rest: identity)
    for j in range(1, len(names)):
        Gp = G[parent[j]]
        if j in owner:
            m = skeleton.bones[owner[j]]
            target = A[:, clip.index(m.source)] @ Q[j]
            L = np.swapaxes(Gp, -1, -2) @ target
            if m.split and len(m.bones) > 1:
                step = _rotmat_power(L, 1.0 / len(m.bones))
                g = Gp
                for b in m.bones:
                    D[idx[b]] = step
                    g = g @ step
                    G[idx[b]] = g
            else:
                D[j] = L
                G[j] = Gp @ L
                for b in m.bones[1:]:
                    G[idx[b]] = G[j]
        elif j not in G:  # undriven (and not inside a chain, whose bones were set above): at rest
            G[j] = Gp

    if scale is None:
        hip, ankle = (clip.index(n) for n in skeleton.leg)
        src_leg = np.linalg.norm(rest_positions(clip)[ankle] - rest_positions(clip)[hip])
        hip_a, ankle_a = (idx[b.bones[0]] for b in _leg_bones(skeleton, clip))
        anny_leg = np.linalg.norm(heads[ankle_a] - heads[hip_a])
        scale = float(anny_leg / max(src_leg, 1e-9))
    root_p = world_p[:, clip.index(skeleton.root)] @ M.T * scale
    # Anny's root transform maps its rest head h0 to transl: put the head at the source root.
    transl = root_p

    import roma

    rv = torch.zeros(T, len(names) - 1, 3, dtype=torch.float64)
    if D:
        keys = sorted(D)
        rv[:, [k - 1 for k in keys]] = torch.from_numpy(rotmat_to_rotvec(np.stack([D[k] for k in keys], 1)))
    go = torch.from_numpy(rotmat_to_rotvec(G[0]))
    params = BodyParams(
        global_orient=go.float(),
        body_pose=rv.float(),
        transl=torch.from_numpy(transl).float(),
        shape=shape.float().contiguous(),
        model=model.name,
    )
    if ground:
        params.transl[:, 2] -= lowest_point(model, params)
    return Motion(params=params, fps=clip.fps, joint_names=list(model.joint_names), driven=skeleton.driven(model), scale=scale)


def start_at(frames: BodyParams, person: BodyParams) -> BodyParams:
    """A retargeted motion moved to start where ``person`` (batch 1) stands: its root path
    relative to its first frame, begun at the person's root, and its heading relative to the
    first frame, turned to the person's facing (``animate --in-place``, the web app)."""
    from humanfield.geometry.rotations import rotmat_to_rotvec, rotvec_to_rotmat

    R0 = rotvec_to_rotmat(frames.global_orient[:1].double())[0]
    Rp = rotvec_to_rotmat(person.global_orient.double())[0]
    turn = Rp @ R0.T
    R = turn @ rotvec_to_rotmat(frames.global_orient.double())
    t = (frames.transl.double() - frames.transl[:1].double()) @ turn.T + person.transl.double()
    return BodyParams(rotmat_to_rotvec(R).float(), frames.body_pose, t.float(), frames.shape, frames.model)


def lowest_point(model, params: BodyParams, chunk: int = 256, tolerance: float = 0.0) -> float:
    """The lowest skin height (m) over all bodies of ``params`` (no gradient): exact (with
    ``tolerance`` 0), without skinning every frame of a long clip.

    Frames are skinned in the order of a cheap lower bound of their lowest point
    (``model.lowest_bounds``: each bone's rigidly moved vertex hull) until the next bound is
    within ``tolerance`` of the lowest point found.
    """
    T = params.batch_size
    if T <= 4 * chunk or not bool((params.shape == params.shape[:1]).all()):
        return _lowest_skinned(model, params, torch.arange(T), chunk)
    bound = torch.cat([model.lowest_bounds(params[i : i + 16384]) for i in range(0, T, 16384)])
    order = torch.argsort(bound)
    low = math.inf
    for i in range(0, T, chunk):
        if float(bound[order[i]]) >= low - tolerance:
            break
        low = min(low, _lowest_skinned(model, params, order[i : i + chunk], chunk))
    return low


def _lowest_skinned(model, params: BodyParams, frames: torch.Tensor, chunk: int) -> float:
    low = math.inf
    with torch.no_grad():
        for i in range(0, len(frames), chunk):
            sel = frames[i : i + chunk]
            sub = BodyParams(params.global_orient[sel], params.body_pose[sel], params.transl[sel], params.shape[sel], params.model)
            low = min(low, float(model(sub).vertices[..., 2].min()))
    return low


def _leg_bones(skeleton: SkeletonMap, clip: BvhClip) -> tuple[BoneMap, BoneMap]:
    """The chains driven by the skeleton's hip and ankle joints."""
    by_source = {m.source: m for m in skeleton.bones}
    return by_source[skeleton.leg[0]], by_source[skeleton.leg[1]]


def anny_to_bvh(model, params: BodyParams, fps: float = 30.0, joints: list[str] | None = None) -> BvhClip:
    """A BVH clip of Anny's own skeleton (Y up, metres) playing ``params`` (T frames).

    Every bone gets ``Zrotation Yrotation Xrotation`` channels (the root also positions); the
    rotation is the bone's world-aligned local rotation (anny "local-ref"), moved to BVH axes.
    ``joints`` keeps only these bones (and their ancestors); the rest must be at rest.
    Used to test :func:`retarget` against a clip whose true pose is known.
    """
    import roma

    parent = _anny_parents(model)
    names = ["root"] + list(model.joint_names)
    with torch.no_grad():
        rest = model(BodyParams(
            torch.zeros(1, 3, dtype=torch.float64), torch.zeros(1, model.num_joints, 3, dtype=torch.float64),
            torch.zeros(1, 3, dtype=torch.float64), params.shape[:1].double(), model=model.name,
        ))  # fmt: skip
    heads = rest.joints[0].numpy()
    M = Y_UP_TO_ANNY
    heads_bvh = heads @ M  # Anny -> BVH axes: x_bvh = M^T x_anny
    offsets = np.zeros_like(heads_bvh)
    for j in range(len(names)):
        offsets[j] = heads_bvh[j] - (heads_bvh[parent[j]] if parent[j] >= 0 else 0.0)
    R = roma.rotvec_to_rotmat(params.body_pose.double()).numpy()
    R0 = roma.rotvec_to_rotmat(params.global_orient.double()).numpy()
    local = np.concatenate([R0[:, None], R], axis=1)  # (T, J+1, 3, 3) Anny axes
    local = np.einsum("ba,tjbc,cd->tjad", M, local, M)  # to BVH axes: M^T R M
    euler = _rotmat_to_zyx_degrees(local)  # (T, J+1, 3) as Z, Y, X
    pos = params.transl.double().numpy() @ M  # root head at transl
    motion = np.concatenate([pos, euler[:, 0], euler[:, 1:].reshape(len(pos), -1)], axis=1)
    channels = [list(POSITION_CHANNELS) + ["Zrotation", "Yrotation", "Xrotation"]]
    channels += [["Zrotation", "Yrotation", "Xrotation"] for _ in names[1:]]
    offsets[0] = 0.0
    # End Sites on the leaf bones (half their offset further on), so that tools such as
    # Blender give the last bones a length.
    has_child = {p for p in parent if p >= 0}
    ends = {j: offsets[j] * 0.5 for j in range(1, len(names)) if j not in has_child and np.linalg.norm(offsets[j]) > 1e-9}
    return BvhClip(names=names, parents=np.array(parent), offsets=offsets, channels=channels, end_sites=ends,
                   motion=motion, frame_time=1.0 / fps)  # fmt: skip


def rotmat_to_rotvec(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 3) rotation vectors (angle in [0, pi]), numpy float64.

    Through the quaternion, taking for each matrix the best-conditioned of the four ways to
    read it (Shepperd's method) with no Python loop: a million matrices in a fraction of a
    second, for long clips."""
    R = np.asarray(R, dtype=np.float64)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    cand = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    k = np.argmax(cand, -1)
    s = 0.5 / np.sqrt(np.maximum(np.take_along_axis(cand, k[..., None], -1)[..., 0], 1e-300))
    d21, d02, d10 = R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]
    a01, a02, a12 = R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1]
    big = 0.25 / s  # the chosen component
    q = np.empty(R.shape[:-2] + (4,))  # (w, x, y, z)
    q[..., 0] = np.choose(k, [big, d21 * s, d02 * s, d10 * s])
    q[..., 1] = np.choose(k, [d21 * s, big, a01 * s, a02 * s])
    q[..., 2] = np.choose(k, [d02 * s, a01 * s, big, a12 * s])
    q[..., 3] = np.choose(k, [d10 * s, a02 * s, a12 * s, big])
    q *= np.where(q[..., :1] < 0, -1.0, 1.0)
    v = q[..., 1:]
    n = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(n, q[..., 0])
    scale = np.where(n > 1e-12, angle / np.maximum(n, 1e-300), 2.0)  # small angles: 2 v
    return v * scale[..., None]


def euler_to_matrix(order: str, degrees: np.ndarray) -> np.ndarray:
    """(..., 3) angles in degrees -> (..., 3, 3) rotations R = R_a R_b R_c for ``order`` = "abc"
    (any of the six Tait-Bryan orders, e.g. "ZXY"): BVH's convention, channels composed in the
    order listed. Float64, numpy."""
    degrees = np.asarray(degrees, dtype=np.float64)
    R = np.broadcast_to(np.eye(3), degrees.shape[:-1] + (3, 3)).copy()
    for k, axis in enumerate(order):
        R = R @ _axis_rotation(axis, degrees[..., k])
    return R


def matrix_to_euler(R: np.ndarray, order: str) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 3) angles in degrees with R = R_a R_b R_c (``order`` =
    "abc"); the inverse of :func:`euler_to_matrix` (middle angle in [-90, 90])."""
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, dtype=np.float64)
    flat = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_euler(order.upper(), degrees=True)  # intrinsic: R_a R_b R_c
    return flat.reshape(R.shape[:-2] + (3,))


def _rotmat_to_zyx_degrees(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 3) angles (z, y, x) in degrees with R = Rz Ry Rx."""
    y = np.arcsin(np.clip(-R[..., 2, 0], -1.0, 1.0))
    z = np.arctan2(R[..., 1, 0], R[..., 0, 0])
    x = np.arctan2(R[..., 2, 1], R[..., 2, 2])
    return np.degrees(np.stack([z, y, x], axis=-1))


def mirror_params(params: BodyParams, joint_names: list[str]) -> BodyParams:
    """Left-right mirror image of poses (reflection x -> -x): rotation vectors (x, y, z) become
    (x, -y, -z), .L and .R bones swap, the translation's x flips. Exact for Anny's symmetric
    skeleton; differentiable."""
    perm = [joint_names.index(_swap_side(n)) if _swap_side(n) in joint_names else i for i, n in enumerate(joint_names)]
    sign = params.body_pose.new_tensor([1.0, -1.0, -1.0])
    return BodyParams(
        params.global_orient * sign,
        params.body_pose[:, perm] * sign,
        params.transl * params.transl.new_tensor([-1.0, 1.0, 1.0]),
        params.shape,
        params.model,
    )


def _swap_side(name: str) -> str:
    if name.endswith(".L"):
        return name[:-2] + ".R"
    if name.endswith(".R"):
        return name[:-2] + ".L"
    return name


def preview_strip(model, params: BodyParams, frames: list[int] | int = 6, size: int = 256, yaw: float = 30.0) -> np.ndarray:
    """(H, W, 3) uint8 picture of a few frames side by side (shaded normals, each frame framed
    on its own from ``yaw`` degrees).

    ``frames``: frame indices, or a count spread evenly over the clip.
    """
    from humanfield.fields import MeshField
    from humanfield.render.images import picture, strip
    from humanfield.render.trace import render
    from humanfield.render.views import view_cameras

    T = params.batch_size
    if isinstance(frames, int):
        frames = sorted({int(round(x)) for x in np.linspace(0, T - 1, max(1, min(frames, T)))})
    for f in frames:
        if not 0 <= f < T:
            raise ValueError(f"frame {f} is outside the clip (0-{T - 1})")
    pics = []
    with torch.no_grad():
        out = model(params[frames[0] : frames[0] + 1] if len(frames) == 1 else BodyParams.cat([params[f] for f in frames]))
        for k in range(len(frames)):
            field = MeshField(out.vertices[k], out.faces)
            cam = view_cameras(field, [yaw], width=size)
            res = render(field, cam)
            pics.append(picture(res, "normal", 0))
    return strip(pics)


MOTION_FORMAT = "humanfield.motion/1"


def save_motion(motion: Motion, path: str | pathlib.Path) -> None:
    """Write a motion as .npz: the ``BodyParams`` fields per frame (float32), ``fps``,
    ``joint_names``, ``shape_names``-free ``driven`` list and the format tag."""
    p = motion.params
    with open(path, "wb") as fh:
        np.savez_compressed(
            fh,
            format=np.array(MOTION_FORMAT),
            model=np.array(p.model),
            global_orient=p.global_orient.detach().numpy().astype(np.float32),
            body_pose=p.body_pose.detach().numpy().astype(np.float32),
            transl=p.transl.detach().numpy().astype(np.float32),
            shape=p.shape.detach().numpy().astype(np.float32),
            fps=np.array(motion.fps),
            joint_names=np.array(motion.joint_names),
            driven=np.array(motion.driven),
            scale=np.array(motion.scale),
        )


def load_motion(path: str | pathlib.Path, model=None) -> Motion:
    """Read :func:`save_motion`'s file; with ``model``, check its joints match. Raises
    ``ValueError`` on a file that is not such a motion."""
    path = pathlib.Path(path)
    if not path.exists():
        raise ValueError(f"{path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: not an .npz file ({exc})") from None
    for k in ("global_orient", "body_pose", "transl", "shape", "fps", "joint_names"):
        if k not in data:
            raise ValueError(f"{path}: lacks {k!r} (not a humanfield motion file)")
    names = [str(n) for n in data["joint_names"]]
    if model is not None and names != list(model.joint_names):
        raise ValueError(f"{path}: its {len(names)} joints are not {model.name}'s {model.num_joints}")
    params = BodyParams(*(torch.from_numpy(np.asarray(data[k], np.float32)) for k in ("global_orient", "body_pose", "transl", "shape")),
                        model=str(data.get("model", "anny")))  # fmt: skip
    return Motion(params=params, fps=float(data["fps"]), joint_names=names,
                  driven=[str(n) for n in data.get("driven", [])], scale=float(data.get("scale", 1.0)))  # fmt: skip
