"""Motion clips from the files tools write: BVH, glTF/GLB animations, FBX.

Every reader returns a :class:`~humanfield.data.mocap.BvhClip`, so that one importer
(:func:`~humanfield.data.mocap.retarget` with :mod:`humanfield.data.rigs`) serves them all:

* **glTF/GLB** (pygltflib parses the file; the accessors are decoded here): the skeleton is the
  skin's joints (else the animated nodes and their ancestors), its rest pose the skin's bind
  pose (the inverse bind matrices; else the nodes' own transforms), the first animation sampled
  at its keyframe rate (linear and step interpolation, quaternions normalised-lerped).
* **FBX** (the ufbx loader): the bone nodes, the rest pose from the skin clusters' bind matrices
  or the file's bind pose, else the first frame; the first animation stack sampled at the
  file's frame rate.

The conversion (:func:`clip_from_world`) keeps the world positions of every joint exactly: a
joint's BVH offset is its rest position minus its parent's, and its BVH rotation the world
rotation relative to its rest frame, so a rig whose rest frames are turned (Blender's bones,
glTF's Y-along-the-bone joints) reads like any BVH.
"""

from __future__ import annotations

import pathlib

import numpy as np

from humanfield.data.bvh import BvhClip, BvhError, matrix_to_euler, parse_bvh

FORMATS = (".bvh", ".glb", ".gltf", ".fbx")


def read_motion(path: str | pathlib.Path) -> BvhClip:
    """A motion clip from a .bvh, .glb, .gltf or .fbx file (module doc). Raises
    :class:`~humanfield.data.mocap.BvhError` (one line) for a file that holds no animated
    skeleton or is of another kind."""
    path = pathlib.Path(path)
    ext = path.suffix.lower()
    if not path.exists():
        raise BvhError(f"{path}: no such file")
    if ext == ".bvh":
        return parse_bvh(path)
    if ext in (".glb", ".gltf"):
        return read_gltf_motion(path)
    if ext == ".fbx":
        return read_fbx_motion(path)
    raise BvhError(f"{path}: a motion clip must be {', '.join(FORMATS)} (got {ext or 'no extension'})")


def _orthonormal(M: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> the nearest rotations (drops scale and shear; polar decomposition)."""
    U, _, Vt = np.linalg.svd(M)
    R = U @ Vt
    bad = np.linalg.det(R) < 0
    if np.any(bad):
        U = U.copy()
        U[bad, :, -1] *= -1
        R = U @ Vt
    return R


def clip_from_world(names: list[str], parents: list[int], rest_R: np.ndarray, rest_p: np.ndarray,
                    world_R: np.ndarray, world_p: np.ndarray, frame_time: float, rest_source: str = "") -> BvhClip:  # fmt: skip
    """A BVH clip with the given joints' world motion.

    names, parents: J joints, parents first (-1 the root). rest_R, rest_p: (J, 3, 3), (J, 3)
    the rest pose's world rotations and positions. world_R, world_p: (T, J, 3, 3), (T, J, 3)
    per frame. The clip's offsets are rest_p[j] - rest_p[parent], its rotations
    (world_R rest_R^T) relative to the parent's, written as ZYX Euler channels; joints whose
    distance to their parent changes get position channels (the root always).
    """
    T, J = world_R.shape[:2]
    A = world_R @ np.swapaxes(rest_R, -1, -2)[None]  # (T, J, 3, 3) rotation away from rest
    offsets = np.zeros((J, 3))
    for j, p in enumerate(parents):
        offsets[j] = rest_p[j] - (rest_p[p] if p >= 0 else 0.0)
    offsets[[j for j, p in enumerate(parents) if p < 0]] = 0.0
    cols, channels = [], []
    extent = float(np.linalg.norm(rest_p.max(0) - rest_p.min(0))) or 1.0
    for j, p in enumerate(parents):
        if p < 0:
            local, pos = A[:, j], world_p[:, j]
        else:
            local = np.swapaxes(A[:, p], -1, -2) @ A[:, j]
            d = np.einsum("tba,tb->ta", A[:, p], world_p[:, j] - world_p[:, p]) - offsets[j]
            pos = d if np.abs(d).max() > 1e-5 * extent else None  # BVH: translation = offset + channels
        if pos is not None:
            cols.append(pos)
        cols.append(matrix_to_euler(local, "ZYX"))
        channels.append((["Xposition", "Yposition", "Zposition"] if pos is not None else []) + ["Zrotation", "Yrotation", "Xrotation"])
    return BvhClip(names=list(names), parents=np.asarray(parents, dtype=np.int64), offsets=offsets, channels=channels,
                   end_sites={}, motion=np.concatenate(cols, 1), frame_time=float(frame_time),
                   rest_source=rest_source or "the given rest pose")  # fmt: skip


def _world(parents: list[int], local: np.ndarray, top: np.ndarray | None = None) -> np.ndarray:
    """(..., J, 4, 4) local -> world matrices (``top``: (..., 4, 4) above the roots)."""
    out = np.empty_like(local)
    for j, p in enumerate(parents):
        out[..., j, :, :] = local[..., j, :, :] if p < 0 else out[..., p, :, :] @ local[..., j, :, :]
        if p < 0 and top is not None:
            out[..., j, :, :] = top @ out[..., j, :, :]
    return out


def _trs(t: np.ndarray, q: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(..., 3), (..., 4) xyzw, (..., 3) -> (..., 4, 4)."""
    from scipy.spatial.transform import Rotation

    q = np.asarray(q, dtype=np.float64)
    R = Rotation.from_quat(q.reshape(-1, 4)).as_matrix().reshape(q.shape[:-1] + (3, 3))
    M = np.zeros(q.shape[:-1] + (4, 4))
    M[..., :3, :3] = R * np.asarray(s, dtype=np.float64)[..., None, :]
    M[..., :3, 3] = t
    M[..., 3, 3] = 1.0
    return M


# ------------------------------------------------------------------------ glTF
_COMPONENTS = {5120: np.int8, 5121: np.uint8, 5122: np.int16, 5123: np.uint16, 5125: np.uint32, 5126: np.float32}
_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


def _gltf_buffers(g, path: pathlib.Path) -> list[bytes]:
    import base64

    out = []
    for k, b in enumerate(g.buffers):
        if b.uri is None:
            blob = g.binary_blob()
            if blob is None:
                raise BvhError(f"{path}: buffer {k} has no data")
            out.append(bytes(blob))
        elif b.uri.startswith("data:"):
            out.append(base64.b64decode(b.uri.split(",", 1)[1]))
        else:
            f = path.parent / b.uri
            if not f.exists():
                raise BvhError(f"{path}: its buffer file {b.uri} is missing")
            out.append(f.read_bytes())
    return out


def _accessor(g, buffers: list[bytes], k: int, path: pathlib.Path) -> np.ndarray:
    a = g.accessors[k]
    if a.sparse is not None or a.bufferView is None:
        raise BvhError(f"{path}: accessor {k} is sparse or empty (not supported)")
    v = g.bufferViews[a.bufferView]
    dt = np.dtype(_COMPONENTS[a.componentType])
    w = _WIDTH[a.type]
    stride = v.byteStride or dt.itemsize * w
    start = (v.byteOffset or 0) + (a.byteOffset or 0)
    raw = np.frombuffer(buffers[v.buffer], dtype=np.uint8, count=stride * (a.count - 1) + dt.itemsize * w, offset=start)
    rows = np.lib.stride_tricks.as_strided(raw, shape=(a.count, dt.itemsize * w), strides=(stride, 1))
    out = np.ascontiguousarray(rows).view(dt).reshape(a.count, w).astype(np.float64)
    if a.normalized and dt.kind in "iu":
        out = np.maximum(out / np.iinfo(dt).max, -1.0)
    return out


def _sample(times: np.ndarray, values: np.ndarray, at: np.ndarray, interpolation: str, quaternion: bool) -> np.ndarray:
    """A glTF sampler's values at times ``at`` (clamped at the ends)."""
    if interpolation == "CUBICSPLINE":  # (in-tangent, value, out-tangent) per key: the values
        values = values[1::3]
    k = np.clip(np.searchsorted(times, at, side="right") - 1, 0, len(times) - 1)
    if interpolation == "STEP" or len(times) == 1:
        return values[k]
    k1 = np.minimum(k + 1, len(times) - 1)
    span = np.where(k1 > k, times[k1] - times[k], 1.0)
    u = np.clip((at - times[k]) / span, 0.0, 1.0)[:, None]
    a, b = values[k], values[k1]
    if quaternion:
        b = np.where(((a * b).sum(1) < 0)[:, None], -b, b)
        q = (1 - u) * a + u * b
        return q / np.linalg.norm(q, axis=1, keepdims=True)
    return (1 - u) * a + u * b


def read_gltf_motion(path: str | pathlib.Path, animation: int = 0) -> BvhClip:
    """The skeleton and first animation of a .glb/.gltf file as a BVH clip (module doc)."""
    import pygltflib

    path = pathlib.Path(path)
    try:
        g = pygltflib.GLTF2().load(str(path))
    except Exception as exc:  # pygltflib raises many kinds on a damaged file
        raise BvhError(f"{path}: not a readable glTF file ({type(exc).__name__})") from None
    if g is None or not g.nodes:
        raise BvhError(f"{path}: not a glTF file with nodes")
    if not g.animations:
        raise BvhError(f"{path}: the file has no animation (a motion clip needs one)")
    buffers = _gltf_buffers(g, path)
    anim = g.animations[animation]
    N = len(g.nodes)
    node_parent = [-1] * N
    for i, n in enumerate(g.nodes):
        for c in n.children or []:
            node_parent[c] = i
    animated = {ch.target.node for ch in anim.channels if ch.target.node is not None and ch.target.path in ("rotation", "translation")}
    if g.skins:
        skin = max(g.skins, key=lambda s: len(set(s.joints) & animated))
        joints = list(skin.joints)
    else:
        skin = None
        joints = sorted(animated)
    if not animated & set(joints):
        raise BvhError(f"{path}: its animation moves no skeleton joint")
    # Parents first: order the joints by depth.
    depth = lambda i: 0 if node_parent[i] < 0 else 1 + depth(node_parent[i])  # noqa: E731
    joints = sorted(set(joints), key=lambda i: (depth(i), i))
    pos_of = {n: k for k, n in enumerate(joints)}
    parents = []
    for n in joints:
        p = node_parent[n]
        while p >= 0 and p not in pos_of:
            p = node_parent[p]
        parents.append(pos_of.get(p, -1))

    # Default local transforms of every node, then the sampled animation.
    def default(i):
        n = g.nodes[i]
        if n.matrix is not None:
            return np.asarray(n.matrix, dtype=np.float64).reshape(4, 4).T
        return _trs(np.asarray(n.translation or [0, 0, 0]), np.asarray(n.rotation or [0, 0, 0, 1]), np.asarray(n.scale or [1, 1, 1]))

    samplers = anim.samplers
    keys = [_accessor(g, buffers, s.input, path)[:, 0] for s in samplers]
    longest = max(keys, key=len)
    duration = float(max(k.max() for k in keys) - min(k.min() for k in keys))
    t0 = float(min(k.min() for k in keys))
    n_frames = len(longest)
    fps = (n_frames - 1) / duration if duration > 0 and n_frames > 1 else 30.0
    at = t0 + np.arange(n_frames) / fps if n_frames > 1 else np.array([t0])
    T = len(at)
    trs = {}
    for i in range(N):
        n = g.nodes[i]
        t = np.asarray(n.translation or [0.0, 0.0, 0.0], dtype=np.float64)
        q = np.asarray(n.rotation or [0.0, 0.0, 0.0, 1.0], dtype=np.float64)
        s = np.asarray(n.scale or [1.0, 1.0, 1.0], dtype=np.float64)
        trs[i] = [np.broadcast_to(t, (T, 3)), np.broadcast_to(q, (T, 4)), np.broadcast_to(s, (T, 3))]
    moved = set()
    for ch in anim.channels:
        i, what = ch.target.node, ch.target.path
        if i is None or what not in ("translation", "rotation", "scale"):
            continue
        s = samplers[ch.sampler]
        vals = _accessor(g, buffers, s.output, path)
        k = ("translation", "rotation", "scale").index(what)
        trs[i][k] = _sample(keys[ch.sampler], vals, at, s.interpolation or "LINEAR", what == "rotation")
        moved.add(i)

    def local_at(i):
        if i not in moved and g.nodes[i].matrix is not None:
            return np.broadcast_to(default(i), (T, 4, 4))
        return _trs(*trs[i])

    # Above the skeleton's roots: the (possibly animated) chain of ancestor nodes.
    def above(i):
        M = np.broadcast_to(np.eye(4), (T, 4, 4))
        p = node_parent[i]
        chain = []
        while p >= 0:
            chain.append(p)
            p = node_parent[p]
        for a in reversed(chain):
            M = M @ local_at(a)
        return M

    local = np.stack([local_at(n) for n in joints], 1)  # (T, J, 4, 4)
    world = np.empty_like(local)
    for j, p in enumerate(parents):
        world[:, j] = (above(joints[j]) @ local[:, j]) if p < 0 else world[:, p] @ local[:, j]
    rest, source = None, "the nodes' own transforms (the file has no bind pose)"
    if skin is not None and skin.inverseBindMatrices is not None:
        ibm = _accessor(g, buffers, skin.inverseBindMatrices, path).reshape(-1, 4, 4).transpose(0, 2, 1)
        bind = np.linalg.inv(ibm)[[skin.joints.index(n) for n in joints]]
        # The bind pose is in the skinned mesh's space; take it when it matches the nodes' scale.
        if _same_scale(bind[:, :3, 3], world[0, :, :3, 3], parents):
            rest, source = bind, "the skin's bind pose"
    if rest is None:
        dloc = np.stack([default(n) for n in joints])
        rest = np.empty_like(dloc)
        for j, p in enumerate(parents):
            rest[j] = (above(joints[j])[0] @ dloc[j]) if p < 0 else rest[p] @ dloc[j]
    names = [g.nodes[n].name or f"node_{n}" for n in joints]
    clip = clip_from_world(names, parents, _orthonormal(rest[:, :3, :3]), rest[:, :3, 3], _orthonormal(world[..., :3, :3]),
                           world[..., :3, 3], 1.0 / fps, source)  # fmt: skip
    return _faced(clip)


def _same_scale(a: np.ndarray, b: np.ndarray, parents: list[int]) -> bool:
    """Whether two poses of one skeleton have the same bone lengths (to 2 %)."""
    la = np.array([np.linalg.norm(a[j] - a[p]) for j, p in enumerate(parents) if p >= 0])
    lb = np.array([np.linalg.norm(b[j] - b[p]) for j, p in enumerate(parents) if p >= 0])
    ok = lb > 1e-6 * max(lb.max(), 1e-12)
    return bool(ok.any()) and bool(np.all(np.abs(la[ok] - lb[ok]) <= 0.02 * lb[ok] + 1e-9))


# ------------------------------------------------------------------------ FBX
def read_fbx_motion(path: str | pathlib.Path) -> BvhClip:
    """The bone skeleton and first animation stack of an FBX file as a BVH clip (module doc)."""
    path = pathlib.Path(path)
    names, parents, rest, W, fps, source = _fbx_arrays_isolated(path)
    clip = clip_from_world(names, parents, _orthonormal(rest[:, :3, :3]), rest[:, :3, 3], _orthonormal(W[..., :3, :3]),
                           W[..., :3, 3], 1.0 / fps, source)  # fmt: skip
    return _faced(clip)


def _fbx_arrays_isolated(path: pathlib.Path):
    """:func:`_fbx_arrays` in a child process. ufbx 0.0.5's Python objects can crash the
    interpreter when they are freed (seen at random, in a third to most of the runs of one
    command on a skinned FBX), so the file is read in a process that writes the arrays and
    leaves without freeing anything; a crash there becomes a one-line error here."""
    import json
    import subprocess
    import sys
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        out = pathlib.Path(tmp) / "fbx.npz"
        code = "import sys; from humanfield.data.motion_files import _fbx_dump; _fbx_dump(sys.argv[1], sys.argv[2])"
        run = subprocess.run([sys.executable, "-c", code, str(path), str(out)], capture_output=True, text=True)
        if not out.exists():
            said = (run.stderr.strip().splitlines() or [""])[-1]
            if said.startswith("humanfield.data.bvh.BvhError: "):
                raise BvhError(said.split(": ", 1)[1])
            raise BvhError(f"{path}: the FBX reader failed (ufbx, exit status {run.returncode}){': ' + said[:120] if said else ''}")
        with np.load(out, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            return meta["names"], meta["parents"], z["rest"], z["world"], meta["fps"], meta["source"]


def _fbx_dump(path: str, out: str) -> None:
    """The child of :func:`_fbx_arrays_isolated`: read, write, and exit at once (no teardown)."""
    import json
    import os

    try:
        import ufbx
    except ImportError:  # pragma: no cover - a dependency; the message says what to install
        raise BvhError("reading FBX needs the ufbx package: pip install ufbx") from None
    p = pathlib.Path(path)
    try:
        scene = ufbx.load_file(str(p))
    except Exception as exc:
        raise BvhError(f"{p}: not a readable FBX file ({type(exc).__name__}: {str(exc)[:80]})") from None
    names, parents, rest, W, fps, source = _fbx_arrays(scene, p)
    meta = json.dumps({"names": names, "parents": [int(x) for x in parents], "fps": float(fps), "source": source})
    np.savez(out, rest=rest, world=W, meta=np.array(meta))
    os._exit(0)


def _fbx_arrays(scene, path: pathlib.Path):
    """(names, parents, rest (J, 4, 4), world (T, J, 4, 4), fps, rest source) of an FBX scene."""
    nodes = _items(scene.nodes)
    bones = [n for n in nodes if n.bone is not None]
    if not bones:
        raise BvhError(f"{path}: the file has no skeleton (no bone nodes)")
    stacks = _items(scene.anim_stacks)
    if not stacks:
        raise BvhError(f"{path}: the file has no animation (a motion clip needs one)")
    stack = stacks[0]
    fps = float(scene.settings.frames_per_second) or 30.0
    n_frames = int(round((stack.time_end - stack.time_begin) * fps)) + 1
    times = stack.time_begin + np.arange(max(n_frames, 1)) / fps
    is_bone = {n.element_id for n in bones}
    order = sorted(bones, key=lambda n: n.node_depth)
    pos_of = {n.element_id: k for k, n in enumerate(order)}
    parents = []
    for n in order:
        p = n.parent
        while p is not None and p.element_id not in is_bone:
            p = p.parent
        parents.append(pos_of[p.element_id] if p is not None else -1)

    def mat(tr) -> np.ndarray:
        t, q, s = tr.translation, tr.rotation, tr.scale
        return _trs(np.array([t.x, t.y, t.z]), np.array([q.x, q.y, q.z, q.w]), np.array([s.x, s.y, s.z]))

    # Every node on a path from the scene root to a bone, evaluated per frame.
    needed = set()
    for n in order:
        p = n
        while p is not None:
            needed.add(p.element_id)
            p = p.parent
    chain_nodes = [n for n in sorted(nodes, key=lambda n: n.node_depth) if n.element_id in needed]
    world: dict[int, np.ndarray] = {}
    anim = stack.anim
    for n in chain_nodes:
        local = np.stack([mat(n.evaluate_transform(anim, float(t))) for t in times])
        p = n.parent
        world[n.element_id] = local if p is None or p.element_id not in world else world[p.element_id] @ local
    W = np.stack([world[n.element_id] for n in order], 1)  # (T, J, 4, 4)
    rest, source = _fbx_bind(scene, order), "the bind pose"
    if rest is None or not _same_scale(rest[:, :3, 3], W[0, :, :3, 3], parents):
        rest, source = W[0], "the first frame (the file has no bind pose)"
    names = [str(n.name) for n in order]
    return names, parents, rest, W, fps, source


def _faced(clip: BvhClip) -> BvhClip:
    """A rest taken from a frame of the motion, turned to face along the file's axes."""
    if "first frame" not in clip.rest_source and "nodes' own" not in clip.rest_source:
        return clip
    from humanfield.data import rigs

    try:
        return rigs.face_rest_forward(clip)
    except BvhError:  # not a humanoid: the importer says so
        return clip


def _items(lst) -> list:
    """A ufbx list as a Python list, by index (iterating some of ufbx 0.0.5's lists crashes)."""
    return [lst[i] for i in range(len(lst))]


def _fbx_bind(scene, order) -> np.ndarray | None:
    """(J, 4, 4) bone-to-world bind matrices from the skin clusters; None unless every bone
    has one. (The file's Pose objects are not read: ufbx 0.0.5's bindings crash on them.)"""

    def m4(M) -> np.ndarray:  # ufbx matrices: four columns (x, y, z)
        out = np.eye(4)
        for c in range(4):
            v = getattr(M, f"c{c}")
            out[:3, c] = (v.x, v.y, v.z)
        return out

    bind: dict[int, np.ndarray] = {}
    clusters = _items(scene.skin_clusters)
    for cl in clusters:
        if cl.bone_node is not None:
            bind[cl.bone_node.element_id] = m4(cl.bind_to_world)
    if not all(n.element_id in bind for n in order):
        return None
    return np.stack([bind[n.element_id] for n in order])
