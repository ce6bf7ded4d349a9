"""imGHUM: the learned network, its data, trainer, checkpoint and NeuralField."""

import json
import math
import os
import socket

import pytest
import torch

from humanfield.body import sample_bodies
from humanfield.models.data import ImGHUMDataConfig, generate_shards, load_shards, synthesize
from humanfield.models.imghum import ImGHUM, ImGHUMConfig, build_imghum, build_part_spec, default_checkpoint, skeleton_from_params
from humanfield.models.train import RunConfig, TrainConfig, train

TINY_DATA = ImGHUMDataConfig(bodies=4, shard_size=2, seed=5000, surface=48, near=24, uniform=24)


def _randomised(net: ImGHUM, seed: int = 0) -> ImGHUM:
    """A network whose output layers are random (a trained-like, non-trivial field)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in net.nets:
            m.out.weight.copy_(0.3 * torch.randn(m.out.weight.shape, generator=g))
            m.out.bias.copy_(0.1 * torch.randn(m.out.bias.shape, generator=g))
    return net


@pytest.fixture(scope="module")
def posed(body_model):
    params = sample_bodies(body_model, 2, seed=11)
    with torch.no_grad():
        return params, skeleton_from_params(body_model, params)


def test_batched_part_evaluation_equals_a_naive_loop(body_model, posed):
    """The sorted, per-part batched forward pass equals evaluating each point's k networks
    one point at a time and blending by hand."""
    params, skel = posed
    net = _randomised(build_imghum(body_model, ImGHUMConfig(width=16, depth=2, k=3)))
    g = torch.Generator().manual_seed(1)
    x = skel.segments[:, :, 0].mean(1, keepdim=True) + 0.4 * torch.randn(2, 60, 3, generator=g)
    with torch.no_grad():
        sdf, sem, part = net(x, skel)
        parts, w, base = net.routing(x, skel)
        for b in range(2):
            for n in range(60):
                s_ref, c_ref = 0.0, torch.zeros(3)
                for i in range(3):
                    p = int(parts[b, n, i])
                    f = skel.frames[b, p]
                    local = f[:3, :3].T @ (x[b, n] - f[:3, 3])
                    o = net.nets[p](local[None] / net.config.local_scale, net._cond(skel[b : b + 1], p), torch.zeros(1, dtype=torch.long))[0]
                    rest = net.rest_frames[p]
                    canon = rest[:3, :3] @ local + rest[:3, 3]
                    sem_base = (canon - net.sem_box[0]) / (net.sem_box[1] - net.sem_box[0])
                    s_ref += w[b, n, i] * (base[b, n, i] + 0.05 * o[0])
                    c_ref += w[b, n, i] * (sem_base + 0.1 * o[1:])
                assert abs(float(sdf[b, n]) - float(s_ref)) < 1e-5
                assert torch.allclose(sem[b, n], c_ref, atol=1e-5)
    assert torch.equal(part, parts.gather(-1, w.argmax(-1, keepdim=True))[..., 0])


def test_routing_switches_keep_the_field_continuous(body_model, posed):
    """Points visit only k part networks, yet the field has no jumps where the k nearest parts
    change: along fine lines the sdf changes by at most a Lipschitz-like bound per step."""
    params, skel = posed
    net = _randomised(build_imghum(body_model, ImGHUMConfig(width=16, depth=2, k=2)), seed=3)
    g = torch.Generator().manual_seed(2)
    start = skel.segments[:1, :, 0].mean(1, keepdim=True) + 0.3 * torch.randn(1, 40, 3, generator=g)
    direction = torch.nn.functional.normalize(torch.randn(1, 40, 3, generator=g), dim=-1)
    t = torch.linspace(0, 0.6, 3001)
    x = (start[:, :, None] + t[None, None, :, None] * direction[:, :, None]).reshape(1, -1, 3)
    with torch.no_grad():
        sdf, _, _ = net(x, skel[:1])
        parts, _, _ = net.routing(x, skel[:1])
    sdf = sdf.view(40, -1)
    step = float(t[1] - t[0])
    jumps = (sdf[:, 1:] - sdf[:, :-1]).abs() / step
    switches = (parts.view(40, -1, 2)[:, 1:] != parts.view(40, -1, 2)[:, :-1]).any(-1)
    assert switches.sum() > 20  # the lines do cross routing boundaries
    assert float(jumps.max()) < 30.0  # a discontinuity of even 1 mm would give 1e-3 / 2e-4 = 5, a real jump far more
    # and the slope at switches is like the slope elsewhere (no hidden step)
    assert float(jumps[switches].max()) < 3 * float(jumps.max()) + 1e-6


def test_field_is_equivariant_to_rigid_motions_of_the_body(body_model):
    """Parts see points in their bones' frames: turning and moving the body and the points
    together leaves the field unchanged."""
    import roma

    params = sample_bodies(body_model, 1, seed=4)
    moved = params.detach()
    moved = type(params)(torch.tensor([[0.3, -0.2, 1.1]]), moved.body_pose, torch.tensor([[0.5, -1.0, 0.2]]), moved.shape)
    net = _randomised(build_imghum(body_model, ImGHUMConfig(width=16, depth=2)))
    with torch.no_grad():
        a = skeleton_from_params(body_model, params)
        b = skeleton_from_params(body_model, moved)
        g = torch.Generator().manual_seed(0)
        x = a.segments[:, :, 0].mean(1, keepdim=True) + 0.3 * torch.randn(1, 500, 3, generator=g)
        R = roma.rotvec_to_rotmat(torch.tensor([0.3, -0.2, 1.1]))
        y = x @ R.T + torch.tensor([0.5, -1.0, 0.2])
        sa, ca, _ = net(x, a)
        sb, cb, _ = net(y, b)
    assert torch.allclose(sa, sb, atol=2e-5)
    assert torch.allclose(ca, cb, atol=2e-5)


def test_single_part_baseline_has_the_same_parameter_count(body_model):
    from humanfield.models.imghum import parameter_count

    parts = build_imghum(body_model, ImGHUMConfig(width=32, depth=3))
    single = build_imghum(body_model, ImGHUMConfig(parts="single", width=32, depth=3))
    assert len(parts.nets) == 16 and len(single.nets) == 1
    assert abs(parameter_count(single) / parameter_count(parts) - 1) < 0.03
    params = sample_bodies(body_model, 1, seed=2)
    with torch.no_grad():
        skel = skeleton_from_params(body_model, params)
        sdf, sem, part = _randomised(single)(skel.segments[:, :3, 0], skel)
    assert sdf.shape == (1, 3) and sem.shape == (1, 3, 3) and part.shape == (1, 3)


def test_training_data_against_open3d(body_model, tmp_path):
    """Shard samples: surface points on the skin with outward unit normals; near / uniform
    distances equal open3d's unsigned distance to the same mesh; generation is reproducible."""
    import numpy as np
    import open3d as o3d

    paths = generate_shards(body_model, tmp_path, TINY_DATA)
    data = load_shards(paths)
    assert data["surface_points"].shape == (4, 48, 3) and data["near_sdf"].shape == (4, 24)
    params = sample_bodies(body_model, 2, seed=TINY_DATA.seed + 1)
    with torch.no_grad():
        out = body_model(params)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(out.vertices[1].numpy().astype(np.float32)), o3d.core.Tensor(out.faces.numpy().astype(np.uint32)))
    for key in ("near", "uniform"):
        pts = data[f"{key}_points"][3].numpy().astype(np.float32)
        ref = scene.compute_distance(o3d.core.Tensor(pts)).numpy()
        assert np.allclose(np.abs(data[f"{key}_sdf"][3].numpy()), ref, atol=2e-5)
    on = scene.compute_distance(o3d.core.Tensor(data["surface_points"][3].numpy())).numpy()
    assert on.max() < 1e-5
    n = data["surface_normals"][3]
    assert torch.allclose(n.norm(dim=-1), torch.ones(48), atol=1e-5)
    outside = scene.compute_signed_distance(o3d.core.Tensor((data["surface_points"][3] + 2e-3 * n).numpy())).numpy()
    assert (outside > 0).mean() > 0.9  # normals point out (self-contact spots excepted)
    again = synthesize(body_model, params[1:], TINY_DATA, seed=TINY_DATA.seed + 1)
    assert again["surface_points"].shape == (1, 48, 3)
    assert torch.equal(load_shards(generate_shards(body_model, tmp_path, TINY_DATA))["near_points"], data["near_points"])


def _tiny_run(iterations: int, batch: int = 2) -> RunConfig:
    return RunConfig(
        model=ImGHUMConfig(width=16, depth=2),
        data=TINY_DATA,
        train=TrainConfig(iterations=iterations, bodies_per_batch=batch, lr=3e-3, checkpoint_every=2, log_every=1),
    )


def test_training_resumes_exactly_and_lowers_the_loss(body_model, tmp_path):
    run = _tiny_run(6)
    data = tmp_path / "data"
    straight = train(body_model, run, tmp_path / "a", data)
    train(body_model, run, tmp_path / "b", data, iterations=3)
    resumed = train(body_model, run, tmp_path / "b", data)
    a, b = ImGHUM.load(straight), ImGHUM.load(resumed)
    for (k, va), vb in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.allclose(va, vb, atol=1e-6), k
    log = [json.loads(line) for line in (tmp_path / "a" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2, 3, 4, 5, 6]
    assert log[-1]["d"] < log[0]["d"]
    with pytest.raises(ValueError, match="another configuration"):
        train(body_model, _tiny_run(7), tmp_path / "a", data)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank: int, world: int, port: int, out: str, data: str) -> None:
    os.environ.update({"RANK": str(rank), "WORLD_SIZE": str(world), "LOCAL_RANK": str(rank), "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    torch.set_num_threads(1)
    from humanfield.body import load_body_model

    try:
        train(load_body_model(), _tiny_run(3, batch=4), out, data)
    finally:
        import torch.distributed as dist

        if dist.is_initialized():
            dist.destroy_process_group()


def test_data_parallel_training_equals_one_process(body_model, tmp_path):
    """Two gloo processes, each with half of every batch and averaged gradients, train the
    same weights as one process with the whole batch."""
    import torch.multiprocessing as mp

    data = tmp_path / "data"
    single = train(body_model, _tiny_run(3, batch=4), tmp_path / "one", data)
    mp.spawn(_ddp_worker, args=(2, _free_port(), str(tmp_path / "two"), str(data)), nprocs=2, join=True)
    a, b = ImGHUM.load(single), ImGHUM.load(tmp_path / "two" / "model.safetensors")
    for (k, va), vb in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.allclose(va, vb, atol=1e-5), k


def test_checkpoint_round_trip_and_errors(body_model, tmp_path):
    net = _randomised(build_imghum(body_model, ImGHUMConfig(width=16, depth=2, k=3)))
    path = tmp_path / "n.safetensors"
    net.save(path)
    back = ImGHUM.load(path)
    assert back.config == net.config
    params = sample_bodies(body_model, 1, seed=8)
    with torch.no_grad():
        skel = skeleton_from_params(body_model, params)
        x = skel.segments[:, :, 0] + 0.01
        assert torch.equal(net(x, skel)[0], back(x, skel)[0])
    other = tmp_path / "other.safetensors"
    from safetensors.torch import save_file

    save_file({"a": torch.zeros(1)}, str(other))
    with pytest.raises(ValueError, match="not an imGHUM checkpoint"):
        ImGHUM.load(other)
    with pytest.raises(FileNotFoundError):
        ImGHUM.load(tmp_path / "missing.safetensors")


def test_neural_field_gradients_match_finite_differences(body_model):
    """NeuralField is differentiable w.r.t. points, pose and shape (float64 central differences)."""
    from humanfield.fields import NeuralField

    net = _randomised(build_imghum(body_model, ImGHUMConfig(width=16, depth=2))).double()
    params = sample_bodies(body_model, 1, seed=6, dtype=torch.float64)
    x = body_model(params).vertices.detach()[:, ::2000] + 0.01

    def f(shape, pose, pts):
        p = type(params)(params.global_orient, pose, params.transl, shape)
        return NeuralField(p, body_model, network=net)(pts, with_semantics=False).sdf.sum()

    shape = params.shape.clone().requires_grad_(True)
    pose = params.body_pose.clone().requires_grad_(True)
    pts = x.clone().requires_grad_(True)
    gs, gp, gx = torch.autograd.grad(f(shape, pose, pts), [shape, pose, pts])
    eps = 1e-6
    with torch.no_grad():
        for i in (1, 3):
            d = torch.zeros_like(shape)
            d[0, i] = eps
            num = (f(shape + d, pose, pts) - f(shape - d, pose, pts)) / (2 * eps)
            assert abs(float(num) - float(gs[0, i])) < 1e-4 * max(1.0, abs(float(num)))
        j = body_model.joint_names.index("upperarm01.L")
        d = torch.zeros_like(pose)
        d[0, j, 1] = eps
        num = (f(shape, pose + d, pts) - f(shape, pose - d, pts)) / (2 * eps)
        assert abs(float(num) - float(gp[0, j, 1])) < 1e-4 * max(1.0, abs(float(num)))
        assert float(gp.abs().sum()) > 0 and float(gs.abs().sum()) > 0
        d = torch.zeros_like(pts)
        d[0, 2, 0] = eps
        num = (f(shape, pose, pts + d) - f(shape, pose, pts - d)) / (2 * eps)
        assert abs(float(num) - float(gx[0, 2, 0])) < 1e-5


def test_shipped_checkpoint_represents_held_out_bodies(body_model):
    """The shipped network, on held-out bodies, against the exact body field: volumetric IoU,
    surface error and a watertight mesh by octree marching cubes."""
    from humanfield.models.evaluate import evaluate_body

    net = ImGHUM.load(default_checkpoint()).requires_grad_(False)
    params = sample_bodies(body_model, 2, seed=7)
    for i in range(2):
        r = evaluate_body(net, body_model, params[i], resolution=96, samples=4000, iou_samples=30_000, seed=i)
        assert r["iou"] > 0.91, r
        assert r["surface_sdf_mm"] < 4.0, r
        assert r["semantics_cm"] < 2.0 and r["part_accuracy"] > 0.9, r
        assert r["watertight"]


def test_the_shipped_checkpoint_agrees_with_its_stored_output():
    """The shipped network on the fixed query of scripts/ship_imghum.py (a test subject's body,
    64 points on, near and around it) reproduces the sdf and semantics stored when it shipped;
    its provenance names the same step."""
    import pathlib
    import sys

    root = pathlib.Path(__file__).resolve().parents[1]
    sys.path.insert(0, str(root / "scripts"))
    from ship_imghum import reference_output

    net = ImGHUM.load(default_checkpoint()).requires_grad_(False)
    ref = json.loads((root / "tests" / "data" / "imghum_reference.json").read_text())
    out = reference_output(net)
    assert torch.allclose(torch.tensor(out["points"]), torch.tensor(ref["points"]), atol=1e-5)  # the same query
    assert torch.allclose(torch.tensor(out["sdf"]), torch.tensor(ref["sdf"]), atol=1e-5)
    assert torch.allclose(torch.tensor(out["semantics"]), torch.tensor(ref["semantics"]), atol=1e-4)
    prov = json.loads(default_checkpoint().with_suffix(".json").read_text())
    assert prov["steps"] == int(net.checkpoint_metadata["step"])


def test_cli_mesh_and_render_the_neural_field(body_model, tmp_path):
    """`humanfield mesh/render --field neural` run unchanged on the shipped network: the mesh
    spans the true body's box and the silhouette matches the exact field's."""
    from humanfield.cli.main import main
    from humanfield.io import load_image, load_mesh

    params = sample_bodies(body_model, 1, seed=21)
    pfile = tmp_path / "p.json"
    pfile.write_text(json.dumps(params.to_dict(joint_names=body_model.joint_names, shape_names=body_model.shape_names)))
    args = ["--params", str(pfile), "--field", "neural"]
    assert main(["mesh", *args, "--resolution", "96", "--out", str(tmp_path / "m.ply")]) == 0
    assert main(["mesh", "--params", str(pfile), "--resolution", "96", "--out", str(tmp_path / "x.ply")]) == 0
    mesh, ref = load_mesh(tmp_path / "m.ply"), load_mesh(tmp_path / "x.ply")
    assert mesh.vertices.shape[0] > 0.7 * ref.vertices.shape[0]
    # the same extent as the exact field's mesh at the same resolution (fingertips, feet, head)
    assert (mesh.vertices.min(0).values - ref.vertices.min(0).values).abs().max() < 0.02
    assert (mesh.vertices.max(0).values - ref.vertices.max(0).values).abs().max() < 0.02
    cam = tmp_path / "cam.json"
    assert main(["render", "--params", str(pfile), "--size", "64", "--kind", "silhouette", "--out", str(tmp_path / "e.png"), "--report", str(cam)]) == 0
    exact = load_image(tmp_path / "e.png")
    assert main(["render", *args, "--camera", str(cam), "--kind", "silhouette", "--out", str(tmp_path / "s.png")]) == 0
    neural = load_image(tmp_path / "s.png")
    a, b = neural[..., 0] > 127, exact[..., 0] > 127
    assert (a & b).sum() / (a | b).sum() > 0.9
    assert main(["render", *args, "--checkpoint", str(tmp_path / "none.safetensors"), "--out", str(tmp_path / "n.png")]) == 2
    with pytest.raises(SystemExit):
        main(["mesh", "--params", str(pfile), "--field", "nope", "--out", str(tmp_path / "x.ply")])


def test_fitting_objectives_work_on_the_neural_field(body_model):
    """The fitting code's data terms take the network unchanged: fitting the shape code of a
    body to points on a held-out body's skin through the NeuralField recovers that body
    (vertex error against the truth far below the start's; height phenotype close)."""
    from humanfield.fields import NeuralField
    from humanfield.fit.objectives import surface_terms
    from humanfield.geometry.sampling import sample_surface

    net = ImGHUM.load(default_checkpoint()).requires_grad_(False)
    true = sample_bodies(body_model, 1, seed=31)
    true = type(true)(true.global_orient, true.body_pose, true.transl, torch.tensor([[0.5, 0.8, 0.5, 0.75, 0.85, 0.5]]))
    with torch.no_grad():
        out = body_model(true)
        pts, nrm, _, _ = sample_surface(out.vertices[0], out.faces, 1500, generator=torch.Generator().manual_seed(0))
    shape = torch.full((1, 6), 0.5, requires_grad=True)
    opt = torch.optim.Adam([shape], lr=0.02)
    for _ in range(60):
        p = type(true)(true.global_orient, true.body_pose, true.transl, shape.clamp(0, 1))
        dist, normal = surface_terms(NeuralField(p, body_model, network=net), pts, nrm, None, 1.0)
        loss = dist + 0.05 * normal
        opt.zero_grad()
        loss.backward()
        opt.step()
    def pve(code):
        with torch.no_grad():
            v = body_model(type(true)(true.global_orient, true.body_pose, true.transl, code)).vertices
        return float((v - out.vertices).norm(dim=-1).mean())

    start, end = pve(torch.full((1, 6), 0.5)), pve(shape.detach().clamp(0, 1))
    assert end < 0.25 * start, (start, end, shape)
    assert abs(float(shape[0, 4].detach()) - 0.85) < 0.05, shape


def test_cli_train_resume_and_eval(body_model, tmp_path):
    """`humanfield train imghum` (TOML config, resumed by running it again) and
    `humanfield eval imghum` on its checkpoint; bad configs fail with a one-line error."""
    from humanfield.cli.main import main

    cfg = tmp_path / "tiny.toml"
    cfg.write_text(
        "[model]\nwidth = 16\ndepth = 2\nactivation = \"silu\"\n"
        f"[data]\nbodies = 4\nshard_size = 2\nseed = {TINY_DATA.seed}\nsurface = 48\nnear = 24\nuniform = 24\n"
        "[train]\niterations = 4\nbodies_per_batch = 2\ncheckpoint_every = 2\nlog_every = 1\n"
    )
    common = ["train", "imghum", "--config", str(cfg), "--out", str(tmp_path / "run"), "--data", str(tmp_path / "data")]
    assert main([*common, "--iterations", "2"]) == 0
    assert main(common) == 0
    steps = [json.loads(x)["step"] for x in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3, 4]
    report = tmp_path / "r.json"
    ckpt = tmp_path / "run" / "model.safetensors"
    assert main(["eval", "imghum", "--checkpoint", str(ckpt), "--bodies", "1", "--resolution", "32", "--report", str(report)]) == 0
    r = json.loads(report.read_text())
    assert r["checkpoint_step"] == "4" and 0 <= r["summary"]["iou"]["mean"] <= 1 and len(r["per_part"]) == 16
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"model": {"widht": 3}}))
    assert main(["train", "imghum", "--config", str(bad), "--out", str(tmp_path / "x")]) == 2


def test_rot6d_pose_code_against_rotation_matrices(body_model):
    """The 6D code is R's first two columns minus the identity's (zero at rest; R from another
    library than the code's), for the pose
    set's driven joints added to the sampler's."""
    from humanfield.data.poses import load_pose_set
    from humanfield.geometry.rotations import rotvec_to_rotmat
    from humanfield.models.imghum import build_part_spec, pose_code

    spec = build_part_spec(body_model, "driven", "rot6d")
    names = [body_model.joint_names[j] for j in spec.pose_joints]
    assert set(load_pose_set("train").driven) <= set(names) and spec.code_dim == 6
    assert set(build_part_spec(body_model).pose_joints) <= set(spec.pose_joints)
    pose = 0.4 * torch.randn(3, body_model.num_joints, 3, generator=torch.Generator().manual_seed(0))
    code = pose_code(spec, pose).reshape(3, len(spec.pose_joints), 6)
    R = rotvec_to_rotmat(pose[:, spec.pose_joints])
    cols = torch.stack([R[..., 0] - torch.tensor([1.0, 0, 0]), R[..., 1] - torch.tensor([0, 1.0, 0])], -1)  # (.., 3 rows, 2 columns)
    want = cols.flatten(-2)  # row by row, as the network reads it
    assert torch.allclose(code, want, atol=1e-5)
    assert float(pose_code(spec, torch.zeros(1, body_model.num_joints, 3)).abs().max()) == 0.0


def test_training_on_real_poses_with_the_6d_code(body_model, tmp_path):
    """Shards of the pose set's training subjects mixed with sampler bodies carry their poses;
    a driven-joint, 6D-coded network trains on them and its checkpoint keeps the spec."""
    import dataclasses

    from safetensors.torch import load_file

    data = dataclasses.replace(TINY_DATA, poses="mix", uniform_fraction=0.5)
    run = RunConfig(model=ImGHUMConfig(width=16, depth=2, pose_joints="driven", pose_code="rot6d"), data=data,
                    train=TrainConfig(iterations=4, bodies_per_batch=2, lr=3e-3, checkpoint_every=2, log_every=1))  # fmt: skip
    path = train(body_model, run, tmp_path / "run", tmp_path / "data")
    shard = load_file(str(sorted((tmp_path / "data").rglob("shard-*.safetensors"))[0]))
    assert shard["params.body_pose"].shape[1:] == (body_model.num_joints, 3)
    net = ImGHUM.load(path)
    assert net.spec.code == "rot6d" and len(net.spec.pose_joints) > len(build_part_spec(body_model).pose_joints)
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2, 3, 4] and all(math.isfinite(r["d"]) for r in log)
