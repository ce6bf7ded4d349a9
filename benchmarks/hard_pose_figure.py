"""Pictures of hard-pose fits with the learned start: per row the input scan, the learned
start (the body fitted to the network's correspondences alone) and the final fit, each over
the truth's silhouette colour, from the front and the side.

    .venv/bin/python benchmarks/hard_pose_figure.py --out docs/images/hard_pose_fits.png [--seed 100] [--start learned]

One held-out scan (test subjects) of each hard-pose family: arms up, knee raised, crouch,
sitting, lying. Prints each row's PVE (start and final) and seconds.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import numpy as np
import torch


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="docs/images/hard_pose_fits.png")
    ap.add_argument("--seed", type=int, default=100)
    ap.add_argument("--start", default="learned", choices=["learned", "search"])
    ap.add_argument("--size", type=int, default=200)
    args = ap.parse_args()

    from humanfield.body import load_body_model
    from humanfield.data.poses import HARD_POSES
    from humanfield.data.synthetic import make_scan
    from humanfield.fields import MeshField
    from humanfield.fit import FitConfig
    from humanfield.fit.scan import fit_body
    from humanfield.io import save_image
    from humanfield.observe import scan_observation
    from humanfield.render import render
    from humanfield.render.images import shaded_picture, strip
    from humanfield.render.views import view_cameras

    model = load_body_model()
    rows, figures = [], []
    for kind in HARD_POSES:
        scan = make_scan(model, args.seed, "naked", poses=f"hard:{kind}")
        obs = scan_observation(scan.mesh)
        seen: dict = {}

        def watch(stage, params, frame, scan=scan, seen=seen):
            if stage == "learned start" or (stage == "global" and "start" not in seen):
                with torch.no_grad():
                    v = model(params).vertices[0].double()
                seen["start"] = scan.to_scan.inverse().compose(frame.inverse()).apply(v)

        t = time.perf_counter()
        fit = fit_body(model, obs, FitConfig(start=args.start), on_stage=watch)
        seconds = time.perf_counter() - t
        final = scan.to_scan.inverse().compose(fit.to_body.inverse()).apply(fit.vertices.double())
        truth = scan.vertices
        data_v = scan.to_scan.inverse().apply(scan.mesh.vertices.double())
        pve = lambda v: 1000 * float((v - truth).norm(dim=-1).mean())  # noqa: E731
        rec = {"pose": kind, "seed": args.seed, "start": args.start, "pve_start_mm": pve(seen["start"]), "pve_mm": pve(final),
               "seconds": seconds, "converged": fit.report["converged"], "fallback": fit.report.get("fallback", {}).get("kept")}  # fmt: skip
        print(json.dumps(rec), flush=True)
        figures.append(rec)
        ref = MeshField(truth.float(), model.faces)
        panels = []
        for yaw in (0.0, 90.0):
            cam = view_cameras(ref, yaw, width=args.size, margin=0.2)
            panels.append(shaded_picture(render(MeshField(data_v.float(), scan.mesh.faces), cam, with_semantics=False), colour=(199, 180, 160)))
            panels.append(shaded_picture(render(MeshField(seen["start"].float(), model.faces), cam, with_semantics=False), colour=(230, 170, 90)))
            panels.append(shaded_picture(render(MeshField(final.float(), model.faces), cam, with_semantics=False)))
        rows.append(strip(panels, gap=4))
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 6), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    out = pathlib.Path(args.out)
    save_image(np.concatenate(rows, 0), out)
    out.with_suffix(".json").write_text(json.dumps(figures, indent=1))
    print(f"wrote {out} and {out.with_suffix('.json')}", file=sys.stderr)


if __name__ == "__main__":
    main()
