"""DeepHuman's rules after the network (issue 36), one at a time, on the real photos.

The 10 hand-masked people (examples' ryota and testdata's photos_coco, as
``benchmarks/run.py --only deephuman-real-masks``) are fitted once by ``reconstruct --detail
none`` (kept in --work), then the Detailer runs on each fit with each variant of its rules; the
detailed surface's silhouette is scored against the hand mask and the detector's:

    .venv/bin/python benchmarks/deephuman_rules.py [--checkpoint CKPT] [--out FILE]

Variants: ``columns`` (the hull and the ray rule on the grid's columns at the body's mean
depth, as training applies them), ``photo`` (the default: in perspective, voxel by voxel, at
the photo's pixels, the hull dilated by 1 % of the person's height), ``photo, hull 0.5 %``,
``photo, no part bounds`` (the network's 3 cm removal bound everywhere), ``photo, one-cell
walls`` (the ray rule's walls one cell deep instead of as deep as the pixel lies inside the
mask), ``photo, unsmoothed walls`` (the filled cells left as boxes).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import pickle
import sys
import time

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

VARIANTS = {
    "columns": {"silhouette": "columns"},
    "photo": {},
    "photo, hull 0.5 %": {"hull_margin": 0.005},
    "photo, no part bounds": {"part_bounds": {}},
    "photo, one-cell walls": {"fill_depth": False},
    "photo, unsmoothed walls": {"smooth_fill": False},
}


def _fits(work: pathlib.Path, model) -> list[dict]:
    """Every hand-masked person's photo fit (vertices, camera, detector mask, hand mask), made
    once and kept in ``work``."""
    path = work / "fits.pkl"
    if path.is_file():
        return pickle.loads(path.read_bytes())
    from areas.deephuman import hand_masked_people
    from humanfield.fit.reconstruct import ReconstructConfig, reconstruct
    from humanfield.observe.photo import MediapipeDetector, load_photo

    det = MediapipeDetector()
    out = []
    for name, photo, hand, box in hand_masked_people():
        rec = reconstruct(load_photo(photo), model, det, ReconstructConfig(detail="none", dressed=False, bbox=box))
        out.append({"name": name, "vertices": rec.output.vertices[0].detach().clone(), "camera": rec.camera, "mask": np.asarray(rec.observation.mask),
                    "hand": hand})  # fmt: skip
        print(f"fitted {name}", file=sys.stderr, flush=True)
    work.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(out))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--checkpoint", default=None, help="a DeepHuman network (default: the shipped one)")
    ap.add_argument("--work", default="runs/deephuman_rules", help="where the photo fits are kept between runs")
    ap.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results" / f"deephuman_rules_{time.strftime('%Y-%m-%d')}.json"))
    args = ap.parse_args()

    from humanfield.body import load_body_model
    from humanfield.fit.reconstruct import _upsample_mask, default_detail_checkpoint, mask_iou, render_camera
    from humanfield.models.deephuman_detail import Detailer
    from humanfield.render.raster import render_mesh

    model = load_body_model("anny")
    ckpt = args.checkpoint or str(default_detail_checkpoint())
    det = Detailer.load(ckpt)
    fits = _fits(pathlib.Path(args.work), model)
    res: dict = {"checkpoint": ckpt, "people": len(fits), "variants": {}}
    for name, kw in VARIANTS.items():
        rows = []
        for c in fits:
            t = time.perf_counter()
            r = det.predict(c["vertices"], model.faces, model.semantics, c["camera"], c["mask"], parts=model.part, **kw)
            seconds = time.perf_counter() - t
            mesh = r.mesh()
            hand = c["hand"]
            hit = render_mesh(mesh.vertices.float(), mesh.faces, render_camera(c["camera"])).hit[0].numpy()
            hit = _upsample_mask(_upsample_mask(hit, c["camera"].width, c["camera"].height), hand.shape[1], hand.shape[0])
            dm = _upsample_mask(np.asarray(c["mask"]) >= 0.5, hand.shape[1], hand.shape[0])
            rows.append({"photo": c["name"], "iou_vs_hand": mask_iou(hit, hand), "iou_vs_detector": mask_iou(hit, dm), "seconds": seconds})
        summary = {k: float(np.mean([r[k] for r in rows])) for k in ("iou_vs_hand", "iou_vs_detector", "seconds")}
        res["variants"][name] = {**{f"mean_{k}": v for k, v in summary.items()}, "rows": rows}
        print(f"{name:24s} vs hand {summary['iou_vs_hand']:.3f}  vs detector {summary['iou_vs_detector']:.3f}  "
              f"ryota vs detector {rows[0]['iou_vs_detector']:.3f}  {summary['seconds']:.2f} s", flush=True)  # fmt: skip
    pathlib.Path(args.out).write_text(json.dumps(res, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
