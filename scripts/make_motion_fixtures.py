"""Make the motion test fixtures in tests/data/mocap/ (needs Blender: apt-get install blender).

Files written by another tool are the independent check of the glTF/FBX readers: Blender (3.4,
its own BVH importer and FBX/glTF exporters) turns BVH clips into
  walk_blender.fbx / walk_blender.glb    CMU 35_01 (a walk), its first 24 frames, CMU names,
                                         the skeleton alone (the FBX has no bind pose);
  mixamo_apose_blender.fbx               CMU 02_05 renamed to Mixamo's names, re-rested in an
                                         A-pose (arms 45 deg down), centimetres, XYZ order, with
                                         a small skinned mesh (so the file has a bind pose);
  anny_walk_blender.fbx                  the walk as `mocap export` writes it (Anny's skeleton),
                                         read back by Blender: our BVH out is readable.
The BVH sources are written next to them (*.bvh). Run: .venv/bin/python scripts/make_motion_fixtures.py
"""

from __future__ import annotations

import dataclasses
import pathlib
import shutil
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
OUT = ROOT / "tests" / "data" / "mocap"
CLIPS = ROOT / "data" / "mocap" / "cmu" / "bvh"

BLENDER_SCRIPT = r'''
import sys, builtins
_open = builtins.open  # Blender 3.4's BVH importer opens files with mode "rU" (gone in Python 3.11)
builtins.open = lambda f, mode="r", *a, **k: _open(f, mode.replace("U", ""), *a, **k)
import bpy
from mathutils import Vector
src, out, skinned = sys.argv[sys.argv.index("--") + 1:]
skinned = skinned == "skinned"
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_anim.bvh(filepath=src, global_scale=1.0, frame_start=1, use_fps_scale=False, update_scene_fps=True,
                        update_scene_duration=True, rotate_mode="NATIVE", axis_forward="-Z", axis_up="Y")
arm = [o for o in bpy.data.objects if o.type == "ARMATURE"][0]
act = arm.animation_data.action
bpy.context.scene.frame_start, bpy.context.scene.frame_end = int(act.frame_range[0]), int(act.frame_range[1])
if skinned:
    # A small mesh skinned to every bone (a triangle at each bone's head), as in a character
    # file: the FBX then carries the skin clusters' bind matrices, the rest pose.
    verts, faces = [], []
    for b in arm.data.bones:
        h = arm.matrix_world @ b.head_local
        k = len(verts)
        verts += [h, h + Vector((0.02, 0, 0)), h + Vector((0, 0.02, 0))]
        faces.append((k, k + 1, k + 2))
    me = bpy.data.meshes.new("skin")
    me.from_pydata([tuple(v) for v in verts], [], faces)
    ob = bpy.data.objects.new("skin", me)
    bpy.context.scene.collection.objects.link(ob)
    for i, b in enumerate(arm.data.bones):
        g = ob.vertex_groups.new(name=b.name)
        g.add([3 * i, 3 * i + 1, 3 * i + 2], 1.0, "REPLACE")
    mod = ob.modifiers.new("armature", "ARMATURE")
    mod.object = arm
    ob.parent = arm
if out.endswith(".fbx"):
    bpy.ops.export_scene.fbx(filepath=out, object_types={"ARMATURE", "MESH"}, add_leaf_bones=False, bake_anim=True,
                             bake_anim_use_all_actions=False, bake_anim_use_nla_strips=False, bake_anim_simplify_factor=0.0)
else:
    bpy.ops.export_scene.gltf(filepath=out, export_format="GLB", export_animations=True)
'''


def blender(src: pathlib.Path, out: pathlib.Path, skinned: bool = False) -> None:
    exe = shutil.which("blender")
    if exe is None:
        sys.exit("blender is not installed (apt-get install blender)")
    script = OUT / "_blender_export.py"
    script.write_text(BLENDER_SCRIPT)
    env = None
    try:  # Blender's glTF exporter imports numpy: lend it ours
        import numpy, os

        env = {**os.environ, "PYTHONPATH": str(pathlib.Path(numpy.__file__).parents[1])}
    except ImportError:
        pass
    subprocess.run([exe, "-b", "--python", str(script), "--", str(src), str(out), "skinned" if skinned else "bare"], check=True,
                   capture_output=True, env=env)  # fmt: skip
    script.unlink()
    print(f"wrote {out.relative_to(ROOT)} ({out.stat().st_size // 1024} KB)")


def main() -> None:
    from humanfield.body import load_body_model
    from humanfield.data import mocap, rig_variants as rv, rigs

    OUT.mkdir(parents=True, exist_ok=True)
    walk = mocap.parse_bvh(CLIPS / "35" / "35_01.bvh")
    walk = dataclasses.replace(walk, motion=walk.motion[:24])
    (OUT / "walk.bvh").write_text(mocap.format_bvh(walk, precision=4))
    blender(OUT / "walk.bvh", OUT / "walk_blender.fbx")
    blender(OUT / "walk.bvh", OUT / "walk_blender.glb")

    clip = mocap.parse_bvh(CLIPS / "02" / "02_05.bvh")
    clip = dataclasses.replace(clip, motion=clip.motion[:24])
    h = rigs.identify(clip)
    apose = rv.arms_rest(clip, {s: h.limbs[s].upperarm for s in "LR"}, {s: h.limbs[s].forearm for s in "LR"}, 45.0)
    variant = rv.reorder(rv.rescale(rv.rename(apose, rv.CMU_RENAMES["mixamo"]), mocap.CMU_UNIT_M * 100), "XYZ")
    (OUT / "mixamo_apose.bvh").write_text(mocap.format_bvh(variant, precision=4))
    (OUT / "mixamo_apose_source.bvh").write_text(mocap.format_bvh(clip, precision=4))
    blender(OUT / "mixamo_apose.bvh", OUT / "mixamo_apose_blender.fbx", skinned=True)

    model = load_body_model()
    short = dataclasses.replace(walk, motion=walk.motion[:12])
    motion = mocap.retarget(short, model)
    anny = mocap.anny_to_bvh(model, motion.params, fps=short.fps)
    (OUT / "anny_walk.bvh").write_text(mocap.format_bvh(anny, precision=6))
    blender(OUT / "anny_walk.bvh", OUT / "anny_walk_blender.fbx")


if __name__ == "__main__":
    main()
