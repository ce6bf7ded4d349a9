"""Real motion: BVH parsing and forward kinematics (against hand computation and the bvhio
library), retargeting (a clip made from Anny recovers its pose; CMU limb directions are kept),
the shipped pose set (a rebuild matches), the learned pose prior, realistic random people, the
rasteriser and the training-data engine (reproducible, agrees with independent renders)."""

import math
import pathlib

import numpy as np
import pytest
import torch

from humanfield.data import mocap

ROOT = pathlib.Path(__file__).resolve().parents[1]
CLIPS = ROOT / "data" / "mocap" / "cmu" / "bvh"

TWO_JOINTS = """HIERARCHY
ROOT A
{
  OFFSET 1 2 3
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT B
  {
    OFFSET 0 2 0
    CHANNELS 3 Xrotation Yrotation Zrotation
    End Site
    {
      OFFSET 1 0 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.5
0 0 0 0 0 0 0 0 0
10 0 0 90 0 0 0 0 90
"""


def test_fk_of_a_hand_written_two_joint_clip():
    clip = mocap.parse_bvh("two.bvh", text=TWO_JOINTS)
    assert clip.names == ["A", "B"] and clip.num_frames == 2 and clip.fps == 2.0
    R, p = mocap.forward_kinematics(clip)
    # frame 0: rest; B sits 2 up from A at (1, 2, 3)
    assert np.allclose(p[0, 0], [1, 2, 3]) and np.allclose(p[0, 1], [1, 4, 3])
    # frame 1: A moved +10 in x and turned 90 deg about z (y -> -x); B's offset (0, 2, 0)
    # becomes (-2, 0, 0); B's own 90 deg about z turns the end site (1, 0, 0) to A's -x... :
    # world R_B = Rz(90) Rz(90) = Rz(180), so the end site points along -x.
    assert np.allclose(p[1, 0], [11, 2, 3])
    assert np.allclose(p[1, 1], [9, 2, 3], atol=1e-12)
    assert np.allclose(R[1, 1] @ [1, 0, 0], [-1, 0, 0], atol=1e-12)


def test_channel_order_is_respected():
    # Zrotation Xrotation Yrotation: R = Rz Rx Ry (not Rx Ry Rz)
    text = TWO_JOINTS.replace("10 0 0 90 0 0 0 0 90", "0 0 0 30 40 50 0 0 0")
    R, _ = mocap.forward_kinematics(mocap.parse_bvh("t.bvh", text=text))

    def rot(axis, deg):
        a = math.radians(deg)
        c, s = math.cos(a), math.sin(a)
        i = "XYZ".index(axis)
        M = np.eye(3)
        j, k = (i + 1) % 3, (i + 2) % 3
        M[j, j] = M[k, k] = c
        M[k, j], M[j, k] = s, -s
        return M

    assert np.allclose(R[1, 0], rot("Z", 30) @ rot("X", 40) @ rot("Y", 50), atol=1e-12)


def test_parse_round_trip_and_subsample():
    clip = mocap.parse_bvh(CLIPS / "02" / "02_05.bvh")
    again = mocap.parse_bvh("x.bvh", text=mocap.format_bvh(clip, precision=6))
    assert again.names == clip.names and (again.parents == clip.parents).all()
    assert np.allclose(again.offsets, clip.offsets) and np.allclose(again.motion, clip.motion, atol=1e-6)
    assert again.channels == clip.channels and set(again.end_sites) == set(clip.end_sites)
    half = clip.subsample(2)
    assert half.num_frames == (clip.num_frames + 1) // 2 and math.isclose(half.frame_time, 2 * clip.frame_time)


def test_fk_agrees_with_bvhio():
    bvhio = pytest.importorskip("bvhio")
    path = CLIPS / "01" / "01_12.bvh"
    clip = mocap.parse_bvh(path)
    _, p = mocap.forward_kinematics(clip)
    root = bvhio.readAsHierarchy(str(path))
    joints = {j.Name: j for j, _, _ in root.layout()}
    worst = 0.0
    for frame in (0, 17, 120, clip.num_frames - 1):
        root.loadPose(frame)
        for name, j in joints.items():
            q = np.array(list(j.PositionWorld))
            worst = max(worst, float(np.abs(q - p[frame, clip.index(name)]).max()))
    assert worst * mocap.CMU_UNIT_M <= 1e-6


@pytest.mark.parametrize(
    "bad, message",
    [
        (TWO_JOINTS.split("MOTION")[0], "no MOTION"),
        (TWO_JOINTS.replace("10 0 0 90 0 0 0 0 90", "10 0 0 90 0 0 0 0"), "8 values"),
        (TWO_JOINTS.replace("10 0 0 90", "nan 0 0 90"), "NaN"),
        (TWO_JOINTS.replace("Xrotation Yrotation Zrotation", "Xrotation Yrotation Wrotation"), "unknown channel"),
        (TWO_JOINTS.replace("Frames: 2", "Frames: 3"), "Frames says 3"),
        ("", "empty"),
    ],
)
def test_malformed_bvh_errors(bad, message, tmp_path, capsys):
    with pytest.raises(mocap.BvhError, match=message):
        mocap.parse_bvh("bad.bvh", text=bad)
    from humanfield.cli.main import main

    src, out = tmp_path / "bad.bvh", tmp_path / "poses.npz"
    src.write_text(bad)
    assert main(["mocap", "import", str(src), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert message.split()[0].lower() in err.lower() and len(err.splitlines()) == 1
    assert not out.exists() and list(tmp_path.iterdir()) == [src]


def test_retargeting_a_clip_made_from_anny_recovers_the_pose(body_model):
    from humanfield.body import BodyParams
    from humanfield.data.poses import load_pose_set

    ps = load_pose_set("test")
    pick = torch.arange(0, len(ps), len(ps) // 12)[:12]
    shape = torch.tensor([[0.8, 0.7, 0.4, 0.6, 0.3, 0.5]]).expand(len(pick), 6)
    truth = BodyParams(ps.global_orient[pick], ps.body_pose[pick], torch.randn(len(pick), 3) * 0.3, shape.contiguous())
    clip = mocap.anny_to_bvh(body_model, truth, fps=30)
    clip = mocap.parse_bvh("anny.bvh", text=mocap.format_bvh(clip, precision=8))
    motion = mocap.retarget(clip, body_model, shape=shape[0], ground=False, scale=1.0)
    with torch.no_grad():
        a = body_model(truth)
        b = body_model(motion.params)
    assert (a.vertices - b.vertices).norm(dim=-1).max() < 1e-4
    from humanfield.geometry.rotations import rotvec_to_rotmat

    Ra, Rb = rotvec_to_rotmat(truth.body_pose.double()), rotvec_to_rotmat(motion.params.body_pose.double())
    assert (Ra - Rb).abs().max() < 1e-4


def _angles(u, v):
    cos = (u * v).sum(-1) / np.linalg.norm(u, axis=-1) / np.linalg.norm(v, axis=-1)
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


LIMB_SEGMENTS = [
    ("upperarm01", "lowerarm01", "Arm", "ForeArm"),
    ("lowerarm01", "wrist", "ForeArm", "Hand"),
    ("upperleg01", "lowerleg01", "UpLeg", "Leg"),
    ("lowerleg01", "foot", "Leg", "Foot"),
    ("foot", "toe3-1", "Foot", "ToeBase"),
]


def limb_direction_errors(body_model, clip, motion) -> np.ndarray:
    """Angles (deg) between Anny's limb bones and the clip's, (T, 10)."""
    names = ["root"] + body_model.joint_names
    with torch.no_grad():
        J = torch.cat([body_model(motion.params[i : i + 128]).joints for i in range(0, motion.params.batch_size, 128)]).numpy()
    _, wp = mocap.forward_kinematics(clip)
    P = wp @ mocap.Y_UP_TO_ANNY.T
    out = []
    for a, b, c, d in LIMB_SEGMENTS:
        for s, side in (("L", "Left"), ("R", "Right")):
            u = J[:, names.index(f"{b}.{s}")] - J[:, names.index(f"{a}.{s}")]
            v = P[:, clip.index(side + d)] - P[:, clip.index(side + c)]
            out.append(_angles(u, v))
    return np.stack(out, 1)


def test_cmu_retargeting_keeps_limb_directions_and_feet_on_the_ground(body_model):
    clip = mocap.parse_bvh(CLIPS / "35" / "35_01.bvh")  # a walk
    motion = mocap.retarget(clip, body_model, shape=torch.tensor([0.2, 0.8, 0.5, 0.5, 0.9, 0.5]))
    err = limb_direction_errors(body_model, clip, motion)
    assert err.mean() <= 3.0 and np.percentile(err, 95) <= 8.0
    with torch.no_grad():
        z = body_model(motion.params).vertices[..., 2]
    assert abs(float(z.min())) < 1e-4  # grounded: the lowest point of the clip at z = 0
    # a walk: every frame has a foot near the ground
    assert float(z.amin(1).max()) < 0.1
    # the walker travels (metres, scaled to Anny's legs): a few metres over 3 s
    travel = float((motion.params.transl[-1, :2] - motion.params.transl[0, :2]).norm())
    assert 1.5 < travel < 6.0


def test_mirror_is_an_involution_and_mirrors_the_vertices(body_model):
    from humanfield.data.poses import load_pose_set

    p = load_pose_set("train").params()[::997]
    m = mocap.mirror_params(p, body_model.joint_names)
    back = mocap.mirror_params(m, body_model.joint_names)
    assert torch.allclose(back.body_pose, p.body_pose) and torch.allclose(back.global_orient, p.global_orient)
    with torch.no_grad():
        a, b = body_model(p).joints, body_model(m).joints
    names = ["root"] + body_model.joint_names
    swap = [names.index(mocap._swap_side(n)) for n in names]
    flipped = b[:, swap] * torch.tensor([-1.0, 1.0, 1.0])
    # Anny's rest skeleton is symmetric to ~1 mm; the pose mirror is exact beyond that
    assert (a - flipped).norm(dim=-1).max() < 0.01


def test_shipped_pose_set_rebuilds(body_model):
    from humanfield.data.poses import SPLITS, build_pose_set, load_pose_set, pose_set_path

    fresh = build_pose_set(body_model, CLIPS)
    with np.load(pose_set_path()) as z:
        shipped = {k: z[k] for k in z.files}
    for k in ("subject", "clip", "frame", "driven", "joint_names"):
        assert (fresh[k] == shipped[k]).all(), k
    for k in ("global_orient", "driven_pose", "transl"):
        assert np.abs(fresh[k] - shipped[k]).max() < 1e-4, k
    ps = load_pose_set()
    assert len(ps) == 11192
    subjects = {k: set(load_pose_set(k).subject) for k in SPLITS}
    assert subjects == {k: set(v) for k, v in SPLITS.items()}  # split by subject, disjoint


def test_learned_prior_prefers_held_out_real_poses(body_model):
    from humanfield.data.poses import load_pose_set
    from humanfield.models.pose_prior import load_pose_prior

    prior = load_pose_prior(body_model)
    real = load_pose_set("test").body_pose[::8]
    g = torch.Generator().manual_seed(0)
    # uniformly random rotations of the modelled joints (axis uniform, angle up to 90 deg)
    axis = torch.nn.functional.normalize(torch.randn(real.shape[0], body_model.num_joints, 3, generator=g), dim=-1)
    rnd = axis * (torch.rand(real.shape[0], body_model.num_joints, 1, generator=g) * math.pi / 2)
    with torch.no_grad():
        lp_real, lp_rnd = prior.log_prob(real), prior.log_prob(rnd)
    assert (lp_real[:, None] > lp_rnd[None]).float().mean() > 0.99
    # encode -> decode keeps held-out poses close (joint positions on the mean body)
    from humanfield.models.pose_prior import evaluate_pose_prior

    r = evaluate_pose_prior(body_model, prior, "test", count=200)
    assert r["mpjpe_mm"]["mean"] < 25
    # samples decode to full poses that the prior itself scores like real ones
    s = prior.sample(64, seed=1)
    assert s.shape == (64, body_model.num_joints, 3)
    assert float(prior.log_prob(s).median()) > float(lp_rnd.median())
    # penalty: differentiable and non-negative
    x = real[:4].clone().requires_grad_(True)
    pen = prior.penalty(x)
    pen.sum().backward()
    assert (pen >= 0).all() and torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0


def test_sample_people_stand_on_the_ground_and_vary(body_model):
    from humanfield.data.poses import sample_people

    p = sample_people(body_model, 6, seed=5, split="test", yaw_range=0.3)
    again = sample_people(body_model, 6, seed=5, split="test", yaw_range=0.3)
    assert p.allclose(again)
    with torch.no_grad():
        v = body_model(p).vertices
    assert torch.allclose(v[..., 2].amin(1), torch.zeros(6), atol=1e-5)
    heights = v[..., 2].amax(1)
    assert heights.max() - heights.min() > 0.05  # different people
    with pytest.raises(ValueError, match="pose source"):
        sample_people(body_model, 1, poses="nope")


def test_limb_mixing_takes_whole_limbs_from_real_frames(body_model):
    from humanfield.data.poses import limb_groups, load_pose_set, mocap_poses

    ps = load_pose_set("train")
    groups = limb_groups(ps.driven, ps.joint_names)
    sided = {ps.joint_names.index(n) for n in ps.driven if n.endswith((".L", ".R"))}
    flat = torch.cat(list(groups.values())).tolist()
    assert sorted(flat) == sorted(sided) and len(flat) == len(set(flat))  # a partition of the sided joints
    assert ps.joint_names.index("lowerarm01.L") in groups["arm.L"].tolist()
    assert ps.joint_names.index("foot.R") in groups["leg.R"].tolist()
    plain = mocap_poses(body_model, 16, seed=3, pose_set=ps)
    assert all(torch.equal(a, b) for a, b in zip(plain, mocap_poses(body_model, 16, seed=3, pose_set=ps, limb_mix=0.0)))
    _, pose, pick = mocap_poses(body_model, 16, seed=3, pose_set=ps, mirror_prob=0.0, limb_mix=1.0)
    rest = [i for i in ps.driven_index().tolist() if i not in sided]
    assert torch.equal(pose[:, rest], ps.body_pose[pick][:, rest])  # the trunk is the picked frame's
    moved = 0
    for k, joints in groups.items():
        for b in range(16):
            match = (ps.body_pose[:, joints] - pose[b, joints]).abs().amax((1, 2)) < 1e-6
            assert match.any(), (k, b)  # a whole limb of one real frame, not a blend
            moved += int(not match[pick[b]])
    assert moved > 0.8 * 16 * len(groups)  # and (nearly always) another frame's


def test_rasterizer_matches_the_ray_caster_and_parity_matches_winding_numbers(posed_output):
    from humanfield.fields import MeshField
    from humanfield.render import render
    from humanfield.render.raster import parity_occupancy, rasterize
    from humanfield.render.views import view_cameras

    v, f = posed_output.vertices[0], posed_output.faces
    field = MeshField(v, f)
    cam = view_cameras(field, [0.0, 110.0], width=96)
    ras = rasterize(torch.stack([v, v]), f, cam)
    ref = render(field, cam, with_semantics=False)
    assert (ras.mask == ref.hit).float().mean() > 0.999
    both = ras.mask & ref.hit
    assert (ras.depth[both] - ref.depth[both]).abs().max() < 1e-4
    # interpolated positions lie on the surface
    pts = ras.interpolate(v, f)[both]
    assert field(pts[None]).sdf.abs().max() < 1e-4
    lo, hi = v.min(0).values - 0.03, v.max(0).values + 0.03
    shape = (40, 24, 72)
    vox = float(((hi - lo) / (torch.tensor(shape) - 1)).max())
    occ = parity_occupancy((v - lo) / vox, f, shape)
    idx = torch.stack(torch.meshgrid(*[torch.arange(n) for n in shape], indexing="ij"), -1).reshape(-1, 3)
    inside = (field(lo + vox * idx[None].float()).sdf[0] < 0).reshape(shape)
    assert (occ == inside).float().mean() > 0.9999 and occ.sum() > 500


@pytest.fixture(scope="module")
def engine(body_model):
    from humanfield.data.engine import EngineConfig, TrainingDataEngine

    cfg = EngineConfig(width=96, height=96, batch_size=4, outputs=("mask", "keypoints", "heatmaps", "depth", "semantic_map", "image"))
    return TrainingDataEngine(body_model, cfg, seed=11)


def test_engine_is_reproducible_and_works_in_dataloader_workers(body_model, engine):
    from humanfield.data.engine import EngineConfig, EngineDataset, TrainingDataEngine

    a = engine.batch(3)
    b = TrainingDataEngine(body_model, engine.config, seed=11).batch(3)
    for k in a:
        assert torch.equal(a[k], b[k]), k
    c = engine.batch(4)
    assert not torch.equal(a["body_pose"], c["body_pose"])
    cfg = EngineConfig(width=64, height=64, batch_size=2, outputs=("mask", "keypoints"))
    ds = EngineDataset(lambda: TrainingDataEngine(body_model, cfg, seed=2), batches=4, start=1)
    loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=2)
    got = [x["keypoints"] for x in loader]
    direct = TrainingDataEngine(body_model, cfg, seed=2)
    for i, kp in enumerate(got):
        assert torch.equal(kp, direct.batch(1 + i)["keypoints"])


def test_engine_masks_and_keypoints_agree_with_an_independent_projection(body_model, engine):
    from humanfield.body import BodyParams
    from humanfield.body.regressor import default_landmarks
    from humanfield.fields import MeshField
    from humanfield.geometry.camera import Camera
    from humanfield.render import render

    b = engine.batch(0)
    params = BodyParams(b["global_orient"], b["body_pose"], b["transl"], b["shape"])
    with torch.no_grad():
        out = body_model(params)
    lm = default_landmarks(body_model)(out)
    K = b["K"]
    for i in range(4):
        cam = Camera(K[i, 0, 0], K[i, 1, 1], K[i, 0, 2], K[i, 1, 2], b["R"][i], b["t"][i], 96, 96)
        pc = lm[i] @ b["R"][i].T + b["t"][i]
        uv = pc[:, :2] / pc[:, 2:] * torch.stack([K[i, 0, 0], K[i, 1, 1]]) + torch.stack([K[i, 0, 2], K[i, 1, 2]])
        assert (uv - b["keypoints_true"][i]).abs().max() < 1e-3
        if not b["dressed"][i]:
            hit = render(MeshField(out.vertices[i], out.faces), cam, with_semantics=False).hit[0]
            assert (hit == b["mask"][i]).float().mean() > 0.998
        else:  # clothes only add to the body
            hit = render(MeshField(out.vertices[i], out.faces), cam, with_semantics=False).hit[0]
            assert (hit & ~b["mask"][i]).sum() <= 3
    # detector-like keypoints: near the true ones where seen and confident, not equal to them
    seen = b["keypoints_visible"] & (b["keypoint_confidence"] > 0.5)
    err = (b["keypoints"] - b["keypoints_true"]).norm(dim=-1)[seen]
    assert 0 < float(err.median()) < 0.05 * 96
    assert b["heatmaps"].shape == (4, 33, 24, 24) and float(b["heatmaps"].max()) <= 1.0
    assert b["image"].dtype == torch.uint8 and b["semantic_map"].shape == (4, 96, 96, 3)


def test_engine_volumes_against_winding_numbers(body_model):
    from humanfield.data.engine import EngineConfig, TrainingDataEngine
    from humanfield.fields import MeshField

    cfg = EngineConfig(batch_size=1, outputs=("semantic_volume", "occupancy"), volume_shape=(32, 48, 32), dressed=0.0, semantics_stride=1)
    b = TrainingDataEngine(body_model, cfg, seed=3).batch(0)
    from humanfield.body import BodyParams

    with torch.no_grad():
        out = body_model(BodyParams(b["global_orient"], b["body_pose"], b["transl"], b["shape"]))
    field = MeshField(out.vertices[0], out.faces, semantics=body_model.semantics)
    idx = torch.stack(torch.meshgrid(*[torch.arange(n) for n in (32, 48, 32)], indexing="ij"), -1).reshape(-1, 3).float()
    pc = b["volume_origin"][0] + b["voxel_size"][0] * idx
    pw = (pc - b["t"][0]) @ b["R"][0]
    s = field(pw[None], with_semantics=True)
    inside = (s.sdf[0] < 0).reshape(32, 48, 32)
    occ = b["occupancy"][0]
    assert (occ == inside).float().mean() > 0.9999 and torch.equal(occ, b["body_occupancy"][0])
    sem = b["semantic_volume"][0].float() / 255
    ref = s.semantics[0].reshape(32, 48, 32, 3)
    diff = (sem - ref).abs().amax(-1)[occ]
    # nearest vertex (the engine) against the nearest surface point: vertices are ~1 cm apart
    assert float(diff.median()) < 0.01 and float(diff.quantile(0.99)) < 0.05 and bool((sem[~occ] == 0).all())
    # the default stride-2 lookup on a finer grid stays within a block's extent of the exact one
    import dataclasses

    fine = dataclasses.replace(cfg, volume_shape=(64, 96, 64))
    s1 = TrainingDataEngine(body_model, fine, seed=3).batch(0)["semantic_volume"][0].float() / 255
    s2 = TrainingDataEngine(body_model, dataclasses.replace(fine, semantics_stride=2), seed=3).batch(0)["semantic_volume"][0].float() / 255
    occ2 = s1.amax(-1) > 0
    assert float((s1 - s2).abs().amax(-1)[occ2].median()) < 0.03


def test_cli_mocap_import_and_preview(tmp_path):
    from humanfield.cli.main import main

    out, png = tmp_path / "walk.npz", tmp_path / "strip.png"
    assert main(["mocap", "import", str(CLIPS / "07" / "07_01.bvh"), "--out", str(out), "--fps", "5", "--shape", '{"height": 0.9}']) == 0
    with np.load(out) as z:
        assert z["body_pose"].shape == (14, 103, 3) and z["global_orient"].shape == (14, 3)
        assert z["transl"].shape == (14, 3) and z["shape"].shape == (14, 6) and float(z["fps"]) == 5.0
        assert abs(float(z["shape"][0, 4]) - 0.9) < 1e-6 and len(z["joint_names"]) == 103
    assert main(["mocap", "preview", str(out), "--out", str(png), "--count", "3", "--size", "96"]) == 0
    from PIL import Image

    assert Image.open(png).size == (288, 96)
    assert main(["mocap", "import", str(CLIPS / "07" / "07_01.bvh"), "--out", str(tmp_path / "x.json")]) == 2
    assert main(["mocap", "import", str(CLIPS / "07" / "07_01.bvh"), "--out", str(out), "--shape", '{"size": 1}']) == 2


def test_cli_sample_mocap_poses(tmp_path):
    from humanfield.body import BodyParams
    from humanfield.cli.main import main

    js = tmp_path / "p.json"
    assert main(["sample", "--seed", "2", "--count", "2", "--poses", "mocap", "--split", "test", "--out", str(tmp_path / "b.ply"), "--params-out", str(js)]) == 0
    p = BodyParams.load_json(js)
    assert p.batch_size == 2 and p.body_pose.abs().sum() > 0


def test_photo_fit_with_the_learned_prior(body_model):
    """The learned prior in the photo fitter (latent-space pose) on a render of a held-out
    subject's pose: the fit lands within 45 mm PA-MPJPE (29 mm when this test was written; the
    hand-set prior's fit of the same render also 29 mm)."""
    from humanfield.body.regressor import default_landmarks
    from humanfield.data.synthetic import make_photo
    from humanfield.fit.photo import fit_photo, photo_camera
    from humanfield.metrics import pa_mpjpe
    from humanfield.models.pose_prior import load_pose_prior
    from humanfield.observe.photo import MediapipeDetector, Photo, observe_photo

    sp = make_photo(body_model, 502, poses="mocap", split="test")
    obs = observe_photo(Photo(sp.rgb), MediapipeDetector())
    cam, _ = photo_camera((512, 512), fov=55.0)
    fit = fit_photo(body_model, obs, cam, landmarks=default_landmarks(body_model), pose_prior=load_pose_prior(body_model))
    with torch.no_grad():
        out = body_model(fit.params)
    pj = fit.camera.world_to_camera(out.keypoints["coco17"])[0].double()
    tj = sp.camera.world_to_camera(sp.coco17[None])[0].double()
    assert 1000 * float(pa_mpjpe(pj, tj)) < 45


def test_hand_set_prior_offers_the_interface_but_no_latent_space(body_model):
    from humanfield.body.priors import HandSetPosePrior

    prior = HandSetPosePrior(body_model)
    s = prior.sample(4, seed=1)
    assert s.shape == (4, body_model.num_joints, 3)
    assert torch.allclose(prior.log_prob(s), -prior.penalty(s))
    with pytest.raises(NotImplementedError, match="no latent space"):
        prior.encode(s)
    with pytest.raises(NotImplementedError, match="no latent space"):
        prior.decode(torch.zeros(4, 8))
