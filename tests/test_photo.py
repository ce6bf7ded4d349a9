"""Photo pipeline: image loading, the mediapipe detector wrapper, the photo camera, the
landmark regressor, the semantic volume, the dressed outline, fits on real photos and on
renders with known truth, and the reconstruct command."""

import json
import math
import pathlib

import numpy as np
import pytest
import torch
from PIL import Image

from humanfield.body import BodyParams, sample_bodies
from humanfield.body.sampler import SamplerConfig
from humanfield.fields import MeshField
from humanfield.geometry.camera import Camera

ROOT = pathlib.Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data" / "photos"
RYOTA = ROOT / "examples" / "ryota.png"


def _hand_mask(path=DATA / "ryota_mask.png") -> np.ndarray:
    m = np.asarray(Image.open(path))
    return (m[..., 0] if m.ndim == 3 else m) > 127


@pytest.fixture(scope="module")
def detector():
    from humanfield.observe.photo import MediapipeDetector

    return MediapipeDetector()


@pytest.fixture(scope="module")
def ryota_rec(body_model, detector):
    from humanfield.fit.reconstruct import reconstruct
    from humanfield.observe.photo import load_photo

    return reconstruct(load_photo(RYOTA), body_model, detector)


# ------------------------------------------------------------------------------ loading
def test_load_photo_modes_orientation_and_size_limits(tmp_path):
    from humanfield.observe.photo import load_photo

    rgb = np.zeros((40, 60, 3), np.uint8)
    rgb[:10, :20] = (255, 0, 0)  # a red block in the top-left corner
    # EXIF orientation 6 (rotate 90 degrees clockwise to display): the loaded image is 60 x 40
    # and the red block moves to the top-right corner.
    im = Image.fromarray(rgb)
    exif = Image.Exif()
    exif[0x0112] = 6
    im.save(tmp_path / "rot.jpg", exif=exif, quality=95)
    p = load_photo(tmp_path / "rot.jpg")
    assert (p.height, p.width) == (60, 40)
    assert p.rgb[2, -3, 0] > 200 and p.rgb[2, 2, 0] < 60
    # RGBA is composited onto black; greyscale and 16-bit become 8-bit RGB.
    rgba = np.zeros((30, 30, 4), np.uint8)
    rgba[..., :3] = 200
    rgba[:, :15, 3] = 255
    Image.fromarray(rgba).save(tmp_path / "a.png")
    p = load_photo(tmp_path / "a.png")
    assert p.source_mode == "RGBA" and p.rgb[0, 0].tolist() == [200, 200, 200] and p.rgb[0, 29].tolist() == [0, 0, 0]
    g16 = (np.arange(30 * 30).reshape(30, 30) * 70).astype(np.uint16)
    Image.fromarray(g16).save(tmp_path / "g16.png")
    p = load_photo(tmp_path / "g16.png")
    assert p.rgb.dtype == np.uint8 and p.rgb.shape == (30, 30, 3)
    assert abs(int(p.rgb[-1, -1, 0]) - round(int(g16[-1, -1]) / 65535 * 255)) <= 1
    Image.fromarray(np.full((30, 30), 77, np.uint8)).save(tmp_path / "g.png")
    assert load_photo(tmp_path / "g.png").rgb[5, 5].tolist() == [77, 77, 77]
    Image.fromarray(np.zeros((10, 200, 3), np.uint8)).save(tmp_path / "tiny.png")
    with pytest.raises(ValueError, match="at least 16"):
        load_photo(tmp_path / "tiny.png")
    (tmp_path / "bad.png").write_bytes(b"not an image")
    with pytest.raises(ValueError, match="not a readable image"):
        load_photo(tmp_path / "bad.png")


def test_exif_focal_length_gives_the_camera(tmp_path):
    from humanfield.fit.photo import photo_camera
    from humanfield.observe.photo import load_photo

    im = Image.fromarray(np.zeros((240, 360, 3), np.uint8))
    exif = Image.Exif()
    exif.get_ifd(0x8769)[0xA405] = 50  # 50 mm equivalent on a 36 x 24 frame
    im.save(tmp_path / "f.jpg", exif=exif)
    p = load_photo(tmp_path / "f.jpg")
    assert p.focal_35mm == 50
    cam, source = photo_camera(p)
    # 50 mm over 36 mm of width: f = 50 / 36 * 360 px (the aspect ratio matches the frame's).
    assert source == "exif" and abs(float(cam.fx[0]) - 500.0) < 1e-3
    cam, source = photo_camera(p, fov=90.0)
    assert source == "--fov" and abs(float(cam.fx[0]) - 180.0) < 1e-3  # 90 deg across 360 px
    cam, source = photo_camera((512, 256))
    assert source.startswith("default") and abs(float(cam.fx[0]) - 256 / math.tan(math.radians(27.5))) < 1e-3
    assert abs(float(cam.cx[0]) - 255.5) < 1e-9 and abs(float(cam.cy[0]) - 127.5) < 1e-9


# ------------------------------------------------------------------------------ detection
def test_detector_on_a_real_photo_matches_the_hand_mask_at_any_scale(detector):
    from humanfield.observe.photo import Photo, load_photo, observe_photo

    photo = load_photo(RYOTA)
    obs = observe_photo(photo, detector)
    gt = _hand_mask()
    m = obs.mask >= 0.5
    assert (m & gt).sum() / (m | gt).sum() > 0.95
    assert obs.keypoints.shape == (33, 2) and obs.confidence.min() >= 0
    # The nose lies inside the hand-made mask's head, the ankles at its bottom.
    nose = obs.keypoints[0].round().astype(int)
    assert gt[nose[1], nose[0]]
    assert obs.keypoints[27:29, 1].min() > 0.85 * np.nonzero(gt.any(1))[0].max()
    # Large (downscaled for detection) and tiny (upscaled) versions give the same keypoints
    # in their own pixels.
    big = np.asarray(Image.fromarray(photo.rgb).resize((2048, 2048), Image.BICUBIC))
    small = np.asarray(Image.fromarray(photo.rgb).resize((128, 128), Image.LANCZOS))
    ob = observe_photo(Photo(big), detector)
    os_ = observe_photo(Photo(small), detector)
    ok = obs.confidence > 0.8
    assert np.abs((ob.keypoints[ok] + 0.5) / 4 - 0.5 - obs.keypoints[ok]).mean() < 2.0
    assert np.abs((os_.keypoints[ok] + 0.5) * 4 - 0.5 - obs.keypoints[ok]).mean() < 6.0
    assert ob.mask.shape == (2048, 2048) and os_.mask.shape == (128, 128)


def test_detector_keypoints_against_hand_labels(detector):
    from humanfield.body.keypoints import COCO17_NAMES, BLAZEPOSE33_NAMES
    from humanfield.observe.photo import load_photo, observe_photo

    coco = json.loads((DATA / "test_coco.json").read_text())
    ann = next(a for a in coco["annotations"] if a["image_id"] == 785)
    obs = observe_photo(load_photo(DATA / "000000000785.jpg"), detector)
    x, y, w, h = ann["bbox"]
    size = max(w, h)
    errs = []
    for i, name in enumerate(COCO17_NAMES):
        u, v, vis = ann["keypoints"][3 * i : 3 * i + 3]
        if vis == 2:
            errs.append(np.hypot(*(obs.keypoints[BLAZEPOSE33_NAMES.index(name)] - (u, v))) / size)
    assert len(errs) >= 12 and np.mean(np.array(errs) < 0.1) >= 0.9


def test_photos_detected_on_threads_equal_a_serial_run(detector):
    from humanfield.observe.photo import MediapipeDetector, NoPersonError, Photo, load_photo, observe_photo, observe_photos

    photos = [load_photo(RYOTA), load_photo(DATA / "coco1.png"), Photo(np.full((160, 120, 3), 90, np.uint8)), load_photo(DATA / "random.jpg")]
    made = []

    def make():
        made.append(MediapipeDetector())
        return made[-1]

    out = observe_photos(photos, make, workers=2)
    assert len(made) == 2  # one detector per thread, not one per photo
    assert isinstance(out[2], NoPersonError)
    for photo, o in zip(photos, out):
        if isinstance(o, NoPersonError):
            continue
        ref = observe_photo(photo, detector)
        assert np.array_equal(o.keypoints, ref.keypoints) and np.array_equal(o.mask, ref.mask)
        assert o.people == ref.people


def test_the_mirrored_pass_on_a_second_thread_equals_the_serial_detector():
    # The parallel mirrored pass (the default) against the same detector run serially: the
    # same landmarks, confidences and masks, people and all.
    from humanfield.observe.photo import MediapipeDetector, load_photo, observe_photo

    par, ser = MediapipeDetector(), MediapipeDetector(parallel=False)
    for photo in (load_photo(RYOTA), load_photo(DATA / "random.jpg")):
        a, b = observe_photo(photo, par), observe_photo(photo, ser)
        assert np.array_equal(a.keypoints, b.keypoints) and np.array_equal(a.confidence, b.confidence)
        assert np.array_equal(a.mask, b.mask) and a.people == b.people
    assert par._mirror is not None and ser._mirror is None
    par.close()
    assert par._mirror is None and par._pool is None


def test_several_people_largest_or_by_box_and_nobody(tmp_path, detector):
    from humanfield.observe.photo import NoPersonError, Photo, load_photo, observe_photo

    photo = load_photo(DATA / "random.jpg")
    obs = observe_photo(photo, detector)
    assert len(obs.people) == 2 and obs.chosen_by == "largest"
    areas = [(b[2] - b[0]) * (b[3] - b[1]) for b in obs.people]
    assert obs.chosen == int(np.argmax(areas))
    other = obs.people[1 - obs.chosen]
    picked = observe_photo(photo, detector, bbox=other)
    c = picked.keypoints[picked.confidence > 0.5].mean(0)
    assert other[0] <= c[0] <= other[2] and other[1] <= c[1] <= other[3] and picked.chosen_by == "bbox"
    with pytest.raises(NoPersonError):
        observe_photo(Photo(np.full((256, 256, 3), 128, np.uint8)), detector)
    with pytest.raises(ValueError, match="u1 > u0"):
        observe_photo(photo, detector, bbox=(10, 10, 5, 50))


# ------------------------------------------------------------------------------ geometry
def test_level_camera_keeps_every_projection(body_model):
    from humanfield.fit.photo import level_camera, photo_camera
    from humanfield.geometry.rotations import rotvec_to_rotmat

    p = sample_bodies(body_model, 1, seed=4)
    p = BodyParams(torch.tensor([[0.35, -0.1, 0.7]]), p.body_pose, torch.tensor([[0.1, 3.0, 0.2]]), p.shape)
    cam, _ = photo_camera((400, 300))
    q, c2, tilt = level_camera(body_model, p, cam)
    with torch.no_grad():
        a, za = cam.project(body_model(p).vertices)
        b, zb = c2.project(body_model(q).vertices)
    assert 15 < tilt < 25
    assert float((a - b).abs().max()) < 1e-3 and float((za - zb).abs().max()) < 1e-5
    assert torch.allclose(rotvec_to_rotmat(q.global_orient.double())[0][:, 2], torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), atol=1e-6)


def test_semantic_volume_against_winding_numbers(posed_output):
    from humanfield.extract.volume import semantic_volume
    from humanfield.fit.photo import photo_camera

    v = posed_output.vertices[0] + torch.tensor([0.2, 3.0, -0.1])
    cam, _ = photo_camera((320, 480))
    vol = semantic_volume(v, posed_output.faces, posed_output.semantics, cam, shape=(32, 48, 32))
    assert vol.occupancy.shape == (32, 48, 32) and vol.semantics.shape == (32, 48, 32, 3)
    centres = torch.from_numpy(vol.centres().reshape(-1, 3)).float()
    world = (centres - cam.t[0]) @ cam.R[0]
    ref = MeshField(v, posed_output.faces, posed_output.semantics, sign="winding")(world[None])
    inside = (ref.sdf[0] < 0).numpy()
    occ = vol.occupancy.reshape(-1)
    assert inside.sum() > 200 and (inside == occ).mean() > 0.999
    both = inside & occ
    sem = vol.semantics.reshape(-1, 3)
    assert np.abs(sem[both] - ref.semantics[0].numpy()[both]).max() < 1e-3
    assert np.abs(sem[~occ]).max() == 0
    # The grid is placed in camera space and holds the whole body.
    pc = cam.world_to_camera(v[None])[0].numpy()
    lo, hi = vol.origin, vol.origin + vol.voxel_size * (np.array(vol.occupancy.shape) - 1)
    assert (pc.min(0) >= lo).all() and (pc.max(0) <= hi).all()


def test_outline_offsets_recover_a_known_widening(body_model, posed_output):
    from scipy.ndimage import binary_dilation

    from humanfield.fit.dressed import outline_offsets
    from humanfield.fit.photo import photo_camera
    from humanfield.render import render

    v = posed_output.vertices[0] + torch.tensor([0.0, 3.0, 0.0])
    cam, _ = photo_camera((512, 512))
    hit = render(MeshField(v, posed_output.faces), cam, with_semantics=False).hit[0].numpy()
    k = 6
    mask = binary_dilation(hit, iterations=k)  # the mask 6 px wider than the body everywhere
    off, contour = outline_offsets(v, posed_output.faces, body_model.rest_vertices, posed_output.part, cam, mask.astype(np.float32))
    z = cam.world_to_camera(v[None])[0, :, 2].numpy()
    expect = k * z / float(cam.fx[0])
    assert contour.sum() > 500
    # Chamfer-metric dilation is ~k px (k sqrt(2) on diagonals); within 40 % on most contours.
    ratio = off[contour] / expect[contour]
    assert 0.8 < np.median(ratio) < 1.4
    assert np.all(off >= -0.0100001) and np.median(off[~contour]) > 0.5 * np.median(expect)
    # The caller's field of the same body (reconstruct shares one) gives the same offsets.
    shared, _ = outline_offsets(v, posed_output.faces, body_model.rest_vertices, posed_output.part, cam, mask.astype(np.float32),
                                field=MeshField(v[None], posed_output.faces))  # fmt: skip
    np.testing.assert_array_equal(shared, off)


def test_reconstruct_loads_the_regressor_once_per_checkpoint_file(tmp_path):
    import os

    from humanfield.fit.reconstruct import _regressor

    loads = []

    class Counting:
        @classmethod
        def load(cls, model, path, phenotypes=None):
            loads.append((path, phenotypes))
            return object()

    ckpt = tmp_path / "net.safetensors"
    ckpt.write_bytes(b"one")
    model, other = object(), object()
    first = _regressor(Counting, model, str(ckpt))
    assert _regressor(Counting, model, str(ckpt)) is first and len(loads) == 1
    second = _regressor(Counting, other, str(ckpt))
    assert second is not first and len(loads) == 2  # another body model
    ckpt.write_bytes(b"two, longer")  # a new file at the same path (e.g. a finished training run)
    os.utime(ckpt, ns=(1, 1))
    _regressor(Counting, other, str(ckpt))
    assert len(loads) == 3
    _regressor(Counting, other, str(ckpt), "default")  # with the phenotype network: another regressor
    assert len(loads) == 4 and loads[-1] == (str(ckpt), "default")


def test_regressor_weights_recover_a_known_landmark():
    from humanfield.body.regressor import calibrate

    g = torch.Generator().manual_seed(0)
    V, M = 60, 40
    rest = torch.randn(V, 3, generator=g, dtype=torch.float64) * 0.1
    true = torch.zeros(V, dtype=torch.float64)
    true[[3, 17, 42]] = torch.tensor([0.5, 0.3, 0.2], dtype=torch.float64)
    cam, _ = __import__("humanfield.fit.photo", fromlist=["photo_camera"]).photo_camera((512, 512))
    P = (cam.K[0].double() @ torch.cat([cam.R[0].double(), cam.t[0].double()[:, None]], 1)).numpy()
    verts, dets, inits = [], [], []
    for i in range(M):
        # Each "body" is the rest set rotated about Z and placed 3 m in front of the camera.
        a = 2 * math.pi * i / M
        Rz = torch.tensor([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]], dtype=torch.float64)
        x = rest @ Rz.T + torch.tensor([0.0, 3.0, 0.0], dtype=torch.float64)
        X = true @ x
        uvw = P @ np.append(X.numpy(), 1.0)
        verts.append(x.numpy())
        dets.append(uvw[:2] / uvw[2])
        inits.append(x.mean(0).numpy())
    verts = np.stack(verts)
    dets = np.stack(dets)[:, None]
    idx, w = calibrate(
        verts, np.repeat(P[None], M, 0), dets, np.ones((M, 1)), rest.float(), rest.mean(0, keepdim=True).float(),
        np.stack(inits)[:, None], ["x"], np.array([1.0]), pull=1e-6,
    )
    learned = (torch.from_numpy(verts[:, idx[0].numpy()]) * w[0].double()[None, :, None]).sum(1)
    truth = torch.einsum("v,mvd->md", true, torch.from_numpy(verts))
    assert float((learned - truth).norm(dim=-1).max()) < 2e-3
    assert abs(float(w.sum()) - 1) < 1e-4 and float(w.min()) >= 0


def test_shipped_regressor_is_calibrated(body_model):
    from humanfield.body.regressor import MEDIAPIPE_FILE, LandmarkRegressor, default_landmarks

    reg = LandmarkRegressor.load(MEDIAPIPE_FILE)
    assert isinstance(default_landmarks(body_model), LandmarkRegressor)
    info = reg.info
    # Held-out renders: the calibrated landmarks sit closer to mediapipe's than the model's own.
    assert info["after_test"]["mean_px"] < info["before_test"]["mean_px"]
    with torch.no_grad():
        out = body_model(body_model.neutral_params())
    lm = reg(out)[0]
    own = out.keypoints["blazepose33"][0]
    assert lm.shape == (33, 3) and float((lm - own).norm(dim=-1).max()) < 0.1


def test_a_turned_photo_shows_the_same_person_from_another_side(body_model):
    """make_photo(turn=a): the same pose and shape, the body turned by a about the vertical (its
    centre kept in front of the camera), so the 3D landmarks relative to the body's centre are
    the unturned ones rotated by Rz(a)."""
    from humanfield.data.synthetic import make_photo
    from humanfield.geometry.rotations import rotvec_to_rotmat

    a, b = make_photo(body_model, 505, size=64, poses="mocap"), make_photo(body_model, 505, size=64, poses="mocap", turn=math.pi / 2)
    assert torch.equal(a.params.body_pose, b.params.body_pose) and torch.equal(a.params.shape, b.params.shape)
    Rz = rotvec_to_rotmat(torch.tensor([0.0, 0.0, math.pi / 2], dtype=a.vertices.dtype))
    ca, cb = a.coco17 - a.vertices.mean(0), b.coco17 - b.vertices.mean(0)
    assert float((ca @ Rz.T - cb).norm(dim=-1).max()) < 1e-3  # float32 rotation vectors
    assert float((ca - cb).norm(dim=-1).max()) > 0.05  # it did turn


# ------------------------------------------------------------------------------ fitting
def test_fit_a_render_of_a_random_body(body_model, detector):
    from humanfield.body.regressor import default_landmarks
    from humanfield.data.synthetic import make_photo
    from humanfield.fit.photo import fit_photo, photo_camera
    from humanfield.metrics import pa_mpjpe
    from humanfield.observe.photo import Photo, observe_photo

    sp = make_photo(body_model, 503)
    obs = observe_photo(Photo(sp.rgb), detector)
    cam, _ = photo_camera((512, 512), fov=55.0)
    fit = fit_photo(body_model, obs, cam, landmarks=default_landmarks(body_model))
    with torch.no_grad():
        out = body_model(fit.params)
    pj = fit.camera.world_to_camera(out.keypoints["coco17"])[0].double()
    tj = sp.camera.world_to_camera(sp.coco17[None])[0].double()
    assert 1000 * float(pa_mpjpe(pj, tj)) < 60
    # Its silhouette covers the rendered body's.
    from humanfield.render import render

    hit = render(MeshField(out.vertices[0], out.faces), fit.camera, with_semantics=False).hit[0].numpy()
    assert (hit & sp.mask).sum() / (hit | sp.mask).sum() > 0.8
    assert fit.report["keypoint_error_px"]["max_confident_over_height"] < 0.05


def test_known_height_fixes_the_scale(body_model, detector):
    from humanfield.body.regressor import default_landmarks
    from humanfield.data.synthetic import make_photo
    from humanfield.body import standing_height
    from humanfield.fit.photo import PhotoFitConfig, fit_photo, photo_camera
    from humanfield.observe.photo import Photo, observe_photo

    sp = make_photo(body_model, 509)
    with torch.no_grad():
        true_h = float(standing_height(body_model, sp.params.shape)[0])
    obs = observe_photo(Photo(sp.rgb), detector)
    cam, _ = photo_camera((512, 512), fov=55.0)
    cfg = PhotoFitConfig(height=true_h, iters_silhouette=0)
    fit = fit_photo(body_model, obs, cam, cfg, landmarks=default_landmarks(body_model))
    with torch.no_grad():
        h = float(standing_height(body_model, fit.params.shape)[0])
        depth = float(fit.camera.world_to_camera(body_model(fit.params).vertices)[0, :, 2].mean())
    true_depth = float(sp.camera.world_to_camera(sp.vertices[None])[0, :, 2].mean())
    assert abs(h - true_h) < 0.03
    # With the scale known, the distance follows (the prototype's 0.84-1.09 height errors).
    assert abs(depth - true_depth) / true_depth < 0.06


def test_fit_a_crouching_person(body_model, detector):
    # A catcher crouching, seen from the side: the fit must fold hips and knees (a seated
    # start) and keep every confident keypoint near its detection.
    from humanfield.body.regressor import default_landmarks
    from humanfield.fit.photo import fit_photo, photo_camera
    from humanfield.observe.photo import load_photo, observe_photo

    photo = load_photo(DATA / "coco1.png")
    obs = observe_photo(photo, detector)
    cam, _ = photo_camera(photo)
    fit = fit_photo(body_model, obs, cam, landmarks=default_landmarks(body_model))
    assert fit.report["keypoint_error_px"]["max_confident_over_height"] < 0.045
    assert fit.report["start"].startswith("seated")
    # The knees are bent far past the sampler's standing range (> 1.2 rad flexion).
    knee = body_model.joint_names.index("lowerleg01.L")
    assert float(fit.params.body_pose[0, knee].norm()) > 1.2


def test_reconstruct_a_real_photo(ryota_rec):
    from humanfield.fit.reconstruct import mask_iou

    gt = _hand_mask()
    assert mask_iou(ryota_rec.body_hit, gt) > 0.8
    assert mask_iou(ryota_rec.dressed_hit, gt) > mask_iou(ryota_rec.body_hit, gt) + 0.02
    r = ryota_rec.report
    assert r["fit"]["keypoint_error_px"]["max_confident_over_height"] < 0.03
    assert r["person"]["people_found"] == 1
    # Upright: the fitted ankles lie below the hips, and the head above, in the world.
    kp = ryota_rec.output.keypoints["coco17"][0]
    assert float(kp[0, 2]) > float(kp[11, 2]) > float(kp[15, 2]) + 0.5


def test_cli_reconstruct_writes_every_file(tmp_path, ryota_rec, monkeypatch):
    import trimesh

    import humanfield.fit.reconstruct as rec_mod
    from humanfield.cli.main import main

    # The fit itself is tested above: reuse it so this test checks the files the CLI writes.
    seen = []
    monkeypatch.setattr(rec_mod, "reconstruct", lambda *a, **k: seen.append(k["config"]) or ryota_rec)
    out = tmp_path / "out"
    assert main(["reconstruct", str(RYOTA), "--out", str(out)]) == 0
    assert seen[-1].hands and seen[-1].shape_space == "phenotypes"
    assert seen[-1].init == "regress"  # --init auto: the regressor's start with Anny's phenotypes
    assert main(["reconstruct", str(RYOTA), "--out", str(tmp_path / "o2"), "--no-hands", "--shape-space", "proportions"]) == 0
    assert not seen[-1].hands and seen[-1].shape_space == "proportions"
    assert seen[-1].init == "fit"  # ... and the fitter's own starts without them
    assert main(["reconstruct", str(RYOTA), "--out", str(tmp_path / "o4"), "--gender", "male", "--age", "30"]) == 0
    assert seen[-1].gender == 0.0 and seen[-1].age == 30.0
    names = {p.name for p in out.iterdir()}
    need = {"params.json", "body.ply", "body.glb", "dressed.ply", "dressed.glb", "overlay.png", "views.png", "silhouette.png",
            "keypoints_2d.json", "semantic_map.png", "semantic_volume.npz", "report.json"}
    assert need <= names
    sil = np.asarray(Image.open(out / "silhouette.png"))
    assert sil.shape == (512, 512) and set(np.unique(sil)) <= {0, 255}
    assert (sil > 0).sum() == ryota_rec.body_hit.sum()
    kp = json.loads((out / "keypoints_2d.json").read_text())
    assert len(kp) == 17 and sil[round(kp["nose"]["v"]), round(kp["nose"]["u"])] == 255
    vol = np.load(out / "semantic_volume.npz")
    assert vol["occupancy"].shape == (128, 192, 128) and vol["semantics"].shape == (128, 192, 128, 3)
    assert vol["occupancy"].sum() > 10000
    params = BodyParams.load_json(out / "params.json")
    cam = Camera.from_dict(json.loads((out / "params.json").read_text())["camera"])
    assert params.batch_size == 1 and cam.width == 512
    glb = trimesh.load(out / "body.glb", force="mesh")  # the bind pose (trimesh does not skin)
    assert len(glb.vertices) > 10000
    import pygltflib

    rig = pygltflib.GLTF2().load_binary(str(out / "dressed.glb"))
    assert len(rig.skins[0].joints) == 104 and rig.meshes[0].name == "dressed"
    sem = np.asarray(Image.open(out / "semantic_map.png"))
    assert sem.shape[:2] == (512, 512) and sem[sil == 0].max() == 0 and sem[sil > 0].max() > 100
    report = json.loads((out / "report.json").read_text())
    assert report["mask_iou_vs_detector"]["dressed"] > 0.85 and "fit_keypoints" in report["seconds"]
    assert report["init"]["used"] == ryota_rec.report["init"]["used"] and 0.0 <= report["body_outside_mask_share"] < 0.2
    assert set(report["fit"]["phenotypes"]) == {"gender", "age", "muscle", "weight", "height", "proportions"}


def test_cli_reconstruct_bad_input(tmp_path):
    from humanfield.cli.main import main

    blank = tmp_path / "blank.png"
    Image.fromarray(np.full((200, 200, 3), 90, np.uint8)).save(blank)
    out = tmp_path / "o"
    assert main(["reconstruct", str(blank), "--out", str(out)]) == 2
    assert not out.exists()
    assert main(["reconstruct", str(tmp_path / "missing.png"), "--out", str(out)]) == 2
    assert main(["reconstruct", str(RYOTA), "--out", str(out), "--height", "7"]) == 2
    assert not out.exists()


def test_hands_found_and_fitted_on_a_real_photo(body_model, ryota_rec):
    """Both hands of the example photo are found near the wrists, their landmarks lie on the
    person (the hand-made mask), and the fitted fingers reproduce them."""
    from scipy.ndimage import binary_dilation

    from humanfield.body.hands import hand_rig, relaxed_angles

    hands = ryota_rec.observation.hands
    assert set(hands) == {"left", "right"}
    mask = binary_dilation(_hand_mask(), iterations=3)
    for s, h in hands.items():
        uv = np.rint(h.keypoints).astype(int)
        inside = mask[uv[:, 1].clip(0, 511), uv[:, 0].clip(0, 511)]
        assert inside.mean() >= 0.9, (s, inside.mean())
        rep = ryota_rec.report["fit"]["hands"][s]
        assert rep["fitted"] and rep["error_over_hand_size"] < 0.2, rep
        rig = hand_rig(body_model, s)
        a = rig.angles(ryota_rec.fit.params.body_pose[:, list(rig.joints)])[0]
        assert float((a - relaxed_angles()).abs().max()) > 0.05  # moved from the prior's pose
    assert ryota_rec.report["person"]["hands"]["left"]["score"] > 0.5


def _silhouette_case(body_model, target_of, fill, moves, iters=40, lr=0.01):
    """A rest body 3 m in front of a 64 x 96 photo camera, moved by the photo fit's silhouette
    term alone against ``target_of(hit)`` (a mask made from the start body's own silhouette);
    returns the body's hard silhouette and the phenotypes before and after, and the target."""
    from humanfield.fields import MeshField
    from humanfield.fit.photo import PHOTO_TERMS
    from humanfield.fit.solver import Hypotheses, Stage, solve
    from humanfield.render.silhouette import soft_silhouette

    cam = Camera.photo(64, 96, 140.0)
    base = body_model.neutral_params()
    transl = torch.tensor([[0.0, 3.0, -0.85]])
    hyp = Hypotheses(body_model, base.global_orient, transl, base.body_pose, torch.full((1, body_model.num_shape), 0.5))

    def hit(h):
        with torch.no_grad():
            return soft_silhouette(MeshField.from_body(body_model(h.params())), cam, eta=1000.0, at="min")[0] > 0.5

    start = hit(hyp)
    target = torch.as_tensor(target_of(start.numpy()), dtype=torch.float32)
    data = {"sil_camera": cam, "sil_target": target, "sil_eta": 1000.0, "sil_outside": 3.0, "sil_fill": torch.full_like(target, fill)}
    out, _ = solve(hyp, Stage("silhouette", moves, {"silhouette": 1.0}, iters, lr=lr), PHOTO_TERMS, data)
    return start, hit(out), out, target.numpy() > 0.5


def test_a_body_half_outside_the_mask_is_pushed_in(body_model):
    from humanfield.fit.reconstruct import outside_share

    # The person's mask is the body's own silhouette 12 cm (5.6 px) to the side.
    start, end, out, mask = _silhouette_case(body_model, lambda h: np.roll(h, 6, axis=1), 1.0, ("transl",))
    assert outside_share(start.numpy(), mask) > 0.2
    assert outside_share(end.numpy(), mask) < 0.5 * outside_share(start.numpy(), mask)
    assert float(out.transl.detach()[0, 0]) > 0.06  # moved towards the mask (x right in the image)


def test_a_body_inside_a_larger_mask_is_not_pulled_out_where_clothes_can_be(body_model):
    from scipy.ndimage import binary_dilation

    grow = lambda h: binary_dilation(h, iterations=3)  # noqa: E731  clothes 3 px (6 cm) all round
    start, clothes, _, mask = _silhouette_case(body_model, grow, 0.03, ("shape",))
    _, skin, _, _ = _silhouette_case(body_model, grow, 1.0, ("shape",))
    grown_clothes = int(clothes.sum()) - int(start.sum())
    grown_skin = int(skin.sum()) - int(start.sum())
    # Skin binds: the body fills the mask; clothes: it stays (nearly) as it was, inside.
    assert grown_skin > 40
    assert grown_clothes < 0.25 * grown_skin
    assert not (clothes.numpy() & ~mask).any()


def test_a_given_gender_and_age_are_kept_and_the_report_says_where_each_phenotype_came_from(body_model, detector):
    from humanfield.body.priors import anny_age, phenotype_prior
    from humanfield.body.regressor import default_landmarks
    from humanfield.data.synthetic import make_photo
    from humanfield.fit.photo import PhotoFitConfig, fit_photo, photo_camera
    from humanfield.observe.photo import Photo, observe_photo

    sp = make_photo(body_model, 505, poses="mocap", outfit=("shirt", "trousers"))
    obs = observe_photo(Photo(sp.rgb), detector)
    cam, _ = photo_camera((512, 512), fov=55.0)
    quick = dict(iters_keypoints=10, iters_refine=15, iters_silhouette=4, yaws=(0.0,), seated_yaws=(), hands=None)
    fit = fit_photo(body_model, obs, cam, PhotoFitConfig(gender=1.0, age=40.0, **quick), landmarks=default_landmarks(body_model))
    ph = fit.report["phenotypes"]
    names = body_model.shape_names
    assert ph["gender"] == {"value": 1.0, "source": "user"}
    assert ph["age"]["source"] == "user" and abs(ph["age"]["value"] - anny_age(body_model, 40.0)) < 1e-4
    assert float(fit.params.shape[0, names.index("gender")]) == 1.0
    # Unknown: muscle and weight stay with the prior, the rest comes from the photo.
    fit2 = fit_photo(body_model, obs, cam, PhotoFitConfig(**quick), landmarks=default_landmarks(body_model))
    src = {k: v["source"] for k, v in fit2.report["phenotypes"].items()}
    assert src == {"gender": "prior", "age": "photo", "muscle": "prior", "weight": "prior", "height": "photo", "proportions": "photo"}
    # The prior's centre for weight is Anny's own population mean at that age (a heavier
    # population mean for women of 60 than for men of 60, as its tables say).
    w = names.index("weight")
    assert float(phenotype_prior(body_model, 1.0, 60.0).centre[w]) > float(phenotype_prior(body_model, 0.0, 60.0).centre[w])


def test_a_regressor_estimate_replaces_the_prior_only_where_it_measured_better(body_model, detector):
    import dataclasses

    from humanfield.body.priors import phenotype_prior
    from humanfield.body.regressor import default_landmarks
    from humanfield.data.synthetic import make_photo
    from humanfield.fit.photo import PhotoFitConfig, fit_photo, photo_camera
    from humanfield.observe.photo import Photo, observe_photo

    names = list(body_model.shape_names)
    w, m, g = names.index("weight"), names.index("muscle"), names.index("gender")
    prior = phenotype_prior(body_model, 1.0, None)  # gender given: "user"
    est = torch.full((6,), 0.1)
    std = prior.std.clone().clamp(max=1.0)
    std[w] = 0.05  # weight measured far better than the population's spread
    std[m] = 2.0 * float(prior.std[m])  # muscle measured worse: the prior stays
    std[g] = 0.01  # the user's gender is never replaced
    new = prior.with_estimate(est, std, "regressor")
    assert new.source[w] == "regressor" and float(new.centre[w]) == pytest.approx(0.1) and float(new.std[w]) == pytest.approx(0.05)
    assert new.source[m] == "prior" and float(new.centre[m]) == float(prior.centre[m]) and float(new.std[m]) == float(prior.std[m])
    assert new.source[g] == "user" and float(new.centre[g]) == 1.0
    assert [new.source[i] for i in range(6) if i not in (w, m, g)] == [prior.source[i] for i in range(6) if i not in (w, m, g)]
    # In a fit: a start whose weight is 0.1 with a small measured error keeps it near 0.1.
    sp = make_photo(body_model, 505, poses="mocap", outfit=("shirt", "trousers"))
    obs = observe_photo(Photo(sp.rgb), detector)
    cam, _ = photo_camera((512, 512), fov=55.0)
    quick = PhotoFitConfig(iters_keypoints=10, iters_refine=15, iters_silhouette=4, yaws=(0.0,), seated_yaws=(), hands=None, retry_above=1.0)
    lm = default_landmarks(body_model)
    start = fit_photo(body_model, obs, cam, quick, landmarks=lm).params
    shape = start.shape.clone()
    shape[0, w] = 0.1
    start = dataclasses.replace(start, shape=shape)
    fit = fit_photo(body_model, obs, cam, quick, landmarks=lm, init=start, shape_std=torch.full((6,), 0.03))
    ph = fit.report["phenotypes"]
    assert ph["weight"]["source"] == "regressor" and abs(ph["weight"]["value"] - 0.1) < 0.05, ph["weight"]
    plain = fit_photo(body_model, obs, cam, quick, landmarks=lm, init=start)
    assert plain.report["phenotypes"]["weight"]["source"] == "prior" and plain.report["phenotypes"]["weight"]["value"] > 0.2


def test_skin_is_found_where_a_dressed_render_shows_skin(body_model, detector):
    """observe.clothing's skin probability against the render's own truth: the pixels of the
    skin that shows (face, arms, hands) against those of the shirt and trousers."""
    from humanfield.data.engine import outfit_offsets
    from humanfield.data.synthetic import make_photo
    from humanfield.observe.photo import Photo, observe_photo
    from humanfield.render.raster import render_mesh

    sp = make_photo(body_model, 506, poses="mocap", outfit=("shirt", "trousers"))
    obs = observe_photo(Photo(sp.rgb), detector)
    assert obs.skin is not None
    off = outfit_offsets(("shirt", "trousers"), body_model.part, body_model.semantics, body_model.faces)
    covered = (off > 0.003).float()[:, None].expand(-1, 3)
    res = render_mesh(sp.dressed_vertices, body_model.faces, sp.camera, semantics=covered)
    hit = res.hit[0].numpy()
    cloth = hit & (res.semantics[0, ..., 0].numpy() > 0.99)
    skin = hit & (res.semantics[0, ..., 0].numpy() < 0.01)
    assert skin.sum() > 300 and cloth.sum() > 3000
    assert obs.skin[skin].mean() > 0.5 and obs.skin[cloth].mean() < 0.15, (obs.skin[skin].mean(), obs.skin[cloth].mean())


def test_region_weights_follow_the_nearest_bone():
    from humanfield.body.keypoints import BLAZEPOSE33_NAMES
    from humanfield.observe.clothing import FILL_WEIGHTS, region_labels, region_weights

    kp = np.zeros((33, 2))
    conf = np.zeros(33)
    at = {"left_shoulder": (10, 10), "right_shoulder": (30, 10), "left_hip": (12, 40), "right_hip": (28, 40),
          "left_elbow": (4, 25), "left_wrist": (2, 40)}  # fmt: skip
    for n, uv in at.items():
        kp[BLAZEPOSE33_NAMES.index(n)] = uv
        conf[BLAZEPOSE33_NAMES.index(n)] = 1.0
    labels, names = region_labels(kp, conf, 40, 50)
    assert names[labels[25, 20]] == "torso" and names[labels[35, 1]] == "forearm" and names[labels[16, 6]] == "upperarm"
    w = region_weights(kp, conf, 40, 50)
    assert w[25, 20] == pytest.approx(FILL_WEIGHTS["torso"]) and w[35, 1] == pytest.approx(FILL_WEIGHTS["forearm"])
    assert np.allclose(region_weights(kp, np.zeros(33), 40, 50), 0.05)  # no bone seen: one weight everywhere
