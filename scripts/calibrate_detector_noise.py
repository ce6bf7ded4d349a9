"""Measure how mediapipe's BlazePose errs on renders of people, for the training-data engine.

    .venv/bin/python scripts/calibrate_detector_noise.py [--examples 480] [--size 256]

Renders engine people (training subjects' poses, population shapes, half of them dressed,
phone-like cameras) as shaded images, runs the project's detector on each (the same
``observe_photo`` + ``MediapipeDetector`` a real photo goes through), and compares its 33
landmarks with the true ones (the detector-calibrated landmark regressor, projected). Writes
``src/humanfield/data/assets/detector_noise.json``:

* per landmark: bias and robust spread (1.4826 MAD) of the error as a fraction of the person's
  height in the image, the rate of gross errors (beyond 4 spreads) and their scale;
* confidence quantiles for landmarks that are seen and for those that are hidden (occluded
  or outside the image);
* left-right swap rate (the detector reads the person backwards), per-limb miss rate (all of
  an arm's or a leg's landmarks below 0.3 confidence while the limb is seen), person miss rate;
* "world": how mediapipe's metric (world) landmarks err against the true root-centred 3D
  landmarks in camera axes: per example the similarity s R that best maps the truth onto them
  (mediapipe draws a body of about one size, so log s is regressed on the log of the person's
  standing height), the measured rotations themselves (sampled whole by the engine), and the
  residual's per-landmark bias and robust spread (metres) with its gross-error rate.

``--world-only`` keeps the file's 2D statistics and writes only the "world" entry.
"""

import argparse
import json
import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]


def main() -> int:
    from humanfield.body import load_body_model
    from humanfield.body.keypoints import BLAZEPOSE33_NAMES
    from humanfield.data.engine import LIMBS, EngineConfig, TrainingDataEngine, _swap, detector_noise_path
    from humanfield.observe.photo import MediapipeDetector, NoPersonError, Photo, observe_photo

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--examples", type=int, default=480)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--seed", type=int, default=424242)
    ap.add_argument("--out", default=str(detector_noise_path()))
    ap.add_argument("--world-only", action="store_true", help="update only the world-landmark statistics of --out")
    args = ap.parse_args()
    t0 = time.perf_counter()
    model = load_body_model()
    cfg = EngineConfig(width=args.size, height=args.size, outputs=("image", "keypoints", "mask"), batch_size=16, detector_noise="none")
    engine = TrainingDataEngine(model, cfg, seed=args.seed)
    det = MediapipeDetector()
    K = len(BLAZEPOSE33_NAMES)
    mirror = [BLAZEPOSE33_NAMES.index(_swap(n)) for n in BLAZEPOSE33_NAMES]
    errs, confs_vis, confs_hid, vis_all, swaps, limb_miss, found = [], [], [], [], [], {k: [] for k in LIMBS}, []
    world_rows = []  # (scale, rotvec, residual (K, 3), height)
    from humanfield.body.regressor import default_landmarks

    landmarks = default_landmarks(model)
    n_batches = (args.examples + cfg.batch_size - 1) // cfg.batch_size
    for bi in range(n_batches):
        b = engine.batch(bi)
        true3, heights = _true_world(model, landmarks, b)
        for i in range(cfg.batch_size):
            rgb = b["image"][i].numpy()
            true = b["keypoints_true"][i].numpy()
            vis = b["keypoints_visible"][i].numpy()
            rows = np.nonzero(b["mask"][i].numpy().any(1))[0]
            size = float(rows[-1] - rows[0] + 1) if rows.size else float(args.size)
            try:
                obs = observe_photo(Photo(rgb), det)
            except NoPersonError:
                found.append(False)
                continue
            found.append(True)
            kp, conf = np.asarray(obs.keypoints), np.asarray(obs.confidence)
            limbs = [j for j, n in enumerate(BLAZEPOSE33_NAMES) if n.startswith(("left_", "right_")) and vis[j]]
            d_direct = np.linalg.norm(kp[limbs] - true[limbs], axis=1).sum() if limbs else 0.0
            d_swap = np.linalg.norm(kp[mirror][limbs] - true[limbs], axis=1).sum() if limbs else 0.0
            swapped = bool(limbs) and d_swap < 0.7 * d_direct
            swaps.append(swapped)
            if swapped:
                kp, conf = kp[mirror], conf[mirror]
            errs.append((kp - true) / size)
            if obs.world is not None:
                w = np.asarray(obs.world, dtype=np.float64)[mirror] if swapped else np.asarray(obs.world, dtype=np.float64)
                world_rows.append(_similarity_residual(true3[i], w) + (heights[i],))
            vis_all.append(vis)
            confs_vis += list(conf[vis])
            confs_hid += list(conf[~vis])
            for limb, names in LIMBS.items():
                idx = [BLAZEPOSE33_NAMES.index(n) for n in names]
                if vis[idx].all():
                    limb_miss[limb].append(bool((conf[idx] < 0.3).all()))
        print(f"batch {bi + 1}/{n_batches}: {sum(found)} of {len(found)} found", file=sys.stderr, flush=True)
    world = _world_stats(world_rows, K)
    out = pathlib.Path(args.out)
    if args.world_only:
        res = json.loads(out.read_text())
        res["world"] = world
        out.write_text(json.dumps(res, indent=1))
        print(f"wrote the world entry of {out}: {world['examples']} examples, residual median {world['median_residual_m']:.3f} m, "
              f"scale {world['scale_median']:.3f}, rotation median {world['rotation_median_deg']:.1f} deg")
        return 0
    E = np.stack(errs)  # (N, K, 2)
    V = np.stack(vis_all)
    bias = np.zeros((K, 2))
    std = np.zeros((K, 2))
    gross_rate = np.zeros(K)
    gross_scale = np.zeros(K)
    for k in range(K):
        e = E[V[:, k], k] if V[:, k].sum() >= 20 else E[:, k]
        bias[k] = np.median(e, 0)
        std[k] = np.maximum(1.4826 * np.median(np.abs(e - bias[k]), 0), 1e-3)
        z = np.abs((e - bias[k]) / std[k]).max(1)
        out = z > 4
        gross_rate[k] = out.mean()
        gross_scale[k] = float(np.sqrt(np.mean(z[out] ** 2))) if out.any() else 4.0
    q = np.linspace(0, 1, 41)
    res = {
        "detector": det.name,
        "method": "scripts/calibrate_detector_noise.py: engine renders (train subjects, population shapes, half dressed), "
                  f"{args.size} px, observe_photo + MediapipeDetector against the projected calibrated landmarks",
        "examples": len(found), "found": int(sum(found)), "seconds": round(time.perf_counter() - t0, 1),
        "names": list(BLAZEPOSE33_NAMES),
        "bias_over_size": bias.round(5).tolist(),
        "std_over_size": std.round(5).tolist(),
        "gross_rate": gross_rate.round(4).tolist(),
        "gross_scale_over_size": gross_scale.round(3).tolist(),
        "confidence_quantiles_visible": np.quantile(confs_vis, q).round(4).tolist(),
        "confidence_quantiles_hidden": np.quantile(confs_hid, q).round(4).tolist() if confs_hid else [0.0] * len(q),
        "swap_rate": round(float(np.mean(swaps)), 4),
        "limb_miss_rate": {k: round(float(np.mean(v)), 4) if v else 0.0 for k, v in limb_miss.items()},
        "person_miss_rate": round(1 - float(np.mean(found)), 4),
        "median_error_over_size": round(float(np.median(np.linalg.norm(E, axis=2)[V])), 5),
        "world": world,
    }
    out.write_text(json.dumps(res, indent=1))
    print(f"wrote {out}: {res['found']}/{res['examples']} found, median landmark error {res['median_error_over_size']:.4f} "
          f"of the person's height, swaps {res['swap_rate']:.3f}, {res['seconds']:.0f} s")
    return 0


def _true_world(model, landmarks, b):
    """(B, K, 3) true landmarks about the hips' midpoint in camera axes (metres) and (B,) the
    people's standing heights (rest pose) of an engine batch."""
    import torch

    from humanfield.body.params import BodyParams
    from humanfield.body import standing_height

    with torch.no_grad():
        p = BodyParams(b["global_orient"], b["body_pose"], b["transl"], b["shape"])
        lm = landmarks(model(p))
        lm_c = lm @ b["R"].transpose(1, 2) + b["t"][:, None]
        lm_c = lm_c - 0.5 * (lm_c[:, 23:24] + lm_c[:, 24:25])
    return lm_c.double().numpy(), standing_height(model, b["shape"]).double().numpy()


def _similarity_residual(true: np.ndarray, det: np.ndarray):
    """(scale, rotation vector, residual (K, 3)) of det ~ s R true (both about their hips)."""
    from scipy.spatial.transform import Rotation

    det = det - 0.5 * (det[23] + det[24])
    H = true.T @ det
    U, S, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    D = np.diag([1.0, 1.0, d])
    R = Vt.T @ D @ U.T
    s = float(np.trace(np.diag(S) @ D) / (true**2).sum())
    return s, Rotation.from_matrix(R).as_rotvec(), det - s * true @ R.T


def _world_stats(rows, K: int) -> dict:
    """The "world" entry (see the module doc) from (scale, rotvec, residual, height) rows."""
    s = np.array([r[0] for r in rows])
    h = np.array([r[3] for r in rows])
    rv = np.stack([r[1] for r in rows])
    E = np.stack([r[2] for r in rows])  # (N, K, 3)
    A = np.stack([np.ones_like(h), np.log(h)], 1)
    coef, *_ = np.linalg.lstsq(A, np.log(s), rcond=None)
    spread = float(1.4826 * np.median(np.abs(np.log(s) - A @ coef)))
    bias = np.median(E, 0)
    std = np.maximum(1.4826 * np.median(np.abs(E - bias), 0), 1e-3)
    z = np.abs((E - bias) / std).max(2)
    gross = z > 4
    gross_rate = gross.mean(0)
    gross_scale = np.array([float(np.sqrt(np.mean(z[gross[:, k], k] ** 2))) if gross[:, k].any() else 4.0 for k in range(K)])
    return {
        "examples": len(rows),
        "log_scale_vs_log_height": [round(float(c), 5) for c in coef], "log_scale_spread": round(spread, 5),
        "scale_median": round(float(np.median(s)), 4),
        "rotations": rv.round(4).tolist(),
        "rotation_median_deg": round(float(np.degrees(np.median(np.linalg.norm(rv, axis=1)))), 2),
        "bias_m": bias.round(4).tolist(), "std_m": std.round(4).tolist(),
        "gross_rate": gross_rate.round(4).tolist(), "gross_scale": gross_scale.round(3).tolist(),
        "median_residual_m": round(float(np.median(np.linalg.norm(E, axis=2))), 4),
    }


if __name__ == "__main__":
    sys.exit(main())
