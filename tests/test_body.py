import json

import pytest
import torch

from humanfield.body import PART_NAMES, BodyParams, SamplerConfig, sample_bodies
from humanfield.geometry import rotvec_to_rotmat
from humanfield.geometry.mesh import mesh_topology


def _params(b=1, j=103, s=6, dtype=torch.float32):
    return BodyParams(torch.zeros(b, 3, dtype=dtype), torch.zeros(b, j, 3, dtype=dtype), torch.zeros(b, 3, dtype=dtype), torch.full((b, s), 0.5, dtype=dtype))


@pytest.mark.parametrize(
    "change, message",
    [
        (dict(global_orient=torch.zeros(1, 4)), "global_orient"),
        (dict(body_pose=torch.zeros(2, 103, 3)), "body_pose"),
        (dict(transl=torch.zeros(1, 2)), "transl"),
        (dict(shape=torch.full((1, 6), 1.5)), r"\[0, 1\]"),
        (dict(transl=torch.tensor([[0.0, float("nan"), 0.0]])), "transl contains NaN"),
        (dict(body_pose=torch.zeros(1, 103, 3).index_fill(1, torch.tensor([7]), float("inf"))), "body_pose contains NaN or infinite"),
        (dict(shape=torch.tensor([[0.5, float("nan"), 0.5, 0.5, 0.5, 0.5]])), "shape contains NaN"),
        (dict(shape=torch.tensor([[0.5, -0.01, 0.5, 0.5, 0.5, 0.5]])), r"\[0, 1\], got range \[-0.01, 0.5\]"),
        (dict(shape=torch.full((1, 6), 0.5, dtype=torch.float64)), "dtype"),
        (dict(body_pose=torch.zeros(1, 103, 3, dtype=torch.long)), "floating"),
    ],
)
def test_params_validation(change, message):
    fields = dict(global_orient=torch.zeros(1, 3), body_pose=torch.zeros(1, 103, 3), transl=torch.zeros(1, 3), shape=torch.full((1, 6), 0.5))
    fields.update(change)
    with pytest.raises(ValueError, match=message):
        BodyParams(**fields)


def test_params_json_round_trip(tmp_path, body_model):
    p = sample_bodies(body_model, 3, seed=7)
    path = tmp_path / "p.json"
    p.save_json(path, joint_names=body_model.joint_names)
    q = BodyParams.load_json(path)
    assert q.allclose(p, atol=1e-7)
    assert json.loads(path.read_text())["joint_names"][0] == body_model.joint_names[0]
    q64 = BodyParams.load_json(path, dtype=torch.float64)
    assert q64.dtype == torch.float64 and q64.to(dtype=torch.float32).allclose(p)
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="not a JSON"):
        BodyParams.load_json(tmp_path / "bad.json")
    (tmp_path / "lack.json").write_text('{"transl": [[0, 0, 0]]}')
    with pytest.raises(ValueError, match="lack"):
        BodyParams.load_json(tmp_path / "lack.json")


def test_model_rejects_wrong_joint_count(body_model):
    with pytest.raises(ValueError, match="joints"):
        body_model(_params(j=20))


def test_body_output_contents(body_model, neutral_output):
    o = neutral_output
    v = o.vertices[0]
    assert v.shape == (13348, 3) and o.faces.shape == (26692, 3)
    topo = mesh_topology(o.faces)
    assert topo.watertight and topo.euler == 2
    height = float(v[:, 2].max() - v[:, 2].min())
    assert 1.4 < height < 2.0  # the mean Anny body, metres, Z up
    # Facing -Y: the nose is in front of (more negative y than) the back of the head.
    nose = o.keypoint("coco17", "nose")[0]
    assert nose[1] < v[:, 1].mean()
    # The person's left is +X (facing -Y with Z up).
    assert o.keypoint("coco17", "left_wrist")[0, 0] > 0 > o.keypoint("coco17", "right_wrist")[0, 0]
    assert o.keypoints["coco17"].shape == (1, 17, 3)
    assert o.keypoints["coco_feet"].shape == (1, 23, 3)
    assert o.keypoints["blazepose33"].shape == (1, 33, 3)
    # BlazePose landmarks shared with COCO are the same points.
    for name in ("nose", "left_shoulder", "right_knee", "left_heel"):
        assert torch.equal(o.keypoint("blazepose33", name), o.keypoint("coco_feet", name))
    # Semantics: canonical coordinates in [0, 1]^3 spanning the cube.
    assert o.semantics.min() >= 0 and o.semantics.max() <= 1
    assert torch.allclose(o.semantics.min(0).values, torch.zeros(3)) and torch.allclose(o.semantics.max(0).values, torch.ones(3))
    # Every part is present, and left parts lie at +X.
    counts = torch.bincount(o.part, minlength=len(PART_NAMES))
    assert (counts > 50).all()
    for name in ("hand_l", "foot_l", "upperarm_l", "lowerleg_l"):
        assert v[o.part == PART_NAMES.index(name), 0].mean() > 0.05
        assert v[o.part == PART_NAMES.index(name.replace("_l", "_r")), 0].mean() < -0.05
    assert v[o.part == PART_NAMES.index("head"), 2].mean() > v[o.part == PART_NAMES.index("foot_l"), 2].mean() + 1.0


def test_global_orient_and_transl_are_a_rigid_motion(body_model, neutral_output):
    p = body_model.neutral_params()
    p.global_orient[0] = torch.tensor([0.3, -0.2, 0.5])
    p.transl[0] = torch.tensor([1.0, 2.0, 3.0])
    v = body_model(p).vertices[0]
    rot = rotvec_to_rotmat(p.global_orient[0])
    assert torch.allclose(v, neutral_output.vertices[0] @ rot.T + p.transl[0], atol=1e-5)


def test_float64_and_gradients_for_every_parameter(body_model):
    p = sample_bodies(body_model, 2, seed=1, dtype=torch.float64)
    names = ("global_orient", "body_pose", "transl", "shape")
    for n in names:
        getattr(p, n).requires_grad_(True)
    out = body_model(p)
    assert out.vertices.dtype == torch.float64
    w = torch.randn(out.vertices.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    loss = (out.vertices * w).sum()
    grads = torch.autograd.grad(loss, [getattr(p, n) for n in names])
    for n, g in zip(names, grads):
        assert torch.isfinite(g).all() and g.abs().sum() > 0, n
    # Check one directional derivative per parameter against central finite differences.
    for n, g in zip(names, grads):
        base = getattr(p, n).detach()
        d = torch.zeros_like(base).reshape(-1)
        d[len(d) // 3] = 1.0
        d = d.reshape(base.shape)
        eps = 1e-6
        vals = []
        for sgn in (1, -1):
            fields = {k: getattr(p, k).detach() for k in names}
            fields[n] = base + sgn * eps * d
            vals.append((body_model(BodyParams(**fields)).vertices * w).sum())
        fd = (vals[0] - vals[1]) / (2 * eps)
        assert torch.allclose(fd, (g * d).sum(), rtol=1e-4, atol=1e-6), n


def test_sampler_reproducible_and_plausible(body_model):
    a = sample_bodies(body_model, 64, seed=11)
    b = sample_bodies(body_model, 64, seed=11)
    c = sample_bodies(body_model, 64, seed=12)
    assert a.allclose(b, atol=0) and not a.allclose(c)
    assert (a.shape >= 0).all() and (a.shape <= 1).all()
    age = a.shape[:, body_model.shape_names.index("age")]
    assert 0.5 < (age > 0.62).float().mean() < 0.95  # mostly adults, some children
    # pose_scale = 0 gives the rest pose.
    rest = sample_bodies(body_model, 4, seed=3, config=SamplerConfig(pose_scale=0.0))
    assert torch.allclose(rest.body_pose, torch.zeros_like(rest.body_pose), atol=1e-7)


def test_sampler_knees_never_hyperextend(body_model):
    """Flexion measured about each knee's own hinge axis is never negative."""
    from humanfield.body.sampler import hinge_axes

    p = sample_bodies(body_model, 200, seed=5)
    names = ["root"] + body_model.joint_names
    axes = hinge_axes(names, body_model.rest_joints.double())
    for bone in ("lowerleg01.L", "lowerleg01.R", "lowerarm01.L", "lowerarm01.R"):
        axis, rest_angle = axes[bone]
        theta = (p.body_pose[:, body_model.joint_names.index(bone)].double() @ axis)
        total = theta + rest_angle
        assert (total >= -1e-6).all(), bone
        assert (total <= 2.4 + 1e-6).all(), bone


def test_sampler_is_reproducible_across_processes(body_model):
    """Same seed, same bodies in a fresh interpreter (no dependence on hash randomisation)."""
    import os
    import subprocess
    import sys

    code = (
        "from humanfield.body import load_body_model, sample_bodies;"
        "p = sample_bodies(load_body_model(), 2, seed=5); print(repr(p.body_pose.sum().item()), repr(p.shape.sum().item()))"
    )
    env = dict(os.environ, PYTHONHASHSEED="123")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True).stdout.split()
    p = sample_bodies(body_model, 2, seed=5)
    assert float(out[-2]) == p.body_pose.sum().item() and float(out[-1]) == p.shape.sum().item()


def test_landmarks_only_forward_matches_the_full_forward(body_model):
    from humanfield.body.regressor import LandmarkRegressor

    params = sample_bodies(body_model, 3, seed=11, config=SamplerConfig(pose_scale=1.0))
    params.shape.requires_grad_(True)
    full = body_model(params)
    fast = body_model.landmarks(params)
    # The model's own BlazePose-33: COCO rows pruned to 99.9 % of their mass.
    assert fast.shape == full.keypoints["blazepose33"].shape
    assert float((fast - full.keypoints["blazepose33"]).detach().norm(dim=-1).max()) < 1e-3
    # A sparse vertex regressor: exactly the full forward's combination of the same vertices.
    g = torch.Generator().manual_seed(0)
    idx = torch.randint(full.vertices.shape[1], (5, 4), generator=g)
    w = torch.rand(5, 4, generator=g)
    reg = LandmarkRegressor(idx, w / w.sum(1, keepdim=True), [f"l{k}" for k in range(5)])
    assert torch.allclose(body_model.landmarks(params, reg), reg(full), atol=1e-5)
    # Gradients reach every parameter as through the full forward.
    (gs,) = torch.autograd.grad(body_model.landmarks(params, reg).sum(), params.shape)
    (gf,) = torch.autograd.grad(reg(body_model(params)).sum(), params.shape)
    assert torch.allclose(gs, gf, atol=1e-4, rtol=1e-3)


def test_local_shape_dimensions_match_annys_own_model():
    import anny

    from humanfield.body import load_body_model
    from humanfield.body.model import LOCAL_SHAPE

    m = load_body_model("anny-local")
    base = load_body_model("anny")
    assert m.name == "anny-local" and m.shape_names[:6] == base.shape_names
    assert sorted(m.shape_names[6:]) == sorted(LOCAL_SHAPE)
    g = torch.Generator().manual_seed(3)
    params = m.neutral_params(2, dtype=torch.float64)
    params.shape[:] = 0.2 + 0.6 * torch.rand(params.shape.shape, generator=g, dtype=torch.float64)
    ours = m(params).vertices
    # anny itself, arguments by name (local changes in [-1, 1]), rest pose at the origin.
    ref_model = anny.Anny(local_changes=list(LOCAL_SHAPE)).to(dtype=torch.float64)
    pheno = {n: params.shape[:, i] for i, n in enumerate(m.shape_names[:6])}
    local = {n: 2 * params.shape[:, 6 + i] - 1 for i, n in enumerate(m.shape_names[6:])}
    ref = ref_model(phenotype_kwargs=pheno, local_changes_kwargs=local)["vertices"][:, m._keep]
    assert torch.allclose(ours, ref, atol=1e-9)
    # The local dimensions move the body, and 0.5 is the unmodified one.
    flat = m.neutral_params(2, dtype=torch.float64)
    flat.shape[:, :6] = params.shape[:, :6]
    plain = BodyParams(flat.global_orient, flat.body_pose, flat.transl, params.shape[:, :6], model="anny")
    assert torch.allclose(m(flat).vertices, base(plain).vertices, atol=1e-9)
    assert float((ours - m(flat).vertices).norm(dim=-1).max()) > 0.01


def test_local_shape_explains_a_body_the_phenotypes_cannot():
    # A body with random local modifiers, its pose known: a shape-only fit of its vertices
    # through the phenotypes alone stays centimetres off, with the local dimensions it closes in.
    from humanfield.body import load_body_model

    local, plain = load_body_model("anny-local"), load_body_model("anny")
    g = torch.Generator().manual_seed(4)
    truth = local.neutral_params(1)
    truth.shape[0, 6:] = (0.5 + 0.15 * torch.randn(len(local.local_names), generator=g)).clamp(0.1, 0.9)
    target = local(truth).vertices.detach()

    def fit(model):
        logit = torch.zeros(1, model.num_shape, requires_grad=True)
        opt = torch.optim.Adam([logit], lr=0.05)
        for _ in range(150):
            p = BodyParams(truth.global_orient, truth.body_pose, truth.transl, torch.sigmoid(logit), model=model.name)
            err = (model(p).vertices - target).norm(dim=-1).mean()
            opt.zero_grad()
            err.backward()
            opt.step()
        return float(err.detach())

    e_plain, e_local = fit(plain), fit(local)
    assert e_plain > 0.004 and e_local < 0.5 * e_plain


def test_forward_in_steps_equals_annys_own_forward_and_reuses_a_fixed_shape(body_model):
    from humanfield.geometry.rotations import rigid_to_homogeneous, rotvec_to_rotmat

    params = sample_bodies(body_model, 2, seed=21, config=SamplerConfig(pose_scale=1.0))
    base = body_model._model(torch.float32)
    root = rigid_to_homogeneous(rotvec_to_rotmat(params.global_orient), params.transl)
    pose = torch.cat([root[:, None], rigid_to_homogeneous(rotvec_to_rotmat(params.body_pose))], dim=1)
    ref = base(pose_parameters=pose, **body_model._shape_kwargs(params.shape))  # anny's forward, untouched
    keep = body_model._keep
    # A fixed shape: the rest body is computed once and kept; the sliced (landmarks-only)
    # models are shallow copies of the full one and must not be served its rest body.
    body_model.landmarks(params)
    for _ in range(2):
        out = body_model(params)
        assert torch.equal(out.vertices, ref["vertices"][:, keep]) and torch.equal(out.joints, ref["bone_poses"][..., :3, 3])
    fast = body_model.landmarks(params)
    assert float((fast - out.keypoints["blazepose33"]).norm(dim=-1).max()) < 1e-3
    # A shape that needs gradients is recomputed with them, the same numbers; pose gradients
    # agree between the kept and the recomputed rest body.
    shape = params.shape.clone().requires_grad_(True)
    orient = params.global_orient.clone().requires_grad_(True)
    moving = BodyParams(orient, params.body_pose, params.transl, shape, body_model.name)
    v = body_model(moving).vertices
    assert torch.equal(v.detach(), ref["vertices"][:, keep])
    g_shape, g_orient = torch.autograd.grad(v.square().sum(), [shape, orient])
    assert float(g_shape.abs().max()) > 0
    orient2 = params.global_orient.clone().requires_grad_(True)
    (g_orient2,) = torch.autograd.grad(body_model(BodyParams(orient2, params.body_pose, params.transl, params.shape, body_model.name)).vertices.square().sum(), orient2)
    assert torch.allclose(g_orient, g_orient2, rtol=1e-5, atol=1e-5)


def test_a_vertex_subset_equals_the_full_forwards_vertices_and_gradients(body_model):
    params = sample_bodies(body_model, 2, seed=12, config=SamplerConfig(pose_scale=1.0))
    params.body_pose.requires_grad_(True)
    params.shape.requires_grad_(True)
    idx = torch.randint(body_model.faces.max() + 1, (700,), generator=torch.Generator().manual_seed(1))  # repeats too
    sub = body_model.vertices_at(params, idx)
    full = body_model(params).vertices[:, idx]
    assert sub.shape == full.shape and torch.allclose(sub, full, atol=1e-5)
    w = torch.randn(sub.shape, generator=torch.Generator().manual_seed(2))
    gs = torch.autograd.grad((w * body_model.vertices_at(params, idx)).sum(), (params.body_pose, params.shape))
    gf = torch.autograd.grad((w * body_model(params).vertices[:, idx]).sum(), (params.body_pose, params.shape))
    for a, b in zip(gs, gf):
        assert torch.allclose(a, b, atol=1e-4, rtol=1e-3)


@pytest.mark.parametrize("joints", ["imphmr", "left arm"])
def test_reduced_landmarks_equal_the_body_models_landmarks(body_model, joints):
    # The reduced kinematics (only the driven joints' chain, the rest folded into constants)
    # against the body model's own landmarks, values and gradients, for random shapes and poses.
    from humanfield.body.reduced import ReducedLandmarks
    from humanfield.body.regressor import default_landmarks
    from humanfield.models.imphmr import POSE_JOINTS

    names = list(POSE_JOINTS) if joints == "imphmr" else ["upperarm01.L", "lowerarm01.L", "wrist.L"]
    g = torch.Generator().manual_seed(3)
    B, J = 3, len(names)
    shape = torch.rand(B, 6, generator=g)
    root_v = (0.8 * torch.randn(B, 3, generator=g)).requires_grad_()
    local_v = (0.4 * torch.randn(B, J, 3, generator=g)).requires_grad_()
    reg = default_landmarks(body_model)
    red = ReducedLandmarks(body_model, shape, reg, names)
    got = red(rotvec_to_rotmat(root_v), rotvec_to_rotmat(local_v))
    idx = torch.tensor([body_model.joint_names.index(n) for n in names])
    pose = torch.zeros(B, body_model.num_joints, 3).index_copy(1, idx, local_v)
    want = body_model.landmarks(BodyParams(root_v, pose, torch.zeros(B, 3), shape), regressor=reg).float()
    assert got.shape == want.shape == (B, len(reg.names), 3)
    assert float((got - want).abs().max()) < 1e-5
    w = torch.randn(got.shape, generator=g)
    g1 = torch.autograd.grad((got * w).sum(), [root_v, local_v])
    g2 = torch.autograd.grad((want * w).sum(), [root_v, local_v])
    for a, b in zip(g1, g2):
        assert float((a - b).abs().max()) < 1e-4 * float(b.abs().max()) + 1e-5
    with pytest.raises(ValueError, match="twice"):
        ReducedLandmarks(body_model, shape, reg, names + names[:1])
    # Another pose parameterization is refused with a way out, not computed wrongly.
    import copy

    real = body_model._sliced

    def sliced_world(*a):
        m = copy.copy(real(*a))
        m.pose_parameterization = "world"
        return m

    body_model._sliced = sliced_world
    try:
        with pytest.raises(NotImplementedError, match="ik-steps 0"):
            ReducedLandmarks(body_model, shape, reg, names)
    finally:
        del body_model._sliced
    # The closed-form Jacobian against forward-mode differentiation of the landmarks, for
    # turns exp(d) @ root and local @ exp(d).
    from torch.func import jacfwd

    R0, L0 = rotvec_to_rotmat(root_v.detach()), rotvec_to_rotmat(local_v.detach())
    lm, jac = red.jacobian(R0, L0)

    def f(d):
        return red(rotvec_to_rotmat(d[:, :3]) @ R0, L0 @ rotvec_to_rotmat(d[:, 3:].reshape(B, J, 3)))

    full = jacfwd(f)(torch.zeros(B, 3 * (J + 1)))  # (B, K, 3, B, n): bodies are independent
    ref = torch.stack([full[b, :, :, b] for b in range(B)])
    assert jac.shape == ref.shape == (B, len(reg.names), 3, 3 * (J + 1))
    assert torch.allclose(lm, red(R0, L0), atol=1e-6)
    assert float((jac - ref).abs().max()) < 1e-5 and float(ref.abs().max()) > 0.1
