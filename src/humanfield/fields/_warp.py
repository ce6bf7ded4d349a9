"""Warp kernels for BVH closest-point and sign queries (CPU and CUDA)."""

from __future__ import annotations

import functools
import hashlib
import os
import threading

import numpy as np
import torch


@functools.lru_cache(maxsize=1)
def warp():
    """Import and initialise warp once, quietly."""
    os.environ.setdefault("WARP_CACHE_PATH", str(_kernel_cache()))
    import warp as wp

    from humanfield.console import native_quiet

    quiet_warp(wp)
    with native_quiet():  # its C++ runtime prints "Warp CUDA warning: ..." without a GPU driver
        wp.init()
    return wp


def quiet_warp(wp) -> None:
    """Keep warp's banner and module-load lines off the console (``config.quiet`` until warp
    1.x, ``config.log_level`` since; errors still print), unless ``HUMANFIELD_VERBOSE``. The
    no-CUDA-driver warning comes from C++ at ``wp.init()``: :func:`warp` silences it."""
    from humanfield.console import verbose

    if verbose():
        return
    wp.config.quiet = True
    if hasattr(wp.config, "log_level"):
        wp.config.log_level = getattr(wp, "LOG_ERROR", 40)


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
    def closest_pseudo(
        mesh: wp.uint64,
        points: wp.array(dtype=wp.vec3),
        order: wp.array(dtype=wp.int64),
        accuracy: float,
        uncertain: wp.array(dtype=wp.int32),
        near: float,
        face_n: wp.array(dtype=wp.vec3),
        edge_n: wp.array(dtype=wp.vec3),
        vert_n: wp.array(dtype=wp.vec3),
        indices: wp.array(dtype=wp.int32),
        face: wp.array(dtype=wp.int32),
        bary: wp.array(dtype=wp.vec2),
        sign: wp.array(dtype=wp.float32),
        dist: wp.array(dtype=wp.float32),
    ):
        # Sign from the angle-weighted pseudo-normal of the closest feature (Baerentzen and
        # Aanaes 2005: exact for a closed, non-self-intersecting mesh at any distance). The
        # winding number where the closest face may be buried (``uncertain``: flagged once per
        # field): there the pseudo-normal's side is not the inside; and, for a mesh with holes,
        # farther than ``near`` (where a hole's solid angle can swing the winding number).
        # points[i] is the query order[i]: sorted along a z-order curve by the caller, the
        # traversals of neighbouring threads share cache lines; answers go back in place.
        i = wp.tid()
        tid = int(order[i])
        p = points[i]
        q = wp.mesh_query_point_no_sign(mesh, p, 1.0e6)
        if not q.result:
            face[tid] = -1
            return
        f = q.face
        u = q.u
        v = q.v
        w = 1.0 - u - v
        d = p - wp.mesh_eval_position(mesh, f, u, v)
        face[tid] = f
        bary[tid] = wp.vec2(u, v)
        dist[tid] = wp.length(d)
        if uncertain[f] != 0 or dist[tid] > near:
            sign[tid] = wp.mesh_query_point_sign_winding_number(mesh, p, 1.0e6, accuracy, 0.5).sign
            return
        n = face_n[f]
        # Off the face's interior, the closest point lies on an edge (one barycentric ~0) or at
        # a vertex (two ~0); there the face's own normal can point the wrong way.
        tol = 1.0e-4
        if u < tol or v < tol or w < tol:
            if v < tol and w < tol:
                n = vert_n[indices[3 * f + 0]]
            elif u < tol and w < tol:
                n = vert_n[indices[3 * f + 1]]
            elif u < tol and v < tol:
                n = vert_n[indices[3 * f + 2]]
            elif w < tol:
                n = edge_n[3 * f + 0]
            elif u < tol:
                n = edge_n[3 * f + 1]
            else:
                n = edge_n[3 * f + 2]
        s = float(1.0)
        if wp.dot(d, n) < 0.0:
            s = -1.0
        sign[tid] = s

    @wp.kernel
    def morton_codes(points: wp.array(dtype=wp.vec3), lo: wp.vec3, scale: float, code: wp.array(dtype=wp.int64)):
        # 10 bits per axis, interleaved (z-order curve).
        tid = wp.tid()
        q = (points[tid] - lo) * scale
        c = wp.int64(0)
        for axis in range(3):
            x = wp.int64(wp.clamp(int(q[axis]), 0, 1023))
            x = (x | (x << wp.int64(16))) & wp.int64(0x030000FF)
            x = (x | (x << wp.int64(8))) & wp.int64(0x0300F00F)
            x = (x | (x << wp.int64(4))) & wp.int64(0x030C30C3)
            x = (x | (x << wp.int64(2))) & wp.int64(0x09249249)
            c = c | (x << wp.int64(axis))
        code[tid] = c

    @wp.kernel
    def escapes(mesh: wp.uint64, origins: wp.array(dtype=wp.vec3), dirs: wp.array(dtype=wp.vec3), out: wp.array(dtype=wp.int32)):
        # 1 where the ray meets no triangle.
        tid = wp.tid()
        q = wp.mesh_query_ray(mesh, origins[tid], dirs[tid], 1.0e6)
        out[tid] = wp.where(q.result, 0, 1)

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
        "pseudo": closest_pseudo,
        "morton": morton_codes,
        "escapes": escapes,
        "unsigned": unsigned_distance,
        "ray": ray_cast,
    }


_LOAD_LOCK = threading.Lock()
_LOADED: set = set()


def _launch(name: str, **kwargs) -> None:
    """wp.launch of kernel ``name``; its first launch runs under a lock, because warp loads a
    module lazily on first launch and that is not thread-safe (MeshField runs chunks in a
    thread pool: two threads loading at once fail with a KeyError inside warp). The kernels are
    first defined under the lock too: two threads defining them at once register two versions
    of each in one module, and a launch then finds a kernel the loaded module never hashed."""
    wp = warp()
    key = (name, kwargs.get("device"))
    if key in _LOADED:
        wp.launch(kernels()[name], **kwargs)
        return
    with _LOAD_LOCK:
        wp.launch(kernels()[name], **kwargs)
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
    and the hit face (N,) int32 (-1 on a miss; no torch op here, see :func:`closest_faces`). Not
    differentiable."""
    wp = warp()
    n, dev = origins.shape[0], str(mesh.device)
    t = wp.empty(n, dtype=wp.float32, device=dev)
    face = wp.empty(n, dtype=wp.int32, device=dev)
    tm = wp.from_torch(t_max.detach().to(torch.float32).contiguous())
    _launch("ray", dim=n, inputs=[mesh.id, _wp_vec3(origins), _wp_vec3(dirs), tm], outputs=[t, face], device=dev)
    return wp.to_torch(t), wp.to_torch(face)


def build_mesh(vertices: np.ndarray, faces: np.ndarray, device: str = "cpu"):
    """A warp BVH mesh from (V, 3) float vertices and (F, 3) int faces."""
    wp = warp()
    return wp.Mesh(
        points=wp.array(np.ascontiguousarray(vertices, dtype=np.float32), dtype=wp.vec3, device=device),
        indices=wp.array(np.ascontiguousarray(faces, dtype=np.int32).reshape(-1), dtype=wp.int32, device=device),
        support_winding_number=True,
    )


def closest_faces(mesh, points: torch.Tensor, sign_mode: str, accuracy: float = 2.0):
    """Closest face (int32), warp barycentrics (u, v) and sign (+1 outside, -1 inside) for (N, 3)
    points.

    Not differentiable (indices); callers rebuild distances in torch. Runs in the mesh's device.
    No torch operation runs here (the faces stay int32; the caller widens them): this runs on
    MeshField's worker threads, and a torch op there gives each of them its own OpenMP team,
    after which libgomp throttles its spin-waits and every small parallel op of the main
    thread's team pays a sleep and a wake-up (``train_residual`` ran 2.4x slower after a
    ``reconstruct``).
    """
    wp = warp()
    device = str(mesh.device)
    n = points.shape[0]
    pts = wp.from_torch(points.detach().to(torch.float32).contiguous(), dtype=wp.vec3)
    face = wp.empty(n, dtype=wp.int32, device=device)
    bary = wp.empty(n, dtype=wp.vec2, device=device)
    sign = wp.empty(n, dtype=wp.float32, device=device)
    inputs = [mesh.id, pts, float(accuracy)]
    _launch(sign_mode, dim=n, inputs=inputs, outputs=[face, bary, sign], device=device)
    return wp.to_torch(face), wp.to_torch(bary), wp.to_torch(sign)


def edge_neighbours(faces: np.ndarray) -> np.ndarray:
    """(F, 3) int64: the face across each corner edge (k, k+1) of each face, -1 where that edge
    is not shared by exactly two faces (a hole's rim, a non-manifold edge). Topology only;
    cached by the faces' bytes (a body model's fields all share one topology)."""
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    key = hashlib.blake2b(faces.tobytes(), digest_size=16).hexdigest()
    if key not in _NEIGHBOURS:
        _NEIGHBOURS.clear()
        _NEIGHBOURS[key] = _edge_neighbours(faces)
    return _NEIGHBOURS[key]


_NEIGHBOURS: dict[str, np.ndarray] = {}


def _edge_neighbours(faces: np.ndarray) -> np.ndarray:
    f = len(faces)
    a, b = faces.reshape(-1), np.roll(faces, -1, axis=1).reshape(-1)  # edge k of face i at 3i + k
    key = np.minimum(a, b) * (int(faces.max()) + 1) + np.maximum(a, b)
    order = np.argsort(key, kind="stable")
    k = key[order]
    start = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
    count = np.diff(np.r_[start, len(k)])
    other = np.full(3 * f, -1, dtype=np.int64)
    pair = start[count == 2]
    e0, e1 = order[pair], order[pair + 1]
    other[e0], other[e1] = e1 // 3, e0 // 3
    return other.reshape(f, 3)


class PseudoNormals:
    """Per-field tables of the pseudo-normal sign: unit face normals (F,), edge pseudo-normals
    per corner edge (3F,: sum of the two faces' normals), angle-weighted vertex normals (V,),
    and the flags (F,) int32 of faces whose sign needs the winding number. Warp arrays."""

    def __init__(
        self, vertices: np.ndarray, faces: np.ndarray, neighbours: np.ndarray, uncertain: np.ndarray, device: str, sharp: float = 0.0
    ):
        """``uncertain``: (F,) bool, the faces signed by the winding number instead; for a mesh
        with a hole's rim, also every point farther than two mean edge lengths. ``sharp``: also
        flag the faces at a vertex or edge whose pseudo-normal is shorter than this fraction of
        its weights (a fin or spike, e.g. of a marching-cubes scan: there the normals of its
        sides nearly cancel, and a float32 closest point on the wrong side of the feature
        flips the sign)."""
        wp = warp()
        v = vertices.astype(np.float64)
        tri = v[faces]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        across = np.where(neighbours >= 0, neighbours, np.arange(len(faces))[:, None])
        edge_n = n[:, None, :] + n[across]
        vert_n = np.zeros_like(v)
        weight = np.zeros(len(v))
        for k in range(3):
            a = tri[:, (k + 1) % 3] - tri[:, k]
            b = tri[:, (k + 2) % 3] - tri[:, k]
            cos = (a * b).sum(1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-300)
            angle = np.arccos(np.clip(cos, -1.0, 1.0))
            np.add.at(vert_n, faces[:, k], angle[:, None] * n)
            np.add.at(weight, faces[:, k], angle)
        flags = uncertain.copy()
        if sharp > 0:
            thin_vertex = np.linalg.norm(vert_n, axis=1) < sharp * weight
            thin_edge = np.linalg.norm(edge_n, axis=-1) < 2.0 * sharp
            flags |= thin_vertex[faces].any(axis=1) | thin_edge.any(axis=1)
            thin_edge &= neighbours >= 0
            flags[neighbours[thin_edge]] = True
        edges = np.linalg.norm(tri - np.roll(tri, -1, axis=1), axis=-1)
        self.near = float("inf") if (neighbours >= 0).all() else 2.0 * float(edges.mean())

        def vec3(x):
            return wp.array(np.ascontiguousarray(x.reshape(-1, 3), dtype=np.float32), dtype=wp.vec3, device=device)

        self.uncertain = wp.array(flags.astype(np.int32), dtype=wp.int32, device=device)
        self.face_n, self.edge_n, self.vert_n = vec3(n), vec3(edge_n), vec3(vert_n)
        self.indices = wp.array(np.ascontiguousarray(faces.reshape(-1), dtype=np.int32), dtype=wp.int32, device=device)
        self.flagged = int(flags.sum())


class PseudoQuery:
    """Outputs of :func:`closest_pseudo` for N points (in their given order), written in place
    by chunks (so the chunks may run on parallel threads and no permutation is undone after)."""

    def __init__(self, points: torch.Tensor, order: torch.Tensor):
        """``points`` (N, 3) in query order, ``order`` (N,) int64: the visiting order."""
        wp = warp()
        n = points.shape[0]
        self.order = order.contiguous()
        self.visit = points.detach().to(torch.float32)[self.order].contiguous()
        self.face = torch.empty(n, dtype=torch.int32)
        self.bary = torch.empty(n, 2, dtype=torch.float32)
        self.sign = torch.empty(n, dtype=torch.float32)
        self.dist = torch.empty(n, dtype=torch.float32)
        self._out = [wp.from_torch(self.face), wp.from_torch(self.bary, dtype=wp.vec2), wp.from_torch(self.sign), wp.from_torch(self.dist)]


def closest_pseudo(mesh, query: PseudoQuery, start: int, stop: int, tables: PseudoNormals, accuracy: float) -> None:
    """Closest face, warp barycentrics (u, v), sign and distance (float32) of the query's
    visits start..stop, the sign from the tables' pseudo-normals (the winding number on
    flagged faces), written into ``query``. CPU meshes."""
    wp = warp()
    t = tables
    pts = wp.from_torch(query.visit[start:stop], dtype=wp.vec3)
    order = wp.from_torch(query.order[start:stop])
    inputs = [mesh.id, pts, order, float(accuracy), t.uncertain, t.near, t.face_n, t.edge_n, t.vert_n, t.indices]
    _launch("pseudo", dim=stop - start, inputs=inputs, outputs=query._out, device=str(mesh.device))


def morton_order(points: torch.Tensor) -> torch.Tensor:
    """(N,) int64 permutation sorting (N, 3) points along a z-order curve (10 bits per axis)."""
    wp = warp()
    p = points.detach().to(torch.float32).contiguous()
    lo = p.min(0).values
    span = float((p.max(0).values - lo).max().clamp_min(1e-12))
    code = torch.empty(p.shape[0], dtype=torch.int64)
    inputs = [wp.from_torch(p, dtype=wp.vec3), wp.vec3(*lo.tolist()), 1023.0 / span]
    _launch("morton", dim=p.shape[0], inputs=inputs, outputs=[wp.from_torch(code)], device="cpu")
    return torch.argsort(code)


def buried_faces(
    mesh,
    vertices: np.ndarray,
    faces: np.ndarray,
    accuracy: float = 1.0,
    rings: int = 2,
    parallel=None,
    closed: bool = False,
    also: np.ndarray | None = None,
) -> np.ndarray:
    """Flags (F,) bool of faces whose pseudo-normal sign may disagree with the winding number.

    A face is *exposed* when the winding number just outside its centroid is ~0 and just inside
    ~1; any other face (buried in a self-intersection, on a hole's rim, degenerate) is flagged,
    with ``rings`` rings of neighbours, so that intersection curves between samples are covered.
    ``parallel(n, run)`` maps ``run(start, end)`` over ranges covering n (MeshField's thread pool).
    ``closed``: the mesh is watertight, so the winding number just outside a face is 0 when a
    ray from there along the normal meets nothing (it counts the signed crossings of any ray);
    only the other faces need the two winding-number probes. ``also``: (F,) bool faces to flag
    besides (a hole's rim), dilated with the rest.
    """
    tri = vertices[faces]
    centroid = tri.mean(axis=1)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area2 = np.linalg.norm(n, axis=1)
    n = n / np.maximum(area2, 1e-30)[:, None]
    edge = np.linalg.norm(tri[:, 1] - tri[:, 0], axis=1).mean()
    eps = 0.05 * edge
    todo = np.arange(len(faces))
    if closed:
        wp = warp()
        out = wp.empty(len(faces), dtype=wp.int32, device=str(mesh.device))
        o = wp.array((centroid + eps * n).astype(np.float32), dtype=wp.vec3, device=str(mesh.device))
        d = wp.array(n.astype(np.float32), dtype=wp.vec3, device=str(mesh.device))
        _launch("escapes", dim=len(faces), inputs=[mesh.id, o, d], outputs=[out], device=str(mesh.device))
        todo = np.flatnonzero(out.numpy() == 0)
    probe = torch.from_numpy(np.concatenate([centroid[todo] + eps * n[todo], centroid[todo] - eps * n[todo]]).astype(np.float32))
    if len(probe) == 0:
        sign = torch.ones(0)
    elif parallel is None:
        sign = closest_faces(mesh, probe, "winding", accuracy)[2]
    else:
        sign = torch.cat(parallel(len(probe), lambda s, e: closest_faces(mesh, probe[s:e], "winding", accuracy)[2]))
    sign = sign.numpy()
    k = len(todo)
    bad = area2 < 1e-14
    bad[todo] |= (sign[:k] < 0) | (sign[k:] > 0)
    if also is not None:
        bad |= also
    if bad.any() and rings > 0:
        nv = int(faces.max()) + 1
        for _ in range(rings):
            vflag = np.zeros(nv, dtype=bool)
            vflag[faces[bad].reshape(-1)] = True
            bad = vflag[faces].any(axis=1)
    return bad
