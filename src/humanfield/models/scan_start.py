"""The learned scan start: per-point part labels and body correspondences from a scan's or a
depth view's points, for the fitters' first hypothesis (IP-Net / PTF style).

Input: up to N points in the body world (metres, Z up; any yaw; the fitter's units and up-axis
guess already applied), centred on their bounding box. A point-voxel network:

1. a per-point MLP lifts each point's position to ``point_features`` channels;
2. the features are averaged into a ``grid``^3 voxel grid of half-size ``extent`` (an
   occupancy channel beside them) and a 3D CNN with three stride-2 levels
   (``grid``/2, /4, /8) sees the whole person;
3. every point samples each level trilinearly (IF-Net), and with the global max-pooled feature
   and its own feature a per-point head predicts
   - ``part``: logits over the 16 body parts and "outlier" (17 classes);
   - ``code``: the body's semantics code of its skin point (the rest-pose position of that point
     of the mean body, in [0, 1]^3, as :attr:`humanfield.body.BodyOutput.semantics`): a dense
     correspondence onto the body's surface.

The fitter turns each confident point into a correspondence with the mean-body vertex of the
predicted part nearest its code (:func:`correspondences`), aligns the body rigidly to them and
fits the pose; the existing search stays the fallback. The network is differentiable in its
weights only; inference is under ``torch.no_grad``.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import torch
from torch import nn

FORMAT = "humanfield.scan_start/1"
NUM_PARTS = 16
OUTLIER = NUM_PARTS  # the class of points that are not on the person


@dataclasses.dataclass(frozen=True)
class ScanStartConfig:
    """The network's size. ``extent``: half the side of the voxel cube (metres)."""

    grid: int = 32
    extent: float = 1.2
    point_features: int = 16
    channels: tuple[int, int, int] = (32, 64, 128)
    head: int = 128

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ScanStartConfig":
        d = dict(d)
        if "channels" in d:
            d["channels"] = tuple(d["channels"])
        return cls(**d)


@dataclasses.dataclass
class ScanStartOutput:
    """Per-point predictions for B clouds of N points.

    Attributes:
        part_logits: (B, N, 17) part logits (index 16: outlier).
        code: (B, N, 3) semantics codes in [0, 1]^3.
    """

    part_logits: torch.Tensor
    code: torch.Tensor

    @property
    def part_prob(self) -> torch.Tensor:
        return self.part_logits.softmax(-1)


def _block(cin: int, cout: int, stride: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv3d(cin, cout, 3, stride=stride, padding=1), nn.GroupNorm(8, cout), nn.SiLU(),
                         nn.Conv3d(cout, cout, 3, padding=1), nn.GroupNorm(8, cout), nn.SiLU())  # fmt: skip


class ScanStartNet(nn.Module):
    """Points (B, N, 3) in metres, centred -> :class:`ScanStartOutput`."""

    def __init__(self, config: ScanStartConfig = ScanStartConfig()) -> None:
        super().__init__()
        self.config = config
        f, (c1, c2, c3), h = config.point_features, config.channels, config.head
        self.point = nn.Sequential(nn.Linear(3, f), nn.SiLU(), nn.Linear(f, f), nn.SiLU())
        self.levels = nn.ModuleList([_block(f + 1, c1, 2), _block(c1, c2, 2), _block(c2, c3, 2)])
        self.head = nn.Sequential(nn.Linear(f + c1 + c2 + 2 * c3, h), nn.SiLU(), nn.Linear(h, h), nn.SiLU(), nn.Linear(h, NUM_PARTS + 1 + 3))

    def voxelise(self, x: torch.Tensor, feats: torch.Tensor) -> torch.Tensor:
        """Mean of the point features (B, N, F) per voxel, with an occupancy channel: (B, F+1, G, G, G).
        ``x`` is in the grid's normalised coordinates [-1, 1] (points outside are clamped)."""
        b, n, fdim = feats.shape
        g = self.config.grid
        ijk = ((x.clamp(-1, 1 - 1e-6) + 1) / 2 * g).long()  # (B, N, 3): x, y, z voxel index
        cell = (ijk[..., 2] * g + ijk[..., 1]) * g + ijk[..., 0]  # D=z, H=y, W=x as grid_sample reads it
        cell = cell + torch.arange(b, device=x.device)[:, None] * g**3
        flat = torch.cat([feats, torch.ones(b, n, 1, dtype=feats.dtype, device=feats.device)], -1).reshape(b * n, fdim + 1)
        grid = torch.zeros(b * g**3, fdim + 1, dtype=feats.dtype, device=feats.device).index_add(0, cell.reshape(-1), flat)
        count = grid[:, -1:].clamp_min(1.0)
        grid = torch.cat([grid[:, :-1] / count, (grid[:, -1:] > 0).to(grid.dtype)], -1)
        return grid.reshape(b, g, g, g, fdim + 1).permute(0, 4, 1, 2, 3).contiguous()

    def forward(self, points: torch.Tensor) -> ScanStartOutput:
        x = points / self.config.extent
        pf = self.point(x)
        vol = self.voxelise(x, pf)
        loc = x.clamp(-1, 1)[:, :, None, None, :]  # (B, N, 1, 1, 3) for grid_sample (x, y, z)
        per = [pf]
        for level in self.levels:
            vol = level(vol)
            per.append(nn.functional.grid_sample(vol, loc, align_corners=False, padding_mode="border")[..., 0, 0].transpose(1, 2))
        per.append(vol.amax((2, 3, 4))[:, None].expand(-1, x.shape[1], -1))
        out = self.head(torch.cat(per, -1))
        return ScanStartOutput(out[..., : NUM_PARTS + 1], torch.sigmoid(out[..., NUM_PARTS + 1 :]))

    # ------------------------------------------------------------------------------ files
    def metadata(self) -> dict[str, str]:
        return {"format": FORMAT, "config": json.dumps(self.config.to_dict())}

    def save(self, path: str | pathlib.Path, extra: dict[str, str] | None = None) -> None:
        """safetensors weights (no pickles), the config in the metadata."""
        from safetensors.torch import save_file

        from humanfield.io import atomic_path

        meta = self.metadata()
        meta.update(extra or {})
        pathlib.Path(path).parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            save_file({k: v.detach().contiguous().cpu() for k, v in self.state_dict().items()}, str(tmp), metadata=meta)

    @classmethod
    def load(cls, path: str | pathlib.Path) -> "ScanStartNet":
        from safetensors import safe_open

        path = pathlib.Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such scan-start checkpoint")
        with safe_open(str(path), framework="pt", device="cpu") as f:
            meta = f.metadata() or {}
            if meta.get("format") != FORMAT:
                raise ValueError(f"{path}: not a scan-start checkpoint (format {meta.get('format')!r})")
            state = {k: f.get_tensor(k) for k in f.keys()}
        net = cls(ScanStartConfig.from_dict(json.loads(meta["config"])))
        net.load_state_dict(state)
        net.meta = meta
        return net.eval()


def default_checkpoint() -> pathlib.Path:
    """The shipped checkpoint (trained by the command in ``models/data/scan_start.json``)."""
    return pathlib.Path(__file__).parent / "data" / "scan_start.safetensors"


def centre(points: torch.Tensor) -> torch.Tensor:
    """(..., N, 3) points minus the centre of their bounding box (the network's input frame)."""
    return points - (points.amax(-2, keepdim=True) + points.amin(-2, keepdim=True)) / 2


@torch.no_grad()
def turn_about_z(points: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """(B, N, 3) points, each cloud turned by its ``angle`` (B,) radians about the Z axis."""
    c, s = angle.cos()[:, None], angle.sin()[:, None]
    x, y = points[..., 0], points[..., 1]
    return torch.stack([c * x - s * y, s * x + c * y, points[..., 2]], -1)


def predict(net: ScanStartNet, points: torch.Tensor, count: int = 2048, generator: torch.Generator | None = None) -> tuple[torch.Tensor, ScanStartOutput]:
    """Predictions on ``count`` of each cloud's points.

    Args:
        points: (B, M, 3) or (M, 3) body-world points (metres, Z up).
    Returns:
        the indices (B, count) of the points used (into M) and their :class:`ScanStartOutput`.
    """
    single = points.dim() == 2
    pts = points[None] if single else points
    b, m, _ = pts.shape
    idx = torch.randint(m, (b, count), generator=generator) if m < count else torch.stack([torch.randperm(m, generator=generator)[:count] for _ in range(b)])
    sub = torch.gather(pts.float(), 1, idx[..., None].expand(-1, -1, 3))
    out = net(centre(sub))
    return (idx[0], ScanStartOutput(out.part_logits[0], out.code[0])) if single else (idx, out)


def correspondences(model, out: ScanStartOutput, min_prob: float = 0.5) -> tuple[torch.Tensor, torch.Tensor]:
    """Body vertices for one cloud's predictions (N points).

    Each point whose most likely class is a body part (not "outlier") with probability
    ``min_prob`` or more is matched to the vertex of that part whose semantics code is nearest
    its predicted code. Returns (vertex index (N,) long, weight (N,) float: the part
    probability, 0 for points left out).
    """
    prob = out.part_prob
    conf, part = prob.max(-1)
    sem = model.semantics.to(out.code.dtype)
    vpart = model.part
    vid = torch.zeros(part.shape[0], dtype=torch.long)
    for p in torch.unique(part).tolist():  # nearest code among the part's own vertices
        if p == OUTLIER:
            continue
        rows, cols = torch.nonzero(part == p)[:, 0], torch.nonzero(vpart == p)[:, 0]
        if cols.numel():
            vid[rows] = cols[torch.cdist(out.code[rows], sem[cols]).argmin(1)]
    w = torch.where((part != OUTLIER) & (conf >= min_prob), conf, torch.zeros_like(conf))
    return vid, w

