"""Typed, validated body parameters with a JSON round trip."""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
from typing import Any

import torch

PARAMS_FORMAT = "humanfield.body_params/1"


@dataclasses.dataclass
class BodyParams:
    """Parameters of a batch of B bodies.

    Attributes:
        global_orient: (B, 3) rotation vector (radians) of the root about the body origin,
            in the body's world frame (metres, Z up, facing -Y).
        body_pose: (B, J, 3) per-joint rotation vectors (radians); for Anny, J = 103 bones in the
            model's ``joint_names`` order, each in the frame of its reference orientation.
        transl: (B, 3) translation in metres, applied after ``global_orient``.
        shape: (B, S) shape code; for Anny, S = 6 phenotypes in [0, 1]
            (gender, age, muscle, weight, height, proportions).
        model: name of the body model these parameters belong to.

    All tensors share one floating dtype and device; float32 by default, float64 works.
    Construction validates shapes, dtypes, finiteness and the [0, 1] range of ``shape``
    and raises ``ValueError`` otherwise.
    """

    global_orient: torch.Tensor
    body_pose: torch.Tensor
    transl: torch.Tensor
    shape: torch.Tensor
    model: str = "anny"

    def __post_init__(self) -> None:
        names = ("global_orient", "body_pose", "transl", "shape")
        for name in names:
            value = getattr(self, name)
            if not isinstance(value, torch.Tensor):
                raise ValueError(f"BodyParams.{name} must be a torch.Tensor, got {type(value).__name__}")
            if not value.is_floating_point():
                raise ValueError(f"BodyParams.{name} must be a floating tensor, got {value.dtype}")
        if self.global_orient.ndim != 2 or self.global_orient.shape[1] != 3:
            raise ValueError(f"global_orient must have shape (B, 3), got {tuple(self.global_orient.shape)}")
        batch = self.global_orient.shape[0]
        if batch < 1:
            raise ValueError("BodyParams needs a batch of at least one body")
        if self.body_pose.ndim != 3 or self.body_pose.shape[0] != batch or self.body_pose.shape[2] != 3:
            raise ValueError(f"body_pose must have shape ({batch}, J, 3), got {tuple(self.body_pose.shape)}")
        if tuple(self.transl.shape) != (batch, 3):
            raise ValueError(f"transl must have shape ({batch}, 3), got {tuple(self.transl.shape)}")
        if self.shape.ndim != 2 or self.shape.shape[0] != batch:
            raise ValueError(f"shape must have shape ({batch}, S), got {tuple(self.shape.shape)}")
        dtypes = {getattr(self, n).dtype for n in names}
        if len(dtypes) != 1:
            raise ValueError(f"BodyParams tensors must share one dtype, got {sorted(map(str, dtypes))}")
        devices = {getattr(self, n).device for n in names}
        if len(devices) != 1:
            raise ValueError(f"BodyParams tensors must share one device, got {sorted(map(str, devices))}")
        # One small reduction per check and a single read-back: a fit builds these at every
        # step. A tensor's sum is finite exactly when its values are (short of overflow).
        s = self.shape.detach()
        with torch.no_grad():
            stats = [getattr(self, n).detach().sum() for n in names]
            if s.numel():
                stats += [s.min(), s.max()]
            stats = torch.stack(stats).tolist()
        for name, total in zip(names, stats):
            if not math.isfinite(total):
                raise ValueError(f"BodyParams.{name} contains NaN or infinite values")
        if s.numel() and (stats[4] < 0 or stats[5] > 1):
            raise ValueError(f"BodyParams.shape (phenotypes) must lie in [0, 1], got range [{stats[4]:.3g}, {stats[5]:.3g}]")

    # ------------------------------------------------------------------ helpers
    @property
    def batch_size(self) -> int:
        return self.global_orient.shape[0]

    @property
    def num_joints(self) -> int:
        return self.body_pose.shape[1]

    @property
    def dtype(self) -> torch.dtype:
        return self.global_orient.dtype

    @property
    def device(self) -> torch.device:
        return self.global_orient.device

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> "BodyParams":
        """A copy on another device and/or dtype (differentiable, like ``Tensor.to``)."""
        return BodyParams(
            *(getattr(self, n).to(device=device, dtype=dtype) for n in ("global_orient", "body_pose", "transl", "shape")),
            model=self.model,
        )

    def detach(self) -> "BodyParams":
        return BodyParams(
            self.global_orient.detach(), self.body_pose.detach(), self.transl.detach(), self.shape.detach(), self.model
        )

    def __getitem__(self, index: int | slice) -> "BodyParams":
        """Select bodies of the batch (keeps the batch dimension)."""
        if isinstance(index, int):
            index = slice(index, index + 1 if index != -1 else None)
        return BodyParams(
            self.global_orient[index], self.body_pose[index], self.transl[index], self.shape[index], self.model
        )

    @staticmethod
    def cat(items: list["BodyParams"]) -> "BodyParams":
        if not items:
            raise ValueError("BodyParams.cat needs at least one item")
        return BodyParams(
            torch.cat([p.global_orient for p in items]),
            torch.cat([p.body_pose for p in items]),
            torch.cat([p.transl for p in items]),
            torch.cat([p.shape for p in items]),
            items[0].model,
        )

    # ------------------------------------------------------------------ JSON
    def to_dict(self, joint_names: list[str] | None = None, shape_names: list[str] | None = None) -> dict[str, Any]:
        """Plain-Python description (lists of floats), suitable for ``json.dump``."""
        d: dict[str, Any] = {
            "format": PARAMS_FORMAT,
            "model": self.model,
            "units": {"transl": "metre", "rotations": "rotation vector, radian"},
            "global_orient": self.global_orient.detach().cpu().double().tolist(),
            "body_pose": self.body_pose.detach().cpu().double().tolist(),
            "transl": self.transl.detach().cpu().double().tolist(),
            "shape": self.shape.detach().cpu().double().tolist(),
        }
        if joint_names is not None:
            d["joint_names"] = list(joint_names)
        if shape_names is not None:
            d["shape_names"] = list(shape_names)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any], dtype: torch.dtype = torch.float32) -> "BodyParams":
        """Inverse of :meth:`to_dict`; raises ``ValueError`` on missing or malformed fields."""
        if not isinstance(d, dict):
            raise ValueError("body parameters must be a JSON object")
        fmt = d.get("format", PARAMS_FORMAT)
        if fmt != PARAMS_FORMAT:
            raise ValueError(f"unsupported body parameter format {fmt!r} (expected {PARAMS_FORMAT!r})")
        values = {}
        for name in ("global_orient", "body_pose", "transl", "shape"):
            if name not in d:
                raise ValueError(f"body parameters lack the field {name!r}")
            try:
                values[name] = torch.tensor(d[name], dtype=dtype)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"body parameter field {name!r} is not a numeric array: {exc}") from None
        return cls(**values, model=str(d.get("model", "anny")))

    def save_json(self, path: str | pathlib.Path, **names: list[str] | None) -> None:
        pathlib.Path(path).write_text(json.dumps(self.to_dict(**names), indent=1))

    @classmethod
    def load_json(cls, path: str | pathlib.Path, dtype: torch.dtype = torch.float32) -> "BodyParams":
        path = pathlib.Path(path)
        if not path.exists():
            raise ValueError(f"{path}: no such file")
        try:
            data = json.loads(path.read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"{path}: not a JSON file ({exc})") from None
        if isinstance(data, dict) and "body" in data and isinstance(data["body"], dict):
            data = data["body"]  # params nested in a larger result file
        return cls.from_dict(data, dtype=dtype)

    def allclose(self, other: "BodyParams", atol: float = 1e-6) -> bool:
        return all(
            torch.allclose(getattr(self, n), getattr(other, n).to(getattr(self, n)), atol=atol)
            for n in ("global_orient", "body_pose", "transl", "shape")
        )

