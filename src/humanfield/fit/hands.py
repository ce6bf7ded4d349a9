"""Fit the fingers (and the wrists) of a fitted body to detected hand landmarks.

It runs on the shared solver (:mod:`humanfield.fit.solver`: one hypothesis whose free joints
are the fitted hands' fingers and wrists; the terms of :data:`HAND_TERMS`). For each detected
hand the 15 finger joints' angles (:mod:`humanfield.body.hands`: flexion,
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
import math
import time

import torch

from humanfield.body import BodyParams
from humanfield.body.hands import HAND_SEGMENTS, hand_keypoints, hand_prior, hand_rig, relaxed_angles, set_fingers
from humanfield.fit.objectives import robust
from humanfield.fit.solver import Context, Hypotheses, Stage, solve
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
    kp = torch.stack([torch.as_tensor(hands[s].keypoints, dtype=torch.float32) for s in sides])  # (S, 21, 2)
    size = torch.tensor([hands[s].size_px for s in sides])
    world = [hands[s].world for s in sides]
    data = {"sides": sides, "rigs": rigs, "kp": kp, "size": size[:, None], "cam": camera.to(dtype=torch.float32), "wseg": None,
            "a_uv": torch.zeros(len(sides), len(ANCHORS), 2), "a_w": torch.zeros(len(sides), len(ANCHORS))}  # fmt: skip
    if config.w_world > 0 and all(w is not None for w in world):
        wl = torch.stack([torch.as_tensor(w, dtype=torch.float32) for w in world])
        data["wseg"] = torch.nn.functional.normalize(wl[:, _CHILD] - wl[:, _PARENT], dim=-1)  # (S, 20, 3)
    for k, s in enumerate(sides):
        if s in anchors:
            uv_a, conf_a = (torch.as_tensor(x, dtype=torch.float32) for x in anchors[s])
            data["a_uv"][k] = uv_a[1:] - uv_a[:1]
            data["a_w"][k] = conf_a[1:] * conf_a[0]
    # One hypothesis on the shared solver: only the fitted hands' finger joints (and wrists) move.
    free = sorted({j for r in rigs for j in r.joints} | ({r.wrist for r in rigs} if config.wrist else set()))
    hyp = Hypotheses(model, base.global_orient, base.transl, pose, base.shape, free=free, labels=["hands"])
    data["wrist_index"] = torch.tensor([free.index(r.wrist) for r in rigs]) if config.wrist else None
    data["wrist_rest"] = pose[0, [r.wrist for r in rigs]].float()
    weights = {"hand_landmarks": 1.0, "hand_anchor": config.w_anchor, "hand_prior": config.w_prior, "wrist": config.w_wrist if config.wrist else 0.0}
    if data["wseg"] is not None:
        weights["hand_directions"] = config.w_world
    hyp, rep = solve(hyp, Stage("hands", ("pose",), weights, config.iters, lr=config.lr,
                                options={"scale": (config.robust_start, config.robust_scale)}), HAND_TERMS, data)  # fmt: skip
    with torch.no_grad():
        final = hyp.body_pose().to(pose)
        ctx = Context(hyp, None, 1.0, data)
        r = _residuals(ctx)[1]
        e3d = hand_directions_term(ctx) if data["wseg"] is not None else None
    for k, s in enumerate(sides):
        turn = float((final[0, rigs[k].wrist] - pose[0, rigs[k].wrist]).norm()) if config.wrist else 0.0
        report[s].update(
            {
                "error_px_mean": round(float(r[k].mean()), 2),
                "error_px_max": round(float(r[k].max()), 2),
                "error_over_hand_size": round(float(r[k].mean() / size[k]), 4),
                "direction_error": round(float(e3d[k]), 4) if e3d is not None else None,
                "wrist_correction_deg": round(math.degrees(turn), 1),
            }
        )
    report["steps"] = rep.steps
    report["seconds"] = round(time.perf_counter() - t0, 3)
    return BodyParams(base.global_orient, final, base.transl, base.shape, base.model), report


_PARENT = torch.tensor([a for a, _ in HAND_SEGMENTS])
_CHILD = torch.tensor([b for _, b in HAND_SEGMENTS])


# ------------------------------------------------------------------------------ terms
# Functions of a solver Context (humanfield.fit.solver) over one body; each returns (1,).
def _residuals(ctx: Context) -> tuple[torch.Tensor, torch.Tensor]:
    """The fitted hands' landmark pixels (S, 21, 2) and the residuals (S, 20) of the 20 after
    the wrist, relative to the wrist (cached on the context)."""
    if getattr(ctx, "_hand", None) is None:
        d = ctx.data
        pts = _hand_points(ctx.hyp.model, ctx.params, d["sides"])[0]  # (S, 21, 3)
        uv, _ = d["cam"].project(pts.reshape(1, -1, 3))
        uv = uv[0].reshape(len(d["sides"]), 21, 2)
        r = ((uv - uv[:, :1]) - (d["kp"] - d["kp"][:, :1])).norm(dim=-1)[:, 1:]
        ctx._hand = (uv, r, pts)
    return ctx._hand[0], ctx._hand[1]


def hand_landmarks_term(ctx: Context) -> torch.Tensor:
    """Geman-McClure residuals in hand sizes (the scale from the stage's "scale" option)."""
    _, r = _residuals(ctx)
    scale = ctx.data["size"] * ctx.option("scale", 0.1)
    return (robust(r, scale) / scale).mean(-1).sum().reshape(1)


def hand_anchor_term(ctx: Context) -> torch.Tensor:
    """Agreement with the body detector's index, pinky and thumb (relative to its wrist)."""
    d = ctx.data
    if not bool((d["a_w"] > 0).any()):
        return torch.zeros(1)
    uv, _ = _residuals(ctx)
    ra = ((uv[:, list(ANCHORS.values())] - uv[:, :1]) - d["a_uv"]).norm(dim=-1)
    sa = d["size"] * 0.5
    return ((d["a_w"] * robust(ra, sa) / sa).sum(-1) / d["a_w"].sum(-1).clamp_min(1e-6)).sum().reshape(1)


def hand_directions_term(ctx: Context) -> torch.Tensor:
    """(S,) 1 - cos between the body's hand segments (camera axes) and the landmarker's."""
    _residuals(ctx)
    pts = ctx._hand[2]
    d = ctx.data
    pc = d["cam"].world_to_camera(pts.reshape(1, -1, 3))[0].reshape(pts.shape)
    seg = torch.nn.functional.normalize(pc[:, _CHILD] - pc[:, _PARENT], dim=-1)
    e = (1.0 - (seg * d["wseg"]).sum(-1)).mean(-1)
    return e if ctx.stage is None else e.sum().reshape(1)


def hand_prior_term(ctx: Context) -> torch.Tensor:
    pose = ctx.params.body_pose
    return sum(hand_prior(r.angles(pose[:, list(r.joints)])) for r in ctx.data["rigs"])


def wrist_term(ctx: Context) -> torch.Tensor:
    """Squared rotation-vector change of the wrists (the correction pulled towards none)."""
    d = ctx.data
    if d["wrist_index"] is None:
        return torch.zeros(1)
    w = ctx.params.body_pose[:, [r.wrist for r in d["rigs"]]]
    return ((w - d["wrist_rest"]) ** 2).sum((1, 2))


HAND_TERMS = {"hand_landmarks": hand_landmarks_term, "hand_anchor": hand_anchor_term, "hand_directions": hand_directions_term,
              "hand_prior": hand_prior_term, "wrist": wrist_term}  # fmt: skip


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
