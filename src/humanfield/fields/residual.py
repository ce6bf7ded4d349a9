"""imGHUM's residual layer (supplementary §4.2): a personal dressed surface on top of the body.

An MLP S^ maps the body field's values at a point, the signed distance s and the semantics
code c, to the dressed signed distance s^ = S^(s, c). Trained per scan with the body fixed,
it describes clothing, hair and limb differences *relative to the body*, so a new pose or
shape of the body carries them along: repose and reshape a dressed scan.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib
import time
from typing import Callable

import torch
from torch import nn

from humanfield.fields.base import Field, FieldSample


class ResidualMLP(nn.Module):
    """Four ``width``-wide layers with Swish (SiLU) activations and a skip connection of the
    input into the middle (third) layer; input (s, c) -> s^.

    The network predicts a correction added to s (its last layer starts at zero, so an
    untrained layer is the body itself); s is scaled by 1 / ``s_scale`` and c mapped to
    [-1, 1] on input. Far from the body (|s| > ``reach``) the output blends back to s, so the
    dressed surface can never appear away from the body. ``fourier`` > 0 adds sin / cos of c at
    ``fourier`` octaves (2^k pi c) to the input, so offsets that change quickly over the body
    (a sleeve's end) are learnt in a few hundred steps; 0 is the paper's plain (s, c) input.
    """

    def __init__(self, width: int = 256, s_scale: float = 0.05, reach: float = 0.15, fourier: int = 0) -> None:
        super().__init__()
        self.s_scale, self.reach, self.fourier = float(s_scale), float(reach), int(fourier)
        d = 4 + 6 * self.fourier
        self.l1 = nn.Linear(d, width)
        self.l2 = nn.Linear(width, width)
        self.l3 = nn.Linear(width + d, width)
        self.l4 = nn.Linear(width, width)
        self.out = nn.Linear(width, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        self.act = nn.SiLU()

    def encode(self, s: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """The network's input (..., 4 + 6 * fourier) of s (...,) and c (..., 3)."""
        x = torch.cat([(s / self.s_scale)[..., None], 2 * c - 1], dim=-1).to(self.l1.weight.dtype)
        if self.fourier:
            freq = math.pi * 2.0 ** torch.arange(self.fourier, dtype=x.dtype, device=x.device)
            a = (x[..., 1:, None] * freq).flatten(-2)
            x = torch.cat([x, torch.sin(a), torch.cos(a)], dim=-1)
        return x

    def forward(self, s: torch.Tensor, c: torch.Tensor, x: torch.Tensor | None = None) -> torch.Tensor:
        """s (...,) metres and c (..., 3) in [0, 1] -> s^ (...,) metres. Differentiable. ``x``:
        :meth:`encode` ``(s, c)`` when already known (training samples are encoded once)."""
        x = self.encode(s, c) if x is None else x
        h = self.act(self.l1(x))
        h = self.act(self.l2(h))
        h = self.act(self.l3(torch.cat([h, x], dim=-1)))
        h = self.act(self.l4(h))
        r = self.out(h)[..., 0].to(s.dtype) * self.s_scale
        w = ((s.abs() - self.reach) / (0.5 * self.reach)).clamp(0, 1)
        return s + (1 - w) * r

    def save(self, path: str | pathlib.Path) -> None:
        """safetensors file (no pickles), with the hyper-parameters in the metadata."""
        from safetensors.torch import save_file

        from humanfield.io import atomic_path

        meta = {"format": "humanfield.residual/1", "width": str(self.l2.in_features), "s_scale": str(self.s_scale), "reach": str(self.reach), "fourier": str(self.fourier)}
        with atomic_path(path) as tmp:
            save_file({k: v.detach().contiguous() for k, v in self.state_dict().items()}, str(tmp), metadata=meta)

    @classmethod
    def load(cls, path: str | pathlib.Path) -> "ResidualMLP":
        from safetensors import safe_open

        path = pathlib.Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such file")
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            if meta.get("format") != "humanfield.residual/1":
                raise ValueError(f"{path}: not a humanfield residual layer")
            state = {k: f.get_tensor(k) for k in f.keys()}
        net = cls(int(meta["width"]), float(meta["s_scale"]), float(meta["reach"]), int(meta.get("fourier", 0)))
        net.load_state_dict(state)
        return net


class ResidualField(Field):
    """The dressed field s^(p) = mlp(s(p), c(p)) of a body field (any ``Field`` with semantics).

    Extraction, rendering and metrics use it like any other field; swap ``body`` for the
    same person in another pose or shape to repose or reshape the dressed surface.
    """

    is_exact = False
    bounds_are_tight = False

    def __init__(self, body: Field, mlp: ResidualMLP, max_offset: float = 0.1, max_inside: float = 0.03) -> None:
        self.body = body
        self.mlp = mlp
        self.max_offset = float(max_offset)
        self.max_inside = float(max_inside)

    @property
    def batch_size(self) -> int:
        return self.body.batch_size

    @property
    def bounds(self) -> torch.Tensor:
        b = self.body.bounds
        pad = torch.tensor([-self.max_offset, self.max_offset], dtype=b.dtype, device=b.device)
        return b + pad[None, :, None]

    def query(self, points: torch.Tensor, with_semantics: bool = True) -> FieldSample:
        s = self.body(points, with_semantics=True)
        if s.semantics is None:
            raise ValueError("the residual layer needs a body field with semantics")
        # The offset s - mlp is capped: the dressed surface lies at most max_offset outside the
        # body and max_inside within it, so a limb the body fit missed cannot become a blob.
        raw = self.mlp(s.sdf, s.semantics)
        sdf = s.sdf - torch.clamp(s.sdf - raw, -self.max_inside, self.max_offset)
        return FieldSample(sdf, s.semantics if with_semantics else None, s.part if with_semantics else None)


@dataclasses.dataclass
class ResidualTrainConfig:
    """Options of :func:`fit_residual`: sample counts, steps, batch, learning rate, clamp (m),
    and the MLP's width."""

    surface_samples: int = 120000
    space_samples: int = 30000
    steps: int = 1500
    batch: int = 4096
    lr: float = 1e-3
    clamp: float = 0.05
    seed: int = 0
    # 128 wide with 3 Fourier octaves of c: on two dressed synthetic scans (seeds 100, 101) the
    # dressed P2S was 3.3 / 4.1 mm in 20 s of training, against 4.4 / 4.9 mm in 43-50 s for the
    # paper's 256-wide plain input (same 1500 steps; benchmarks/residual_width.py).
    width: int = 128
    fourier: int = 3


def fit_residual(
    body: Field,
    scan_vertices: torch.Tensor,
    scan_faces: torch.Tensor,
    config: ResidualTrainConfig = ResidualTrainConfig(),
    progress: Callable[[str, float], None] | None = None,
) -> tuple[ResidualMLP, dict]:
    """Train a residual layer so that ``ResidualField(body, mlp)`` matches a scan (body world).

    Samples lie on the scan (with 3 mm and 1.5 cm Gaussian offsets) and in its box; targets are
    the scan's signed distances (generalised winding numbers, so holes are tolerated), clamped
    to +-``clamp``. The body is fixed: its (s, c) at the samples are computed once, so training
    is a pure MLP regression. Returns the layer and figures (seconds, final loss).
    """
    from humanfield.fields.mesh_field import MeshField
    from humanfield.geometry import sample_surface

    progress = progress or (lambda stage, f: None)
    t0 = time.perf_counter()
    g = torch.Generator().manual_seed(config.seed)
    v = scan_vertices.double()
    pts, _, _, _ = sample_surface(v, scan_faces, config.surface_samples, generator=g)
    half = config.surface_samples // 2
    sigma = torch.cat([torch.full((half,), 0.003), torch.full((pts.shape[0] - half,), 0.015)]).double()
    near = pts + torch.randn(pts.shape, generator=g, dtype=torch.float64) * sigma[:, None]
    lo, hi = v.amin(0) - 0.1, v.amax(0) + 0.1
    space = lo + (hi - lo) * torch.rand(config.space_samples, 3, generator=g, dtype=torch.float64)
    x = torch.cat([near, space]).float()
    # The hybrid sign is the winding number's (holes, self-intersections and the fins of
    # marching-cubes scans included; tests/test_fields.py) at a fraction of its cost.
    scan_field = MeshField(scan_vertices.float(), scan_faces, sign="hybrid")
    with torch.no_grad():
        target = scan_field(x[None], with_semantics=False).sdf[0].float()
        s = body(x[None].to(body.bounds.dtype), with_semantics=True)
    bs, bc = s.sdf[0].float().detach(), s.semantics[0].float().detach()
    progress("residual samples", 1.0)
    mlp, info = train_residual(bs, bc, target, config, progress)
    info["seconds"] = time.perf_counter() - t0
    return mlp, info


def train_residual(
    s: torch.Tensor, c: torch.Tensor, target: torch.Tensor, config: ResidualTrainConfig, progress: Callable[[str, float], None] | None = None
) -> tuple[ResidualMLP, dict]:
    """Regress target signed distances (N,) from the body's (s (N,), c (N, 3)) at samples:
    clamped L1, weighted 5x within 1 cm of the target surface; Adam with cosine decay."""
    progress = progress or (lambda stage, f: None)
    t0 = time.perf_counter()
    g = torch.Generator().manual_seed(config.seed)
    mlp = ResidualMLP(width=config.width, fourier=config.fourier)
    # Fused Adam: one kernel for all parameters instead of a dozen small ops per tensor (a third
    # of a step's time for this small network on a CPU).
    opt = torch.optim.Adam(mlp.parameters(), lr=config.lr, fused=True)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, config.steps, eta_min=config.lr * 0.05)
    tgt = target.float().clamp(-config.clamp, config.clamp)
    with torch.no_grad():
        enc = mlp.encode(s, c)  # the samples' inputs, encoded once
        wgt = 1.0 + 4.0 * (tgt.abs() < 0.01).float()
    n, batch = tgt.shape[0], min(config.batch, tgt.shape[0])
    # Batches are consecutive slices of one shuffle per epoch (each sample once per epoch):
    # one gather per epoch instead of four per step.
    pos, data = n, None
    loss = torch.zeros(())
    for step in range(config.steps):
        if pos + batch > n:
            perm = torch.randperm(n, generator=g)
            data, pos = (s[perm], enc[perm], tgt[perm], wgt[perm]), 0
        sb, eb, tb, wb = (x[pos : pos + batch] for x in data)
        pos += batch
        pred = mlp(sb, None, eb).clamp(-config.clamp, config.clamp)
        loss = (wb * (pred - tb).abs()).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 50 == 0 or step == config.steps - 1:
            progress("residual training", (step + 1) / config.steps)
    mlp.eval()
    for prm in mlp.parameters():
        prm.requires_grad_(False)
    return mlp, {"seconds": time.perf_counter() - t0, "final_loss": float(loss.detach()), "samples": int(tgt.shape[0]), "steps": config.steps}
