"""DeepHuman's pictures for docs/deephuman.md: real photos through ``reconstruct --detail``, each
row the photo and the detailed surface (``detailed.ply``) from the front, the side and the back.

    .venv/bin/python scripts/make_deephuman_figure.py --out docs/images/deephuman_v2_real.png [--detail full] [--checkpoint CKPT]

Photos: examples/ryota.png and three of ../shared/testdata/photos (a side-view lunge, a crouching
catcher, a woman bending). The outputs of each run are kept in $HUMANFIELD_CACHE_DIR/deephuman_figure/.
"""

from __future__ import annotations

import argparse
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
PHOTOS = [ROOT / "examples" / "ryota.png"] + [ROOT.parent / "shared" / "testdata" / "photos" / n for n in
                                             ("pexels-anete-lusina-4793258.jpg", "coco1.png", "coco2.png")]  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=str(ROOT / "docs" / "images" / "deephuman_v2_real.png"))
    ap.add_argument("--detail", default="full", choices=("vol2vol", "full"))
    ap.add_argument("--checkpoint", default=None)
    args = ap.parse_args()

    import numpy as np
    from PIL import Image

    from humanfield.body import load_body_model
    from humanfield.fields import MeshField
    from humanfield.fit.reconstruct import ReconstructConfig, reconstruct, write_outputs
    from humanfield.observe.photo import MediapipeDetector, load_photo
    from humanfield.paths import cache_dir
    from humanfield.render.images import shaded_picture, strip
    from humanfield.render.raster import render_mesh
    from humanfield.render.views import view_cameras

    model = load_body_model("anny")
    det = MediapipeDetector()
    rows = []
    for path in PHOTOS:
        rec = reconstruct(load_photo(path), model, det, ReconstructConfig(detail=args.detail, detail_checkpoint=args.checkpoint))
        write_outputs(rec, cache_dir() / "deephuman_figure" / path.stem)
        mesh = rec.detail_mesh
        cams = view_cameras(MeshField.from_body(rec.output), [0.0, 90.0, 180.0], width=256, height=384, margin=0.08)
        r = render_mesh(mesh.vertices.float(), mesh.faces, cams)
        views = [shaded_picture(r, i, colour=(190, 175, 150)) for i in range(3)]
        photo = Image.fromarray(rec.photo.rgb[..., :3])
        photo.thumbnail((256, 384))
        canvas = np.full((384, 256, 3), 255, np.uint8)
        p = np.asarray(photo)
        y0, x0 = (384 - p.shape[0]) // 2, (256 - p.shape[1]) // 2
        canvas[y0 : y0 + p.shape[0], x0 : x0 + p.shape[1]] = p
        rows.append(strip([canvas] + views, gap=6))
        print(f"{path.name}: {rec.report['detail']['occupied']} voxels, body {rec.report['detail']['body_occupied']}", file=sys.stderr, flush=True)
    gap = np.full((6, rows[0].shape[1], 3), 255, np.uint8)
    out = np.concatenate(sum(([r, gap] for r in rows), [])[:-1], axis=0)
    Image.fromarray(out).save(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
