"""Fit the body to one photo: 2D keypoints, metric landmarks and the person mask.

The camera sits at the world origin looking along +Y (the body's front faces it at yaw 0), so
the fitted body keeps the project's Z-up world and the camera is a plain OpenCV pinhole.

Stages (SMPLify-style, imGHUM §4.3 for the silhouette), run by the shared solver
(:mod:`humanfield.fit.solver`: batched hypotheses, stages as data, the terms of
:data:`PHOTO_TERMS`):

1. **Global**: orientation and translation from the torso keypoints, from several facing
   directions at once (front, back and both sides), the depth started from the person's size.
2. **Keypoints**: pose and shape as well, against all keypoints (confidence-weighted,
   Geman-McClure robust, in units of the person's height in pixels), the detector's metric
   landmarks (root-relative, in camera axes: they fix limb depth order and the metric scale),
   the pose prior (joint limits) and a weak shape prior. The best start continues alone.
3. **Silhouette**: the differentiable sphere-traced silhouette of the body's exact field
   against the person mask, clothing-aware: the mask is an upper bound on the body, not its
   outline. Body pixels outside the mask cost ``sil_outside``; mask pixels the body leaves
   uncovered cost only a region's fill weight (:mod:`humanfield.observe.clothing`: little over
   the torso, thighs and hair where garments stand off, more over forearms and shins, fully
   where the photo shows skin), with the keypoint terms kept.

Phenotypes a photo cannot show (muscle, weight under clothes, gender) stay near the
population's prior (:func:`~humanfield.body.priors.phenotype_prior`), and a gender or an age
the user gives is held exactly. With the learned regressor's start, its lifted 3D landmarks
also keep the depth the photo cannot decide (``w_lifted``, weighted by the lifter's measured
per-landmark depth error).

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

from humanfield.body import BodyParams, standing_height
from humanfield.body.keypoints import BLAZEPOSE33_NAMES
from humanfield.body.priors import HandSetPosePrior, PosePrior, shape_prior
from humanfield.fit.hands import HandFitConfig, fit_hands, pose_anchors
from humanfield.fit.objectives import robust
from humanfield.fit.solver import Context, Hypotheses, Stage, solve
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
        iters_keypoints_init, iters_refine_init, iters_silhouette_init: the same stages from
            a given start (``init``, the regressor's body). Fewer refine steps keep more of the
            regressor's depth: on the 19 benchmark renders of held-out subjects, 20 / 30 / 40 /
            60 steps gave PA-MPJPE 37.2 / 36.9 / 37.6 / 38.4 mm, and 30 take 0.4 s less than
            60. On the real photos, 8 silhouette steps instead of 12 left the ryota IoU and the
            COCO PCK as they were (benchmarks/run.py --only photo:real:0:hand:phenotypes:regress).
        silhouette_size: long side (pixels) of the silhouette comparison.
        silhouette_crop: compare in a window around the person (else the whole photo).
        silhouette_moves: the parameters the silhouette stage moves (None: all the fit's). The
            phenotypes alone by default: on the project-rendered person in shirt and trousers
            (benchmarks/areas/photo.py, pair) moving pose and place as well took the body's
            share outside the mask from 4.5 to 2.6 % but its error after scale alignment from
            42 to 46 mm (regressor start; 48 to 74 mm from the fitter's starts): one view's
            outline is met by moving limbs and the body in depth, wrongly.
        silhouette_at: where a ray's soft silhouette is read (:func:`~humanfield.render.silhouette.soft_silhouette`):
            "min" (its closest approach: the gradient of the image, depth included) or
            "last" (the paper's last point, as before issue 35).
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
        clothing: the clothing-aware silhouette (region fill weights and skin, see the module
            doc); False: every uncovered mask pixel costs 1 (the body fills the mask).
        fill_weights: the regions' fill weights (None: ``observe.clothing.FILL_WEIGHTS``).
        gender, age: what the user knows (Anny's gender 0 male .. 1 female; age in years),
            held exactly; None: the prior's.
        phenotype_prior, w_phenotype: the population prior over the phenotypes
            (:func:`~humanfield.body.priors.phenotype_prior`) and its weight, instead of the
            weak pull to 0.5 (``w_shape``).
        w_lifted: weight of the depth term on the regressor's lifted landmarks (``lifted`` of
            :func:`fit_photo`; 0: off).
        w_anchor, anchor_std: with ``silhouette_moves`` None, a term holding the landmarks'
            camera depths (in units of ``anchor_std`` metres) at those the silhouette stage
            starts from, so the outline moves limbs across the image only (0: off; on the 40
            benchmark renders it gave 4.0 % outside the mask at 68.1 mm PVE after scale,
            against 3.4 % at 70.3 mm without it and 4.8 % at 66.3 mm for the default).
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
    iters_keypoints_init: int = 0
    iters_refine: int = 60
    iters_refine_init: int = 30
    iters_silhouette: int = 12
    iters_silhouette_init: int = 8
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
    clothing: bool = True
    fill_weights: dict | None = None
    silhouette_crop: bool = True
    silhouette_moves: tuple[str, ...] | None = ("shape",)
    silhouette_at: str = "min"
    gender: float | None = None
    age: float | None = None
    phenotype_prior: bool = True
    w_phenotype: float = 0.02
    w_lifted: float = 0.05
    w_anchor: float = 0.0
    anchor_std: float = 0.02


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


# ------------------------------------------------------------------------------ terms
# Each term maps a solver Context to (B,) values; ctx.data holds the evidence (see fit_photo).
def _landmarks(ctx: Context) -> torch.Tensor:
    """(B, 33, 3) the bodies' landmarks, once per step: "rest" (the global stage: rigid motion of
    landmarks computed once at the identity; Anny's root transform is x = R x0 + t), "full"
    (from the whole mesh, which the silhouette needs anyway) or "fast" (only the vertices the
    landmarks use)."""
    if getattr(ctx, "_lm", None) is None:
        d, mode, params = ctx.data, ctx.option("landmarks", "fast"), ctx.params
        if mode == "rest":
            ctx._lm = d["rest_lm"] @ rotvec_to_rotmat(params.global_orient).transpose(1, 2) + params.transl[:, None]
        elif mode == "full":
            ctx._lm = d["landmarks"](ctx.output)
        else:
            ctx._lm = d["landmarks_of"](params)
    return ctx._lm


def keypoint_term(ctx: Context) -> torch.Tensor:
    """Confidence-weighted Geman-McClure pixel residuals in units of the robust scale (the
    person's size x ``robust_scale`` x the stage's "scale" option, which may shrink)."""
    d = ctx.data
    uv, _ = d["cam"].project(_landmarks(ctx))
    r = (uv - d["kp"]).norm(dim=-1)
    scale = d["scale"] * ctx.option("scale", 1.0)
    w = d["weights"][ctx.option("weights", "all")]
    return (w * robust(r, scale)).sum(-1) / w.sum().clamp_min(1e-6) / scale


def world_term(ctx: Context) -> torch.Tensor:
    """The detector's metric landmarks: root-relative positions in camera axes, robust."""
    d = ctx.data
    pc = d["cam"].world_to_camera(_landmarks(ctx))
    lh, rh = _IDX["left_hip"], _IDX["right_hip"]
    rel = pc - 0.5 * (pc[:, lh : lh + 1] + pc[:, rh : rh + 1])
    d3 = (rel - d["world"]).norm(dim=-1)
    ww, s = d["world_weights"], d["world_scale"]
    return (ww * robust(d3, s)).sum(-1) / ww.sum() / s


def latent_term(ctx: Context) -> torch.Tensor:
    return (ctx.hyp.pose**2).sum(-1)


def delta_term(ctx: Context) -> torch.Tensor:
    return (ctx.hyp.delta**2).sum((1, 2))


def pose_prior_term(ctx: Context) -> torch.Tensor:
    return ctx.data["prior"](ctx.params.body_pose)


def shape_prior_term(ctx: Context) -> torch.Tensor:
    return shape_prior(ctx.params.shape)


def phenotype_term(ctx: Context) -> torch.Tensor:
    return ctx.data["phenotypes"].penalty(ctx.params.shape)


def lifted_term(ctx: Context) -> torch.Tensor:
    """The regressor's lifted landmarks' depths about the hips (camera axes), each in units of
    the lifter's measured depth error there: the depth the photo cannot decide."""
    d = ctx.data
    pc = d["cam"].world_to_camera(_landmarks(ctx))
    lh, rh = _IDX["left_hip"], _IDX["right_hip"]
    z = pc[..., 2] - 0.5 * (pc[:, lh, 2:3] + pc[:, rh, 2:3])
    return (((z - d["lifted"][..., 2]) / d["lifted_std"]) ** 2).mean(-1)


def anchor_term(ctx: Context) -> torch.Tensor:
    """The landmarks' camera depths against those the silhouette stage started from, in units
    of ``anchor_std`` (metres): the outline may move limbs across the image, not in depth."""
    d = ctx.data
    z = d["cam"].world_to_camera(_landmarks(ctx))[..., 2]
    return (((z - d["anchor_z"]) / d["anchor_std"]) ** 2).mean(-1)


def height_term(ctx: Context) -> torch.Tensor:
    return (standing_height(ctx.hyp.model, ctx.params.shape) - ctx.data["height"]) ** 2


def silhouette_term(ctx: Context) -> torch.Tensor:
    """The sphere-traced soft silhouette of the body's exact field against the person mask:
    body outside the mask costs ``sil_outside``, mask the body leaves uncovered costs the
    pixel's fill weight (``sil_fill``: clothing-aware; 1 without it). Batch 1."""
    from humanfield.fields import MeshField
    from humanfield.render.silhouette import soft_silhouette

    d = ctx.data
    v = ctx.output.vertices[0]
    prev = d.get("sil_field")  # the last step's field: refit its BVH instead of building one
    field = prev.moved(v) if prev is not None and prev.vertices.shape[1:] == v.shape else MeshField(v, ctx.hyp.model.faces)
    d["sil_field"] = field
    # at="min": the ray's closest approach, whose derivative (traced positions held) is that of
    # the image; the paper's last point p_T sits at the box exit on a miss, so moving the body
    # in depth there reads as growing it (one view cannot correct that, two can).
    b = soft_silhouette(field, d["sil_camera"], eta=d["sil_eta"], at=d.get("sil_at", "min"))[0]
    fill = d.get("sil_fill")
    wgt = torch.where(b.detach() > d["sil_target"], d["sil_outside"], 1.0 if fill is None else fill)
    return ((wgt * (b - d["sil_target"]) ** 2).mean() / 0.05).reshape(1)


PHOTO_TERMS = {
    "keypoints": keypoint_term, "world": world_term, "latent": latent_term, "delta": delta_term, "pose_prior": pose_prior_term,
    "shape_prior": shape_prior_term, "height": height_term, "silhouette": silhouette_term, "phenotype": phenotype_term,
    "lifted": lifted_term, "anchor": anchor_term,
}  # fmt: skip


MIN_KEYPOINTS = 6  # the torso's four and two more: fewer leave the body's size and facing unknown


def fit_photo(
    model,
    obs: Observation2D,
    camera: Camera,
    config: PhotoFitConfig = PhotoFitConfig(),
    landmarks: Callable | None = None,
    progress: Progress | None = None,
    pose_prior: PosePrior | None = None,
    init: BodyParams | None = None,
    lifted: torch.Tensor | None = None,
    lifted_std: torch.Tensor | None = None,
    shape_std: torch.Tensor | None = None,
) -> PhotoFit:
    """Fit ``model`` to one person's 2D evidence ``obs`` seen by ``camera`` (see module doc).

    ``init``: a start (batch 1, e.g. the learned regressor's body placed in this camera) that
    replaces the facing and seated starts; when its refined fit still leaves a confident
    keypoint farther than ``config.retry_above`` of the person's size, the usual starts are fitted
    too and the lower loss is kept (``report["init"]`` says which won).

    ``lifted``: (33, 3) the regressor's lifted landmarks (metres about the hips, camera axes)
    and ``lifted_std`` (33,) its measured depth error per landmark (default 0.1 m): the depth
    term ``config.w_lifted`` (with ``init`` only; the fallback starts fit without it).

    ``shape_std``: (S,) the regressor's measured phenotype error (RMS, held-out people). Where
    it is below the population prior's spread, the prior of a phenotype the photo cannot
    decide ("prior" in :func:`~humanfield.body.priors.phenotype_prior`, not given by the user)
    is centred on ``init``'s value with that spread instead (source "regressor" in the report):
    the regressor's estimate is the posterior the population prior stood in for.

    Raises :class:`~humanfield.observe.photo.NoPersonError` (a ValueError) when fewer than
    ``MIN_KEYPOINTS`` keypoints reach ``config.min_confidence``: too little of a person to fit.
    """
    from humanfield.observe.photo import NoPersonError

    conf = np.asarray(obs.confidence, dtype=np.float64).reshape(-1)
    seen = int((np.nan_to_num(conf, nan=0.0) >= config.min_confidence).sum())
    if seen < MIN_KEYPOINTS:
        raise NoPersonError(f"only {seen} of {len(conf)} keypoints are confident (>= {config.min_confidence:g}); "
                            f"a body fit needs {MIN_KEYPOINTS} (is the person mostly hidden or cut off?)")  # fmt: skip
    if init is None:
        return _fit_photo(model, obs, camera, config, landmarks, progress, pose_prior, None)
    fit = _fit_photo(model, obs, camera, config, landmarks, progress, pose_prior, init, lifted, lifted_std, shape_std)
    first = fit.report["starts_refined"][0]
    fit.report["init"] = {"used": "regressor", "worst_keypoint_over_size": first["worst_keypoint_over_size"], "fallback": False}
    if first["worst_keypoint_over_size"] <= config.retry_above:
        return fit
    alt = _fit_photo(model, obs, camera, config, landmarks, progress, pose_prior, None)
    best_alt = min(r["loss"] for r in alt.report["starts_refined"])
    if best_alt < first["loss"]:
        alt.report["init"] = {"used": "starts", "regressor_loss": first["loss"], "fallback": True}
        alt.report["seconds"]["total"] += fit.report["seconds"]["total"]
        return alt
    fit.report["init"]["fallback"] = True
    fit.report["seconds"]["total"] += alt.report["seconds"]["total"]
    return fit


def _fit_photo(model, obs, camera, config, landmarks, progress, pose_prior, init, lifted=None, lifted_std=None, shape_std=None) -> PhotoFit:
    """:func:`fit_photo` from the built-in starts, or from ``init`` alone.

    The stages run on the shared solver (:mod:`humanfield.fit.solver`) with the terms of
    :data:`PHOTO_TERMS`.

    ``pose_prior``: any :class:`~humanfield.body.priors.PosePrior` (default: the hand-set one,
    widened by ``config.prior_widen``); a learned prior is weighted by ``config.w_pose_learned``.

    ``landmarks(output) -> (B, 33, 3)`` gives the body's BlazePose landmarks (default: the
    model's ``blazepose33`` keypoints; a detector-calibrated regressor compares like with like).
    """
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

    from humanfield.body.priors import phenotype_prior

    gender = None if config.gender is None else float(config.gender)
    phen = phenotype_prior(model, gender, config.age) if hasattr(model, "_model") else None
    if phen is not None and init is not None and shape_std is not None:
        phen = phen.with_estimate(init.shape[0].float(), torch.as_tensor(shape_std, dtype=torch.float32), "regressor")
    shape0 = phen.centre[None] if phen is not None and config.phenotype_prior else torch.full((1, model.num_shape), 0.5)
    # The starts: standing from several facing directions, and seated ones (or the given one).
    latent = config.latent_pose and not isinstance(prior, HandSetPosePrior)
    if init is not None:
        labels = ["regressor"]
        hyp = Hypotheses(model, init.global_orient.float(), init.transl.float(), init.body_pose.float(), init.shape.float(),
                         free=prior.free, prior=prior if latent else None, labels=labels)  # fmt: skip
    else:
        yaws = list(config.yaws) + list(config.seated_yaws)
        labels = [f"standing {y:g}" for y in config.yaws] + [f"seated {y:g}" for y in config.seated_yaws]
        b = len(yaws)
        pose0 = torch.zeros(b, model.num_joints, 3)
        if config.seated_yaws:
            pose0[len(config.yaws) :] = seated_pose(model) * torch.zeros(model.num_joints, 1).index_fill(0, torch.tensor(prior.free), 1.0)
        orient0 = torch.tensor([[0.0, 0.0, math.radians(y)] for y in yaws])
        hyp = Hypotheses(model, orient0, centre.float().reshape(1, 3).repeat(b, 1), pose0, shape0.float().repeat(b, 1),
                         free=prior.free, prior=prior if latent else None, labels=labels)  # fmt: skip
    if phen is not None and bool(phen.fixed.any()):
        hyp.shape_fixed = (phen.fixed, phen.centre.float())
    with torch.no_grad():  # the rest body's pelvis is not at its origin: start it at the centre
        if init is None:
            lm0 = landmarks(model(hyp.params()))
            hyp.transl += centre - 0.25 * sum(lm0[:, i] for i in TORSO)
        p0 = hyp.params()
        rest_lm = landmarks(model(BodyParams(torch.zeros_like(p0.global_orient), p0.body_pose, torch.zeros_like(p0.transl), p0.shape, p0.model)))
    wt = torch.zeros_like(w)
    wt[TORSO] = w[TORSO]
    data = {
        "cam": cam, "kp": kp, "scale": config.robust_scale * size_px, "weights": {"all": w, "torso": wt}, "world": world,
        "world_weights": landmark_weights() * conf, "world_scale": config.world_scale, "rest_lm": rest_lm, "landmarks": landmarks,
        "landmarks_of": landmarks_of, "prior": prior, "height": config.height, "phenotypes": phen,
    }  # fmt: skip
    use_lifted = init is not None and lifted is not None and config.w_lifted > 0
    if use_lifted:
        data["lifted"] = torch.as_tensor(lifted, dtype=torch.float32).reshape(1, -1, 3)
        data["lifted_std"] = (torch.full((data["lifted"].shape[1],), 0.1) if lifted_std is None else torch.as_tensor(lifted_std, dtype=torch.float32)).clamp_min(0.02)

    # Which terms count beyond the keypoints (the global stage has the torso keypoints alone).
    extra: dict[str, float] = {}
    if world is not None:
        extra["world"] = config.w_world
    if latent:
        extra["latent"] = config.w_latent
        if config.w_delta is not None:
            extra["delta"] = config.w_delta
    else:
        extra["pose_prior"] = w_pose
    if phen is not None and config.phenotype_prior:
        extra["phenotype"] = config.w_phenotype
    else:
        extra["shape_prior"] = config.w_shape
    if use_lifted:
        extra["lifted"] = config.w_lifted
    if config.height is not None:
        extra["height"] = config.w_height
    moving = ("orient", "transl", "pose", "shape") + (("delta",) if latent and config.w_delta is not None else ())
    lrs = {"shape": 2.0}
    stages_report = []

    def stage(st: Stage, h: Hypotheses) -> Hypotheses:
        h, rep = solve(h, st, PHOTO_TERMS, data, progress)
        stages_report.append(rep.to_dict())
        return h

    # The keypoints' robust scale goes geometrically from the first to the second factor times
    # its final value (graduated non-convexity: a far-off keypoint still pulls at first).
    ta = time.perf_counter()
    hyp = stage(Stage("global", ("orient", "transl"), {"keypoints": 1.0}, config.iters_global, lr=config.lr,
                      options={"landmarks": "rest", "weights": "torso", "scale": (10.0, 4.0)}), hyp)  # fmt: skip
    seconds["global"] = time.perf_counter() - ta
    ta = time.perf_counter()
    iters_kp = config.iters_keypoints if init is None else config.iters_keypoints_init
    hyp = stage(Stage("keypoints", moving, {"keypoints": 1.0, **extra}, iters_kp, lr=config.lr, lr_scale=lrs,
                      keep=hyp.size, options={"scale": (6.0, 2.0)}), hyp)  # fmt: skip
    ranked = stages_report[-1]
    start_losses = {label: loss for label, loss in zip(ranked["kept"], ranked["losses"])}
    ok = conf >= 0.5

    def worst_residual(h: Hypotheses) -> float:
        with torch.no_grad():
            uv, _ = cam.project(landmarks_of(h.params()))
        r = (uv[0] - kp).norm(dim=-1)
        return float(r[ok].max()) / size_px if ok.any() else 0.0

    # The best start; while a confident keypoint stays off by more than ``retry_above`` of the
    # person's size (a wrong basin), the next starts too, keeping the lowest loss.
    iters_refine = config.iters_refine if init is None else config.iters_refine_init
    refine = Stage("refine", moving, {"keypoints": 1.0, **extra}, iters_refine, lr=config.lr, lr_scale=lrs, options={"scale": (2.0, 1.0)})
    tried = []
    for k in range(min(hyp.size, 1 + config.retries)):
        one = stage(refine, hyp.select([k]))
        # Ranked without the lifted depth term (weighted), which only a regressor start has:
        # the fallback's starts are compared on the same evidence.
        rep = stages_report[-1]
        tried.append((rep["losses"][0] - rep["terms"].get("lifted", [0.0])[0], one, one.labels[0], worst_residual(one)))
        if tried[-1][3] <= config.retry_above:
            break
    loss, hyp, best_label, _ = min(tried, key=lambda x: x[0])
    seconds["keypoints"] = time.perf_counter() - ta

    ta = time.perf_counter()
    iters_sil = config.iters_silhouette if init is None else config.iters_silhouette_init
    if obs.mask is not None and iters_sil > 0 and config.w_sil > 0:
        # The comparison in a window around the person (``silhouette_size`` pixels across its
        # longer side), whatever the person's share of the photo: the outline is what counts.
        u0, v0, u1, v1 = _person_window(obs, cam.width, cam.height) if config.silhouette_crop else (0, 0, cam.width, cam.height)
        s = config.silhouette_size / max(u1 - u0, v1 - v0)
        sw, sh = max(8, round((u1 - u0) * s)), max(8, round((v1 - v0) * s))
        target = _area_resize(_window(obs.mask, u0, v0, u1, v1), sw, sh)
        data.update(sil_camera=cam.cropped(u0, v0, u1, v1).resized(sw, sh), sil_target=torch.from_numpy(target.copy()),
                    sil_eta=config.sil_eta, sil_outside=config.sil_outside, sil_at=config.silhouette_at)  # fmt: skip
        if config.clothing:
            from humanfield.observe.clothing import fill_weights

            skin = getattr(obs, "skin", None)
            skin = None if skin is None else _window(skin, u0, v0, u1, v1)
            kp_w = np.asarray(obs.keypoints, np.float64) - np.array([u0, v0])
            fill = fill_weights(skin, kp_w, obs.confidence, sw, sh, sw / (u1 - u0), config.fill_weights)
            data["sil_fill"] = torch.from_numpy(fill)
        # A fine-tuning: fresh Adam moves every parameter by ~lr per step whatever its
        # gradient, so a full learning rate here would first undo the keypoint fit.
        sil_moving = moving if config.silhouette_moves is None else tuple(config.silhouette_moves)
        sil_terms = {"keypoints": 1.0, **extra, "silhouette": config.w_sil}
        if config.w_anchor > 0:
            with torch.no_grad():
                data["anchor_z"] = cam.world_to_camera(landmarks_of(hyp.params()))[..., 2]
            data["anchor_std"] = config.anchor_std
            sil_terms["anchor"] = config.w_anchor
        hyp = stage(Stage("silhouette", sil_moving, sil_terms, iters_sil,
                          lr=config.lr_silhouette, lr_scale=lrs, options={"landmarks": "full"}), hyp)  # fmt: skip
    seconds["silhouette"] = time.perf_counter() - ta

    params = hyp.params().detach()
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
    seconds["total"] = time.perf_counter() - t0
    report = {
        "start": best_label,
        "start_losses": [round(start_losses[lab], 5) for lab in labels],
        "starts_refined": [{"start": lab, "loss": round(l, 5), "worst_keypoint_over_size": round(r_, 4)} for l, _, lab, r_ in tried],
        "depth_init_m": round(depth, 3),
        "phenotypes": {n: {"value": round(float(v), 4), "source": (phen.source[i] if phen is not None and config.phenotype_prior else "photo")}
                       for i, (n, v) in enumerate(zip(model.shape_names, params.shape[0]))},
        "silhouette": {"clothing_aware": bool(config.clothing), "skin_found": getattr(obs, "skin", None) is not None,
                       "lifted_depth_term": bool(use_lifted)},
        "hands": hand_report,
        "camera_tilt_deg": round(tilt, 2),
        "keypoint_error_px": {
            "mean_confident": round(float(r[ok].mean()), 2) if ok.any() else None,
            "max_confident": round(float(r[ok].max()), 2) if ok.any() else None,
            "mean_confident_over_height": round(float(r[ok].mean()) / size_px, 4) if ok.any() else None,
            "max_confident_over_height": round(float(r[ok].max()) / size_px, 4) if ok.any() else None,
            "per_landmark": {n: round(float(x), 2) for n, x in zip(BLAZEPOSE33_NAMES, r)},
        },
        "stages": stages_report,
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


def _person_window(obs, width: int, height: int, margin: float = 0.12) -> tuple[int, int, int, int]:
    """(u0, v0, u1, v1) integer pixel window around the person: the box of the mask (>= 0.5)
    and of the person's box, grown by ``margin`` of its longer side (it may reach past the
    photo's edges)."""
    u0, v0, u1, v1 = obs.bbox
    m = np.asarray(obs.mask) >= 0.5
    if m.any():
        ys, xs = np.nonzero(m)
        u0, v0, u1, v1 = min(u0, xs.min()), min(v0, ys.min()), max(u1, xs.max() + 1), max(v1, ys.max() + 1)
    g = margin * max(u1 - u0, v1 - v0, 8.0)
    return int(np.floor(u0 - g)), int(np.floor(v0 - g)), int(np.ceil(u1 + g)), int(np.ceil(v1 + g))


def _window(image: np.ndarray, u0: int, v0: int, u1: int, v1: int) -> np.ndarray:
    """The (v1 - v0, u1 - u0) window of a 2D float image, zero where it reaches past the image."""
    H, W = image.shape
    out = np.zeros((v1 - v0, u1 - u0), np.float32)
    a0, b0, a1, b1 = max(u0, 0), max(v0, 0), min(u1, W), min(v1, H)
    if a1 > a0 and b1 > b0:
        out[b0 - v0 : b1 - v0, a0 - u0 : a1 - u0] = image[b0:b1, a0:a1]
    return out


def _area_resize(mask: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W) float mask -> (height, width) by area averaging (PIL box filter)."""
    from PIL import Image

    return np.asarray(Image.fromarray(np.asarray(mask, np.float32), mode="F").resize((width, height), Image.BOX), dtype=np.float32)
