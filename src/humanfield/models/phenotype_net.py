"""A learned estimate of the phenotypes a photo shows: a small convolutional network on the
regressor's own inputs (the person's mask and landmark heatmaps, cropped as ImpHMR crops them,
:func:`~humanfield.models.imphmr.crop_inputs`) to Anny's six phenotypes.

Why beside ImpHMR: the ImpHMR network's phenotypes, read through its feature field's 4 x 4
rays, stay at the population's mean (R^2 0.00-0.01 on held-out subjects, docs/imphmr.md), while
this network, trained on the same examples, explains part of their spread. Its held-out RMS
error per phenotype travels with the checkpoint (``meta["rmse"]``), so that a fit takes its
estimate only where it measured better than the population prior
(:meth:`~humanfield.body.priors.PhenotypePrior.with_estimate`).

    .venv/bin/python scripts/train_phenotypes.py --data DIR --out runs/phenotypes   # (resumable)
"""

from __future__ import annotations

import json
import pathlib

import torch
from torch import nn

DATA_DIR = pathlib.Path(__file__).parent / "data"
CHECKPOINT = DATA_DIR / "phenotypes.safetensors"
FORMAT = "humanfield.phenotype-net/1"


def _block(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1), nn.BatchNorm2d(cout), nn.ReLU(),
                         nn.Conv2d(cout, cout, 3, padding=1, stride=2), nn.BatchNorm2d(cout), nn.ReLU())  # fmt: skip


class PhenotypeNet(nn.Module):
    """(B, C, S, S) regressor inputs -> (B, 6) phenotypes in (0, 1). Four stride-2 blocks,
    global average pooling, a two-layer head. Differentiable; in eval mode for inference
    (batch normalisation with its running statistics)."""

    def __init__(self, channels: int = 34, widths: tuple[int, ...] = (32, 64, 128, 128), hidden: int = 128, outputs: int = 6) -> None:
        super().__init__()
        self.config = {"channels": channels, "widths": list(widths), "hidden": hidden, "outputs": outputs}
        layers, c = [], channels
        for w in widths:
            layers.append(_block(c, w))
            c = w
        self.features = nn.Sequential(*layers, nn.AdaptiveAvgPool2d(1), nn.Flatten())
        self.head = nn.Sequential(nn.Linear(c, hidden), nn.ReLU(), nn.Linear(hidden, outputs))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.head(self.features(x)))

    def metadata(self) -> dict[str, str]:
        return {"format": FORMAT, "config": json.dumps(self.config)}


def save_phenotype_net(path: str | pathlib.Path, net: PhenotypeNet, meta: dict) -> None:
    """The weights (batch-norm statistics included) and ``meta`` (JSON-able values) as safetensors."""
    from safetensors.torch import save_file

    from humanfield.io import atomic_path

    state = {k: v.detach().contiguous() for k, v in net.state_dict().items()}
    m = {"format": FORMAT, "config": json.dumps(net.config), **{k: v if isinstance(v, str) else json.dumps(v) for k, v in meta.items()}}
    with atomic_path(path) as tmp:
        save_file(state, str(tmp), metadata=m)


def load_phenotype_net(path: str | pathlib.Path | None = None) -> tuple[PhenotypeNet, dict]:
    """(network in eval mode, metadata) of a :func:`save_phenotype_net` file (default: the shipped one)."""
    from safetensors import safe_open
    from safetensors.torch import load_file

    path = pathlib.Path(path or CHECKPOINT)
    with safe_open(str(path), "pt") as f:
        meta = dict(f.metadata() or {})
    if meta.get("format") != FORMAT:
        raise ValueError(f"{path}: not a phenotype network (format {meta.get('format')!r})")
    cfg = json.loads(meta["config"])
    net = PhenotypeNet(cfg["channels"], tuple(cfg["widths"]), cfg["hidden"], cfg["outputs"])
    net.load_state_dict(load_file(str(path)))
    return net.eval(), meta


def rmse_of(meta: dict) -> torch.Tensor | None:
    """(6,) the held-out RMS error per phenotype recorded in a checkpoint's metadata (None if absent)."""
    r = json.loads(meta.get("rmse", "null") or "null")
    return torch.tensor(r, dtype=torch.float32) if r else None
