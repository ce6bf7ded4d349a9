"""Synthetic scans with known truth, for tests and benchmarks.

A random plausible body (the sampler) is turned into a field, optionally dressed (garments as
per-part offsets of the body field, hair as an offset over the top and back of the head) or
given a limb difference (a forearm or lower leg cut by a plane and capped), re-meshed by octree
marching cubes (so the vertex order says nothing about the body model's), noised along the
normals, given holes, and placed in a random frame: units (m, cm or mm), up axis (Z or Y),
facing direction and offset.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import torch

from humanfield.body import BodyParams, sample_bodies
from humanfield.body.parts import PART_NAMES
from humanfield.fields import MeshField
from humanfield.fields.base import Field, FieldSample
from humanfield.fields.combinators import CutField, OffsetField
from humanfield.geometry.mesh import Mesh
from humanfield.geometry.transform import Similarity, rotation_about

Kind = Literal["naked", "dressed", "limb"]

P = {name: i for i, name in enumerate(PART_NAMES)}

# Garments: part -> thickness (metres). Each outfit is a union of these.
SHIRT = {"torso": 0.012, "neck": 0.004, "upperarm_l": 0.012, "upperarm_r": 0.012, "pelvis": 0.012}
TROUSERS = {"pelvis": 0.015, "upperleg_l": 0.015, "upperleg_r": 0.015, "lowerleg_l": 0.012, "lowerleg_r": 0.012}
DRESS = {"torso": 0.012, "pelvis": 0.05, "upperleg_l": 0.06, "upperleg_r": 0.06}
OUTFITS = {"shirt+trousers": (SHIRT, TROUSERS), "dress": (DRESS,), "shirt+trousers+hair": (SHIRT, TROUSERS)}
HAIR = 0.025


@dataclasses.dataclass
class SyntheticScan:
    """A scan with its truth.

    Attributes:
        mesh: the scan (scan frame: ``to_scan`` applied, e.g. millimetres and Y up).
        params: the true body parameters (body world).
        vertices: (V, 3) true body vertices, body world, metres.
        joints: (J + 1, 3) true joints, body world.
        to_scan: body world -> scan frame.
        kind: naked, dressed or limb; outfit: the garments (dressed) or the removed limb (limb).
        max_offset: the largest garment thickness (metres; 0 when naked).
        field: the field the scan was extracted from (body world; dressed or cut).
    """

    mesh: Mesh
    params: BodyParams
    vertices: torch.Tensor
    joints: torch.Tensor
    to_scan: Similarity
    kind: str
    outfit: str
    max_offset: float
    field: Field


def garment_offset(outfit: str, semantics_hair: bool):
    """An offset function (FieldSample -> (B, N) metres) for an outfit name."""
    table = torch.zeros(len(PART_NAMES), dtype=torch.float64)
    for garment in OUTFITS[outfit]:
        for part, thick in garment.items():
            table[P[part]] = max(float(table[P[part]]), thick)

    def offset(s: FieldSample) -> torch.Tensor:
        off = table.to(s.sdf)[s.part]
        if semantics_hair:
            # Hair over the top and the back of the head (semantics: z up, y towards the back).
            c = s.semantics
            on_head = (s.part == P["head"]) & (c[..., 2] > 0.93) & ((c[..., 1] > 0.45) | (c[..., 2] > 0.97))
            off = torch.where(on_head, torch.full_like(off, HAIR), off)
        return off

    return offset


def make_scan(
    model,
    seed: int = 0,
    kind: Kind = "naked",
    resolution: int = 160,
    noise: float = 0.001,
    holes: int = 0,
    frame: Literal["random", "body"] = "random",
    adult_fraction: float = 0.75,
    pose_scale: float = 0.6,
    poses: str = "uniform",
    split: str = "test",
    local_spread: float = 0.0,
) -> SyntheticScan:
    """A synthetic scan of a random body (seeded; same seed, same scan).

    Args:
        kind: "naked", "dressed" (a random outfit) or "limb" (a forearm or lower leg cut off).
        resolution: marching-cubes cells across the body's box (128-256 as in the issue).
        noise: standard deviation (metres) of vertex noise along the normals.
        holes: number of holes (faces removed within 3-6 cm of random surface points).
        frame: "random" puts the scan in random units, up axis, yaw and offset; "body" keeps
            the body world (metres, Z up).
        pose_scale: the sampler's joint ranges are scaled by this (0.6: the poses people
            are scanned in; 1.0: the sampler's full ranges, with crossed and raised legs).
        poses: "uniform" (the hand-set sampler, as above) or "mocap" (a mocap pose of the pose
            set's ``split``, by default the held-out test subjects, and a person from Anny's
            population model), or "hard:KIND" (a held-out frame in a hard pose, KIND one of
            ``humanfield.data.poses.HARD_POSES``: arms_up, knee_raised, crouch, sitting, lying).
        local_spread: with a model that has local modifiers ("anny-local"), draw each from
            0.5 + local_spread N(0, 1), clamped to [0.1, 0.9] (a body outside the phenotypes'
            space: the case of a scan of a real person, or of another body model).
    """
    from humanfield.body.sampler import SamplerConfig
    from humanfield.extract import extract_mesh
    from humanfield.geometry import vertex_normals

    g = torch.Generator().manual_seed(int(seed) * 7919 + 17)
    if poses == "uniform":
        params = sample_bodies(model, 1, seed=seed, config=SamplerConfig(adult_fraction=adult_fraction, pose_scale=pose_scale))
    elif poses.startswith("hard:"):
        from humanfield.data.poses import hard_people

        p = hard_people(model, poses.split(":", 1)[1], 1, seed=seed)
        params = BodyParams(p.global_orient, p.body_pose, torch.zeros_like(p.transl), p.shape, p.model)
    else:
        from humanfield.data.poses import sample_people

        p = sample_people(model, 1, seed=seed, poses=poses, split=split, yaw_range=0.0)
        params = BodyParams(p.global_orient, p.body_pose, torch.zeros_like(p.transl), p.shape, p.model)
    local = getattr(model, "local_names", [])
    if local_spread > 0 and local:
        k = len(model.shape_names) - len(local)
        shape = params.shape.clone()
        draw = 0.5 + local_spread * torch.randn(shape.shape[0], len(local), generator=torch.Generator().manual_seed(int(seed) + 104729))
        shape[:, k:] = draw.clamp(0.1, 0.9).to(shape.dtype)
        params = BodyParams(params.global_orient, params.body_pose, params.transl, shape, params.model)
    with torch.no_grad():
        out = model(params)
    body = MeshField.from_body(out)
    field: Field = body
    outfit, max_offset = "", 0.0
    if kind == "dressed":
        names = list(OUTFITS)
        outfit = names[int(torch.randint(len(names), (1,), generator=g))]
        hair = outfit.endswith("hair")
        max_offset = max(max(t.values()) for t in OUTFITS[outfit]) if not hair else max(HAIR, max(max(t.values()) for t in OUTFITS[outfit]))
        field = OffsetField(body, garment_offset(outfit, hair), max_offset)
    elif kind == "limb":
        arm = bool(torch.rand(1, generator=g) < 0.5)
        side = "L" if torch.rand(1, generator=g) < 0.5 else "R"
        names = ["root"] + model.joint_names
        if arm:
            a, b, parts, outfit = f"lowerarm01.{side}", f"wrist.{side}", ("lowerarm", "hand"), f"forearm_{side.lower()}"
        else:
            a, b, parts, outfit = f"lowerleg01.{side}", f"foot.{side}", ("lowerleg", "foot"), f"lowerleg_{side.lower()}"
        ja, jb = out.joints[0, names.index(a)], out.joints[0, names.index(b)]
        frac = 0.35 + 0.3 * float(torch.rand(1, generator=g))
        point = ja + frac * (jb - ja)
        labels = [P[f"{p}_{side.lower()}"] for p in parts]
        field = CutField(body, point.double(), (jb - ja).double(), labels)
    elif kind != "naked":
        raise ValueError(f"kind must be naked, dressed or limb, got {kind!r}")

    mesh = extract_mesh(field, resolution, method="octree", with_semantics=False).mesh
    v, f = mesh.vertices.double(), mesh.faces
    if noise > 0:
        n = vertex_normals(v, f)
        v = v + n * noise * torch.randn(v.shape[0], 1, generator=g, dtype=torch.float64)
    for _ in range(holes):
        centre = v[int(torch.randint(v.shape[0], (1,), generator=g))]
        radius = 0.03 + 0.03 * float(torch.rand(1, generator=g))
        far = ((v[f].mean(1) - centre).norm(dim=-1) > radius)
        f = f[far]
    used = torch.unique(f)
    remap = torch.full((v.shape[0],), -1, dtype=torch.long)
    remap[used] = torch.arange(used.numel())
    v, f = v[used], remap[f]

    if frame == "random":
        units = [1.0, 100.0, 1000.0][int(torch.randint(3, (1,), generator=g))]
        yaw = 2 * math.pi * float(torch.rand(1, generator=g))
        R = rotation_about((0, 0, 1), yaw)
        if torch.rand(1, generator=g) < 0.5:  # Y-up convention (x, y, z) -> (x, z, -y)
            R = torch.tensor([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]], dtype=torch.float64) @ R
        t = (torch.rand(3, generator=g, dtype=torch.float64) - 0.5) * 2.0 * units
        to_scan = Similarity(units, R, t)
    else:
        to_scan = Similarity.identity()
    return SyntheticScan(
        mesh=Mesh(to_scan.apply(v), f),
        params=params,
        vertices=out.vertices[0].double(),
        joints=out.joints[0].double(),
        to_scan=to_scan,
        kind=kind,
        outfit=outfit,
        max_offset=max_offset,
        field=field,
    )


def partial_view(
    scan: SyntheticScan, yaw_deg: float = 0.0, size: int = 160, noise: float = 0.002, outliers: float = 0.01, seed: int = 0
) -> tuple[torch.Tensor, torch.Tensor]:
    """A single-view depth point cloud (M, 3) of the scan, in the scan's frame, and the sensor
    position (3,) in that frame: the surface visible from a camera at ``yaw_deg`` (body
    world), depth noise along the rays, and a fraction of ``outliers`` spread over the box."""
    from humanfield.render import render
    from humanfield.render.views import view_cameras

    g = torch.Generator().manual_seed(seed)
    fld = MeshField(scan.to_scan.inverse().apply(scan.mesh.vertices), scan.mesh.faces)
    cam = view_cameras(fld, yaw_deg, width=size, fov=35.0)
    res = render(fld, cam, with_semantics=False)
    pts = res.points[0][res.hit[0]].double()
    o = cam.center[0].double()
    d = torch.nn.functional.normalize(pts - o, dim=-1)
    pts = pts + d * noise * torch.randn(pts.shape[0], 1, generator=g, dtype=torch.float64)
    k = int(outliers * pts.shape[0])
    if k:
        lo, hi = fld.bounds[0].double()
        pts = torch.cat([pts, lo + (hi - lo) * torch.rand(k, 3, generator=g, dtype=torch.float64)])
    return scan.to_scan.apply(pts), scan.to_scan.apply(o[None])[0]


# ---------------------------------------------------------------------------------- photos
SKIN = [(200, 170, 150), (150, 110, 90), (225, 195, 175), (110, 80, 60)]
BACKGROUNDS = [(90, 100, 110), (200, 200, 200), (40, 40, 40), (120, 140, 110)]


@dataclasses.dataclass
class SyntheticPhoto:
    """A render of a random body with its truth (for the photo pipeline's tests and benchmarks).

    Attributes:
        rgb: (H, W, 3) uint8 shaded render (clay in a skin tone over a flat background).
        mask: (H, W) bool, the body's pixels.
        camera: the camera it was rendered with (the photo camera: origin, looking along +Y).
        params: true body parameters; vertices (V, 3) and keypoints (K, 3) COCO-17 world.
        outfit: the garments (names of :data:`humanfield.data.engine.GARMENTS` and hair), ()
            when naked; dressed_vertices: (V, 3) the dressed surface (the body's vertices
            when naked).
    """

    rgb: object
    mask: object
    camera: object
    params: BodyParams
    vertices: torch.Tensor
    coco17: torch.Tensor
    outfit: tuple = ()
    dressed_vertices: torch.Tensor | None = None


def make_photo(
    model, seed: int, size: int = 512, fov: float = 55.0, yaw_range: float = math.pi / 2, pose_scale: float = 0.6,
    poses: str = "uniform", split: str = "test", turn: float = 0.0, outfit: tuple[str, ...] | None = None,
) -> SyntheticPhoto:
    """Render body ``seed`` (yaw within +-``yaw_range``) 2.5-4 m in front of a ``fov``-degree
    camera, framed in the image, in one of four skin tones and backgrounds.

    ``poses``: "uniform" (the hand-set sampler at ``pose_scale``, its phenotypes) or "mocap"
    (a real pose of the pose set's ``split`` and a person from Anny's population model; see
    :func:`humanfield.data.poses.sample_people`). ``turn``: radians added to the person's yaw
    (about the vertical), the rest of the photo kept: the same person seen from another side.
    ``outfit``: garments of the training-data engine (e.g. ``("shirt", "skirt", "long_hair")``,
    :data:`humanfield.data.engine.OUTFITS`) as offsets along the skin's smoothed normals; the
    clothes and hair are drawn in a cloth colour, the skin that shows in the skin tone."""
    from humanfield.body.sampler import SamplerConfig
    from humanfield.geometry.camera import Camera
    from humanfield.render import render
    from humanfield.render.images import shaded_picture

    g = torch.Generator().manual_seed(int(seed) + 7919)
    if poses == "uniform":
        params = sample_bodies(model, 1, seed=seed, config=SamplerConfig(pose_scale=pose_scale, yaw_range=yaw_range))
    else:
        from humanfield.data.poses import sample_people

        params = sample_people(model, 1, seed=seed, poses=poses, split=split, yaw_range=yaw_range)
    if turn:
        from humanfield.geometry.rotations import rotmat_to_rotvec, rotvec_to_rotmat

        Rz = rotvec_to_rotmat(torch.tensor([[0.0, 0.0, float(turn)]], dtype=params.global_orient.dtype))
        go = rotmat_to_rotvec(Rz @ rotvec_to_rotmat(params.global_orient))
        params = BodyParams(go, params.body_pose, params.transl, params.shape, params.model)
    cam = Camera.photo(size, size, Camera.focal_from_fov(fov, size))
    depth = 2.5 + 1.5 * float(torch.rand(1, generator=g))
    off = (torch.rand(2, generator=g) - 0.5) * 0.1 * depth
    with torch.no_grad():
        out = model(params)
        c = 0.5 * (out.vertices[0].amin(0) + out.vertices[0].amax(0))
        shift = torch.tensor([float(off[0]), depth, float(off[1])]) - c
    params = BodyParams(params.global_orient, params.body_pose, params.transl + shift, params.shape, params.model)
    with torch.no_grad():
        out = model(params)
    if not outfit:
        res = render(MeshField(out.vertices[0], out.faces), cam, with_semantics=False)
        rgb = shaded_picture(res, colour=SKIN[seed % len(SKIN)], background=BACKGROUNDS[(seed // 4) % len(BACKGROUNDS)])
        return SyntheticPhoto(rgb, res.hit[0].numpy(), cam, params, out.vertices[0], out.keypoints["coco17"][0], (), out.vertices[0])
    import numpy as np

    from humanfield.data.engine import CLOTH, _vertex_normals, outfit_offsets
    from humanfield.render.images import lighting
    from humanfield.render.raster import render_mesh

    v = out.vertices[0].float()
    off = outfit_offsets(tuple(outfit), model.part, model.semantics, model.faces)
    dressed = v + _vertex_normals(v[None], model.faces)[0] * off[:, None]
    cloth = torch.tensor(CLOTH[(seed // 2) % len(CLOTH)], dtype=torch.float32)
    skin = torch.tensor(SKIN[seed % len(SKIN)], dtype=torch.float32)
    covered = (off > 0.003).float()[:, None]  # the smoothed offsets fade over a few millimetres
    colour = covered * cloth + (1 - covered) * skin
    res = render_mesh(dressed, model.faces, cam, semantics=colour / 255.0)
    hit = res.hit[0].numpy()
    img = lighting(res, 0)[..., None] * res.semantics[0].numpy() * 255.0
    bg = np.asarray(BACKGROUNDS[(seed // 4) % len(BACKGROUNDS)], np.float64)
    rgb = np.where(hit[..., None], img, bg).clip(0, 255).astype(np.uint8)
    return SyntheticPhoto(rgb, hit, cam, params, out.vertices[0], out.keypoints["coco17"][0], tuple(outfit), dressed)
