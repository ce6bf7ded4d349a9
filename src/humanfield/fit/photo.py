"""Fit the body to one photo: 2D keypoints, metric landmarks and the person mask.

The camera sits at the world origin looking along +Y (the body's front faces it at yaw 0), so
the fitted body keeps the project's Z-up world and the camera is a plain OpenCV pinhole.

Stages (Adam over batched BodyParams; SMPLify-style, imGHUM §4.3 for the silhouette):

1. **Global**: orientation and translation from the torso keypoints, from several facing
   directions at once (front, back and both sides), the depth started from the person's size.
2. **Keypoints**: pose and shape as well, against all keypoints (confidence-weighted,
   Geman-McClure robust, in units of the person's height in pixels), the detector's metric
   landmarks (root-relative, in camera axes: they fix limb depth order and the metric scale),
   the pose prior (joint limits) and a weak shape prior. The best start continues alone.
3. **Silhouette**: the differentiable sphere-traced silhouette of the body's exact field
   against the person mask, asymmetric (body outside the mask costs more than mask pixels the
   body leaves uncovered: those are clothes and hair), with the keypoint terms kept.

Where keypoints are missing or occluded (low confidence) the priors and the metric landmarks
take over, so the result stays a plausible body.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable

import numpy as np
import torch

from humanfield.body import BodyParams
from humanfield.body.keypoints import BLAZEPOSE33_NAMES
from humanfield.body.priors import HandSetPosePrior, PosePrior, shape_prior
from humanfield.fit.hands import HandFitConfig, fit_hands, pose_anchors
from humanfield.fit.objectives import robust
from humanfield.geometry.rotations import rotvec_to_rotmat
from humanfield.geometry.camera import Camera
from humanfield.observe.photo import Observation2D, Photo

Progress = Callable[[str, float], None]

DEFAULT_FOV = 55.0  # degrees across the longer image side when the photo does not say

_IDX = {n: i for i, n in enumerate(BLAZEPOSE33_NAMES)}
TORSO = [_IDX[n] for n in ("left_shoulder", "right_shoulder", "left_hip", "right_hip")]
_FACE = [_IDX[n] for n in BLAZEPOSE33_NAMES[1:11]]
_HANDS = [_IDX[n] for n in BLAZEPOSE33_NAMES[17:23]]


def landmark_weights() -> torch.Tensor:
    """(33,) relative weights: the ten eye/ear/mouth landmarks share little information (0.2
    each), the six hand landmarks are small and noisy (0.3), the rest count fully."""
    w = torch.ones(len(BLAZEPOSE33_NAMES))
    w[_FACE] = 0.2
    w[_IDX["left_ear"]] = w[_IDX["right_ear"]] = 0.5
    w[_HANDS] = 0.3
    return w


def photo_camera(photo: Photo | tuple[int, int], fov: float | None = None, focal: float | None = None) -> tuple[Camera, str]:
    """The photo's camera and where its focal length came from ("--focal", "--fov", "exif",
    "default 55 deg"). ``photo`` may be a Photo or (width, height). The camera is at the world
    origin looking along +Y; principal point at the image centre.
    """
    if isinstance(photo, Photo):
        w, h, exif = photo.width, photo.height, photo.focal_pixels()
    else:
        (w, h), exif = photo, None
    if focal is not None:
        if focal <= 0:
            raise ValueError(f"--focal must be positive (pixels), got {focal}")
        f, source = float(focal), "--focal"
    elif fov is not None:
        f, source = Camera.focal_from_fov(fov, max(w, h)), "--fov"
    elif exif is not None:
        f, source = exif, "exif"
    else:
        f, source = Camera.focal_from_fov(DEFAULT_FOV, max(w, h)), f"default {DEFAULT_FOV:g} deg"
    return Camera.photo(w, h, f), source


@dataclasses.dataclass
class PhotoFitConfig:
    """Options of :func:`fit_photo`.

    Attributes:
        yaws: facing directions tried at the start (degrees; 0 faces the camera).
        seated_yaws: further starts in a seated pose (hips and knees flexed), seen from these
            directions: a standing start rarely folds into a seated or crouching person.
        iters_global, iters_keypoints, iters_refine, iters_silhouette: Adam steps per stage
            (keypoints: all starts together; refine: the best start alone).
        silhouette_size: long side (pixels) of the silhouette comparison.
        height: the person's height in metres, when known (a metric scale cue).
        robust_scale: Geman-McClure scale of keypoint residuals, in person heights.
        min_confidence: keypoints below it are ignored.
        w_world: weight of the metric-landmark term (0 turns it off).
        w_sil: weight of the silhouette term; sil_outside: extra cost of body pixels outside
            the mask (relative to mask pixels the body leaves uncovered).
        prior_widen: how far the hand-set pose prior's joint ranges reach past the sampler's
            (:class:`~humanfield.body.priors.HandSetPosePrior`).
        w_pose, w_pose_learned: weight of the hand-set pose prior's penalty, and of a learned
            prior's (``pose_prior`` of :func:`fit_photo`) in its place.
        latent_pose, w_latent: with a learned prior that has a latent space, optimise its
            latent code (the pose is the decoder's output, VPoser-style) with ``w_latent`` x
            |z|^2, instead of adding its penalty (on 8 validation-subject renders: PA-MPJPE 56.8
            mm against 60.1 mm with the penalty and 63.6 mm with the hand-set prior).
        w_delta: with a latent pose, also optimise a free per-joint correction of the decoded
            pose with this weight on its square (None: off; on the same 8 renders 56.1 mm at
            0.5, 58.2 mm at 0.05).
        retry_above, retries: when a confident keypoint stays farther than ``retry_above`` of
            the person's size after the refine stage, refine the next-best start too (up to
            ``retries`` more) and keep the lower loss.
        hands: how the fingers are fitted to the hands in ``obs.hands``
            (:func:`~humanfield.fit.hands.fit_hands`; hands not seen are relaxed); None leaves
            the fingers at rest.
        level, max_tilt: move a root tilt of up to ``max_tilt`` degrees into the camera
            (:func:`level_camera`), so a photo taken from above gives an upright body.
    """

    yaws: tuple[float, ...] = (0.0, 180.0, 90.0, -90.0)
    seated_yaws: tuple[float, ...] = (90.0, -90.0)
    iters_global: int = 20
    iters_keypoints: int = 30
    iters_refine: int = 60
    iters_silhouette: int = 12
    silhouette_size: int = 96
    height: float | None = None
    robust_scale: float = 0.05
    min_confidence: float = 0.3
    w_world: float = 2.0
    world_scale: float = 0.3
    w_pose: float = 0.002
    w_pose_learned: float = 0.002
    w_shape: float = 0.0005
    w_height: float = 20.0
    w_sil: float = 1.0
    sil_outside: float = 3.0
    sil_eta: float = 1000.0
    lr: float = 0.03
    lr_silhouette: float = 0.005
    retry_above: float = 0.03
    prior_widen: float = 1.6
    retries: int = 1
    latent_pose: bool = True
    w_latent: float = 0.005
    w_delta: float | None = None
    seed: int = 0
    hands: HandFitConfig | None = dataclasses.field(default_factory=HandFitConfig)
    level: bool = True
    max_tilt: float = 35.0


@dataclasses.dataclass
class PhotoFit:
    """A body fitted to a photo.

    Attributes:
        params: (batch 1) body parameters in the world (metres, Z up).
        camera: the photo's camera (world origin, looking along +Y).
        vertices: (V, 3) fitted body vertices; faces (F, 3).
        report: seconds per stage, losses, the chosen start.
    """

    params: BodyParams
    camera: Camera
    vertices: torch.Tensor
    faces: torch.Tensor
    report: dict


class _Batch:
    """B optimised bodies (free joints only; shape through a sigmoid)."""

    def __init__(self, model, prior: PosePrior, yaws: list[float], depth: float, centre: torch.Tensor, seated: list[bool] | None = None,
                 latent: bool = False, free_delta: bool = False) -> None:  # fmt: skip
        b = len(yaws)
        self.free_delta = free_delta
        self.model = model
        self.prior = prior if latent else None
        self.free = torch.tensor(prior.free)
        self.orient = torch.tensor([[0.0, 0.0, math.radians(y)] for y in yaws]).requires_grad_(True)
        self.transl = centre.float().reshape(1, 3).repeat(b, 1).requires_grad_(True)
        pose = torch.zeros(b, len(prior.free), 3)
        if seated is not None and any(seated):
            sit = seated_pose(model)[self.free]
            pose[torch.tensor(seated)] = sit
        if self.prior is not None:
            # VPoser-style: optimise the prior's latent code, the pose is its decoding
            full = torch.zeros(b, model.num_joints, 3).index_copy(1, self.free, pose)
            with torch.no_grad():
                pose = self.prior.encode(full)
        self.pose = pose.requires_grad_(True)
        # with a latent pose: a free correction of the decoded joints, penalised by the fitter
        self.delta = torch.zeros(b, len(prior.free), 3, requires_grad=True)
        self.logit = torch.zeros(b, model.num_shape, requires_grad=True)

    NAMES = ("orient", "transl", "pose", "delta", "logit")

    @property
    def size(self) -> int:
        return self.orient.shape[0]

    def params(self) -> BodyParams:
        b = self.size
        if self.prior is not None:
            pose = self.prior.decode(self.pose).index_add(1, self.free, self.delta)
        else:
            pose = torch.zeros(b, self.model.num_joints, 3)
            pose = pose.index_copy(1, self.free, self.pose)
        return BodyParams(self.orient, pose, self.transl, torch.sigmoid(self.logit), model=self.model.name)

    def groups(self, stage: str, lr: float) -> list[dict]:
        g = [{"params": [self.orient], "lr": lr}, {"params": [self.transl], "lr": lr}]
        if stage != "global":
            g += [{"params": [self.pose], "lr": lr}, {"params": [self.logit], "lr": 2 * lr}]
            if self.prior is not None and self.free_delta:
                g.append({"params": [self.delta], "lr": lr})
        return g

    def state(self) -> list[torch.Tensor]:
        return [getattr(self, n).detach().clone() for n in self.NAMES]

    def load(self, state: list[torch.Tensor], i: int) -> None:
        """Continue with start ``i`` of a saved state alone (batch 1)."""
        for name, x in zip(self.NAMES, state):
            setattr(self, name, x[i : i + 1].clone().requires_grad_(True))


def seated_pose(model) -> torch.Tensor:
    """(J, 3) pose with both hips flexed 1.4 rad and both knees 1.5 rad (a seated person)."""
    from humanfield.body.sampler import hinge_limits

    pose = torch.zeros(model.num_joints, 3)
    for bone in ("upperleg01.L", "upperleg01.R"):
        pose[model.joint_names.index(bone), 0] = -1.4  # -x swings a hanging leg forward
    for i, axis, lo, hi in hinge_limits(model):
        if model.joint_names[i].startswith("lowerleg"):
            pose[i] = 1.5 * axis
    return pose


def _rest_height(model, shape: torch.Tensor) -> torch.Tensor:
    """(B,) standing height (m) of bodies with phenotypes (B, S) in the rest pose."""
    p = model.neutral_params(shape.shape[0])
    p = BodyParams(p.global_orient, p.body_pose, p.transl, shape, model=model.name)
    z = model(p).vertices[..., 2]
    return z.amax(1) - z.amin(1)


def fit_photo(
    model,
    obs: Observation2D,
    camera: Camera,
    config: PhotoFitConfig = PhotoFitConfig(),
    landmarks: Callable | None = None,
    progress: Progress | None = None,
    pose_prior: PosePrior | None = None,
) -> PhotoFit:
    """Fit ``model`` to one person's 2D evidence ``obs`` seen by ``camera`` (see module doc).

    ``pose_prior``: any :class:`~humanfield.body.priors.PosePrior` (default: the hand-set one,
    widened by ``config.prior_widen``); a learned prior is weighted by ``config.w_pose_learned``.

    ``landmarks(output) -> (B, 33, 3)`` gives the body's BlazePose landmarks (default: the
    model's ``blazepose33`` keypoints; a detector-calibrated regressor compares like with like).
    """
    from humanfield.fields import MeshField
    from humanfield.render.silhouette import soft_silhouette

    from humanfield.body.regressor import LandmarkRegressor

    progress = progress or (lambda stage, f: None)
    # The keypoint stages need the landmarks only: a model that can skin just the vertices
    # they use (AnnyBody.landmarks, ~2,000 of 13,718) saves most of each step's forward pass.
    regressor = landmarks if isinstance(landmarks, LandmarkRegressor) else None
    fast = hasattr(model, "landmarks") and (landmarks is None or regressor is not None)
    landmarks = landmarks or (lambda out: out.keypoints["blazepose33"])

    def landmarks_of(params: BodyParams) -> torch.Tensor:
        return model.landmarks(params, regressor) if fast else landmarks(model(params))
    t0 = time.perf_counter()
    seconds: dict[str, float] = {}
    prior = pose_prior or HandSetPosePrior(model, widen=config.prior_widen)
    w_pose = config.w_pose if isinstance(prior, HandSetPosePrior) else config.w_pose_learned
    kp = torch.as_tensor(obs.keypoints, dtype=torch.float32)
    conf = torch.as_tensor(obs.confidence, dtype=torch.float32)
    w = landmark_weights() * conf * (conf >= config.min_confidence)
    u0, v0, u1, v1 = obs.bbox
    size_px = max(v1 - v0, u1 - u0, 8.0)
    scale = config.robust_scale * size_px
    cam = camera.to(dtype=torch.float32)
    f = float(cam.fx[0])

    world = None
    if obs.world is not None and config.w_world > 0:
        wl = torch.as_tensor(obs.world, dtype=torch.float32)
        world = wl - 0.5 * (wl[_IDX["left_hip"]] + wl[_IDX["right_hip"]])

    # Depth from the torso's size (shoulder-hip lengths against the mean body's, ~0.5 m), or
    # from the box height against ~1.7 m when the torso is not seen.
    tv = conf[TORSO] >= config.min_confidence
    if bool(tv.all()):
        ls, rs, lh, rh = (kp[i] for i in TORSO)
        torso_px = 0.5 * (float((ls - lh).norm()) + float((rs - rh).norm()))
        torso_m = 0.5 * (config.height or 1.7) / 1.7
        depth = f * torso_m / max(torso_px, 1.0)
        centre_px = 0.25 * (ls + rs + lh + rh)
    else:
        depth = f * (config.height or 1.7) / size_px
        centre_px = torch.tensor([(u0 + u1) / 2, (v0 + v1) / 2])
    centre = cam.unproject(centre_px.reshape(1, 1, 2), torch.tensor([[depth]]))[0, 0]

    yaws = list(config.yaws) + list(config.seated_yaws)
    labels = [f"standing {y:g}" for y in config.yaws] + [f"seated {y:g}" for y in config.seated_yaws]
    latent = config.latent_pose and not isinstance(prior, HandSetPosePrior)
    batch = _Batch(model, prior, yaws, depth, centre, [False] * len(config.yaws) + [True] * len(config.seated_yaws), latent=latent,
                   free_delta=config.w_delta is not None)  # fmt: skip
    with torch.no_grad():  # the rest body's pelvis is not at its origin: start it at the centre
        lm0 = landmarks(model(batch.params()))
        mid0 = 0.25 * sum(lm0[:, i] for i in TORSO)
        batch.transl += centre - mid0
    wt = torch.zeros_like(w)
    wt[TORSO] = w[TORSO]

    # The global stage moves the bodies rigidly (pose and shape fixed), and Anny's root
    # transform is x = R x0 + t about the origin: landmarks at the identity, once, suffice.
    with torch.no_grad():
        p0 = batch.params()
        rest_lm = landmarks(model(BodyParams(torch.zeros_like(p0.global_orient), p0.body_pose, torch.zeros_like(p0.transl), p0.shape, p0.model)))

    def loss_terms(params: BodyParams, weights: torch.Tensor, stage: str, scale: float = scale):
        if stage == "global":
            out = None
            lm = rest_lm @ rotvec_to_rotmat(params.global_orient).transpose(1, 2) + params.transl[:, None]
        elif stage == "silhouette":  # the silhouette term needs the whole mesh
            out = model(params)
            lm = landmarks(out)
        else:
            out = None
            lm = landmarks_of(params)
        uv, z = cam.project(lm)
        r = (uv - kp).norm(dim=-1)
        e2d = (weights * robust(r, scale)).sum(-1) / weights.sum().clamp_min(1e-6) / scale
        total = e2d
        if stage != "global":
            if world is not None:
                pc = cam.world_to_camera(lm)
                rel = pc - 0.5 * (pc[:, _IDX["left_hip"] : _IDX["left_hip"] + 1] + pc[:, _IDX["right_hip"] : _IDX["right_hip"] + 1])
                d3 = (rel - world).norm(dim=-1)
                ww = landmark_weights() * conf
                total = total + config.w_world * (ww * robust(d3, config.world_scale)).sum(-1) / ww.sum() / config.world_scale
            if latent:
                total = total + config.w_latent * (batch.pose**2).sum(-1)
                if config.w_delta is not None:
                    total = total + config.w_delta * (batch.delta**2).sum((1, 2))
                total = total + config.w_shape * shape_prior(params.shape)
            else:
                total = total + w_pose * prior(params.body_pose) + config.w_shape * shape_prior(params.shape)
            if config.height is not None:
                total = total + config.w_height * (_rest_height(model, params.shape) - config.height) ** 2
        return total, out

    def run(stage: str, iters: int, weights: torch.Tensor, extra=None, lr: float | None = None, scales=(1.0, 1.0)) -> torch.Tensor:
        """Adam on ``stage``'s parameters; the keypoints' robust scale goes geometrically from
        scales[0] to scales[1] times its final value (graduated non-convexity: a far-off
        keypoint still pulls at first, instead of being written off as an outlier)."""
        lr = config.lr if lr is None else lr
        opt = torch.optim.Adam(batch.groups(stage, lr))
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(iters, 1), eta_min=0.1 * lr)
        per = torch.zeros(batch.size)
        for it in range(iters):
            opt.zero_grad()
            params = batch.params()
            f = it / max(iters - 1, 1)
            total, out = loss_terms(params, weights, stage, scale * scales[0] * (scales[1] / scales[0]) ** f)
            if extra is not None:
                total = total + extra(out)
            total.sum().backward()
            opt.step()
            sched.step()
            per = total.detach()
            progress(stage, (it + 1) / iters)
        return per

    ta = time.perf_counter()
    run("global", config.iters_global, wt, scales=(10.0, 4.0))
    seconds["global"] = time.perf_counter() - ta
    ta = time.perf_counter()
    per = run("keypoints", config.iters_keypoints, w, scales=(6.0, 2.0))
    order = [int(i) for i in torch.argsort(per)]
    start_losses = [round(float(x), 5) for x in per]
    saved = batch.state()
    ok = conf >= 0.5

    def worst_residual() -> float:
        with torch.no_grad():
            uv, _ = cam.project(landmarks_of(batch.params()))
        r = (uv[0] - kp).norm(dim=-1)
        return float(r[ok].max()) / size_px if ok.any() else 0.0

    # The best start; while a confident keypoint stays off by more than ``retry_above`` of the
    # person's size (a wrong basin), the next starts too, keeping the lowest loss.
    tried = []
    for k, i in enumerate(order[: 1 + config.retries]):
        batch.load(saved, i)
        loss = float(run("refine", config.iters_refine, w, scales=(2.0, 1.0))[0])
        tried.append((loss, batch.state(), i, worst_residual()))
        if tried[-1][3] <= config.retry_above:
            break
    loss, state, best, _ = min(tried, key=lambda x: x[0])
    batch.load(state, 0)
    seconds["keypoints"] = time.perf_counter() - ta

    ta = time.perf_counter()
    if obs.mask is not None and config.iters_silhouette > 0 and config.w_sil > 0:
        s = config.silhouette_size / max(cam.width, cam.height)
        sw, sh = max(8, round(cam.width * s)), max(8, round(cam.height * s))
        small = cam.resized(sw, sh)
        target = torch.from_numpy(_area_resize(obs.mask, sw, sh).copy())
        faces = model.faces

        def sil_term(out):
            field = MeshField(out.vertices[0], faces)
            b = soft_silhouette(field, small, eta=config.sil_eta)[0]
            wgt = torch.where(b.detach() > target, config.sil_outside, 1.0)
            return config.w_sil * (wgt * (b - target) ** 2).mean() / 0.05

        # A fine-tuning: fresh Adam moves every parameter by ~lr per step whatever its
        # gradient, so a full learning rate here would first undo the keypoint fit.
        run("silhouette", config.iters_silhouette, w, sil_term, lr=config.lr_silhouette)
    seconds["silhouette"] = time.perf_counter() - ta

    params = batch.params().detach()
    hand_report = None
    if config.hands is not None and hasattr(model, "bone_labels"):
        ta = time.perf_counter()
        params, hand_report = fit_hands(model, params, camera, getattr(obs, "hands", {}) or {}, config.hands, pose_anchors(obs))
        seconds["hands"] = time.perf_counter() - ta
    camera_fit = camera
    tilt = 0.0
    if config.level:
        params, camera_fit, tilt = level_camera(model, params, camera, config.max_tilt)
    cam = camera_fit.to(dtype=torch.float32)
    with torch.no_grad():
        out = model(params)
        uv, _ = cam.project(landmarks(out))
        r = (uv[0] - kp).norm(dim=-1)
    ok = conf >= 0.5
    seconds["total"] = time.perf_counter() - t0
    report = {
        "start": labels[best],
        "start_losses": start_losses,
        "starts_refined": [{"start": labels[i], "loss": round(l, 5), "worst_keypoint_over_size": round(r, 4)} for l, _, i, r in tried],
        "depth_init_m": round(depth, 3),
        "hands": hand_report,
        "camera_tilt_deg": round(tilt, 2),
        "keypoint_error_px": {
            "mean_confident": round(float(r[ok].mean()), 2) if ok.any() else None,
            "max_confident": round(float(r[ok].max()), 2) if ok.any() else None,
            "mean_confident_over_height": round(float(r[ok].mean()) / size_px, 4) if ok.any() else None,
            "max_confident_over_height": round(float(r[ok].max()) / size_px, 4) if ok.any() else None,
            "per_landmark": {n: round(float(x), 2) for n, x in zip(BLAZEPOSE33_NAMES, r)},
        },
        "seconds": {k: round(v, 3) for k, v in seconds.items()},
    }
    return PhotoFit(params=params, camera=camera_fit, vertices=out.vertices[0], faces=model.faces, report=report)


def level_camera(model, params: BodyParams, camera: Camera, max_tilt: float = 35.0) -> tuple[BodyParams, Camera, float]:
    """Re-express a fit with the body's root upright and the camera tilted instead.

    A photo fixes the body only relative to the camera; fitting with a level camera puts any
    camera pitch (a photo taken from above) into the body's lean. When the root's up axis is
    within ``max_tilt`` degrees of vertical, the rotation Q taking +Z to it is moved into the
    camera: R' = R Q, the body rotated by Q^T (orientation Q^T G, translation chosen so that
    every vertex maps to Q^T x). Projections are unchanged exactly. Returns the new parameters,
    camera and the tilt (degrees) that was moved.
    """
    from humanfield.geometry.rotations import rotmat_to_rotvec, rotvec_to_rotmat
    from humanfield.geometry.transform import rotation_about

    G = rotvec_to_rotmat(params.global_orient.double())[0]
    up = G[:, 2]
    z = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    angle = math.degrees(math.acos(max(-1.0, min(1.0, float(up @ z)))))
    if angle < 1e-3 or angle > max_tilt:
        return params, camera, 0.0
    axis = torch.nn.functional.normalize(torch.linalg.cross(z, up), dim=0)
    Q = rotation_about(axis, math.radians(angle)).double()
    with torch.no_grad():
        x = model(params).vertices[0].double()
        orient = rotmat_to_rotvec((Q.T @ G)[None]).to(params.global_orient)
        moved = BodyParams(orient, params.body_pose, torch.zeros_like(params.transl), params.shape, params.model)
        x0 = model(moved).vertices[0].double()
        transl = ((x @ Q).mean(0) - x0.mean(0)).to(params.transl)[None]
    new = BodyParams(orient, params.body_pose, transl, params.shape, params.model)
    R = (camera.R.double() @ Q).to(camera.R)
    cam = Camera(camera.fx, camera.fy, camera.cx, camera.cy, R, camera.t, camera.width, camera.height)
    return new, cam, angle


def _area_resize(mask: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W) float mask -> (height, width) by area averaging (PIL box filter)."""
    from PIL import Image

    return np.asarray(Image.fromarray(np.asarray(mask, np.float32), mode="F").resize((width, height), Image.BOX), dtype=np.float32)
