"""docs/images/hands.png: the hands found in real photos (green: mediapipe's hand landmarks)
and the fitted body's hands projected (red), around each hand.

    .venv/bin/python scripts/make_hand_figure.py
"""

from __future__ import annotations

import pathlib

import numpy as np
from PIL import Image, ImageDraw

ROOT = pathlib.Path(__file__).resolve().parents[1]
PHOTOS = ["examples/ryota.png", "../shared/testdata/photos/random.jpg", "../shared/testdata/photos/pexels-anete-lusina-4793258.jpg"]
TILE = 192


def main() -> None:
    from humanfield.body import load_body_model
    from humanfield.body.hands import HAND_SEGMENTS
    from humanfield.fit.hands import hands_in_view
    from humanfield.fit.reconstruct import ReconstructConfig, reconstruct
    from humanfield.observe.photo import load_photo

    model = load_body_model()
    tiles = []
    for path in PHOTOS:
        p = ROOT / path
        if not p.is_file():
            print(f"skipped {path} (not here)")
            continue
        photo = load_photo(p)
        rec = reconstruct(photo, model, config=ReconstructConfig(dressed=False))
        uv = hands_in_view(model, rec.fit.params, rec.camera).numpy()
        for i, side in enumerate(("left", "right")):
            h = rec.observation.hands.get(side)
            if h is None or not rec.report["fit"]["hands"][side]["fitted"]:
                continue
            c, half = h.keypoints.mean(0), 1.4 * h.size_px
            box = (c[0] - half, c[1] - half, c[0] + half, c[1] + half)
            im = Image.fromarray(photo.rgb).crop(tuple(int(round(x)) for x in box)).resize((TILE, TILE), Image.LANCZOS)
            draw, s = ImageDraw.Draw(im), TILE / (2 * half)
            # The fit is compared relative to the wrist (the arm places the wrist): draw it so.
            fitted = uv[i] - uv[i, :1] + h.keypoints[:1]
            for pts, colour in ((h.keypoints, (40, 220, 40)), (fitted, (230, 40, 40))):
                q = (pts - np.array(box[:2])) * s
                for a, b in HAND_SEGMENTS:
                    draw.line([tuple(q[a]), tuple(q[b])], fill=colour, width=2)
            tiles.append(np.asarray(im))
            print(f"{path} {side}: {rec.report['fit']['hands'][side]['error_over_hand_size']:.3f} of the hand's size")
    gap = np.full((TILE, 4, 3), 255, np.uint8)
    row = np.concatenate(sum(([t, gap] for t in tiles), [])[:-1], axis=1)
    out = ROOT / "docs" / "images" / "hands.png"
    Image.fromarray(row).save(out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
