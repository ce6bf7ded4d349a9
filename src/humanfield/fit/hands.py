"""Fit the fingers (and the wrists) of a fitted body to detected hand landmarks.

For each detected hand the 15 finger joints' angles (:mod:`humanfield.body.hands`: flexion,
abduction, twist about axes of the rest skeleton) and a correction of the wrist's rotation are
optimised (Adam), the rest of the body held fixed, against

* the 20 landmarks after the wrist in the image, relative to the wrist (the wrist's place is
  the arm's business, settled by the body fit): Geman-McClure robust pixel residuals in units of
  the hand's size in pixels (a small hand in a full-body photo counts as much as a close-up),
  the robust scale shrinking from ``robust_start`` to ``robust_scale`` hand sizes (graduated
  non-convexity: a finger far off still pulls at first);
* the 3D direction of the hand's 20 segments from the landmarker's metric "world" landmarks
  (camera-aligned axes): 1 - cos between the body's and the detector's segment, which settles
  what the image leaves open (is a finger curled towards or away from the camera);
* the body detector's own hand points (BlazePose's index and pinky knuckles and thumb, relative
  to its wrist), when given: the two detectors must agree on where the hand points, so that a
  tiny or misread hand cannot turn the wrist over;
* the hand prior (relaxed hand, flexion range) and a pull of the wrist correction towards 0.

Hands smaller than ``min_size_px`` are not fitted (a landmarker reading of a few pixels says
more about noise than about fingers).

Hands that were not detected get the relaxed pose (:data:`~humanfield.body.hands.RELAXED_FLEXION`).
"""

from __future__ import annotations

import dataclasses
import time

import torch

from humanfield.body import BodyParams
from humanfield.body.hands import HAND_SEGMENTS, hand_keypoints, hand_prior, hand_rig, relaxed_angles, set_fingers
from humanfield.fit.objectives import robust
from humanfield.geometry.camera import Camera


@dataclasses.dataclass
class HandFitConfig:
    """Options of :func:`fit_hands`.

    Attributes:
        iters, lr: Adam steps and learning rate (radians per step at the start).
        robust_scale, robust_start: final and first Geman-McClure scale of the landmark
            residuals, in hand sizes.
        w_world: weight of the segment-direction term (0 turns it off).
        w_prior: weight of :func:`~humanfield.body.hands.hand_prior`.
        wrist: also correct the wrist's rotation; w_wrist weighs its squared norm (radians).
        min_score: hands the landmarker scored lower are treated as not seen.
        min_size_px: hands smaller than this (pixels across) are treated as not seen.
        w_anchor: weight of the agreement with the body detector's hand points.
    """

    iters: int = 60
    lr: float = 0.1
    robust_scale: float = 0.1
    robust_start: float = 1.0
    w_world: float = 0.5
    w_prior: float = 0.002
    wrist: bool = True
    w_wrist: float = 0.05
    min_score: float = 0.5
    min_size_px: float = 16.0
    w_anchor: float = 0.3


# The body detector's hand points (BlazePose) as hand landmarks: index and pinky knuckles (MCP),
# the thumb's IP joint (humanfield.body.keypoints.BLAZEPOSE_SOURCES).
ANCHORS = {"index": 5, "pinky": 17, "thumb": 3}


def _hand_points(model, params: BodyParams, sides: tuple[str, ...]) -> torch.Tensor:
    """(B, S, 21, 3) landmarks of ``sides``: the fingertip-only forward when the model has one."""
    if hasattr(model, "hand_points"):
        pts = model.hand_points(params, sides)
    else:
        out = model(params)
        pts = torch.cat([hand_rig(model, s).points(out.joints, out.vertices) for s in sides], dim=1)
    return pts.reshape(pts.shape[0], len(sides), 21, 3)


def fit_hands(
    model, params: BodyParams, camera: Camera, hands: dict, config: HandFitConfig = HandFitConfig(), anchors: dict | None = None
) -> tuple[BodyParams, dict]:
    """``params`` (batch 1) with the fingers of each hand in ``hands`` ({"left"/"right":
    :class:`~humanfield.observe.hands.HandObservation`}) fitted, the others relaxed.

    ``anchors``: {"left"/"right": ((4, 2) pixels of the body detector's wrist, index, pinky and
    thumb, (4,) confidences)}, see :func:`pose_anchors`.

    Returns the new parameters (detached) and a report: per side whether it was fitted, the
    mean and largest landmark error in pixels (relative to the wrist) and over the hand's size."""
    t0 = time.perf_counter()
    base = params.detach()
    pose = base.body_pose.clone()
    sides = tuple(
        s for s in ("left", "right") if s in hands and hands[s].score >= config.min_score and hands[s].size_px >= config.min_size_px
    )
    for s in ("left", "right"):
        if s not in sides:
            pose = set_fingers(pose, hand_rig(model, s), relaxed_angles(pose.dtype))
    report: dict = {s: {"fitted": s in sides} for s in ("left", "right")}
    for s in ("left", "right"):
        if s in hands and s not in sides:
            report[s]["skipped"] = "too small" if hands[s].size_px < config.min_size_px else "low score"
    anchors = anchors or {}
    if not sides:
        report["seconds"] = round(time.perf_counter() - t0, 3)
        return BodyParams(base.global_orient, pose, base.transl, base.shape, base.model), report

    rigs = [hand_rig(model, s) for s in sides]
    dtype = pose.dtype
    kp = torch.stack([torch.as_tensor(hands[s].keypoints, dtype=dtype) for s in sides])  # (S, 21, 2)
    size = torch.tensor([hands[s].size_px for s in sides], dtype=dtype)
    base_scale = size[:, None]
    par, chi = torch.tensor([a for a, _ in HAND_SEGMENTS]), torch.tensor([b for _, b in HAND_SEGMENTS])
    world = [hands[s].world for s in sides]
    use_world = config.w_world > 0 and all(w is not None for w in world)
    if use_world:
        wl = torch.stack([torch.as_tensor(w, dtype=dtype) for w in world])
        wseg = torch.nn.functional.normalize(wl[:, chi] - wl[:, par], dim=-1)  # (S, 20, 3)
    cam = camera.to(dtype=dtype)
    angles = torch.stack([relaxed_angles(dtype)] * len(sides)).requires_grad_(True)
    wrist = torch.zeros(len(sides), 3, dtype=dtype, requires_grad=True)
    wrist_idx = torch.tensor([r.wrist for r in rigs])
    aidx = torch.tensor(list(ANCHORS.values()))
    a_uv = torch.zeros(len(sides), len(ANCHORS), 2, dtype=dtype)
    a_w = torch.zeros(len(sides), len(ANCHORS), dtype=dtype)
    for k, s in enumerate(sides):
        if s in anchors:
            uv_a, conf_a = (torch.as_tensor(x, dtype=dtype) for x in anchors[s])
            a_uv[k] = uv_a[1:] - uv_a[:1]
            a_w[k] = conf_a[1:] * conf_a[0]

    def posed(angles: torch.Tensor, wrist: torch.Tensor) -> BodyParams:
        p = pose
        for k, r in enumerate(rigs):
            p = set_fingers(p, r, angles[k : k + 1])
        if config.wrist:
            p = p.index_add(1, wrist_idx, wrist[None])
        return BodyParams(base.global_orient, p, base.transl, base.shape, base.model)

    def terms(angles, wrist, scale):
        pts = _hand_points(model, posed(angles, wrist), sides)[0]  # (S, 21, 3)
        uv, _ = cam.project(pts.reshape(1, -1, 3))
        uv = uv[0].reshape(len(sides), 21, 2)
        r = ((uv - uv[:, :1]) - (kp - kp[:, :1])).norm(dim=-1)[:, 1:]
        e2d = (robust(r, scale) / scale).mean(-1)  # (S,)
        if config.w_anchor > 0 and bool((a_w > 0).any()):
            ra = ((uv[:, aidx] - uv[:, :1]) - a_uv).norm(dim=-1)
            sa = base_scale * 0.5
            e2d = e2d + config.w_anchor * (a_w * robust(ra, sa) / sa).sum(-1) / a_w.sum(-1).clamp_min(1e-6)
        e3d = torch.zeros_like(e2d)
        if use_world:
            pc = cam.world_to_camera(pts.reshape(1, -1, 3))[0].reshape(len(sides), 21, 3)
            seg = torch.nn.functional.normalize(pc[:, chi] - pc[:, par], dim=-1)
            e3d = (1.0 - (seg * wseg).sum(-1)).mean(-1)
        return e2d, e3d, r

    params_opt = [angles] + ([wrist] if config.wrist else [])
    opt = torch.optim.Adam(params_opt, lr=config.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(config.iters, 1), eta_min=0.1 * config.lr)
    for it in range(config.iters):
        opt.zero_grad()
        f = it / max(config.iters - 1, 1)
        scale = base_scale * config.robust_start * (config.robust_scale / config.robust_start) ** f
        e2d, e3d, _ = terms(angles, wrist, scale)
        total = (e2d + config.w_world * e3d).sum() + config.w_prior * hand_prior(angles).sum()
        if config.wrist:
            total = total + config.w_wrist * (wrist**2).sum()
        total.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        e2d, e3d, r = terms(angles, wrist, base_scale * config.robust_scale)
        out = posed(angles, wrist)
    for k, s in enumerate(sides):
        report[s].update(
            {
                "error_px_mean": round(float(r[k].mean()), 2),
                "error_px_max": round(float(r[k].max()), 2),
                "error_over_hand_size": round(float(r[k].mean() / size[k]), 4),
                "direction_error": round(float(e3d[k]), 4) if use_world else None,
                "wrist_correction_deg": round(float(wrist[k].detach().norm()) * 57.29578, 1) if config.wrist else 0.0,
            }
        )
    report["seconds"] = round(time.perf_counter() - t0, 3)
    return BodyParams(out.global_orient.detach(), out.body_pose.detach(), out.transl.detach(), out.shape.detach(), out.model), report


def pose_anchors(obs) -> dict:
    """The body detector's wrist, index, pinky and thumb per side of an Observation2D, as
    :func:`fit_hands` takes them."""
    names = list(obs.names)
    out = {}
    for s in ("left", "right"):
        try:
            idx = [names.index(f"{s}_{k}") for k in ("wrist", "index", "pinky", "thumb")]
        except ValueError:
            return {}
        out[s] = (obs.keypoints[idx], obs.confidence[idx])
    return out


def hands_in_view(model, params: BodyParams, camera: Camera) -> torch.Tensor:
    """(2, 21, 2) pixels of the left and right hand landmarks of a fitted body (for reports)."""
    with torch.no_grad():
        pts = hand_keypoints(model, model(params))
        uv, _ = camera.to(dtype=pts.dtype).project(pts)
    return uv[0].reshape(2, 21, 2)
