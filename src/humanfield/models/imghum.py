"""imGHUM on Anny: one network for the signed distance and semantics of every body and pose.

Architecture (imGHUM, Alldieck et al. 2021, §3, with three changes we say out loud):

* **Parts.** The 16 body parts of :mod:`humanfield.body.parts` each own a small MLP. A part's
  network sees the query point in the local frame of the part's reference bone (so a rigid
  limb motion is a change of coordinates, not something to learn), the Euler angles of the
  joints of its own and neighbouring parts, and the shape code (phenotypes).
* **Routing (ours).** imGHUM sends every point through every part network. On a CPU that is
  too slow, so each point is routed to the ``k`` parts whose skeleton (a few bone segments,
  "capsules" of a per-body radius) is nearest, and the part outputs are blended with weights
  ``w_i ~ (e_(k+1) - e_i)^2``, where ``e`` is the distance to a part's capsule. A weight falls
  to zero exactly when its part leaves the k nearest, so the blended field is continuous
  (and C1 in the distances) although each point visits only k networks.
* **A capsule base (ours).** Each part predicts a correction to its capsule's signed distance,
  and its semantics a correction to the point mapped into the mean body's rest pose by the
  part's bone. An untrained network is therefore already a coarse body (a union of capsules
  with roughly the right semantics), and training spends its few CPU iterations on detail.

``ImGHUMConfig(parts="single")`` is the ablation baseline: one MLP of about the same parameter
count over all points, in the root frame, conditioned on the whole pose (same base and routing).

Shapes: points (B, N, 3) metres in the body's world frame; a :class:`Skeleton` per body.
Everything is differentiable w.r.t. the points, the network weights and the skeleton
(hence w.r.t. pose and shape, through the body model that made the skeleton).
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
from typing import Literal

import torch
from torch import nn

from humanfield.body.parts import PART_NAMES, bone_to_part

FORMAT = "humanfield.imghum/1"


def options_from_dict(cls, d: dict, what: str):
    """A frozen options dataclass from a config-file section; unknown keys are an error."""
    unknown = set(d) - {f.name for f in dataclasses.fields(cls)}
    if unknown:
        raise ValueError(f"unknown imGHUM {what} options: {sorted(unknown)}")
    return cls(**d)

# Reference bone of each part (its local frame).
PART_FRAME_BONE: dict[str, str] = {
    "head": "head", "neck": "neck02", "torso": "spine02", "pelvis": "root",
    "upperarm_l": "upperarm01.L", "upperarm_r": "upperarm01.R",
    "lowerarm_l": "lowerarm01.L", "lowerarm_r": "lowerarm01.R",
    "hand_l": "wrist.L", "hand_r": "wrist.R",
    "upperleg_l": "upperleg01.L", "upperleg_r": "upperleg01.R",
    "lowerleg_l": "lowerleg01.L", "lowerleg_r": "lowerleg01.R",
    "foot_l": "foot.L", "foot_r": "foot.R",
}

# Routing segments of each part: (bone, end bone, factor, mode). mode "to": from the bone's head
# towards the end bone's head, scaled by factor; "axis": along the bone's y axis, factor times
# the head-to-end distance long.
_SEGMENTS: dict[str, list[tuple[str, str, float, str]]] = {
    "head": [("head", "eye.L", 2.0, "axis")],
    "neck": [("neck01", "head", 1.0, "to")],
    "torso": [("spine04", "neck01", 1.0, "to"), ("clavicle.L", "shoulder01.L", 1.0, "to"), ("clavicle.R", "shoulder01.R", 1.0, "to")],
    "pelvis": [("spine05", "spine04", 1.0, "to"), ("pelvis.L", "upperleg01.L", 1.0, "to"), ("pelvis.R", "upperleg01.R", 1.0, "to")],
}
for _s in ("l", "r"):
    _S = _s.upper()
    _SEGMENTS[f"upperarm_{_s}"] = [(f"shoulder01.{_S}", f"lowerarm01.{_S}", 1.0, "to")]
    _SEGMENTS[f"lowerarm_{_s}"] = [(f"lowerarm01.{_S}", f"wrist.{_S}", 1.0, "to")]
    _SEGMENTS[f"hand_{_s}"] = [(f"wrist.{_S}", f"finger3-1.{_S}", 1.7, "to")]
    _SEGMENTS[f"upperleg_{_s}"] = [(f"upperleg01.{_S}", f"lowerleg01.{_S}", 1.0, "to")]
    _SEGMENTS[f"lowerleg_{_s}"] = [(f"lowerleg01.{_S}", f"foot.{_S}", 1.0, "to")]
    _SEGMENTS[f"foot_{_s}"] = [(f"foot.{_S}", f"toe3-1.{_S}", 1.25, "to")]

SDF_SCALE = 0.05  # metres: the network's sdf correction is this times its output
SEM_SCALE = 0.1  # the network's semantics correction is this times its output


@dataclasses.dataclass(frozen=True)
class ImGHUMConfig:
    """Network options (stored in every checkpoint).

    Attributes:
        parts: "parts" (one MLP per body part, imGHUM) or "single" (one MLP, the ablation).
        width, depth: hidden width and number of hidden layers of each part MLP.
        single_width: hidden width of the single MLP (None: chosen to match the part-based
            parameter count within a few per cent).
        k: parts per point (routing); 2 or 3.
        activation: "softplus" (IGR / imGHUM, with sharpness ``beta``) or "silu" (smooth too,
            and about 20x cheaper to evaluate on a CPU).
        beta: Softplus sharpness (IGR / imGHUM use 100).
        local_scale: metres per unit of the networks' input coordinates (a limb's thickness,
            so that the default initialisation already resolves features of that size).
        pose_joints: the joints whose rotations condition the parts: "sampler" (the hand-set
            sampler's 22 posed joints, as the first checkpoints) or "driven" (every joint the
            pose set's real motion drives: also the five spine links, the neck, the clavicles,
            the pelvis sides and the toes; a crouch or a bow is mostly spine).
        pose_code: how a joint's rotation is coded: "euler" (xyz Euler angles, imGHUM) or
            "rot6d" (the first two columns of the rotation matrix minus the identity's:
            continuous, where Euler angles jump for the large rotations of real poses).
    """

    parts: Literal["parts", "single"] = "parts"
    width: int = 64
    depth: int = 4
    single_width: int | None = None
    k: int = 2
    activation: Literal["softplus", "silu"] = "softplus"
    beta: float = 100.0
    local_scale: float = 0.1
    pose_joints: Literal["sampler", "driven"] = "sampler"
    pose_code: Literal["euler", "rot6d"] = "euler"

    def __post_init__(self) -> None:
        if self.pose_joints not in ("sampler", "driven"):
            raise ValueError(f"pose_joints must be 'sampler' or 'driven', got {self.pose_joints!r}")
        if self.pose_code not in ("euler", "rot6d"):
            raise ValueError(f"pose_code must be 'euler' or 'rot6d', got {self.pose_code!r}")
        if self.parts not in ("parts", "single"):
            raise ValueError(f"parts must be 'parts' or 'single', got {self.parts!r}")
        if self.width < 4 or self.depth < 1:
            raise ValueError("width must be >= 4 and depth >= 1")
        if self.activation not in ("softplus", "silu"):
            raise ValueError(f"activation must be 'softplus' or 'silu', got {self.activation!r}")
        if not 1 <= self.k <= 4:
            raise ValueError("k must lie in [1, 4]")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ImGHUMConfig":
        return options_from_dict(cls, d, "model")


@dataclasses.dataclass
class Skeleton:
    """What the network needs to know about B bodies (computed from the body model once).

    Attributes:
        frames: (B, P, 4, 4) world transforms of the parts' reference bones.
        segments: (B, S, 2, 3) routing segment end points, metres.
        radius: (B, P) capsule radius of each part (median distance of its skin to its segments).
        pose: (B, D) code of the conditioning joints' rotations (:func:`pose_code`: xyz Euler
            angles in radians, or 6D rotation features; ``spec.code_dim`` numbers per joint).
        shape: (B, C) shape code in [0, 1].
    """

    frames: torch.Tensor
    segments: torch.Tensor
    radius: torch.Tensor
    pose: torch.Tensor
    shape: torch.Tensor

    @property
    def batch_size(self) -> int:
        return self.frames.shape[0]

    def __getitem__(self, index) -> "Skeleton":
        return Skeleton(*(getattr(self, f.name)[index] for f in dataclasses.fields(self)))

    def to(self, device=None, dtype=None) -> "Skeleton":
        return Skeleton(*(getattr(self, f.name).to(device=device, dtype=dtype) for f in dataclasses.fields(self)))

    def as_dict(self, prefix: str = "") -> dict[str, torch.Tensor]:
        return {prefix + f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, d: dict[str, torch.Tensor], prefix: str = "") -> "Skeleton":
        return cls(*(d[prefix + f.name] for f in dataclasses.fields(cls)))

    @staticmethod
    def cat(items: list["Skeleton"]) -> "Skeleton":
        return Skeleton(*(torch.cat([getattr(s, f.name) for s in items]) for f in dataclasses.fields(Skeleton)))


@dataclasses.dataclass(frozen=True)
class PartSpec:
    """Model-dependent index tables (built from an ``AnnyBody``; stored in checkpoints)."""

    frame_bones: list[int]  # (P,) bone index (root = 0) of each part's frame
    seg_start: list[int]  # (S,) bone index of each segment's start
    seg_end: list[int]  # (S,) bone index of each segment's end reference
    seg_factor: list[float]
    seg_axis: list[bool]  # True: along the bone's y axis
    seg_part: list[int]  # (S,) part of each segment
    pose_joints: list[int]  # (D / 3,) indices into body_pose of the coded joints
    part_joints: list[list[int]]  # per part: positions in pose_joints of its conditioning joints
    code: str = "euler"  # pose code per joint: "euler" (3 numbers) or "rot6d" (6)

    @property
    def code_dim(self) -> int:
        return 6 if self.code == "rot6d" else 3

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "PartSpec":
        return cls(**d)


def build_part_spec(model, pose_joints: str = "sampler", code: str = "euler") -> PartSpec:
    """The index tables for an Anny body model; ``pose_joints`` and ``code`` as in
    :class:`ImGHUMConfig`."""
    from humanfield.body.sampler import hinge_limits, pose_limits

    bones = list(model.bone_labels)
    parents = [int(p) for p in model._models[torch.float64].bone_parents]
    frame_bones = [bones.index(PART_FRAME_BONE[p]) for p in PART_NAMES]
    seg = [(pi, s) for pi, p in enumerate(PART_NAMES) for s in _SEGMENTS[p]]
    ball, _, _ = pose_limits(model)
    hinges = [h[0] for h in hinge_limits(model)]
    joints = sorted(set(ball) | set(hinges))
    if pose_joints == "driven":
        names = model.joint_names
        joints = sorted(set(joints) | {names.index(n) for n in _driven_joints() if n in names})
    elif pose_joints != "sampler":
        raise ValueError(f"pose_joints must be 'sampler' or 'driven', got {pose_joints!r}")
    # Part adjacency from the bone tree: a bone and its parent in different parts connect them.
    adj = {p: {p} for p in range(len(PART_NAMES))}
    for b, q in enumerate(parents):
        if q >= 0:
            pb, pq = PART_NAMES.index(bone_to_part(bones[b])), PART_NAMES.index(bone_to_part(bones[q]))
            adj[pb].add(pq)
            adj[pq].add(pb)
    joint_part = [PART_NAMES.index(bone_to_part(bones[j + 1])) for j in joints]
    part_joints = [[i for i, jp in enumerate(joint_part) if jp in adj[p]] for p in range(len(PART_NAMES))]
    return PartSpec(
        frame_bones=frame_bones,
        seg_start=[bones.index(s[0]) for _, s in seg],
        seg_end=[bones.index(s[1]) for _, s in seg],
        seg_factor=[float(s[2]) for _, s in seg],
        seg_axis=[s[3] == "axis" for _, s in seg],
        seg_part=[pi for pi, _ in seg],
        pose_joints=joints,
        part_joints=part_joints,
        code=code,
    )


def segment_distance(points: torch.Tensor, segments: torch.Tensor) -> torch.Tensor:
    """Distance from points (B, N, 3) to segments (B, S, 2, 3): (B, N, S). Differentiable."""
    a = segments[:, None, :, 0]
    ab = segments[:, None, :, 1] - a
    ap = points[:, :, None] - a
    t = ((ap * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-12)).clamp(0, 1)
    return (ap - t[..., None] * ab).norm(dim=-1)


def _segments(spec: PartSpec, transforms: torch.Tensor) -> torch.Tensor:
    """(B, S, 2, 3) segment ends from bone transforms (B, J + 1, 4, 4)."""
    heads = transforms[..., :3, 3]
    start = heads[:, spec.seg_start]
    end_ref = heads[:, spec.seg_end]
    factor = torch.tensor(spec.seg_factor, dtype=heads.dtype, device=heads.device)[None, :, None]
    along = start + factor * (end_ref - start)
    yaxis = transforms[:, spec.seg_start, :3, 1]
    length = (end_ref - start).norm(dim=-1, keepdim=True)
    axis = start + factor * length * yaxis
    use_axis = torch.tensor(spec.seg_axis, device=heads.device)[None, :, None]
    return torch.stack([start, torch.where(use_axis, axis, along)], dim=2)


def _driven_joints() -> list[str]:
    """The joints the shipped pose set drives (its "driven" array), read from the file itself:
    importing ``humanfield.data.poses`` here would close an import cycle through the fields."""
    import numpy as np

    path = pathlib.Path(__file__).resolve().parents[1] / "data" / "assets" / "cmu_poses.npz"  # = data.poses.pose_set_path()
    with np.load(path, allow_pickle=False) as z:
        return [str(n) for n in z["driven"]]


def pose_code(spec: PartSpec, body_pose: torch.Tensor) -> torch.Tensor:
    """(B, J, 3) rotation vectors -> (B, code_dim * len(pose_joints)): xyz Euler angles
    (radians) or 6D features (R[:, :2] - I[:, :2], zero at rest). Differentiable."""
    import roma

    rv = body_pose[:, spec.pose_joints]
    if spec.code == "rot6d":
        R = roma.rotvec_to_rotmat(rv)
        eye = torch.eye(3, dtype=R.dtype, device=R.device)
        return (R[..., :2] - eye[:, :2]).flatten(1)
    return roma.rotvec_to_euler("xyz", rv).flatten(1)


def skeleton_from_output(model, params, output, spec: PartSpec | None = None) -> Skeleton:
    """The :class:`Skeleton` of posed bodies from a ``BodyOutput`` (with ``bone_transforms``)."""
    spec = spec or build_part_spec(model)
    if output.bone_transforms is None:
        raise ValueError("the body model gives no bone transforms; imGHUM needs a skeleton")
    tf = output.bone_transforms.to(params.dtype)
    seg = _segments(spec, tf)
    # Capsule radius per part: median distance of the part's vertices to its segments.
    v = output.vertices.to(params.dtype)
    d = segment_distance(v, seg)  # (B, V, S)
    seg_part = torch.tensor(spec.seg_part, device=v.device)
    vpart = output.part.to(v.device)
    radius = []
    for p in range(len(spec.frame_bones)):
        dp = d[:, vpart == p][:, :, seg_part == p].min(dim=-1).values  # (B, Vp)
        radius.append(dp.median(dim=1).values)
    return Skeleton(
        frames=tf[:, spec.frame_bones],
        segments=seg,
        radius=torch.stack(radius, dim=1),
        pose=pose_code(spec, params.body_pose),
        shape=params.shape,
    )


def skeleton_from_params(model, params, spec: PartSpec | None = None) -> Skeleton:
    """Run the body model and return the skeleton (differentiable w.r.t. ``params``)."""
    return skeleton_from_output(model, params, model(params), spec)


class _MLP(nn.Module):
    """Softplus MLP with the conditioning added in the first layer (so it is computed once
    per body, not once per point): h1 = W_x x + (W_c c)[body] + b."""

    def __init__(self, cond: int, width: int, depth: int, beta: float, activation: str = "softplus") -> None:
        super().__init__()
        self.inp = nn.Linear(3, width)
        self.cond = nn.Linear(max(cond, 1), width, bias=False)
        self.has_cond = cond > 0
        self.hidden = nn.ModuleList(nn.Linear(width, width) for _ in range(depth - 1))
        self.out = nn.Linear(width, 4)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        self.act = nn.Softplus(beta=beta) if activation == "softplus" else nn.SiLU()

    def forward(self, x: torch.Tensor, cond: torch.Tensor, body: torch.Tensor) -> torch.Tensor:
        """x (M, 3), cond (B, C), body (M,) long -> (M, 4) (sdf, semantics corrections)."""
        h = self.inp(x)
        if self.has_cond:
            h = h + self.cond(cond)[body]
        h = self.act(h)
        for layer in self.hidden:
            h = self.act(layer(h))
        return self.out(h)


class ImGHUM(nn.Module):
    """The network. ``forward(points, skeleton)`` -> (sdf (B, N), semantics (B, N, 3), part (B, N)).

    ``part`` is the routing part with the largest weight (no gradient); semantics are
    clamped to [0, 1] only by consumers that need it.
    """

    def __init__(self, spec: PartSpec, rest_frames: torch.Tensor, sem_box: torch.Tensor, config: ImGHUMConfig = ImGHUMConfig()) -> None:
        super().__init__()
        self.spec, self.config = spec, config
        self.num_parts = len(spec.frame_bones)
        self.register_buffer("rest_frames", rest_frames.float().clone())  # (P, 4, 4) mean body, rest
        self.register_buffer("sem_box", sem_box.float().clone())  # (2, 3) semantics normalisation
        self.register_buffer("seg_part", torch.tensor(spec.seg_part, dtype=torch.long))
        self.shape_dim = 6
        if config.parts == "parts":
            self.nets = nn.ModuleList(
                _MLP(spec.code_dim * len(j) + self.shape_dim, config.width, config.depth, config.beta, config.activation) for j in spec.part_joints
            )
        else:
            width = config.single_width or self._matched_width()
            self.nets = nn.ModuleList([_MLP(spec.code_dim * len(spec.pose_joints) + self.shape_dim, width, config.depth, config.beta, config.activation)])

    def _matched_width(self) -> int:
        target = sum(
            _param_count(self.spec.code_dim * len(j) + self.shape_dim, self.config.width, self.config.depth) for j in self.spec.part_joints
        )
        cond = self.spec.code_dim * len(self.spec.pose_joints) + self.shape_dim
        w = 4
        while _param_count(cond, w + 1, self.config.depth) <= target:
            w += 1
        return w

    # ------------------------------------------------------------------ pieces
    def _cond(self, skel: Skeleton, part: int | None) -> torch.Tensor:
        shape = 2 * skel.shape - 1
        if part is None:
            return torch.cat([skel.pose, shape], dim=1)
        idx = self.spec.part_joints[part]
        pose = skel.pose.view(skel.batch_size, -1, self.spec.code_dim)[:, idx].flatten(1)
        return torch.cat([pose, shape], dim=1)

    def routing(self, points: torch.Tensor, skel: Skeleton) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(parts (B, N, k) long, weights (B, N, k), capsule sdf (B, N, k)) of each point."""
        B, N, _ = points.shape
        d = segment_distance(points, skel.segments)  # (B, N, S)
        P = self.num_parts
        full = d.new_full((B, N, P), float("inf"))
        part_d = full.scatter_reduce(2, self.seg_part.expand(B, N, -1), d, reduce="amin", include_self=True)
        e = part_d - skel.radius[:, None, :]
        k = min(self.config.k, P - 1)
        vals, idx = torch.topk(e, k + 1, dim=-1, largest=False)
        w = (vals[..., k:] - vals[..., :k]).square() + 1e-12
        w = w / w.sum(-1, keepdim=True)
        return idx[..., :k], w, vals[..., :k]

    def forward(self, points: torch.Tensor, skel: Skeleton, with_semantics: bool = True):
        B, N, _ = points.shape
        parts, w, base = self.routing(points, skel)
        k = parts.shape[-1]
        dtype = self.rest_frames.dtype
        x = points.to(dtype)
        if self.config.parts == "single":
            # One MLP in the root (pelvis) frame, for every point once.
            root = PART_NAMES.index("pelvis")
            frame = skel.frames[:, root].to(dtype)
            local = torch.einsum("bji,bnj->bni", frame[:, :3, :3], x - frame[:, None, :3, 3])
            body = torch.arange(B, device=x.device).repeat_interleave(N)
            out = self.nets[0](local.reshape(-1, 3) / self.config.local_scale, self._cond(skel, None).to(dtype), body).view(B, N, 4)
            sdf = (w * base.to(dtype)).sum(-1) + SDF_SCALE * out[..., 0]
            sem = None
            if with_semantics:
                sem_base = self._sem_base(x, skel, parts, w)
                sem = sem_base + SEM_SCALE * out[..., 1:]
            return sdf, sem, parts.gather(-1, w.argmax(-1, keepdim=True))[..., 0]

        flat = parts.reshape(-1)
        order = torch.argsort(flat, stable=True)
        counts = torch.bincount(flat, minlength=self.num_parts).tolist()
        entry = order  # index into (B*N*k)
        row = entry // k  # index into (B*N)
        body = row // N
        xs = x.reshape(-1, 3)[row]
        outs = []
        start = 0
        for p, c in enumerate(counts):
            if c == 0:
                continue
            sl = slice(start, start + c)
            start += c
            frame = skel.frames[:, p].to(dtype)
            b = body[sl]
            rel = xs[sl] - frame[b, :3, 3]
            local = torch.einsum("mji,mj->mi", frame[b, :3, :3], rel)
            o = self.nets[p](local / self.config.local_scale, self._cond(skel, p).to(dtype), b)
            if with_semantics:
                rest = self.rest_frames[p]
                canon = local @ rest[:3, :3].T + rest[:3, 3]
                sem_base = (canon - self.sem_box[0]) / (self.sem_box[1] - self.sem_box[0])
                o = torch.cat([o[:, :1], sem_base + SEM_SCALE * o[:, 1:]], dim=1)
            outs.append(o)
        res_sorted = torch.cat(outs, dim=0)
        inv = torch.empty_like(order)
        inv[order] = torch.arange(order.numel(), device=order.device)
        res = res_sorted[inv].view(B, N, k, -1)
        sdf = (w * (base.to(dtype) + SDF_SCALE * res[..., 0])).sum(-1)
        sem = (w[..., None] * res[..., 1:]).sum(-2) if with_semantics else None
        return sdf, sem, parts.gather(-1, w.argmax(-1, keepdim=True))[..., 0]

    def _sem_base(self, x, skel, parts, w):
        """Blended rest-pose mapping of points through their routing parts (single-MLP mode)."""
        B, N, k = parts.shape
        fr = skel.frames.to(x.dtype)  # (B, P, 4, 4)
        out = 0
        for i in range(k):
            f = fr[torch.arange(B, device=x.device)[:, None], parts[..., i]]  # (B, N, 4, 4)
            local = torch.einsum("bnji,bnj->bni", f[..., :3, :3], x - f[..., :3, 3])
            rest = self.rest_frames[parts[..., i]]
            canon = torch.einsum("bnij,bnj->bni", rest[..., :3, :3], local) + rest[..., :3, 3]
            out = out + w[..., i, None] * (canon - self.sem_box[0]) / (self.sem_box[1] - self.sem_box[0])
        return out

    # ------------------------------------------------------------------ io
    def metadata(self) -> dict[str, str]:
        return {
            "format": FORMAT,
            "config": json.dumps(self.config.to_dict()),
            "spec": json.dumps(self.spec.to_dict()),
        }

    def save(self, path: str | pathlib.Path, extra: dict[str, str] | None = None) -> None:
        """safetensors weights (no pickles); config and index tables in the metadata."""
        from safetensors.torch import save_file

        from humanfield.io import atomic_path

        meta = self.metadata()
        meta.update(extra or {})
        with atomic_path(path) as tmp:
            save_file({k: v.detach().contiguous().cpu() for k, v in self.state_dict().items()}, str(tmp), metadata=meta)

    @classmethod
    def load(cls, path: str | pathlib.Path, device: str | torch.device = "cpu") -> "ImGHUM":
        from safetensors import safe_open

        path = pathlib.Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such imGHUM checkpoint")
        with safe_open(str(path), framework="pt", device=str(device)) as f:
            meta = f.metadata() or {}
            if meta.get("format") != FORMAT:
                raise ValueError(f"{path}: not an imGHUM checkpoint (format {meta.get('format')!r})")
            state = {k: f.get_tensor(k) for k in f.keys()}
        state.pop("_cond_index", None)  # an empty buffer of early checkpoints
        net = cls(
            PartSpec.from_dict(json.loads(meta["spec"])),
            state["rest_frames"],
            state["sem_box"],
            ImGHUMConfig.from_dict(json.loads(meta["config"])),
        )
        net.load_state_dict(state)
        net.checkpoint_metadata = meta
        return net.to(device)


def _param_count(cond: int, width: int, depth: int) -> int:
    return 3 * width + width + cond * width + (depth - 1) * (width * width + width) + 4 * width + 4


def build_imghum(model, config: ImGHUMConfig = ImGHUMConfig(), seed: int = 0) -> ImGHUM:
    """A freshly initialised network for a body model (seeded)."""
    spec = build_part_spec(model, config.pose_joints, config.pose_code)
    neutral = model.neutral_params()
    with torch.no_grad():
        out = model(neutral)
    rest_frames = out.bone_transforms[0, spec.frame_bones].float()
    rv = model.rest_vertices
    sem_box = torch.stack([rv.min(0).values, rv.max(0).values])
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        return ImGHUM(spec, rest_frames, sem_box, config)


def default_checkpoint() -> pathlib.Path:
    """The shipped checkpoint (trained by the command in ``models/data/imghum.json``)."""
    return pathlib.Path(__file__).parent / "data" / "imghum.safetensors"


def parameter_count(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())

