"""The before / after figure of docs/photo.md (issue 35): real photos reconstructed with the fit
as it was (the body filling the mask, phenotypes free, the fitter's own starts) and as it is
now (the mask an upper bound, phenotypes at the population's prior, the regressor's start and
depth), each body seen from the front, the side and the back.

    .venv/bin/python scripts/make_photo_figure.py [--out docs/images/photo_before_after.png]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
PHOTOS = ["examples/ryota.png", "../shared/testdata/photos/coco1.png", "../shared/testdata/photos/coco2.png",
          "../shared/testdata/photos/pexels-anete-lusina-4793258.jpg"]  # fmt: skip


def before_config():
    """The photo fit before issue 35 (the same code, its switches off)."""
    from humanfield.fit.photo import PhotoFitConfig

    return PhotoFitConfig(clothing=False, phenotype_prior=False, silhouette_crop=False, silhouette_at="last", silhouette_moves=None, w_lifted=0.0)


def main() -> int:
    import numpy as np
    from PIL import Image, ImageDraw

    from humanfield.body import load_body_model
    from humanfield.fields import MeshField
    from humanfield.fit.photo import PhotoFitConfig
    from humanfield.fit.reconstruct import ReconstructConfig, outside_share, reconstruct
    from humanfield.io import save_image
    from humanfield.observe.photo import MediapipeDetector, load_photo
    from humanfield.render.images import shaded_picture, strip
    from humanfield.render.raster import render_mesh
    from humanfield.render.views import view_cameras

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "docs" / "images" / "photo_before_after.png"))
    args = ap.parse_args()
    model = load_body_model()
    det = MediapipeDetector()
    rows, stats = [], []
    for path in PHOTOS:
        photo = load_photo(ROOT / path)
        thumb = np.asarray(Image.fromarray(photo.rgb).resize((int(256 * photo.width / photo.height), 256)))
        pair = []
        for name, cfg in (("before", ReconstructConfig(init="fit", dressed=False, hands=False, fit=before_config())),
                          ("after", ReconstructConfig(init="regress", dressed=False, hands=False, fit=PhotoFitConfig()))):  # fmt: skip
            rec = reconstruct(photo, model, det, cfg)
            v = rec.output.vertices[0]
            cams = view_cameras(MeshField.from_body(rec.output), [0.0, 90.0, 180.0], width=160, height=256, margin=0.08)
            r = render_mesh(v, rec.output.faces, cams)
            colour = (178, 186, 199) if name == "after" else (199, 178, 178)
            pair.append(strip([shaded_picture(r, i, colour=colour) for i in range(3)], gap=2))
            m = rec.observation.mask >= 0.5
            stats.append({"photo": path, "fit": name, "phenotypes": {k: v["value"] for k, v in rec.report["fit"]["phenotypes"].items()},
                          "outside_detector_mask": round(outside_share(rec.body_hit, m), 4)})  # fmt: skip
            print(json.dumps(stats[-1]), file=sys.stderr, flush=True)
        rows.append(strip([thumb] + pair, gap=8))
    width = max(r.shape[1] for r in rows)
    canvas = [np.pad(r, ((0, 6), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    img = Image.fromarray(np.concatenate(canvas, 0))
    ImageDraw.Draw(img).text((8, 4), "photo | before: front, side, back | after: front, side, back", fill=(0, 0, 0))
    save_image(np.asarray(img), args.out)
    pathlib.Path(args.out).with_suffix(".json").write_text(json.dumps(stats, indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
