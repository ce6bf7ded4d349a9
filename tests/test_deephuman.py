"""DeepHuman's networks and losses (humanfield.models.deephuman) against independent references."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from humanfield.models.deephuman import (
    DeepHuman,
    DeepHumanConfig,
    NormalRefiner,
    Vol2Vol,
    VolumetricFeatureTransform,
    front_depth_normals,
    normal_loss,
    occupancy_xyz,
    silhouette_losses,
    soft_projection,
    vft_reference,
    volume_tensor,
    weighted_bce,
)


def test_volume_tensor_puts_depth_first_and_rows_before_columns():
    X, Y, Z = 4, 6, 5
    occ = torch.zeros(X, Y, Z, dtype=torch.bool)
    occ[1, 2, 3] = True
    sem = torch.zeros(X, Y, Z, 3, dtype=torch.uint8)
    sem[1, 2, 3] = torch.tensor([255, 0, 51], dtype=torch.uint8)
    sem[0, 0, 0] = 255  # outside the body: dropped
    v = volume_tensor(occ, sem)
    assert v.shape == (4, Z, Y, X)
    assert v[0, 3, 2, 1] == 1 and v[0].sum() == 1
    assert torch.allclose(v[1:, 3, 2, 1], torch.tensor([1.0, 0.0, 0.2]))
    assert v[1:].sum() == pytest.approx(1.2)
    assert torch.equal(occupancy_xyz(v[0]).bool(), occ)
    assert volume_tensor(occ[None].expand(2, -1, -1, -1), sem[None].expand(2, -1, -1, -1, -1)).shape == (2, 4, Z, Y, X)


def test_weighted_bce_against_torchs_weighted_cross_entropy():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 3, 4, 5, generator=g) * 3
    y = torch.rand(2, 3, 4, 5, generator=g) > 0.7
    w = torch.where(y, 0.7, 0.3)
    ref = torch.nn.functional.binary_cross_entropy_with_logits(logits, y.float(), weight=w)
    assert float(weighted_bce(logits, y, 0.7)) == pytest.approx(float(ref), rel=1e-6)
    # Extreme logits stay finite.
    assert torch.isfinite(weighted_bce(torch.tensor([80.0, -80.0]), torch.tensor([0.0, 1.0])))


def test_soft_projection_is_the_max_of_a_binary_volume_and_a_product_otherwise():
    g = torch.Generator().manual_seed(1)
    b = (torch.rand(2, 7, 5, 6, generator=g) > 0.8).float()
    assert torch.allclose(soft_projection(b, 1), b.amax(1), atol=1e-5)
    p = torch.rand(2, 7, 5, 6, generator=g) * 0.9
    naive = torch.ones(2, 5, 6)
    for z in range(7):
        naive = naive * (1 - p[:, z])
    assert torch.allclose(soft_projection(p, 1), 1 - naive, atol=1e-6)


def test_silhouette_losses_vanish_for_a_confident_correct_volume():
    g = torch.Generator().manual_seed(2)
    y = torch.rand(1, 8, 6, 5, generator=g) > 0.6
    logits = torch.where(y, 30.0, -30.0)
    front, side = silhouette_losses(logits, y)
    assert float(front) < 1e-4 and float(side) < 1e-4
    empty_front, empty_side = silhouette_losses(torch.full_like(logits, -30.0), y)  # nothing predicted
    assert float(empty_front) > 5.0 and float(empty_side) > 5.0


def test_vft_equals_the_voxel_by_voxel_transformation():
    g = torch.Generator().manual_seed(3)
    vft = VolumetricFeatureTransform(5, 3)
    assert torch.equal(vft(torch.ones(1, 3, 2, 4, 4), torch.randn(1, 5, 4, 4)), torch.ones(1, 3, 2, 4, 4))  # starts as the identity
    with torch.no_grad():
        vft.affine.weight.normal_(generator=g)
        vft.affine.bias.normal_(generator=g)
    vol = torch.randn(2, 3, 4, 6, 5, generator=g)
    img = torch.randn(2, 5, 6, 5, generator=g)
    scale, shift = vft.affine(img).chunk(2, 1)
    assert torch.allclose(vft(vol, img), vft_reference(vol, scale, shift), atol=1e-6)


def test_a_feature_at_one_pixel_reaches_exactly_the_voxels_of_its_column():
    vft = VolumetricFeatureTransform(2, 3)
    with torch.no_grad():
        vft.affine.weight.zero_()
        vft.affine.weight[3:, 0, 0, 0] = 1.0  # the shift of every channel = feature 0
    img = torch.zeros(1, 2, 6, 5)
    img[0, 0, 4, 1] = 0.5
    vol = torch.randn(1, 3, 7, 6, 5, generator=torch.Generator().manual_seed(1))
    changed = (vft(vol, img) - vol).abs() > 0
    expected = torch.zeros_like(changed)
    expected[:, :, :, 4, 1] = True  # every channel, every depth, only pixel (row 4, column 1)
    assert torch.equal(changed, expected)


def test_front_depth_and_normals_of_a_voxelised_sphere():
    Z = Y = X = 48
    c = torch.tensor([24.0, 24.0, 24.0])  # (z, y, x) centre, voxels
    r = 15.0
    zz, yy, xx = torch.meshgrid(*[torch.arange(n, dtype=torch.float32) for n in (Z, Y, X)], indexing="ij")
    occ = (((zz - c[0]) ** 2 + (yy - c[1]) ** 2 + (xx - c[2]) ** 2) <= r * r).float()
    depth, cover, n = front_depth_normals(occ[None])
    dy, dx = yy[0] - c[1], xx[0] - c[2]
    rho2 = dy * dy + dx * dx
    inner = rho2 <= (0.7 * r) ** 2
    front = c[0] - torch.sqrt((r * r - rho2).clamp_min(0))  # the analytic front surface
    assert torch.equal(cover[0] > 0.5, (occ.amax(0) > 0))
    # The first occupied voxel's centre lies within one voxel behind the true surface.
    err = depth[0][inner] - front[inner]
    assert float(err.min()) >= -0.01 and float(err.max()) <= 1.0
    true_n = torch.stack([dx, dy, front - c[0]], 0) / r  # (x, y, z) of (p - c) / r
    cos = (n[0] * true_n).sum(0)[inner]
    assert float(cos.mean()) > 0.96 and float(cos.min()) > 0.9  # a binary staircase: about 13 degrees on average
    assert torch.all(n[0, 2][inner] < 0)  # facing the camera
    assert torch.all(n[0][:, ~(cover[0] >= 0.5)] == 0)


def test_normal_loss_counts_masked_pixels_only():
    a = torch.zeros(1, 3, 2, 2)
    b = torch.zeros(1, 3, 2, 2)
    b[0, :, 0, 0] = 1.0
    b[0, :, 1, 1] = 5.0  # outside the mask
    mask = torch.tensor([[[True, True], [False, False]]])
    assert float(normal_loss(a, b, mask)) == pytest.approx(3.0 / 6.0)


def test_vol2vol_shapes_and_clear_errors():
    cfg = DeepHumanConfig()
    net = Vol2Vol(cfg)
    vol = torch.zeros(1, 4, 32, 64, 32)
    img = torch.zeros(1, 4, 64, 32)
    assert net(vol, img).shape == (1, 1, 32, 64, 32)
    with pytest.raises(ValueError, match="multiples of 32"):
        net(torch.zeros(1, 4, 32, 48, 32), torch.zeros(1, 4, 48, 32))
    with pytest.raises(ValueError, match="matching the volume's columns"):
        net(vol, torch.zeros(1, 4, 32, 32))
    with pytest.raises(ValueError, match=r"\(B, 4, Z, Y, X\)"):
        net(torch.zeros(1, 3, 32, 64, 32), img)
    assert Vol2Vol(DeepHumanConfig(vft=False))(vol).shape == (1, 1, 32, 64, 32)


def test_an_untrained_refiner_returns_the_coarse_normals():
    g = torch.Generator().manual_seed(4)
    coarse = torch.nn.functional.normalize(torch.randn(1, 3, 32, 16, generator=g), dim=1)
    out = NormalRefiner()(torch.rand(1, 4, 32, 16, generator=g), coarse)
    assert torch.allclose(out, coarse, atol=1e-6)


def test_deephuman_forward_gives_occupancy_and_both_normal_maps():
    net = DeepHuman()
    out = net(torch.zeros(1, 4, 32, 64, 32), torch.zeros(1, 4, 64, 32), torch.zeros(1, 4, 128, 64))
    assert out["logits"].shape == (1, 32, 64, 32)
    assert out["coarse_normals"].shape == (1, 3, 64, 32)
    assert out["normals"].shape == (1, 3, 128, 64)


def test_vol2vol_learns_a_clothing_layer_on_two_examples():
    """The tiny overfit: one body (an ellipsoid) and two truths, the body grown by two voxels on
    the left or on the right half, as the image marks: only the image tells the two examples
    apart, so the fusion must carry it."""
    torch.manual_seed(0)
    Z, Y, X = 32, 32, 32
    zz, yy, xx = torch.meshgrid(*[torch.arange(n, dtype=torch.float32) for n in (Z, Y, X)], indexing="ij")

    def ellipsoid(a, b, c):
        return (((zz - 16) / a) ** 2 + ((yy - 16) / b) ** 2 + ((xx - 16) / c) ** 2) <= 1

    body = torch.stack([ellipsoid(6, 10, 5)] * 2)
    grown = torch.stack([ellipsoid(8, 12, 7)] * 2)
    side = xx[0] < 16  # the image's mark: clothes on the left half (example 0) or the right (1)
    truth = torch.stack([torch.where(side, grown[0], body[0]), torch.where(~side, grown[1], body[1])])
    vol = torch.stack([volume_tensor(occupancy_xyz(b.float()), None).expand(1, -1, -1, -1) for b in body])
    vol = torch.cat([vol, torch.zeros(2, 3, Z, Y, X)], 1)
    img = torch.zeros(2, 4, Y, X)
    img[0, 0] = side.float()
    img[1, 0] = (~side).float()
    net = Vol2Vol(DeepHumanConfig(features=(4, 8, 8, 16, 16)))  # a tiny one (without the fusion: IoU 0.66)
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    for _ in range(100):
        logits = net(vol, img)[:, 0]
        loss = weighted_bce(logits, truth, 0.5)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        pred = net(vol, img)[:, 0] > 0
    iou = [float((pred[i] & truth[i]).sum() / (pred[i] | truth[i]).sum()) for i in range(2)]
    body_iou = [float((body[i] & truth[i]).sum() / (body[i] | truth[i]).sum()) for i in range(2)]
    assert min(iou) > 0.9 and min(iou) > max(body_iou) + 0.05, (iou, body_iou)
    assert math.isfinite(float(loss.detach()))


# ---------------------------------------------------------------------- training data
def test_grid_around_holds_the_box_with_its_margin_in_cubic_voxels():
    from humanfield.models.deephuman_data import grid_around

    v = torch.tensor([[-0.3, -0.9, 2.0], [0.3, 0.8, 2.4]])
    origin, voxel = grid_around(v, (32, 64, 32), 0.1)
    far = origin + voxel * (torch.tensor([32.0, 64.0, 32.0]) - 1)
    pad = 0.1 * 1.7
    assert torch.all(origin <= v.amin(0) - pad + 1e-5) and torch.all(far >= v.amax(0) + pad - 1e-5)
    assert voxel == pytest.approx((1.7 + 2 * pad) / 63, rel=1e-5)  # the tallest side fits exactly
    assert torch.allclose(0.5 * (origin + far), v.mean(0), atol=1e-6)


def test_columns_image_samples_where_each_column_projects():
    from humanfield.geometry.camera import Camera
    from humanfield.models.deephuman_data import columns_image

    W, H = 64, 80
    cam = Camera(torch.tensor([70.0]), torch.tensor([75.0]), torch.tensor([31.5]), torch.tensor([40.0]), torch.eye(3)[None], torch.zeros(1, 3), W, H)
    vv, uu = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    image = torch.stack([uu, vv])  # each pixel holds its own coordinates
    origin, voxel, depth = torch.tensor([-0.4, -0.5, 2.0]), 0.025, 2.5
    shape = (32, 40, 32)
    col = columns_image(image, cam, origin, voxel, shape, depth)
    assert col.shape == (2, 40, 32)
    x = origin[0] + voxel * torch.arange(32.0)
    y = origin[1] + voxel * torch.arange(40.0)
    u = 70.0 * x / depth + 31.5
    v = 75.0 * y / depth + 40.0
    inside = ((u >= 0) & (u <= W - 1))[None, :] & ((v >= 0) & (v <= H - 1))[:, None]
    assert inside.float().mean() > 0.8
    assert torch.allclose(col[0][inside], u[None, :].expand(40, -1)[inside], atol=1e-3)
    assert torch.allclose(col[1][inside], v[:, None].expand(-1, 32)[inside], atol=1e-3)
    fine = columns_image(image, cam, origin, voxel, shape, depth, scale=2)
    assert fine.shape == (2, 80, 64)
    # The fine grid's sub-columns straddle each column's centre.
    assert torch.allclose(fine[0, 0, 0:2].mean(), col[0, 0, 0], atol=1e-3) or not bool(inside[0, 0])


def test_examples_put_the_body_inside_its_dressed_truth(body_model):
    from humanfield.data.engine import EngineConfig, TrainingDataEngine
    from humanfield.models.deephuman_data import Vol2VolDataConfig, examples_from_engine, network_inputs, pack, unpack

    cfg = Vol2VolDataConfig(volume_shape=(32, 64, 32), body="truth", width=96, height=128, batch=4, dressed=0.5)
    eng = TrainingDataEngine(body_model, EngineConfig(width=96, height=128, outputs=("mask", "vertices"), batch_size=4, split="test", dressed=0.5), seed=5)
    rows = examples_from_engine(body_model, eng, 0, cfg)
    assert {r["dressed"] for r in rows} == {True, False}
    for r in rows:
        vol, img, truth = network_inputs(r, cfg.volume_shape, body_model.faces, body_model.semantics)
        body = vol[0] > 0.5
        assert vol.shape == (4, 32, 64, 32) and img.shape == (4, 64, 32) and truth.shape == (32, 64, 32)  # (C, Z, Y, X)
        assert int(body.sum()) > 500
        if r["dressed"]:  # clothes lie outside the body: the truth holds it
            assert float((body & truth).sum() / body.sum()) > 0.99 and int(truth.sum()) > int(body.sum())
        else:
            assert torch.equal(body, truth)
        # The mask seen at the columns covers the body's front projection (perspective aside).
        proj = body.any(0)
        assert float(((img[0] > 0.5) & proj).sum() / proj.sum()) > 0.6
        assert torch.all(vol[1:][:, ~body] == 0)
        assert torch.equal(unpack(pack(truth), truth.shape), truth)


def test_a_tiny_refiner_run_starts_at_the_coarse_normals_learns_and_resumes(tmp_path, body_model):
    """R on a frozen, untrained (so: the body's) vol2vol: at step 0 its map is the coarse one
    (the same error with and without R), the fine examples' true normals face the camera where
    the mask is, training lowers the normal loss, a resumed run continues from its step, and
    the checkpoint keeps H's weights and is marked as refined."""
    import json

    from humanfield.models.deephuman_data import Detailer, Vol2VolDataConfig, load_examples, make_examples, refiner_inputs
    from humanfield.models.deephuman_train import RefinerTrainConfig, Vol2VolRun, load_network, save_network, train_refiner

    data = Vol2VolDataConfig(volume_shape=(32, 64, 32), width=96, height=128, batch=4)
    run = Vol2VolRun(model=DeepHumanConfig(features=(4, 8, 8, 16, 16), normal_features=(8, 8, 16, 16)), data=data)
    h = DeepHuman(run.model)
    ckpt = tmp_path / "h.safetensors"
    save_network(ckpt, h, {"run": json.dumps(run.to_dict()), "threshold": 0.5})
    paths = make_examples(body_model, tmp_path / "data", 4, "train", 2, data, fine=True)
    for e in load_examples(paths):
        img, n, m = refiner_inputs(e)
        assert img.shape == (4, 128, 64) and n.shape == (3, 128, 64) and int(m.sum()) > 300
        assert float((n[2][m] < 0).float().mean()) > 0.95  # visible surfaces face the camera (-z)
    cfg0 = RefinerTrainConfig(train_examples=4, val_examples=2, steps=0, batch=2)
    val0 = json.loads(load_network(train_refiner(body_model, ckpt, cfg0, tmp_path / "r0", tmp_path / "data"))[1]["refiner_val"])
    assert val0["refined_deg"] == pytest.approx(val0["coarse_deg"], abs=1e-3) and val0["pixels"] > 100
    cfg = RefinerTrainConfig(train_examples=4, val_examples=2, steps=60, batch=2, lr=2e-3, log_every=10, save_every=10)
    train_refiner(body_model, ckpt, cfg, tmp_path / "r", tmp_path / "data", max_seconds=0.0)  # stops at once: step 0 saved
    path = train_refiner(body_model, ckpt, cfg, tmp_path / "r", tmp_path / "data")
    net, meta = load_network(path)
    assert meta["refiner_steps"] == "60"
    log = [json.loads(x) for x in (tmp_path / "r" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [10, 20, 30, 40, 50, 60]
    assert log[-1]["normal"] < log[0]["normal"]
    for k, v in h.vol2vol.state_dict().items():
        assert torch.equal(net.vol2vol.state_dict()[k], v)  # H stays frozen
    assert Detailer.load(path).has_refiner and not Detailer.load(ckpt).has_refiner


def test_a_tiny_vol2vol_run_resumes_and_reports_against_the_floor(tmp_path, body_model):
    import json

    from humanfield.models.deephuman_data import Vol2VolDataConfig
    from humanfield.models.deephuman_train import Vol2VolRun, Vol2VolTrainConfig, load_network, train

    data = Vol2VolDataConfig(volume_shape=(32, 64, 32), width=96, height=128, batch=4)
    run = Vol2VolRun(model=DeepHumanConfig(features=(4, 8, 8, 16, 16)), data=data,
                     train=Vol2VolTrainConfig(train_examples=4, val_examples=2, steps=6, log_every=2, save_every=3))  # fmt: skip
    path = train(body_model, run, tmp_path / "run", tmp_path / "data", max_seconds=None)
    net, meta = load_network(path)
    assert meta["steps"] == "6"
    val = json.loads(meta["val"])
    assert 0.0 < val["body_iou_zshift"] <= 1.0 and 0.0 <= val["iou_zshift"] <= 1.0
    longer = Vol2VolRun(model=run.model, data=data, train=Vol2VolTrainConfig(train_examples=4, val_examples=2, steps=6, log_every=2, save_every=3, lr=1e-3))
    with pytest.raises(ValueError, match="another configuration"):
        train(body_model, longer, tmp_path / "run", tmp_path / "data")
    # Resuming a finished run keeps its step and weights.
    again = train(body_model, run, tmp_path / "run", tmp_path / "data")
    net2, meta2 = load_network(again)
    assert meta2["steps"] == "6"
    assert all(torch.equal(a, b) for a, b in zip(net.state_dict().values(), net2.state_dict().values()))
    steps = [json.loads(line)["step"] for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert steps == [2, 4, 6]


def test_an_untrained_detailer_gives_back_the_body_in_the_world_frame(body_model, posed_output, tmp_path):
    import numpy as np

    from humanfield.fields import MeshField
    from humanfield.fit.photo import photo_camera
    from humanfield.models.deephuman_data import Detailer, Vol2VolDataConfig
    from humanfield.render.raster import render_mesh

    v = posed_output.vertices[0] + torch.tensor([0.0, 3.0, 0.0])
    cam, _ = photo_camera((192, 256), fov=50.0)
    mask = render_mesh(v, posed_output.faces, cam).hit[0].numpy().astype(np.float32)
    det = Detailer(DeepHuman(DeepHumanConfig(features=(4, 8, 8, 16, 16))), Vol2VolDataConfig(volume_shape=(64, 96, 64)))
    res = det.predict(v, posed_output.faces, posed_output.semantics, cam, mask)
    assert res.probability.shape == (64, 96, 64)
    assert np.array_equal(res.occupancy, res.body)  # an untrained H is the body itself
    mesh = res.mesh()
    d = MeshField(v, posed_output.faces).query(mesh.vertices[None].float(), with_semantics=False).sdf[0].abs()
    assert float(d.max()) < 1.5 * res.voxel and float(d.mean()) < 0.6 * res.voxel
    tri = mesh.vertices.double()[mesh.faces]
    volume = float(torch.linalg.det(tri).sum() / 6)  # positive for outward-facing triangles
    assert volume > 0.04  # a body holds about 0.06-0.09 m^3
    res.save(tmp_path / "occupancy.npz")
    with np.load(tmp_path / "occupancy.npz") as z:
        assert z["occupancy"].dtype == np.uint8 and z["occupancy"].shape == (64, 96, 64) and "camera space" in str(z["axes"])


def test_reconstruct_with_vol2vol_writes_the_detailed_surface(tmp_path, body_model, capsys):
    """``reconstruct --detail vol2vol`` on the example photo, with an untrained (so: the body's)
    vol2vol checkpoint: detailed.ply lies on the fitted body, occupancy.npz has the grid; bad
    requests exit 2 with one line and write nothing."""
    import json
    import pathlib

    import numpy as np

    from humanfield.cli.main import main
    from humanfield.fields import MeshField
    from humanfield.fit.reconstruct import ReconstructConfig, reconstruct, write_outputs
    from humanfield.io import load_mesh
    from humanfield.models.deephuman_data import Vol2VolDataConfig
    from humanfield.models.deephuman_train import Vol2VolRun, save_network
    from humanfield.observe.photo import load_photo

    ryota = pathlib.Path(__file__).resolve().parents[1] / "examples" / "ryota.png"
    run = Vol2VolRun(model=DeepHumanConfig(features=(4, 8, 8, 16, 16)), data=Vol2VolDataConfig(volume_shape=(64, 96, 64)))
    ckpt = tmp_path / "v2v.safetensors"
    save_network(ckpt, DeepHuman(run.model), {"run": json.dumps(run.to_dict())})
    cfg = ReconstructConfig(hands=False, detail="vol2vol", detail_checkpoint=str(ckpt))
    rec = reconstruct(load_photo(ryota), body_model, config=cfg)
    names = write_outputs(rec, tmp_path / "out")
    assert {"detailed.ply", "occupancy.npz", "dressed.ply", "residual.safetensors"} <= set(names)
    # The reposable dressed surface is the residual layer fitted to vol2vol's surface.
    assert rec.report["dressed"]["source"] == "vol2vol"
    dd = MeshField(rec.detail_mesh.vertices[None].float(), rec.detail_mesh.faces).query(rec.dressed_mesh.vertices[None].float(), with_semantics=False).sdf[0]
    assert float(dd.abs().mean()) < 0.01
    mesh = load_mesh(tmp_path / "out" / "detailed.ply")
    d = MeshField.from_body(rec.output).query(mesh.vertices[None].float(), with_semantics=False).sdf[0].abs()
    assert float(d.mean()) < 0.6 * rec.detail.voxel  # in the world frame, on the body
    assert rec.report["detail"]["occupied"] == rec.report["detail"]["body_occupied"]
    with np.load(tmp_path / "out" / "occupancy.npz") as z:
        assert z["occupancy"].shape == (64, 96, 64)
    with pytest.raises(ValueError, match="trained normal refinement"):
        reconstruct(load_photo(ryota), body_model, config=ReconstructConfig(detail="full", detail_checkpoint=str(ckpt)))
    capsys.readouterr()
    for extra, why in ((["--detail", "full", "--detail-checkpoint", str(ckpt)], "no trained normal refinement"),
                       (["--detail", "vol2vol", "--detail-checkpoint", str(tmp_path / "none.safetensors")], "no vol2vol checkpoint")):  # fmt: skip
        assert main(["reconstruct", str(ryota), "--out", str(tmp_path / "o2"), *extra]) == 2
        assert not (tmp_path / "o2").exists()
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and why in err[0]
    # --detail full: the visible side moved to agree with the refinement's map (an untrained R:
    # the volume's own coarse normals, so the surface stays within a voxel of the body).
    full = tmp_path / "full.safetensors"
    save_network(full, DeepHuman(run.model), {"run": json.dumps(run.to_dict()), "refiner_val": "{}"})
    # --init fit: the same fit as rec above (the library default), so the bodies agree.
    assert main(["reconstruct", str(ryota), "--out", str(tmp_path / "o3"), "--no-hands", "--init", "fit", "--detail", "full", "--detail-checkpoint", str(full)]) == 0
    rep = json.loads((tmp_path / "o3" / "report.json").read_text())["detail"]
    assert rep["method"] == "full" and rep["normal_refinement"]["moved"] > 1000
    mesh = load_mesh(tmp_path / "o3" / "detailed.ply")
    d = MeshField.from_body(rec.output).query(mesh.vertices[None].float(), with_semantics=False).sdf[0].abs()
    assert float(d.mean()) < 1.0 * rec.detail.voxel


def test_mask_volume_hands_the_first_convolution_the_mask_along_every_depth():
    net = Vol2Vol(DeepHumanConfig(features=(4, 8, 8, 16, 16), mask_volume=True))
    seen = {}
    net.down[0].register_forward_pre_hook(lambda m, args: seen.setdefault("x", args[0]))
    g = torch.Generator().manual_seed(0)
    vol = torch.rand(1, 4, 32, 64, 32, generator=g)
    img = torch.rand(1, 4, 64, 32, generator=g)
    net(vol, img)
    x = seen["x"]
    assert x.shape == (1, 5, 32, 64, 32)
    assert torch.equal(x[:, :4], vol)
    for z in range(32):  # the mask channel, column by column, at every depth
        assert torch.equal(x[0, 4, z], img[0, 0])


def test_learning_rate_is_constant_or_a_cosine_to_its_final_value():
    from humanfield.models.deephuman_train import Vol2VolTrainConfig, learning_rate

    flat = Vol2VolTrainConfig(lr=1e-3, steps=100)
    assert learning_rate(flat, 0) == learning_rate(flat, 77) == 1e-3
    cos = Vol2VolTrainConfig(lr=1e-3, lr_final=1e-4, steps=100)
    assert learning_rate(cos, 0) == pytest.approx(1e-3)
    assert learning_rate(cos, 50) == pytest.approx(0.55e-3)  # halfway: the mean of the two
    assert learning_rate(cos, 100) == pytest.approx(1e-4) and learning_rate(cos, 500) == pytest.approx(1e-4)
    assert learning_rate(cos, 25) > learning_rate(cos, 50) > learning_rate(cos, 75)


def test_evaluate_chooses_the_probability_level_that_recovers_the_truth():
    """A stand-in network gives p = 0.22 inside a ball and 0.12 elsewhere; the truth is the ball.
    The levels in (0.12, 0.22] recover it exactly (IoU 1), 0.1 takes everything, 0.25 and above
    nothing: the first exact level, 0.15, must be chosen."""
    from humanfield.models.deephuman_train import evaluate

    Z, Y, X = 32, 32, 32
    zz, yy, xx = torch.meshgrid(*[torch.arange(n, dtype=torch.float32) for n in (Z, Y, X)], indexing="ij")
    ball = ((zz - 15.5) ** 2 + (yy - 15.5) ** 2 + (xx - 15.5) ** 2) < 8.0**2
    p = torch.where(ball, 0.22, 0.12)

    class Net:
        def eval(self):
            return self

        def vol2vol(self, vol, img):
            return torch.logit(p)[None, None]

    class Inputs:
        def __len__(self):
            return 2

        def batch(self, idx):
            body = torch.zeros(1, 4, Z, Y, X)
            body[0, 0] = ball.float()
            return body, torch.zeros(1, 4, Y, X), ball[None]

    out = evaluate(Net(), Inputs(), max_shift=2)
    assert out["threshold"] == 0.15 and out["iou_zshift"] == pytest.approx(1.0)
    # 0.1 takes the whole grid; shifted by the most allowed (2), it still holds the ball.
    assert out["iou_by_threshold"]["0.1"] == pytest.approx(float(ball.sum()) / ((Z - 2) * Y * X))
    assert out["iou_zshift_0.5"] == 0.0 and out["iou_by_threshold"]["0.25"] == 0.0
    assert out["body_iou_zshift"] == pytest.approx(1.0) and out["examples"] == 2


def test_detail_mesh_and_occupancy_follow_the_checkpoints_level_on_an_analytic_ball():
    """p = 1 - r / R falls linearly from the centre: the level-t surface is the sphere of radius
    (1 - t) R, and the occupancy holds the voxels inside it."""
    import numpy as np

    from humanfield.geometry.camera import Camera
    from humanfield.models.deephuman_data import DetailResult

    n, R, voxel = 48, 20.0, 0.01
    idx = np.stack(np.meshgrid(*[np.arange(n, dtype=np.float64)] * 3, indexing="ij"), -1)
    r = np.linalg.norm(idx - 23.5, axis=-1)
    prob = np.clip(1.0 - r / R, 0.0, 1.0).astype(np.float32)
    cam = Camera(torch.tensor([100.0]), torch.tensor([100.0]), torch.tensor([50.0]), torch.tensor([50.0]), torch.eye(3)[None], torch.zeros(1, 3), 100, 100)
    origin = np.array([-0.2, -0.3, 2.0], dtype=np.float32)
    for t in (0.5, 0.25):
        res = DetailResult(prob, prob > 0.5, origin, voxel, cam, {}, threshold=t)
        assert np.array_equal(res.occupancy, prob >= t)
        mesh = res.mesh()  # world = camera here (R = I, t = 0)
        centre = torch.from_numpy(origin).double() + 23.5 * voxel
        radius = (mesh.vertices.double() - centre).norm(dim=1)
        assert float(radius.mean()) == pytest.approx((1 - t) * R * voxel, rel=0.02)
        assert float((radius - (1 - t) * R * voxel).abs().max()) < 0.5 * voxel


def test_refining_a_voxelised_balls_visible_side_with_the_analytic_normals_brings_it_to_the_sphere():
    """The 0.5 surface of a binary ball is a staircase (about 21 degrees off the sphere's normals
    on its visible side); moved along depth to agree with the analytic normal map, its faces
    come within 12 degrees and its vertices nearer the sphere. Hidden vertices do not move."""
    import numpy as np
    from skimage.measure import marching_cubes

    from humanfield.models.deephuman import refine_visible_surface

    n, R, voxel = 48, 15.0, 0.01
    idx = np.stack(np.meshgrid(*[np.arange(n, dtype=np.float64)] * 3, indexing="ij"), -1)
    occ = np.linalg.norm(idx - 23.5, axis=-1) < R  # [x, y, z]
    origin = torch.tensor([-0.235, -0.235, 2.0])
    v, f, _, _ = marching_cubes(np.pad(occ.astype(np.float32), 1), 0.5, spacing=(voxel,) * 3, gradient_direction="ascent")
    v = torch.from_numpy(v.copy()).float() + origin - voxel
    f = torch.from_numpy(f.astype(np.int64))
    S = 2  # the map at twice the columns, at the sub-column centres
    g = (torch.arange(n * S, dtype=torch.float32) + 0.5) / S - 0.5 - 23.5
    dy, dx = torch.meshgrid(g, g, indexing="ij")
    h2 = R**2 - dx**2 - dy**2
    normals = torch.stack([dx, dy, -h2.clamp_min(0).sqrt()], 0) / R * (h2 > 0)  # the front hemisphere's
    front = torch.from_numpy(np.where(occ.any(2), occ.argmax(2), n).T.copy())  # (Y, X)
    out, info = refine_visible_surface(v, f, normals, origin, voxel, front)
    assert info["normal_deg_before"] > 18 and info["normal_deg_after"] < 12
    moved = (out - v).abs().sum(1) > 0
    assert torch.equal(out[:, :2], v[:, :2]) and not bool(moved[v[:, 2] > origin[2] + 23.5 * voxel].any())  # only depth, only the front
    centre = origin + 23.5 * voxel
    err = lambda p: ((p.double() - centre).norm(dim=1) - R * voxel).abs()[moved].mean()  # noqa: E731
    assert float(err(out)) < 0.75 * float(err(v))
    assert float((out - v)[:, 2].abs().max()) <= 1.5 * voxel + 1e-6


def test_the_visible_moves_closed_form_gradient_is_autograds():
    """visible_move_loss's loss and gradient against autograd through the same objective written
    plainly (face normals by cross products, the smoothness and anchor terms), in float64, on a
    random patch of a sphere with random moves, targets and edges."""
    from humanfield.models.deephuman import visible_move_loss

    g = torch.Generator().manual_seed(5)
    U, F = 40, 60
    v = torch.randn(U, 3, generator=g, dtype=torch.float64) * 0.1 + torch.tensor([0.0, 0.0, 2.0], dtype=torch.float64)
    faces = torch.stack([torch.randperm(U, generator=g)[:3] for _ in range(F)])
    target = torch.nn.functional.normalize(torch.randn(F, 3, generator=g, dtype=torch.float64), dim=1)
    edges = torch.cat([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    dz = (torch.randn(U, generator=g, dtype=torch.float64) * 0.7).requires_grad_(True)
    voxel, m, ws, wa, na = 0.01, 1.5, 0.2, 0.05, 55

    z = m * torch.tanh(dz / m)
    p = v + torch.stack([torch.zeros_like(z), torch.zeros_like(z), z * voxel], 1)
    t = p[faces]
    n = torch.nn.functional.normalize(torch.linalg.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), dim=1)
    ref = (1 - (n * target).sum(1)).mean() + ws * ((z[edges[:, 0]] - z[edges[:, 1]]) ** 2).mean() + wa * (z**2).sum() / na
    ref.backward()
    with torch.no_grad():
        loss, grad = visible_move_loss(dz, v, faces, target, edges, voxel, m, ws, wa, na)
    assert abs(float(loss - ref.detach())) < 1e-12
    assert torch.allclose(grad, dz.grad, rtol=1e-9, atol=1e-12)


def test_the_shipped_checkpoint_dresses_held_out_bodies_better_than_the_body_itself(body_model):
    """The shipped vol2vol against the engine's exact truth, on 4 fresh held-out dressed people
    (the "test" mocap subjects, seed 11: neither the validation's seed 1 nor the benchmark's 7).
    Its provenance must describe the file that ships."""
    import json

    from humanfield.data.engine import EngineConfig, TrainingDataEngine
    from humanfield.fit.reconstruct import default_detail_checkpoint
    from humanfield.metrics import iou_zshift
    from humanfield.models.deephuman_data import Detailer, examples_from_engine, unpack

    path = default_detail_checkpoint()
    prov = json.loads(path.with_suffix(".json").read_text())
    assert prov["bytes"] == path.stat().st_size <= 20e6
    det = Detailer.load(path)
    assert det.has_refiner == prov["has_refiner"]
    cfg = dataclasses.replace(det.data, dressed=1.0)  # the body estimates of the kind it was trained on (fitted: the photo fit's)
    outputs = ("mask", "vertices") + (("keypoints",) if cfg.body == "fitted" else ())
    eng = TrainingDataEngine(body_model, EngineConfig(width=cfg.width, height=cfg.height, outputs=outputs, batch_size=4,
                                                      split="test", dressed=1.0, perturb=0.0), seed=11)  # fmt: skip
    body_iou, pred_iou = [], []
    for ex in examples_from_engine(body_model, eng, 0, cfg, extras=True):
        truth = unpack(ex["truth"], cfg.volume_shape)
        # On the example's own grid (a residual H's default output is twice as fine).
        res = det.predict(ex["estimate"], body_model.faces, body_model.semantics, ex["camera"], ex["mask"], scale=1, parts=body_model.part)
        body_iou.append(float(iou_zshift(torch.from_numpy(res.body.astype(bool)), truth)[0]))
        pred_iou.append(float(iou_zshift(torch.from_numpy(res.probability > res.threshold), truth)[0]))
    assert len(pred_iou) == 4
    assert np.mean(pred_iou) >= np.mean(body_iou) + 0.05, (pred_iou, body_iou)


def test_fitted_examples_are_the_photo_fit_of_each_render_and_the_truth_sits_at_its_depth(body_model):
    """``body="fitted"``: the estimate is the photo pipeline's fit of the render's mask and
    detector-like keypoints, so it projects onto the person (the mask, the true keypoints), it
    is not the true body, and the truth is scaled about the camera centre to the fit's depth:
    its projection is the render's, its mean depth the fit's."""
    from humanfield.data.engine import EngineConfig, TrainingDataEngine
    from humanfield.models.deephuman_data import Vol2VolDataConfig, examples_from_engine, unpack
    from humanfield.render.raster import rasterize

    cfg = Vol2VolDataConfig(volume_shape=(32, 64, 32), body="fitted", width=96, height=128, batch=2, dressed=1.0)
    eng = TrainingDataEngine(body_model, EngineConfig(width=96, height=128, outputs=("mask", "vertices", "keypoints"), batch_size=2, split="test",
                                                      dressed=1.0, detector_noise="none"), seed=3)  # fmt: skip
    batch = eng.batch(0)
    rows = examples_from_engine(body_model, eng, 0, cfg, extras=True)
    for b, r in enumerate(rows):
        cam = r["camera"]
        hit = rasterize(r["estimate"][None].float(), body_model.faces, cam).mask[0]
        mask = torch.from_numpy(r["mask"]) > 0.5
        assert float((hit & mask).sum() / (hit | mask).sum()) > 0.6  # the body fills the dressed person's outline
        uv_fit = cam.project(r["estimate"][None].float())[0][0]
        uv_true = cam.project(batch["vertices"][b : b + 1].float())[0][0]
        size = float(uv_true[:, 1].max() - uv_true[:, 1].min())
        assert float((uv_fit - uv_true).norm(dim=-1).median()) < 0.1 * size  # a fit of this person (same topology)
        assert float((uv_fit - uv_true).norm(dim=-1).median()) > 1e-3 * size  # and not the true body
        tv = cam.world_to_camera(r["truth_vertices"][None].float())[0]
        ev = cam.world_to_camera(r["estimate"][None].float())[0]
        assert float(tv[:, 2].mean()) == pytest.approx(float(ev[:, 2].mean()), rel=1e-4)
        assert torch.allclose(cam.project(r["truth_vertices"][None].float())[0][0], uv_true, atol=0.02)
        body, truth = unpack(r["body"], cfg.volume_shape), unpack(r["truth"], cfg.volume_shape)
        assert float((body & truth).sum() / body.sum()) > 0.7  # most of the fitted body lies in the dressed truth


def test_two_data_workers_write_the_same_shards_as_one(tmp_path, body_model):
    from humanfield.models.deephuman_data import Vol2VolDataConfig, make_examples

    cfg = Vol2VolDataConfig(volume_shape=(32, 64, 32), width=96, height=128, batch=2)
    one = make_examples(body_model, tmp_path / "one", 4, "train", 4, cfg, shard=2)
    two = make_examples(body_model, tmp_path / "two", 4, "train", 4, cfg, shard=2, workers=2)
    assert [p.name for p in one] == [p.name for p in two] and len(one) == 2
    for a, b in zip(one, two):
        with np.load(a) as za, np.load(b) as zb:
            assert za.files == zb.files
            for k in za.files:
                assert np.array_equal(za[k], zb[k]), k


def test_a_fine_tune_starts_from_its_init_and_mixes_in_the_other_data(tmp_path, body_model):
    import json

    from humanfield.models.deephuman_data import Vol2VolDataConfig
    from humanfield.models.deephuman_train import Vol2VolRun, Vol2VolTrainConfig, load_network, save_network, train

    model_cfg = DeepHumanConfig(features=(4, 8, 8, 16, 16))
    data = Vol2VolDataConfig(volume_shape=(32, 64, 32), width=96, height=128, batch=4, body="truth")
    mix = dataclasses.replace(data, body="perturbed")
    torch.manual_seed(5)
    start = DeepHuman(model_cfg)
    init = tmp_path / "init.safetensors"
    save_network(init, start, {"run": json.dumps(Vol2VolRun(model=model_cfg, data=data).to_dict())})
    tc = Vol2VolTrainConfig(train_examples=4, val_examples=2, steps=0, init=str(init), mix_examples=4, mix_share=0.5)
    run = Vol2VolRun(model=model_cfg, data=data, train=tc, mix=mix)
    assert Vol2VolRun.from_dict(run.to_dict()) == run
    net, _ = load_network(train(body_model, run, tmp_path / "r0", tmp_path / "data"))
    for k, v in start.vol2vol.state_dict().items():  # no step taken: the init's weights
        assert torch.equal(net.vol2vol.state_dict()[k], v), k
    run2 = dataclasses.replace(run, train=dataclasses.replace(tc, steps=3))
    net2, meta = load_network(train(body_model, run2, tmp_path / "r1", tmp_path / "data"))
    assert meta["steps"] == "3" and any(not torch.equal(net2.vol2vol.state_dict()[k], v) for k, v in start.vol2vol.state_dict().items())
    with pytest.raises(ValueError, match="mix"):
        train(body_model, dataclasses.replace(run, mix=None), tmp_path / "r2", tmp_path / "data")
    other = tmp_path / "other.safetensors"
    save_network(other, DeepHuman(DeepHumanConfig(features=(4, 8, 8, 16, 32))), {})
    with pytest.raises(ValueError, match="network configuration"):
        train(body_model, dataclasses.replace(run, train=dataclasses.replace(tc, init=str(other))), tmp_path / "r3", tmp_path / "data")


def test_a_refiner_fine_tune_starts_from_the_init_r_on_the_chosen_examples(tmp_path, body_model):
    import json

    from humanfield.models.deephuman_data import Vol2VolDataConfig
    from humanfield.models.deephuman_train import RefinerTrainConfig, Vol2VolRun, load_network, save_network, train_refiner

    model_cfg = DeepHumanConfig(features=(4, 8, 8, 16, 16), normal_features=(8, 8, 16, 16))
    data = Vol2VolDataConfig(volume_shape=(32, 64, 32), width=96, height=128, batch=4, body="fitted")
    run = Vol2VolRun(model=model_cfg, data=data, mix=dataclasses.replace(data, body="perturbed"))
    h = tmp_path / "h.safetensors"
    save_network(h, DeepHuman(model_cfg), {"run": json.dumps(run.to_dict()), "threshold": 0.5})
    torch.manual_seed(3)
    donor = DeepHuman(model_cfg)
    for p in donor.refiner.parameters():  # a refiner that is not the zero-initialised identity
        torch.nn.init.normal_(p, std=0.05)
    init = tmp_path / "r.safetensors"
    save_network(init, donor, {"run": json.dumps(run.to_dict())})
    cfg = RefinerTrainConfig(train_examples=2, val_examples=1, steps=0, init=str(init), body="perturbed")
    net, _ = load_network(train_refiner(body_model, h, cfg, tmp_path / "r0", tmp_path / "data"))
    for k, v in donor.refiner.state_dict().items():
        assert torch.equal(net.refiner.state_dict()[k], v), k
    assert all("perturbed" in p.name and "fine" in p.name for p in (tmp_path / "data").iterdir())  # not the costly fitted kind
