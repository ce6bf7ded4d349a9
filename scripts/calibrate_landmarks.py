"""Calibrate the mediapipe landmark regressor (src/humanfield/body/data/mediapipe_blazepose33.safetensors).

Renders random bodies (``make_photo``: any facing direction; 2.5-4 m away; 512 x 512), runs the
real detector on each, learns each landmark as a sparse convex vertex combination (see
``humanfield.body.regressor``) on 80 % of them and reports the detector-to-body offset on the
other 20 %, before (the body model's own BlazePose definition) and after.

    .venv/bin/python scripts/calibrate_landmarks.py --renders 400
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys
import time

import numpy as np
import torch

from humanfield.body import load_body_model
from humanfield.body.keypoints import BLAZEPOSE33_NAMES
from humanfield.body.regressor import MEDIAPIPE_FILE, LandmarkRegressor, calibrate
from humanfield.data.synthetic import make_photo
from humanfield.observe.photo import MediapipeDetector

def radius(name: str) -> float:
    if name in BLAZEPOSE33_NAMES[1:11] or name == "nose":
        return 0.05
    if any(k in name for k in ("pinky", "index", "thumb", "heel", "foot")):
        return 0.06
    return 0.12


def synth(model, count: int, seed: int, size: int = 512):
    """Renders of random bodies (``make_photo``, any facing direction) with detections."""
    det = MediapipeDetector()
    verts, dets, confs, inits, keep = [], [], [], [], []
    P = None
    t0 = time.perf_counter()
    for i in range(count):
        sp = make_photo(model, seed + i, size=size, yaw_range=math.pi)
        d = det.detect(sp.rgb)
        if d is None:
            continue
        if P is None:
            cam = sp.camera
            P = (cam.K[0] @ torch.cat([cam.R[0], cam.t[0][:, None]], 1)).double().numpy()
        with torch.no_grad():
            lm = model(sp.params).keypoints["blazepose33"][0]
        verts.append(sp.vertices.double().numpy())
        dets.append(d.keypoints)
        confs.append(d.confidence)
        inits.append(lm.double().numpy())
        keep.append(i)
        if (i + 1) % 50 == 0:
            print(f"  {i + 1}/{count} renders, {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return {"P": P, "vertices": np.stack(verts), "det": np.stack(dets), "conf": np.stack(confs), "init": np.stack(inits), "index": keep}


def offsets(landmarks: np.ndarray, P: np.ndarray, det: np.ndarray, conf: np.ndarray, min_conf: float = 0.8) -> dict:
    Xh = np.concatenate([landmarks, np.ones(landmarks.shape[:-1] + (1,))], -1)
    x = Xh @ P.T
    uv = x[..., :2] / x[..., 2:]
    e = np.linalg.norm(uv - det, axis=-1)
    ok = conf >= min_conf
    per = {n: round(float(e[:, k][ok[:, k]].mean()), 2) for k, n in enumerate(BLAZEPOSE33_NAMES) if ok[:, k].any()}
    return {"mean_px": round(float(e[ok].mean()), 3), "median_px": round(float(np.median(e[ok])), 3), "per_landmark_px": per}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--renders", type=int, default=400)
    ap.add_argument("--seed", type=int, default=1234)
    ap.add_argument("--out", default=str(MEDIAPIPE_FILE))
    args = ap.parse_args()
    model = load_body_model()
    t0 = time.perf_counter()
    data = synth(model, args.renders, args.seed)
    n = len(data["index"])
    split = int(0.8 * n)
    tr, te = slice(0, split), slice(split, n)
    rest_lm = torch.einsum("kd->kd", model(model.neutral_params()).keypoints["blazepose33"][0].detach())
    radii = np.array([radius(nm) for nm in BLAZEPOSE33_NAMES])
    fit = lambda sl, conf: calibrate(
        data["vertices"][sl], np.repeat(data["P"][None], sl.stop - sl.start, 0), data["det"][sl], conf, model.rest_vertices, rest_lm,
        data["init"][sl], BLAZEPOSE33_NAMES, radii,
    )
    idx, w = fit(tr, data["conf"][tr])
    reg = LandmarkRegressor(idx, w, list(BLAZEPOSE33_NAMES), "mediapipe-pose-full")
    # Second pass without the detections that disagree most (flipped sides, misses).
    pred = np.einsum("mknd,kn->mkd", data["vertices"][tr][:, idx.numpy()], w.double().numpy())
    Xh = np.concatenate([pred, np.ones(pred.shape[:-1] + (1,))], -1) @ data["P"].T
    e = np.linalg.norm(Xh[..., :2] / Xh[..., 2:] - data["det"][tr], axis=-1)
    conf2 = np.where(e > 15.0, 0.0, data["conf"][tr])
    idx, w = fit(tr, conf2)
    reg = LandmarkRegressor(idx, w, list(BLAZEPOSE33_NAMES), "mediapipe-pose-full")
    after = np.einsum("mknd,kn->mkd", data["vertices"][te][:, idx.numpy()], w.double().numpy())
    info = {
        "model": model.name,
        "renders": args.renders,
        "detected": n,
        "train": split,
        "test": n - split,
        "before_test": offsets(data["init"][te], data["P"], data["det"][te], data["conf"][te]),
        "after_test": offsets(after, data["P"], data["det"][te], data["conf"][te]),
        "seconds": round(time.perf_counter() - t0, 1),
        "command": "python scripts/calibrate_landmarks.py --renders %d --seed %d" % (args.renders, args.seed),
    }
    reg.info = info
    reg.save(args.out)
    res = pathlib.Path(__file__).resolve().parents[1] / "benchmarks" / "results" / "landmark_calibration.json"
    res.parent.mkdir(parents=True, exist_ok=True)
    res.write_text(json.dumps(info, indent=1))
    print(json.dumps({k: (v if not isinstance(v, dict) else {kk: vv for kk, vv in v.items() if kk != "per_landmark_px"}) for k, v in info.items()}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
