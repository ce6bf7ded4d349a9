"""Single-view clouds: PCD files (against Open3D's writer) and the sensor estimated from the
cloud (against exact ray casting on spheres and planes)."""

import math

import numpy as np
import pytest
import torch

from humanfield.observe import load_observation
from humanfield.observe.pcd import lzf_decompress, read_pcd
from humanfield.observe.viewpoint import estimate_viewpoint, occluded_fraction


def _sphere(n, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def _angle(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return math.degrees(math.acos(np.clip(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)), -1, 1)))


def test_occluded_fraction_of_a_plane_behind_another():
    # Two 21x21 grids seen from the axis: the far one lies exactly behind the near one, so
    # every far point is hidden and no near point is.
    g = np.stack(np.meshgrid(np.linspace(-0.5, 0.5, 21), np.linspace(-0.5, 0.5, 21)), -1).reshape(-1, 2)
    near = np.c_[g, np.full(len(g), 3.0)]
    far = np.c_[2 * g, np.full(len(g), 6.0)]  # twice as far, twice as wide: the same rays
    got = occluded_fraction(np.vstack([near, far]), np.zeros(3), depth_gap=0.1)
    assert got == pytest.approx(0.5, abs=1e-9)
    assert occluded_fraction(near, np.zeros(3), depth_gap=0.1) == 0.0


def _seen(centres, radii, sensor, n=40000, seed=0):
    """What a sensor sees of a few spheres: sample points on each, keep those whose ray from
    the sensor meets no sphere before them (exact ray-sphere tests)."""
    rng = np.random.default_rng(seed)
    pts = np.vstack([c + r * _sphere(n, seed=int(rng.integers(1 << 30))) for c, r in zip(centres, radii)])
    d = pts - sensor
    t_pt = np.linalg.norm(d, axis=1)
    u = d / t_pt[:, None]
    first = np.full(len(pts), np.inf)
    for c, r in zip(centres, radii):
        oc = sensor - c
        b = (u * oc).sum(1)
        disc = b * b - ((oc * oc).sum() - r * r)
        hit = disc >= 0
        t = -b - np.sqrt(np.where(hit, disc, 0))
        first = np.where(hit & (t > 0), np.minimum(first, t), first)
    return pts[t_pt <= first + 1e-9]


# A torso-like sphere with an arm-like one in front of it, seen from the sensor: two depth
# layers. From the sensor nothing hides anything; from the other side the torso would hide the arm.
SENSOR = np.array([1.0, -2.0, 2.0]) * 1.5  # |s| = 4.5
LAYERS = ([np.zeros(3), SENSOR / 4.5 * 1.5], [1.0, 0.5])


def test_the_sensor_of_a_layered_view_is_found():
    seen = _seen(*LAYERS, SENSOR)
    seen = seen + 0.002 * np.random.default_rng(2).normal(size=seen.shape)
    est = estimate_viewpoint(torch.from_numpy(seen))
    assert est.visible > 1.2 * est.opposite  # the side: the torso would hide the arm from behind
    assert _angle(est.position.numpy() - 0.5 * (seen.min(0) + seen.max(0)), SENSOR) < 10.0
    assert est.occluded < 0.03


def test_the_sensor_of_a_synthetic_depth_view_of_a_person(body_model):
    from humanfield.data.synthetic import make_scan, partial_view

    scan = make_scan(body_model, 102, "naked", resolution=96)
    pts, sensor = partial_view(scan, yaw_deg=174.0, seed=102)
    est = estimate_viewpoint(pts)
    c = 0.5 * (pts.min(0).values + pts.max(0).values)
    assert est.confident
    assert _angle((est.position - c).numpy(), (sensor - c).numpy()) < 25.0


def test_a_single_cap_is_ambiguous_and_says_so():
    # One sphere's visible cap looks the same from behind (a bowl) as from the front (a dome):
    # the axis is found, the side cannot be, and the estimate must not claim it.
    seen = _seen([np.zeros(3)], [1.0], SENSOR)
    est = estimate_viewpoint(torch.from_numpy(seen))
    axis = _angle(est.position.numpy(), SENSOR)
    assert min(axis, 180 - axis) < 10.0
    assert not est.confident and "not sure which side" in est.describe()


def test_a_depth_camera_frame_keeps_the_sensor_at_the_origin():
    # The layered view in the sensor's own frame (sensor at the origin, 4.5 units away).
    seen = _seen(*LAYERS, SENSOR) - SENSOR
    est = estimate_viewpoint(torch.from_numpy(seen))
    assert torch.equal(est.position, torch.zeros(3, dtype=torch.float64))


def test_too_few_points_is_a_clear_error():
    with pytest.raises(ValueError, match="at least 50 points"):
        estimate_viewpoint(torch.zeros(10, 3))


# ---------------------------------------------------------------------------------- PCD files
def _o3d_cloud(points, normals):
    o3d = pytest.importorskip("open3d")
    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(points)
    pc.normals = o3d.utility.Vector3dVector(normals)
    return o3d, pc


@pytest.mark.parametrize("mode", ["ascii", "binary", "binary_compressed"])
def test_pcd_reader_matches_open3d_files(tmp_path, mode):
    # A grid (repeated coordinates: the compressed file uses LZF back references) plus noise.
    g = np.stack(np.meshgrid(np.arange(30), np.arange(20), [0.0, 1.0]), -1).reshape(-1, 3) * 0.01
    rng = np.random.default_rng(0)
    pts = np.vstack([g, rng.normal(size=(50, 3))])
    nrm = np.vstack([np.tile([0.0, 0.0, 1.0], (len(g), 1)), rng.normal(size=(50, 3))])
    o3d, pc = _o3d_cloud(pts, nrm)
    path = tmp_path / f"{mode}.pcd"
    o3d.io.write_point_cloud(str(path), pc, write_ascii=mode == "ascii", compressed=mode == "binary_compressed")
    assert f"DATA {mode}" in path.read_bytes()[:400].decode("ascii", errors="replace")
    got = read_pcd(path)
    ref = o3d.io.read_point_cloud(str(path))
    tol = 1e-6 if mode == "ascii" else 0.0  # ascii: 10 significant digits; binary: the same float32
    assert np.allclose(got.points, np.asarray(ref.points), atol=tol, rtol=1e-6 if tol else 0)
    assert np.allclose(got.normals, np.asarray(ref.normals), atol=tol, rtol=1e-6 if tol else 0)
    obs = load_observation(path, as_points=True)
    assert obs.points.shape == (len(pts), 3) and obs.viewpoint is None  # PCL's default VIEWPOINT says nothing


def test_pcd_viewpoint_and_bad_files(tmp_path):
    # A bumpy sheet (a flat one is refused as "not a person" by the loader).
    rows = "\n".join(f"{x:.3f} {y:.3f} {1.0 + 0.5 * ((x + 2 * y) % 5):.3f}" for x in range(20) for y in range(20))
    head = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 400\nHEIGHT 1\n"
    path = tmp_path / "v.pcd"
    path.write_text(head + "VIEWPOINT 0.5 -1 2 1 0 0 0\nPOINTS 400\nDATA ascii\n" + rows + "\n")
    obs = load_observation(path, as_points=True)
    assert obs.viewpoint.tolist() == [0.5, -1.0, 2.0]
    assert any("VIEWPOINT" in n for n in obs.notes)
    bad = tmp_path / "bad.pcd"
    bad.write_text(head.replace("x y z", "a b c") + "POINTS 400\nDATA ascii\n" + rows + "\n")
    with pytest.raises(ValueError, match="no x y z fields"):
        read_pcd(bad)
    short = tmp_path / "short.pcd"
    short.write_text(head + "POINTS 400\nDATA ascii\n1 2 3\n")
    with pytest.raises(ValueError, match="ascii data"):
        read_pcd(short)
    with pytest.raises(ValueError, match="corrupt LZF"):
        lzf_decompress(bytes([5, 1, 2]), 6)


def test_the_fit_takes_the_sensor_from_the_option_then_the_file_then_the_cloud():
    from humanfield.jobs import FitPointsOptions
    from humanfield.jobs.scan import sensor_position
    from humanfield.observe import points_observation

    cap = torch.from_numpy(_seen(*LAYERS, SENSOR))
    obs = points_observation(cap)
    assert sensor_position(FitPointsOptions(viewpoint=[9.0, 9.0, 9.0]), obs, partial=True) == (9.0, 9.0, 9.0)
    obs.viewpoint = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    assert sensor_position(FitPointsOptions(), obs, partial=True) == (1.0, 2.0, 3.0)
    obs = points_observation(cap)
    told = []
    est = sensor_position(FitPointsOptions(), obs, partial=True, echo=told.append)
    centre = 0.5 * (cap.min(0).values + cap.max(0).values).numpy()
    assert _angle(np.asarray(est) - centre, SENSOR) < 10.0 and any("estimated from the cloud" in n for n in obs.notes)
    assert len(told) == 1 and "estimated from the cloud" in told[0]  # the CLI prints it
    assert sensor_position(FitPointsOptions(use_viewpoint=False), obs, partial=True) is None
    assert sensor_position(FitPointsOptions(), obs, partial=False) is None
