"""Hands and feet: the 21-landmark hand of the body, finger angles, fitting them to hand
landmarks of a known pose, the hand crop search, and the feet following heel and toe landmarks."""

import math

import numpy as np
import pytest
import torch

from humanfield.body import BodyParams
from humanfield.geometry.camera import PHOTO_R, Camera


def _camera(distance=2.5, focal=1000.0, size=1024):
    """A photo camera (world origin looking along +Y) with the body ``distance`` metres away."""
    return Camera(torch.tensor([focal]), torch.tensor([focal]), torch.tensor([(size - 1) / 2]), torch.tensor([(size - 1) / 2]),
                  PHOTO_R.clone()[None], torch.tensor([[0.0, 0.1, distance]]), size, size)  # fmt: skip


def _random_hands(body_model, seed):
    from humanfield.body.hands import hand_rig, set_fingers

    g = torch.Generator().manual_seed(seed)
    p = body_model.neutral_params(1)
    pose, truth = p.body_pose.clone(), {}
    for s in ("left", "right"):
        a = torch.zeros(15, 3)
        a[:, 0] = torch.rand(15, generator=g) * 1.3
        a[:, 1] = torch.randn(15, generator=g) * 0.08
        truth[s] = a
        pose = set_fingers(pose, hand_rig(body_model, s), a)
    return p, BodyParams(p.global_orient, pose, p.transl, p.shape, body_model.name), truth


def test_hand_landmarks_fast_path_and_finger_axes(body_model):
    from humanfield.body.hands import hand_keypoints, hand_rig, set_fingers

    _, posed, _ = _random_hands(body_model, 1)
    with torch.no_grad():
        full = hand_keypoints(body_model, body_model(posed))
        fast = body_model.hand_points(posed)
    assert fast.shape == (1, 42, 3)
    assert float((full - fast).abs().max()) < 1e-5
    rig = hand_rig(body_model, "left")
    a = torch.randn(2, 15, 3)
    assert torch.allclose(rig.angles(rig.pose(a)), a, atol=1e-5)
    # Pure flexion curls every finger onto the palm: half-curled, the fingertips stand out on
    # the palm's side of the knuckles' plane (extended, on the back's side); fully flexed they
    # end close to the palm's centre (wrist, index and pinky knuckles).
    p = body_model.neutral_params(1)
    rest = hand_keypoints(body_model, body_model(p))[0, :21]
    centre = rest[[0, 5, 17]].mean(0)
    palm = rig.axes[3, 1]  # the index knuckle's abduction axis is the palm's normal
    tips = [8, 12, 16, 20]

    def curled(flexion):
        a = torch.zeros(15, 3)
        a[:, 0] = flexion
        q = BodyParams(p.global_orient, set_fingers(p.body_pose, rig, a), p.transl, p.shape, body_model.name)
        return hand_keypoints(body_model, body_model(q))[0, :21]

    assert bool((((curled(0.5)[tips] - centre) @ palm) > 0.03).all())
    assert bool((((curled(-0.3)[tips] - centre) @ palm) < -0.01).all())
    assert float((rest[tips] - centre).norm(dim=1).min()) > 0.08
    assert float((curled(1.5)[tips] - centre).norm(dim=1).max()) < 0.045


@pytest.mark.parametrize("seed", [0, 7])
def test_finger_articulation_recovered_from_synthetic_hand_landmarks(body_model, seed):
    from humanfield.body.hands import hand_keypoints, hand_rig, relaxed_angles
    from humanfield.fit.hands import fit_hands
    from humanfield.observe.hands import HandObservation

    start, posed, truth = _random_hands(body_model, seed)
    cam = _camera()
    with torch.no_grad():
        k = hand_keypoints(body_model, body_model(posed))
    uv, _ = cam.project(k)
    pc = cam.world_to_camera(k)[0]
    hands = {}
    for i, s in enumerate(("left", "right")):
        w = pc[21 * i : 21 * i + 21]
        hands[s] = HandObservation(s, uv[0, 21 * i : 21 * i + 21].double().numpy(), (w - w.mean(0)).double().numpy(), 0.95, (0, 0, 1, 1))
    fit, report = fit_hands(body_model, start, cam, hands)
    with torch.no_grad():
        kf = hand_keypoints(body_model, body_model(fit))[0]
    for i, s in enumerate(("left", "right")):
        assert report[s]["fitted"]
        rel_t = k[0, 21 * i : 21 * i + 21] - k[0, 21 * i]
        rel_f = kf[21 * i : 21 * i + 21] - kf[21 * i]
        err = 1000 * (rel_f - rel_t).norm(dim=-1)
        assert float(err.mean()) < 3.0 and float(err.max()) < 10.0, (s, err)
        rig = hand_rig(body_model, s)
        flex = rig.angles(fit.body_pose[:, list(rig.joints)])[0, :, 0]
        e_fit = float((flex - truth[s][:, 0]).abs().mean())
        e_start = float((relaxed_angles()[:, 0] - truth[s][:, 0]).abs().mean())
        assert e_fit < 0.1 and e_fit < e_start / 3, (s, e_fit, e_start)


def test_hands_not_seen_are_relaxed(body_model):
    from humanfield.body.hands import hand_rig, relaxed_angles
    from humanfield.fit.hands import fit_hands

    p = body_model.neutral_params(1)
    fit, report = fit_hands(body_model, p, _camera(), {})
    assert not report["left"]["fitted"] and not report["right"]["fitted"]
    for s in ("left", "right"):
        rig = hand_rig(body_model, s)
        assert torch.allclose(rig.angles(fit.body_pose[:, list(rig.joints)])[0], relaxed_angles(), atol=1e-5)
    others = [j for j in range(body_model.num_joints) if j not in hand_rig(body_model, "left").joints + hand_rig(body_model, "right").joints]
    assert torch.equal(fit.body_pose[:, others], p.body_pose[:, others])


class _FixedHand:
    """A stand-in landmarker that always reports the same hand at crop pixel ``at``."""

    name = "fixed"

    def __init__(self, at):
        self.at = np.asarray(at, float)
        self.calls = 0

    def detect(self, rgb):
        self.calls += 1
        kp = self.at + np.stack([np.linspace(0, 20, 21), np.linspace(0, 30, 21)], 1)
        return kp, None, 0.9


def test_hand_search_keeps_only_hands_at_the_pose_wrists():
    from humanfield.body.keypoints import BLAZEPOSE33_NAMES
    from humanfield.observe.hands import CROP_PIXELS, observe_hands
    from humanfield.observe.photo import Observation2D

    kp = np.zeros((33, 2))
    names = list(BLAZEPOSE33_NAMES)
    for side, u in (("left", 300.0), ("right", 100.0)):
        for k in ("wrist", "index", "pinky", "thumb"):
            kp[names.index(f"{side}_{k}")] = (u, 200.0)
    obs = Observation2D(kp, np.ones(33), names, None, None, (50.0, 0.0, 350.0, 400.0), [], 0, (400, 400), "test")
    rgb = np.zeros((400, 400, 3), np.uint8)
    # A hand whose wrist lands on the crop's centre is at the pose's wrist: kept, in photo pixels.
    c = (CROP_PIXELS - 1) / 2
    found = observe_hands(rgb, obs, _FixedHand((c, c)))
    assert set(found) == {"left", "right"}
    assert np.linalg.norm(found["left"].keypoints[0] - (300.0, 200.0)) < 1.5
    assert np.linalg.norm(found["right"].keypoints[0] - (100.0, 200.0)) < 1.5
    # One far from the wrist (a quarter of the crop off) belongs to something else: refused
    # after every crop was tried.
    det = _FixedHand((c + CROP_PIXELS / 4, c))
    assert observe_hands(rgb, obs, det) == {}
    assert det.calls == 8  # 2 sides x 2 crop sizes x (direct, mirrored)


def _exact_observation(model, truth, cam):
    """The body's own BlazePose landmarks seen exactly by ``cam``: an Observation2D with full
    confidence and hip-centred metric landmarks in camera axes, and the landmarks (33, 3)."""
    from humanfield.observe.photo import Observation2D

    with torch.no_grad():
        out = model(truth)
        lm = out.keypoints["blazepose33"]
        uv, _ = cam.project(lm)
        pc = cam.world_to_camera(lm)[0]
    names = out.keypoint_names["blazepose33"]
    world = (pc - 0.5 * (pc[names.index("left_hip")] + pc[names.index("right_hip")])).double().numpy()
    k = uv[0].double().numpy()
    obs = Observation2D(k, np.ones(33), names, None, world, (*k.min(0), *k.max(0)), [], 0, (cam.width, cam.height), "truth")
    return obs, lm[0]


def test_feet_direction_follows_heel_and_toe_landmarks(body_model):
    """A body with its feet turned out and pointed, seen from the front: the fit's heel-to-toe
    directions follow the landmarks (the feet's direction comes from heel and foot_index)."""
    from humanfield.fit.photo import PhotoFitConfig, fit_photo

    p = body_model.neutral_params(1)
    pose = p.body_pose.clone()
    fl, fr = body_model.joint_names.index("foot.L"), body_model.joint_names.index("foot.R")
    pose[0, fl] = torch.tensor([0.35, 0.0, 0.5])  # pointed down, toes out
    pose[0, fr] = torch.tensor([-0.25, 0.0, -0.45])
    truth = BodyParams(torch.tensor([[0.0, 0.0, math.radians(20)]]), pose, torch.tensor([[0.0, 3.0, 0.0]]), p.shape, body_model.name)
    cam = Camera.photo(512, 512, 600.0)
    obs, t = _exact_observation(body_model, truth, cam)
    names = obs.names
    ih, it = [names.index(f"{s}_heel") for s in ("left", "right")], [names.index(f"{s}_foot_index") for s in ("left", "right")]
    fit = fit_photo(body_model, obs, cam, PhotoFitConfig(iters_silhouette=0, level=False, hands=None))
    flat = BodyParams(truth.global_orient, p.body_pose, truth.transl, p.shape, body_model.name)  # the feet at rest
    with torch.no_grad():
        f = body_model(fit.params).keypoints["blazepose33"][0]
        r = body_model(flat).keypoints["blazepose33"][0]

    def angle(a, b):
        return math.degrees(math.acos(float(torch.nn.functional.cosine_similarity(a, b, dim=0).clamp(-1, 1))))

    for h, e in zip(ih, it):
        assert angle(r[e] - r[h], t[e] - t[h]) > 25.0  # the feet did turn
        assert angle(f[e] - f[h], t[e] - t[h]) < 12.0


def test_photo_fit_recovers_proportions_the_phenotypes_cannot_express():
    """A body with long lower legs, short upper arms and broad shoulders (anny's local
    modifiers), seen by a camera with exact landmarks: the "anny-proportions" fit reproduces
    the landmarks much better than a phenotypes-only fit, and finds the modifiers' signs."""
    from humanfield.body import load_body_model
    from humanfield.fit.photo import PhotoFitConfig, fit_photo

    prop = load_body_model("anny-proportions")
    plain = load_body_model("anny")
    shape = torch.full((1, prop.num_shape), 0.5)
    change = {"measure-lowerleg-height-incr": 0.95, "measure-upperarm-length-incr": 0.1, "measure-shoulder-dist-incr": 0.9}
    for k, v in change.items():
        shape[0, prop.shape_names.index(k)] = v
    p = prop.neutral_params(1)
    pose = p.body_pose.clone()
    for bone, rv in (("upperarm01.L", (0.0, -0.6, 0.0)), ("upperarm01.R", (0.0, 0.6, 0.0)), ("lowerarm01.L", (0.0, 0.0, 0.5))):
        pose[0, prop.joint_names.index(bone)] = torch.tensor(rv)
    truth = BodyParams(torch.tensor([[0.0, 0.0, math.radians(15)]]), pose, torch.tensor([[0.0, 3.2, 0.0]]), shape, prop.name)
    cam = Camera.photo(512, 512, 600.0)
    obs, _ = _exact_observation(prop, truth, cam)
    # A body of phenotypes 0.5 (not a population's person): no population prior.
    cfg = PhotoFitConfig(iters_silhouette=0, level=False, hands=None, phenotype_prior=False)
    fits = {m.name: fit_photo(m, obs, cam, cfg) for m in (plain, prop)}
    err = {n: f.report["keypoint_error_px"]["mean_confident"] for n, f in fits.items()}
    assert err["anny-proportions"] < 0.5 * err["anny"], err
    got = fits["anny-proportions"].params.shape[0]
    for k_, v in change.items():
        assert (float(got[prop.shape_names.index(k_)]) - 0.5) * (v - 0.5) > 0, (k_, float(got[prop.shape_names.index(k_)]))
