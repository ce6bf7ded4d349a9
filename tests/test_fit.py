import json
import math

import numpy as np
import pytest
import torch

from humanfield.body import sample_bodies
from humanfield.body.priors import HandSetPosePrior
from humanfield.body.sampler import SamplerConfig
from humanfield.fields import MeshField, SphereField
from humanfield.fields.residual import ResidualField, ResidualMLP, ResidualTrainConfig, fit_residual
from humanfield.fit import FitConfig, fit_body, guess_units
from humanfield.fit.objectives import sign_terms, surface_terms
from humanfield.geometry.transform import Similarity, rotation_about
from humanfield.observe import clean_mesh, estimate_normals, load_observation, points_observation


def test_surface_and_sign_terms_against_an_analytic_sphere():
    sphere = SphereField(torch.zeros(3, dtype=torch.float64), torch.tensor(0.5, dtype=torch.float64))
    g = torch.Generator().manual_seed(0)
    n = torch.nn.functional.normalize(torch.randn(500, 3, generator=g, dtype=torch.float64), dim=-1)
    on = 0.5 * n
    dist, normal = (x.detach() for x in surface_terms(sphere, on, n))
    assert float(dist) < 1e-12 and float(normal) < 1e-6
    # 1 cm outside with normals turned by 90 degrees: |S| = 0.01, ||grad - n|| = sqrt(2).
    turned = torch.nn.functional.normalize(torch.linalg.cross(n, torch.randn(500, 3, generator=g, dtype=torch.float64)), dim=-1)
    dist, normal = (x.detach() for x in surface_terms(sphere, 0.51 * n, turned))
    assert abs(float(dist) - 0.01) < 1e-9 and abs(float(normal) - math.sqrt(2)) < 1e-6
    gamma = torch.full((500,), 0.02, dtype=torch.float64)
    plus, minus = sign_terms(sphere, on, n, gamma, k=100.0)
    sig = 1 / (1 + math.exp(-2.0))  # sigmoid(k * gamma)
    assert abs(float(plus) - (sig - 1) ** 2) < 1e-9 and abs(float(minus) - (1 - sig) ** 2) < 1e-9
    # Flipped normals (an inside-out fit) are what the sign terms punish.
    plus_f, minus_f = sign_terms(sphere, on, -n, gamma, k=100.0)
    assert float(plus_f) > 10 * float(plus) and float(minus_f) > 10 * float(minus)


def test_mesh_normals_for_fitting_equal_the_gradient_inside_triangles(posed_output):
    field = MeshField(posed_output.vertices[0].double(), posed_output.faces)
    from humanfield.geometry import sample_surface

    g = torch.Generator().manual_seed(1)
    pts, nrm, _, _ = sample_surface(posed_output.vertices[0].double(), posed_output.faces, 300, generator=g)
    q = (pts + 0.002 * nrm)[None]
    sdf, normal = field.sdf_and_normal(q)
    p = q.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(field(p, with_semantics=False).sdf.sum(), p)
    cos = (normal[0] * grad[0]).sum(-1)
    assert float((cos > 0.9999).double().mean()) > 0.9  # equal away from edges
    assert torch.allclose(sdf, field(q, with_semantics=False).sdf)


def test_unsigned_mesh_distances_equal_the_signed_ones_in_magnitude_and_gradient(posed_output):
    """``sdf_and_normal(unsigned=True)`` (no winding number) against the signed query: |sdf|
    and its gradient in the vertices agree, the normals are the same triangles'."""
    v = posed_output.vertices[0].double().clone().requires_grad_(True)
    g = torch.Generator().manual_seed(2)
    lo, hi = v.detach().min(0).values, v.detach().max(0).values
    q = (lo + (hi - lo) * torch.rand(400, 3, generator=g, dtype=torch.float64))[None]
    grads = []
    for unsigned in (False, True):
        field = MeshField(v, posed_output.faces)
        s, n = field.sdf_and_normal(q, unsigned=unsigned)
        (gv,) = torch.autograd.grad(s.abs().sum(), v)
        grads.append((s.detach(), n.detach(), gv))
    (s0, n0, g0), (s1, n1, g1) = grads
    assert (s0 < 0).any() and (s1 >= 0).all()  # points inside the body, and no sign in the unsigned query
    # Near-ties (two triangles within float32 of each other) may be settled either way: the
    # same distances to 1e-7 m, the same gradient but for those few vertices.
    assert torch.allclose(s0.abs(), s1, atol=1e-7)
    assert float((g0 - g1).norm() / g0.norm()) < 0.01 and float(((g0 - g1).norm(dim=-1) > 1e-9).double().mean()) < 0.01
    # where the closest point is on an edge or a vertex, either triangle there may be named
    assert float(((n0 - n1).norm(dim=-1) < 1e-9).double().mean()) > 0.8


def test_the_visible_term_equals_a_brute_force_one(posed_output):
    """The single-view visible term (facing vertices' nearest data point by a k-d tree) against
    all-pairs distances: the same value and the same gradient in the vertices."""
    from humanfield.fit.objectives import robust
    from humanfield.fit.scan import _visible_term
    from humanfield.geometry.triangles import vertex_normals

    g = torch.Generator().manual_seed(3)
    v0 = posed_output.vertices.double()
    faces = posed_output.faces
    x = v0[:, torch.randint(v0.shape[1], (700,), generator=g)] + 0.01 * torch.randn(1, 700, 3, generator=g, dtype=torch.float64)
    idx = torch.randint(v0.shape[1], (500,), generator=g)
    view = torch.tensor([[0.3, -3.0, 1.0]], dtype=torch.float64)

    def brute(v):
        vs = v[:, idx]
        n = vertex_normals(v, faces)[:, idx]
        facing = ((n * (view[:, None] - vs)).sum(-1) > 0).to(vs.dtype).detach()
        dd = torch.cdist(vs, x).min(dim=2).values
        return (facing * robust(dd, 0.03)).sum(1) / facing.sum(1).clamp_min(1)

    out = []
    for fn in (brute, lambda v: _visible_term(v, faces, idx, view, x, 0.03)):
        v = v0.clone().requires_grad_(True)
        val = fn(v)
        (gv,) = torch.autograd.grad(val.sum(), v)
        out.append((val.detach(), gv))
    assert float(out[0][0]) > 0
    assert torch.allclose(out[0][0], out[1][0], atol=1e-12) and torch.allclose(out[0][1], out[1][1], atol=1e-12)


def test_pose_prior_is_zero_on_sampled_poses_and_grows_outside(body_model):
    prior = HandSetPosePrior(body_model, rest_weight=0.0)
    poses = sample_bodies(body_model, 16, seed=4).body_pose
    assert float(prior(poses).max()) < 1e-8
    bad = poses.clone()
    j = body_model.joint_names.index("upperleg01.L")
    bad[:, j, 0] = -3.0  # a hip flexed far past its range
    assert (prior(bad) > 1.0).all()
    knee = body_model.joint_names.index("lowerleg01.L")
    twisted = poses.clone()
    twisted[:, knee] += torch.tensor([0.0, 0.0, 0.5])  # off the hinge axis
    assert (prior(twisted) > prior(poses) + 0.01).all()


def test_the_scan_prior_holds_real_motion_that_the_hand_set_boxes_forbid(body_model):
    from humanfield.data.poses import load_pose_set, motion_limits
    from humanfield.fit.scan import default_scan_prior

    idx, lo, hi = motion_limits(body_model)
    # Independent reference: the quantiles by sorting, on the training frames and their mirrors.
    from humanfield.data.poses import mirror

    ps = load_pose_set("train")
    p = ps.params()
    both = torch.cat([p.body_pose, mirror(p, ps.joint_names, torch.ones(len(ps), dtype=torch.bool)).body_pose])
    j = body_model.joint_names.index("clavicle.L")
    col = both[:, j, 1].sort().values
    k = idx.index(j)
    assert float(lo[k, 1]) == pytest.approx(float(col[int(0.01 * (len(col) - 1))]), abs=0.02)
    assert float(hi[k, 1]) == pytest.approx(float(col[int(0.99 * (len(col) - 1))]), abs=0.02)
    # Held-out subjects' poses: the widened prior is (nearly) flat on them, the hand-set one is not.
    test = load_pose_set("test").body_pose[::50].clone()
    test[:, [i for i, n in enumerate(body_model.joint_names) if n.startswith("toe")]] = 0.0  # not fitted: toes stay at rest
    wide, hand = default_scan_prior(body_model), HandSetPosePrior(body_model)
    pw = wide.penalty(test) - wide.rest_weight * (test[:, wide.free] ** 2).sum((1, 2))
    ph = hand.penalty(test) - hand.rest_weight * (test[:, hand.free] ** 2).sum((1, 2))
    assert float(pw.median()) < 0.01 and float(ph.median()) > 0.5
    assert float(ph.median()) > 50 * float(pw.median())
    # Its boxes hold the hand-set ones, so the sampler's poses stay free of penalty too.
    sampled = sample_bodies(body_model, 16, seed=4).body_pose
    assert float((wide.penalty(sampled) - wide.rest_weight * (sampled[:, wide.free] ** 2).sum((1, 2))).max()) < 1e-8
    assert "neck03" in [body_model.joint_names[i] for i in wide.free]  # driven by the motion, so fitted


def test_unit_guess_and_observation_cleaning(tmp_path):
    assert guess_units(1.7) == "m" and guess_units(170.0) == "cm" and guess_units(1700.0) == "mm"
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [np.nan, 0, 0], [2, 0, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2], [0, 1, 5], [0, 4, 1], [1, 2, 0]])
    mesh, notes = clean_mesh(v, f, "t")
    assert mesh.faces.shape[0] == 4 and mesh.vertices.shape[0] == 4  # NaN, degenerate, duplicate gone
    assert len(notes) == 3
    # A plane's PCA normals are +-z.
    g = torch.Generator().manual_seed(0)
    pts = torch.cat([torch.rand(400, 2, generator=g, dtype=torch.float64), torch.zeros(400, 1, dtype=torch.float64)], 1)
    assert torch.allclose(estimate_normals(pts)[:, 2].abs(), torch.ones(400, dtype=torch.float64), atol=1e-9)
    (tmp_path / "empty.ply").write_bytes(b"")
    (tmp_path / "junk.obj").write_text("this is not a mesh\n")
    (tmp_path / "few.xyz").write_text("\n".join("%f %f %f" % tuple(np.random.rand(3)) for _ in range(20)))
    (tmp_path / "nan.xyz").write_text("\n".join(["nan 0 0"] * 300))
    for name in ("empty.ply", "junk.obj", "few.xyz", "nan.xyz"):
        with pytest.raises(ValueError):
            load_observation(tmp_path / name)
    with pytest.raises(FileNotFoundError):
        load_observation(tmp_path / "missing.ply")


@pytest.fixture(scope="module")
def scan(body_model):
    from humanfield.data.synthetic import make_scan

    return make_scan(body_model, 2, "naked", resolution=128)


@pytest.fixture(scope="module")
def cli_fit(tmp_path_factory, body_model, scan):
    """``humanfield fit-scan`` of the module's scan once (effort 0.3, residual at 64^3), shared
    by the tests of what it recovers and what it writes."""
    from humanfield.cli.main import main
    from humanfield.io import save_mesh

    d = tmp_path_factory.mktemp("cli_fit")
    save_mesh(scan.mesh, d / "scan.ply")
    out = d / "fit"
    assert main(["fit-scan", str(d / "scan.ply"), "--out", str(out), "--effort", "0.3", "--resolution", "64", "--retries", "0"]) == 0
    return out


def test_fit_recovers_a_synthetic_scan_in_a_random_frame(body_model, scan, cli_fit):
    from humanfield.body import BodyParams
    from humanfield.geometry.transform import Similarity

    assert scan.to_scan.scale != 1.0 or not torch.allclose(scan.to_scan.R, torch.eye(3, dtype=torch.float64))
    rep = json.loads((cli_fit / "report.json").read_text())
    to_body = Similarity.from_dict(rep["to_body"])
    # the user can see which start placed the body (the CLI's default) and whether the search stepped in
    assert rep["start"] == "learned" and rep["learned_start"]["kept"]
    assert rep["converged"] or "fallback" in rep  # a learned fit that left data unexplained ran the search
    with torch.no_grad():
        vertices = body_model(BodyParams.load_json(cli_fit / "params.json")).vertices[0].double()
    back = scan.to_scan.inverse().compose(to_body.inverse())
    v = back.apply(vertices)
    pve = float((v - scan.vertices).norm(dim=-1).mean())
    assert pve < 0.015, pve  # 11.1 mm with the learned start at step 6,500 (10.7 with the search), 2026-12-22
    # The recovered frame undoes the scan's units and rotation.
    assert abs(to_body.scale * scan.to_scan.scale - 1) < 1e-9
    est = to_body.R @ scan.to_scan.R  # ~ the identity up to the body's own yaw, now in the params
    assert abs(float(est[2, 2]) - 1) < 0.05  # the up axis is found


def test_partial_cloud_fit_with_outliers(body_model, scan):
    from humanfield.data.synthetic import partial_view

    pts, sensor = partial_view(scan, yaw_deg=30.0, size=128, outliers=0.02)
    obs = points_observation(pts)
    # 8 hypotheses, 2 carried into the pose stage, 60 / 30 steps: 53 s here instead of 78 s
    # for the fitter's 16 / 4 and this test's former 90 / 40 (PVE 14.8 mm either way).
    config = FitConfig(partial=True, robust_scale=0.03, viewpoint=tuple(sensor.tolist()), hypotheses=8, starts=2, iters_pose=60, iters_full=30,
                       retries=0)  # fmt: skip
    r = fit_body(body_model, obs, config)
    v = scan.to_scan.inverse().compose(r.to_body.inverse()).apply(r.vertices.double())
    pve = float((v - scan.vertices).norm(dim=-1).mean())
    assert pve < 0.025, pve


def test_residual_layer_learns_clothes_and_moves_with_the_body(body_model):
    from humanfield.data.synthetic import make_scan
    from humanfield.extract import extract_mesh
    from humanfield.fit.pipeline import surface_metrics
    from humanfield.geometry.mesh import Mesh

    dressed = make_scan(body_model, 1, "dressed", resolution=96, noise=0.0, frame="body")
    with torch.no_grad():
        out = body_model(dressed.params)
    body = MeshField.from_body(out)
    # Untrained, the layer is the body itself.
    probe = torch.randn(1, 2000, 3, generator=torch.Generator().manual_seed(0)) * 0.5
    assert torch.allclose(ResidualField(body, ResidualMLP())(probe).sdf, body(probe).sdf, atol=1e-6)
    mlp, _ = fit_residual(body, dressed.mesh.vertices.float(), dressed.mesh.faces, ResidualTrainConfig(surface_samples=60000, space_samples=15000, steps=800, batch=2048))
    surf = extract_mesh(ResidualField(body, mlp), 96).mesh
    m_res = surface_metrics(dressed.mesh, surf, samples=20000)
    m_body = surface_metrics(dressed.mesh, Mesh(out.vertices[0], out.faces), samples=20000)
    assert m_res["chamfer_l2_x1e-3"] < 0.5 * m_body["chamfer_l2_x1e-3"], (m_res, m_body)
    # Repose: a new pose of the same body carries the garment along (it stays within the
    # garment thickness of the new body, not where the old body was).
    new = sample_bodies(body_model, 1, seed=9, config=SamplerConfig(pose_scale=0.6))
    new = type(new)(new.global_orient, new.body_pose, new.transl, dressed.params.shape)
    with torch.no_grad():
        new_body = MeshField.from_body(body_model(new))
    moved = extract_mesh(ResidualField(new_body, mlp), 96).mesh
    s = new_body(moved.vertices[None].float(), with_semantics=False).sdf[0]
    inside_band = ((s > -0.006) & (s < dressed.max_offset + 0.012)).double().mean()
    assert float(inside_band) > 0.95, float(inside_band)
    # Saved and loaded (safetensors), the layer gives the same field.
    import tempfile, pathlib  # noqa: E401

    with tempfile.TemporaryDirectory() as d:
        mlp.save(pathlib.Path(d) / "r.safetensors")
        again = ResidualMLP.load(pathlib.Path(d) / "r.safetensors")
    assert torch.allclose(ResidualField(body, again)(probe).sdf, ResidualField(body, mlp)(probe).sdf)


def test_similarity_round_trip():
    t = Similarity(0.001, rotation_about((1, 2, 3), 0.7), torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64))
    x = torch.randn(20, 3, dtype=torch.float64)
    assert torch.allclose(t.inverse().apply(t.apply(x)), x, atol=1e-12)
    u = Similarity(3.0, rotation_about((0, 0, 1), 1.0), torch.zeros(3, dtype=torch.float64))
    assert torch.allclose(u.compose(t).apply(x), u.apply(t.apply(x)), atol=1e-12)
    assert torch.allclose(Similarity.from_dict(json.loads(json.dumps(t.to_dict()))).apply(x), t.apply(x))


def test_cli_fit_scan_then_repose(tmp_path, body_model, scan, cli_fit):
    from humanfield.cli.main import main
    from humanfield.io import load_mesh

    out = cli_fit
    for name in ("params.json", "body.ply", "report.json", "preview.png"):
        assert (out / name).is_file(), name
    rep = json.loads((out / "report.json").read_text())
    for key in ("seconds", "body_vs_data", "dressed_vs_data", "frame", "to_body", "residual_kept"):
        assert key in rep
    # The residual surface is written only when it is nearer the data than the body (at this
    # low effort it often is not); either way the report says which and why.
    kept = rep["residual_kept"]
    assert (out / "dressed.ply").is_file() == kept and (out / "residual.safetensors").is_file() == kept
    worse = rep["dressed_vs_data"]["p2s_m"] > rep["body_vs_data"]["p2s_m"]
    assert worse != kept and (kept or any("dropped" in n for n in rep["notes"]))
    assert {"p2s_m", "s2p_m", "chamfer_l2_x1e-3", "normal_consistency"} <= set(rep["body_vs_data"])
    # body.ply is in the scan's own frame and units: it overlaps the scan.
    body = load_mesh(out / "body.ply")
    lo, hi = scan.mesh.vertices.amin(0), scan.mesh.vertices.amax(0)
    blo, bhi = body.vertices.double().amin(0), body.vertices.double().amax(0)
    assert float(((bhi - blo) - (hi - lo)).abs().max()) < 0.15 * float((hi - lo).max())
    assert float((blo - lo).abs().max()) < 0.15 * float((hi - lo).max())
    assert main(["repose", str(out), "--shape", '{"weight": 0.9}', "--out", str(tmp_path / "heavy.ply"), "--resolution", "64"]) == 0
    assert load_mesh(tmp_path / "heavy.ply").num_vertices > 1000


def test_cli_fit_bad_input(tmp_path, capsys):
    from humanfield.cli.main import main

    np.savetxt(tmp_path / "few.xyz", np.random.rand(50, 3))
    assert main(["fit-points", str(tmp_path / "few.xyz"), "--out", str(tmp_path / "a")]) == 2
    assert not (tmp_path / "a").exists()
    assert main(["fit-scan", str(tmp_path / "few.xyz"), "--out", str(tmp_path / "b")]) == 2
    (tmp_path / "bad.ply").write_text("ply\nformat nonsense\n")
    assert main(["fit-scan", str(tmp_path / "bad.ply"), "--out", str(tmp_path / "c")]) == 2
    assert main(["repose", str(tmp_path), "--out", str(tmp_path / "d.ply")]) == 2
    err = capsys.readouterr().err
    assert err.count("error:") == 4 and not any((tmp_path / n).exists() for n in ("b", "c", "d.ply"))


def test_cli_fit_scan_in_the_local_shape_space_then_reshape(tmp_path, scan):
    from humanfield.body import BodyParams
    from humanfield.body.model import LOCAL_SHAPE
    from humanfield.cli.main import main
    from humanfield.io import load_mesh, save_mesh

    save_mesh(scan.mesh, tmp_path / "scan.ply")
    out = tmp_path / "fit"
    args = ["fit-scan", str(tmp_path / "scan.ply"), "--out", str(out), "--effort", "0.2", "--retries", "0", "--no-residual", "--shape-space", "local"]
    assert main(args) == 0
    params = BodyParams.load_json(out / "params.json")
    assert params.model == "anny-local" and params.shape.shape[1] == 6 + len(LOCAL_SHAPE)
    rep = json.loads((out / "report.json").read_text())
    assert rep["body_vs_data"]["p2s_m"] < 0.02
    # A local modifier by name reshapes the fitted person (repose reloads the model named).
    arm = '{"measure-upperarm-length-incr": 0.9}'
    assert main(["repose", str(out), "--shape", arm, "--out", str(tmp_path / "long_arms.ply"), "--resolution", "64"]) == 0
    assert load_mesh(tmp_path / "long_arms.ply").num_vertices > 1000
