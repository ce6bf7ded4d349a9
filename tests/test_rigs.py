"""Motion from any rig: the same CMU motion written in other conventions (renamed, in
centimetres, other Euler orders, re-rested in T and A poses, Z up, unnamed joints) imports to
the same body pose; files written by Blender (FBX, GLB) and by us (animated GLB, BVH out) read
back to the same pose; non-humanoids are refused. Variants are checked with bvhio's forward
kinematics (an independent reader) before they are imported."""

import dataclasses
import pathlib

import numpy as np
import pytest
import torch

from humanfield.data import mocap, motion_files, rig_variants as rv, rigs

ROOT = pathlib.Path(__file__).resolve().parents[1]
CLIPS = ROOT / "data" / "mocap" / "cmu" / "bvh"
FIXTURES = ROOT / "tests" / "data" / "mocap"

SEGMENTS = [(f"{a}.{s}", f"{b}.{s}") for s in "LR" for a, b in
            [("upperarm01", "lowerarm01"), ("lowerarm01", "wrist"), ("upperleg01", "lowerleg01"), ("lowerleg01", "foot"), ("foot", "toe3-1")]]  # fmt: skip
# the spine and neck, and the hip and shoulder lines (the body's heading and twist)
SEGMENTS += [("spine05", "spine01"), ("neck01", "head"), ("upperleg01.R", "upperleg01.L"), ("upperarm01.R", "upperarm01.L")]


def limb_dirs(model, params) -> np.ndarray:
    """(T, 12, 3) unit directions of Anny's limb bones (and spine, neck) in a motion."""
    names = ["root"] + model.joint_names
    with torch.no_grad():
        J = torch.cat([model(params[i : i + 128]).joints for i in range(0, params.batch_size, 128)]).numpy()
    d = np.stack([J[:, names.index(b)] - J[:, names.index(a)] for a, b in SEGMENTS], 1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def angles(a, b) -> np.ndarray:
    return np.degrees(np.arccos(np.clip((a * b).sum(-1), -1.0, 1.0)))


@pytest.fixture(scope="module")
def clips():
    """Two real CMU clips (a walk, a dance move), short."""
    out = {}
    for name, sub in (("35_01", 3), ("05_02", 2)):
        c = mocap.parse_bvh(CLIPS / name[:2] / f"{name}.bvh").subsample(sub)
        out[name] = dataclasses.replace(c, motion=c.motion[:40])
    return out


def variants(clip):
    h = rigs.identify(clip)
    up = {s: h.limbs[s].upperarm for s in "LR"}
    fore = {s: h.limbs[s].forearm for s in "LR"}
    out = {f"names:{k}": (rv.rename(clip, t), 1.0) for k, t in rv.CMU_RENAMES.items()}
    out["names:none"] = (rv.anonymous(clip, seed=3), 1.0)
    out["centimetres"] = (rv.rescale(clip, mocap.CMU_UNIT_M * 100), mocap.CMU_UNIT_M * 100)
    out["metres"] = (rv.rescale(clip, mocap.CMU_UNIT_M), mocap.CMU_UNIT_M)
    for order in ("XYZ", "YXZ", "ZXY", "YZX"):
        out[f"euler:{order}"] = (rv.reorder(clip, order), 1.0)
    out["rest:T"] = (rv.arms_rest(clip, up, fore, 0.0), 1.0)
    out["rest:A"] = (rv.arms_rest(clip, up, fore, 45.0), 1.0)
    out["rest:A70"] = (rv.arms_rest(clip, up, fore, 70.0), 1.0)
    out["z-up"] = (rv.reaxis(clip, np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])), 1.0)
    a = rv.arms_rest(clip, up, fore, 40.0)
    out["all:unreal-cm-A-XYZ"] = (rv.reorder(rv.rescale(rv.rename(a, rv.CMU_RENAMES["unreal"]), 5.644), "XYZ"), 5.644)
    out["all:none-zup-A"] = (rv.reaxis(rv.anonymous(a, seed=1), np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])), 1.0)
    return out


def test_variants_keep_world_positions_by_an_independent_reader(clips, tmp_path):
    bvhio = pytest.importorskip("bvhio")
    clip = clips["05_02"]
    _, P = mocap.forward_kinematics(clip)
    for key, (v, unit) in variants(clip).items():
        path = tmp_path / "v.bvh"
        path.write_text(mocap.format_bvh(v, precision=7))
        root = bvhio.readAsHierarchy(str(path))
        joints = [j for j, _, _ in root.layout()]  # file order (bvhio cuts names at spaces: "Bip01 L Thigh")
        assert len(joints) == len(clip.names)
        R = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]) if "zup" in key or key == "z-up" else np.eye(3)
        for frame in (0, 17, len(P) - 1):
            root.loadPose(frame)
            got = np.stack([np.array(list(j.PositionWorld)) for j in joints]) / unit
            worst = np.abs(got - P[frame] @ R.T).max() * mocap.CMU_UNIT_M
            assert worst < 1e-5, (key, frame, worst)  # metres


def test_every_variant_imports_to_the_same_pose(clips, body_model):
    for clip in clips.values():
        ref = limb_dirs(body_model, mocap.retarget(clip, body_model, ground=False).params)
        for key, (v, _) in variants(clip).items():
            motion = mocap.retarget(mocap.parse_bvh("v.bvh", text=mocap.format_bvh(v, precision=6)), body_model, ground=False)
            err = angles(limb_dirs(body_model, motion.params), ref)
            assert err.mean() <= 2.0, (key, err.mean())  # the issue's target; measured ~0.01
            assert err.max() <= 1.0, (key, err.max())


def test_extra_links_and_twist_bones_are_absorbed(clips, body_model):
    """Extra joints the rig has and Anny's map does not use: links inside a chain (a sixth and
    seventh spine joint, a second thigh link) and twist leaves lying on the upper arms and
    thighs, named (Unreal-style) or not at all."""
    clip = clips["05_02"]
    ref = limb_dirs(body_model, mocap.retarget(clip, body_model, ground=False).params)
    v = rv.split_bone(clip, "Spine", "SpineExtra", 0.5)
    v = rv.split_bone(v, "Spine1", "SpineExtra2", 0.3)
    v = rv.split_bone(v, "LeftLeg", "LeftUpLegPart", 0.5)  # a second thigh link, Rigify-style
    v = rv.add_leaf(v, "LeftArm", "LeftForeArm", "upperarm_twist_01_l")
    v = rv.add_leaf(v, "RightUpLeg", "RightLeg", "thigh_twist_01_r")
    _, P0 = mocap.forward_kinematics(clip)
    _, P1 = mocap.forward_kinematics(v)
    assert np.abs(P1[:, [v.index(n) for n in clip.names]] - P0).max() < 1e-9  # the same motion
    for variant in (v, rv.rename(v, {**rv.CMU_RENAMES["rigify"], "LeftUpLegPart": "DEF-thigh.L.001"})):
        h = rigs.identify(variant)
        assert h.method == "names" and len(h.spine) == 5
        err = angles(limb_dirs(body_model, mocap.retarget(variant, body_model, ground=False).params), ref)
        # limbs exact; the spine's bend is spread over other links (an unrotated extra link takes
        # its parent's rotation where the original split it), so its chord moves a little
        limbs, spine = err[:, [k for k in range(err.shape[1]) if k not in (10, 11)]], err[:, [10, 11]]
        assert limbs.max() < 0.5 and spine.max() < 5.0, (limbs.max(), spine.max())
        rep = rigs.describe(variant, h)
        assert "upperarm_twist_01_l" in rep.absorbed and "thigh_twist_01_r" in rep.absorbed
    # names that say nothing: the structure skips the twist leaves (the in-chain thigh link is
    # beyond what lengths alone can tell, so that one is left out here)
    w = rv.add_leaf(rv.add_leaf(rv.split_bone(clip, "Spine", "SpineExtra"), "LeftArm", "LeftForeArm", "t1"), "RightUpLeg", "RightLeg", "t2")
    h = rigs.identify(rv.anonymous(w, seed=5))
    assert h.method == "structure"
    err = angles(limb_dirs(body_model, mocap.retarget(rv.anonymous(w, seed=5), body_model, ground=False).params), ref)
    assert err[:, [k for k in range(err.shape[1]) if k not in (10, 11)]].max() < 0.5 and err[:, [10, 11]].max() < 5.0


def test_the_report_maps_each_convention_to_the_right_joints(clips):
    clip = clips["35_01"]
    truth = rigs.identify(clip).roles()  # the CMU names of every role
    assert truth["L.upleg"] == "LeftUpLeg" and truth["R.clavicle"] == "RightShoulder" and truth["spine.3"] == "Spine1"
    for conv, table in rv.CMU_RENAMES.items():
        v = rv.rename(clip, table)
        h = rigs.identify(v)
        assert h.method == "names", conv
        assert h.roles() == {k: table.get(n, n) for k, n in truth.items()}, conv
        expected = conv.split("-")[0]
        assert rigs.convention(v.names) == expected, conv
        rep = rigs.describe(v, h)
        assert rep.units.startswith("CMU") and rep.rest == "T-pose" and (rep.up, rep.forward) == ("+Y", "+Z")
        mapped = dict(rep.mapping)
        assert mapped[table["LeftArm"]] == ["upperarm01.L"] and mapped[table["RightUpLeg"]] == ["upperleg01.R"]
        assert table["LeftHandIndex1"] in rep.absorbed
    # names that say nothing: the structure finds the same joints
    anon = rv.anonymous(clip, seed=2)
    back = dict(zip(anon.names, clip.names))
    h = rigs.identify(anon)
    assert h.method == "structure" and {k: back[n] for k, n in h.roles().items()} == truth


def test_units_and_rest_pose_are_found(clips):
    clip = clips["35_01"]
    h = rigs.identify(clip)
    up, fore = ({s: getattr(h.limbs[s], k) for s in "LR"} for k in ("upperarm", "forearm"))
    for factor, unit in ((mocap.CMU_UNIT_M, "metres"), (mocap.CMU_UNIT_M * 100, "centimetres"), (mocap.CMU_UNIT_M * 1000, "millimetres"),
                         (mocap.CMU_UNIT_M / 0.0254, "inches")):  # fmt: skip
        rep = rigs.describe(rv.rescale(clip, factor), h)
        assert rep.units == unit and 1.3 < rep.height_m < 1.7, (unit, rep.height_m)
    for degrees, label in ((0, "T-pose"), (45, "A-pose"), (75, "arms down")):
        v = rv.arms_rest(clip, up, fore, degrees)
        rep = rigs.describe(v, rigs.identify(v))
        assert rep.rest == label and abs(rep.arm_angles[0] - degrees) < 0.5 and abs(rep.arm_angles[1] - degrees) < 0.5
    z_up = rv.reaxis(clip, np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]))
    rep = rigs.describe(z_up, rigs.identify(z_up))
    assert (rep.up, rep.forward) == ("+Z", "-Y")


def test_the_generic_map_is_the_hand_written_cmu_map(clips, body_model):
    clip = clips["05_02"]
    a = mocap.retarget(clip, body_model, skeleton=mocap.CMU_SKELETON, ground=False)
    b = mocap.retarget(clip, body_model, skeleton=rigs.skeleton_map(rigs.identify(clip)), ground=False)
    assert torch.equal(a.params.body_pose, b.params.body_pose) and torch.equal(a.params.transl, b.params.transl)


@pytest.mark.parametrize(
    "name, expected",
    [
        ("mixamorig:LeftUpLeg", ("L", "upleg")), ("mixamorig1:RightForeArm", ("R", "forearm")), ("LeftArm", ("L", "arm")),
        ("Bip01 L Thigh", ("L", "thigh")), ("Bip001 R Calf", ("R", "calf")), ("thigh_l", ("L", "thigh")),
        ("upperarm_twist_01_r", ("R", "upperarmtwist")), ("DEF-upper_arm.L.001", ("L", "upperarm")), ("shin.R", ("R", "shin")),
        ("L_Knee", ("L", "knee")), ("left_ankle", ("L", "ankle")), ("m_avg_R_Shoulder", ("R", "shoulder")),
        ("LHipJoint", ("L", "hipjoint")), ("LThumb", ("L", "thumb")), ("Hips", (None, "hips")), ("spine_03", (None, "spine")),
        ("LowerBack", (None, "lowerback")), ("Leg", (None, "leg")), ("RightToe_End", ("R", "toeend")),
        ("J_Bip_L_UpperArm", ("L", "upperarm")), ("CC_Base_R_Thigh", ("R", "thigh")), ("Armature|mixamorig:Head", (None, "head")),
    ],
)  # fmt: skip
def test_names_are_read(name, expected):
    p = rigs.split_name(name)
    assert (p.side, p.word) == expected


def _star(text_children: str) -> str:
    return "HIERARCHY\nROOT a\n{\n OFFSET 0 0 0\n CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation\n" + text_children + "}\nMOTION\nFrames: 1\nFrame Time: 0.1\n"


def test_non_humanoids_are_refused_in_one_line(clips, body_model, tmp_path):
    chain = "".join(f" JOINT j{k}\n {{\n OFFSET 0 1 0\n CHANNELS 3 Zrotation Yrotation Xrotation\n" for k in range(5)) + " End Site\n {\n OFFSET 0 1 0\n }\n" + " }\n" * 5
    text = _star(chain) + " ".join(["0"] * (6 + 15)) + "\n"
    with pytest.raises(mocap.BvhError, match="not a humanoid"):
        mocap.retarget(mocap.parse_bvh("chain.bvh", text=text), body_model)
    # a CMU clip without its legs (the hips keep only the spine)
    clip = clips["35_01"]
    legs = [j for j in range(len(clip.names)) if any(clip.names[k] in ("LHipJoint", "RHipJoint") for k in _ancestors(clip, j))]
    no_legs = _drop(clip, legs)
    with pytest.raises(mocap.BvhError, match="not a humanoid.*(leg|spine)"):
        rigs.identify(no_legs)
    from humanfield.cli.main import main

    (tmp_path / "nolegs.bvh").write_text(mocap.format_bvh(no_legs))
    assert main(["mocap", "import", str(tmp_path / "nolegs.bvh"), "--out", str(tmp_path / "m.npz")]) == 2
    assert not (tmp_path / "m.npz").exists()


def _ancestors(clip, j):
    out = []
    while j >= 0:
        out.append(j)
        j = int(clip.parents[j])
    return out


def _drop(clip, drop):
    keep = [j for j in range(len(clip.names)) if j not in set(drop)]
    new_index = {j: k for k, j in enumerate(keep)}
    slices = clip.channel_slices()
    cols = np.concatenate([clip.motion[:, slices[j]] for j in keep], 1)
    return mocap.BvhClip(names=[clip.names[j] for j in keep], parents=np.array([new_index.get(int(clip.parents[j]), -1) for j in keep]),
                         offsets=clip.offsets[keep], channels=[clip.channels[j] for j in keep],
                         end_sites={new_index[j]: e for j, e in clip.end_sites.items() if j in new_index}, motion=cols,
                         frame_time=clip.frame_time)  # fmt: skip


def test_a_gltf_without_animation_is_refused(body_model, tmp_path):
    from humanfield.io.gltf import write_rigged_body

    write_rigged_body(tmp_path / "still.glb", body_model, body_model.neutral_params())
    with pytest.raises(mocap.BvhError, match="no animation"):
        motion_files.read_motion(tmp_path / "still.glb")
    with pytest.raises(mocap.BvhError, match="must be"):
        motion_files.read_motion(_touch(tmp_path / "clip.mp4"))


def _touch(p):
    p.write_bytes(b"\0")
    return p


# ---------------------------------------------------------------------- other tools' files
def _pose_error(model, a, b) -> np.ndarray:
    T = min(a.batch_size, b.batch_size)
    return angles(limb_dirs(model, a[:T]), limb_dirs(model, b[:T]))


# walk_blender.fbx is a bare skeleton: Blender writes no rest pose for it, so its first frame
# stands in (turned to face the file's axes) and the limbs' twist about themselves is free
# (hip and shoulder lines within 8 deg); the other two carry their rest (a bind pose).
@pytest.mark.parametrize("fixture, source, worst", [("walk_blender.fbx", "walk.bvh", 10.0), ("walk_blender.glb", "walk.bvh", 1.0),
                                                    ("mixamo_apose_blender.fbx", "mixamo_apose_source.bvh", 1.0)])  # fmt: skip
def test_files_written_by_blender_import_to_the_source_pose(fixture, source, worst, body_model):
    clip = motion_files.read_motion(FIXTURES / fixture)
    src = mocap.parse_bvh(FIXTURES / source)
    assert clip.num_frames == src.num_frames and abs(clip.fps - src.fps) < 1e-3
    got = mocap.retarget(clip, body_model, ground=False).params
    ref = mocap.retarget(src, body_model, ground=False).params
    err = _pose_error(body_model, got, ref)
    assert err.mean() <= 1.0 and err.max() <= worst, (err.mean(), err.max())
    sk, rep = rigs.plan(clip, body_model)
    assert rep.convention in ("cmu", "mixamo")


def test_our_bvh_out_read_by_blender_comes_back(body_model):
    """anny_walk.bvh is what `mocap export` writes; Blender imported it and wrote an FBX."""
    walk = mocap.parse_bvh(FIXTURES / "walk.bvh")
    walk = dataclasses.replace(walk, motion=walk.motion[:12])
    ref = mocap.retarget(walk, body_model).params
    clip = motion_files.read_motion(FIXTURES / "anny_walk_blender.fbx")
    assert set(clip.names) >= {"root", *body_model.joint_names}
    got = mocap.retarget(clip, body_model).params
    err = _pose_error(body_model, got, ref)
    assert err.mean() <= 1.0 and err.max() <= 2.0, (err.mean(), err.max())


def test_round_trips_animate_glb_and_bvh_out(body_model, tmp_path):
    from scipy.spatial.transform import Rotation

    from humanfield.cli.main import main

    fit = tmp_path / "fit"
    fit.mkdir()
    person = body_model.neutral_params()
    person.shape[:] = torch.tensor([0.7, 0.4, 0.5, 0.5, 0.6, 0.5])
    person.save_json(fit / "params.json")
    clip = mocap.parse_bvh(CLIPS / "02" / "02_05.bvh").subsample(4)
    (tmp_path / "clip.bvh").write_text(mocap.format_bvh(dataclasses.replace(clip, motion=clip.motion[:30]), precision=6))
    assert main(["animate", str(fit), "--motion", str(tmp_path / "clip.bvh"), "--out", str(tmp_path / "anim.glb")]) == 0
    assert main(["animate", str(fit), "--motion", str(tmp_path / "clip.bvh"), "--out", str(tmp_path / "anim.bvh"), "--format", "bvh"]) == 0
    shape = person.shape[0].double()
    ref = mocap.retarget(mocap.parse_bvh(tmp_path / "clip.bvh"), body_model, shape=shape).params
    for out in ("anim.glb", "anim.bvh"):
        got = mocap.retarget(motion_files.read_motion(tmp_path / out), body_model, shape=shape).params
        err = _pose_error(body_model, got, ref)
        assert err.max() <= 1.0, (out, err.max())  # the issue's 1 degree
        # every joint's rotation, as a geodesic angle
        d = Rotation.from_rotvec(got.body_pose.reshape(-1, 3).double().numpy()).inv() * Rotation.from_rotvec(ref.body_pose.reshape(-1, 3).double().numpy())
        assert np.degrees(d.magnitude()).max() <= 1.0, out
        assert main(["mocap", "import", str(tmp_path / out), "--out", str(tmp_path / "back.npz")]) == 0
        assert mocap.load_motion(tmp_path / "back.npz", body_model).params.batch_size == ref.batch_size
    assert main(["mocap", "export", str(tmp_path / "back.npz"), "--out", str(tmp_path / "again.bvh")]) == 0
    assert mocap.parse_bvh(tmp_path / "again.bvh").num_frames == ref.batch_size
    # other tools' files drive animate directly
    for clip_file in ("walk_blender.glb", "mixamo_apose_blender.fbx"):
        out = tmp_path / f"{clip_file}.glb"
        assert main(["animate", str(fit), "--motion", str(FIXTURES / clip_file), "--out", str(out), "--in-place"]) == 0
        assert motion_files.read_motion(out).num_frames == 24


def test_grounding_a_long_clip_is_exact_without_skinning_every_frame(body_model):
    """lowest_point's bound-ordered search (the path of clips over 4 chunks) against skinning
    every frame; the per-frame bounds never exceed the frame's true lowest point."""
    import humanfield.data.mocap as mm

    clip = mocap.parse_bvh(CLIPS / "01" / "01_01.bvh").subsample(2)  # climbing: hands and knees low too
    params = mocap.retarget(clip, body_model, ground=False).params
    p64 = params.to(dtype=torch.float64)
    with torch.no_grad():
        lows = torch.cat([body_model(p64[i : i + 64]).vertices[..., 2].amin(1) for i in range(0, p64.batch_size, 64)])
    bounds = body_model.lowest_bounds(params)
    assert bool((bounds <= lows + 1e-9).all()) and float((lows - bounds).mean()) < 0.01  # valid and tight (< 1 cm)
    skinned = []
    orig = mm._lowest_skinned
    try:
        mm._lowest_skinned = lambda model, p, frames, chunk: skinned.append(len(frames)) or orig(model, p, frames, chunk)
        got = mocap.lowest_point(body_model, params, chunk=8)
    finally:
        mm._lowest_skinned = orig
    with torch.no_grad():
        brute = min(float(body_model(params[i : i + 64]).vertices[..., 2].min()) for i in range(0, params.batch_size, 64))
    assert got == pytest.approx(brute, abs=1e-6)
    assert sum(skinned) < params.batch_size / 2  # most frames never skinned
