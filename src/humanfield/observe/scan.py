"""3D evidence: scans (triangle sets) and point clouds, validated, with normals."""

from __future__ import annotations

import dataclasses
import os
import pathlib

import numpy as np
import torch

from humanfield.geometry.mesh import Mesh

MIN_POINTS = 200
POINT_SUFFIXES = (".ply", ".pcd", ".xyz", ".txt", ".pts", ".npy", ".npz", ".obj", ".off", ".stl", ".glb")


@dataclasses.dataclass
class Observation3D:
    """A scan or a point cloud in its own frame and units.

    Attributes:
        points: (N, 3) float64 positions (file units).
        normals: (N, 3) unit normals or None (point clouds without normals).
        mesh: the cleaned triangle mesh for scans, None for point clouds.
        source: where it came from, for reports.
        notes: what cleaning did (dropped non-finite vertices, degenerate faces, ...).
        viewpoint: (3,) float64 sensor position in the file's frame when the file gives one
            (a PCD VIEWPOINT other than PCL's default identity), else None.
    """

    points: torch.Tensor
    normals: torch.Tensor | None
    mesh: Mesh | None
    source: str = ""
    notes: list[str] = dataclasses.field(default_factory=list)
    viewpoint: torch.Tensor | None = None

    @property
    def is_scan(self) -> bool:
        return self.mesh is not None


def clean_mesh(vertices: np.ndarray, faces: np.ndarray, source: str = "") -> tuple[Mesh, list[str]]:
    """Drop non-finite vertices (and their faces), degenerate and duplicate faces, unused
    vertices. Raises ValueError when nothing usable is left. Several components and holes are
    fine (the fitting samples the surface)."""
    notes = []
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3) if len(faces) else np.zeros((0, 3), np.int64)
    if len(v) == 0:
        raise ValueError(f"{source}: the mesh has no vertices")
    if len(f) and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"{source}: faces index vertices out of range")
    finite = np.isfinite(v).all(axis=1)
    if not finite.all():
        notes.append(f"dropped {int((~finite).sum())} vertices with NaN or infinite coordinates")
        f = f[finite[f].all(axis=1)]
    if len(f):
        tri = v[f]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        scale = max(float(np.ptp(v[finite], axis=0).max()), 1e-12)
        good = (area > 1e-14 * scale * scale) & (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
        if not good.all():
            notes.append(f"dropped {int((~good).sum())} degenerate faces")
        f = f[good]
        _, first = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
        if len(first) < len(f):
            notes.append(f"dropped {len(f) - len(first)} duplicate faces")
            f = f[np.sort(first)]
    if len(f) == 0:
        raise ValueError(f"{source}: no usable triangles (empty, all degenerate, or not a mesh)")
    used = np.unique(f)
    remap = -np.ones(len(v), dtype=np.int64)
    remap[used] = np.arange(len(used))
    return Mesh(torch.from_numpy(v[used]), torch.from_numpy(remap[f])), notes


MIN_FACES = 100  # a decimated body still has thousands; a handful of triangles is not a scan


def check_person_like(points, source: str = "", what: str = "points") -> None:
    """Refuse data that cannot be a person whatever its units and frame (ValueError, one line):
    fewer than ``MIN_POINTS`` distinct points, or points along a line or in a plane. Scale-free:
    the standard deviations along the principal axes, s1 >= s2 >= s3, must have s2 >= 0.02 s1 and
    s3 >= 0.005 s1 (a standing person seen from one side: about 0.3 and 0.1)."""
    p = np.asarray(points.detach().cpu().numpy() if isinstance(points, torch.Tensor) else points, dtype=np.float64).reshape(-1, 3)
    span = float(np.ptp(p, axis=0).max()) if len(p) else 0.0
    distinct = len(np.unique(np.round(p / max(span, 1e-300) * 1e6), axis=0)) if span > 0 else min(len(p), 1)
    if distinct < MIN_POINTS:
        raise ValueError(f"{source}: {distinct} distinct {what}; a person needs at least {MIN_POINTS}")
    s = np.sqrt(np.clip(np.linalg.eigvalsh(np.cov((p - p.mean(0)).T))[::-1], 0.0, None))
    if s[1] < 0.02 * s[0]:
        raise ValueError(f"{source}: the {what} lie along a line, not on a person")
    if s[2] < 0.005 * s[0]:
        raise ValueError(f"{source}: the {what} lie in a plane, not on a person")


def scan_observation(mesh: Mesh, samples: int = 20000, seed: int = 0, source: str = "") -> Observation3D:
    """Points and normals sampled uniformly (by area) on a mesh (any frame, any units). Refuses
    (ValueError) a mesh of fewer than ``MIN_FACES`` triangles or one that is a line or a plane
    (:func:`check_person_like` on its samples)."""
    from humanfield.geometry import sample_surface

    v, f = mesh.vertices.double(), mesh.faces
    if len(f) < MIN_FACES:
        raise ValueError(f"{source}: a mesh of {len(f)} triangle{'s' if len(f) != 1 else ''} is not a scan of a person (at least {MIN_FACES})")
    g = torch.Generator().manual_seed(seed)
    pts, n, _, _ = sample_surface(v, f, samples, generator=g)
    check_person_like(pts, source, "surface points")
    return Observation3D(pts, n, Mesh(v, f), source)


def estimate_normals(points: torch.Tensor, k: int = 16) -> torch.Tensor:
    """Unoriented unit normals (N, 3) by PCA of each point's k nearest neighbours (float64).

    The sign is arbitrary; fitting orients them against the body it finds."""
    from scipy.spatial import cKDTree

    p = points.detach().double().cpu().numpy()
    k = min(k, len(p))
    _, idx = cKDTree(p).query(p, k=k)
    nb = p[idx] - p[idx].mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", nb, nb)
    _, vecs = np.linalg.eigh(cov)
    return torch.from_numpy(vecs[:, :, 0].copy())


def points_observation(points: torch.Tensor, normals: torch.Tensor | None = None, source: str = "") -> Observation3D:
    """A validated point cloud: non-finite points dropped, normals estimated when absent."""
    p = torch.as_tensor(points, dtype=torch.float64).reshape(-1, 3)
    notes = []
    keep = torch.isfinite(p).all(dim=1)
    if normals is not None:
        normals = torch.as_tensor(normals, dtype=torch.float64).reshape(-1, 3)
        keep &= torch.isfinite(normals).all(dim=1) & (normals.norm(dim=1) > 1e-9)
    if not keep.all():
        notes.append(f"dropped {int((~keep).sum())} points with NaN or infinite values")
    p = p[keep]
    if len(p) < MIN_POINTS:
        raise ValueError(f"{source}: {len(p)} usable points; fitting needs at least {MIN_POINTS}")
    check_person_like(p, source)
    if normals is None:
        n = estimate_normals(p)
        notes.append("normals estimated from the points (PCA of 16 neighbours), oriented during fitting")
    else:
        n = torch.nn.functional.normalize(normals[keep], dim=-1)
    return Observation3D(p, n, None, source, notes)


def load_observation(path: str | os.PathLike, as_points: bool = False, samples: int = 20000) -> Observation3D:
    """Read a scan (mesh file) or a point cloud (PLY without faces, XYZ/TXT/PTS columns, NPY
    (N, 3|6), NPZ with ``points`` [and ``normals``]). ``as_points`` treats a mesh's vertices as a
    cloud. Raises FileNotFoundError / ValueError with a one-line reason."""
    path = pathlib.Path(path)
    src = str(path)
    if not path.is_file():
        raise FileNotFoundError(f"{src}: no such file")
    if path.stat().st_size == 0:
        raise ValueError(f"{src}: the file is empty")
    suffix = path.suffix.lower()
    if suffix not in POINT_SUFFIXES:
        raise ValueError(f"{src}: unsupported format {suffix or '(none)'} (use {', '.join(POINT_SUFFIXES)})")
    if suffix in (".xyz", ".txt", ".pts"):
        try:
            data = np.loadtxt(path, ndmin=2, comments=("#", "//"))
        except ValueError as exc:
            raise ValueError(f"{src}: not a table of numbers ({exc})") from None
        if data.shape[1] < 3:
            raise ValueError(f"{src}: needs at least 3 columns (x y z [nx ny nz])")
        normals = torch.from_numpy(data[:, 3:6]) if data.shape[1] >= 6 else None
        return points_observation(torch.from_numpy(data[:, :3]), normals, src)
    if suffix == ".pcd":
        from humanfield.observe.pcd import read_pcd

        cloud = read_pcd(path)
        obs = points_observation(torch.from_numpy(cloud.points), None if cloud.normals is None else torch.from_numpy(cloud.normals), src)
        if cloud.viewpoint is not None and np.abs(cloud.viewpoint).max() > 0:
            # PCL writes VIEWPOINT 0 0 0 1 0 0 0 whether or not it knows: only another one says.
            obs.viewpoint = torch.from_numpy(cloud.viewpoint)
            obs.notes.append("sensor position from the file's VIEWPOINT: " + " ".join(f"{x:.4g}" for x in cloud.viewpoint))
        return obs
    if suffix in (".npy", ".npz"):
        try:
            arr = np.load(path, allow_pickle=False)
        except ValueError as exc:
            raise ValueError(f"{src}: not a numpy file without pickles ({exc})") from None
        if suffix == ".npz":
            if "points" not in arr:
                raise ValueError(f"{src}: an .npz needs a 'points' array")
            pts, nrm = arr["points"], arr["normals"] if "normals" in arr else None
        else:
            pts, nrm = arr, None
            if arr.ndim == 2 and arr.shape[1] >= 6:
                pts, nrm = arr[:, :3], arr[:, 3:6]
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise ValueError(f"{src}: points must have shape (N, 3), got {pts.shape}")
        return points_observation(torch.from_numpy(np.asarray(pts, np.float64)), None if nrm is None else torch.from_numpy(np.asarray(nrm, np.float64)), src)
    if suffix == ".ply" and not as_points:  # the common binary layout without trimesh (~0.9 s to import)
        from humanfield.io.ply import read_ply

        fast = read_ply(path)
        if fast is not None:
            v, f, _ = fast
            if len(f) == 0:
                return points_observation(torch.from_numpy(v), None, src)
            mesh, notes = clean_mesh(v, f, src)
            obs = scan_observation(mesh, samples, source=src)
            obs.notes = notes
            return obs
    import trimesh

    try:
        loaded = trimesh.load(path, process=False)
    except Exception as exc:  # trimesh raises many types for bad files
        raise ValueError(f"{src}: not a readable mesh or point cloud ({type(exc).__name__}: {exc})") from None
    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)] if hasattr(loaded, "dump") else []
        if not geoms:
            raise ValueError(f"{src}: the scene holds no triangle mesh")
        loaded = trimesh.util.concatenate(geoms)
    if isinstance(loaded, trimesh.PointCloud):
        return points_observation(torch.from_numpy(np.asarray(loaded.vertices, np.float64)), None, src)
    if not isinstance(loaded, trimesh.Trimesh):
        raise ValueError(f"{src}: not a mesh or point cloud")
    v, f = np.asarray(loaded.vertices), np.asarray(loaded.faces)
    if as_points or len(f) == 0:
        normals = None
        if len(f) and len(loaded.vertex_normals) == len(v):
            normals = torch.from_numpy(np.asarray(loaded.vertex_normals, np.float64))
        return points_observation(torch.from_numpy(v.astype(np.float64)), normals, src)
    mesh, notes = clean_mesh(v, f, src)
    obs = scan_observation(mesh, samples, source=src)
    obs.notes = notes
    return obs
