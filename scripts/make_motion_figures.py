"""The pictures of docs/motion.md.

    .venv/bin/python scripts/make_motion_figures.py

docs/images/mocap_02_05.png: CMU clip 02_05 (punch/strike, a test subject) on Anny, 6 frames;
docs/images/mocap_people.png: six random people (population shapes, test-subject poses);
docs/images/engine.png: four engine examples (image with detector-like keypoints, mask,
semantic map, depth, normals).
"""

import pathlib
import sys

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "images"


def main() -> int:
    from PIL import Image, ImageDraw

    from humanfield.body import load_body_model
    from humanfield.data import mocap
    from humanfield.data.engine import EngineConfig, TrainingDataEngine
    from humanfield.data.poses import sample_people
    from humanfield.io import save_image

    OUT.mkdir(parents=True, exist_ok=True)
    model = load_body_model()
    clip = mocap.parse_bvh(ROOT / "data" / "mocap" / "cmu" / "bvh" / "02" / "02_05.bvh")
    motion = mocap.retarget(clip, model)
    save_image(mocap.preview_strip(model, motion.params, 6, size=200), OUT / "mocap_02_05.png")
    people = sample_people(model, 6, seed=3, split="test", yaw_range=0.6)
    save_image(mocap.preview_strip(model, people, list(range(6)), size=200, yaw=0.0), OUT / "mocap_people.png")

    cfg = EngineConfig(width=160, height=160, batch_size=4, outputs=("image", "mask", "keypoints", "semantic_map", "depth", "normals"))
    b = TrainingDataEngine(model, cfg, seed=5).batch(0)
    rows = []
    for i in range(4):
        img = Image.fromarray(b["image"][i].numpy())
        d = ImageDraw.Draw(img)
        for (u, v), c in zip(b["keypoints"][i].tolist(), b["keypoint_confidence"][i].tolist()):
            if c >= 0.5:
                d.ellipse([u - 1.5, v - 1.5, u + 1.5, v + 1.5], fill=(255, 255, 0))
        mask = np.repeat(b["mask"][i].numpy()[..., None] * 255, 3, -1).astype(np.uint8)
        sem = (b["semantic_map"][i].numpy() * 255).astype(np.uint8)
        dep = b["depth"][i].numpy()
        fin = np.isfinite(dep)
        dn = np.zeros_like(dep)
        if fin.any():
            lo, hi = dep[fin].min(), dep[fin].max()
            dn[fin] = 1 - (dep[fin] - lo) / max(hi - lo, 1e-6)
        dep8 = np.repeat((dn * 255).astype(np.uint8)[..., None], 3, -1)
        nrm = ((b["normals"][i].numpy() * [0.5, -0.5, -0.5] + 0.5) * 255 * b["mask"][i].numpy()[..., None]).astype(np.uint8)
        rows.append(np.concatenate([np.asarray(img), mask, sem, dep8, nrm], 1))
    save_image(np.concatenate(rows, 0), OUT / "engine.png")
    print(f"wrote {OUT}/mocap_02_05.png, mocap_people.png, engine.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
