import numpy as np
import pytest
import torch

from humanfield.geometry.camera import Camera, yup_to_zup, zup_to_yup


def _cameras():
    target = torch.tensor([[0.1, -0.2, 0.9], [0.0, 0.0, 1.0], [-0.3, 0.2, 0.5]], dtype=torch.float64)
    return Camera.orbit(target, torch.tensor([3.0, 2.0, 4.0]), torch.tensor([0.0, 75.0, 200.0]), torch.tensor([0.0, 20.0, -10.0]), 40.0, 320, 240)


def test_project_unproject_and_frame_round_trips():
    cam = _cameras()
    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, 50, 3, generator=g, dtype=torch.float64) * 0.4 + torch.tensor([0.0, 0.0, 0.9], dtype=torch.float64)
    uv, z = cam.project(x)
    assert (z > 0).all()
    assert torch.allclose(cam.unproject(uv, z), x, atol=1e-12)
    assert torch.allclose(cam.camera_to_world(cam.world_to_camera(x)), x, atol=1e-12)
    # Against an independent formula: pixel = K (R x + t), dehomogenised.
    K, R, t = cam.K.numpy(), cam.R.numpy(), cam.t.numpy()
    for c in range(3):
        h = (K[c] @ (R[c] @ x[c].numpy().T + t[c][:, None])).T
        assert np.allclose(h[:, :2] / h[:, 2:], uv[c].numpy(), atol=1e-9)
    # R is a rotation, and the centre maps to the camera origin.
    assert torch.allclose(cam.R @ cam.R.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(3, 3, 3), atol=1e-12)
    assert torch.allclose(torch.linalg.det(cam.R), torch.ones(3, dtype=torch.float64))
    assert torch.allclose(cam.world_to_camera(cam.center[:, None]), torch.zeros(3, 1, 3, dtype=torch.float64), atol=1e-12)


def test_rays_match_open3d_pinhole_rays():
    o3d = pytest.importorskip("open3d")
    cam = _cameras()
    o, d = cam.rays()
    for c in range(3):
        ext = np.eye(4)
        ext[:3, :3], ext[:3, 3] = cam.R[c].numpy(), cam.t[c].numpy()
        # open3d puts pixel centres at half-integers (u + 0.5), we at integers: shift its
        # principal point by half a pixel to describe the same camera. Rows (v) slowest in both.
        K = cam.K[c].numpy().copy()
        K[:2, 2] += 0.5
        rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
            o3d.core.Tensor(K), o3d.core.Tensor(ext), cam.width, cam.height
        ).numpy().reshape(-1, 6)
        ref_d = rays[:, 3:] / np.linalg.norm(rays[:, 3:], axis=1, keepdims=True)
        assert np.allclose(o[c].numpy(), rays[:, :3], atol=1e-5)
        assert np.allclose(d[c].numpy(), ref_d, atol=1e-5)


def test_view_conventions_in_the_z_up_world():
    # Front camera: the body faces -Y, so its left (+X) is on the image's right and +Z is up.
    cam = Camera.orbit(torch.zeros(1, 3), 3.0, 0.0, 0.0, 40.0, 101, 101)
    assert torch.allclose(cam.center, torch.tensor([[0.0, -3.0, 0.0]]), atol=1e-6)
    uv, _ = cam.project(torch.tensor([[[0.0, 0.0, 0.0], [0.2, 0.0, 0.0], [0.0, 0.0, 0.2]]]))
    assert torch.allclose(uv[0, 0], torch.tensor([50.0, 50.0]), atol=1e-4)
    assert uv[0, 1, 0] > 50 and abs(uv[0, 1, 1] - 50) < 1e-4  # +X to the right
    assert uv[0, 2, 1] < 50 and abs(uv[0, 2, 0] - 50) < 1e-4  # +Z upwards
    side = Camera.orbit(torch.zeros(1, 3), 3.0, 90.0)
    assert torch.allclose(side.center, torch.tensor([[3.0, 0.0, 0.0]]), atol=1e-6)
    above = Camera.orbit(torch.zeros(1, 3), 3.0, 0.0, 30.0)
    assert above.center[0, 2] > 0
    # Y-up data (e.g. glTF, facing +z) and back.
    p = torch.randn(10, 3)
    assert torch.allclose(zup_to_yup(yup_to_zup(p)), p, atol=1e-6)
    assert torch.allclose(yup_to_zup(torch.tensor([0.0, 1.0, 0.0])), torch.tensor([0.0, 0.0, 1.0]))
    assert torch.allclose(yup_to_zup(torch.tensor([0.0, 0.0, 1.0])), torch.tensor([0.0, -1.0, 0.0]))


def test_fov_framing_resizing_and_serialisation():
    cam = Camera.from_fov(60.0, 200, 100)
    # Half the height over the focal length is tan(fov / 2).
    assert abs(float(50 / cam.fy[0]) - np.tan(np.radians(30))) < 1e-6
    box = torch.tensor([[[-0.3, -0.2, 0.0], [0.4, 0.1, 1.8]]], dtype=torch.float64)
    for yaw in (0.0, 37.0, 90.0, 180.0):
        fr = Camera.framing(box, yaw, 10.0, 30.0, 160, 120, margin=0.1)
        corners = torch.stack(torch.meshgrid(*[box[0, :, k] for k in range(3)], indexing="ij"), -1).reshape(1, 8, 3)
        uv, z = fr.project(corners)
        assert (z > 0).all()
        assert (uv[..., 0] >= -0.5).all() and (uv[..., 0] <= 159.5).all()
        assert (uv[..., 1] >= -0.5).all() and (uv[..., 1] <= 119.5).all()
        # Tight: some corner touches the margin on one axis.
        span = torch.maximum((uv[..., 0] - fr.cx).abs().max() / 80, (uv[..., 1] - fr.cy).abs().max() / 60)
        assert abs(float(span) - 0.9) < 0.02
    big = cam.resized(400, 200)
    x = torch.tensor([[[0.1, 0.05, 2.0]]])
    assert torch.allclose((cam.project(x)[0] + 0.5) * 2, big.project(x)[0] + 0.5, atol=1e-4)
    back = Camera.from_dict(_cameras().to_dict(1), dtype=torch.float64)
    assert torch.allclose(back.K, _cameras().K[1:2]) and torch.allclose(back.R, _cameras().R[1:2])
    pose = _cameras().opengl_pose()
    c = _cameras()
    again = Camera.from_opengl_pose(pose, c.fx, c.fy, c.cx, c.cy, c.width, c.height)
    assert torch.allclose(again.R, c.R, atol=1e-12) and torch.allclose(again.t, c.t, atol=1e-12)
    # OpenGL cameras look down their -z axis: towards the target.
    look = -pose[:, :3, 2]
    assert torch.allclose(look, torch.nn.functional.normalize(c.R[:, 2], dim=-1), atol=1e-12)


def test_bad_cameras_raise():
    with pytest.raises(ValueError):
        Camera.from_fov(0.0, 10, 10)
    with pytest.raises(ValueError):
        Camera(-1.0, 1.0, 0.0, 0.0, torch.eye(3), torch.zeros(3), 10, 10)
    with pytest.raises(ValueError):
        Camera.look_at(torch.tensor([0.0, 0.0, 3.0]), torch.zeros(3))  # looking along up
    with pytest.raises(ValueError):
        Camera.from_dict({"K": [[1, 0], [0, 1]]})
