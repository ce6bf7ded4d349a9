"""The training-data engine: seeded, batched, resumable synthetic examples for the learned
models (ImpHMR's regressor, DeepHuman's vol2vol), usable from a PyTorch ``DataLoader``.

Every batch ``i`` of an engine is a pure function of (config, seed, i): a DataLoader with any
number of workers, or a run resumed at batch ``i``, sees exactly the same examples.

People: real poses of the pose set's *training subjects* (mirrored at random, perturbed by a
little Gaussian noise), phenotypes from Anny's population model, optionally dressed
(:data:`GARMENTS`: shirt, trousers, loose trousers, jacket, hood, skirt, dress, short and long
hair, as per-vertex offsets along smoothed normals of the posed skin).

Cameras like phone photos (:class:`CameraRanges`): field of view, the person's share of the
frame (hence distance), camera height and tilt (looking at the person from eye level, a little
above or below), roll, and with some probability an off-centre framing that truncates the
person at the border.

Outputs per example, on request (:data:`OUTPUTS`): ``mask``, ``keypoints`` (BlazePose-33 as a
detector would report them: the detector-calibrated landmarks with the per-landmark error,
confidence, dropout and left-right swap statistics measured by running mediapipe on renders,
``scripts/calibrate_detector_noise.py``), ``world`` (with ``keypoints``: the detector's metric
3D landmarks, ``keypoints_world`` about the hips in camera axes, with the errors measured the
same way, and ``keypoints_world_ok``), ``heatmaps``, ``depth``, ``normals``,
``semantic_map``, ``image`` (shaded, skin tone over a background), ``semantic_volume`` and
``occupancy`` (DeepHuman's 128 x 192 x 128 camera-space grid: the naked body's occupancy and
nearest-point semantics, and the true, possibly dressed, occupancy on the same grid) and
``vertices`` (the person's surface in the world, dressed where dressed).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import pathlib

import torch

from humanfield.body.keypoints import BLAZEPOSE33_NAMES
from humanfield.body.model import standing_height
from humanfield.body.params import BodyParams
from humanfield.body.parts import PART_NAMES
from humanfield.geometry.camera import Camera

OUTPUTS = ("mask", "keypoints", "world", "heatmaps", "depth", "normals", "semantic_map", "image", "semantic_volume", "occupancy", "vertices")
P = {n: i for i, n in enumerate(PART_NAMES)}

# Garments: part -> thickness (m) at the part (per-vertex offsets, smoothed over the mesh).
GARMENTS: dict[str, dict[str, float]] = {
    "shirt": {"torso": 0.012, "neck": 0.004, "upperarm_l": 0.012, "upperarm_r": 0.012, "pelvis": 0.012},
    "jacket": {"torso": 0.03, "neck": 0.012, "upperarm_l": 0.028, "upperarm_r": 0.028, "lowerarm_l": 0.022, "lowerarm_r": 0.022, "pelvis": 0.025},
    "trousers": {"pelvis": 0.015, "upperleg_l": 0.015, "upperleg_r": 0.015, "lowerleg_l": 0.012, "lowerleg_r": 0.012},
    "loose_trousers": {"pelvis": 0.025, "upperleg_l": 0.035, "upperleg_r": 0.035, "lowerleg_l": 0.045, "lowerleg_r": 0.045},
    "skirt": {"pelvis": 0.04, "upperleg_l": 0.06, "upperleg_r": 0.06},
    "dress": {"torso": 0.012, "pelvis": 0.05, "upperleg_l": 0.07, "upperleg_r": 0.07},
}
OUTFITS: tuple[tuple[str, ...], ...] = (
    ("shirt", "trousers"), ("shirt", "loose_trousers"), ("jacket", "trousers"), ("jacket", "loose_trousers", "hood"),
    ("shirt", "skirt", "long_hair"), ("dress", "short_hair"), ("dress", "long_hair"), ("shirt", "trousers", "short_hair"),
)  # fmt: skip
SKIN = [(200, 170, 150), (150, 110, 90), (225, 195, 175), (110, 80, 60)]
CLOTH = [(60, 70, 120), (150, 40, 40), (40, 100, 60), (200, 200, 190), (30, 30, 30), (180, 140, 60)]


@dataclasses.dataclass(frozen=True)
class CameraRanges:
    """Phone-photo cameras. Angles in degrees, lengths in metres.

    Attributes:
        fov: horizontal-or-vertical (the longer side) field of view range.
        fill: the person's height as a fraction of the image height.
        height: camera height above the ground.
        pitch_jitter: extra tilt added to looking at the person's middle.
        roll: camera roll range.
        truncation: probability of an off-centre framing that cuts part of the person off.
    """

    fov: tuple[float, float] = (40.0, 75.0)
    fill: tuple[float, float] = (0.55, 0.95)
    height: tuple[float, float] = (0.9, 1.8)
    pitch_jitter: float = 8.0
    roll: tuple[float, float] = (-8.0, 8.0)
    truncation: float = 0.15


@dataclasses.dataclass(frozen=True)
class EngineConfig:
    """What the engine makes.

    Attributes:
        width, height: image size (pixels).
        outputs: any of :data:`OUTPUTS`.
        batch_size: examples per batch (the engine's unit of work).
        split: pose-set subjects ("train"; "val"/"test" for evaluation sets).
        perturb: Gaussian noise (radians) on the driven joints.
        limb_mix: probability that each limb comes from another random frame
            (:func:`~humanfield.data.poses.mocap_poses`).
        dressed: probability that a person is dressed.
        detector_noise: "mediapipe" (calibrated statistics) or "none" (true landmarks).
        heatmap_stride, heatmap_sigma: heatmaps at (height/stride, width/stride), Gaussian of
            ``sigma`` heatmap pixels; missing landmarks give an empty map.
        volume_shape: (X, Y, Z) voxels of the camera-space volumes.
        volume_margin: fraction of padding around the person's box in the volumes.
        semantics_stride: the semantic volume's codes are looked up once per stride^3 block
            (:func:`volume_semantics`; 1: per voxel, about 4x slower).
        shading: how ``image`` is drawn: "person" (one colour per person under a fixed light,
            as the ImpHMR campaigns were trained) or "garments" (the clothes and hair in a cloth
            colour, the skin that shows in the skin tone, as :func:`~humanfield.data.synthetic.make_photo`
            draws them, under a random key light with a random ambient share and pixel noise of
            ``image_noise`` levels (std): what DeepHuman's image cue is trained on, see
            :func:`garment_shading`).
    """

    width: int = 128
    height: int = 128
    outputs: tuple[str, ...] = ("mask", "keypoints")
    batch_size: int = 16
    split: str = "train"
    perturb: float = 0.03
    limb_mix: float = 0.0
    dressed: float = 0.5
    detector_noise: str = "mediapipe"
    heatmap_stride: int = 4
    heatmap_sigma: float = 1.5
    volume_shape: tuple[int, int, int] = (128, 192, 128)
    volume_margin: float = 0.05
    semantics_stride: int = 2
    camera: CameraRanges = CameraRanges()
    shading: str = "person"
    image_noise: float = 3.0

    def __post_init__(self) -> None:
        if self.shading not in ("person", "garments"):
            raise ValueError(f"shading must be 'person' or 'garments', got {self.shading!r}")
        bad = [o for o in self.outputs if o not in OUTPUTS]
        if bad:
            raise ValueError(f"unknown engine outputs {bad} (available: {', '.join(OUTPUTS)})")
        if self.batch_size < 1 or self.width < 8 or self.height < 8:
            raise ValueError("batch_size must be >= 1 and the image at least 8 x 8")
        if self.detector_noise not in ("mediapipe", "none"):
            raise ValueError("detector_noise must be 'mediapipe' or 'none'")


def detector_noise_path() -> pathlib.Path:
    return pathlib.Path(__file__).resolve().parent / "assets" / "detector_noise.json"


@functools.lru_cache(maxsize=2)
def load_detector_noise(path: str | None = None) -> dict:
    """The measured detector statistics (see ``scripts/calibrate_detector_noise.py``)."""
    p = pathlib.Path(path) if path else detector_noise_path()
    if not p.exists():
        raise FileNotFoundError(f"{p}: detector statistics missing (run scripts/calibrate_detector_noise.py)")
    return json.loads(p.read_text())


def _smooth_vertex_values(values: torch.Tensor, faces: torch.Tensor, iterations: int = 6) -> torch.Tensor:
    """Average per-vertex values (V,) over one-ring neighbours, ``iterations`` times."""
    v = values.shape[0]
    e = torch.cat([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = torch.cat([e, e.flip(1)])
    deg = torch.zeros(v).index_add_(0, e[:, 0], torch.ones(e.shape[0]))
    x = values.clone()
    for _ in range(iterations):
        x = 0.5 * x + 0.5 * torch.zeros(v).index_add_(0, e[:, 0], x[e[:, 1]]) / deg.clamp_min(1)
    return x


def outfit_offsets(outfit: tuple[str, ...], part: torch.Tensor, semantics: torch.Tensor, faces: torch.Tensor, scale: float = 1.0) -> torch.Tensor:
    return _outfit_offsets(tuple(outfit), part, semantics, faces, float(scale)).clone()


@functools.lru_cache(maxsize=64)
def _outfit_offsets(outfit: tuple[str, ...], part: torch.Tensor, semantics: torch.Tensor, faces: torch.Tensor, scale: float) -> torch.Tensor:
    """(V,) garment thickness per vertex (metres) of an outfit: the thickest garment per part,
    hair over the head (semantics: z up, y towards the back), long hair also down the neck and
    upper back, a hood over the head's back and top; smoothed across part boundaries."""
    off = torch.zeros(part.shape[0])
    for g in outfit:
        if g in GARMENTS:
            table = torch.zeros(len(PART_NAMES))
            for p, t in GARMENTS[g].items():
                table[P[p]] = t
            off = torch.maximum(off, table[part])
    c = semantics
    head = part == P["head"]
    if "short_hair" in outfit or "long_hair" in outfit:
        hair = head & (c[:, 2] > 0.93) & ((c[:, 1] > 0.45) | (c[:, 2] > 0.97))
        off = torch.where(hair, torch.full_like(off, 0.025), off)
    if "long_hair" in outfit:
        back = (c[:, 1] > 0.5) & (c[:, 2] > 0.72) & (torch.abs(c[:, 0] - 0.5) < 0.12)
        off = torch.where(back & ~head, torch.maximum(off, torch.full_like(off, 0.03)), off)
        off = torch.where(head & (c[:, 1] > 0.5) & (c[:, 2] > 0.86), torch.maximum(off, torch.full_like(off, 0.04)), off)
    if "hood" in outfit:
        hood = head & ((c[:, 1] > 0.55) | (c[:, 2] > 0.95))
        off = torch.where(hood, torch.maximum(off, torch.full_like(off, 0.035)), off)
    return _smooth_vertex_values(off * scale, faces)


@functools.lru_cache(maxsize=4)
def _incidence(faces_key: tuple[int, int], faces: torch.Tensor) -> torch.Tensor:
    """Sparse (V, F) vertex-face incidence, for summing face values onto vertices."""
    V, F = faces_key
    rows = faces.reshape(-1)
    cols = torch.arange(F).repeat_interleave(3)
    return torch.sparse_coo_tensor(torch.stack([rows, cols]), torch.ones(3 * F), (V, F), check_invariants=True).coalesce()


def _vertex_normals(v: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """(B, V, 3) area-weighted vertex normals."""
    B, V = v.shape[:2]
    a, b, c = (v[:, faces[:, k]] for k in range(3))
    fn = torch.linalg.cross(b - a, c - a, dim=-1)  # (B, F, 3)
    A = _incidence((V, faces.shape[0]), faces)
    n = (A @ fn.permute(1, 0, 2).reshape(faces.shape[0], B * 3)).reshape(V, B, 3).permute(1, 0, 2)
    return torch.nn.functional.normalize(n, dim=-1)


class TrainingDataEngine:
    """Seeded batches of synthetic examples (see the module doc). ``batch(i)`` returns a dict of
    tensors with a leading batch dimension; ``len(engine)`` is unbounded in principle, the
    :class:`EngineDataset` view gives it a length."""

    def __init__(self, model, config: EngineConfig = EngineConfig(), seed: int = 0) -> None:
        from humanfield.body.regressor import default_landmarks
        from humanfield.data.poses import load_pose_set

        self.model = model
        self.config = config
        self.seed = int(seed)
        self.pose_set = load_pose_set(config.split)
        self.landmarks = default_landmarks(model)
        self.noise = load_detector_noise() if config.detector_noise == "mediapipe" else None
        self._mirror = [BLAZEPOSE33_NAMES.index(_swap(n)) for n in BLAZEPOSE33_NAMES]

    # ------------------------------------------------------------------ people and cameras
    def _people(self, g: torch.Generator, seed: int) -> tuple[BodyParams, list[tuple[str, ...] | None]]:
        from humanfield.data.poses import mocap_poses, population_shapes

        B = self.config.batch_size
        shape = population_shapes(self.model, B, seed=seed)
        orient, pose, _ = mocap_poses(self.model, B, seed=seed + 1, pose_set=self.pose_set, perturb=self.config.perturb, limb_mix=self.config.limb_mix)
        dressed = torch.rand(B, generator=g) < self.config.dressed
        pick = torch.randint(len(OUTFITS), (B,), generator=g)
        outfits = [OUTFITS[int(k)] if d else None for k, d in zip(pick, dressed)]
        return BodyParams(orient, pose, torch.zeros(B, 3), shape), outfits

    def _cameras(self, vertices: torch.Tensor, g: torch.Generator) -> Camera:
        """One camera per body (B, V, 3 vertices standing on z = 0)."""
        cfg, cr = self.config, self.config.camera
        B = vertices.shape[0]
        W, H = cfg.width, cfg.height

        def u(lo, hi):
            return lo + (hi - lo) * torch.rand(B, generator=g)

        lo, hi = vertices.amin(1), vertices.amax(1)
        centre = 0.5 * (lo + hi)
        tall = (hi[:, 2] - lo[:, 2]).clamp_min(0.3)
        fov = torch.deg2rad(u(*cr.fov))
        f = 0.5 * max(W, H) / torch.tan(fov / 2)
        fill = u(*cr.fill)
        dist = f * tall / (fill * H) + 0.5 * (hi[:, 1] - lo[:, 1]).abs()
        cam_h = u(*cr.height)
        eye = torch.stack([centre[:, 0], centre[:, 1] - dist, cam_h], 1)  # in front (the -Y side)
        target = centre.clone()
        pitch = torch.deg2rad(u(-cr.pitch_jitter, cr.pitch_jitter))
        target[:, 2] = target[:, 2] + dist * torch.tan(pitch)
        trunc = torch.rand(B, generator=g) < cr.truncation
        # Off-centre framing: aim up to 45 % of the person's height sideways or up/down.
        shift = (torch.rand(B, 2, generator=g) - 0.5) * 0.9 * tall[:, None]
        target[:, 0] += torch.where(trunc, shift[:, 0], torch.zeros(B))
        target[:, 2] += torch.where(trunc, shift[:, 1], torch.zeros(B))
        from humanfield.geometry.camera import look_at_rotation

        R = look_at_rotation(eye, target, torch.tensor([0.0, 0.0, 1.0]).expand(B, 3))
        roll = torch.deg2rad(u(*cr.roll))
        c, s = torch.cos(roll), torch.sin(roll)
        Rz = torch.zeros(B, 3, 3)
        Rz[:, 0, 0], Rz[:, 0, 1], Rz[:, 1, 0], Rz[:, 1, 1], Rz[:, 2, 2] = c, -s, s, c, 1.0
        R = Rz @ R
        t = -(R @ eye[..., None])[..., 0]
        return Camera(f, f, torch.full((B,), (W - 1) / 2), torch.full((B,), (H - 1) / 2), R, t, W, H)

    # ------------------------------------------------------------------ keypoints
    def _detector_keypoints(self, true_uv: torch.Tensor, visible: torch.Tensor, size: torch.Tensor, g: torch.Generator):
        """Detector-like (B, 33, 2) pixels and (B, 33) confidence from the true ones."""
        B, K = true_uv.shape[:2]
        if self.noise is None:
            return true_uv.clone(), visible.float()
        nz = self.noise
        bias = torch.tensor(nz["bias_over_size"], dtype=torch.float32)  # (33, 2)
        std = torch.tensor(nz["std_over_size"], dtype=torch.float32)  # (33, 2)
        # Heavy tails: a fraction of landmarks gets the measured gross-error scale.
        gross = torch.rand(B, K, generator=g) < torch.tensor(nz["gross_rate"])
        scale = torch.where(gross, torch.tensor(nz["gross_scale_over_size"]), torch.ones(B, K))[..., None]
        err = (bias + std * scale * torch.randn(B, K, 2, generator=g)) * size[:, None, None]
        uv = true_uv + err
        # Left-right swaps of the whole limb set (the detector reads a person backwards).
        swap = torch.rand(B, generator=g) < nz["swap_rate"]
        uv = torch.where(swap[:, None, None], uv[:, self._mirror], uv)
        # Confidence: drawn from the measured distribution for seen / unseen landmarks.
        qs_vis = torch.tensor(nz["confidence_quantiles_visible"])
        qs_hid = torch.tensor(nz["confidence_quantiles_hidden"])
        r = torch.randint(len(qs_vis), (B, K), generator=g)
        conf = torch.where(visible, qs_vis[r], qs_hid[r])
        # Missed limbs: an arm or a leg's landmarks all dropped (confidence 0).
        for limb, rate in nz["limb_miss_rate"].items():
            idx = [BLAZEPOSE33_NAMES.index(n) for n in LIMBS[limb]]
            miss = torch.rand(B, generator=g) < rate
            conf[:, idx] = torch.where(miss[:, None], torch.zeros(B, len(idx)), conf[:, idx])
        missed = torch.rand(B, generator=g) < nz["person_miss_rate"]
        conf = torch.where(missed[:, None], torch.zeros_like(conf), conf)
        self._last_swap, self._last_missed = swap, missed
        return uv, conf

    def _detector_world(self, true_rel: torch.Tensor, heights: torch.Tensor, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """Detector-like metric landmarks (B, 33, 3) (metres, about the hips' midpoint, camera
        axes, as mediapipe's world landmarks) and (B,) whether the detector gave any, from the
        true ones ``true_rel`` and the people's standing ``heights`` (B,): the measured
        similarity (a scale regressed on the height, since the detector draws a body of about
        one size; a rotation drawn from the measured ones) and per-landmark residuals, the same
        left-right swaps and misses as the 2D landmarks of the same batch (call after
        :meth:`_detector_keypoints`)."""
        from humanfield.geometry.rotations import rotvec_to_rotmat

        B = true_rel.shape[0]
        if self.noise is None:
            return true_rel.clone(), torch.ones(B, dtype=torch.bool)
        w = self.noise.get("world")
        if w is None:
            raise ValueError("the detector statistics have no 'world' entry (run scripts/calibrate_detector_noise.py --world-only)")
        a, b = w["log_scale_vs_log_height"]
        s = torch.exp(a + b * torch.log(heights.float().clamp_min(0.3)) + w["log_scale_spread"] * torch.randn(B, generator=g))
        rots = torch.tensor(w["rotations"], dtype=torch.float32)
        R = rotvec_to_rotmat(rots[torch.randint(rots.shape[0], (B,), generator=g)])
        K = true_rel.shape[1]
        gross = torch.rand(B, K, generator=g) < torch.tensor(w["gross_rate"])
        scale = torch.where(gross, torch.tensor(w["gross_scale"]), torch.ones(B, K))[..., None]
        err = torch.tensor(w["bias_m"]) + torch.tensor(w["std_m"]) * scale * torch.randn(B, K, 3, generator=g)
        world = s[:, None, None] * true_rel.float() @ R.transpose(1, 2) + err
        world = torch.where(self._last_swap[:, None, None], world[:, self._mirror], world)
        world = world - 0.5 * (world[:, 23:24] + world[:, 24:25])
        return world, ~self._last_missed

    # ------------------------------------------------------------------ the batch
    def batch(self, index: int) -> dict[str, torch.Tensor]:
        """Batch ``index`` (examples ``index * batch_size`` ...): a dict of tensors."""
        from humanfield.render.raster import rasterize

        cfg = self.config
        seed = (self.seed * 1_000_003 + int(index) * 7919) % (2**31)
        g = torch.Generator().manual_seed(seed)
        params, outfits = self._people(g, seed)
        model = self.model
        with torch.no_grad():
            out = model(params)
            v = out.vertices
            low = v[..., 2].amin(1)
            mid = 0.5 * (v.amin(1) + v.amax(1))
            shift = torch.stack([-mid[:, 0], -mid[:, 1], -low], 1)
            params = BodyParams(params.global_orient, params.body_pose, shift, params.shape)
            v = v + shift[:, None]
            lm = self.landmarks(out) + shift[:, None]
        faces = model.faces
        B = cfg.batch_size
        want = set(cfg.outputs)
        dressed_v = v
        dressed = [b for b, o in enumerate(outfits) if o is not None]
        if dressed:
            n = _vertex_normals(v[dressed], faces)
            dressed_v = v.clone()
            for k, b in enumerate(dressed):
                off = outfit_offsets(outfits[b], model.part, model.semantics, faces)
                dressed_v[b] = v[b] + n[k] * off[:, None]
        cams = self._cameras(dressed_v, g)
        res: dict[str, torch.Tensor] = {
            "global_orient": params.global_orient, "body_pose": params.body_pose, "transl": params.transl, "shape": params.shape,
            "K": cams.K, "R": cams.R, "t": cams.t, "dressed": torch.tensor([o is not None for o in outfits]),
        }  # fmt: skip
        uv, z = cams.project(lm)
        need_attr = bool(want & {"normals", "semantic_map", "image"})
        ras = rasterize(dressed_v, faces, cams, attributes=need_attr)
        mask = ras.mask
        if want & {"keypoints", "heatmaps", "world"}:
            ui, vi = uv[..., 0].round().long(), uv[..., 1].round().long()
            inside = (ui >= 0) & (ui < cfg.width) & (vi >= 0) & (vi < cfg.height) & (z > 0)
            bi = torch.arange(B)[:, None].expand_as(ui)
            d = ras.depth[bi, vi.clamp(0, cfg.height - 1), ui.clamp(0, cfg.width - 1)]
            # seen: in the image and not behind the visible surface (a 6 cm tolerance: the
            # landmarks sit inside the body)
            vis = inside & (z <= d + 0.06)
            rows = mask.any(2)  # (B, H)
            first = rows.float().argmax(1)
            last = cfg.height - 1 - rows.flip(1).float().argmax(1)
            size = torch.where(rows.any(1), (last - first + 1).float(), torch.full((B,), float(cfg.height)))
            kp, conf = self._detector_keypoints(uv, vis, size, g)
            res.update(keypoints=kp, keypoint_confidence=conf, keypoints_true=uv, keypoints_visible=vis)
            if "world" in want:
                # Their own generator: the other outputs stay what they were without them.
                lm_c = lm @ cams.R.transpose(1, 2) + cams.t[:, None]
                lm_c = lm_c - 0.5 * (lm_c[:, 23:24] + lm_c[:, 24:25])
                with torch.no_grad():
                    heights = standing_height(model, params.shape)
                gw = torch.Generator().manual_seed(seed + 104729)
                res["keypoints_world"], res["keypoints_world_ok"] = self._detector_world(lm_c, heights, gw)
            if "heatmaps" in want:
                res["heatmaps"] = heatmaps(kp, conf, cfg.width, cfg.height, cfg.heatmap_stride, cfg.heatmap_sigma)
        if "mask" in want:
            res["mask"] = mask
        if "depth" in want:
            res["depth"] = ras.depth
        if "vertices" in want:  # the person's surface (dressed where dressed), world, (B, V, 3)
            res["vertices"] = dressed_v
        if "normals" in want or "image" in want:
            nc = _vertex_normals(dressed_v, faces) @ cams.R.transpose(1, 2)  # camera-space normals
            normals = torch.nn.functional.normalize(ras.interpolate(nc, faces), dim=-1)
            if "normals" in want:
                res["normals"] = normals
        if "semantic_map" in want:
            # of the visible surface: dressed people carry the code of the body point beneath
            res["semantic_map"] = ras.interpolate(model.semantics, faces)
        if "image" in want and cfg.shading == "garments":
            res["image"] = self._shade_garments(ras, normals, mask, outfits, g)
        elif "image" in want:
            res["image"] = self._shade(normals, mask, outfits, g)
        if want & {"semantic_volume", "occupancy"}:
            vols = [self._volumes(v[b], dressed_v[b], cams[b], want) for b in range(B)]
            for k in ("semantic_volume", "body_occupancy", "occupancy", "volume_origin", "voxel_size"):
                if k in vols[0]:
                    res[k] = torch.stack([x[k] for x in vols])
        return res

    def _shade(self, normals: torch.Tensor, mask: torch.Tensor, outfits, g: torch.Generator) -> torch.Tensor:
        """(B, H, W, 3) uint8: Lambert + ambient, skin or cloth colour, flat background."""
        B = normals.shape[0]
        light = torch.nn.functional.normalize(torch.tensor([-0.3, -0.5, -1.0]), dim=0)
        out = []
        for b in range(B):
            skin = torch.tensor(SKIN[int(torch.randint(len(SKIN), (1,), generator=g))], dtype=torch.float32)
            colour = skin
            if outfits[b] is not None:
                colour = 0.5 * skin + 0.5 * torch.tensor(CLOTH[int(torch.randint(len(CLOTH), (1,), generator=g))], dtype=torch.float32)
            bg = torch.rand(3, generator=g) * 200 + 20
            img = torch.where(mask[b][..., None], garment_shading(normals[b], colour, light, 0.35), bg)
            out.append(img.clamp(0, 255).to(torch.uint8))
        return torch.stack(out)

    def _shade_garments(self, ras, normals: torch.Tensor, mask: torch.Tensor, outfits, g: torch.Generator) -> torch.Tensor:
        """(B, H, W, 3) uint8: :func:`garment_shading` of each person over a flat background."""
        model = self.model
        B, V = normals.shape[0], model.part.shape[0]
        albedo, looks = [], []
        for b in range(B):
            skin = torch.tensor(SKIN[int(torch.randint(len(SKIN), (1,), generator=g))], dtype=torch.float32)
            # half the cloth colours from the palette, half anywhere in the colour cube
            if float(torch.rand(1, generator=g)) < 0.5:
                cloth = torch.tensor(CLOTH[int(torch.randint(len(CLOTH), (1,), generator=g))], dtype=torch.float32)
            else:
                cloth = 20.0 + 210.0 * torch.rand(3, generator=g)
            covered = torch.zeros(V)
            if outfits[b] is not None:  # the smoothed offsets fade over a few millimetres
                covered = (outfit_offsets(outfits[b], model.part, model.semantics, model.faces) > 0.003).float()
            albedo.append(covered[:, None] * cloth + (1 - covered[:, None]) * skin)
            light = torch.stack([1.4 * torch.rand((), generator=g) - 0.7, torch.rand((), generator=g) - 0.8, -torch.ones(())])
            looks.append((torch.nn.functional.normalize(light, dim=0), 0.2 + 0.3 * float(torch.rand(1, generator=g)), torch.rand(3, generator=g) * 200 + 20))
        pix = ras.interpolate(torch.stack(albedo), model.faces)  # (B, H, W, 3)
        out = []
        for b, (light, ambient, bg) in enumerate(looks):
            noise = self.config.image_noise * torch.randn(pix[b].shape, generator=g)
            img = torch.where(mask[b][..., None], garment_shading(normals[b], pix[b], light, ambient) + noise, bg)
            out.append(img.clamp(0, 255).to(torch.uint8))
        return torch.stack(out)

    def _volumes(self, body_v: torch.Tensor, true_v: torch.Tensor, cam: Camera, want: set[str]) -> dict[str, torch.Tensor]:
        """DeepHuman's camera-space grid around the (dressed) person: occupancy of the naked
        body with nearest-point semantics, and the true (dressed) occupancy."""
        from humanfield.render.raster import parity_occupancy

        cfg = self.config
        n = torch.tensor(cfg.volume_shape, dtype=torch.float32)
        pc_true = cam.world_to_camera(true_v[None].float())[0]
        pc_body = cam.world_to_camera(body_v[None].float())[0]
        lo, hi = pc_true.amin(0), pc_true.amax(0)
        voxel = float(((hi - lo) * (1 + 2 * cfg.volume_margin) / (n - 1)).max())
        origin = 0.5 * (lo + hi) - 0.5 * (n - 1) * voxel
        faces = self.model.faces
        out: dict[str, torch.Tensor] = {"volume_origin": origin, "voxel_size": torch.tensor(voxel)}
        body_occ = parity_occupancy((pc_body - origin) / voxel, faces, cfg.volume_shape)
        if "occupancy" in want:
            out["occupancy"] = parity_occupancy((pc_true - origin) / voxel, faces, cfg.volume_shape)
        if "semantic_volume" in want:
            out["body_occupancy"] = body_occ
            out["semantic_volume"] = volume_semantics(body_occ, pc_body, faces, self.model.semantics, origin, voxel, cfg.semantics_stride)
        return out


def garment_shading(normals: torch.Tensor, albedo: torch.Tensor, light: torch.Tensor, ambient: float) -> torch.Tensor:
    """Lambert plus ambient, both shadings' (``EngineConfig.shading``): (..., 3) camera-space unit
    normals (facing the camera: -z), (..., 3) or (3,) albedo (0-255), ``light`` (3,) the unit direction towards the light (camera space) ->
    (..., 3) colour, albedo x (ambient + (1 - ambient) max(n . l, 0)). Differentiable."""
    return albedo * (ambient + (1.0 - ambient) * (normals @ light).clamp_min(0))[..., None]


def volume_semantics(occ: torch.Tensor, vertices_c: torch.Tensor, faces: torch.Tensor, semantics: torch.Tensor,
                     origin: torch.Tensor, voxel: float, stride: int = 2) -> torch.Tensor:  # fmt: skip
    """(X, Y, Z, 3) uint8 semantics code x 255 of the occupied voxels: the code of the nearest
    body vertex (a k-d tree over the posed vertices; vertices are ~1 cm apart, finer than a
    voxel), looked up at the centre of every ``stride``^3 block that holds an occupied voxel and
    given to the block's occupied voxels (stride 1: every voxel on its own)."""
    from scipy.spatial import cKDTree

    X, Y, Z = occ.shape
    s = int(stride)
    if X % s or Y % s or Z % s:
        raise ValueError(f"volume shape {tuple(occ.shape)} is not divisible by stride {s}")
    coarse = occ.to(torch.uint8).reshape(X // s, s, Y // s, s, Z // s, s).amax(dim=(1, 3, 5)).bool() if s > 1 else occ
    idx = torch.nonzero(coarse)
    code = (semantics.float().clamp(0, 1) * 255).round().to(torch.uint8)
    sem = torch.zeros(*coarse.shape, 3, dtype=torch.uint8)
    if idx.numel():
        centre = origin + voxel * (idx.float() * s + 0.5 * (s - 1))
        _, nearest = cKDTree(vertices_c.detach().double().numpy()).query(centre.double().numpy())
        sem[idx[:, 0], idx[:, 1], idx[:, 2]] = code[torch.from_numpy(nearest)]
    if s > 1:
        sem = sem[:, None, :, None, :, None].expand(X // s, s, Y // s, s, Z // s, s, 3).reshape(X, Y, Z, 3)
    return sem * occ[..., None]


LIMBS = {
    "left_arm": ("left_elbow", "left_wrist", "left_pinky", "left_index", "left_thumb"),
    "right_arm": ("right_elbow", "right_wrist", "right_pinky", "right_index", "right_thumb"),
    "left_leg": ("left_knee", "left_ankle", "left_heel", "left_foot_index"),
    "right_leg": ("right_knee", "right_ankle", "right_heel", "right_foot_index"),
}


def _swap(name: str) -> str:
    if name.startswith("left_"):
        return "right_" + name[5:]
    if name.startswith("right_"):
        return "left_" + name[6:]
    return name


def heatmaps(uv: torch.Tensor, conf: torch.Tensor, width: int, height: int, stride: int = 4, sigma: float = 1.5,
             min_confidence: float = 0.3) -> torch.Tensor:  # fmt: skip
    """(B, K, H/stride, W/stride) Gaussian heatmaps of (B, K, 2) pixel keypoints (peak 1); a
    keypoint under ``min_confidence`` gives an empty map."""
    h, w = max(1, height // stride), max(1, width // stride)
    ys = (torch.arange(h, dtype=torch.float32) + 0.5) * stride - 0.5
    xs = (torch.arange(w, dtype=torch.float32) + 0.5) * stride - 0.5
    s = sigma * stride
    gx = torch.exp(-((xs[None, None] - uv[..., 0:1]) ** 2) / (2 * s * s))  # (B, K, w)
    gy = torch.exp(-((ys[None, None] - uv[..., 1:2]) ** 2) / (2 * s * s))  # (B, K, h)
    hm = gy[..., :, None] * gx[..., None, :]
    return hm * (conf >= min_confidence)[..., None, None].to(hm.dtype)


class EngineDataset(torch.utils.data.Dataset):
    """``batches`` batches of an engine as a map-style dataset (item i = batch ``start + i``),
    for ``DataLoader(dataset, batch_size=None, num_workers=N)``; ``start`` resumes a run."""

    def __init__(self, engine_factory, batches: int, start: int = 0) -> None:
        self.factory = engine_factory
        self.batches = int(batches)
        self.start = int(start)
        self._engine = None

    def __len__(self) -> int:
        return self.batches

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        if not 0 <= i < self.batches:
            raise IndexError(i)
        if self._engine is None:  # built in the worker process (after the fork)
            self._engine = self.factory()
        return self._engine.batch(self.start + i)
