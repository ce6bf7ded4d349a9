"""How much of issue 36's held-out gap is the photo fit's body, and whether the fitter's own
options close it (issue 36, sixth session).

``decompose``: the 32 people of ``benchmarks/run.py --only deephuman-fine:32`` (their kept
fits) through the shipped Detailer (outline blended, no normal refinement) given four bodies:
the photo fit, the true naked body (at the fit's mean depth, as the table's truth), the fit's
projection with the true body's depth per vertex (each fitted vertex slid along its camera ray
to the true vertex's depth: only the depth error left out), and the true projection with the
fit's depth (only the error across the image left out). IoU z-shift at 128 x 192 x 128.

``variants``: the photo fitter with other options (``PhotoFitConfig`` fields as JSON) on the
campaign's validation people (the "test" mocap subjects, engine seed 1; never the benchmark's
seed 7), each fitted afresh (5-13 s a person): the Detailer's IoU and the fit's mean error per
vertex across the image and in depth (after the z-shift) against the true naked body.

    .venv/bin/python benchmarks/deephuman_fit_limits.py decompose [--people 32] [--bodies fit truth ...]
    .venv/bin/python benchmarks/deephuman_fit_limits.py variants [--people 16] [--variant NAME JSON ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import tempfile
import time

import numpy as np
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

# The options tried in the sixth session (the silhouette stage moving every parameter with the
# depths anchored; a longer, faster silhouette stage; the outline without the clothing weights).
VARIANTS = {
    "default": {},
    "silhouette moves all, depth anchored": {"silhouette_moves": None, "w_anchor": 1.0},
    "silhouette 30 steps at lr 0.01": {"iters_silhouette": 30, "lr_silhouette": 0.01},
    "no clothing weights": {"clothing": False},
}


DECOMPOSE = ("fit", "truth", "fit_projection_true_depth", "true_projection_fit_depth")


def _detail_iou(det, model, ex, vertices_w, truth_c) -> float:
    """The shipped Detailer (outline blended, no refinement) on body vertices (V, 3) in the
    world of ``ex``'s camera: IoU z-shift against the true dressed vertices ``truth_c`` (camera)."""
    from humanfield.body import BodyParams
    from humanfield.fit.dressed import outline_offsets
    from humanfield.metrics import iou_zshift
    from humanfield.render.raster import parity_occupancy

    cam, ep, faces = ex["camera"], ex["estimate_params"], model.faces
    with torch.no_grad():
        rest = model(BodyParams(torch.zeros(1, 3), torch.zeros_like(ep.body_pose), torch.zeros(1, 3), ep.shape)).vertices[0]
    offsets, _ = outline_offsets(vertices_w, faces, rest, model.part, cam, ex["mask"])
    res = det.predict(vertices_w, faces, model.semantics, cam, ex["mask"], refine=False, parts=model.part, outline=offsets, image=ex.get("photo"))
    origin = torch.as_tensor(np.asarray(res.origin)).float()
    truth = parity_occupancy((truth_c - origin) / float(res.voxel), faces, res.occupancy.shape)
    return float(iou_zshift(torch.from_numpy(res.occupancy), truth)[0])


def _naked_truth(model, ex_truth, cam, dressed_c) -> torch.Tensor:
    """The true naked body (V, 3, camera) of a ``body="truth"`` example, scaled about the camera
    centre as the fitted example's dressed truth ``dressed_c`` was (the same projection)."""
    tc = cam.world_to_camera(ex_truth["estimate"][None].float())[0]
    td = cam.world_to_camera(ex_truth["truth_vertices"][None].float())[0]
    return tc * (dressed_c[:, 2].mean() / td[:, 2].mean())


def _pairs(model, eng, k, cfg, fits):
    """(fitted example, its truth example) of engine batch ``k``, matched by the dressed truth
    (the fitted examples leave out the people the "detector" missed)."""
    from humanfield.models.deephuman_data import examples_from_engine

    fitted = examples_from_engine(model, eng, k, cfg, extras=True, fit_cache=fits)
    truths = examples_from_engine(model, eng, k, dataclasses.replace(cfg, body="truth"), extras=True)
    for ex in fitted:
        cam = ex["camera"]
        d = cam.world_to_camera(ex["truth_vertices"][None].float())[0]

        def gap(t):
            td = cam.world_to_camera(t["truth_vertices"][None].float())[0]
            return float((td * (d[:, 2].mean() / td[:, 2].mean()) - d).abs().mean())

        yield ex, min(truths, key=gap)


def decompose(people: int, bodies: tuple[str, ...] = DECOMPOSE) -> dict:
    from areas.deephuman import _held_out_fits
    from humanfield.fit.reconstruct import default_detail_checkpoint
    from humanfield.models.deephuman_data import Detailer

    det = Detailer.load(str(default_detail_checkpoint()))
    cfg, model, eng, fits = _held_out_fits(det)
    rows, k = [], 0
    while len(rows) < people:
        for ex, tx in _pairs(model, eng, k, cfg, fits):
            if len(rows) >= people:
                break
            cam = ex["camera"]
            dressed = cam.world_to_camera(ex["truth_vertices"][None].float())[0]
            fc = cam.world_to_camera(ex["estimate"][None].float())[0]
            tc = _naked_truth(model, tx, cam, dressed)
            variants = {"fit": fc, "truth": tc, "fit_projection_true_depth": fc * (tc[:, 2:] / fc[:, 2:]),
                        "true_projection_fit_depth": tc * (fc[:, 2:] / tc[:, 2:])}  # fmt: skip
            row = {name: _detail_iou(det, model, ex, (v - cam.t[0]) @ cam.R[0], dressed) for name, v in variants.items() if name in bodies}
            rows.append(row)
            print(len(rows), {n: round(x, 4) for n, x in row.items()}, file=sys.stderr, flush=True)
        k += 1
    means = {f"mean_iou_{n}": float(np.mean([r[n] for r in rows])) for n in rows[0]}
    return {"case": "deephuman-fit-decompose", "people": len(rows), **means, "per_person": rows}


def variants(people: int, chosen: dict[str, dict]) -> dict:
    import humanfield.fit.photo as photo
    from humanfield.body import load_body_model
    from humanfield.fit.reconstruct import default_detail_checkpoint
    from humanfield.models.deephuman_data import Detailer, _engine

    det = Detailer.load(str(default_detail_checkpoint()))
    model = load_body_model("anny")
    cfg = det.data  # the campaign's data: photo fits, 90 % dressed
    eng = _engine(model, "test", 1, cfg, False)
    config_cls = photo.PhotoFitConfig
    out = []
    try:
        for name, overrides in chosen.items():
            fields = {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}
            fit_cfg = dataclasses.replace(config_cls(hands=None), **fields)
            # fitted_bodies builds PhotoFitConfig(hands=None): hand it this variant instead.
            photo.PhotoFitConfig = lambda hands=None, _c=fit_cfg: _c
            rows, k, t0 = [], 0, time.perf_counter()
            with tempfile.TemporaryDirectory() as tmp:  # fresh fits, never the campaign's cache
                while len(rows) < people:
                    for ex, tx in _pairs(model, eng, k, cfg, pathlib.Path(tmp)):
                        if len(rows) >= people:
                            break
                        cam = ex["camera"]
                        dressed = cam.world_to_camera(ex["truth_vertices"][None].float())[0]
                        fc = cam.world_to_camera(ex["estimate"][None].float())[0]
                        d = fc - _naked_truth(model, tx, cam, dressed)
                        d[:, 2] -= d[:, 2].mean()
                        rows.append({"iou": _detail_iou(det, model, ex, ex["estimate"], dressed), "across_cm": 100 * float(d[:, :2].norm(dim=1).mean()),
                                     "depth_cm": 100 * float(d[:, 2].abs().mean())})  # fmt: skip
                    k += 1
            res = {"variant": name, "options": overrides, "people": len(rows), "seconds": time.perf_counter() - t0,
                   **{f"mean_{n}": float(np.mean([r[n] for r in rows])) for n in rows[0]}}  # fmt: skip
            print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in res.items()}), file=sys.stderr, flush=True)
            out.append(res)
    finally:
        photo.PhotoFitConfig = config_cls
    return {"case": "deephuman-fit-variants", "split": "test", "engine_seed": 1, "variants": out}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("mode", choices=["decompose", "variants"])
    ap.add_argument("--people", type=int, default=None, help="people (decompose: 32; variants: 16)")
    ap.add_argument("--bodies", nargs="+", choices=DECOMPOSE, default=list(DECOMPOSE), help="decompose: which bodies (default all four)")
    ap.add_argument("--variant", nargs=2, action="append", metavar=("NAME", "JSON"), help="variants: a PhotoFitConfig override (default: VARIANTS)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    if args.mode == "decompose":
        res = decompose(args.people or 32, tuple(args.bodies))
        for k, v in res.items():
            if k.startswith("mean_"):
                print(f"{k[len('mean_iou_'):]:28s} IoU {v:.4f}")
    else:
        chosen = {n: json.loads(j) for n, j in args.variant} if args.variant else VARIANTS
        res = variants(args.people or 16, chosen)
        for r in res["variants"]:
            print(f"{r['variant']:40s} IoU {r['mean_iou']:.4f}  across {r['mean_across_cm']:.2f} cm  depth {r['mean_depth_cm']:.2f} cm  ({r['seconds']:.0f} s)")
    out = pathlib.Path(args.out or ROOT / "benchmarks" / "results" / f"deephuman_fit_{args.mode}_{time.strftime('%Y-%m-%d')}.json")
    out.write_text(json.dumps(res, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
