"""Training examples for the learned scan start: people in real poses as a scanner or a depth
camera sees them, with the truth of every point.

Every batch ``i`` is a pure function of (config, seed, i), so a resumed training run sees the
same examples as an uninterrupted one.

People: frames of the pose set's ``split`` subjects (mirrored, ``perturb`` radians of noise,
``limb_mix`` as in :func:`humanfield.data.poses.mocap_poses`), any yaw, on shapes from Anny's
population model (children included), a share of them in the hand-set sampler's poses
(``uniform_fraction``), a share sat down on a chair (``sitting``: the frame's upper body on
flexed hips and knees) and a share lying (``lying``: the root turned 50-100 degrees about a
horizontal axis; the pose set's subjects hardly ever sit or lie), ``dressed`` of them in the engine's outfits
(:data:`humanfield.data.engine.OUTFITS`: shirts, jackets, trousers, skirts, dresses, hoods,
short and long hair).

Views: a full scan (area-uniform points on the surface), or with probability ``single_view``
what one sensor sees (a z-buffer of a dense sampling from a random direction around the person,
from a little below to well above). Then sensor noise, holes and outliers.

Every point carries the body's truth: the semantics code of the skin point under it (the
rest-pose position of that point of the mean body, in [0, 1]^3, as
:attr:`humanfield.body.BodyOutput.semantics`; under clothes, the skin point the garment
covers) and its part label.
"""

from __future__ import annotations

import dataclasses
import math

import torch

from humanfield.body.params import BodyParams


@dataclasses.dataclass(frozen=True)
class ScanDataConfig:
    """What the examples hold. Lengths in metres, angles in degrees.

    Attributes:
        points: points per example (the network's input).
        batch_size: examples per batch.
        split: pose-set subjects ("train"; "val" / "test" for held-out sets).
        uniform_fraction: share of people in the hand-set sampler's poses.
        sitting: share of people sat on a chair (hips 1.2-1.7 rad, knees 1.2-1.9 rad).
        lying: share of people lying (root turned 50-100 degrees about a horizontal axis).
        perturb, limb_mix: as :func:`humanfield.data.poses.mocap_poses`.
        dressed: probability that a person is dressed.
        single_view: probability of a single depth view instead of a full scan.
        elevation: range of the sensor's elevation (single views).
        noise: range of the sensor noise's standard deviation (per example).
        holes: most holes per example (radius 3-10 cm), each example with probability 0.5.
        outliers: largest fraction of outliers (uniform in the padded box), with probability 0.5.
    """

    points: int = 2048
    batch_size: int = 8
    split: str = "train"
    uniform_fraction: float = 0.15
    sitting: float = 0.0
    lying: float = 0.0
    perturb: float = 0.03
    limb_mix: float = 0.3
    dressed: float = 0.5
    single_view: float = 0.5
    elevation: tuple[float, float] = (-15.0, 40.0)
    noise: tuple[float, float] = (0.0, 0.004)
    holes: int = 4
    outliers: float = 0.03

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ScanDataConfig":
        d = dict(d)
        for k in ("elevation", "noise"):
            if k in d:
                d[k] = tuple(d[k])
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown scan-data options: {sorted(unknown)}")
        return cls(**d)


@dataclasses.dataclass
class ScanBatch:
    """B examples in the body world (metres, Z up; each person on the ground, centred).

    Attributes:
        points: (B, N, 3) what the sensor gave.
        codes: (B, N, 3) semantics code of each point's skin point (outliers: their nearest skin point's).
        part: (B, N) part label of that skin point.
        outlier: (B, N) bool, the point is an outlier.
        params: the true bodies (B).
        vertices: (B, V, 3) the true (naked) bodies' vertices.
        dressed: (B,) bool; single: (B,) bool (a single view).
    """

    points: torch.Tensor
    codes: torch.Tensor
    part: torch.Tensor
    outlier: torch.Tensor
    params: BodyParams
    vertices: torch.Tensor
    dressed: torch.Tensor
    single: torch.Tensor


def people(model, config: ScanDataConfig, count: int, seed: int) -> BodyParams:
    """``count`` people standing on the ground, centred (a pure function of the seed)."""
    from humanfield.body.sampler import sample_bodies
    from humanfield.data.poses import _on_ground, chair_pose, lying_orient, mocap_poses, population_shapes

    g = torch.Generator().manual_seed(int(seed) * 4 + 1)
    uni = torch.rand(count, generator=g) < config.uniform_fraction
    orient, pose, _ = mocap_poses(model, count, seed=int(seed) * 4 + 2, split=config.split, perturb=config.perturb, limb_mix=config.limb_mix)
    if bool(uni.any()):
        s = sample_bodies(model, count, seed=int(seed) * 4 + 3)
        orient = torch.where(uni[:, None], s.global_orient.to(orient.dtype), orient)
        pose = torch.where(uni[:, None, None], s.body_pose.to(pose.dtype), pose)
    if config.sitting or config.lying:  # a generator of their own: the draws above are unchanged
        h = torch.Generator().manual_seed(int(seed) * 4 + 5)
        sit, lie, u = torch.rand(count, generator=h) < config.sitting, torch.rand(count, generator=h) < config.lying, torch.rand(count, 4, generator=h)
        pose = chair_pose(model, pose, 1.2 + 0.5 * u[:, 0], 1.2 + 0.7 * u[:, 1], sit)
        orient = lying_orient(orient, torch.deg2rad(50 + 50 * u[:, 2]), 2 * math.pi * u[:, 3], lie)
    return _on_ground(model, orient, pose, population_shapes(model, count, seed=int(seed) * 4 + 4))


def _visible(points: torch.Tensor, direction: torch.Tensor, pixel: float = 0.012, depth_tol: float = 0.015) -> torch.Tensor:
    """(N,) bool: the points (N, 3) an orthographic sensor looking along ``direction`` (3,) sees
    (nearest in their ``pixel``-sized cell, within ``depth_tol``)."""
    d = torch.nn.functional.normalize(direction, dim=0)
    up = torch.tensor([0.0, 0.0, 1.0], dtype=points.dtype)
    right = torch.nn.functional.normalize(torch.linalg.cross(d, up), dim=0)
    upv = torch.linalg.cross(right, d)
    u = torch.floor(points @ right / pixel).long()
    v = torch.floor(points @ upv / pixel).long()
    depth = points @ d
    u, v = u - u.min(), v - v.min()
    cell = u * (int(v.max()) + 1) + v
    best = torch.full((int(cell.max()) + 1,), float("inf"), dtype=points.dtype).scatter_reduce(0, cell, depth, reduce="amin")
    return depth <= best[cell] + depth_tol


def make_batch(model, config: ScanDataConfig, seed: int, index: int) -> ScanBatch:
    """Batch ``index`` of the stream ``seed`` (a pure function of both and the config)."""
    from humanfield.data.engine import OUTFITS, _vertex_normals, outfit_offsets
    from humanfield.geometry.sampling import sample_surface

    key = int(seed) * 1_000_003 + int(index)
    g = torch.Generator().manual_seed(key)
    B, N = config.batch_size, config.points
    params = people(model, config, B, key)
    with torch.no_grad():
        out = model(params)
    faces = out.faces
    sem, part_v = model.semantics, out.part
    normals = _vertex_normals(out.vertices, faces)
    pts, codes, parts, outl, dressed, single = [], [], [], [], [], []
    for b in range(B):
        v = out.vertices[b]
        dress = bool(torch.rand(1, generator=g) < config.dressed)
        if dress:
            outfit = OUTFITS[int(torch.randint(len(OUTFITS), (1,), generator=g))]
            scale = 0.7 + 0.6 * float(torch.rand(1, generator=g))
            v = v + outfit_offsets(outfit, part_v, sem, faces, scale)[:, None] * normals[b]
        one = bool(torch.rand(1, generator=g) < config.single_view)
        dense = 6 * N if one else 2 * N
        p, n, fidx, bary = sample_surface(v, faces, dense, generator=g)
        corner = faces[fidx]
        c = (bary[..., None] * sem[corner]).sum(1)
        lab = part_v[corner.gather(1, bary.argmax(1, keepdim=True))[:, 0]]
        keep = torch.ones(dense, dtype=torch.bool)
        if one:
            yaw = 2 * math.pi * float(torch.rand(1, generator=g))
            el = math.radians(config.elevation[0] + (config.elevation[1] - config.elevation[0]) * float(torch.rand(1, generator=g)))
            direction = -torch.tensor([math.cos(el) * math.cos(yaw), math.cos(el) * math.sin(yaw), math.sin(el)])
            keep = _visible(p, direction)
        if config.holes and float(torch.rand(1, generator=g)) < 0.5:
            for _ in range(int(torch.randint(1, config.holes + 1, (1,), generator=g))):
                centre = p[keep][int(torch.randint(int(keep.sum()), (1,), generator=g))]
                radius = 0.03 + 0.07 * float(torch.rand(1, generator=g))
                keep &= (p - centre).norm(dim=-1) > radius
        idx = torch.nonzero(keep)[:, 0]
        idx = idx[torch.randint(idx.numel(), (N,), generator=g)] if idx.numel() < N else idx[torch.randperm(idx.numel(), generator=g)[:N]]
        p, n, c, lab = p[idx], n[idx], c[idx], lab[idx]
        sigma = config.noise[0] + (config.noise[1] - config.noise[0]) * float(torch.rand(1, generator=g))
        p = p + sigma * torch.randn(N, 3, generator=g)
        o = torch.zeros(N, dtype=torch.bool)
        if config.outliers and float(torch.rand(1, generator=g)) < 0.5:
            k = int(config.outliers * float(torch.rand(1, generator=g)) * N)
            if k:
                lo, hi = v.amin(0) - 0.1, v.amax(0) + 0.1
                p[:k] = lo + (hi - lo) * torch.rand(k, 3, generator=g)
                near = torch.cdist(p[:k], out.vertices[b]).argmin(1)
                c[:k], lab[:k], o[:k] = sem[near], part_v[near], True
        perm = torch.randperm(N, generator=g)
        pts.append(p[perm]), codes.append(c[perm]), parts.append(lab[perm]), outl.append(o[perm])
        dressed.append(dress), single.append(one)
    return ScanBatch(torch.stack(pts).float(), torch.stack(codes).float(), torch.stack(parts), torch.stack(outl), params,
                     out.vertices.float(), torch.tensor(dressed), torch.tensor(single))  # fmt: skip
