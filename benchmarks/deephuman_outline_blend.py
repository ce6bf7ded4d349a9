"""How much of the outline layer to blend into DeepHuman's growth and removal, and at which
level (issue 36, fourth session): chosen on the campaign's validation people (the "test" mocap
subjects, engine seed 1, the photo fits committed in campaigns/deephuman_v2/fits), not on the
benchmark's (seed 7, ``benchmarks/run.py --only deephuman-fine:32``).

    .venv/bin/python benchmarks/deephuman_outline_blend.py [--people 32] [--out FILE]

Per setting (weight of the outline, surface level; "network" is the checkpoint alone at its
own level): the mean IoU with z-shift at 128 x 192 x 128 against the true dressed person.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
SETTINGS = [(None, None), (0.3, 0.35), (0.3, 0.4), (0.4, 0.35), (0.4, 0.4), (0.4, 0.45), (0.5, 0.45)]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--people", type=int, default=32)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / f"deephuman_outline_blend_{time.strftime('%Y-%m-%d')}.json"))
    args = ap.parse_args()

    from humanfield.body import BodyParams, load_body_model
    from humanfield.fit.dressed import outline_offsets
    from humanfield.fit.reconstruct import default_detail_checkpoint
    from humanfield.metrics import iou_zshift
    from humanfield.models.deephuman_data import Detailer, _engine, examples_from_engine
    from humanfield.models.deephuman_detail import fine_grid
    from humanfield.render.raster import parity_occupancy

    det = Detailer.load(str(default_detail_checkpoint()))
    model = load_body_model("anny")
    cfg = det.data  # the campaign's data: photo fits, 90 % dressed
    eng = _engine(model, "test", 1, cfg, False)
    fits = ROOT / "campaigns" / "deephuman_v2" / "fits"
    faces = model.faces
    ious: dict[str, list[float]] = {str(s): [] for s in SETTINGS}
    k = 0
    while len(ious[str(SETTINGS[0])]) < args.people:
        for ex in examples_from_engine(model, eng, k, cfg, extras=True, fit_cache=fits):
            if len(ious[str(SETTINGS[0])]) >= args.people:
                break
            cam = ex["camera"]
            origin, voxel = torch.from_numpy(np.asarray(ex["origin"])).float(), float(ex["voxel"])
            o2, v2, shape2 = fine_grid(origin, voxel, cfg.volume_shape, 2)
            true_c = cam.world_to_camera(ex["truth_vertices"][None].float())[0]
            truth2 = parity_occupancy((true_c - o2) / v2, faces, shape2)
            with torch.no_grad():
                ep = ex["estimate_params"]
                rest = model(BodyParams(torch.zeros(1, 3), torch.zeros_like(ep.body_pose), torch.zeros(1, 3), ep.shape)).vertices[0]
            offsets, _ = outline_offsets(ex["estimate"], faces, rest, model.part, cam, ex["mask"])
            for w, t in SETTINGS:
                r = det.predict(ex["estimate"], faces, model.semantics, cam, ex["mask"], parts=model.part, outline=None if w is None else offsets,
                                outline_weight=w, threshold=t, image=ex.get("photo"))  # fmt: skip
                ious[str((w, t))].append(float(iou_zshift(torch.from_numpy(r.occupancy), truth2)[0]))
            print(len(ious[str(SETTINGS[0])]), {s: round(float(np.mean(v)), 4) for s, v in ious.items()}, file=sys.stderr, flush=True)
        k += 1
    rows = [{"outline_weight": w, "level": t if t is not None else float(det.meta.get("threshold", 0.5)), "mean_iou_zshift_128": float(np.mean(ious[str((w, t))]))}
            for w, t in SETTINGS]  # fmt: skip
    res = {"case": "deephuman-outline-blend", "people": args.people, "split": "test", "engine_seed": 1, "settings": rows}
    for r in rows:
        print(f"outline {r['outline_weight']!s:5s} level {r['level']:.2f}: IoU {r['mean_iou_zshift_128']:.4f}")
    pathlib.Path(args.out).write_text(json.dumps(res, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
