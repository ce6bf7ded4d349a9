"""The shared fitting solver, the free-space term, frame hypotheses and fit failure reports."""

import math

import numpy as np
import pytest
import torch

from humanfield.body import BodyParams
from humanfield.fields import SphereField
from humanfield.fit.objectives import free_space_term, robust
from humanfield.fit.solver import Hypotheses, Stage, solve


def _joint_term(target):
    def term(ctx):
        return ((ctx.output.joints - target) ** 2).sum(-1).mean(-1)

    return term


def test_solver_recovers_known_translations_and_ranks_hypotheses(body_model):
    # Truth: two bodies, the same pose, moved by known translations; starts at the origin.
    b = 3
    pose = torch.zeros(b, body_model.num_joints, 3)
    shape = torch.full((b, body_model.num_shape), 0.5)
    truth = torch.tensor([[0.1, -0.2, 0.05], [-0.3, 0.1, 0.0], [0.0, 0.0, 0.4]])
    with torch.no_grad():
        target = body_model(BodyParams(torch.zeros(b, 3), pose, truth, shape)).joints
    hyp = Hypotheses(body_model, torch.zeros(b, 3), torch.zeros(b, 3), pose, shape, labels=["a", "b", "c"])
    hyp.tags["id"] = torch.arange(b)
    terms = {"joints": _joint_term(target)}
    st = Stage("t", ("transl",), {"joints": 1.0}, iters=300, lr=0.02, eta_min=0.01)
    out, rep = solve(hyp, st, terms, {})
    assert torch.allclose(out.transl.detach(), truth, atol=2e-3)
    assert rep.steps == 300 and len(rep.losses) == 3

    # keep: the lowest losses first, tags and labels follow.
    hyp2 = Hypotheses(body_model, torch.zeros(b, 3), truth * torch.tensor([[0.0], [1.0], [0.5]]), pose, shape, labels=["far", "exact", "half"])
    hyp2.tags["id"] = torch.arange(b)
    out2, rep2 = solve(hyp2, Stage("rank", ("transl",), {"joints": 1.0}, iters=0, keep=2), terms, {})
    assert rep2.kept == ["exact", "half"] and out2.labels == ["exact", "half"] and out2.tags["id"].tolist() == [1, 2]
    assert rep2.losses[0] < 1e-10 < rep2.losses[1]


def test_solver_stops_early_once_the_loss_stops_falling(body_model):
    pose = torch.zeros(1, body_model.num_joints, 3)
    shape = torch.full((1, body_model.num_shape), 0.5)
    with torch.no_grad():
        target = body_model(BodyParams(torch.zeros(1, 3), pose, torch.zeros(1, 3), shape)).joints
    hyp = Hypotheses(body_model, torch.zeros(1, 3), torch.full((1, 3), 0.05), pose, shape)
    _, rep = solve(hyp, Stage("t", ("transl",), {"joints": 1.0}, iters=2000, lr=0.01, patience=10, tol=1e-3), {"joints": _joint_term(target)}, {})
    assert 20 <= rep.steps < 2000 and rep.losses[0] < 1e-5


def test_latent_hypotheses_decode_through_the_prior(body_model):
    from humanfield.models.pose_prior import load_pose_prior

    prior = load_pose_prior(body_model)
    pose = prior.sample(2, seed=3)
    hyp = Hypotheses(body_model, torch.zeros(2, 3), torch.zeros(2, 3), pose, torch.full((2, body_model.num_shape), 0.5), free=prior.free, prior=prior)
    with torch.no_grad():
        assert torch.allclose(hyp.body_pose(), prior.decode(prior.encode(pose)), atol=1e-6)
    assert set(hyp.leaves(("pose", "delta"))) == {"pose", "delta"}
    with pytest.raises(ValueError):
        hyp.leaves(("elbow",))


def _central_free_space(shift: float, radius: float, sensor_y: float, margin: float, depth: float, scale: float) -> float:
    """Mean robust depth inside the body sphere (centre 0, ``radius``) of points on the ray
    along +y that stop margin..margin+depth before the data's front point (a sphere of the
    same radius centred at y = shift), by quadrature of the closed form."""
    front = shift - radius  # y of the observed point
    u = np.linspace(margin, margin + depth, 200001)
    y = front - u  # samples between the sensor (y = sensor_y < front) and the point
    inside = np.clip(radius - np.abs(y), 0, None)
    rho = scale * inside**2 / (inside**2 + scale**2)
    return float(rho.mean())


@pytest.mark.parametrize("shift", [0.0, 0.1, 0.2, -0.1])
def test_free_space_term_on_an_analytic_sphere(shift):
    r, sensor = 0.3, torch.tensor([0.0, -2.0, 0.0], dtype=torch.float64)
    body = SphereField(torch.zeros(3, dtype=torch.float64), torch.tensor(r, dtype=torch.float64))
    point = torch.tensor([[0.0, shift - r, 0.0]], dtype=torch.float64).repeat(4000, 1)  # the front of the seen sphere
    g = torch.Generator().manual_seed(0)
    got = float(free_space_term(body, sensor, point, per_ray=50, generator=g))
    want = _central_free_space(shift, r, -2.0, 0.02, 0.3, 0.03)
    assert abs(got - want) < 0.02 * want + 1e-7, (got, want)
    if shift <= 0:  # the body lies behind what was seen or on it: nothing was looked through
        assert got < 1e-9
    else:
        assert got > 1e-4


def test_free_space_term_pushes_the_body_away_from_the_sensor():
    r = 0.3
    centre = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    body = SphereField(centre, torch.tensor(r, dtype=torch.float64))
    g = torch.Generator().manual_seed(1)
    dirs = torch.nn.functional.normalize(torch.randn(500, 3, generator=g, dtype=torch.float64), dim=-1)
    dirs = dirs[dirs[:, 1] < -0.3]  # the cap facing the sensor
    seen = torch.tensor([0.0, 0.15, 0.0], dtype=torch.float64) + r * dirs  # the true sphere lies 15 cm farther
    loss = free_space_term(body, torch.tensor([0.0, -2.0, 0.0], dtype=torch.float64), seen, generator=g)
    (grad,) = torch.autograd.grad(loss, centre)
    assert float(grad[1]) < 0  # descending moves the centre to +y, away from the sensor
    assert abs(float(grad[0])) < 0.2 * abs(float(grad[1]))


def test_robust_matches_its_closed_form():
    x = torch.tensor([0.0, 0.01, 0.1, 10.0])
    assert torch.allclose(robust(x, 0.05), 0.05 * x**2 / (x**2 + 0.05**2))


def test_pose_starts_rebuild_matches_the_shipped_file(body_model):
    from humanfield.data.poses import build_pose_starts, load_pose_starts

    shipped = load_pose_starts()
    again = build_pose_starts(body_model, count=int((shipped["kind"] == "spread").sum()))
    assert list(again["kind"]) == list(shipped["kind"])
    assert np.array_equal(again["clip"], shipped["clip"]) and np.array_equal(again["frame"], shipped["frame"])
    assert np.allclose(again["body_pose"], shipped["body_pose"], atol=1e-6)
    assert set(shipped["subject"]) <= {"01", "03", "07", "131", "135"}  # training subjects only


def test_residual_offsets_are_capped(body_model, posed_output):
    from humanfield.fields import MeshField
    from humanfield.fields.residual import ResidualField

    body = MeshField.from_body(posed_output)

    class Blob(torch.nn.Module):  # a layer that wants the surface 50 cm out everywhere
        def forward(self, s, c):
            return s - 0.5

    field = ResidualField(body, Blob(), max_offset=0.1)
    q = posed_output.vertices[0][::97][None].float()
    assert torch.allclose(field(q, with_semantics=False).sdf, body(q, with_semantics=False).sdf - 0.1, atol=1e-6)


def _rot(axis, angle):
    from humanfield.geometry.transform import rotation_about

    return rotation_about(axis, angle)


def test_frame_hypotheses_find_the_up_axis_in_all_24_axis_frames(body_model):
    """24 axis-aligned frames (and a random one): the best hypothesis takes the scan's up to
    the body's up and its units right."""
    from humanfield.data.synthetic import make_scan
    from humanfield.fit.scan import FitConfig, frame_candidates
    from humanfield.geometry.mesh import Mesh
    from humanfield.geometry.transform import Similarity
    from humanfield.observe import scan_observation

    scan = make_scan(body_model, 5, "naked", resolution=96, frame="body")
    rots = []
    for up in [(0, 0, 1), (0, 0, -1), (1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0)]:
        R_up = torch.eye(3, dtype=torch.float64)
        u = torch.tensor(up, dtype=torch.float64)
        if up[2] != 1:  # rotate +Z to u
            axis = torch.linalg.cross(torch.tensor([0.0, 0, 1], dtype=torch.float64), u)
            R_up = _rot(axis if float(axis.norm()) > 0 else (1.0, 0.0, 0.0), math.pi if up[2] == -1 else math.pi / 2)
        for k in range(4):
            rots.append(R_up @ _rot((0, 0, 1), k * math.pi / 2))
    g = torch.Generator().manual_seed(0)
    q, _ = torch.linalg.qr(torch.randn(3, 3, generator=g, dtype=torch.float64))
    rots.append(q * torch.sign(torch.det(q)))
    # Every frame with the rest-pose hypotheses (the frame search itself); the random frame and
    # one frame per up axis also with the 17 real-motion starts (they must not crowd out the
    # right frame). The full search costs ~2.8 s a frame here, the rest-pose one ~0.4 s.
    rest_only, full = FitConfig(hypotheses=4, pose_starts=False), FitConfig(hypotheses=4)
    for i, R in enumerate(rots):
        to_scan = Similarity(1000.0 if i % 2 else 1.0, R, torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64) * (1000.0 if i % 2 else 1.0))
        obs = scan_observation(Mesh(to_scan.apply(scan.mesh.vertices.double()), scan.mesh.faces), samples=4000)
        cfg = full if i % 4 == 1 or i == len(rots) - 1 else rest_only
        best = frame_candidates(obs, body_model, cfg)[0]
        composed = best["frame"].R.double() @ to_scan.R.double()  # body world -> body world
        assert float(composed[2, 2]) > math.cos(math.radians(30)), (i, best["label"])
        assert abs(best["frame"].scale * to_scan.scale - 1) < 1e-9


def test_limb_repair_finds_the_missed_leg(body_model):
    """Truth: a body whose left leg is posed as one of the real-motion starts; the hypothesis
    is the same body with that leg at rest (a wrong basin). Among the repair variants, the one
    that explains the data best as it is takes the left leg from that start."""
    from humanfield.data.poses import load_pose_starts
    from humanfield.fit.scan import LIMBS, SCAN_TERMS, FitConfig, _limb_library, limb_variants
    from humanfield.fit.solver import evaluate

    names = body_model.joint_names
    starts = torch.from_numpy(load_pose_starts()["body_pose"]).float()
    leg = [names.index(b) for b in LIMBS["left leg"]]
    k = int(starts[:, leg].norm(dim=(1, 2)).argmax())  # the start that moves the left leg most
    truth = torch.zeros(1, body_model.num_joints, 3)
    truth[0, leg] = starts[k, leg]
    shape = torch.full((1, body_model.num_shape), 0.5)
    with torch.no_grad():
        out = body_model(BodyParams(torch.zeros(1, 3), truth, torch.zeros(1, 3), shape))
    pts = out.vertices.float()
    hyp = Hypotheses(body_model, torch.zeros(1, 3), torch.zeros(1, 3), torch.zeros_like(truth), shape, labels=["rest"])
    hyp.tags["frame"] = torch.zeros(1, dtype=torch.long)
    cand = limb_variants(hyp, body_model, _limb_library(body_model, FitConfig()))
    assert all("the other side" in l or " from " in l for l in cand.labels)
    data = {"gen": torch.Generator().manual_seed(0), "pts": pts, "nrm": None, "views": None, "faces": body_model.faces,
            "partial": False, "scale": 0.05, "normal_match": 0.0, "oriented": True, "chamfer_points": 3000, "body_points": 3000}  # fmt: skip
    with torch.no_grad():
        loss = evaluate(cand, SCAN_TERMS, {"chamfer": 1.0}, data)[0]
        base = evaluate(hyp, SCAN_TERMS, {"chamfer": 1.0}, data)[0]
    best = int(loss.argmin())
    assert "left leg" in cand.labels[best] and float(loss[best]) < 0.5 * float(base[0])
    with torch.no_grad():
        got = cand.select([best]).body_pose()[0, leg]
    assert torch.allclose(got, truth[0, leg], atol=1e-5)


def test_wider_search_runs_only_when_the_fit_does_not_converge(monkeypatch):
    """fit_body searches again, wider, only after a fit that left data unexplained, and keeps
    whichever of the two explains more of the data."""
    from humanfield.fit import scan as scan_mod

    calls = []

    def fake_search(model, obs, config, *a, **k):
        calls.append(config.hypotheses)
        wide = config.hypotheses == config.wide_hypotheses if config.wide_hypotheses else False
        far = fars[len(calls) - 1]
        rep = {"converged": far <= config.fail_fraction, "data_far_fraction": far, "data_to_body_m": far / 10, "frame": f"search {len(calls)}",
               "seconds": {"total": 1.0, "full": 0.5}}  # fmt: skip
        return scan_mod.FitResult(None, None, torch.zeros(1, 3), torch.zeros(1, 3, dtype=torch.long), rep | {"wide": wide})

    monkeypatch.setattr(scan_mod, "_fit_search", fake_search)
    fars = [0.01]  # converged: one search
    r = scan_mod.fit_body(None, None, scan_mod.FitConfig())
    assert calls == [16] and "wide_search" not in r.report
    calls.clear()
    fars = [0.2, 0.0]  # not converged, the wide search explains all: kept
    r = scan_mod.fit_body(None, None, scan_mod.FitConfig())
    assert calls == [16, 48] and r.report["wide"] and r.report["wide_search"]["kept"] == "wide"
    assert r.report["seconds"]["total"] == 2.0
    calls.clear()
    fars = [0.2, 0.3]  # the wide search is worse: the first fit stays
    r = scan_mod.fit_body(None, None, scan_mod.FitConfig())
    assert not r.report["wide"] and r.report["wide_search"]["kept"] == "first"
    calls.clear()
    fars = [0.2]  # switched off
    scan_mod.fit_body(None, None, scan_mod.FitConfig(wide_hypotheses=None))
    assert calls == [16]


def test_leaves_a_stage_does_not_move_get_no_gradient(body_model):
    pose = torch.zeros(1, body_model.num_joints, 3)
    shape = torch.full((1, body_model.num_shape), 0.5)
    with torch.no_grad():
        target = body_model(BodyParams(torch.zeros(1, 3), pose, torch.tensor([[0.1, 0.0, 0.0]]), shape)).joints
    seen = []

    def term(ctx):
        seen.append((ctx.params.shape.requires_grad, ctx.params.transl.requires_grad))
        return _joint_term(target)(ctx)

    hyp = Hypotheses(body_model, torch.zeros(1, 3), torch.zeros(1, 3), pose, shape)
    out, _ = solve(hyp, Stage("t", ("transl",), {"joints": 1.0}, iters=5, lr=0.01), {"joints": term}, {})
    assert seen and all(s == (False, True) for s in seen[:-1])  # the last: the no-grad evaluation
    assert float(out.transl.detach()[0, 0]) > 0.01  # it moved towards the target
    assert all(getattr(out, n).requires_grad for n in out.LEAVES)  # restored for the next stage
    assert out.logit.grad is None
