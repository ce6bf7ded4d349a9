"""Rigged, skinned and animated glTF 2.0 binaries (.glb), written directly (no dependency).

The body's world is Z up, facing -Y (metres); glTF's is Y up, facing +Z. The change of axes
``C`` (x, y, z) -> (x, z, -y) is folded into the root bone's node transform, the inverse bind
matrices and the bind vertices, so every joint node keeps its bone's local transform and a
viewer shows the person standing.

Skinning in the file: ``vertex = sum_k w_k * global(joint_k) * inverseBind_k * bind_vertex``
(glTF 2.0 §3.7.3), with the bind vertices the shaped body at rest and ``global`` the posed
bones: the body model's own linear blend skinning, with each vertex's weights limited to
``influences`` (4 by default, the glTF baseline every viewer supports; 8 and 12 add the sets
JOINTS_1 / WEIGHTS_1 and JOINTS_2 / WEIGHTS_2: Anny uses up to 9 bones per vertex, so 12 is its
own deformation exactly, and 8 within about 0.1 mm).
"""

from __future__ import annotations

import json
import os
import pathlib
import struct

import numpy as np

# Body world (Z up, -Y forward) -> glTF (Y up, +Z forward).
C = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])

_FLOAT, _USHORT, _UBYTE, _UINT = 5126, 5123, 5121, 5125


class _Buffer:
    """The GLB's binary chunk and its bufferViews / accessors, 4-byte aligned."""

    def __init__(self) -> None:
        self.data = bytearray()
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def add(self, array: np.ndarray, component: int, kind: str, target: int | None = None, minmax: bool = False, normalized: bool = False) -> int:
        a = np.ascontiguousarray(array)
        while len(self.data) % 4:
            self.data.append(0)
        view = {"buffer": 0, "byteOffset": len(self.data), "byteLength": a.nbytes}
        if target is not None:
            view["target"] = target
        self.data += a.tobytes()
        self.views.append(view)
        acc = {"bufferView": len(self.views) - 1, "componentType": component, "count": int(a.shape[0]), "type": kind}
        if normalized:
            acc["normalized"] = True
        if minmax:
            flat = a.reshape(a.shape[0], -1)
            acc["min"] = [float(x) for x in flat.min(0)]
            acc["max"] = [float(x) for x in flat.max(0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1


def _quat_xyzw(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 4) unit quaternions (x, y, z, w), w >= 0."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()
    q = np.where(q[:, 3:] < 0, -q, q)
    return (q / np.linalg.norm(q, axis=1, keepdims=True)).reshape(*R.shape[:-2], 4)


def local_transforms(world: np.ndarray, parents: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """(..., J, 4, 4) rigid bone-to-world transforms (body world) -> the glTF nodes' local
    translations (..., J, 3) and rotations (..., J, 4) (x, y, z, w): the parent's inverse
    times the child, with the change of axes ``C`` on the root."""
    world = np.asarray(world, dtype=np.float64)
    local = np.empty_like(world)
    for j, p in enumerate(parents):
        local[..., j, :, :] = C @ world[..., j, :, :] if p < 0 else np.linalg.inv(world[..., p, :, :]) @ world[..., j, :, :]
    return local[..., :3, 3], _quat_xyzw(local[..., :3, :3])


def vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (float32); an isolated vertex gets +Y."""
    n = np.zeros_like(v)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.where(length > 1e-20, n / np.maximum(length, 1e-20), np.array([0.0, 1.0, 0.0]))
    return n.astype(np.float32)


def write_skinned_glb(
    path: str | os.PathLike,
    bind_vertices: np.ndarray,
    faces: np.ndarray,
    bone_names: list[str],
    bone_parents: list[int],
    rest_bones: np.ndarray,
    pose_bones: np.ndarray,
    joints: np.ndarray,
    weights: np.ndarray,
    colors: np.ndarray | None = None,
    animation: np.ndarray | None = None,
    fps: float = 30.0,
    name: str = "body",
    extra_meshes: list[dict] | None = None,
) -> None:
    """Write a skinned mesh and its skeleton as one .glb (body world in, glTF axes out).

    bind_vertices: (V, 3) the mesh at rest (metres). faces: (F, 3).
    bone_names, bone_parents: J joints (parents before children; -1 the root).
    rest_bones: (J, 4, 4) bone-to-world at rest (their inverses, with ``C``, are the inverse
    bind matrices). pose_bones: (J, 4, 4) the pose the nodes hold (what a viewer shows).
    joints, weights: (V, n) bone indices and weights, rows summing to 1, n = 4, 8 or 12.
    colors: (V, 3) uint8 vertex colours (COLOR_0). animation: (T, J, 4, 4) bone poses per frame,
    written as one animation at ``fps`` (translation and rotation of every joint).
    extra_meshes: further skinned meshes on the same skeleton, each a dict with the keys
    ``name``, ``bind_vertices``, ``faces``, ``joints``, ``weights`` and optional ``colors``.
    """
    J = len(bone_names)
    if len(bone_parents) != J or rest_bones.shape != (J, 4, 4) or pose_bones.shape != (J, 4, 4):
        raise ValueError("bone names, parents, rest and pose transforms must describe the same joints")
    if any(p >= j for j, p in enumerate(bone_parents)):
        raise ValueError("bone parents must come before their children")
    buf = _Buffer()
    lin = C[:3, :3]

    def primitive(v: np.ndarray, f: np.ndarray, jnt: np.ndarray, w: np.ndarray, col: np.ndarray | None) -> dict:
        n = jnt.shape[1]
        if n not in (4, 8, 12) or w.shape != jnt.shape or len(v) != len(jnt):
            raise ValueError(f"joints and weights must be (V, 4), (V, 8) or (V, 12) for the V vertices, got {jnt.shape} and {w.shape}")
        vg = (np.asarray(v, np.float64) @ lin.T).astype(np.float32)
        attrs = {"POSITION": buf.add(vg, _FLOAT, "VEC3", 34962, minmax=True), "NORMAL": buf.add(vertex_normals(vg.astype(np.float64), f), _FLOAT, "VEC3", 34962)}
        if col is not None:
            rgba = np.concatenate([np.asarray(col, np.uint8)[:, :3], np.full((len(col), 1), 255, np.uint8)], 1)
            attrs["COLOR_0"] = buf.add(rgba, _UBYTE, "VEC4", 34962, normalized=True)
        w32 = np.asarray(w, np.float32)
        w32 = w32 / w32.sum(1, keepdims=True)  # renormalised in float32, as the validator checks
        for s in range(n // 4):  # JOINTS_s / WEIGHTS_s, four each
            attrs[f"JOINTS_{s}"] = buf.add(np.asarray(jnt[:, 4 * s : 4 * s + 4], np.uint16), _USHORT, "VEC4", 34962)
            attrs[f"WEIGHTS_{s}"] = buf.add(w32[:, 4 * s : 4 * s + 4], _FLOAT, "VEC4", 34962)
        idx = buf.add(np.asarray(f, np.uint32).reshape(-1), _UINT, "SCALAR", 34963)
        return {"attributes": attrs, "indices": idx, "material": 0, "mode": 4}

    meshes = [{"name": name, "primitives": [primitive(bind_vertices, faces, joints, weights, colors)]}]
    for extra in extra_meshes or []:
        meshes.append({"name": extra["name"], "primitives": [primitive(extra["bind_vertices"], extra["faces"], extra["joints"], extra["weights"], extra.get("colors"))]})

    ibm = np.linalg.inv(C @ np.asarray(rest_bones, np.float64))  # (J, 4, 4)
    ibm_acc = buf.add(np.transpose(ibm, (0, 2, 1)).astype(np.float32).reshape(J, 16), _FLOAT, "MAT4")  # column-major
    t, q = local_transforms(pose_bones, bone_parents)
    children: list[list[int]] = [[] for _ in range(J)]
    for j, p in enumerate(bone_parents):
        if p >= 0:
            children[p].append(j)
    nodes = []
    for j in range(J):
        node = {"name": bone_names[j], "translation": [float(x) for x in t[j]], "rotation": [float(x) for x in q[j]]}
        if children[j]:
            node["children"] = children[j]
        nodes.append(node)
    roots = [j for j, p in enumerate(bone_parents) if p < 0]
    if len(roots) != 1:
        raise ValueError(f"the skeleton needs one root bone, got {len(roots)}")
    mesh_nodes = list(range(J, J + len(meshes)))
    for k, m in enumerate(meshes):
        nodes.append({"name": m["name"], "mesh": k, "skin": 0})
    doc: dict = {
        "asset": {"version": "2.0", "generator": "humanfield"},
        "scene": 0,
        "scenes": [{"name": name, "nodes": roots + mesh_nodes}],
        "nodes": nodes,
        "meshes": meshes,
        "skins": [{"name": "anny", "joints": list(range(J)), "inverseBindMatrices": ibm_acc, "skeleton": roots[0]}],
        "materials": [{"name": "skin", "pbrMetallicRoughness": {"baseColorFactor": [1.0, 1.0, 1.0, 1.0], "metallicFactor": 0.0, "roughnessFactor": 0.8}}],
    }
    if animation is not None:
        anim = np.asarray(animation, np.float64)
        if anim.ndim != 4 or anim.shape[1:] != (J, 4, 4) or len(anim) < 1:
            raise ValueError(f"animation must be (T, {J}, 4, 4) bone poses, got {anim.shape}")
        if not fps > 0:
            raise ValueError(f"fps must be positive, got {fps}")
        times = buf.add((np.arange(len(anim)) / fps).astype(np.float32), _FLOAT, "SCALAR", minmax=True)
        at, aq = local_transforms(anim, bone_parents)  # (T, J, 3), (T, J, 4)
        # Consecutive quaternions on the same hemisphere, so that interpolation takes the short way.
        for k in range(1, len(aq)):
            flip = (aq[k] * aq[k - 1]).sum(-1) < 0
            aq[k][flip] *= -1
        samplers, channels = [], []
        for j in range(J):
            for path_name, values, kind in (("translation", at[:, j], "VEC3"), ("rotation", aq[:, j], "VEC4")):
                samplers.append({"input": times, "output": buf.add(values.astype(np.float32), _FLOAT, kind), "interpolation": "LINEAR"})
                channels.append({"sampler": len(samplers) - 1, "target": {"node": j, "path": path_name}})
        doc["animations"] = [{"name": "motion", "samplers": samplers, "channels": channels}]
    while len(buf.data) % 4:
        buf.data.append(0)
    doc["buffers"] = [{"byteLength": len(buf.data)}]
    doc["bufferViews"] = buf.views
    doc["accessors"] = buf.accessors
    text = json.dumps(doc, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)
    blob = (
        struct.pack("<III", 0x46546C67, 2, 12 + 8 + len(text) + 8 + len(buf.data))
        + struct.pack("<II", len(text), 0x4E4F534A) + text
        + struct.pack("<II", len(buf.data), 0x004E4942) + bytes(buf.data)
    )  # fmt: skip
    from humanfield.io import atomic_path

    with atomic_path(path) as tmp:
        pathlib.Path(tmp).write_bytes(blob)


def write_rigged_body(
    path: str | os.PathLike,
    model,
    params,
    dressed=None,
    influences: int = 4,
    motion=None,
    fps: float = 30.0,
    body: bool = True,
    pose=None,
    semantic_colors: bool = True,
) -> dict:
    """The fitted person as a rigged .glb: Anny's skeleton holding the fitted pose, the body
    skinned by Anny's weights (``influences`` per vertex, renormalised) with its semantic
    colours, and optionally the dressed surface and a motion.

    model: an AnnyBody (has ``skinning``). params: BodyParams, batch 1 (the fit).
    dressed: a Mesh posed like ``params`` in the body world (e.g. dressed.ply): skinned by the
    nearest body vertex's weights, its bind pose found by inverting that blend.
    motion: BodyParams (T frames, ``params``' shape is used) written as one animation at ``fps``.
    body: include the body mesh (False: the dressed surface alone on the skeleton).
    pose: BodyParams (batch 1) whose pose the joint nodes hold instead of ``params``' (the
    shape stays ``params``'); the skin and its binding are still those of ``params``, so the
    dressed surface follows the body into that pose (the web app's repose).
    semantic_colors: the body's part colours as ``COLOR_0`` (False: none; viewers show grey).
    Returns figures for a report: vertices, joints, influences, frames and the largest distance
    (m) between the file's skinned body at the fitted pose and the model's own vertices.
    """
    import torch

    from humanfield.body.model import limit_influences
    from humanfield.io import body_mesh

    if params.batch_size != 1:
        raise ValueError(f"write_rigged_body takes one body, got {params.batch_size}")
    sk = model.skinning(params)
    idx, w = limit_influences(sk.indices, sk.weights, influences)
    with torch.no_grad():
        out = model(params.to(dtype=torch.float64))
    colors = body_mesh(out).colors if semantic_colors else None
    posed = sk.posed_bones[0]
    skin_mats = posed @ torch.linalg.inv(sk.rest_bones)  # (J, 4, 4)
    figures = {"vertices": int(len(sk.rest_vertices)), "joints": len(sk.bone_names), "influences": int(influences),
               "max_deviation_m": float((sk.skin(posed, influences) - out.vertices[0]).norm(dim=1).max())}  # fmt: skip
    extra = []
    if dressed is not None:
        from scipy.spatial import cKDTree

        dv = dressed.vertices.detach().double().cpu()
        _, near = cKDTree(out.vertices[0].cpu().numpy()).query(dv.numpy())
        didx, dw = idx[near], w[near]
        A = (dw[..., None, None] * skin_mats[didx]).sum(1)  # (D, 4, 4) each vertex's blend
        bind = torch.linalg.solve(A[:, :3, :3], (dv - A[:, :3, 3])[..., None])[..., 0]
        extra.append({"name": "dressed", "bind_vertices": bind.numpy(), "faces": dressed.faces.cpu().numpy(), "joints": didx.numpy(),
                      "weights": dw.numpy(), "colors": None if dressed.colors is None else dressed.colors.cpu().numpy()})  # fmt: skip
        figures["dressed_vertices"] = int(len(dv))
    anim = None
    if motion is not None:
        frames = type(params)(motion.global_orient, motion.body_pose, motion.transl, params.shape.expand(motion.batch_size, -1), params.model)
        anim = model.skinning(frames).posed_bones.numpy()
        figures["frames"], figures["fps"] = int(len(anim)), float(fps)
    if not 1 <= influences <= 12:
        raise ValueError(f"influences must be 1 to 12 per vertex (up to three glTF sets of 4), got {influences}")
    n = 4 * -(-influences // 4)
    pad = lambda a: np.concatenate([a, np.zeros((len(a), n - a.shape[1]), a.dtype)], 1) if a.shape[1] < n else a  # noqa: E731
    meshes = []
    if body:
        meshes.append({"name": "body", "bind_vertices": sk.rest_vertices.numpy(), "faces": model.faces.cpu().numpy(), "joints": idx.numpy(),
                       "weights": w.numpy(), "colors": None if colors is None else colors.cpu().numpy()})  # fmt: skip
    meshes += extra
    if not meshes:
        raise ValueError("nothing to write: body=False and no dressed surface")
    for e in meshes:
        e["joints"], e["weights"] = pad(e["joints"]), pad(e["weights"])
    main = meshes[0]
    if pose is not None:
        if pose.batch_size != 1:
            raise ValueError(f"pose takes one body, got {pose.batch_size}")
        posed = model.skinning(type(params)(pose.global_orient, pose.body_pose, pose.transl, params.shape, params.model)).posed_bones[0]
    write_skinned_glb(path, main["bind_vertices"], main["faces"], sk.bone_names, sk.bone_parents, sk.rest_bones.numpy(), posed.numpy(),
                      main["joints"], main["weights"], colors=main["colors"], animation=anim, fps=fps, name=main["name"],
                      extra_meshes=meshes[1:])  # fmt: skip
    return figures
