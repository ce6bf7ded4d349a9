"""The same motion on another rig: renamed joints, other units, other Euler orders, another
rest pose. Used to check that :mod:`humanfield.data.rigs` imports every variant to the same body
pose, and useful on its own to convert a BVH (``mocap export`` writes Anny's skeleton).

Every function returns a new :class:`~humanfield.data.mocap.BvhClip` whose joints have the same
world positions as the input's in every frame (up to the unit change of :func:`rescale`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from humanfield.data.bvh import BvhClip, _min_rotation, euler_to_matrix, local_transforms, matrix_to_euler, rest_positions


def rename(clip: BvhClip, names: dict[str, str]) -> BvhClip:
    """Joints renamed by ``names`` (joints it lacks keep their names)."""
    return dataclasses.replace(clip, names=[names.get(n, n) for n in clip.names])


def rescale(clip: BvhClip, factor: float) -> BvhClip:
    """Lengths (offsets, End Sites, position channels) times ``factor`` (e.g. metres -> cm)."""
    motion = clip.motion.copy()
    for sl, ch in zip(clip.channel_slices(), clip.channels):
        for k, name in enumerate(ch):
            if name.endswith("position"):
                motion[:, sl.start + k] *= factor
    return dataclasses.replace(clip, offsets=clip.offsets * factor, end_sites={j: e * factor for j, e in clip.end_sites.items()},
                               motion=motion)  # fmt: skip


def _with_rotations(clip: BvhClip, rot: np.ndarray, order: str | None = None) -> BvhClip:
    """The clip with local rotations ``rot`` (T, J, 3, 3) written as Euler channels (each
    joint's own order, or ``order``); position channels kept, every joint given rotations."""
    T = clip.num_frames
    channels, columns = [], []
    for j, (sl, ch) in enumerate(zip(clip.channel_slices(), clip.channels)):
        pos = [c for c in ch if c.endswith("position")]
        own = "".join(c[0] for c in ch if c.endswith("rotation"))
        o = order or (own if len(own) == 3 else "ZYX")
        channels.append(pos + [f"{a}rotation" for a in o])
        vals = [clip.motion[:, sl.start + ch.index(c)] for c in pos]
        eul = matrix_to_euler(rot[:, j], o)
        columns.append(np.stack(vals + [eul[:, 0], eul[:, 1], eul[:, 2]], 1) if vals else eul)
    return dataclasses.replace(clip, channels=channels, motion=np.concatenate(columns, 1).reshape(T, -1))


def reorder(clip: BvhClip, order: str) -> BvhClip:
    """Every joint's rotation channels in Euler ``order`` (e.g. "XYZ"), the rotations kept."""
    rot, _ = local_transforms(clip)
    return _with_rotations(clip, rot, order)


def rerest(clip: BvhClip, B: dict[int, np.ndarray]) -> BvhClip:
    """A new rest pose, the motion compensated so that world positions do not change.

    ``B``: joint index -> (3, 3) rotation of that joint's rest frame (identity where absent).
    Offsets of a joint's children turn with its B (o' = B o), and its local rotation becomes
    B_parent R B^T, so that every world rotation times offset is unchanged.
    """
    J = len(clip.names)
    Bs = np.stack([B.get(j, np.eye(3)) for j in range(J)])
    offsets = clip.offsets.copy()
    for j, p in enumerate(clip.parents):
        if p >= 0:
            offsets[j] = Bs[p] @ clip.offsets[j]
    ends = {j: Bs[j] @ e for j, e in clip.end_sites.items()}
    rot, _ = local_transforms(clip)
    Bp = np.stack([Bs[p] if p >= 0 else np.eye(3) for p in clip.parents])
    new = np.einsum("jab,tjbc,jdc->tjad", Bp, rot, Bs)
    # Position channels are in the parent's frame: turn them with the parent's B.
    motion = clip.motion.copy()
    for j, (sl, ch) in enumerate(zip(clip.channel_slices(), clip.channels)):
        idx = [sl.start + ch.index(f"{a}position") for a in "XYZ" if f"{a}position" in ch]
        if len(idx) == 3:
            motion[:, idx] = motion[:, idx] @ Bp[j].T
    out = dataclasses.replace(clip, offsets=offsets, end_sites=ends, motion=motion)
    return _with_rotations(out, new)


def subtree(clip: BvhClip, j: int) -> list[int]:
    """j and its descendants."""
    out = {j}
    for k in range(j + 1, len(clip.names)):
        if int(clip.parents[k]) in out:
            out.add(k)
    return sorted(out)


def arms_rest(clip: BvhClip, upperarm: dict[str, str], forearm: dict[str, str], down_degrees: float,
              up=(0.0, 1.0, 0.0)) -> BvhClip:  # fmt: skip
    """Re-rest the arms so that each upper arm points sideways, ``down_degrees`` below the
    horizontal (0: T-pose, 45: A-pose); the motion is compensated (:func:`rerest`).

    upperarm, forearm: side ("L"/"R") -> joint name. up: the file's up axis.
    """
    up = np.asarray(up, dtype=np.float64)
    P = rest_positions(clip)
    B = {}
    for s in upperarm:
        a, f = clip.index(upperarm[s]), clip.index(forearm[s])
        d = P[f] - P[a]
        side = d - (d @ up) * up
        side /= np.linalg.norm(side)
        t = np.radians(down_degrees)
        target = np.cos(t) * side - np.sin(t) * up
        R = _min_rotation(d, target)
        for k in subtree(clip, a):
            B[k] = R
    return rerest(clip, B)


def euler_rotations(clip: BvhClip) -> np.ndarray:
    """(T, J, 3, 3) local rotations (a re-export of the channels, for checks)."""
    rot = np.broadcast_to(np.eye(3), (clip.num_frames, len(clip.names), 3, 3)).copy()
    for j, (sl, ch) in enumerate(zip(clip.channel_slices(), clip.channels)):
        rc = [c for c in ch if c.endswith("rotation")]
        if rc:
            rot[:, j] = euler_to_matrix("".join(c[0] for c in rc), clip.motion[:, [sl.start + ch.index(c) for c in rc]])
    return rot


# The CMU/cgspeed joints written as each convention names them. The CMU skeleton's extra links
# (LHipJoint, LowerBack, Neck1, the finger bases) get names of that convention's style that say
# nothing about a role, as a rig with such links would.
def _table(centre: dict[str, str], sided: dict[str, str], left: str, right: str) -> dict[str, str]:
    out = dict(centre)
    for cmu, word in sided.items():
        for side, fmt in (("Left", left), ("Right", right)):
            name = cmu.replace("Left", side).replace("LHip", side[0] + "Hip").replace("LThumb", side[0] + "Thumb")
            out[name] = fmt.format(word)
    return out


_SIDED_CMU = ("LHipJoint", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase", "LeftShoulder", "LeftArm", "LeftForeArm",
              "LeftHand", "LeftFingerBase", "LeftHandIndex1", "LThumb")  # fmt: skip


def _conv(centre: list[str], sided: list[str], left: str, right: str) -> dict[str, str]:
    return _table(dict(zip(("Hips", "LowerBack", "Spine", "Spine1", "Neck", "Neck1", "Head"), centre)),
                  dict(zip(_SIDED_CMU, sided)), left, right)  # fmt: skip


CMU_RENAMES: dict[str, dict[str, str]] = {
    "mixamo": _conv(
        ["mixamorig:Hips", "mixamorig:Spine", "mixamorig:Spine1", "mixamorig:Spine2", "mixamorig:Neck", "mixamorig:Neck1", "mixamorig:Head"],
        ["HipRoot", "UpLeg", "Leg", "Foot", "ToeBase", "Shoulder", "Arm", "ForeArm", "Hand", "HandMiddle1", "HandIndex1", "HandThumb1"],
        "mixamorig:Left{}", "mixamorig:Right{}"),
    "mixamo-bare": _conv(
        ["Hips", "Spine", "Spine1", "Spine2", "Neck", "Neck1", "Head"],
        ["HipRoot", "UpLeg", "Leg", "Foot", "ToeBase", "Shoulder", "Arm", "ForeArm", "Hand", "HandMiddle1", "HandIndex1", "HandThumb1"],
        "Left{}", "Right{}"),
    "rokoko": _conv(
        ["Hips", "Spine1", "Spine2", "Spine3", "Neck", "Neck2", "Head"],
        ["Pelvis", "Thigh", "Shin", "Foot", "Toe", "Shoulder", "Arm", "ForeArm", "Hand", "FingerBase", "IndexProximal", "ThumbProximal"],
        "Left{}", "Right{}"),
    "unreal": _conv(
        ["pelvis", "spine_01", "spine_02", "spine_03", "neck_01", "neck_02", "head"],
        ["thigh_root", "thigh", "calf", "foot", "ball", "clavicle", "upperarm", "lowerarm", "hand", "middle_metacarpal", "index_01", "thumb_01"],
        "{}_l", "{}_r"),
    "rigify": _conv(
        ["DEF-spine", "DEF-spine.001", "DEF-spine.002", "DEF-spine.003", "DEF-spine.004", "DEF-spine.005", "DEF-spine.006"],
        ["pelvis", "thigh", "shin", "foot", "toe", "shoulder", "upper_arm", "forearm", "hand", "palm.02", "f_index.01", "thumb.01"],
        "DEF-{}.L", "DEF-{}.R"),
    "smpl": _conv(
        ["Pelvis", "Spine1", "Spine2", "Spine3", "Neck", "Neck2", "Head"],
        ["Pelvis", "Hip", "Knee", "Ankle", "Foot", "Collar", "Shoulder", "Elbow", "Wrist", "Hand", "Index1", "Thumb1"],
        "L_{}", "R_{}"),
    "smpl-lower": _conv(
        ["pelvis", "spine1", "spine2", "spine3", "neck", "neck2", "head"],
        ["pelvis", "hip", "knee", "ankle", "foot", "collar", "shoulder", "elbow", "wrist", "hand", "index1", "thumb1"],
        "left_{}", "right_{}"),
    "biped": _conv(
        ["Bip01 Pelvis", "Bip01 Spine", "Bip01 Spine1", "Bip01 Spine2", "Bip01 Neck", "Bip01 Neck1", "Bip01 Head"],
        ["ThighRoot", "Thigh", "Calf", "Foot", "Toe0", "Clavicle", "UpperArm", "Forearm", "Hand", "Finger2", "Finger1", "Finger0"],
        "Bip01 L {}", "Bip01 R {}"),
}  # fmt: skip


def anonymous(clip: BvhClip, seed: int = 0) -> BvhClip:
    """Joints renamed ``joint_00``..., in a shuffled numbering (names that say nothing)."""
    perm = np.random.default_rng(seed).permutation(len(clip.names))
    return rename(clip, {n: f"joint_{int(perm[k]):02d}" for k, n in enumerate(clip.names)})


def reaxis(clip: BvhClip, R: np.ndarray) -> BvhClip:
    """The clip in other world axes (x' = R x, e.g. Z up instead of Y up): offsets, End Sites
    and root positions turned by R, every local rotation conjugated (R Q R^T)."""
    R = np.asarray(R, dtype=np.float64)
    rot, _ = local_transforms(clip)
    new = np.einsum("ab,tjbc,dc->tjad", R, rot, R)
    motion = clip.motion.copy()
    for j, (sl, ch) in enumerate(zip(clip.channel_slices(), clip.channels)):
        idx = [sl.start + ch.index(f"{a}position") for a in "XYZ" if f"{a}position" in ch]
        if len(idx) == 3:
            motion[:, idx] = motion[:, idx] @ R.T
    out = dataclasses.replace(clip, offsets=clip.offsets @ R.T, end_sites={j: R @ e for j, e in clip.end_sites.items()}, motion=motion)
    return _with_rotations(out, new)


def _insert(clip: BvhClip, at: int, name: str, parent: int, offset: np.ndarray, reparent: int | None) -> BvhClip:
    """A joint ``name`` inserted at file position ``at`` under ``parent`` with ``offset`` and
    zero rotation channels; ``reparent``: a joint that becomes its child (offset reduced)."""
    names = clip.names[:at] + [name] + clip.names[at:]
    old_to_new = {j: (j if j < at else j + 1) for j in range(len(clip.names))}
    parents = [old_to_new[int(p)] if p >= 0 else -1 for p in clip.parents]
    parents = parents[:at] + [old_to_new[parent]] + parents[at:]
    offsets = np.concatenate([clip.offsets[:at], offset[None], clip.offsets[at:]])
    if reparent is not None:
        parents[old_to_new[reparent]] = at
        offsets[old_to_new[reparent]] = clip.offsets[reparent] - offset
    channels = clip.channels[:at] + [["Zrotation", "Yrotation", "Xrotation"]] + clip.channels[at:]
    cols = sum(len(c) for c in clip.channels[:at])
    motion = np.concatenate([clip.motion[:, :cols], np.zeros((clip.num_frames, 3)), clip.motion[:, cols:]], 1)
    ends = {old_to_new[j]: e for j, e in clip.end_sites.items()}
    return dataclasses.replace(clip, names=names, parents=np.array(parents), offsets=offsets, channels=channels, motion=motion, end_sites=ends)


def split_bone(clip: BvhClip, child: str, name: str, fraction: float = 0.5) -> BvhClip:
    """An extra link in a chain: ``name`` inserted part-way along the bone ending at ``child``
    (a Rigify ``.001`` link, a sixth spine joint), at rest and never rotated; world positions
    unchanged."""
    c = clip.index(child)
    p = int(clip.parents[c])
    return _insert(clip, c, name, p, clip.offsets[c] * fraction, reparent=c)


def add_leaf(clip: BvhClip, joint: str, toward: str, name: str, fraction: float = 0.5) -> BvhClip:
    """A twist-like leaf: ``name`` under ``joint``, part-way towards its child ``toward``
    (Unreal's ``upperarm_twist_01_l``), at rest; world positions of the others unchanged."""
    j, t = clip.index(joint), clip.index(toward)
    return _insert(clip, t + 1 if t + 1 <= len(clip.names) else len(clip.names), name, j, clip.offsets[t] * fraction, reparent=None)
