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
  an arm's or a leg's landmarks below 0.3 confidence while the limb is seen), person miss rate.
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
    args = ap.parse_args()
    t0 = time.perf_counter()
    model = load_body_model()
    cfg = EngineConfig(width=args.size, height=args.size, outputs=("image", "keypoints", "mask"), batch_size=16, detector_noise="none")
    engine = TrainingDataEngine(model, cfg, seed=args.seed)
    det = MediapipeDetector()
    K = len(BLAZEPOSE33_NAMES)
    mirror = [BLAZEPOSE33_NAMES.index(_swap(n)) for n in BLAZEPOSE33_NAMES]
    errs, confs_vis, confs_hid, vis_all, swaps, limb_miss, found = [], [], [], [], [], {k: [] for k in LIMBS}, []
    n_batches = (args.examples + cfg.batch_size - 1) // cfg.batch_size
    for bi in range(n_batches):
        b = engine.batch(bi)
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
            vis_all.append(vis)
            confs_vis += list(conf[vis])
            confs_hid += list(conf[~vis])
            for limb, names in LIMBS.items():
                idx = [BLAZEPOSE33_NAMES.index(n) for n in names]
                if vis[idx].all():
                    limb_miss[limb].append(bool((conf[idx] < 0.3).all()))
        print(f"batch {bi + 1}/{n_batches}: {sum(found)} of {len(found)} found", file=sys.stderr, flush=True)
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
    }
    out = pathlib.Path(args.out)
    out.write_text(json.dumps(res, indent=1))
    print(f"wrote {out}: {res['found']}/{res['examples']} found, median landmark error {res['median_error_over_size']:.4f} "
          f"of the person's height, swaps {res['swap_rate']:.3f}, {res['seconds']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
