"""How far the photo fits of issue 36's held-out table are from the true naked bodies (the 32
people of ``benchmarks/run.py --only deephuman-fine:32``, their kept fits): per vertex, the mean
error across the image (x, y) and in depth (z, after the z-shift), with the truth scaled about
the camera centre to the fit's mean depth as the table does, and the volume ratio.

    .venv/bin/python benchmarks/deephuman_fit_error.py [--out FILE]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time

import numpy as np
import torch

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results" / f"deephuman_fit_error_{time.strftime('%Y-%m-%d')}.json"))
    args = ap.parse_args()
    from areas.deephuman import _held_out_fits
    from humanfield.fit.reconstruct import default_detail_checkpoint
    from deephuman_fit_limits import _pairs
    from humanfield.models.deephuman_data import Detailer

    cfg, model, eng, fits = _held_out_fits(Detailer.load(str(default_detail_checkpoint())))
    fitted = dataclasses.replace(cfg, body="fitted")

    def volume(v):
        t = v[model.faces]
        return float((t[:, 0] * torch.linalg.cross(t[:, 1], t[:, 2])).sum() / 6)

    rows = []
    for k in range(4):  # the table's 32 people: engine batches 0-3
        for a, b in _pairs(model, eng, k, fitted, fits):  # matched by the dressed truth: a missed person leaves no gap
            cam = a["camera"]
            fc = cam.world_to_camera(a["estimate"][None].float())[0]
            tc = cam.world_to_camera(b["estimate"][None].float())[0]
            tc = tc * (fc[:, 2].mean() / tc[:, 2].mean())
            d = fc - tc
            d[:, 2] -= d[:, 2].mean()
            rows.append({"across_cm": 100 * float(d[:, :2].norm(dim=1).mean()), "depth_cm": 100 * float(d[:, 2].abs().mean()), "volume_ratio": volume(fc) / volume(tc)})
    res = {"case": "deephuman-fit-error", "people": len(rows), **{f"mean_{k}": float(np.mean([r[k] for r in rows])) for k in rows[0]}, "per_person": rows}
    print(f"{len(rows)} people: across the image {res['mean_across_cm']:.2f} cm, in depth {res['mean_depth_cm']:.2f} cm, volume ratio {res['mean_volume_ratio']:.3f}")
    pathlib.Path(args.out).write_text(json.dumps(res, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
