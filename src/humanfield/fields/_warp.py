"""Warp kernels for BVH closest-point and sign queries (CPU and CUDA)."""

from __future__ import annotations

import functools
import os
import threading

import numpy as np
import torch


@functools.lru_cache(maxsize=1)
def warp():
    """Import and initialise warp once, quietly."""
    os.environ.setdefault("WARP_CACHE_PATH", str(_kernel_cache()))
    import warp as wp

    wp.config.quiet = True
    wp.init()
    return wp


def _kernel_cache():
    from humanfield.paths import cache_dir

    return cache_dir() / "warp"


@functools.lru_cache(maxsize=1)
def kernels():
    wp = warp()

    @wp.kernel
    def closest_winding(
        mesh: wp.uint64,
        points: wp.array(dtype=wp.vec3),
        accuracy: float,
        face: wp.array(dtype=wp.int32),
        bary: wp.array(dtype=wp.vec2),
        sign: wp.array(dtype=wp.float32),
    ):
        tid = wp.tid()
        q = wp.mesh_query_point_sign_winding_number(mesh, points[tid], 1.0e6, accuracy, 0.5)
        if q.result:
            face[tid] = q.face
            bary[tid] = wp.vec2(q.u, q.v)
            sign[tid] = q.sign
        else:
            face[tid] = -1

    @wp.kernel
    def closest_normal(
        mesh: wp.uint64,
        points: wp.array(dtype=wp.vec3),
        accuracy: float,
        face: wp.array(dtype=wp.int32),
        bary: wp.array(dtype=wp.vec2),
        sign: wp.array(dtype=wp.float32),
    ):
        tid = wp.tid()
        q = wp.mesh_query_point_sign_normal(mesh, points[tid], 1.0e6, 1.0e-3)
        if q.result:
            face[tid] = q.face
            bary[tid] = wp.vec2(q.u, q.v)
            sign[tid] = q.sign
        else:
            face[tid] = -1

    @wp.kernel
    def closest_hybrid(
        mesh: wp.uint64,
        points: wp.array(dtype=wp.vec3),
        accuracy: float,
        uncertain: wp.array(dtype=wp.int32),
        near: float,
        face: wp.array(dtype=wp.int32),
        bary: wp.array(dtype=wp.vec2),
        sign: wp.array(dtype=wp.float32),
    ):
        # Pseudo-normal sign close to an exposed face (its sides have winding numbers 0 and 1,
        # so the two signs agree); the winding number where the face may be buried, and farther
        # than `near`, where several faces are almost equidistant and the pseudo-normal of the
        # chosen one can be wrong.
        tid = wp.tid()
        q = wp.mesh_query_point_sign_normal(mesh, points[tid], 1.0e6, 1.0e-3)
        if q.result:
            face[tid] = q.face
            bary[tid] = wp.vec2(q.u, q.v)
            s = q.sign
            d = wp.length(points[tid] - wp.mesh_eval_position(mesh, q.face, q.u, q.v))
            if uncertain[q.face] != 0 or d > near:
                w = wp.mesh_query_point_sign_winding_number(mesh, points[tid], 1.0e6, accuracy, 0.5)
                s = w.sign
            sign[tid] = s
        else:
            face[tid] = -1

    @wp.kernel
    def unsigned_distance(mesh: wp.uint64, points: wp.array(dtype=wp.vec3), cap: float, dist: wp.array(dtype=wp.float32)):
        # With a cap the BVH descent prunes every node farther than it: far points cost ~nothing.
        tid = wp.tid()
        q = wp.mesh_query_point_no_sign(mesh, points[tid], cap)
        if q.result:
            dist[tid] = wp.min(wp.length(points[tid] - wp.mesh_eval_position(mesh, q.face, q.u, q.v)), cap)
        else:
            dist[tid] = cap

    @wp.kernel
    def ray_cast(
        mesh: wp.uint64,
        origins: wp.array(dtype=wp.vec3),
        dirs: wp.array(dtype=wp.vec3),
        t_max: wp.array(dtype=wp.float32),
        t: wp.array(dtype=wp.float32),
        face: wp.array(dtype=wp.int32),
    ):
        tid = wp.tid()
        q = wp.mesh_query_ray(mesh, origins[tid], dirs[tid], t_max[tid])
        if q.result:
            t[tid] = q.t
            face[tid] = q.face
        else:
            t[tid] = -1.0
            face[tid] = -1

    return {
        "winding": closest_winding,
        "normal": closest_normal,
        "hybrid": closest_hybrid,
        "unsigned": unsigned_distance,
        "ray": ray_cast,
    }


_LOAD_LOCK = threading.Lock()
_LOADED: set = set()


def _launch(name: str, **kwargs) -> None:
    """wp.launch of kernel ``name``; its first launch runs under a lock, because warp loads a
    module lazily on first launch and that is not thread-safe (MeshField runs chunks in a
    thread pool: two threads loading at once fail with a KeyError inside warp)."""
    wp = warp()
    kernel = kernels()[name]
    key = (name, kwargs.get("device"))
    if key in _LOADED:
        wp.launch(kernel, **kwargs)
        return
    with _LOAD_LOCK:
        wp.launch(kernel, **kwargs)
        _LOADED.add(key)


def _wp_vec3(x: torch.Tensor):
    return warp().from_torch(x.detach().to(torch.float32).contiguous(), dtype=warp().vec3)


def unsigned_distances(mesh, points: torch.Tensor, cap: float = 1.0e6) -> torch.Tensor:
    """(N,) float32 distance from (N, 3) points to the mesh, at most ``cap`` (no sign, no gradient)."""
    wp = warp()
    dist = wp.empty(points.shape[0], dtype=wp.float32, device=str(mesh.device))
    inputs = [mesh.id, _wp_vec3(points), float(cap)]
    _launch("unsigned", dim=points.shape[0], inputs=inputs, outputs=[dist], device=str(mesh.device))
    return wp.to_torch(dist)


def cast_rays(mesh, origins: torch.Tensor, dirs: torch.Tensor, t_max: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """First hit of (N, 3) rays (unit dirs) within ``t_max`` (N,): t (N,) float32 (-1 on a miss)
    and the hit face (N,) long (-1 on a miss). Not differentiable."""
    wp = warp()
    n, dev = origins.shape[0], str(mesh.device)
    t = wp.empty(n, dtype=wp.float32, device=dev)
    face = wp.empty(n, dtype=wp.int32, device=dev)
    tm = wp.from_torch(t_max.detach().to(torch.float32).contiguous())
    _launch("ray", dim=n, inputs=[mesh.id, _wp_vec3(origins), _wp_vec3(dirs), tm], outputs=[t, face], device=dev)
    return wp.to_torch(t), wp.to_torch(face).long()


def build_mesh(vertices: np.ndarray, faces: np.ndarray, device: str = "cpu"):
    """A warp BVH mesh from (V, 3) float vertices and (F, 3) int faces."""
    wp = warp()
    return wp.Mesh(
        points=wp.array(np.ascontiguousarray(vertices, dtype=np.float32), dtype=wp.vec3, device=device),
        indices=wp.array(np.ascontiguousarray(faces, dtype=np.int32).reshape(-1), dtype=wp.int32, device=device),
        support_winding_number=True,
    )


def closest_faces(mesh, points: torch.Tensor, sign_mode: str, accuracy: float = 2.0, uncertain=None, near: float = 0.0):
    """Closest face, warp barycentrics (u, v) and sign (+1 outside, -1 inside) for (N, 3) points.

    Not differentiable (indices); callers rebuild distances in torch. Runs in the mesh's device.
    """
    wp = warp()
    device = str(mesh.device)
    n = points.shape[0]
    pts = wp.from_torch(points.detach().to(torch.float32).contiguous(), dtype=wp.vec3)
    face = wp.empty(n, dtype=wp.int32, device=device)
    bary = wp.empty(n, dtype=wp.vec2, device=device)
    sign = wp.empty(n, dtype=wp.float32, device=device)
    inputs = [mesh.id, pts, float(accuracy)]
    if sign_mode == "hybrid":
        inputs += [uncertain, float(near)]
    _launch(sign_mode, dim=n, inputs=inputs, outputs=[face, bary, sign], device=device)
    return wp.to_torch(face).long(), wp.to_torch(bary), wp.to_torch(sign)


def uncertain_faces(mesh, vertices: np.ndarray, faces: np.ndarray, device: str = "cpu", rings: int = 2):
    """Flags (F,) int32 of faces whose pseudo-normal sign may disagree with the winding number.

    A face is *exposed* when the winding number just outside its centroid is ~0 and just inside
    ~1; any other face (buried in a self-intersection, on a hole's rim, degenerate) is flagged,
    with ``rings`` rings of neighbours, so that intersection curves between samples are covered.
    """
    wp = warp()
    tri = vertices[faces]
    centroid = tri.mean(axis=1)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area2 = np.linalg.norm(n, axis=1)
    n = n / np.maximum(area2, 1e-30)[:, None]
    edge = np.linalg.norm(tri[:, 1] - tri[:, 0], axis=1).mean()
    eps = 0.05 * edge
    probe = np.concatenate([centroid + eps * n, centroid - eps * n]).astype(np.float32)
    _, _, sign = closest_faces(mesh, torch.from_numpy(probe), "winding", 2.0)
    sign = sign.numpy()
    f = len(faces)
    bad = (sign[:f] < 0) | (sign[f:] > 0) | (area2 < 1e-14)
    if bad.any() and rings > 0:
        nv = int(faces.max()) + 1
        for _ in range(rings):
            vflag = np.zeros(nv, dtype=bool)
            vflag[faces[bad].reshape(-1)] = True
            bad = vflag[faces].any(axis=1)
    return wp.array(bad.astype(np.int32), dtype=wp.int32, device=device)
