import json
import subprocess

import numpy as np
import pytest
import torch

from humanfield.body.parts import PART_COLORS
from humanfield.fields import Field, FieldSample, MeshField, SphereField
from humanfield.geometry.camera import Camera
from humanfield.render import render, soft_silhouette
from humanfield.render.images import depth_picture, outline, overlay, part_picture, semantic_picture, silhouette_picture, strip


@pytest.fixture(scope="module")
def posed_field(posed_output):
    return MeshField.from_body(posed_output)


def _open3d_cast(vertices, faces, cam):
    o3d = pytest.importorskip("open3d")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.numpy().astype(np.float32)), o3d.core.Tensor(faces.numpy().astype(np.uint32)))
    o, d = cam.rays()
    ans = scene.cast_rays(o3d.core.Tensor(torch.cat([o[0], d[0]], -1).numpy().astype(np.float32)))
    t = torch.from_numpy(ans["t_hit"].numpy()).double()
    hit = torch.isfinite(t)
    p = o[0].double() + torch.where(hit, t, 0)[:, None] * d[0].double()
    depth = (p @ cam.R[0].double().T + cam.t[0].double())[:, 2]
    shape = (cam.height, cam.width)
    face = torch.from_numpy(ans["primitive_ids"].numpy().astype(np.int64))
    uv = torch.from_numpy(ans["primitive_uvs"].numpy()).double()
    normal = torch.from_numpy(ans["primitive_normals"].numpy()).double()
    return hit.reshape(shape), depth.reshape(shape), face.reshape(shape), uv.reshape(*shape, 2), normal.reshape(*shape, 3)


@pytest.mark.parametrize("method", ["raycast", "sphere"])
def test_render_matches_open3d_ray_casting(posed_output, posed_field, method):
    cam = Camera.framing(posed_field.bounds, 30.0, 10.0, 30.0, 512, 512)
    res = render(posed_field, cam, method=method)
    hit, depth, face, uv, normal = _open3d_cast(posed_output.vertices[0], posed_output.faces, cam)
    ours = res.hit[0]
    assert hit.sum() > 20000  # the body fills a good part of the image
    iou = float((ours & hit).sum() / (ours | hit).sum())
    assert iou >= 0.995, iou
    both = ours & hit
    err_img = (res.depth[0].double() - depth).abs()
    err = err_img[both]
    assert float(err.median()) <= 1e-3
    assert float((err < 1e-3).double().mean()) > 0.99
    # Normals: the field gradient agrees with the hit triangle's normal (rounded only near edges).
    cos = (res.normals[0].double() * normal).sum(-1)[both]
    assert float(cos.median()) > 0.9999 and float((cos > 0.95).double().mean()) > 0.98
    # Semantics and part at the hit against the hit triangle's barycentric interpolation.
    same = both & (err_img < 1e-4)
    tri = posed_output.faces[face[same]]
    w = torch.stack([1 - uv[same].sum(-1), uv[same][:, 0], uv[same][:, 1]], -1)
    sem = (w[..., None] * posed_output.semantics.double()[tri]).sum(1)
    assert float((res.semantics[0][same].double() - sem).abs().max()) < 2e-3
    assert set(res.part[0][same].tolist()) <= set(range(16))
    assert (res.part[0][~ours] == -1).all() and torch.isinf(res.depth[0][~ours]).all()


def test_sphere_tracing_an_analytic_sphere_and_an_approximate_field():
    centre, radius = torch.tensor([0.1, 0.2, 1.0], dtype=torch.float64), 0.3
    cam = Camera.orbit(torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64), 2.0, 20.0, 10.0, 40.0, 96, 80)
    o, d = cam.rays()
    # Ray-sphere intersection in closed form.
    oc = o[0] - centre
    b = (oc * d[0]).sum(-1)
    disc = b * b - ((oc * oc).sum(-1) - radius**2)
    t_ref = torch.where(disc > 0, -b - disc.clamp_min(0).sqrt(), torch.inf)
    hit_ref = disc > 1e-6  # leave out rays that only graze the sphere
    p_ref = o[0] + t_ref[:, None] * d[0]
    exact = SphereField(centre, torch.tensor(radius, dtype=torch.float64))

    class Overestimating(Field):
        """1.6 x the exact distance: not Lipschitz-1, so tracing overshoots and must bisect."""

        is_exact = False
        bounds_are_tight = True
        batch_size = 1
        bounds = exact.bounds

        def query(self, points, with_semantics=True):
            s = exact.query(points, with_semantics)
            return FieldSample(1.6 * s.sdf, s.semantics, s.part)

    for field in (exact, Overestimating()):
        res = render(field, cam, method="sphere")
        hit = res.hit[0].reshape(-1)
        assert (hit[hit_ref]).all() and not hit[disc < -1e-3].any()
        p = res.points[0].reshape(-1, 3)[hit_ref]
        # On the surface (within the hit threshold) and at the near intersection: the error
        # along the ray is the threshold over the cosine of incidence, large only when grazing.
        assert float(((p - centre).norm(dim=-1) - radius).abs().max()) < 1e-4
        err = (p - p_ref[hit_ref]).norm(dim=-1)
        assert float(err.median()) < 5e-5 and float(err.max()) < 0.01
        n = res.normals[0].reshape(-1, 3)[hit_ref]
        n_ref = torch.nn.functional.normalize(p_ref[hit_ref] - centre, dim=-1)
        assert float((n * n_ref).sum(-1).min()) > 0.999
    with pytest.raises(ValueError):
        render(exact, cam, method="raycast")  # a sphere field has no ray cast


def test_mesh_shading_normals_are_smoother_than_face_normals():
    import trimesh

    ico = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    field = MeshField(torch.tensor(ico.vertices, dtype=torch.float32), torch.tensor(ico.faces))
    cam = Camera.orbit(torch.zeros(1, 3), 2.0, 10.0, 5.0, 40.0, 64, 64)
    res = render(field, cam)
    hit = res.hit[0]
    exact = torch.nn.functional.normalize(res.points[0][hit], dim=-1)  # the sphere's normal
    face_err = (res.normals[0][hit] * exact).sum(-1).clamp(-1, 1).acos()
    smooth_err = (res.shading_normals[0][hit] * exact).sum(-1).clamp(-1, 1).acos()
    assert float(smooth_err.mean()) < 0.5 * float(face_err.mean())
    assert render(SphereField(torch.zeros(3), torch.tensor(0.5)), cam, method="sphere").shading_normals is None


def test_soft_silhouette_gradcheck_through_body_params(body_model):
    params = body_model.neutral_params(dtype=torch.float64)
    with torch.no_grad():
        out = body_model(params)
    # Zoom on the upper outline of the left forearm so many pixels of a tiny image lie in the
    # soft band (b between 0 and 1, where the gradient lives).
    arm = out.vertices[0, out.part == 6]
    edge = arm[arm[:, 2].argmax()]
    cam = Camera.orbit(edge[None], 2.5, 0.0, 0.0, 1.5, 6, 8).to(dtype=torch.float64)
    pose_index = body_model.joint_names.index("lowerarm01.L")

    def image(transl, elbow):
        p = type(params)(params.global_orient, params.body_pose.clone(), transl, params.shape)
        p.body_pose[0, pose_index] = elbow
        return soft_silhouette(MeshField.from_body(body_model(p)), cam, unroll=True)

    transl = torch.tensor([[0.004, 0.0, -0.003]], dtype=torch.float64, requires_grad=True)
    elbow = torch.tensor([0.05, 0.1, -0.05], dtype=torch.float64, requires_grad=True)
    b = image(transl, elbow)
    assert ((b > 0.05) & (b < 0.95)).sum() >= 4  # the check sees the soft band, not just 0 and 1
    assert torch.autograd.gradcheck(image, (transl, elbow), eps=1e-6, atol=1e-5, rtol=1e-3)
    # The fast mode (paper: gradients through the final evaluation only) reaches the same leaves.
    fast = soft_silhouette(MeshField.from_body(body_model(type(params)(params.global_orient, params.body_pose, transl, params.shape))), cam)
    (g,) = torch.autograd.grad(fast.sum(), transl)
    assert torch.isfinite(g).all() and g.abs().sum() > 0


def test_silhouette_fitting_recovers_translation_and_elbow_bend(body_model):
    from humanfield.body.sampler import hinge_axes

    names = ["root"] + body_model.joint_names
    axis, _ = hinge_axes(names, body_model.rest_joints.double())["lowerarm01.L"]
    j = body_model.joint_names.index("lowerarm01.L")
    base = body_model.neutral_params()

    def params_of(transl, bend):
        pose = base.body_pose.clone()
        pose[0, j] = bend * axis.float()
        return type(base)(base.global_orient, pose, transl, base.shape)

    true_t, true_bend = torch.tensor([[0.03, -0.02, 0.04]]), torch.tensor(0.9)
    with torch.no_grad():
        target_out = body_model(params_of(true_t, true_bend))
    cams = Camera.framing(MeshField.from_body(target_out).bounds, torch.tensor([0.0, 90.0]), 0.0, 30.0, 64, 64)
    # The soft band must span pixels: at 64 px a pixel is ~3 cm, and the paper's eta = 5000
    # (b = 0.5 at 1.4 cm) makes the loss jagged at the pixel scale, so that from 0.4 even the
    # exact (unrolled) gradient points away from the truth. eta = 300 puts b = 0.5 at 5.8 cm.
    eta = 300.0
    target = soft_silhouette(MeshField.from_body(target_out), cams, eta=eta).detach()
    transl = torch.zeros(1, 3, requires_grad=True)
    bend = torch.tensor(0.4, requires_grad=True)
    opt = torch.optim.Adam([{"params": [transl], "lr": 0.004}, {"params": [bend], "lr": 0.05}])
    for _ in range(80):
        opt.zero_grad()
        b = soft_silhouette(MeshField.from_body(body_model(params_of(transl, bend))), cams, eta=eta)
        ((b - target) ** 2).sum().backward()
        opt.step()
    assert float((transl.detach() - true_t).norm()) < 0.003, transl
    assert abs(float(bend.detach()) - float(true_bend)) < 0.03, float(bend.detach())


def test_batched_views_equal_one_by_one(body_model):
    from humanfield.body import sample_bodies

    with torch.no_grad():
        out = body_model(sample_bodies(body_model, 2, seed=11))
    field = MeshField.from_body(out)
    cams = Camera.framing(field.bounds, torch.tensor([0.0, 120.0]), 5.0, 35.0, 48, 40)
    both = soft_silhouette(field, cams)  # field i through camera i
    assert both.shape == (2, 40, 48)
    for i in range(2):
        one = soft_silhouette(MeshField(out.vertices[i], out.faces), cams[i])
        assert torch.allclose(both[i], one[0], atol=1e-6)
    fan = render(field.select(1), cams)  # one field, two cameras
    for i in range(2):
        assert torch.equal(fan.hit[i], render(MeshField(out.vertices[1], out.faces), cams[i]).hit[0])
    with pytest.raises(ValueError):  # two fields, three cameras
        render(field, Camera.framing(field.bounds[:1], torch.tensor([0.0, 1.0, 2.0])))
    with pytest.raises(ValueError):
        Camera.framing(field.bounds, torch.tensor([0.0, 1.0, 2.0]))


def test_pictures_encode_what_they_show(posed_field):
    cam = Camera.framing(posed_field.bounds, 0.0, 0.0, 30.0, 96, 128)
    res = render(posed_field, cam)
    hit = res.hit[0].numpy()
    sil = silhouette_picture(res.hit[0])
    assert sil.dtype == np.uint8 and set(np.unique(sil)) == {0, 255} and ((sil == 255) == hit).all()
    parts = part_picture(res, shade=False)
    table = np.asarray(PART_COLORS)
    assert (parts[hit] == table[res.part[0].numpy()[hit]]).all() and (parts[~hit] == 255).all()
    sem = semantic_picture(res)
    assert np.abs(sem[hit].astype(float) - 255 * res.semantics[0].numpy()[hit]).max() <= 0.5 + 1e-6
    dep = depth_picture(res, background=None)
    d = res.depth[0].numpy()
    near, far = np.unravel_index(np.where(hit, d, np.inf).argmin(), d.shape), np.unravel_index(np.where(hit, d, -np.inf).argmax(), d.shape)
    assert tuple(dep[near][:3]) == (253, 231, 37) and tuple(dep[far][:3]) == (68, 1, 84)
    assert (dep[..., 3] == np.where(hit, 255, 0)).all()
    photo = np.full((128, 96, 3), 40, np.uint8)
    over = overlay(photo, parts, hit, alpha=1.0, line=(1, 2, 3), width=1)
    ring = outline(hit, 1)
    assert (over[ring] == (1, 2, 3)).all() and (over[~hit] == 40).all()
    assert (over[hit & ~ring] == parts[hit & ~ring]).all()
    assert strip([parts, sil, parts], gap=4).shape == (128, 3 * 96 + 8, 3)


def _cli(*args, cwd):
    """Run the CLI in-process from ``cwd``; returns (exit status, stderr)."""
    import contextlib
    import io
    import os

    from humanfield.cli.main import main

    err, here = io.StringIO(), os.getcwd()
    os.chdir(cwd)
    try:
        with contextlib.redirect_stderr(err):
            code = main(list(args))
    finally:
        os.chdir(here)
    return subprocess.CompletedProcess(args, code, "", err.getvalue())


def test_render_cli_writes_png_and_camera_report(tmp_path, body_model):
    from PIL import Image

    from humanfield.body import sample_bodies

    params = sample_bodies(body_model, 1, seed=5)
    params.save_json(tmp_path / "body.json", joint_names=body_model.joint_names, shape_names=body_model.shape_names)
    r = _cli("render", "--params", "body.json", "--out", "sil.png", "--size", "160", "--kind", "silhouette", "--yaw", "35", "--report", "rep.json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    sil = np.asarray(Image.open(tmp_path / "sil.png"))
    assert sil.shape == (160, 160) and set(np.unique(sil)) == {0, 255}
    rep = json.loads((tmp_path / "rep.json").read_text())
    assert rep["seconds"] > 0
    K, R, t = (np.asarray(rep["camera"][k]) for k in ("K", "R", "t"))
    assert (rep["camera"]["width"], rep["camera"]["height"]) == (160, 160)
    # Every body vertex projects, through the reported camera, onto (or next to) a white pixel.
    with torch.no_grad():
        v = body_model(params).vertices[0].double().numpy()
    h = (K @ (R @ v.T + t[:, None])).T
    px = np.rint(h[:, :2] / h[:, 2:]).astype(int)
    assert ((px >= 0) & (px < 160)).all()
    grown = sil.copy()
    grown[1:] |= sil[:-1]; grown[:-1] |= sil[1:]; grown[:, 1:] |= sil[:, :-1]; grown[:, :-1] |= sil[:, 1:]  # noqa: E702
    assert (grown[px[:, 1], px[:, 0]] == 255).mean() > 0.999
    # And the white area is the open3d ray cast of that mesh through that camera.
    cam = Camera.from_dict(rep["camera"], dtype=torch.float64)
    hit = _open3d_cast(torch.from_numpy(v), body_model.faces, cam)[0].numpy()
    assert ((sil == 255) != hit).sum() <= 0.005 * hit.sum()

    # Over a photo through the reported camera, rescaled to the photo: the render covers exactly
    # the body's pixels at that resolution.
    Image.fromarray(np.full((80, 80, 3), 30, np.uint8)).save(tmp_path / "photo.jpg")
    r = _cli("render", "--params", "body.json", "--camera", "rep.json", "--overlay", "photo.jpg", "--out", "over.png", "--alpha", "1", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    over = np.asarray(Image.open(tmp_path / "over.png"))
    assert over.shape == (80, 80, 3)
    small = render(MeshField(torch.from_numpy(v), body_model.faces), cam.resized(80, 80)).hit[0].numpy()
    body = (over != 30).any(-1)
    assert small.sum() > 300 and (body != small).sum() <= 0.002 * small.sum()

    r = _cli("render", "--params", "body.json", "--out", "tt.png", "--size", "64", "--view", "turntable", "--kind", "parts", "--supersample", "2", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert np.asarray(Image.open(tmp_path / "tt.png")).shape == (64, 192, 3)


def test_render_cli_bad_input(tmp_path):
    r = _cli("render", "--params", "missing.json", "--out", "x.png", cwd=tmp_path)
    assert r.returncode == 2 and "error" in r.stderr and not (tmp_path / "x.png").exists()
    (tmp_path / "m.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n")
    r = _cli("render", "--mesh", "m.obj", "--kind", "parts", "--out", "x.png", cwd=tmp_path)
    assert r.returncode == 2 and "semantics" in r.stderr and not (tmp_path / "x.png").exists()
    r = _cli("render", "--mesh", "m.obj", "--kind", "depth", "--out", "x.png", "--size", "32", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "x.png").exists()


def test_points_picture_puts_each_point_at_its_projection():
    from humanfield.geometry.camera import Camera
    from humanfield.render.images import points_picture

    cam = Camera.photo(40, 30, 50.0)  # at the origin looking along +Y, principal point (20, 15)
    pts = torch.tensor([[0.0, 2.0, 0.0], [0.4, 2.0, 0.0], [0.0, -2.0, 0.0], [50.0, 1.0, 0.0]])
    img = points_picture(cam, pts, colour=(1, 2, 3))
    assert img.shape == (30, 40, 3)
    uv, _ = cam.project(pts[:2][None])
    for u, v in uv[0].round().long().tolist():
        assert img[v, u].tolist() == [1, 2, 3]
    assert (img == [1, 2, 3]).all(-1).sum() == 2  # behind the camera and outside: not drawn


def test_rasterised_render_matches_sphere_tracing(body_model):
    from humanfield.body import sample_bodies
    from humanfield.render.images import shaded_picture
    from humanfield.render.raster import render_mesh

    with torch.no_grad():
        out = body_model(sample_bodies(body_model, 1, seed=3))
    field = MeshField.from_body(out)
    cams = Camera.framing(field.bounds, torch.tensor([0.0, 120.0]), 10.0, 35.0, 80, 100)
    a = render(field, cams)
    b = render_mesh(out.vertices[0], out.faces, cams, semantics=out.semantics, part=out.part)
    assert b.hit.shape == a.hit.shape and a.hit.sum() > 1000
    assert (a.hit ^ b.hit).float().mean() < 0.005  # only outline pixels may differ
    both = a.hit & b.hit
    assert (a.depth[both] - b.depth[both]).abs().max() < 1e-4  # metres
    assert (a.points[both] - b.points[both]).norm(dim=-1).max() < 1e-4
    # Semantics and parts as the mesh's field gives them at the hit point.
    assert (a.semantics[both] - b.semantics[both]).abs().max() < 1e-3
    assert (a.part[both] == b.part[both]).float().mean() > 0.995  # a corner tie may go either way
    assert (b.part[~b.hit] == -1).all() and (b.semantics[~b.hit] == 0).all()
    assert render_mesh(out.vertices[0], out.faces, cams).semantics is None
    assert torch.isinf(b.depth[~b.hit]).all() and (b.normals[~b.hit] == 0).all()
    smooth = (a.shading_normals[both] * b.shading_normals[both]).sum(-1)
    assert (smooth > 0.99).float().mean() > 0.99
    flat = (a.normals[both] * b.normals[both]).sum(-1)  # face normals vs the field's gradient
    assert flat.quantile(0.05) > 0.9
    for v in range(2):
        diff = np.abs(shaded_picture(a, v).astype(float) - shaded_picture(b, v))
        assert diff.mean() < 1.0


def test_closest_approach_silhouette_gradient_agrees_with_finite_differences_in_one_view(body_model):
    """The photo fit's silhouette (at="min", traced positions held): in a single view its
    gradient with respect to the body's translation, depth included, matches central finite
    differences of the same image loss (the last-point form does not: on a miss its point sits
    at the box exit, behind the body)."""
    from humanfield.fields import MeshField
    from humanfield.geometry.camera import Camera

    base = body_model.neutral_params()
    with torch.no_grad():
        out = body_model(base)
    cam = Camera.framing(MeshField.from_body(out).bounds, torch.tensor([0.0]), 0.0, 30.0, 48, 64)
    shift = torch.tensor([[0.02, 0.05, -0.03]])
    with torch.no_grad():
        target = soft_silhouette(MeshField.from_body(body_model(type(base)(base.global_orient, base.body_pose, base.transl + shift, base.shape))),
                                 cam, eta=300.0, at="min")[0]  # fmt: skip

    def loss(transl):
        p = type(base)(base.global_orient, base.body_pose, transl, base.shape)
        b = soft_silhouette(MeshField.from_body(body_model(p)), cam, eta=300.0, at="min")[0]
        return ((b - target) ** 2).mean()

    t = base.transl.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(loss(t), t)
    fd = torch.zeros(3)
    for k in range(3):
        e = torch.zeros(1, 3)
        e[0, k] = 0.004
        with torch.no_grad():
            fd[k] = (loss(base.transl + e) - loss(base.transl - e)) / 0.008
    assert torch.nn.functional.cosine_similarity(g[0], fd, dim=0) > 0.9, (g, fd)
    assert torch.sign(g[0, 1]) == torch.sign(fd[1])  # the depth direction
