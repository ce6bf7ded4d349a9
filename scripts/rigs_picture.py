"""docs/images/motion_rigs.png: one clip per rig convention on the example photo's person.

    .venv/bin/humanfield reconstruct examples/ryota.png --out ryota/
    .venv/bin/python scripts/rigs_picture.py ryota/ [docs/images/motion_rigs.png]

Each row: a real CMU clip written as that convention writes it (renamed joints, its units and
rest pose where it differs; Blender's own FBX and GLB for those two rows), imported by
`humanfield animate` onto the reconstructed person, four frames.
"""

from __future__ import annotations

import dataclasses
import pathlib
import sys
import tempfile

import numpy as np
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
CLIPS = ROOT / "data" / "mocap" / "cmu" / "bvh"
FIX = ROOT / "tests" / "data" / "mocap"

# (row label, CMU clip, convention of rig_variants.CMU_RENAMES or a special, units factor, arms-rest degrees or None)
ROWS = [
    ("CMU / cgspeed", "02_05", None, 1.0, None),
    ("Mixamo (cm, A-pose)", "05_02", "mixamo", 100 * 0.0564444, 40.0),
    ("Rokoko", "35_17", "rokoko", 1.0, None),
    ("Unreal mannequin (cm)", "07_05", "unreal", 100 * 0.0564444, None),
    ("Blender Rigify", "01_01", "rigify", 1.0, None),
    ("SMPL (m)", "02_01", "smpl", 0.0564444, None),
    ("3ds Max Biped", "131_01", "biped", 1.0, None),
    ("unnamed joints", "55_02", "anonymous", 1.0, None),
    ("FBX by Blender (Mixamo, A-pose)", "mixamo_apose_blender.fbx", None, 1.0, None),
    ("GLB by Blender", "walk_blender.glb", None, 1.0, None),
]


def main() -> None:
    from PIL import Image, ImageDraw

    import humanfield as hf
    from humanfield.body import BodyParams
    from humanfield.data import mocap, rig_variants as rv, rigs
    from humanfield.io import save_image
    from humanfield.render.images import shaded_picture, strip
    from humanfield.render.raster import render_mesh
    from humanfield.render.views import view_cameras
    from humanfield.fields import MeshField

    folder = pathlib.Path(sys.argv[1])
    out = pathlib.Path(sys.argv[2] if len(sys.argv) > 2 else ROOT / "docs" / "images" / "motion_rigs.png")
    tmp = pathlib.Path(tempfile.mkdtemp())
    rows = []
    for label, name, conv, unit, rest in ROWS:
        if name.endswith((".fbx", ".glb")):
            path = FIX / name
        else:
            clip = mocap.parse_bvh(CLIPS / name.split("_")[0] / f"{name}.bvh")
            clip = dataclasses.replace(clip, motion=clip.motion[: min(clip.num_frames, 60)])
            if rest is not None:
                h = rigs.identify(clip)
                clip = rv.arms_rest(clip, {s: h.limbs[s].upperarm for s in "LR"}, {s: h.limbs[s].forearm for s in "LR"}, rest)
            if conv == "anonymous":
                clip = rv.anonymous(clip, seed=4)
            elif conv:
                clip = rv.rename(clip, rv.CMU_RENAMES[conv])
            clip = rv.rescale(clip, unit) if unit != 1.0 else clip
            path = tmp / f"{label.split()[0]}.bvh"
            path.write_text(mocap.format_bvh(clip, precision=5))
        res = hf.animate(folder, motion=str(path), in_place=True, dressed=False)
        T = res.frames.batch_size
        pick = np.linspace(0, T - 1, 4).round().astype(int).tolist()
        with torch.no_grad():
            body = res.model(BodyParams.cat([res.frames[k] for k in pick]))
        verts = body.vertices
        pics = []
        for k in range(len(pick)):  # each frame framed on its own (a walk travels)
            cams = view_cameras(MeshField(verts[k], body.faces[:1]), [25.0], width=150, height=220, margin=0.05)
            pics.append(shaded_picture(render_mesh(verts[k], body.faces, cams), 0, colour=(170, 185, 205)))
        row = np.asarray(strip(pics, gap=4))
        label_w = 170
        canvas = Image.new("RGB", (row.shape[1] + label_w, row.shape[0]), (255, 255, 255))
        canvas.paste(Image.fromarray(row), (label_w, 0))
        d = ImageDraw.Draw(canvas)
        d.text((8, row.shape[0] // 2 - 14), label, fill=(20, 20, 20))
        d.text((8, row.shape[0] // 2 + 2), name if name.endswith((".fbx", ".glb")) else f"CMU {name}", fill=(90, 90, 90))
        rows.append(np.asarray(canvas))
        print(f"{label}: {path.name}, {T} frames, frames {pick}", flush=True)
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    save_image(np.concatenate(rows, 0), out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
