"""BVH clips: the data (:class:`BvhClip`), parsing and writing, forward kinematics, the
rotation helpers, and the joint maps that drive Anny (:class:`BoneMap`, :class:`SkeletonMap`).

* :func:`parse_bvh` reads any BVH hierarchy (any joint set, any channel order, End Sites) and
  its MOTION block; malformed files raise :class:`BvhError` (a ``ValueError``) with one line
  saying what is wrong and where.
* :func:`forward_kinematics` gives every joint's world rotation and position per frame, in the
  file's own axes and units (BVH convention: a joint's local transform is its OFFSET plus any
  position channels, then its rotation channels composed in the order listed, R = R_1 R_2 R_3).

The retargeting onto Anny is :mod:`humanfield.data.mocap`; recognising a foreign skeleton,
:mod:`humanfield.data.rigs`. (Everything here is re-exported by :mod:`humanfield.data.mocap`.)
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import re

import numpy as np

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


def _local_joint_major(clip: BvhClip) -> tuple[np.ndarray, np.ndarray]:
    """Local rotations (J, T, 3, 3) and translations (J, T, 3), joint-major and contiguous (a
    joint's frames side by side: batched 3x3 products run several times faster than on
    frame-major strided slices)."""
    T, J = clip.num_frames, len(clip.names)
    rot = np.empty((J, T, 3, 3))
    trans = np.empty((J, T, 3))
    for j, sl in enumerate(clip.channel_slices()):
        vals = clip.motion[:, sl]
        trans[j] = clip.offsets[j]
        rc = [c for c, name in enumerate(clip.channels[j]) if name.endswith("rotation")]
        for c, name in enumerate(clip.channels[j]):
            if name.endswith("position"):
                trans[j, :, "XYZ".index(name[0])] += vals[:, c]
        order = "".join(clip.channels[j][c][0] for c in rc)
        if not rc:
            rot[j] = np.eye(3)
        elif order == "ZYX":  # the common order (CMU, Anny's own), in closed form
            z, y, x = (np.radians(vals[:, c]) for c in rc)
            cz, sz, cy, sy, cx, sx = np.cos(z), np.sin(z), np.cos(y), np.sin(y), np.cos(x), np.sin(x)
            R = rot[j]
            R[:, 0, 0], R[:, 0, 1], R[:, 0, 2] = cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx
            R[:, 1, 0], R[:, 1, 1], R[:, 1, 2] = sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx
            R[:, 2, 0], R[:, 2, 1], R[:, 2, 2] = -sy, cy * sx, cy * cx
        else:
            R = _axis_rotation(order[0], vals[:, rc[0]])
            for c in rc[1:]:
                R = R @ _axis_rotation(clip.channels[j][c][0], vals[:, c])
            rot[j] = R
    return rot, trans


def _world_joint_major(clip: BvhClip) -> tuple[np.ndarray, np.ndarray]:
    """World rotations (J, T, 3, 3) and positions (J, T, 3), joint-major (see above)."""
    rot, trans = _local_joint_major(clip)
    world_r = np.empty_like(rot)
    world_p = np.empty_like(trans)
    for j, p in enumerate(clip.parents):
        if p < 0:
            world_r[j] = rot[j]
            world_p[j] = trans[j]
        else:
            np.matmul(world_r[p], rot[j], out=world_r[j])
            Wp, t = world_r[p], trans[j]
            world_p[j] = world_p[p] + Wp[..., 0] * t[:, 0:1] + Wp[..., 1] * t[:, 1:2] + Wp[..., 2] * t[:, 2:3]
    return world_r, world_p


def local_transforms(clip: BvhClip) -> tuple[np.ndarray, np.ndarray]:
    """Per frame and joint, the local rotation (T, J, 3, 3) and translation (T, J, 3)."""
    rot, trans = _local_joint_major(clip)
    return rot.swapaxes(0, 1), trans.swapaxes(0, 1)


def forward_kinematics(clip: BvhClip) -> tuple[np.ndarray, np.ndarray]:
    """World rotations (T, J, 3, 3) and positions (T, J, 3) of every joint, file axes and units.

    Float64, not differentiable (numpy). A joint's position is its parent's position plus the
    parent's world rotation applied to its local translation.
    """
    world_r, world_p = _world_joint_major(clip)
    return world_r.swapaxes(0, 1), world_p.swapaxes(0, 1)


def rest_positions(clip: BvhClip) -> np.ndarray:
    """(J, 3) joint positions with every channel at zero (the skeleton's rest pose)."""
    out = np.zeros((len(clip.names), 3))
    for j, p in enumerate(clip.parents):
        out[j] = clip.offsets[j] + (out[p] if p >= 0 else 0.0)
    return out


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
