import math

import pytest
import torch

from humanfield.models.imphmr import (
    MIRROR_LANDMARKS,
    NUM_PARAMS,
    ImpHMR,
    ImpHMRConfig,
    composite,
    crop_box,
    crop_inputs,
    mirror_inputs,
    mirror_prediction,
    average_predictions,
    positional_encoding,
    split_params,
    to_crop,
    turn_orientation,
    view_rays,
    yaw_matrix,
)


def test_positional_encoding_hand_computed():
    x = torch.tensor([[0.25, -0.5]])
    got = positional_encoding(x, 2)[0]
    s, c = math.sin, math.cos
    p = math.pi
    want = [0.25, -0.5, s(p * 0.25), s(-p * 0.5), s(2 * p * 0.25), s(-2 * p * 0.5), c(p * 0.25), c(-p * 0.5), c(2 * p * 0.25), c(-2 * p * 0.5)]
    assert torch.allclose(got, torch.tensor(want), atol=1e-6)
    assert positional_encoding(torch.zeros(4, 7, 3), 10).shape == (4, 7, 63)


@pytest.mark.parametrize("phi", [0.0, 0.7, -2.0])
def test_volume_rendering_of_a_sphere_of_known_density(phi):
    # The central ray of any view crosses the sphere (radius rho, density s0 inside) over
    # [t0, t1] = [-rho, rho]: transmittance exp(-2 rho s0); with feature 1 the expected feature
    # is 1 - that; with feature t (depth along the ray), (t0 + 1/s0) - exp(-s0 (t1 - t0)) (t1 + 1/s0).
    rho, s0, n = 0.6, 3.0, 4000
    pts, dirs, delta = view_rays(torch.tensor([phi], dtype=torch.float64), 1, n)
    assert torch.allclose(dirs[0, 0], yaw_matrix(torch.tensor([phi], dtype=torch.float64))[0, :, 2])
    inside = pts.norm(dim=-1) < rho
    sigma = s0 * inside.double()
    t = (pts * dirs[:, :, None]).sum(-1)
    feats = torch.stack([torch.ones_like(t), t], -1)
    f, trans = composite(sigma, feats, delta)
    assert abs(float(trans) - math.exp(-2 * rho * s0)) < 2e-3
    assert abs(float(f[0, 0, 0]) - (1 - math.exp(-2 * rho * s0))) < 2e-3
    t0, t1 = -rho, rho
    want = (t0 + 1 / s0) - math.exp(-s0 * (t1 - t0)) * (t1 + 1 / s0)
    assert abs(float(f[0, 0, 1]) - want) < 2e-3


def test_view_rays_turn_with_the_view_and_orientations_follow():
    phi = torch.tensor([0.0, 1.1])
    pts, _, _ = view_rays(phi, 4, 8)
    R = yaw_matrix(phi[1:])
    assert torch.allclose(pts[1], pts[0] @ R[0].T, atol=1e-6)
    # A body turned with the camera looks unchanged: turning its orientation by phi and then
    # seeing it from the camera turned by phi gives the original orientation back.
    R_root = yaw_matrix(torch.tensor([0.3])) @ yaw_matrix(torch.tensor([0.0]))
    turned_body = yaw_matrix(phi[1:]) @ R_root
    assert torch.allclose(turn_orientation(turned_body, phi[1:]), R_root, atol=1e-6)


def test_feature_volume_at_the_seen_view_is_the_max_over_depth():
    cfg = ImpHMRConfig(field="ptn")
    net = ImpHMR(cfg).eval()
    z = torch.randn(2, cfg.latent)
    n = cfg.rays
    vol = net.field.lin(z).reshape(2, cfg.feature, n, n, n)
    want = vol.amax(2).permute(0, 2, 3, 1).reshape(2, n * n, cfg.feature)
    got = net.render(z, torch.zeros(2))
    assert torch.allclose(got, want, atol=1e-5)
    # A half turn sees the volume from behind: the max over depth is unchanged, x is mirrored.
    back = net.render(z, torch.full((2,), math.pi)).reshape(2, n, n, cfg.feature)
    assert torch.allclose(back, want.reshape(2, n, n, cfg.feature).flip(2), atol=1e-4)


def test_crop_inputs_put_the_mask_and_heatmaps_where_the_box_says():
    H, W = 100, 80
    mask = torch.zeros(1, H, W, dtype=torch.bool)
    mask[0, 20:80, 30:50] = True  # 60 tall, 20 wide: centre (39.5, 49.5)
    kp = torch.full((1, 33, 2), 40.0)
    kp[0, 0] = torch.tensor([39.5, 20.0])  # top of the mask
    conf = torch.zeros(1, 33)
    conf[0, 0] = 1.0
    box = crop_box(mask, kp, conf, margin=1.0)
    assert torch.allclose(box[0], torch.tensor([39.5, 49.5, 59.0]))
    x = crop_inputs(mask, kp, conf, box, 64)
    assert x.shape == (1, 34, 64, 64)
    # The mask fills the crop's height and a third of its width, centred.
    cols = x[0, 0].sum(0) > 32
    assert 19 <= int(cols.sum()) <= 24 and cols[31] and cols[32]
    # The one confident keypoint's heatmap peaks at its crop position; the others are empty.
    want = (to_crop(kp[:, :1], box)[0, 0] + 1) / 2 * 64 - 0.5
    peak = torch.nonzero(x[0, 1] == x[0, 1].max())[0]
    assert abs(int(peak[1]) - float(want[0])) <= 0.5 and abs(int(peak[0]) - float(want[1])) <= 0.5
    assert x[0, 2:].abs().max() == 0


def test_mirrored_inputs_are_the_inputs_of_the_flipped_photo():
    g = torch.Generator().manual_seed(3)
    H, W = 90, 70
    mask = torch.zeros(1, H, W, dtype=torch.bool)
    mask[0, 10:85, 12:40] = True
    mask[0, 30:50, 40:60] = True  # an arm out to one side: not symmetric
    kp = torch.rand(1, 33, 2, generator=g) * torch.tensor([W - 1.0, H - 1.0])
    conf = (torch.rand(1, 33, generator=g) > 0.3).float()
    box = crop_box(mask, kp, conf)
    x = crop_inputs(mask, kp, conf, box, 32)
    # The photo flipped: pixel column j -> W - 1 - j, and left and right landmarks swap names.
    kp_f = kp[:, MIRROR_LANDMARKS] * torch.tensor([-1.0, 1.0]) + torch.tensor([W - 1.0, 0.0])
    conf_f = conf[:, MIRROR_LANDMARKS]
    box_f = box * torch.tensor([-1.0, 1.0, 1.0]) + torch.tensor([W - 1.0, 0.0, 0.0])
    x_f = crop_inputs(mask.flip(-1), kp_f, conf_f, box_f, 32)
    assert torch.allclose(mirror_inputs(x), x_f, atol=1e-5)
    assert not torch.allclose(x, x_f, atol=1e-2)


def test_mirroring_a_prediction_mirrors_the_body_and_averaging_keeps_rotations(body_model):
    from humanfield.geometry.rotations import rotvec_to_rotmat
    from humanfield.models.imphmr_train import BodyHead

    g = torch.Generator().manual_seed(4)
    B = 3
    p = {"orient": rotvec_to_rotmat(torch.randn(B, 3, generator=g)), "pose": rotvec_to_rotmat(0.4 * torch.randn(B, 25, 3, generator=g)),
         "shape": torch.rand(B, 6, generator=g), "cam": torch.tensor([[1.2, 0.1, -0.05]]).repeat(B, 1)}  # fmt: skip
    head = BodyHead(body_model)
    lm, uv = head.landmarks(p)
    lm_m, uv_m = head.landmarks(mirror_prediction(p))
    # Anny's mesh is symmetric to a few mm (its rest pose: 1.5 mm mean, 3.9 mm at most), so
    # is the mirror; a wrong sign on any rotation axis would be off by decimetres.
    err = (lm_m - lm[:, MIRROR_LANDMARKS] * torch.tensor([-1.0, 1.0, 1.0])).norm(dim=-1)
    assert float(err.mean()) < 5e-3 and float(err.max()) < 2e-2
    err_uv = (uv_m - uv[:, MIRROR_LANDMARKS] * torch.tensor([-1.0, 1.0])).norm(dim=-1)
    assert float(err_uv.mean()) < 1.2 * 5e-3  # uv = s (xy + t), s = 1.2
    # The mean of a prediction with itself is itself; of two turns about one axis, the half-way turn.
    same = average_predictions(p, p)
    assert torch.allclose(same["pose"], p["pose"], atol=1e-5) and torch.allclose(same["orient"], p["orient"], atol=1e-5)
    a = {**p, "orient": rotvec_to_rotmat(torch.tensor([[0.0, 0.2, 0.0]]).repeat(B, 1))}
    b = {**p, "orient": rotvec_to_rotmat(torch.tensor([[0.0, 0.8, 0.0]]).repeat(B, 1))}
    assert torch.allclose(average_predictions(a, b)["orient"], rotvec_to_rotmat(torch.tensor([[0.0, 0.5, 0.0]]).repeat(B, 1)), atol=1e-5)


@pytest.mark.parametrize("field", ["field", "ptn"])
def test_network_shapes_and_start(field):
    net = ImpHMR(ImpHMRConfig(field=field)).eval()
    x = torch.randn(3, 34, 64, 64)
    out = net(x, [torch.zeros(3), torch.full((3,), 0.5)], silhouette=True)
    assert len(out["params"]) == 2 and out["params"][0].shape == (3, NUM_PARAMS)
    assert out["silhouette"].shape == (3, 1, 128, 128)
    p = split_params(out["params"][0])
    assert p["orient"].shape == (3, 3, 3) and p["pose"].shape == (3, 25, 3, 3) and p["shape"].shape == (3, 6)
    eye = torch.eye(3).expand(3, 3, 3)
    assert torch.allclose(p["orient"] @ p["orient"].transpose(1, 2), eye, atol=1e-5)


def test_a_tiny_training_run_overfits_eight_examples(body_model, tmp_path):
    from humanfield.models.imphmr_train import BodyHead, ImpHMRRun, ImpHMRTrainConfig, load, load_network, mirror_examples, train

    # The seen view only, unmirrored: the unseen-view term (random turns) and mirrored copies
    # need far more than 200 steps. The learning rate decays (to 5 %): at a constant 3e-3 Adam
    # oscillates, and whether step 200 fell on a low point changed with float rounding (one
    # thread or two): the pose loss ended at 0.42 or 1.44. Decayed, it ends at 0.68-0.84 of
    # about 3.1 either way (measured over both thread counts and two rotation kernels).
    cfg = ImpHMRTrainConfig(train_examples=8, val_examples=8, shard=8, batch=8, iterations=200, lr=3e-3, lr_final=0.05, log_every=40,
                            checkpoint_every=100, unseen=0.0, mirror=0.0)  # fmt: skip
    run = ImpHMRRun(ImpHMRConfig(channels=(16, 32, 64, 64), latent=64, field_width=64, feature=16, head_width=256), cfg)
    logs = []
    train(body_model, run, tmp_path / "run", tmp_path / "data", iterations=1, on_log=logs.append)
    # The true parameters reach the true landmarks (the crop's and the truth's conventions agree).
    data = load(sorted((tmp_path / "data").glob("train-*.safetensors")))
    head = BodyHead(body_model)
    lm, _ = head.landmarks({"orient": data["orient"], "pose": data["pose"], "shape": data["shape"], "cam": torch.ones(8, 3)})
    assert float((lm - data["kp3d"]).norm(dim=-1).mean()) < 0.01
    # So do the mirrored examples' (the augmentation is exact: the body itself checks it).
    m = mirror_examples(data)
    lm_m, _ = head.landmarks({"orient": m["orient"], "pose": m["pose"], "shape": m["shape"], "cam": torch.ones(8, 3)})
    assert float((lm_m - m["kp3d"]).norm(dim=-1).mean()) < 0.01
    assert float((lm_m - lm[:, MIRROR_LANDMARKS] * torch.tensor([-1.0, 1.0, 1.0])).norm(dim=-1).mean()) < 5e-3
    path = train(body_model, run, tmp_path / "run", tmp_path / "data", on_log=logs.append)  # resumes at step 1
    net, meta = load_network(path)
    assert meta["step"] == "200" and [r["step"] for r in logs] == [1, 40, 80, 120, 160, 200]
    first, last = logs[1], logs[-1]
    assert last["kp3d"] < 0.6 * first["kp3d"] and last["pose"] < 0.4 * first["pose"], (first, last)
    assert last["silhouette"] < 0.8 * first["silhouette"]
    # humanfield eval imphmr on the run's validation shard, plain and mirror-averaged.
    import json

    from humanfield.cli.main import main

    rep = tmp_path / "eval.json"
    assert main(["eval", "imphmr", "--checkpoint", str(path), "--data", str(tmp_path / "data"), "--flip", "--report", str(rep)]) == 0
    r = json.loads(rep.read_text())
    val = load(sorted((tmp_path / "data").glob("val-*.safetensors")))
    assert r["plain"]["shape_mae_of_mean"] == pytest.approx(float((val["shape"] - val["shape"].mean(0)).abs().mean()), rel=1e-5)
    assert r["flip"]["pa_mpjpe_mm"] > 0 and r["flip"]["pa_mpjpe_mm"] != r["plain"]["pa_mpjpe_mm"]
    assert main(["eval", "imphmr", "--checkpoint", str(path), "--data", str(tmp_path / "nothing")]) == 2
    # A run of the lifting path alone (iterations 0) from that network, as the shipped one was
    # made: the network's body is unchanged and it gains landmarks.
    import dataclasses

    from humanfield.models.imphmr_train import inputs

    lift_run = ImpHMRRun(dataclasses.replace(run.model, keypoint_vector=True, keypoint_width=64),
                         dataclasses.replace(cfg, iterations=0, init=str(path), lift_pretrain=20, lift_batch=8))  # fmt: skip
    grown, gmeta = load_network(train(body_model, lift_run, tmp_path / "lift", tmp_path / "data"))
    assert gmeta["step"] == "0" and gmeta["lift_steps"] == "20"
    x = inputs(val, run.model.input_size)
    with torch.no_grad():
        a, b = net(x), grown(x)
    assert torch.allclose(a["params"][0], b["params"][0], atol=1e-5) and b["lifted"].shape == (8, 33, 3)


def test_the_regressor_places_an_exact_prediction_in_the_photo(body_model):
    # A network stub that returns the truth (root in camera axes, pose, shape, and the weak-
    # perspective camera fitted to the true landmarks in the crop): the placed body must land
    # on the person in the photo, at the true depth.
    from humanfield.body import BodyParams
    from humanfield.body.keypoints import BLAZEPOSE33_NAMES
    from humanfield.body.regressor import default_landmarks
    from humanfield.geometry.camera import Camera
    from humanfield.geometry.rotations import rotvec_to_rotmat
    from humanfield.models.imphmr import Regressor, rotmat_to_6d
    from humanfield.observe.photo import Observation2D
    from humanfield.render.raster import rasterize

    cam = Camera.photo(400, 600, 700.0)
    truth = BodyParams(torch.tensor([[0.0, 0.0, 0.4]]), torch.zeros(1, body_model.num_joints, 3), torch.tensor([[0.3, 4.0, -0.9]]),
                       torch.full((1, 6), 0.5))  # fmt: skip
    with torch.no_grad():
        out = body_model(truth)
    lm = default_landmarks(body_model)(out).float()
    uv, _ = cam.project(lm)
    mask = rasterize(out.vertices.float(), body_model.faces, cam, attributes=False).mask[0]
    obs = Observation2D(uv[0].numpy(), torch.ones(33).numpy(), list(BLAZEPOSE33_NAMES), mask.numpy().astype("float32"), None,
                        (0, 0, 400, 600), [(0, 0, 400, 600)], 0, (400, 600), "test")  # fmt: skip
    net = ImpHMR(ImpHMRConfig()).eval()
    reg = Regressor(body_model, net)
    _, box = reg.inputs([obs])
    R = cam.R[0].float()
    orient = R @ rotvec_to_rotmat(truth.global_orient)[0]
    pc = cam.world_to_camera(lm)[0]
    X = (pc - 0.5 * (pc[23] + pc[24]))[:, :2]
    u = to_crop(uv, box)[0]
    mx, mu = X.mean(0), u.mean(0)
    s = float(((X - mx) * (u - mu)).sum() / ((X - mx) ** 2).sum())
    t = mu / s - mx
    pose = rotmat_to_6d(torch.eye(3)).repeat(len(reg.index))
    x = torch.cat([rotmat_to_6d(orient), pose, torch.zeros(6), torch.tensor([s, float(t[0]), float(t[1])])])[None]

    class Stub(torch.nn.Module):
        cfg = net.cfg

        def forward(self, inp, world=None, world_ok=None):
            return {"params": [x.expand(inp.shape[0], -1)]}

    reg.net = Stub()
    (body,), timing = reg.predict([obs], [cam])
    with torch.no_grad():
        got = default_landmarks(body_model)(body_model(body)).float()
    guv, _ = cam.project(got)
    height_px = float(uv[0, :, 1].max() - uv[0, :, 1].min())
    assert float((guv - uv).norm(dim=-1).mean()) < 0.03 * height_px
    depth_true = float(cam.world_to_camera(lm)[0, 23:25, 2].mean())
    depth_got = float(cam.world_to_camera(got)[0, 23:25, 2].mean())
    assert abs(depth_got / depth_true - 1) < 0.05
    assert torch.allclose(rotvec_to_rotmat(body.global_orient), rotvec_to_rotmat(truth.global_orient), atol=1e-4)
    assert set(timing) == {"crop_ms", "network_ms", "ik_ms", "place_ms", "lifted"} and timing["lifted"] is None


def test_cli_regress_writes_a_body_per_photo_leaves_out_photos_without_a_person_and_refuses_bad_input(tmp_path):
    import json
    import pathlib

    import numpy as np
    from PIL import Image

    from humanfield.cli.main import main
    from humanfield.models.imphmr_train import save_network

    root = pathlib.Path(__file__).resolve().parents[1]
    ryota = root / "examples" / "ryota.png"
    coco = root.parent / "shared" / "testdata" / "photos" / "coco1.png"
    ckpt = tmp_path / "net.safetensors"
    torch.manual_seed(0)
    save_network(ckpt, ImpHMR(ImpHMRConfig(channels=(8, 8, 8, 8), latent=16, field_width=16, feature=8, head_width=32)), {"step": 0})
    out = tmp_path / "o"
    photos = [str(ryota)] + ([str(coco)] if coco.is_file() else [])
    assert main(["regress", *photos, "--out", str(out), "--checkpoint", str(ckpt)]) == 0
    for p in photos:
        d = out / pathlib.Path(p).stem if len(photos) > 1 else out
        assert sorted(f.name for f in d.iterdir()) == ["body.ply", "overlay.png", "params.json", "report.json"]
        params = json.loads((d / "params.json").read_text())
        assert set(params) == {"body", "camera"} and len(params["body"]["shape"][0]) == 6
        rep = json.loads((d / "report.json").read_text())
        assert rep["network_ms_batch"] > 0 and rep["photos_in_batch"] == len(photos)
    blank = tmp_path / "blank.png"
    Image.fromarray(np.full((200, 200, 3), 90, np.uint8)).save(blank)
    blank2 = tmp_path / "blank2.png"
    Image.fromarray(np.full((120, 160, 3), 200, np.uint8)).save(blank2)
    out2 = tmp_path / "o2"
    # A photo without a person is left out of a batch and named; nobody at all is an error.
    assert main(["regress", str(ryota), str(blank), "--out", str(out2), "--checkpoint", str(ckpt)]) == 0
    assert sorted(f.name for f in out2.iterdir()) == ["ryota", "skipped.json"]
    assert [s["photo"] for s in json.loads((out2 / "skipped.json").read_text())["skipped"]] == [str(blank)]
    assert json.loads((out2 / "ryota" / "report.json").read_text())["photos_in_batch"] == 1
    out2 = tmp_path / "o3"
    assert main(["regress", str(blank), str(blank2), "--out", str(out2), "--checkpoint", str(ckpt)]) == 2
    assert not out2.exists()
    assert main(["regress", str(ryota), "--out", str(out2), "--checkpoint", str(tmp_path / "none.safetensors")]) == 2
    assert not out2.exists()


def test_reconstruct_starts_from_the_regressor(tmp_path):
    import json
    import pathlib

    from humanfield.cli.main import main
    from humanfield.models.imphmr_train import save_network

    ryota = pathlib.Path(__file__).resolve().parents[1] / "examples" / "ryota.png"
    ckpt = tmp_path / "net.safetensors"
    torch.manual_seed(0)
    save_network(ckpt, ImpHMR(ImpHMRConfig(channels=(8, 8, 8, 8), latent=16, field_width=16, feature=8, head_width=32)), {"step": 0})
    out = tmp_path / "r"
    args = ["reconstruct", str(ryota), "--out", str(out), "--no-dressed", "--no-hands", "--init", "regress", "--checkpoint", str(ckpt)]
    assert main(args) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["fit"]["init"]["used"] in ("regressor", "starts") and "regress" in rep["seconds"]
    assert rep["fit"]["keypoint_error_px"]["max_confident_over_height"] < 0.05
    assert main(args[:-1] + [str(tmp_path / "missing.safetensors")]) == 2


def test_heatmap_keypoints_read_back_the_crop_positions():
    from humanfield.models.imphmr import crop_heatmaps, heatmap_keypoints, keypoint_features

    kp = torch.tensor([[[0.1, -0.3], [-0.5, 0.6], [0.0, 0.0]]])
    conf = torch.tensor([[1.0, 1.0, 0.0]])
    got = heatmap_keypoints(crop_heatmaps(kp, conf, 64))
    assert torch.allclose(got[0, :2, :2], kp[0, :2], atol=2e-3)
    assert got[0, :, 2].tolist() == [1.0, 1.0, 0.0] and got[0, 2].abs().max() == 0
    # The shortcut the lifting path's pretraining takes reads the same, without drawing maps,
    # also for landmarks at and past the crop's edge (cut Gaussians, empty maps).
    g = torch.Generator().manual_seed(3)
    kp = torch.rand(16, 33, 2, generator=g) * 2.4 - 1.2
    conf = torch.rand(16, 33, generator=g)
    ref = heatmap_keypoints(crop_heatmaps(kp, conf, 64))
    assert 0.2 < float(ref[..., 2].mean()) < 0.8
    assert torch.allclose(keypoint_features(kp, conf, 64), ref, atol=1e-5)


def test_the_shipped_checkpoint_turns_its_prediction_with_the_view(body_model):
    # Seen from the camera turned by phi, the shipped network's body is its seen-view body
    # turned by -phi: the root turns (by about phi, not 0), pose and shape stay.
    from humanfield.body.regressor import default_landmarks
    from humanfield.data.engine import EngineConfig, TrainingDataEngine
    from humanfield.models.imphmr import default_checkpoint
    from humanfield.models.imphmr_train import examples_from_batch, inputs, load_network

    net, meta = load_network(default_checkpoint())
    eng = TrainingDataEngine(body_model, EngineConfig(outputs=("mask", "keypoints"), batch_size=8, split="test"), seed=5)
    data = examples_from_batch(body_model, eng.batch(0), default_landmarks(body_model), net.cfg.input_size)
    x = inputs(data, net.cfg.input_size)

    def angle(a, b):
        return torch.rad2deg(torch.arccos((((a * b).sum((1, 2)) - 1) / 2).clamp(-1, 1)))

    for phi in (0.8, -2.0):
        with torch.no_grad():
            seen, turned = (split_params(p) for p in net(x, [torch.zeros(8), torch.full((8,), phi)])["params"])
        want = turn_orientation(seen["orient"], torch.full((8,), phi))
        assert float(angle(turned["orient"], want).mean()) < 0.35 * math.degrees(abs(phi)), phi
        assert float((turned["shape"] - seen["shape"]).abs().mean()) < 0.05
        assert float(((turned["pose"] - seen["pose"]) ** 2).sum((2, 3)).mean()) < 0.3


def test_a_grown_lifting_path_keeps_the_network_and_learns_to_lift():
    import dataclasses

    from humanfield.models.imphmr_train import ImpHMRTrainConfig, grown_network, pretrain_lifter

    torch.manual_seed(0)
    small = ImpHMRConfig(channels=(16, 32, 64, 64), latent=64, field_width=64, feature=16, head_width=128)
    old = ImpHMR(small).eval()
    for p in old.parameters():  # a trained-looking network, not the zero-initialised last layer
        p.data.add_(0.05 * torch.randn_like(p))
    grown = grown_network(old, dataclasses.replace(small, keypoint_vector=True, keypoint_width=64, lifted_to_ief=True)).eval()
    x = torch.rand(4, 34, 64, 64)
    phis = [torch.zeros(4), torch.full((4,), 1.3)]
    with torch.no_grad():
        a, b = old(x, phis), grown(x, phis)
    # The same function (zero columns change only the rounding of the latent layer's sums).
    assert all(torch.allclose(p, q, atol=1e-5) for p, q in zip(a["params"], b["params"])) and b["lifted"].shape == (4, 33, 3)
    assert a["lifted"] is None and float((a["params"][0] - a["params"][1]).abs().max()) > 1e-3
    # View dropout: where ``keep`` is 0 the regressor sees a zero feature map (and the lifted
    # landmarks turned into the view), elsewhere the same as without it.
    keep = torch.tensor([1.0, 0.0, 1.0, 0.0])
    with torch.no_grad():
        d = grown(x, phis, keep=keep)
        z, _, lifted = grown.encoder(x)
        blind = grown.regress(torch.zeros_like(grown.render(z, phis[1])), lifted @ yaw_matrix(phis[1]))
    assert torch.allclose(d["params"][1][[0, 2]], b["params"][1][[0, 2]], atol=1e-6)
    assert torch.allclose(d["params"][1][[1, 3]], blind[[1, 3]], atol=1e-6)
    assert float((d["params"][1][[1, 3]] - b["params"][1][[1, 3]]).abs().max()) > 1e-3
    with pytest.raises(ValueError, match="differs"):
        grown_network(old, dataclasses.replace(small, latent=32))
    # Pretraining the path alone: 3D landmarks that are a fixed linear function of the 2D ones
    # (its landmarks are read back from heatmaps: 32 pixels keep this quick).
    grown = ImpHMR(dataclasses.replace(small, input_size=32, keypoint_vector=True, keypoint_width=256))
    n = 512
    kp = torch.rand(n, 33, 2) * 1.6 - 0.8
    A = torch.randn(66, 99) * 0.05
    data = {"keypoints": kp, "confidence": torch.ones(n, 33), "kp3d": (kp.flatten(1) @ A).view(n, 33, 3), "mask": torch.zeros(n, 64, 64, dtype=torch.uint8)}
    cfg = ImpHMRTrainConfig(lift_pretrain=300, lift_batch=64, lift_lr=3e-3, mirror=0.0)
    res = pretrain_lifter(grown, data, {k: v[:64] for k, v in data.items()}, cfg)
    of_mean = float(((data["kp3d"] - data["kp3d"].mean(0)) ** 2).sum(-1).mean())  # what answering the mean costs
    assert res["after"] < 0.3 * of_mean and res["after"] < 0.2 * res["before"], (res, of_mean)


def _skeleton_problem(body_model, B=3, seed=0):
    """True bodies (root in camera axes, 25 joints, shape, camera) and a start near them."""
    from humanfield.geometry.rotations import rotvec_to_rotmat
    from humanfield.models.imphmr import POSE_JOINTS

    g = torch.Generator().manual_seed(seed)
    R0 = torch.tensor([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])  # upright, facing the camera
    J = len(POSE_JOINTS)
    truth = {"orient": rotvec_to_rotmat(0.4 * torch.randn(B, 3, generator=g)) @ R0, "pose": rotvec_to_rotmat(0.3 * torch.randn(B, J, 3, generator=g)),
             "shape": torch.rand(B, 6, generator=g), "cam": torch.ones(B, 3)}  # fmt: skip
    start = dict(truth)
    start["orient"] = rotvec_to_rotmat(0.2 * torch.randn(B, 3, generator=g)) @ truth["orient"]
    start["pose"] = truth["pose"] @ rotvec_to_rotmat(0.25 * torch.randn(B, J, 3, generator=g))
    return truth, start


def test_lift_ik_solves_each_body_onto_a_reachable_skeleton(body_model):
    # The target is a true body's own landmarks (the body model's, through BodyHead, is the
    # reference): from a start 0.25 rad off at every joint, the solve must reach them, each body
    # on its own.
    from humanfield.models.imphmr import lift_ik
    from humanfield.models.imphmr_train import BodyHead

    head = BodyHead(body_model)
    truth, start = _skeleton_problem(body_model)
    with torch.no_grad():
        target, _ = head.landmarks(truth)
        before, _ = head.landmarks(start)
    out = lift_ik(head, {**start, "lifted": target}, steps=30, damping=0.01)
    with torch.no_grad():
        after, _ = head.landmarks(out)
    err0, err1 = ((before - target).norm(dim=-1).mean(1)), ((after - target).norm(dim=-1).mean(1))
    assert float(err0.min()) > 0.03, err0  # the start is far off (> 3 cm a landmark)
    assert float(err1.max()) < 0.002 and bool((err1 < 0.02 * err0).all()), (err0, err1)
    assert torch.equal(out["shape"], start["shape"]) and torch.equal(out["cam"], start["cam"])
    assert not out["pose"].requires_grad and torch.allclose(out["pose"] @ out["pose"].transpose(-1, -2), torch.eye(3).expand_as(out["pose"]), atol=1e-5)
    # Body 1 solved alone gives what it got in the batch (each body's system is its own).
    one = lift_ik(head, {k: v[1:2] for k, v in {**start, "lifted": target}.items()}, steps=30, damping=0.01)
    assert torch.allclose(one["pose"], out["pose"][1:2], atol=1e-4)
    # No steps: the start itself.
    same = lift_ik(head, {**start, "lifted": target}, steps=0)
    assert torch.equal(same["pose"], start["pose"]) and torch.equal(same["orient"], start["orient"])


def test_the_regressor_refines_onto_its_lifted_landmarks_only_when_asked():
    import dataclasses

    from humanfield.body import load_body_model
    from humanfield.models.imphmr import Regressor, mirror_landmarks, predict_params

    torch.manual_seed(0)
    small = ImpHMRConfig(channels=(16, 32, 64, 64), latent=64, field_width=64, feature=16, head_width=128)
    net = ImpHMR(dataclasses.replace(small, keypoint_vector=True, keypoint_width=64)).eval()
    x = torch.rand(2, 34, 64, 64)
    p = predict_params(net, x)
    assert p["lifted"].shape == (2, 33, 3)
    # Mirror-averaged landmarks are mirror-equivariant: the mirrored crop gives the mirror image.
    a, b = predict_params(net, x, flip=True), predict_params(net, mirror_inputs(x), flip=True)
    assert torch.allclose(b["lifted"], mirror_landmarks(a["lifted"]), atol=1e-5)
    model = load_body_model()
    assert Regressor(model, net, ik_steps=0).refine(p) is p
    with pytest.raises(ValueError, match="ik_steps"):
        Regressor(model, net, ik_steps=-1)
    reg = Regressor(model, net, ik_steps=5)
    q = reg.refine(p)
    assert torch.equal(q["shape"], p["shape"]) and float((q["pose"] - p["pose"]).abs().max()) > 1e-3
    with torch.no_grad():
        d0 = (reg._head.landmarks(p)[0] - p["lifted"]).norm(dim=-1).mean()
        d1 = (reg._head.landmarks(q)[0] - p["lifted"]).norm(dim=-1).mean()
    assert float(d1) < float(d0)
    # A network without the lifting path has nothing to solve onto.
    assert Regressor(model, ImpHMR(small).eval(), ik_steps=5).ik_steps == 0


def test_the_lifting_path_reads_the_detector_world_landmarks_when_given():
    """With ``world_input`` the lifter also reads the detector's metric landmarks: absent or
    flagged absent give the same output; given, they change it; a network grown to read them
    computes exactly what it did before; and a lifter trained where depth is only in the world
    landmarks learns depth from them."""
    import dataclasses

    from humanfield.models.imphmr_train import ImpHMRTrainConfig, grown_network, pretrain_lifter

    torch.manual_seed(0)
    small = ImpHMRConfig(channels=(16, 32, 64, 64), latent=64, field_width=64, feature=16, head_width=128, keypoint_vector=True, keypoint_width=64)
    old = ImpHMR(small).eval()
    for p in old.parameters():
        p.data.add_(0.05 * torch.randn_like(p))
    net = grown_network(old, dataclasses.replace(small, world_input=True)).eval()
    x = torch.rand(3, 34, 64, 64)
    world = 0.3 * torch.randn(3, 33, 3)
    with torch.no_grad():
        before = old(x)["lifted"]
        none = net(x)["lifted"]
        flagged_off = net(x, world=world, world_ok=torch.zeros(3, dtype=torch.bool))["lifted"]
        given = net(x, world=world, world_ok=torch.ones(3, dtype=torch.bool))["lifted"]
    assert torch.allclose(before, none, atol=1e-6) and torch.allclose(none, flagged_off)
    assert torch.allclose(given, none, atol=1e-6)  # the grown columns start at zero
    fresh = ImpHMR(dataclasses.replace(small, world_input=True)).eval()
    with torch.no_grad():
        assert float((fresh(x, world=world, world_ok=torch.ones(3, dtype=torch.bool))["lifted"] - fresh(x)["lifted"]).abs().max()) > 1e-4
    with pytest.raises(ValueError, match="needs the lifting path"):
        ImpHMRConfig(world_input=True)
    # Depth only in the world landmarks: 3D = the 2D positions and a depth the world gives.
    lifter_net = ImpHMR(dataclasses.replace(small, input_size=32, world_input=True, keypoint_width=256))
    n = 512
    g = torch.Generator().manual_seed(1)
    kp = torch.rand(n, 33, 2, generator=g) * 1.6 - 0.8
    depth = 0.3 * torch.randn(n, 33, 1, generator=g)
    kp3d = torch.cat([kp, depth], -1)
    data = {"keypoints": kp, "confidence": torch.ones(n, 33), "kp3d": kp3d, "world": kp3d + 0.01 * torch.randn(n, 33, 3, generator=g),
            "world_ok": torch.ones(n, dtype=torch.bool), "mask": torch.zeros(n, 64, 64, dtype=torch.uint8)}  # fmt: skip
    cfg = ImpHMRTrainConfig(lift_pretrain=1000, lift_batch=64, lift_lr=3e-3, mirror=0.0, world_dropout=0.0)
    state = {k: v.clone() for k, v in lifter_net.state_dict().items()}

    def split(d):  # 448 to train on, 64 held out
        return {k: v[:448] for k, v in d.items()}, {k: v[448:] for k, v in d.items()}

    res = pretrain_lifter(lifter_net, *split(data), cfg)
    lifter_net.load_state_dict(state)  # the same training without the world landmarks
    blind = {**data, "world_ok": torch.zeros(n, dtype=torch.bool)}
    res_blind = pretrain_lifter(lifter_net, *split(blind), cfg)
    depth_var = float((depth[448:] ** 2).sum(-1).mean())  # what a lifter blind to depth is left with, at best
    assert res_blind["after"] > 0.8 * depth_var, (res_blind, depth_var)
    assert res["after"] < 0.6 * res_blind["after"], (res, res_blind)


def test_the_regressor_reads_the_world_landmarks_of_observations_about_their_hips():
    import numpy as np

    from humanfield.body.keypoints import BLAZEPOSE33_NAMES
    from humanfield.models.imphmr import Regressor
    from humanfield.observe.photo import Observation2D

    def obs(world):
        return Observation2D(np.zeros((33, 2)), np.ones(33), list(BLAZEPOSE33_NAMES), None, world, (0, 0, 1, 1), [], 0, (8, 8), "test")

    w = np.random.default_rng(0).normal(size=(33, 3))
    got, ok = Regressor.world([obs(w), obs(None)])
    assert ok.tolist() == [True, False] and torch.equal(got[1], torch.zeros(33, 3))
    want = torch.as_tensor(w - 0.5 * (w[23] + w[24]), dtype=torch.float32)
    assert torch.allclose(got[0], want, atol=1e-6)


def test_the_engines_detector_world_landmarks_err_as_the_calibration_measured(body_model):
    """The engine's metric landmarks against the truth: exact without detector noise; with it,
    after the best similarity per example, the median residual is the one measured by running
    mediapipe on renders (detector_noise.json, "world"), and the scale follows the person's
    height as measured (mediapipe draws a body of about one size)."""
    import numpy as np

    from humanfield.body.regressor import default_landmarks
    from humanfield.body import standing_height
    from humanfield.data.engine import EngineConfig, TrainingDataEngine, load_detector_noise
    from humanfield.models.imphmr_train import examples_from_batch

    def batch(noise):
        cfg = EngineConfig(width=128, height=128, outputs=("mask", "keypoints", "world"), batch_size=64, split="val", detector_noise=noise)
        b = TrainingDataEngine(body_model, cfg, seed=11).batch(0)
        return b, examples_from_batch(body_model, b, default_landmarks(body_model), 64)

    _, clean = batch("none")
    assert torch.allclose(clean["world"], clean["kp3d"], atol=1e-5) and bool(clean["world_ok"].all())
    b, ex = batch("mediapipe")
    ok = ex["world_ok"]
    res, scales = [], []
    for i in torch.nonzero(ok).flatten().tolist():
        t, d = ex["kp3d"][i].double().numpy(), ex["world"][i].double().numpy()
        U, S, Vt = np.linalg.svd(t.T @ d)
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
        R = Vt.T @ D @ U.T
        s = np.trace(np.diag(S) @ D) / (t**2).sum()
        res.append(np.median(np.linalg.norm(d - s * t @ R.T, axis=1)))
        scales.append(s)
    w = load_detector_noise()["world"]
    assert 0.7 * w["median_residual_m"] < np.median(res) < 1.4 * w["median_residual_m"], (np.median(res), w["median_residual_m"])
    h = standing_height(body_model, b["shape"])[ok].numpy()
    want = np.exp(w["log_scale_vs_log_height"][0] + w["log_scale_vs_log_height"][1] * np.log(h))
    assert np.median(np.abs(np.log(np.array(scales) / want))) < 0.15


def test_detected_examples_carry_the_detectors_own_outputs_and_the_engines_truth(body_model, tmp_path):
    """generate_detected's examples: the inputs are what observe_photo finds on the render
    (the same landmarks, in crop coordinates, and metric landmarks about the hips), the truth
    is the engine's (the same as the simulated-noise examples of the same batch)."""
    import numpy as np

    from humanfield.body.keypoints import BLAZEPOSE33_NAMES
    from humanfield.body.regressor import default_landmarks
    from humanfield.data.engine import EngineConfig, TrainingDataEngine
    from humanfield.models.imphmr import to_crop
    from humanfield.models.imphmr_train import detected_examples, examples_from_batch, generate_detected, load
    from humanfield.observe.photo import MediapipeDetector, NoPersonError, Photo, observe_photo

    eng = TrainingDataEngine(body_model, EngineConfig(width=256, height=256, outputs=("image", "mask", "keypoints"), batch_size=4, split="val",
                                                      detector_noise="none"), seed=5)  # fmt: skip
    batch = eng.batch(0)
    det = MediapipeDetector()
    lm = default_landmarks(body_model)
    ex = detected_examples(body_model, batch, lm, 64, det)
    plain = examples_from_batch(body_model, batch, lm, 64)
    found = []
    for i in range(4):
        try:
            found.append(observe_photo(Photo(batch["image"][i].numpy()), det))
        except NoPersonError:
            pass
    assert ex is not None and ex["keypoints"].shape[0] == len(found) == 4  # these four are all found
    obs = found[0]
    order = [obs.names.index(n) for n in BLAZEPOSE33_NAMES]
    kp = torch.as_tensor(np.asarray(obs.keypoints)[order], dtype=torch.float32)[None]
    assert torch.allclose(ex["keypoints"][0], to_crop(kp, ex["box"][:1])[0], atol=1e-4)
    assert torch.allclose(ex["confidence"][0], torch.as_tensor(np.asarray(obs.confidence)[order], dtype=torch.float32))
    w = torch.as_tensor(np.asarray(obs.world)[order], dtype=torch.float32)
    assert torch.allclose(ex["world"][0], w - 0.5 * (w[23] + w[24]), atol=1e-5) and bool(ex["world_ok"].all())
    for k in ("orient", "pose", "shape", "kp3d"):
        assert torch.allclose(ex[k], plain[k][: ex[k].shape[0]]), k
    # As shards, resumable: a second call reuses the file.
    paths = generate_detected(body_model, tmp_path, "val", 4, 5, 64, image=256, shard=4)
    again = generate_detected(body_model, tmp_path, "val", 4, 5, 64, image=256, shard=4)
    assert paths == again and load(paths)["keypoints"].shape == ex["keypoints"].shape


def test_a_phenotype_network_gives_the_regressors_phenotypes_and_their_measured_error(body_model, tmp_path):
    """models.phenotype_net: a saved network loads to the same function; given to the
    Regressor, its output on the regressor's own inputs is the bodies' phenotypes and its
    recorded held-out RMSE is the fit's shape_std; without it, the ImpHMR network's own."""
    from humanfield.body.keypoints import BLAZEPOSE33_NAMES
    from humanfield.geometry.camera import Camera
    from humanfield.models.imphmr import Regressor, split_params
    from humanfield.models.phenotype_net import PhenotypeNet, load_phenotype_net, save_phenotype_net
    from humanfield.observe.photo import Observation2D
    from humanfield.render.raster import rasterize

    torch.manual_seed(0)
    ph = PhenotypeNet(widths=(8, 8, 8, 8), hidden=8)
    ph.eval()
    for m in ph.modules():  # non-trivial batch-norm statistics, which must travel with the file
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
    path = tmp_path / "ph.safetensors"
    save_phenotype_net(path, ph, {"rmse": [0.1, 0.2, 0.05, 0.07, 0.3, 0.2], "input_size": 64})
    back, meta = load_phenotype_net(path)
    x = torch.rand(3, 34, 64, 64)
    with torch.no_grad():
        assert torch.allclose(back(x), ph(x), atol=1e-6)
    net = ImpHMR(ImpHMRConfig(channels=(8, 8, 8, 8), latent=16, field_width=16, feature=8, head_width=32))
    cam = Camera.photo(400, 600, 700.0)
    with torch.no_grad():
        out = body_model(body_model.neutral_params())
    from humanfield.body.regressor import default_landmarks

    lm = default_landmarks(body_model)(out).float() + torch.tensor([0.0, 4.0, 0.0])
    uv, _ = cam.project(lm)
    mask = rasterize(out.vertices.float() + torch.tensor([0.0, 4.0, 0.0]), body_model.faces, cam, attributes=False).mask[0]
    obs = Observation2D(uv[0].numpy(), torch.ones(33).numpy(), list(BLAZEPOSE33_NAMES), mask.numpy().astype("float32"), None,
                        (0, 0, 400, 600), [(0, 0, 400, 600)], 0, (400, 600), "test")  # fmt: skip
    reg = Regressor(body_model, net, {}, phenotypes=(back, meta))
    (body,), _ = reg.predict([obs], [cam])
    xin, _ = reg.inputs([obs])
    with torch.no_grad():
        est = back(xin)[0]
        own = split_params(net(xin)["params"][0])["shape"][0].clamp(0, 1)
    gmw = torch.tensor([True, False, True, True, False, False])  # gender, muscle, weight: the network's; the rest the regressor's
    assert torch.allclose(body.shape[0], torch.where(gmw, est, own), atol=1e-6)
    inf = float("inf")
    assert torch.equal(reg.shape_std, torch.tensor([0.1, inf, 0.05, 0.07, inf, inf]))
    plain = Regressor(body_model, net, {})
    (body2,), _ = plain.predict([obs], [cam])
    assert plain.shape_std is None and torch.allclose(body2.shape[0], own, atol=1e-6)
    # A network trained on crops of another size is not used.
    save_phenotype_net(path, ph, {"rmse": [0.1] * 6, "input_size": 128})
    assert Regressor(body_model, net, {}, phenotypes=load_phenotype_net(path)).phenotypes is None
    with pytest.raises(ValueError, match="not a phenotype network"):
        load_phenotype_net(_not_phenotype_file(tmp_path))


def _not_phenotype_file(tmp_path):
    from safetensors.torch import save_file

    p = tmp_path / "other.safetensors"
    save_file({"w": torch.zeros(2)}, str(p), metadata={"format": "something/1"})
    return p
