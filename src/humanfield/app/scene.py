"""What the web app shows: a result folder read back, views onto it, and the rigged body under
a new shape or pose. Pure functions of files and arrays; no GUI here.

Frames: everything is placed in the body world (metres, Z up, the person facing -Y at rest).
A glTF file is Y up (:data:`humanfield.io.gltf.C`); :data:`GLB_TO_WORLD_WXYZ` turns it back.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib

import numpy as np

# glTF (Y up) -> body world (Z up): the inverse of humanfield.io.gltf.C, a +90 degree turn about X.
GLB_TO_WORLD_WXYZ = (math.cos(math.pi / 4), math.sin(math.pi / 4), 0.0, 0.0)


@dataclasses.dataclass(frozen=True)
class View:
    """A perspective camera: ``position`` and ``look_at`` (m, body world), ``up`` (unit),
    ``fov`` the vertical field of view (radians), as three.js and viser take it."""

    position: tuple[float, float, float]
    look_at: tuple[float, float, float]
    up: tuple[float, float, float]
    fov: float


def photo_view(camera: dict) -> View:
    """The photo's own camera (a report's ``camera``: OpenCV ``K``, ``R``, ``t`` with
    pixel = K (R x + t)) as a :class:`View` looking 2 m ahead. The canvas shows the photo's
    view when its aspect matches; otherwise the vertical extent matches. The principal point
    is taken at the image centre (``reconstruct``'s cameras have it there; a viewer's camera
    has no offset)."""
    K, R, t = (np.asarray(camera[k], dtype=float) for k in ("K", "R", "t"))
    centre = -R.T @ t
    forward = R.T @ np.array([0.0, 0.0, 1.0])
    up = -(R.T @ np.array([0.0, 1.0, 0.0]))
    fov = 2.0 * math.atan(0.5 * float(camera["height"]) / K[1, 1])
    return View(tuple(centre), tuple(centre + 2.0 * forward), tuple(up / np.linalg.norm(up)), fov)


def front_view(vertices: np.ndarray, facing: np.ndarray, fov: float = math.radians(40.0), margin: float = 1.25) -> View:
    """A camera in front of ``vertices`` (N, 3), on the horizontal ``facing`` direction of
    the person, far enough that the points' bounding sphere fills ``1/margin`` of the height."""
    v = np.asarray(vertices, dtype=float)
    lo, hi = v.min(0), v.max(0)
    centre = 0.5 * (lo + hi)
    radius = 0.5 * float(np.linalg.norm(hi - lo))
    f = np.asarray(facing, dtype=float).copy()
    f[2] = 0.0
    n = np.linalg.norm(f)
    f = np.array([0.0, -1.0, 0.0]) if n < 1e-6 else f / n
    dist = margin * radius / math.tan(0.5 * fov)
    return View(tuple(centre + dist * f), tuple(centre), (0.0, 0.0, 1.0), fov)


def body_facing(global_orient: np.ndarray) -> np.ndarray:
    """The way a body with root rotation vector ``global_orient`` (3,) faces (Anny faces -Y
    at rest), in the body world."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(np.asarray(global_orient, dtype=float).reshape(3)).apply([0.0, -1.0, 0.0])


def project(points: np.ndarray, view: View, width: int, height: int) -> np.ndarray:
    """Pixel coordinates (N, 2) of ``points`` (N, 3) on a ``width`` x ``height`` canvas seen
    through ``view`` (three.js's perspective: vertical ``fov``, principal point at the
    centre, +x right and +y down in pixels). Points behind the camera give NaN."""
    p = np.asarray(points, dtype=float)
    eye, at, up = (np.asarray(x, dtype=float) for x in (view.position, view.look_at, view.up))
    fwd = (at - eye) / np.linalg.norm(at - eye)
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right)
    true_up = np.cross(right, fwd)
    d = p - eye
    x, y, z = d @ right, d @ true_up, d @ fwd
    f = 0.5 * height / math.tan(0.5 * view.fov)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = 0.5 * width + f * x / z
        w = 0.5 * height - f * y / z
    out = np.stack([u, w], 1)
    out[z <= 0] = np.nan
    return out


@dataclasses.dataclass
class Result:
    """A result folder (reconstruct, fit-scan or fit-points) read back for showing."""

    folder: pathlib.Path
    kind: str  # photo, scan or points
    params: object  # BodyParams, batch 1: the fit
    report: dict
    to_body: object  # Similarity: the input's frame -> the body world
    dressed: object | None  # Mesh in the body world, or None
    detailed: object | None  # Mesh in the body world, or None

    def files(self) -> list[str]:
        """Every file in the folder (what the app offers to download), sorted."""
        return sorted(p.name for p in self.folder.iterdir() if p.is_file())


def load_result(folder: str | pathlib.Path, kind: str) -> Result:
    """Read a result folder: params.json, report.json, and dressed.ply / detailed.ply when
    present, put into the body world with the report's ``to_body`` (fit-scan and fit-points
    write their meshes in the input's frame; reconstruct's ``to_body`` is the identity)."""
    from humanfield.body import BodyParams
    from humanfield.geometry.mesh import Mesh
    from humanfield.geometry.transform import Similarity
    from humanfield.io import load_mesh

    d = pathlib.Path(folder)
    params = BodyParams.load_json(d / "params.json")
    report = json.loads((d / "report.json").read_text())
    to_body = Similarity.from_dict(report["to_body"]) if "to_body" in report else None

    def mesh(name: str):
        if not (d / name).is_file():
            return None
        m = load_mesh(d / name)
        if to_body is None:
            return m
        return Mesh(to_body.apply(m.vertices.double()).float(), m.faces, colors=m.colors)

    return Result(d, kind, params, report, to_body, mesh("dressed.ply"), mesh("detailed.ply"))


def input_overlay(path: str | pathlib.Path, kind: str, to_body=None) -> tuple[np.ndarray, np.ndarray | None]:
    """The uploaded scan or cloud in the body world, to draw over the result: ``(vertices
    (N, 3) float32, faces (F, 3) or None for a cloud)``. ``to_body``: the report's Similarity
    (file frame and units -> body world); None keeps the file's coordinates."""
    if kind == "scan":
        from humanfield.io import load_mesh

        m = load_mesh(path)
        v, f = m.vertices.double(), m.faces.cpu().numpy()
    else:
        from humanfield.observe.scan import load_observation

        v, f = load_observation(path, as_points=True).points.double(), None
    if to_body is not None:
        v = to_body.apply(v)
    return v.float().cpu().numpy(), f


def with_shape(params, shape_names: list[str], values: dict[str, float]):
    """``params`` with the named phenotypes set (0..1, clipped); the others kept."""
    import torch

    shape = params.shape.clone()
    for k, v in values.items():
        shape[0, shape_names.index(k)] = float(min(max(v, 0.0), 1.0))
    return type(params)(params.global_orient, params.body_pose, params.transl, shape, params.model)


def rest_pose(params):
    """``params`` in Anny's rest pose (the A-pose): every joint's rotation zero, the root's kept."""
    import torch

    return type(params)(params.global_orient, torch.zeros_like(params.body_pose), params.transl, params.shape, params.model)


def follow_shape(dressed, model, fitted, reshaped):
    """The dressed surface (a Mesh in the body world, at the fitted body) carried to the body
    ``reshaped`` (same pose, new shape): each vertex moves as its nearest fitted-body vertex
    moves. A display approximation; ``humanfield repose --shape`` re-extracts the residual
    layer exactly."""
    import torch
    from scipy.spatial import cKDTree

    from humanfield.geometry.mesh import Mesh

    with torch.no_grad():
        a = model(fitted).vertices[0].double()
        b = model(reshaped).vertices[0].double()
    dv = dressed.vertices.double()
    _, near = cKDTree(a.numpy()).query(dv.numpy())
    near = torch.as_tensor(near)
    return Mesh((dv + (b[near] - a[near])).float(), dressed.faces, colors=dressed.colors)


def rigged_glb(path: str | pathlib.Path, model, params, dressed=None, pose=None, semantic_colors: bool = True, body: bool = True) -> pathlib.Path:
    """Write the rigged body (and/or dressed surface) for showing: ``params``' shape, the pose
    of ``pose`` (default ``params``'). Returns ``path``."""
    from humanfield.io.gltf import write_rigged_body

    write_rigged_body(path, model, params, dressed=dressed, pose=pose, semantic_colors=semantic_colors, body=body)
    return pathlib.Path(path)


def mesh_glb(mesh, color: tuple[int, int, int] | None = None) -> bytes:
    """A static mesh (body world) as GLB bytes in glTF's Y-up frame (so it is placed like the
    rigged files, with :data:`GLB_TO_WORLD_WXYZ`), with vertex colours when it has them."""
    import trimesh

    from humanfield.io.gltf import C

    v = mesh.vertices.detach().double().cpu().numpy() @ C[:3, :3].T
    tm = trimesh.Trimesh(v, mesh.faces.cpu().numpy(), process=False)
    if mesh.colors is not None:
        c = mesh.colors.detach().cpu().numpy()
        c = (np.clip(c, 0, 1) * 255).astype(np.uint8) if c.dtype.kind == "f" else c.astype(np.uint8)
        tm.visual.vertex_colors = np.concatenate([c[:, :3], np.full((len(c), 1), 255, np.uint8)], 1)
    elif color is not None:
        tm.visual.vertex_colors = np.tile(np.array([*color, 255], np.uint8), (len(v), 1))
    return trimesh.exchange.gltf.export_glb(trimesh.Scene(tm))
