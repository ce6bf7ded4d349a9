"""DeepHuman's semantic volume: a body voxelised in camera space, each occupied voxel carrying
the semantics code of the nearest body point (DeepHuman supplementary §B).

Occupancy comes from exact ray parity along the grid's depth lines: every column of voxels is
one ray along the camera's z axis, cast repeatedly through the mesh (warp's BVH), each crossing
counted +1 entering and -1 leaving (by the hit triangle's normal), so overlapping body parts
(an arm against the torso) stay filled. Only the occupied voxels then query the field for their
nearest semantics. A 128 x 192 x 128 grid takes well under a second, where querying the signed
distance at all 3.1 M voxel centres would take several.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from humanfield.geometry.camera import Camera

DEEPHUMAN_SHAPE = (128, 192, 128)  # (x, y, z) = (width, height, depth) in voxels


@dataclasses.dataclass
class SemanticVolume:
    """A voxel grid in camera space (OpenCV axes: x right, y down, z forward), index [x, y, z].

    Attributes:
        occupancy: (X, Y, Z) bool, inside the body.
        semantics: (X, Y, Z, 3) float32 code in [0, 1] (0 outside).
        origin: (3,) camera-space centre of voxel [0, 0, 0] (metres).
        voxel_size: edge length (metres; cubic voxels).
        camera: the camera whose frame the grid lives in.
    """

    occupancy: np.ndarray
    semantics: np.ndarray
    origin: np.ndarray
    voxel_size: float
    camera: Camera

    def centres(self) -> np.ndarray:
        """(X, Y, Z, 3) camera-space voxel centres."""
        idx = np.stack(np.meshgrid(*[np.arange(n) for n in self.occupancy.shape], indexing="ij"), -1)
        return self.origin + self.voxel_size * idx

    def save(self, path) -> None:
        """Compressed .npz: occupancy (uint8), semantics (uint8, code x 255), origin, voxel_size,
        the camera (K, R, t, width, height) and a description of the axes."""
        from humanfield.io import atomic_path

        cam = self.camera.to_dict()
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as fh:
                np.savez_compressed(
                    fh,
                    occupancy=self.occupancy.astype(np.uint8),
                    semantics=np.round(self.semantics * 255).astype(np.uint8),
                    origin=self.origin.astype(np.float64),
                    voxel_size=np.float64(self.voxel_size),
                    K=np.array(cam["K"]),
                    R=np.array(cam["R"]),
                    t=np.array(cam["t"]),
                    image_size=np.array([cam["width"], cam["height"]]),
                    axes=np.array(
                        "index [x, y, z]; voxel centre = origin + voxel_size * index, in camera space "
                        "(OpenCV: x right, y down, z forward; world = R^T (p - t)); semantics = code * 255"
                    ),
                )


def semantic_volume(
    vertices: torch.Tensor,
    faces: torch.Tensor,
    semantics: torch.Tensor,
    camera: Camera,
    shape: tuple[int, int, int] = DEEPHUMAN_SHAPE,
    margin: float = 0.05,
) -> SemanticVolume:
    """Voxelise a closed body mesh (world, metres) in ``camera``'s frame.

    The grid is axis-aligned in camera space, cubic voxels, centred on the body's camera-space
    box and sized so that the box plus ``margin`` (a fraction per side) fits along every axis.
    Not differentiable.
    """
    from humanfield.fields import MeshField

    if len(shape) != 3 or min(shape) < 2:
        raise ValueError(f"volume shape must be three sizes >= 2, got {shape}")
    cam = camera.to(dtype=torch.float32)[0:1]
    v = vertices.detach().float().reshape(-1, 3)
    pc = cam.world_to_camera(v[None])[0]
    lo, hi = pc.amin(0), pc.amax(0)
    n = torch.tensor(shape, dtype=torch.float32)
    voxel = float(((hi - lo) * (1 + 2 * margin) / (n - 1)).max())
    centre = 0.5 * (lo + hi)
    origin = centre - 0.5 * (n - 1) * voxel
    field = MeshField(v, faces, semantics=semantics.float())

    nx, ny, nz = shape
    ix, iy = torch.meshgrid(torch.arange(nx), torch.arange(ny), indexing="ij")
    cols = torch.stack([origin[0] + voxel * ix.reshape(-1), origin[1] + voxel * iy.reshape(-1)], -1)
    z0 = float(origin[2]) - voxel
    start_c = torch.cat([cols, torch.full((cols.shape[0], 1), z0)], -1)
    R, t = cam.R[0], cam.t[0]
    o = (start_c - t) @ R  # world origins of the depth lines
    d = R[2].expand_as(o).contiguous()  # camera +z in world coordinates
    length = voxel * (nz + 2)
    hits, signs = [], []
    t_cur = torch.zeros(o.shape[0])
    active = torch.ones(o.shape[0], dtype=torch.bool)
    for _ in range(64):  # crossings per line; bodies have a handful
        idx = torch.nonzero(active).flatten()
        if idx.numel() == 0:
            break
        oo = o[idx] + t_cur[idx, None] * d[idx]
        th = field.ray_cast(oo[None], d[idx][None], torch.full((1, idx.numel()), length))[0]
        hit = torch.isfinite(th) & (t_cur[idx] + th < length)
        idx, th = idx[hit], th[hit]
        tt = t_cur[idx] + th
        p = o[idx] + tt[:, None] * d[idx]
        _, nrm = field.sdf_and_normal(p[None])
        s = torch.where((nrm[0] * d[idx]).sum(-1) < 0, 1, -1)
        h = torch.full((o.shape[0],), float("inf"))
        h[idx] = tt
        sg = torch.zeros(o.shape[0], dtype=torch.long)
        sg[idx] = s
        hits.append(h)
        signs.append(sg)
        active = torch.zeros_like(active)
        active[idx] = True
        t_cur = torch.where(active, torch.nan_to_num(h, posinf=0.0) + 1e-5, t_cur)
    occ = torch.zeros(o.shape[0], nz, dtype=torch.bool)
    if hits:
        H = torch.stack(hits, 1)  # (cols, K)
        S = torch.stack(signs, 1)
        tz = voxel * (torch.arange(nz) + 1.0)  # voxel centres' distance from the line start
        # A crossing counts for every voxel centre past it: add its sign at the first such
        # voxel and sum along the line (a (cols, Z) cumulative sum instead of (cols, K, Z)).
        first = torch.searchsorted(tz, H.contiguous(), right=True).clamp(max=nz)  # nz: past the end (or no hit)
        steps = torch.zeros(o.shape[0], nz + 1, dtype=torch.long).scatter_add_(1, first, S)
        occ = steps.cumsum(1)[:, :nz] > 0
    occ = occ.reshape(nx, ny, nz)
    sem = torch.zeros(nx, ny, nz, 3)
    inside = torch.nonzero(occ)
    if inside.numel():
        pts_c = origin + voxel * inside.float()
        pts_w = (pts_c - t) @ R
        q = field.query_outside(pts_w[None], with_semantics=True)
        sem[occ] = q.semantics[0].float().clamp(0, 1)
    return SemanticVolume(occ.numpy(), sem.numpy(), origin.numpy().astype(np.float64), voxel, camera[0:1])
