"""Why vol2vol erases the real photo's body: the share of the fitted body's voxels that a
DeepHuman checkpoint keeps on examples/ryota.png (testdata's ryota) when the inputs change.

    HUMANFIELD_DEEPHUMAN=CKPT .venv/bin/python benchmarks/deephuman_real_probe.py [--out FILE]

Rows: the pipeline's inputs (the detector's soft mask at the 512 x 512 camera); the same at
the training renders' pixel density (camera and mask scaled by 1/2 and 3/8); the mask made
binary; and the fitted body's own silhouette as the mask. If the body is still erased when
the mask is its own silhouette, the cause is the body estimate, not the mask or the resolution.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys

import numpy as np
import torch

TESTDATA = pathlib.Path(__file__).resolve().parents[2] / "shared" / "testdata"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results" / "deephuman_real_probe.json"))
    args = ap.parse_args()

    from humanfield.body import load_body_model
    from humanfield.fit.reconstruct import ReconstructConfig, default_detail_checkpoint, reconstruct
    from humanfield.geometry.camera import Camera
    from humanfield.models.deephuman_data import Detailer
    from humanfield.observe.photo import MediapipeDetector, load_photo

    ckpt = os.environ.get("HUMANFIELD_DEEPHUMAN") or str(default_detail_checkpoint())
    model = load_body_model("anny")
    rec = reconstruct(load_photo(TESTDATA / "photos" / "ryota.png"), model, MediapipeDetector(), ReconstructConfig(detail="none"))
    det = Detailer.load(ckpt)
    out, cam = rec.output, rec.camera.to(dtype=torch.float32)
    mask = np.asarray(rec.observation.mask, dtype=np.float32)

    def kept(c: Camera, m: np.ndarray) -> dict:
        r = det.predict(out.vertices[0], out.faces, out.semantics, c, m)
        occ, body = r.probability > r.threshold, r.body.astype(bool)
        return {"occupied": int(occ.sum()), "body_voxels": int(body.sum()), "body_kept": float((occ & body).sum() / body.sum())}

    res: dict = {"checkpoint": ckpt, "photo": "ryota.png", "camera": [cam.width, cam.height]}
    for s in (1.0, 0.5, 0.375):
        W, H = int(round(cam.width * s)), int(round(cam.height * s))
        c = Camera(cam.fx * s, cam.fy * s, (cam.cx + 0.5) * s - 0.5, (cam.cy + 0.5) * s - 0.5, cam.R, cam.t, W, H)
        m = torch.nn.functional.interpolate(torch.from_numpy(mask)[None, None], size=(H, W), mode="area")[0, 0].numpy()
        res[f"detector_mask_scale_{s}"] = kept(c, m)
    res["binary_mask"] = kept(cam, (mask > 0.5).astype(np.float32))
    res["body_silhouette_as_mask"] = kept(cam, np.asarray(rec.body_hit, dtype=np.float32))
    print(json.dumps(res, indent=2))
    pathlib.Path(args.out).write_text(json.dumps(res, indent=2))
    print(f"wrote {args.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
