"""DeepHuman's image cue: the photo's colours as vol2vol's extra input channels (the engine's
garment shading, their normalisation, the warm start from a checkpoint without them, the
Detailer's demand for the photo), each against an independent reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from humanfield.models.deephuman import DeepHuman, DeepHumanConfig
from humanfield.models.deephuman_detail import Detailer, Vol2VolDataConfig, photo_colours

TINY = dict(features=(4, 8, 8, 16, 16), volume_channels=5, output="residual", mask_volume=True)


def test_photo_colours_are_masked_and_exposure_free():
    """A person of two flat colours over a bright background: outside the mask zero; inside,
    the colours over twice the person's mean Rec. 601 luminance (computed by hand, at most 1), the same
    for the photo at half the exposure."""
    rgb = np.full((6, 5, 3), 250, np.uint8)
    mask = np.zeros((6, 5), np.float32)
    mask[1:5, 1:4] = 1.0
    rgb[1:3, 1:4] = (200, 100, 50)
    rgb[3:5, 1:4] = (40, 80, 120)
    lum_a = (0.299 * 200 + 0.587 * 100 + 0.114 * 50) / 255
    lum_b = (0.299 * 40 + 0.587 * 80 + 0.114 * 120) / 255
    mean = 0.5 * (lum_a + lum_b)
    out = photo_colours(rgb, mask)
    assert out.shape == (3, 6, 5)
    assert float(out[:, mask == 0].abs().max()) == 0.0
    np.testing.assert_allclose(out[:, 1, 2].numpy(), np.minimum(np.array([200, 100, 50]) / 255 * 0.5 / mean, 1.0), rtol=1e-5)
    np.testing.assert_allclose(out[:, 4, 1].numpy(), np.array([40, 80, 120]) / 255 * 0.5 / mean, rtol=1e-5)
    half = photo_colours((rgb // 2).astype(np.uint8), mask)
    assert float((half - out).abs().max()) < 0.02  # (uint8 rounding of the halved photo)
    with pytest.raises(ValueError, match="mask"):
        photo_colours(rgb[:5], mask)


def test_the_garment_shading_colours_skin_and_clothes_apart_and_changes_no_other_output(body_model):
    """The engine's garment shading: the mask, keypoints and surface are those of the engine
    without it (the image draws its randomness last); a dressed person's pixels are Lambert
    shading of two albedos (skin, cloth) and their blends where they meet: the chromaticities
    lie on the segment between two colours; a naked person's are the skin tone's alone."""
    from humanfield.data.engine import EngineConfig, TrainingDataEngine

    common = dict(width=64, height=96, batch_size=4, split="test", dressed=0.5, perturb=0.0)
    plain = TrainingDataEngine(body_model, EngineConfig(outputs=("mask", "keypoints", "vertices"), **common), seed=3).batch(0)
    eng = TrainingDataEngine(body_model, EngineConfig(outputs=("mask", "keypoints", "vertices", "image"), shading="garments", image_noise=0.0,
                                                  **common), seed=3)
    shaded = eng.batch(0)
    for k in ("mask", "keypoints", "vertices"):
        assert torch.equal(plain[k], shaded[k]), k
    img = shaded["image"].float()
    assert shaded["dressed"].any() and (~shaded["dressed"]).any()
    apart = []
    for b in range(4):
        px = img[b][shaded["mask"][b]]  # (N, 3)
        bright = px[px.sum(1) > 100]  # lit enough for uint8 rounding to shift the chromaticity by < 0.01
        chroma = bright / bright.sum(1, keepdim=True)
        # distinct chromaticities, clustered: a naked person one, a dressed one two (or one if
        # cloth and skin happen to match)
        if not bool(shaded["dressed"][b]):
            spread = float((chroma - chroma.median(0).values).norm(dim=1).quantile(0.9))
            assert spread < 0.01, (b, spread)
        else:  # two clusters (2-means from the two most distant chromaticities' ends)
            c = torch.stack([chroma[0], chroma[(chroma - chroma[0]).norm(dim=1).argmax()]])
            for _ in range(10):
                near = torch.cdist(chroma, c).argmin(1)
                c = torch.stack([chroma[near == k].mean(0) if (near == k).any() else c[k] for k in range(2)])
            # where skin meets cloth the albedos blend: every pixel lies near the segment between
            # the two (and far from it were a third colour drawn)
            d = c[1] - c[0]
            t = ((chroma - c[0]) @ d / d.dot(d).clamp_min(1e-9)).clamp(0, 1)
            spread = float((chroma - c[0] - t[:, None] * d).norm(dim=1).quantile(0.9))
            assert spread < 0.01, (b, spread)
            apart.append(float(d.norm()))
        outside = img[b][~shaded["mask"][b]]
        assert float((outside - outside[0]).abs().max()) == 0.0  # a flat background
    assert max(apart) > 0.05  # the clothes are not the skin's colour


def test_a_net_warm_started_with_colour_channels_is_the_net_it_came_from():
    """``init_state``: a vol2vol with three more image channels, started from one without them,
    gives the same output bit for bit whatever the colours (their weights start at zero); the
    next gradient step does reach them."""
    from humanfield.models.deephuman_train import init_state

    torch.manual_seed(0)
    old = DeepHuman(DeepHumanConfig(**TINY))
    with torch.no_grad():  # a trained-looking last layer, so the output depends on the image
        for p in old.vol2vol.parameters():
            p.add_(0.05 * torch.randn_like(p))
    new = DeepHuman(DeepHumanConfig(**TINY, image_channels=7, refiner_channels=4))
    new.vol2vol.load_state_dict(init_state(old, new))
    vol = torch.rand(1, 5, 32, 32, 32)
    img = torch.rand(1, 4, 32, 32)
    rgb = torch.rand(1, 3, 32, 32)
    a = old.vol2vol.raw(vol, img)
    b = new.vol2vol.raw(vol, torch.cat([img, rgb], 1))
    assert torch.equal(a, b)
    b.square().mean().backward()
    assert float(new.vol2vol.image.convs[0].weight.grad[:, 4:].abs().sum()) > 0
    with pytest.raises(ValueError, match="configuration differs"):
        init_state(old, DeepHuman(DeepHumanConfig(**{**TINY, "features": (4, 8, 8, 16, 32)}, image_channels=7)))


def test_a_detailer_that_reads_colours_needs_the_photo_and_uses_it(body_model, posed_output):
    """A colour checkpoint refuses a call without the photo, with a message naming it; given the
    photo, its output depends on the colours (a net whose first image layer reads only them)
    and its refinement reads only the first four channels."""
    from humanfield.fit.photo import photo_camera
    from humanfield.render.raster import render_mesh

    v = posed_output.vertices[0] + torch.tensor([0.0, 3.0, 0.0])
    cam, _ = photo_camera((96, 128), fov=50.0)
    mask = render_mesh(v, posed_output.faces, cam).hit[0].numpy().astype(np.float32)
    torch.manual_seed(0)
    net = DeepHuman(DeepHumanConfig(**TINY, image_channels=7, refiner_channels=4))
    with torch.no_grad():
        for p in net.vol2vol.parameters():
            p.add_(0.2 * torch.randn_like(p))
        net.vol2vol.image.convs[0].weight[:, :4] = 0  # the image encoder sees the colours only
    assert net.refiner.down[0].weight.shape[1] == 4 + 3
    det = Detailer(net, Vol2VolDataConfig(volume_shape=(64, 96, 64), body="fitted", rgb=True), {"threshold": 0.5, "refiner_val": "{}"})
    with pytest.raises(ValueError, match="image="):
        det.predict(v, posed_output.faces, posed_output.semantics, cam, mask)
    grey = np.full((128, 96, 3), 128, np.uint8)
    red = grey.copy()
    red[..., 0], red[..., 1:] = 230, 40
    a = det.predict(v, posed_output.faces, posed_output.semantics, cam, mask, image=grey, refine=True)
    b = det.predict(v, posed_output.faces, posed_output.semantics, cam, mask, image=red, refine=True)
    assert a.probability.shape == (128, 192, 128)
    assert float(np.abs(a.probability - b.probability).max()) > 1e-3


def test_a_refinement_warm_started_with_colour_channels_is_the_one_it_came_from():
    """``refiner_init_state``: an R that reads the colours too, started from one that does not,
    refines any coarse map exactly as that one does whatever the colours; its gradient reaches
    the new channels' weights; a narrower R cannot start from a wider one."""
    from humanfield.models.deephuman_train import refiner_init_state

    torch.manual_seed(1)
    old = DeepHuman(DeepHumanConfig(**TINY))
    with torch.no_grad():
        for p in old.refiner.parameters():
            p.add_(0.1 * torch.randn_like(p))
    new = DeepHuman(DeepHumanConfig(**TINY, image_channels=7))
    assert new.refiner.channels == 7 and old.refiner.channels == 4
    new.refiner.load_state_dict(refiner_init_state(old, new))
    img = torch.rand(2, 4, 32, 48)
    coarse = torch.nn.functional.normalize(torch.randn(2, 3, 32, 48), dim=1)
    a = old.refiner(img, coarse)
    b = new.refiner(torch.cat([img, torch.rand(2, 3, 32, 48)], 1), coarse)
    torch.testing.assert_close(a, b, rtol=0, atol=1e-6)
    (b * torch.randn_like(b)).sum().backward()
    assert float(new.refiner.down[0].weight.grad[:, 4:7].abs().sum()) > 0
    assert float(new.refiner.out.weight.grad.abs().sum()) > 0
    with pytest.raises(ValueError, match="reads 7 image channels"):
        refiner_init_state(new, old)


def test_reconstruct_hands_a_colour_checkpoint_the_photo(tmp_path, monkeypatch):
    """``reconstruct --detail full`` on the real example photo with a checkpoint whose H and R
    read the colours: the Detailer gets the photo itself (the colours it saw are the photo's,
    masked, at the mask's size) and every file is written."""
    import json
    import pathlib

    from humanfield.cli.main import main
    from humanfield.models.deephuman_train import Vol2VolRun, save_network
    from humanfield.observe.photo import load_photo

    ryota = pathlib.Path(__file__).resolve().parents[1] / "examples" / "ryota.png"
    run = Vol2VolRun(model=DeepHumanConfig(**TINY, image_channels=7), data=Vol2VolDataConfig(volume_shape=(64, 96, 64), body="fitted", rgb=True))
    ckpt = tmp_path / "colours.safetensors"
    save_network(ckpt, DeepHuman(run.model), {"run": json.dumps(run.to_dict()), "refiner_val": "{}", "threshold": 0.5})
    seen = []
    predict = Detailer.predict

    def spy(self, *a, **k):
        seen.append(k.get("image"))
        return predict(self, *a, **k)

    monkeypatch.setattr(Detailer, "predict", spy)
    out = tmp_path / "out"
    assert main(["reconstruct", str(ryota), "--out", str(out), "--no-hands", "--detail", "full", "--detail-checkpoint", str(ckpt)]) == 0
    assert {"detailed.ply", "occupancy.npz", "dressed.ply", "report.json"} <= {p.name for p in out.iterdir()}
    assert len(seen) == 1 and np.array_equal(seen[0], load_photo(ryota).rgb)
