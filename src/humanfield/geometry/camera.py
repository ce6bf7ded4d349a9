"""Batched pinhole cameras in the OpenCV convention, placed in the body's Z-up world.

Conventions: a world point x (metres, Z up, body facing -Y) maps to camera coordinates
x_c = R x + t (x right, y down, z forward) and to the pixel (u, v) = (fx x_c/z_c + cx,
fy y_c/z_c + cy), with (0, 0) the *centre* of the top-left pixel; so pixel centres lie at integer
coordinates and the image spans [-0.5, W - 0.5] x [-0.5, H - 0.5]. ``depth`` is always z_c.
Every method is differentiable with respect to points and camera tensors.
"""

from __future__ import annotations

import dataclasses
import math

import torch

# Rotation taking Y-up coordinates (x right, y up, z towards the viewer; glTF, many scanners)
# to the body's Z-up world (x right, z up, facing -y): (x, y, z) -> (x, -z, y).
ZUP_FROM_YUP = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])

# World -> camera rotation of a level camera at the origin looking along +Y (the way a body at
# yaw 0 faces): x right = +X, y down = -Z, z forward = +Y. The photo pipeline's camera.
PHOTO_R = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])

# OpenCV camera axes (y down, z forward) to OpenGL camera axes (y up, z backward) and back.
_CV_TO_GL = torch.diag(torch.tensor([1.0, -1.0, -1.0]))


def yup_to_zup(points: torch.Tensor) -> torch.Tensor:
    """(..., 3) points from a Y-up frame (facing +z) to the body's Z-up frame (facing -y)."""
    return points @ ZUP_FROM_YUP.to(points).T


def zup_to_yup(points: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`yup_to_zup`."""
    return points @ ZUP_FROM_YUP.to(points)


def _float(x) -> torch.Tensor:
    """A floating tensor, keeping a tensor's own float dtype (default dtype otherwise)."""
    if isinstance(x, torch.Tensor) and x.is_floating_point():
        return x
    return torch.as_tensor(x, dtype=torch.get_default_dtype())


def _batch(x, n: int, like: torch.Tensor | None = None, dtype=None) -> torch.Tensor:
    x = torch.as_tensor(x, dtype=dtype if like is None else like.dtype, device=None if like is None else like.device)
    if x.ndim == 0:
        x = x.expand(n)
    return x.reshape(n) if x.numel() == n else x


@dataclasses.dataclass
class Camera:
    """C pinhole cameras sharing one image size.

    Attributes:
        fx, fy, cx, cy: (C,) intrinsics in pixels.
        R: (C, 3, 3) world-to-camera rotation; t: (C, 3) translation (metres), x_c = R x + t.
        width, height: image size in pixels.
    """

    fx: torch.Tensor
    fy: torch.Tensor
    cx: torch.Tensor
    cy: torch.Tensor
    R: torch.Tensor
    t: torch.Tensor
    width: int
    height: int

    def __post_init__(self) -> None:
        if self.R.ndim == 2:
            self.R = self.R[None]
        if self.t.ndim == 1:
            self.t = self.t[None]
        c = self.R.shape[0]
        if self.R.shape[1:] != (3, 3) or tuple(self.t.shape) != (c, 3):
            raise ValueError(f"Camera needs R (C, 3, 3) and t (C, 3), got {tuple(self.R.shape)} and {tuple(self.t.shape)}")
        for name in ("fx", "fy", "cx", "cy"):
            v = _batch(getattr(self, name), c, like=self.R)
            if tuple(v.shape) != (c,):
                raise ValueError(f"Camera.{name} must be a scalar or have shape ({c},), got {tuple(v.shape)}")
            setattr(self, name, v)
        if int(self.width) < 1 or int(self.height) < 1:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        self.width, self.height = int(self.width), int(self.height)
        if not (torch.isfinite(self.R).all() and torch.isfinite(self.t).all()):
            raise ValueError("camera R and t must be finite")
        if (self.fx.detach() <= 0).any() or (self.fy.detach() <= 0).any():
            raise ValueError("focal lengths must be positive")

    # ------------------------------------------------------------------ constructors
    @staticmethod
    def focal_from_fov(fov_deg: float, size: int) -> float:
        """Focal length (pixels) giving a field of view of ``fov_deg`` across ``size`` pixels."""
        if not 0.0 < fov_deg < 180.0:
            raise ValueError(f"field of view must lie in (0, 180) degrees, got {fov_deg}")
        return 0.5 * size / math.tan(math.radians(fov_deg) / 2)

    @classmethod
    def from_fov(
        cls,
        fov_deg: float,
        width: int,
        height: int,
        R: torch.Tensor | None = None,
        t: torch.Tensor | None = None,
        axis: str = "vertical",
    ) -> "Camera":
        """Square-pixel camera with ``fov_deg`` across the image height (or width, ``axis='horizontal'``),
        principal point at the image centre; identity pose unless R, t are given."""
        size = height if axis == "vertical" else width
        f = cls.focal_from_fov(fov_deg, size)
        R = torch.eye(3)[None] if R is None else R
        t = torch.zeros(R.shape[0] if R.ndim == 3 else 1, 3, dtype=R.dtype) if t is None else t
        return cls(f, f, (width - 1) / 2, (height - 1) / 2, R, t, width, height)

    @classmethod
    def look_at(
        cls,
        eye: torch.Tensor,
        target: torch.Tensor,
        up=(0.0, 0.0, 1.0),
        fov_deg: float = 40.0,
        width: int = 512,
        height: int = 512,
    ) -> "Camera":
        """Cameras at ``eye`` (C, 3) looking at ``target`` (C, 3) with world ``up`` towards the
        top of the image (default +Z, the body's up)."""
        eye = _float(eye).reshape(-1, 3)
        target = torch.as_tensor(target, dtype=eye.dtype).reshape(-1, 3).expand_as(eye)
        up = torch.as_tensor(up, dtype=eye.dtype).reshape(-1, 3).expand_as(eye)
        R = look_at_rotation(eye, target, up)
        t = -(R @ eye[..., None])[..., 0]
        return cls.from_fov(fov_deg, width, height, R, t)

    @classmethod
    def orbit(
        cls,
        target: torch.Tensor,
        distance: float | torch.Tensor,
        yaw_deg: float | torch.Tensor = 0.0,
        pitch_deg: float | torch.Tensor = 0.0,
        fov_deg: float = 40.0,
        width: int = 512,
        height: int = 512,
    ) -> "Camera":
        """Cameras on a circle around ``target`` (C, 3) in the Z-up world.

        yaw 0 puts the camera in front of the body (on -Y, where Anny faces), 90 on the body's
        left (+X), 180 behind; positive pitch looks down from above.
        """
        target = _float(target).reshape(-1, 3)
        yaw = torch.deg2rad(torch.as_tensor(yaw_deg, dtype=target.dtype)).reshape(-1)
        pitch = torch.deg2rad(torch.as_tensor(pitch_deg, dtype=target.dtype)).reshape(-1)
        dist = torch.as_tensor(distance, dtype=target.dtype).reshape(-1)
        n = max(target.shape[0], yaw.shape[0], pitch.shape[0], dist.shape[0])
        if any(k not in (1, n) for k in (target.shape[0], yaw.shape[0], pitch.shape[0], dist.shape[0])):
            raise ValueError(
                f"orbit: batch sizes differ (targets {target.shape[0]}, yaws {yaw.shape[0]}, "
                f"pitches {pitch.shape[0]}, distances {dist.shape[0]}); give one or C of each"
            )
        target, yaw, pitch, dist = target.expand(n, 3), yaw.expand(n), pitch.expand(n), dist.expand(n)
        offset = torch.stack(
            [torch.sin(yaw) * torch.cos(pitch), -torch.cos(yaw) * torch.cos(pitch), torch.sin(pitch)], dim=-1
        )
        return cls.look_at(target + dist[:, None] * offset, target, fov_deg=fov_deg, width=width, height=height)

    @classmethod
    def framing(
        cls,
        bounds: torch.Tensor,
        yaw_deg: float | torch.Tensor = 0.0,
        pitch_deg: float | torch.Tensor = 0.0,
        fov_deg: float = 30.0,
        width: int = 512,
        height: int = 512,
        margin: float = 0.05,
    ) -> "Camera":
        """Orbit cameras that fit the boxes ``bounds`` (C, 2, 3) in the image with a ``margin``
        (fraction of the half-size) on every side, looking at the box centres."""
        bounds = bounds.detach().reshape(-1, 2, 3)
        centre = bounds.mean(dim=1)
        probe = cls.orbit(centre, 1.0, yaw_deg, pitch_deg, fov_deg, width, height)
        n = probe.batch_size
        bounds, centre = bounds.expand(n, 2, 3), centre.expand(n, 3)
        idx = torch.tensor([[i >> 2 & 1, i >> 1 & 1, i & 1] for i in range(8)])
        corners = torch.stack([bounds[:, idx[:, k], k] for k in range(3)], dim=-1)  # (C, 8, 3)
        rel = ((corners - centre[:, None]) @ probe.R.transpose(1, 2))  # camera axes, about the target
        tan_x = (width / 2) / probe.fx * (1 - margin)
        tan_y = (height / 2) / probe.fy * (1 - margin)
        need = torch.maximum(
            rel[..., 0].abs() / tan_x[:, None] - rel[..., 2], rel[..., 1].abs() / tan_y[:, None] - rel[..., 2]
        ).max(dim=1).values
        # Keep the camera outside the box even for a very wide field of view.
        need = torch.maximum(need, (rel[..., 2].abs().max(dim=1).values + 1e-3))
        return cls.orbit(centre, need, yaw_deg, pitch_deg, fov_deg, width, height)

    # ------------------------------------------------------------------ properties
    @property
    def batch_size(self) -> int:
        return self.R.shape[0]

    @property
    def dtype(self) -> torch.dtype:
        return self.R.dtype

    @property
    def K(self) -> torch.Tensor:
        """(C, 3, 3) intrinsic matrices."""
        z, o = torch.zeros_like(self.fx), torch.ones_like(self.fx)
        return torch.stack([self.fx, z, self.cx, z, self.fy, self.cy, z, z, o], dim=-1).reshape(-1, 3, 3)

    @property
    def center(self) -> torch.Tensor:
        """(C, 3) camera centres in world coordinates, -R^T t."""
        return -(self.R.transpose(1, 2) @ self.t[..., None])[..., 0]

    def to(self, device=None, dtype: torch.dtype | None = None) -> "Camera":
        f = lambda x: x.to(device=device, dtype=dtype)  # noqa: E731
        return Camera(f(self.fx), f(self.fy), f(self.cx), f(self.cy), f(self.R), f(self.t), self.width, self.height)

    def __getitem__(self, index: int | slice) -> "Camera":
        s = slice(index, index + 1 if index != -1 else None) if isinstance(index, int) else index
        return Camera(self.fx[s], self.fy[s], self.cx[s], self.cy[s], self.R[s], self.t[s], self.width, self.height)

    def resized(self, width: int, height: int) -> "Camera":
        """The same cameras for another image size (pixel centres kept consistent)."""
        sx, sy = width / self.width, height / self.height
        return Camera(
            self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5, self.R, self.t, width, height
        )

    def cropped(self, u0: int, v0: int, u1: int, v1: int) -> "Camera":
        """The same cameras seeing only the pixel window [u0, u1) x [v0, v1) (integers; it
        may reach past the image): pixel (u, v) of the crop is pixel (u + u0, v + v0) here."""
        return Camera(self.fx, self.fy, self.cx - u0, self.cy - v0, self.R, self.t, int(u1 - u0), int(v1 - v0))

    def to_dict(self, index: int = 0) -> dict:
        """JSON-ready description of camera ``index``: K, R, t, width, height (OpenCV)."""
        return {
            "K": self.K[index].detach().cpu().double().tolist(),
            "R": self.R[index].detach().cpu().double().tolist(),
            "t": self.t[index].detach().cpu().double().tolist(),
            "width": self.width,
            "height": self.height,
            "convention": "opencv: pixel = K (R x + t), pixel centres at integer coordinates, world Z up",
        }

    @classmethod
    def from_dict(cls, d: dict, dtype: torch.dtype = torch.float32) -> "Camera":
        """Inverse of :meth:`to_dict` (one camera)."""
        try:
            K = torch.tensor(d["K"], dtype=dtype)
            R = torch.tensor(d["R"], dtype=dtype)
            t = torch.tensor(d["t"], dtype=dtype)
            w, h = int(d["width"]), int(d["height"])
        except (KeyError, TypeError) as exc:
            raise ValueError(f"camera description needs K, R, t, width, height: {exc}") from None
        if K.shape != (3, 3) or R.shape != (3, 3) or t.shape != (3,):
            raise ValueError("camera K and R must be 3x3 and t must have 3 entries")
        return cls(K[0, 0], K[1, 1], K[0, 2], K[1, 2], R, t, w, h)

    @classmethod
    def photo(cls, width: int, height: int, focal: float) -> "Camera":
        """A level camera at the world origin looking along +Y (R = ``PHOTO_R``, t = 0) with
        focal length ``focal`` pixels and the principal point at the image centre."""
        return cls(focal, focal, (width - 1) / 2, (height - 1) / 2, PHOTO_R.clone(), torch.zeros(3), width, height)

    # ------------------------------------------------------------------ transforms
    def _match(self, x: torch.Tensor) -> int:
        if x.shape[0] not in (1, self.batch_size) and self.batch_size != 1:
            raise ValueError(f"batch {x.shape[0]} does not match {self.batch_size} cameras")
        return max(x.shape[0], self.batch_size)

    def world_to_camera(self, points: torch.Tensor) -> torch.Tensor:
        """(C, N, 3) world points to camera coordinates (OpenCV axes)."""
        self._match(points)
        return points @ self.R.transpose(1, 2) + self.t[:, None]

    def camera_to_world(self, points: torch.Tensor) -> torch.Tensor:
        """(C, N, 3) camera coordinates to world points."""
        self._match(points)
        return (points - self.t[:, None]) @ self.R

    def project(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Pixels (C, N, 2) and depths z_c (C, N) of (C, N, 3) world points.

        Points behind the camera (z_c <= 0) get non-finite or meaningless pixels; check depth.
        """
        pc = self.world_to_camera(points)
        z = pc[..., 2]
        u = self.fx[:, None] * pc[..., 0] / z + self.cx[:, None]
        v = self.fy[:, None] * pc[..., 1] / z + self.cy[:, None]
        return torch.stack([u, v], dim=-1), z

    def unproject(self, pixels: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        """World points (C, N, 3) at pixels (C, N, 2) and depths z_c (C, N)."""
        x = (pixels[..., 0] - self.cx[:, None]) / self.fx[:, None] * depth
        y = (pixels[..., 1] - self.cy[:, None]) / self.fy[:, None] * depth
        return self.camera_to_world(torch.stack([x, y, depth], dim=-1))

    def pixel_grid(self, dtype: torch.dtype | None = None, device=None) -> torch.Tensor:
        """(H*W, 2) integer pixel centres (u, v) in row-major order (v slowest)."""
        dtype = dtype or self.dtype
        v, u = torch.meshgrid(
            torch.arange(self.height, dtype=dtype, device=device),
            torch.arange(self.width, dtype=dtype, device=device),
            indexing="ij",
        )
        return torch.stack([u.reshape(-1), v.reshape(-1)], dim=-1)

    def rays(self, pixels: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """World ray origins (C, N, 3) and unit directions (C, N, 3) through ``pixels`` (C or 1, N, 2),
        by default every pixel centre in row-major order (N = H*W)."""
        if pixels is None:
            pixels = self.pixel_grid(device=self.R.device)[None].expand(self.batch_size, -1, -1)
        x = (pixels[..., 0] - self.cx[:, None]) / self.fx[:, None]
        y = (pixels[..., 1] - self.cy[:, None]) / self.fy[:, None]
        d_cam = torch.stack([x, y, torch.ones_like(x)], dim=-1)
        d = torch.nn.functional.normalize(d_cam @ self.R, dim=-1)  # R^T d_cam, row vectors
        o = self.center[:, None].expand_as(d)
        return o, d

    # ------------------------------------------------------------------ other conventions
    def opengl_pose(self) -> torch.Tensor:
        """(C, 4, 4) camera-to-world matrices in the OpenGL convention (y up, looking along -z),
        as viewers such as three.js, pyrender and Blender expect."""
        rot = self.R.transpose(1, 2) @ _CV_TO_GL.to(self.R)
        pose = torch.zeros(self.batch_size, 4, 4, dtype=self.dtype, device=self.R.device)
        pose[:, :3, :3] = rot
        pose[:, :3, 3] = self.center
        pose[:, 3, 3] = 1
        return pose

    @classmethod
    def from_opengl_pose(cls, pose: torch.Tensor, fx, fy, cx, cy, width: int, height: int) -> "Camera":
        """Inverse of :meth:`opengl_pose` given intrinsics."""
        pose = pose.reshape(-1, 4, 4)
        R = (pose[:, :3, :3] @ _CV_TO_GL.to(pose)).transpose(1, 2)
        t = -(R @ pose[:, :3, 3:])[..., 0]
        return cls(fx, fy, cx, cy, R, t, width, height)


def look_at_rotation(eye: torch.Tensor, target: torch.Tensor, up: torch.Tensor) -> torch.Tensor:
    """(C, 3, 3) world-to-camera rotations (OpenCV axes) looking from ``eye`` at ``target``.

    Camera z points at the target, camera y points down (against ``up``), x = y cross z.
    Raises ValueError when the view direction is parallel to ``up``.
    """
    z = torch.nn.functional.normalize(target - eye, dim=-1)
    x = torch.linalg.cross(-up, z)
    norm = x.norm(dim=-1, keepdim=True)
    if (norm.detach() < 1e-8).any():
        raise ValueError("look_at: viewing direction is parallel to the up vector; choose another up")
    x = x / norm
    y = torch.linalg.cross(z, x)
    return torch.stack([x, y, z], dim=1)
