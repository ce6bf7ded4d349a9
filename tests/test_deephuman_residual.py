"""Issue 36's vol2vol: the dressed person as the body plus clothing (it cannot erase a limb), the
visual-hull clamp, the 128 x 192 x 128 output, a tiny overfit; each against an independent
reference (analytic volumes, hand-built masks, exact distances)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from humanfield.models.deephuman import (
    SDF_CLAMP,
    DeepHuman,
    DeepHumanConfig,
    Vol2Vol,
    fill_rays,
    growth_removal,
    hull_columns,
    residual_logits,
    weighted_bce,
)

TINY = dict(features=(4, 8, 8, 16, 16), volume_channels=5, output="residual", mask_volume=True)


def _ball_volume(Z=32, Y=32, X=32, centre=(16.0, 16.0, 16.0), radius=9.0, voxel=0.01, axes=(1.0, 1.0, 1.0)):
    """A (1, 5, Z, Y, X) residual input of an analytic ellipsoid-ish ball (signed distance of a
    sphere in voxel units scaled by ``axes``), its signed distance (metres) and occupancy."""
    zz, yy, xx = torch.meshgrid(*[torch.arange(n, dtype=torch.float32) for n in (Z, Y, X)], indexing="ij")
    r = torch.sqrt(((zz - centre[0]) / axes[0]) ** 2 + ((yy - centre[1]) / axes[1]) ** 2 + ((xx - centre[2]) / axes[2]) ** 2)
    sdf = ((r - radius) * voxel).clamp(-SDF_CLAMP, SDF_CLAMP)
    occ = (sdf < 0).float()
    vol = torch.stack([occ, 0.5 * occ, 0.5 * occ, 0.5 * occ, sdf / SDF_CLAMP])[None]
    return vol, sdf, occ


def test_an_adversarial_residual_net_cannot_erase_the_bodys_core():
    """Whatever H outputs (untrained; random large weights; its last layer set to remove all it
    can and add nothing), every voxel deeper than the removal bound inside the body stays
    occupied, and nothing outside the (dilated) mask's columns is added. An untrained H is the
    body within a few millimetres."""
    cfg = DeepHumanConfig(**TINY, removal_bound=0.03)
    vol, sdf, occ = _ball_volume()
    img = torch.zeros(1, 4, 32, 32)
    img[0, 0, 4:28, 4:28] = 1.0  # the mask covers the ball's columns
    core = sdf < -cfg.removal_bound
    assert int(core.sum()) > 500
    torch.manual_seed(0)
    nets = {"untrained": Vol2Vol(cfg)}
    wild = Vol2Vol(cfg)
    with torch.no_grad():
        for p in wild.parameters():
            p.normal_(0.0, 3.0)
    nets["random large weights"] = wild
    eraser = Vol2Vol(cfg)
    with torch.no_grad():
        eraser.up[-1].bias.copy_(torch.tensor([-1e4, 1e4]))  # no growth, the most removal
    nets["eraser"] = eraser
    for name, net in nets.items():
        with torch.no_grad():
            p = torch.sigmoid(net(vol, img))[0, 0]
        assert bool((p[core] > 0.5).all()), name
    # The eraser does remove the body's outer shell (the bound is not a no-op) ...
    with torch.no_grad():
        p = torch.sigmoid(eraser(vol, img))[0, 0]
    shell = (sdf < 0) & (sdf > -cfg.removal_bound + 0.002)
    assert float((p[shell] < 0.5).float().mean()) > 0.99
    # ... and an untrained H gives back the body (surface moved by 2.4 - 1.4 = 1 mm).
    with torch.no_grad():
        p = torch.sigmoid(nets["untrained"](vol, img))[0, 0]
    far = sdf.abs() > 0.003
    assert bool(((p > 0.5) == (occ > 0.5))[far].all())


def test_growth_removal_and_the_residual_logits_against_their_formulas():
    cfg = DeepHumanConfig(**TINY)
    raw = torch.randn(2, 2, 4, 4, 4) * 4
    a, r = growth_removal(raw, cfg)
    assert torch.allclose(a, cfg.growth_scale * torch.log1p(torch.exp(raw[:, :1] - 3)), atol=1e-6)
    assert torch.allclose(r, cfg.removal_bound / (1 + torch.exp(-(raw[:, 1:] - 3))), atol=1e-7)
    sdf = torch.randn(2, 1, 4, 4, 4) * 0.05
    logits = residual_logits(sdf, a, r, 0.01, cfg.removal_bound)
    assert torch.allclose(logits, -(sdf + r - a) / 0.01, atol=1e-5)


def test_the_visual_hull_clamp_on_a_hand_built_volume_and_mask():
    """A hand-built case: a slab of body, a mask over some columns, and a network output that
    adds 5 cm everywhere. Inside the dilated mask's columns the growth stays; outside, nothing
    is added and only the body's outer bound goes."""
    Z, Y, X = 8, 6, 10
    sdf = torch.full((1, 1, Z, Y, X), 0.05)
    sdf[:, :, 2:6] = -0.05  # a slab 4 voxels deep: its middle lies 5 cm inside
    sdf[:, :, 3:5] = -0.06
    sdf[:, :, 2] = -0.01
    sdf[:, :, 5] = -0.01
    mask = torch.zeros(1, Y, X)
    mask[0, 2:4, 3:5] = 1.0
    hull = hull_columns(mask, 1)
    expect = torch.zeros(Y, X, dtype=torch.bool)
    expect[1:5, 2:6] = True  # the mask grown by one column (a 3 x 3 neighbourhood)
    assert torch.equal(hull[0], expect)
    growth = torch.full_like(sdf, 0.1)
    removal = torch.zeros_like(sdf)
    occ = residual_logits(sdf, growth, removal, 0.01, 0.03, hull) > 0
    for y in range(Y):
        for x in range(X):
            col = occ[0, 0, :, y, x]
            if expect[y, x]:
                assert bool(col.all())  # grown: every depth occupied
            else:  # outside: the core (5-6 cm inside) only; the 1 cm shell and the air removed
                assert col.tolist() == [False, False, False, True, True, False, False, False]


def test_every_ray_inside_the_mask_meets_the_surface():
    p = torch.zeros(1, 6, 3, 3)
    p[0, :, 0, 0] = torch.tensor([0.0, 0.1, 0.3, 0.25, 0.05, 0.0])  # hedged: below the level 0.4
    p[0, :, 1, 0] = torch.tensor([0.0, 0.0, 0.0, 0.0, 0.01, 0.3])  # hedged, its peak alone: a wall of 2
    p[0, :, 0, 1] = torch.tensor([0.0, 0.9, 0.9, 0.0, 0.0, 0.0])  # already meets it
    p[0, :, 1, 1] = torch.tensor([0.0, 0.0, 0.2, 0.0, 0.0, 0.0])  # hedged, but outside the mask
    inside = torch.zeros(1, 3, 3, dtype=torch.bool)
    inside[0, 0, :2] = True
    inside[0, 1, 0] = True
    out = fill_rays(p, inside, 0.4)
    assert out[0, :, 0, 0].tolist() == pytest.approx([0.0, 0.4, 0.4, 0.4, 0.05, 0.0])  # within 0.6 of its max, and 1 voxel either side
    assert out[0, :, 1, 0].tolist() == pytest.approx([0.0, 0.0, 0.0, 0.0, 0.4, 0.4])
    assert torch.equal(out[0, :, 0, 1], p[0, :, 0, 1]) and torch.equal(out[0, :, 1, 1], p[0, :, 1, 1])
    assert torch.equal(out[0, :, 0, 2], p[0, :, 0, 2])  # inside, empty everywhere: nothing to raise


def test_the_fine_grid_is_cell_centred_on_the_coarse_one():
    """A linear field sampled on the coarse grid and upsampled trilinearly equals the same
    field at the fine grid's voxel centres (away from the border, where interpolation clamps)."""
    from humanfield.models.deephuman_detail import fine_grid

    origin, voxel, shape = torch.tensor([0.1, -0.4, 2.0]), 0.02, (8, 12, 8)
    of, vf, sf = fine_grid(origin, voxel, shape, 2)
    assert sf == (16, 24, 16) and vf == pytest.approx(0.01)
    w = torch.tensor([0.3, -0.7, 1.1])

    def field(o, v, s):
        idx = torch.stack(torch.meshgrid(*[torch.arange(n, dtype=torch.float32) for n in s], indexing="ij"), -1)
        return (o + v * idx) @ w

    up = torch.nn.functional.interpolate(field(origin, voxel, shape)[None, None], scale_factor=2, mode="trilinear", align_corners=False)[0, 0]
    assert torch.allclose(up[1:-1, 1:-1, 1:-1], field(of, vf, sf)[1:-1, 1:-1, 1:-1], atol=1e-5)


def test_body_signed_distances_on_both_grids_against_the_exact_ones(posed_output):
    """The banded signed distance (exact near the surface, the clamp or the upsampled coarse
    field beyond) against MeshField's exact one at every voxel."""
    from humanfield.fields import MeshField
    from humanfield.models.deephuman_detail import body_sdf, fine_body_sdf, fine_grid, grid_around
    from humanfield.render.raster import parity_occupancy

    v = posed_output.vertices[0].float() + torch.tensor([0.0, 0.0, 3.0])
    f = posed_output.faces
    shape = (32, 64, 32)
    origin, voxel = grid_around(v, shape, 0.08)
    occ = parity_occupancy((v - origin) / voxel, f, shape)
    d = body_sdf(v, f, occ, origin, voxel, SDF_CLAMP)

    def exact(o, vx, s):
        idx = torch.stack(torch.meshgrid(*[torch.arange(n) for n in s], indexing="ij"), -1).reshape(-1, 3).float()
        return MeshField(v, f).query((o + vx * idx)[None], with_semantics=False).sdf[0].reshape(s)

    ref = exact(origin, voxel, shape).clamp(-SDF_CLAMP, SDF_CLAMP)
    agree = (ref < 0) == occ  # the winding sign and the parity agree (all but grazing voxels)
    assert float(agree.float().mean()) > 0.999
    assert float((d - ref).abs()[agree].max()) < 1e-5
    of, vf, sf = fine_grid(origin, voxel, shape, 2)
    occ_f = parity_occupancy((v - of) / vf, f, sf)
    df = fine_body_sdf(v, f, occ_f, d, of, vf, 2)
    ref_f = exact(of, vf, sf).clamp(-SDF_CLAMP, SDF_CLAMP)
    near = (ref_f.abs() < 2 * voxel) & ((ref_f < 0) == occ_f)
    assert float((df - ref_f).abs()[near].max()) < 1e-5
    assert bool(((df < 0) == occ_f).all())  # signed as the fine occupancy everywhere
    assert float((df - ref_f).abs().mean()) < 0.05 * vf


def test_the_running_sum_dilation_is_a_box_max_pool():
    """body_sdf's band: _dilate_axis along each axis in turn equals a (2n+1)^3 max-pool
    (torch's, the reference) on random sparse masks, at the grid's edges too."""
    from humanfield.models.deephuman_detail import _dilate_axis

    g = torch.Generator().manual_seed(3)
    for n, shape in ((1, (9, 7, 5)), (4, (20, 31, 12)), (7, (16, 40, 23))):
        m = torch.rand(shape, generator=g) > 0.98
        m[0, 0, 0] = m[-1, -1, -1] = True
        ref = torch.nn.functional.max_pool3d(m.float()[None, None], 2 * n + 1, 1, n)[0, 0] > 0.5
        out = m
        for axis in range(3):
            out = _dilate_axis(out, n, axis)
        assert torch.equal(out, ref)


def test_a_128x192x128_volume_round_trips_to_its_mesh():
    """An analytic ball's probability at 128 x 192 x 128 (the residual logits of its signed
    distance) -> DetailResult.mesh in the world frame: its vertices lie on the sphere."""
    from humanfield.geometry.camera import Camera
    from humanfield.models.deephuman_detail import DetailResult

    X, Y, Z = 128, 192, 128
    voxel = 0.01
    origin = torch.tensor([-0.635, -0.955, 2.365])  # the grid's centre at (0, 0, 3)
    idx = torch.stack(torch.meshgrid(*[torch.arange(n, dtype=torch.float32) for n in (X, Y, Z)], indexing="ij"), -1)
    pts = origin + voxel * idx
    centre, radius = torch.tensor([0.05, -0.1, 3.02]), 0.4
    sdf = (pts - centre).norm(dim=-1) - radius
    prob = torch.sigmoid(residual_logits(sdf, torch.zeros_like(sdf), torch.zeros_like(sdf), 0.01, 0.03)).numpy()
    cam = Camera.photo(256, 256, 300.0)
    res = DetailResult(prob, (sdf < 0).numpy(), origin.numpy(), voxel, cam, {}, 0.5)
    assert res.occupancy.shape == (128, 192, 128)
    mesh = res.mesh()
    world_centre = (centre - cam.t[0]) @ cam.R[0]
    r = (mesh.vertices.float() - world_centre).norm(dim=1)
    assert float((r - radius).abs().max()) < 0.1 * voxel
    assert mesh.vertices.shape[0] > 20000
    # The mesh comes from the box around the occupied voxels: the same vertices as marching
    # cubes on the whole padded grid (skimage directly, the reference).
    from skimage.measure import marching_cubes

    ref, _, _, _ = marching_cubes(np.pad(prob, 1), level=0.5, spacing=(voxel,) * 3, gradient_direction="ascent")
    ref_world = ((torch.from_numpy(ref.copy()).float() + origin - voxel) - cam.t[0].float()) @ cam.R[0].float()
    from scipy.spatial import cKDTree

    a, b = mesh.vertices.float().numpy(), ref_world.numpy()
    assert a.shape == b.shape
    assert cKDTree(b).query(a)[0].max() < 1e-5 and cKDTree(a).query(b)[0].max() < 1e-5


def test_a_tiny_residual_vol2vol_overfits_two_examples():
    """One body (a ball), two truths (grown 3 voxels on the left or on the right half, as the
    image's mask marks) and a body part that the truth lacks within the bound (removed): a tiny
    residual H learns both in 150 Adam steps (IoU 0.97-1.0 against the body's 0.46)."""
    torch.manual_seed(0)
    vol1, sdf, occ = _ball_volume(radius=8.0, voxel=0.01)
    zz, yy, xx = torch.meshgrid(*[torch.arange(32, dtype=torch.float32) for _ in range(3)], indexing="ij")
    r = torch.sqrt((zz - 16) ** 2 + (yy - 16) ** 2 + (xx - 16) ** 2)
    grown = r <= 11.0
    left = xx < 16
    truth = torch.stack([torch.where(left, grown, r <= 7.0), torch.where(~left, grown, r <= 7.0)])  # the other half: 1 voxel less
    vol = vol1.expand(2, -1, -1, -1, -1).clone()
    img = torch.zeros(2, 4, 32, 32)
    cols = (yy[0] - 16) ** 2 + (xx[0] - 16) ** 2 <= 11.5**2
    img[0, 0] = (cols & (left[0] | ((yy[0] - 16) ** 2 + (xx[0] - 16) ** 2 <= 7.5**2))).float()
    img[1, 0] = (cols & (~left[0] | ((yy[0] - 16) ** 2 + (xx[0] - 16) ** 2 <= 7.5**2))).float()
    net = Vol2Vol(DeepHumanConfig(**TINY, hull_dilation=0))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)  # (1e-2 diverges: 100 logits per metre of growth)
    for _ in range(150):
        loss = weighted_bce(net(vol, img)[:, 0], truth, 0.5)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        pred = net(vol, img)[:, 0] > 0
    iou = [float((pred[i] & truth[i]).sum() / (pred[i] | truth[i]).sum()) for i in range(2)]
    body_iou = [float(((occ > 0.5) & truth[i]).sum() / ((occ > 0.5) | truth[i]).sum()) for i in range(2)]
    assert min(iou) > 0.9 and min(iou) > max(body_iou) + 0.1, (iou, body_iou)


def test_a_residual_detailer_gives_the_body_at_128x192x128_and_keeps_it_whatever_the_net(body_model, posed_output):
    """An untrained residual checkpoint: the Detailer's output at twice the network's grid lies
    on the body; an eraser network keeps every body voxel deeper than the bound."""
    from humanfield.fields import MeshField
    from humanfield.fit.photo import photo_camera
    from humanfield.models.deephuman_data import Detailer, Vol2VolDataConfig
    from humanfield.render.raster import render_mesh

    v = posed_output.vertices[0] + torch.tensor([0.0, 3.0, 0.0])
    cam, _ = photo_camera((192, 256), fov=50.0)
    mask = render_mesh(v, posed_output.faces, cam).hit[0].numpy().astype(np.float32)
    net = DeepHuman(DeepHumanConfig(**TINY))
    det = Detailer(net, Vol2VolDataConfig(volume_shape=(64, 96, 64), body="fitted"), {"threshold": 0.5})
    res = det.predict(v, posed_output.faces, posed_output.semantics, cam, mask)
    assert res.probability.shape == (128, 192, 128)
    body = res.body.astype(bool)
    assert float((res.occupancy & body).sum() / body.sum()) > 0.99
    mesh = res.mesh()
    d = MeshField(v, posed_output.faces).query(mesh.vertices[None].float(), with_semantics=False).sdf[0].abs()
    assert float(d.mean()) < 0.6 * res.voxel
    with torch.no_grad():
        net.vol2vol.up[-1].bias.copy_(torch.tensor([-1e4, 1e4]))
    res = det.predict(v, posed_output.faces, posed_output.semantics, cam, mask)
    cam32 = cam.to(dtype=torch.float32)
    pc = cam32.world_to_camera(v[None].float())[0]
    X, Y, Z = res.probability.shape
    idx = torch.stack(torch.meshgrid(*[torch.arange(n) for n in (X, Y, Z)], indexing="ij"), -1).reshape(-1, 3).float()
    sd = MeshField(pc, posed_output.faces).query((torch.from_numpy(res.origin).float() + res.voxel * idx)[None], with_semantics=False).sdf[0]
    core = (sd < -0.031).reshape(X, Y, Z).numpy() & body
    assert core.sum() > 1000 and bool(res.occupancy[core].all())
    assert float((res.occupancy & body).sum() / body.sum()) < 0.8  # the eraser did erase the shell


def test_a_residual_config_needs_the_signed_distance_channel():
    with pytest.raises(ValueError, match="volume_channels=5"):
        DeepHumanConfig(output="residual")
    with pytest.raises(ValueError, match="output must be"):
        DeepHumanConfig(output="other")


def test_reconstruct_detail_full_with_a_residual_checkpoint_writes_every_file(tmp_path, body_model, capsys):
    """``reconstruct --detail full`` on the real example photo with an untrained residual
    checkpoint (so: the fitted body, H's output being a millimetre's growth): every file is
    written, occupancy.npz at 128 x 192 x 128, detailed.ply on the body; bad input exits 2 with
    one line and writes nothing."""
    import json
    import pathlib

    from humanfield.cli.main import main
    from humanfield.fields import MeshField
    from humanfield.io import load_mesh
    from humanfield.models.deephuman_data import Vol2VolDataConfig
    from humanfield.models.deephuman_train import Vol2VolRun, save_network

    ryota = pathlib.Path(__file__).resolve().parents[1] / "examples" / "ryota.png"
    run = Vol2VolRun(model=DeepHumanConfig(**TINY), data=Vol2VolDataConfig(volume_shape=(64, 96, 64), body="fitted"))
    ckpt = tmp_path / "residual.safetensors"
    save_network(ckpt, DeepHuman(run.model), {"run": json.dumps(run.to_dict()), "refiner_val": "{}", "threshold": 0.5})
    out = tmp_path / "out"
    assert main(["reconstruct", str(ryota), "--out", str(out), "--no-hands", "--detail", "full", "--detail-checkpoint", str(ckpt)]) == 0
    names = {p.name for p in out.iterdir()}
    assert {"body.ply", "dressed.ply", "detailed.ply", "occupancy.npz", "residual.safetensors", "report.json", "views.png"} <= names
    rep = json.loads((out / "report.json").read_text())
    assert rep["detail"]["grid"] == [128, 192, 128] and rep["detail"]["method"] == "full"
    with np.load(out / "occupancy.npz") as z:
        assert z["occupancy"].shape == (128, 192, 128)
        voxel = float(z["voxel_size"])
    body = load_mesh(out / "body.ply")
    mesh = load_mesh(out / "detailed.ply")
    d = MeshField(body.vertices[None].float(), body.faces).query(mesh.vertices[None].float(), with_semantics=False).sdf[0].abs()
    assert float(d.mean()) < 1.0 * voxel * 2  # on the body (the visible side moved by at most 1.5 voxels)
    assert rep["detail"]["occupied"] >= 0.99 * rep["detail"]["body_occupied"]
    capsys.readouterr()
    bad = tmp_path / "bad.png"
    bad.write_text("not an image")
    for argv, why in ((["reconstruct", str(bad), "--out", str(tmp_path / "o1"), "--detail", "full", "--detail-checkpoint", str(ckpt)], "bad.png"),
                      (["reconstruct", str(ryota), "--out", str(tmp_path / "o2"), "--detail", "full", "--detail-checkpoint", str(tmp_path / "no.safetensors")],
                       "no.safetensors")):  # fmt: skip
        assert main(argv) == 2
        assert not (tmp_path / "o1").exists() and not (tmp_path / "o2").exists()
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and why in err[0], err


def test_mirroring_an_example_flips_it_and_reflects_the_lateral_code():
    from humanfield.models.deephuman_train import mirror_inputs

    torch.manual_seed(0)
    vol = torch.zeros(1, 5, 4, 3, 6)
    vol[0, 0, 1, 1, 1] = 1.0  # one body voxel at x = 1, its lateral code 0.2
    vol[0, 1, 1, 1, 1] = 0.2
    vol[0, 4] = torch.randn(4, 3, 6)
    img = torch.zeros(1, 4, 3, 6)
    img[0, 0, 2, 0] = 1.0
    img[0, 1:4, 1, 1] = torch.tensor([0.2, 0.5, 0.7])
    truth = torch.zeros(1, 4, 3, 6, dtype=torch.bool)
    truth[0, 2, 1, 0] = True
    v, i, t = mirror_inputs(vol, img, truth)
    assert float(v[0, 0, 1, 1, 4]) == 1.0 and float(v[0, 1, 1, 1, 4]) == pytest.approx(0.8)  # x -> X - 1 - x, code -> 1 - code
    assert float(v[0, 1].sum()) == pytest.approx(0.8)  # codes stay zero off the body
    assert torch.equal(v[0, 4], vol[0, 4].flip(-1))
    assert float(i[0, 0, 2, 5]) == 1.0 and i[0, 1:4, 1, 4].tolist() == pytest.approx([0.8, 0.5, 0.7])
    assert bool(t[0, 2, 1, 5]) and int(t.sum()) == 1
    back = mirror_inputs(v, i, t)
    assert torch.allclose(back[0], vol) and torch.allclose(back[1], img) and torch.equal(back[2], truth)


def test_mask_jitter_grows_or_shrinks_the_mask_by_one_column():
    from humanfield.models.deephuman_train import jitter_mask

    img = torch.zeros(2, 4, 7, 7)
    img[:, 0, 2:5, 2:5] = 1.0
    img[:, 1] = 0.3
    out = jitter_mask(img, torch.tensor([True, False]))
    grown = torch.zeros(7, 7)
    grown[1:6, 1:6] = 1.0
    shrunk = torch.zeros(7, 7)
    shrunk[3, 3] = 1.0
    assert torch.equal(out[0, 0], grown) and torch.equal(out[1, 0], shrunk)
    assert torch.equal(out[:, 1:], img[:, 1:])


def _sphere_mask(cam, centre_c: torch.Tensor, radius: float) -> torch.Tensor:
    """(H, W) bool, the exact silhouette of a camera-frame sphere: pixels whose ray passes
    within ``radius`` of its centre."""
    _, d = cam.rays()
    d_c = d[0] @ cam.R[0].T  # camera-frame unit directions
    along = d_c @ centre_c
    dist2 = (centre_c @ centre_c) - along**2
    return (dist2 < radius**2).reshape(cam.height, cam.width)


def test_the_photo_hull_is_the_perspective_visual_hull_voxel_by_voxel():
    """photo_hull against a naive per-voxel projection through Camera.project (world frame),
    and on an analytic case: a sphere far off the optical axis, nearer than the grid's middle,
    whose every voxel lies in the hull of its own exact silhouette (dilated by one pixel) while
    the one-depth column hull at the grid's middle depth misses a good part of it."""
    from humanfield.geometry.camera import Camera
    from humanfield.models.deephuman_detail import columns_image, mask_pixels, photo_hull

    cam = Camera.photo(96, 128, 110.0).to(dtype=torch.float32)
    centre = torch.tensor([0.35, 0.55, 1.2])  # camera frame: right, down, 1.2 m ahead
    sphere = _sphere_mask(cam, centre, 0.12)
    assert 50 < int(sphere.sum()) < 4000
    origin, voxel, shape = torch.tensor([0.1, 0.3, 1.0]), 0.02, (24, 26, 40)
    hull = photo_hull(mask_pixels(sphere.float().numpy(), 1), cam, origin, voxel, shape)
    # Naive: every voxel centre to the world, projected by the camera, looked up one by one.
    idx = torch.stack(torch.meshgrid(*[torch.arange(n) for n in shape], indexing="ij"), -1).reshape(-1, 3).float()
    pc = origin + voxel * idx
    uv, z = cam.project(cam.camera_to_world(pc[None]))
    dil = mask_pixels(sphere.float().numpy(), 1)
    expect = torch.zeros(idx.shape[0], dtype=torch.bool)
    for i in range(idx.shape[0]):
        u, v = int(torch.round(uv[0, i, 0])), int(torch.round(uv[0, i, 1]))
        if z[0, i] > 0 and 0 <= u < cam.width and 0 <= v < cam.height:
            expect[i] = bool(dil[v, u])
    assert torch.equal(hull.reshape(-1), expect)
    inside = ((pc - centre).norm(dim=1) < 0.12).reshape(shape)
    assert int(inside.sum()) > 300 and bool(hull[inside].all())
    # The column hull at the grid's middle depth (1.39 m) puts the near sphere's columns elsewhere.
    cols = columns_image(sphere.float()[None], cam, origin, voxel, shape, depth=float(origin[2]) + voxel * (shape[2] - 1) / 2)[0] >= 0.5
    col_hull = cols.T[:, :, None].expand(shape)  # (X, Y) -> (X, Y, Z)
    assert float(col_hull[inside].float().mean()) < 0.8  # 0.70: it misses 30 % of the sphere


def test_every_camera_ray_through_the_mask_meets_the_surface():
    """fill_photo_rays on a hand-built volume: a faint blob (below the level) and a bright one.
    Afterwards every ray through a True pixel meets the level (checked by an independent
    trilinear sampler, scipy's map_coordinates, at twice the rule's steps), rays that already
    met it and voxels away from the faint blob are unchanged, and what was raised lies within
    a cell of the faint blob's peak along each filled ray."""
    from scipy.ndimage import map_coordinates

    from humanfield.geometry.camera import Camera
    from humanfield.models.deephuman_detail import fill_photo_rays

    cam = Camera.photo(40, 40, 60.0).to(dtype=torch.float32)
    origin, voxel, shape = torch.tensor([-0.3, -0.3, 0.7]), 0.02, (31, 31, 31)
    idx = torch.stack(torch.meshgrid(*[torch.arange(n) for n in shape], indexing="ij"), -1).float()
    pc = origin + voxel * idx
    faint = 0.2 * torch.exp(-((pc - torch.tensor([-0.1, 0.0, 1.0])).norm(dim=-1) / 0.05) ** 2)
    bright = 0.9 * torch.exp(-((pc - torch.tensor([0.12, 0.0, 1.0])).norm(dim=-1) / 0.05) ** 2)
    prob = faint + bright
    inside = torch.zeros(40, 40, dtype=torch.bool)
    inside[15:25, 8:32] = True  # across both blobs and the air around them

    def ray_samples(p, u, v, steps=200):
        z = np.linspace(0.7, 0.7 + voxel * 30, steps)
        pts = np.stack([(u - cam.cx[0].item()) / 60.0 * z, (v - cam.cy[0].item()) / 60.0 * z, z], 1)
        ijk = ((pts - origin.numpy()) / voxel).T
        return ijk, map_coordinates(p.numpy(), ijk, order=1, mode="constant", cval=0.0)

    def ray_max(p, u, v):
        return float(ray_samples(p, u, v)[1].max())

    def ray_peak(p, u, v):
        ijk, val = ray_samples(p, u, v)
        return torch.from_numpy(ijk[:, int(val.argmax())]).float()

    out, filled = fill_photo_rays(prob, cam, origin, voxel, inside, 0.3)
    met_before = {(v, u): ray_max(prob, u, v) >= 0.3 for v, u in inside.nonzero().tolist()}
    assert 0 < sum(not m for m in met_before.values()) == filled
    for (v, u), met in met_before.items():
        assert ray_max(out, u, v) >= 0.3 - 1e-6  # every ray through the mask meets the level now
    changed = out != prob
    assert bool(changed.any()) and torch.allclose(out[changed], torch.full_like(out[changed], 0.35))
    # The wall stands where each filled ray peaked (where the net hedged most): its peak, found
    # by the independent sampler, lies within about a cell of a raised voxel.
    raised = changed.nonzero().float()
    for (v, u), met in met_before.items():
        if not met:
            peak = ray_peak(prob, u, v)
            assert float((raised - peak).abs().amax(1).min()) <= 1.5
    # With a depth per pixel the wall spans the peak +- that many pixels' worth of metres.
    half = torch.full((40, 40), 3.0)  # pixels: at z = 1 m and f = 60 px, +- 5 cm = +- 2.5 voxels
    deep, filled_deep = fill_photo_rays(prob, cam, origin, voxel, inside, 0.3, half_depth_px=half)
    assert filled_deep == filled and int((deep != prob).sum()) > 3 * int(changed.sum())
    for (v, u), met in met_before.items():
        assert ray_max(deep, u, v) >= 0.3 - 1e-6
    v0, u0 = next(k for k, met in met_before.items() if not met)
    peak = ray_peak(prob, u0, v0)
    z_peak = float(origin[2]) + voxel * float(peak[2])
    h = 3.0 * z_peak / 60.0
    ijk, _ = ray_samples(prob, u0, v0)
    on_ray = np.abs(ijk[2] * voxel + float(origin[2]) - z_peak) <= h
    cells = np.floor(ijk[:, on_ray]).astype(int)
    assert bool((deep[cells[0], cells[1], cells[2]] >= 0.35 - 1e-6).all())  # the whole span is raised
    zr = (deep != prob)[int(round(float(peak[0]))), int(round(float(peak[1])))].nonzero()[:, 0].float()
    assert abs(float(zr.max() - zr.min()) * voxel - 2 * h) <= 2.5 * voxel  # about 2 h deep (cells, ray slant)
    # Rays outside the mask are left alone: with only the mask's top rows, the bottom rows'
    # rays that missed the level still miss it.
    top = inside.clone()
    top[20:] = False
    out_top, filled_top = fill_photo_rays(prob, cam, origin, voxel, top, 0.3)
    assert 0 < filled_top < filled
    for (v, u), met in met_before.items():
        if v >= 21 and not met:
            assert ray_max(out_top, u, v) < 0.3


def test_a_residual_detailer_fills_the_photo_mask_and_stays_inside_its_hull(body_model, posed_output):
    """An untrained residual H given a mask wider than the body (the body's silhouette dilated
    by 4 pixels, as clothes would be): the detailed surface's silhouette covers every pixel of
    the mask but its outermost pixel ring, and adds nothing outside the hull (the mask dilated
    by the margin), where only the body itself may show."""
    from humanfield.fit.photo import photo_camera
    from humanfield.models.deephuman_data import Detailer, Vol2VolDataConfig
    from humanfield.models.deephuman_detail import mask_pixels
    from humanfield.render.raster import render_mesh

    v = posed_output.vertices[0] + torch.tensor([0.0, 3.0, 0.0])
    cam, _ = photo_camera((192, 256), fov=50.0)
    body_hit = render_mesh(v, posed_output.faces, cam).hit[0]
    mask = mask_pixels(body_hit.numpy().astype(np.float32), 4).numpy().astype(np.float32)
    det = Detailer(DeepHuman(DeepHumanConfig(**TINY)), Vol2VolDataConfig(volume_shape=(64, 96, 64), body="fitted"), {"threshold": 0.5})
    res = det.predict(v, posed_output.faces, posed_output.semantics, cam, mask, hull_margin=0.01)
    assert res.rays_filled > 100  # the untrained H adds 2.4 mm: the 4-pixel ring is the ray rule's
    mesh = res.mesh()
    hit = render_mesh(mesh.vertices.float(), mesh.faces, cam).hit[0]
    eroded = mask_pixels(mask, -1)
    assert float((hit & eroded).sum() / eroded.sum()) > 0.995
    rows = np.flatnonzero(mask.any(1))
    hull = mask_pixels(mask, max(1, round(0.01 * (rows[-1] - rows[0] + 1))) + 1)
    assert int((hit & ~hull & ~body_hit).sum()) == 0
    # Unsmoothed, the filled cells are boxes: more of the surface faces along a grid axis.
    boxy = det.predict(v, posed_output.faces, posed_output.semantics, cam, mask, hull_margin=0.01, smooth_fill=False).mesh()

    def axis_aligned(m):
        fn = torch.nn.functional.normalize(torch.cross(m.vertices[m.faces[:, 1]] - m.vertices[m.faces[:, 0]],
                                                       m.vertices[m.faces[:, 2]] - m.vertices[m.faces[:, 0]], dim=1), dim=1)  # fmt: skip
        fc = fn @ cam.R[0].T.float()  # the grid's axes are the camera's
        return float((fc.abs().amax(1) > 0.996).float().mean())

    assert axis_aligned(mesh) < axis_aligned(boxy)
    # The one-depth column rule (as trained) leaves much of the ring uncovered or spills past it.
    cols = det.predict(v, posed_output.faces, posed_output.semantics, cam, mask, silhouette="columns").mesh()
    hit_c = render_mesh(cols.vertices.float(), cols.faces, cam).hit[0]
    iou = lambda a, b: float((a & b).sum() / (a | b).sum())  # noqa: E731
    assert iou(hit, torch.from_numpy(mask > 0.5)) > iou(hit_c, torch.from_numpy(mask > 0.5))


def test_part_bounds_keep_every_lower_leg_foot_and_head_voxel_against_an_eraser(body_model, posed_output):
    """part_removal_scale against a brute-force nearest-vertex part lookup, and the Detailer
    with an eraser H (it removes all it may and adds nothing): given the body's parts, every body
    voxel of the lower legs, feet and head stays occupied (the 1 cm bound lies inside the
    0.25 level's 1.1 cm), while without them the eraser thins those parts."""
    from humanfield.body.parts import PART_NAMES
    from humanfield.fit.photo import photo_camera
    from humanfield.models.deephuman_data import Detailer, Vol2VolDataConfig
    from humanfield.models.deephuman_detail import PART_BOUNDS, body_sdf, grid_around, part_removal_scale
    from humanfield.render.raster import parity_occupancy, render_mesh

    v = posed_output.vertices[0] + torch.tensor([0.0, 3.0, 0.0])
    cam, _ = photo_camera((192, 256), fov=50.0)
    cam32 = cam.to(dtype=torch.float32)
    pc = cam32.world_to_camera(v[None].float())[0]
    parts = body_model.part
    shape = (32, 48, 32)
    origin, voxel = grid_around(pc, shape, 0.08)
    occ = parity_occupancy((pc - origin) / voxel, posed_output.faces, shape)
    sdf = body_sdf(pc, posed_output.faces, occ, origin, voxel)
    scale = part_removal_scale(pc, posed_output.faces, parts, sdf, origin, voxel, PART_BOUNDS, 0.03)
    ramp = 2 * voxel  # outside, the cap ramps back to the full removal over two voxels
    shell = (sdf > -0.03) & (sdf < ramp)
    assert torch.equal(scale[~shell], torch.ones_like(scale[~shell]))
    pts = origin + voxel * shell.nonzero().float()
    nearest = parts[torch.cdist(pts, pc).argmin(1)]  # brute force: the nearest vertex's part
    limb = torch.tensor([PART_NAMES[int(k)] in PART_BOUNDS for k in nearest])
    cap = torch.where(limb, torch.tensor(1 / 3), torch.tensor(1.0))
    expect = cap + (1 - cap) * (sdf[shell] / ramp).clamp(0, 1)
    assert float((scale[shell] - expect).abs().lt(1e-5).float().mean()) > 0.95  # nearest vertex vs nearest triangle corner
    assert float(scale[shell & (sdf > 0) & (sdf < voxel)].min()) < 1.0  # the cap reaches outside the body
    with pytest.raises(ValueError, match="unknown body parts"):
        part_removal_scale(pc, posed_output.faces, parts, sdf, origin, voxel, {"tail": 0.01}, 0.03)

    mask = render_mesh(v, posed_output.faces, cam).hit[0].numpy().astype(np.float32)
    net = DeepHuman(DeepHumanConfig(**TINY))
    with torch.no_grad():
        net.vol2vol.up[-1].bias.copy_(torch.tensor([-1e4, 1e4]))
    det = Detailer(net, Vol2VolDataConfig(volume_shape=(64, 96, 64), body="fitted"), {"threshold": 0.25})
    kept = det.predict(v, posed_output.faces, posed_output.semantics, cam, mask, parts=parts)
    thin = det.predict(v, posed_output.faces, posed_output.semantics, cam, mask)
    from humanfield.fields import MeshField

    body = kept.body.astype(bool)
    idx = torch.from_numpy(np.argwhere(body))
    part = MeshField(pc, posed_output.faces, None, parts).query((torch.from_numpy(kept.origin).float() + kept.voxel * idx.float())[None], with_semantics=True).part[0]
    on_limb = torch.tensor([PART_NAMES[int(k)] in PART_BOUNDS for k in part]).numpy()
    limb_voxels = tuple(idx[on_limb].T.numpy())
    assert on_limb.sum() > 1000
    assert bool(kept.occupancy[limb_voxels].all())
    assert float(thin.occupancy[limb_voxels].mean()) < 0.9
    # At a higher surface level (the outline blend's 0.35: s = 0.62 cm, inside the 1 cm bound)
    # the bounds are capped below the level's s: still every voxel.
    kept35 = det.predict(v, posed_output.faces, posed_output.semantics, cam, mask, parts=parts, threshold=0.35)
    assert bool(kept35.occupancy[limb_voxels].all())


def test_an_eraser_leaves_the_bounded_parts_at_the_body_surface_not_its_voxels(body_model, posed_output, monkeypatch):
    """Where H removes all it may, the part bounds hold the lower legs, feet and head at the
    body: the surface there must be the body's own smooth surface (the level s = d + R - A
    crosses within a millimetre or two of d = 0, since the capped removal ramps continuously
    across it), not the staircase of the body's voxels. Measured as the output mesh's distance
    to the body mesh on those parts (MeshField's exact distance), against the cap applied
    inside only (the ramp shrunk to nothing, as before the sixth session), which leaves the
    surface where the voxel signs flip."""
    import functools

    import humanfield.models.deephuman_detail as dd
    from humanfield.body.parts import PART_NAMES
    from humanfield.fields import MeshField
    from humanfield.fit.photo import photo_camera
    from humanfield.models.deephuman_data import Detailer, Vol2VolDataConfig
    from humanfield.render.raster import render_mesh

    v = posed_output.vertices[0] + torch.tensor([0.0, 3.0, 0.0])
    faces = posed_output.faces
    cam, _ = photo_camera((192, 256), fov=50.0)
    mask = render_mesh(v, faces, cam).hit[0].numpy().astype(np.float32)
    net = DeepHuman(DeepHumanConfig(**TINY))
    with torch.no_grad():
        net.vol2vol.up[-1].bias.copy_(torch.tensor([-1e4, 1e4]))  # no growth, the full removal everywhere
    det = Detailer(net, Vol2VolDataConfig(volume_shape=(64, 96, 64), body="fitted"), {"threshold": 0.25})
    body = MeshField(v[None].float(), faces, None, body_model.part)

    def bounded_distance(res):
        m = res.mesh()
        q = body.query(m.vertices[None].float(), with_semantics=True)
        on = torch.tensor([PART_NAMES[int(k)] in dd.PART_BOUNDS for k in q.part[0]])
        assert int(on.sum()) > 500
        return float(q.sdf[0][on].abs().median()) / res.voxel, float(q.sdf[0][on].abs().quantile(0.9)) / res.voxel

    smooth = bounded_distance(det.predict(v, faces, posed_output.semantics, cam, mask, parts=body_model.part, threshold=0.35))
    monkeypatch.setattr(dd, "part_removal_scale", functools.partial(dd.part_removal_scale, ramp=1e-9))
    stairs = bounded_distance(det.predict(v, faces, posed_output.semantics, cam, mask, parts=body_model.part, threshold=0.35))
    print("median, 90th percentile (voxels): ramp", smooth, "inside only", stairs)
    assert smooth[0] < 0.06 and smooth[1] < 0.15
    assert stairs[0] > 2 * smooth[0] and stairs[1] > 2 * smooth[1]


def test_the_outline_blend_displaces_the_body_by_its_offsets(body_model, posed_output):
    """outline_residual against a brute-force nearest vertex (torch.cdist) with random offsets,
    the removal bounded; the Detailer with an untrained H and the outline's offsets at weight
    1 puts its surface at the offset from the body (a constant 3 cm: the median distance of
    the mesh to the body within half a voxel), and at weight 0 gives the network's output."""
    from humanfield.fields import MeshField
    from humanfield.fit.photo import photo_camera
    from humanfield.models.deephuman_data import Detailer, Vol2VolDataConfig
    from humanfield.models.deephuman_detail import body_sdf, grid_around, mask_pixels, outline_residual
    from humanfield.render.raster import parity_occupancy, render_mesh

    v = posed_output.vertices[0] + torch.tensor([0.0, 3.0, 0.0])
    f = posed_output.faces
    cam, _ = photo_camera((192, 256), fov=50.0)
    pc = cam.to(dtype=torch.float32).world_to_camera(v[None].float())[0]
    shape = (32, 48, 32)
    origin, voxel = grid_around(pc, shape, 0.08)
    occ = parity_occupancy((pc - origin) / voxel, f, shape)
    sdf = body_sdf(pc, f, occ, origin, voxel)
    off = (torch.rand(pc.shape[0], generator=torch.Generator().manual_seed(0)) - 0.5) * 0.12  # -6 .. 6 cm
    g, r = outline_residual(pc, off, origin, voxel, sdf, 0.03)
    assert g.shape == r.shape == (1, 1, 32, 48, 32)
    band = sdf.abs() < float(sdf.abs().max())
    idx = band.nonzero()[::7]
    ref = off[torch.cdist((origin + voxel * idx.float()).double(), pc.double()).argmin(1)]  # float64: float32's cdist flips near ties
    got_g, got_r = g[0, 0].permute(2, 1, 0)[tuple(idx.T)], r[0, 0].permute(2, 1, 0)[tuple(idx.T)]
    assert float(((got_g - got_r) - ref.clamp(-0.03, None)).abs().lt(1e-7).float().mean()) > 0.99  # ties aside
    assert float(got_r.max()) <= 0.03 and float(got_g.min()) >= 0.0
    assert float(g[0, 0].permute(2, 1, 0)[~band].abs().max()) == 0.0

    body_mask = render_mesh(v, f, cam).hit[0].numpy()
    mask = mask_pixels(body_mask.astype(np.float32), 4).numpy().astype(np.float32)  # wider than 3 cm (~3 px): the hull does not bind
    det = Detailer(DeepHuman(DeepHumanConfig(**TINY)), Vol2VolDataConfig(volume_shape=(64, 96, 64), body="fitted"), {"threshold": 0.5})
    const = np.full(pc.shape[0], 0.03)
    res = det.predict(v, f, posed_output.semantics, cam, mask, outline=const, outline_weight=1.0, threshold=0.5)
    d = MeshField(v, f).query(res.mesh().vertices[None].float(), with_semantics=False).sdf[0]
    assert abs(float(d.median()) - 0.03) < 0.5 * res.voxel
    plain = det.predict(v, f, posed_output.semantics, cam, mask)
    none = det.predict(v, f, posed_output.semantics, cam, mask, outline=const, outline_weight=0.0, threshold=0.5)
    assert np.array_equal(plain.probability, none.probability)


def _naive_components(occ: np.ndarray) -> list[set]:
    """26-connected pieces of a small bool volume by breadth-first search (the reference)."""
    seen, pieces = np.zeros_like(occ), []
    for start in map(tuple, np.argwhere(occ)):
        if seen[start]:
            continue
        piece, todo = set(), [start]
        seen[start] = True
        while todo:
            c = todo.pop()
            piece.add(c)
            for d in np.ndindex(3, 3, 3):
                n = tuple(int(a) + int(b) - 1 for a, b in zip(c, d))
                if all(0 <= n[i] < occ.shape[i] for i in range(3)) and occ[n] and not seen[n]:
                    seen[n] = True
                    todo.append(n)
        pieces.append(piece)
    return pieces


def test_floaters_off_the_body_are_dropped_and_nothing_joined_to_it_changes():
    from humanfield.models.deephuman_detail import drop_floaters

    g = torch.Generator().manual_seed(3)
    prob = torch.rand(14, 12, 10, generator=g) ** 12  # sparse speckle: small pieces above 0.5 (6 %)
    body = torch.zeros(14, 12, 10, dtype=torch.bool)
    body[3:9, 2:8, 3:7] = True
    prob[body] = 0.9  # the person
    prob[10:13, 9:12, 7:10] = 0.0
    prob[11, 10, 8] = 0.8  # a lone floater, and one touching the body only diagonally (kept)
    prob[9, 8, 7] = 0.7
    out, dropped = drop_floaters(prob, body, 0.5)
    occ = (prob >= 0.5).numpy()
    keep = np.zeros_like(occ)
    for piece in _naive_components(occ):
        if any(body.numpy()[c] for c in piece):
            for c in piece:
                keep[c] = True
    got = (out >= 0.5).numpy()
    assert np.array_equal(got, keep)
    assert dropped == int(occ.sum() - keep.sum()) > 0 and not got[11, 10, 8] and got[9, 8, 7]
    assert torch.equal(out[torch.from_numpy(keep)], prob[torch.from_numpy(keep)])  # what stays is untouched
    assert bool((out <= prob).all())
    # No piece on the body: the largest is kept.
    lone = torch.zeros(6, 6, 6)
    lone[0:2, 0:2, 0:2] = 0.9
    lone[4:6, 4:6, 3:6] = 0.9
    out, dropped = drop_floaters(lone, torch.zeros(6, 6, 6, dtype=torch.bool), 0.5)
    assert dropped == 8 and bool((out[4:6, 4:6, 3:6] >= 0.5).all()) and not bool((out[0:2, 0:2, 0:2] >= 0.5).any())


def test_rays_that_graze_the_level_get_the_least_raise():
    """fill_photo_rays with ``graze``: a ray whose peak lies within ``graze`` below the level is
    met by raising its peak cell's corners by what its sample lacks (the surface moves a
    fraction of a cell), not by a wall at threshold + 0.05; rays farther below keep the wall.
    Checked with an independent trilinear sampler (scipy's map_coordinates)."""
    from scipy.ndimage import map_coordinates

    from humanfield.geometry.camera import Camera
    from humanfield.models.deephuman_detail import fill_photo_rays

    cam = Camera.photo(40, 40, 60.0).to(dtype=torch.float32)
    origin, voxel, shape = torch.tensor([-0.3, -0.3, 0.7]), 0.02, (31, 31, 31)
    idx = torch.stack(torch.meshgrid(*[torch.arange(n) for n in shape], indexing="ij"), -1).float()
    pc = origin + voxel * idx
    near_blob = 0.27 * torch.exp(-((pc - torch.tensor([-0.1, 0.0, 1.0])).norm(dim=-1) / 0.06) ** 2)  # peaks just below 0.3
    faint = 0.1 * torch.exp(-((pc - torch.tensor([0.12, 0.0, 1.0])).norm(dim=-1) / 0.05) ** 2)  # far below
    prob = (near_blob + faint).contiguous()
    inside = torch.zeros(40, 40, dtype=torch.bool)
    inside[18:22, 10:30] = True

    def ray(p, u, v, steps=400):
        z = np.linspace(0.7, 0.7 + voxel * 30, steps)
        pts = np.stack([(u - cam.cx[0].item()) / 60.0 * z, (v - cam.cy[0].item()) / 60.0 * z, z], 1)
        return map_coordinates(p.numpy(), ((pts - origin.numpy()) / voxel).T, order=1, mode="constant", cval=0.0)

    before = {(v, u): float(ray(prob, u, v).max()) for v, u in inside.nonzero().tolist()}
    grazing = {k for k, m in before.items() if 0.3 - 0.1 <= m < 0.3}
    deep = {k for k, m in before.items() if 0 < m < 0.3 - 0.1}
    assert grazing and deep
    out, filled = fill_photo_rays(prob, cam, origin, voxel, inside, 0.3, graze=0.1)
    assert filled == len(grazing) + len(deep)
    for (v, u) in before:
        assert float(ray(out, u, v).max()) >= 0.3 - 1e-4  # every ray meets the level
    # Through the grazing pixels alone: no voxel goes up by more than the most any ray lacks
    # (0.3 + 0.05 - its peak <= 0.15), where a wall lifts cells to 0.35 (far more at the cell's
    # low corners); nothing goes down.
    only = torch.zeros_like(inside)
    for v, u in grazing:
        only[v, u] = True
    least, n_least = fill_photo_rays(prob, cam, origin, voxel, only, 0.3, graze=0.1)
    wall, n_wall = fill_photo_rays(prob, cam, origin, voxel, only, 0.3)
    lack = max(0.35 - before[k] for k in grazing)
    assert n_least == n_wall == len(grazing)
    # (The rule samples its rays at half-voxel steps, so its peaks read up to ~0.01 lower.)
    assert float((least - prob).max()) <= lack + 0.01 and float((least - prob).min()) >= 0.0
    assert float((wall - prob).max()) > lack + 0.05
    for (v, u) in grazing:
        assert float(ray(least, u, v).max()) >= 0.3 - 1e-4
    # The far-below rays still get their wall at 0.35.
    assert bool(((out - 0.35).abs() < 1e-6).any())
