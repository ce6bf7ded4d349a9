"""Training data for imGHUM, synthesised from the body model and cached in shards on disk.

For each body (the seeded hand-set sampler, :func:`humanfield.body.sample_bodies`; or, with
``poses="mocap"``/``"mix"``, real poses of the pose set's training subjects on population shapes,
:func:`humanfield.data.poses.sample_people`):

* ``surface``: points on the skin (area-uniform) with their unit normals, semantics and part;
* ``near``: surface points moved by Gaussian noise (half with each of ``near_sigma``), with the
  exact signed distance and the semantics of the nearest surface point (``MeshField``);
* ``uniform``: points uniform in the body's box padded by ``pad`` metres, with exact signed
  distance and semantics;
* the body's :class:`~humanfield.models.imghum.Skeleton`, so training never runs the body model,
  and its ``body_pose`` (so a network can code the pose its own way).

Shard ``i`` holds the bodies ``sample_bodies(model, shard_size, seed=config.seed + i)``; a shard
is a safetensors file named by the data configuration's hash, so changed settings never mix
with old files and an interrupted generation resumes where it stopped.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import pathlib
from typing import Callable

import torch

from humanfield.models.imghum import PartSpec, Skeleton, build_part_spec, options_from_dict, skeleton_from_output


@dataclasses.dataclass(frozen=True)
class ImGHUMDataConfig:
    """What the training set holds. Defaults follow imGHUM's per-body sampling (512 surface,
    256 near, 256 uniform points).

    Attributes:
        poses: "uniform" (the hand-set sampler, the first checkpoints), "mocap" (frames of the
            pose set's training subjects, mirrored at random, ``perturb`` radians of noise and
            ``limb_mix`` as in :func:`humanfield.data.poses.mocap_poses`, on shapes from Anny's
            population model, children included) or "mix" (``uniform_fraction`` of each shard
            from the sampler, the rest from real motion).
    """

    bodies: int = 4096
    shard_size: int = 256
    seed: int = 100_000
    surface: int = 512
    near: int = 256
    uniform: int = 256
    near_sigma: tuple[float, float] = (0.005, 0.03)
    pad: float = 0.1
    poses: str = "uniform"
    uniform_fraction: float = 0.25
    perturb: float = 0.03
    limb_mix: float = 0.3

    def __post_init__(self) -> None:
        if self.poses not in ("uniform", "mocap", "mix"):
            raise ValueError(f"poses must be 'uniform', 'mocap' or 'mix', got {self.poses!r}")
        if not 0 <= self.uniform_fraction <= 1:
            raise ValueError("uniform_fraction must lie in [0, 1]")
        if self.bodies < 1 or self.shard_size < 1:
            raise ValueError("bodies and shard_size must be positive")
        if min(self.surface, self.near, self.uniform) < 1:
            raise ValueError("surface, near and uniform point counts must be positive")

    @property
    def shards(self) -> int:
        return -(-self.bodies // self.shard_size)

    def key(self) -> str:
        d = dataclasses.asdict(self)
        d.pop("bodies")  # more bodies extend the same shards
        if self.poses == "uniform":  # the first data sets' names stay as they were
            for k in ("poses", "uniform_fraction", "perturb", "limb_mix"):
                d.pop(k)
        return hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:10]

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ImGHUMDataConfig":
        d = dict(d)
        if "near_sigma" in d:
            d["near_sigma"] = tuple(d["near_sigma"])  # JSON and TOML give lists
        return options_from_dict(cls, d, "data")


def synthesize(model, params, config: ImGHUMDataConfig, seed: int, spec: PartSpec | None = None) -> dict[str, torch.Tensor]:
    """Samples for a batch of bodies ``params`` (B): a dict of float32 / long tensors, batch first."""
    from humanfield.fields import MeshField
    from humanfield.geometry.sampling import sample_surface

    spec = spec or build_part_spec(model)
    g = torch.Generator().manual_seed(int(seed))
    with torch.no_grad():
        out = model(params)
        skel = skeleton_from_output(model, params, out, spec)
        field = MeshField.from_body(out)
        B = params.batch_size
        surf, normals, sem, part, near, uni = [], [], [], [], [], []
        for b in range(B):
            v = out.vertices[b]
            p, n, fidx, bary = sample_surface(v, out.faces, config.surface + config.near, generator=g)
            corner = out.faces[fidx]
            sem.append((bary[..., None] * out.semantics[corner]).sum(1)[: config.surface])
            part.append(out.part[corner.gather(1, bary.argmax(1, keepdim=True))[:, 0]][: config.surface])
            surf.append(p[: config.surface])
            normals.append(n[: config.surface])
            half = config.near // 2
            sigma = torch.cat([torch.full((half,), config.near_sigma[0]), torch.full((config.near - half,), config.near_sigma[1])])
            near.append(p[config.surface :] + sigma[:, None] * torch.randn(config.near, 3, generator=g))
            lo, hi = v.min(0).values - config.pad, v.max(0).values + config.pad
            uni.append(lo + (hi - lo) * torch.rand(config.uniform, 3, generator=g))
        near_t, uni_t = torch.stack(near), torch.stack(uni)
        q = field(torch.cat([near_t, uni_t], dim=1))
    data = {
        "surface_points": torch.stack(surf),
        "surface_normals": torch.stack(normals),
        "surface_semantics": torch.stack(sem),
        "surface_part": torch.stack(part),
        "near_points": near_t,
        "near_sdf": q.sdf[:, : config.near],
        "near_semantics": q.semantics[:, : config.near],
        "uniform_points": uni_t,
        "uniform_sdf": q.sdf[:, config.near :],
    }
    data = {k: v.float() if v.is_floating_point() else v for k, v in data.items()}
    data.update({k: v.float() for k, v in skel.as_dict("skeleton.").items()})
    data["params.body_pose"] = params.body_pose.float()
    return data


def shard_people(model, config: ImGHUMDataConfig, index: int):
    """The bodies of shard ``index`` (``shard_size`` of them; a pure function of the config)."""
    from humanfield.body.params import BodyParams
    from humanfield.body.sampler import sample_bodies
    from humanfield.data.poses import _on_ground, mocap_poses, population_shapes

    seed = config.seed + index
    n = config.shard_size
    if config.poses == "uniform":
        return sample_bodies(model, n, seed=seed)
    k = int(round(config.uniform_fraction * n)) if config.poses == "mix" else 0
    orient, pose, _ = mocap_poses(model, n - k, seed=seed * 3 + 1, split="train", perturb=config.perturb, limb_mix=config.limb_mix)
    mocap = _on_ground(model, orient, pose, population_shapes(model, n - k, seed=seed * 3 + 2))
    if k == 0:
        return mocap
    uni = sample_bodies(model, k, seed=seed)
    cat = lambda a, b: torch.cat([a.to(b.dtype), b])  # noqa: E731
    return BodyParams(cat(uni.global_orient, mocap.global_orient), cat(uni.body_pose, mocap.body_pose), cat(uni.transl, mocap.transl),
                      cat(uni.shape, mocap.shape), model.name)  # fmt: skip


def shard_path(root: pathlib.Path, config: ImGHUMDataConfig, index: int) -> pathlib.Path:
    return pathlib.Path(root) / f"imghum-{config.key()}" / f"shard-{index:05d}.safetensors"


def generate_shards(
    model, root: str | pathlib.Path, config: ImGHUMDataConfig, progress: Callable[[str, float], None] | None = None,
    shards: list[int] | None = None,
) -> list[pathlib.Path]:
    """Write the missing shards (all, or those in ``shards``) and return every shard's path."""
    from safetensors.torch import save_file

    from humanfield.io import atomic_path

    root = pathlib.Path(root)
    spec = build_part_spec(model)
    todo = list(range(config.shards)) if shards is None else shards
    paths = []
    for n, i in enumerate(todo):
        path = shard_path(root, config, i)
        paths.append(path)
        if not path.is_file():
            size = min(config.shard_size, config.bodies - i * config.shard_size)
            params = shard_people(model, config, i)[:size]
            data = synthesize(model, params, config, seed=config.seed + i, spec=spec)
            path.parent.mkdir(parents=True, exist_ok=True)
            meta = {"format": "humanfield.imghum_data/1", "config": json.dumps(config.to_dict()), "shard": str(i)}
            with atomic_path(path) as tmp:
                save_file({k: v.contiguous() for k, v in data.items()}, str(tmp), metadata=meta)
        if progress:
            progress("training data", (n + 1) / len(todo))
    return paths


def load_shards(paths: list[pathlib.Path]) -> dict[str, torch.Tensor]:
    """Concatenate shards into one dict of tensors (bodies first)."""
    from safetensors.torch import load_file

    parts = [load_file(str(p)) for p in paths]
    return {k: torch.cat([d[k] for d in parts]) for k in parts[0]}


def skeleton_of(data: dict[str, torch.Tensor], index: torch.Tensor | slice | None = None) -> Skeleton:
    sk = Skeleton.from_dict(data, "skeleton.")
    return sk if index is None else sk[index]
