"""Motion capture onto Anny: retargeting a clip of any humanoid rig, and Anny's own BVH.

* The BVH data, parser, writer and forward kinematics live in :mod:`humanfield.data.bvh` and
  are re-exported here (``mocap.parse_bvh``, ``mocap.forward_kinematics``...).
* :func:`retarget` turns a clip into Anny ``BodyParams`` per frame: each mapped Anny bone (or
  chain of bones) takes the world rotation of its source joint, composed with a fixed rest
  alignment that turns Anny's rest bone direction onto the source skeleton's rest bone direction
  (carried down the chain, so a limb's twist follows its parent's). Anny's bone directions then
  follow the clip's exactly wherever the source bone has a length; rotations are handled as
  matrices throughout (BVH Euler angles wrap at +-180 deg). Joints the clip lacks (fingers,
  toes, eyes, the twist bones) stay at rest, inside every joint limit. Which source joint drives
  which Anny bone comes from :mod:`humanfield.data.rigs` (any convention, or the tree's shape).

Frames: BVH files of the CMU kind are Y up with the person facing +Z; Anny is Z up facing -Y.
:data:`Y_UP_TO_ANNY` maps one to the other (a right-handed rotation, +90 deg about X).
"""

from __future__ import annotations

import dataclasses
import math
import pathlib

import numpy as np
import torch

from humanfield.body.params import BodyParams
from humanfield.data import rigs
from humanfield.data.bvh import (  # noqa: F401 (re-exported: mocap is where callers look)
    BvhError,
    ROTATION_CHANNELS,
    POSITION_CHANNELS,
    Y_UP_TO_ANNY,
    CMU_UNIT_M,
    BvhClip,
    parse_bvh,
    format_bvh,
    _axis_rotation,
    local_transforms,
    forward_kinematics,
    rest_positions,
    BoneMap,
    END_SITE,
    SkeletonMap,
    anny_skeleton_map,
    _anny_parents,
    _min_rotation,
    rotmat_to_rotvec,
    euler_to_matrix,
    matrix_to_euler,
)


# --------------------------------------------------------------------------- retargeting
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


CMU_SKELETON = SkeletonMap(root=CMU_ROOT, bones=CMU_MAP, leg=("LeftUpLeg", "LeftFoot"))


def detect_skeleton(clip: BvhClip, model) -> SkeletonMap:
    """The map for a clip's skeleton: Anny's own bone names drive themselves; any other humanoid
    (CMU, Mixamo, Rokoko, Unreal, Rigify, SMPL, Biped, or names that say nothing) is recognised
    by :func:`humanfield.data.rigs.identify`. Raises :class:`BvhError` for a non-humanoid."""
    if {"root", *model.joint_names} <= set(clip.names):
        return anny_skeleton_map(model)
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


def _threads(fn, items) -> list:
    """``[fn(x) for x in items]`` on as many threads as torch uses (numpy releases the GIL in
    its array loops: a long clip's per-bone work runs on every core)."""
    items = list(items)
    n = max(1, torch.get_num_threads())
    if n == 1 or len(items) < 2:
        return [fn(x) for x in items]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(n) as pool:
        return list(pool.map(fn, items))


def _parallel_fk(clip: BvhClip) -> tuple[np.ndarray, np.ndarray]:
    """The clip's world rotations (J, T, 3, 3) and positions (J, T, 3), frame chunks on threads."""
    from humanfield.data.bvh import _world_joint_major

    T = clip.num_frames
    n = max(1, torch.get_num_threads())
    if T < 4096 or n == 1:
        return _world_joint_major(clip)
    cuts = np.linspace(0, T, n + 1).astype(int)
    parts = _threads(lambda k: _world_joint_major(dataclasses.replace(clip, motion=clip.motion[cuts[k] : cuts[k + 1]])), range(n))
    return np.concatenate([p[0] for p in parts], 1), np.concatenate([p[1] for p in parts], 1)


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
    world_r, world_p = _parallel_fk(clip)  # (J, T, ...)
    A_cache: dict[int, np.ndarray] = {}

    def A(j: int) -> np.ndarray:  # source joint j's world rotations in Anny axes, (T, 3, 3)
        if j not in A_cache:
            A_cache[j] = M @ world_r[j] @ M.T
        return A_cache[j]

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
    G = {0: A(clip.index(skeleton.root))}
    D: dict[int, np.ndarray] = {}  # driven bones only (the others stay at rest: identity)
    for j in range(1, len(names)):
        Gp = G[parent[j]]
        if j in owner:
            m = skeleton.bones[owner[j]]
            target = A(clip.index(m.source)) @ Q[j]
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
                G[j] = target  # = Gp @ L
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
    root_p = world_p[clip.index(skeleton.root)] @ M.T * scale
    # Anny's root transform maps its rest head h0 to transl: put the head at the source root.
    transl = root_p

    rv = torch.zeros(T, len(names) - 1, 3, dtype=torch.float64)
    if D:
        keys = sorted(D)
        out = np.empty((T, len(names) - 1, 3))
        out[:] = 0.0
        def convert(k):  # bone by bone: contiguous (T, 3, 3) blocks, no stacked copy
            out[:, k - 1] = rotmat_to_rotvec(D[k])

        _threads(convert, keys)
        rv = torch.from_numpy(out)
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
    # In chunks, on as many threads as torch uses (numpy's products release the GIL); the first
    # chunk alone, as it builds the person's hulls.
    # A first answer from a few frames caps what matters: bones that stay above it need no hull.
    some = torch.linspace(0, T - 1, chunk // 4).long()
    cap = _lowest_skinned(model, params, some, chunk)
    starts = list(range(0, T, 16384))
    parts = [model.lowest_bounds(params[: starts[1] if len(starts) > 1 else T], cutoff=cap)]
    parts += _threads(lambda i: model.lowest_bounds(params[i : i + 16384], cutoff=cap), starts[1:])
    bound = torch.cat(parts)
    order = torch.argsort(bound)
    low = cap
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
