"""Standard views of a field: named yaws, auto-framed cameras, front / side / back strips."""

from __future__ import annotations

import numpy as np
import torch

from humanfield.fields.base import Field
from humanfield.geometry.camera import Camera
from humanfield.render.images import WHITE, downsample, picture, strip
from humanfield.render.trace import RenderResult, render

#: Yaw in degrees of the named views (0 = in front of the body, which faces -Y).
VIEWS = {"front": 0.0, "side": 90.0, "back": 180.0}


def view_cameras(
    field: Field,
    yaws: float | list[float] = 0.0,
    pitch: float = 0.0,
    fov: float = 30.0,
    width: int = 512,
    height: int | None = None,
    margin: float = 0.05,
    same_distance: bool = True,
) -> Camera:
    """Cameras around field 0 at the given yaws (degrees), framing its bounds with ``margin``;
    with ``same_distance`` all share the farthest distance so the body keeps one scale."""
    height = width if height is None else height
    yaw = torch.as_tensor(yaws, dtype=field.bounds.dtype).reshape(-1)
    bounds = field.bounds.detach()[:1]
    cams = Camera.framing(bounds, yaw, pitch, fov, width, height, margin)
    if not same_distance or cams.batch_size == 1:
        return cams
    centre = bounds.mean(dim=1)
    dist = (cams.center - centre).norm(dim=-1).max()
    return Camera.orbit(centre, dist, yaw, pitch, fov, width, height)


def turntable(
    field: Field,
    kind: str = "normal",
    size: int = 512,
    yaws: tuple[float, ...] = (0.0, 90.0, 180.0),
    fov: float = 30.0,
    supersample: int = 1,
    background=WHITE,
    **render_kwargs,
) -> tuple[np.ndarray, RenderResult]:
    """Front / side / back pictures of field 0 side by side in one image, and the renders."""
    cams = view_cameras(field.select(0), list(yaws), fov=fov, width=size * supersample)
    res = render(field.select(0), cams, with_semantics=kind in ("semantics", "parts"), **render_kwargs)
    pics = [downsample(picture(res, kind, v, background=background), supersample) for v in range(len(yaws))]
    return strip(pics), res
