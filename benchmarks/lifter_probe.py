"""Probe: how far a plain 2D-to-3D lifter gets on ImpHMR's training shards (docs/imphmr.md,
"A fourth try"). Martinez et al.'s simple baseline (1,024 wide, two residual blocks) from the
33 landmarks' crop coordinates and confidences to their root-centred 3D positions, trained
for ``--minutes`` on the training shards and scored by PA-MPJPE on the validation shards of
the held-out subjects, the metric of ``humanfield eval imphmr``.

    .venv/bin/python benchmarks/lifter_probe.py [--data DIR] [--minutes 6]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import torch
from torch import nn


def main() -> None:
    from safetensors.torch import load_file

    from humanfield.metrics import pa_mpjpe
    from humanfield.paths import cache_dir

    ap = argparse.ArgumentParser()
    ap.add_argument("--data", help="shards of `humanfield train imphmr` (default: $HUMANFIELD_CACHE_DIR/imphmr_data)")
    ap.add_argument("--minutes", type=float, default=6.0)
    ap.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results" / "lifter_probe.json"))
    args = ap.parse_args()
    data = pathlib.Path(args.data) if args.data else cache_dir() / "imphmr_data"
    torch.manual_seed(0)

    def load(split: str) -> dict[str, torch.Tensor]:
        parts = [load_file(str(f)) for f in sorted(data.glob(f"{split}-*-64-*.safetensors"))]
        if not parts:
            raise SystemExit(f"no {split} shards in {data}: run `humanfield train imphmr` (or `eval imphmr`) first")
        return {k: torch.cat([p[k] for p in parts]) for k in ("keypoints", "confidence", "kp3d")}

    def feats(b: dict[str, torch.Tensor]) -> torch.Tensor:
        seen = (b["confidence"] > 0.3).float()[..., None]
        return torch.cat([(b["keypoints"] * seen).flatten(1), seen.flatten(1), b["confidence"]], 1)

    tr, va = load("train"), load("val")
    X, Y, Xv, Yv = feats(tr), tr["kp3d"].flatten(1), feats(va), va["kp3d"]

    class Block(nn.Module):
        def __init__(self, w: int) -> None:
            super().__init__()
            self.f = nn.Sequential(nn.Linear(w, w), nn.BatchNorm1d(w), nn.ReLU(), nn.Dropout(0.3), nn.Linear(w, w), nn.BatchNorm1d(w), nn.ReLU(), nn.Dropout(0.3))

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return x + self.f(x)

    W = 1024
    net = nn.Sequential(nn.Linear(X.shape[1], W), nn.BatchNorm1d(W), nn.ReLU(), Block(W), Block(W), nn.Linear(W, Y.shape[1]))
    opt = torch.optim.Adam(net.parameters(), 1e-3)

    def evaluate() -> tuple[float, float]:
        net.eval()
        with torch.no_grad():
            P = net(Xv).view(-1, 33, 3)
        net.train()
        e = sorted(1000 * float(pa_mpjpe(P[i].double(), Yv[i].double())) for i in range(len(P)))
        return sum(e) / len(e), e[len(e) // 2]

    t0, step = time.time(), 0
    while time.time() - t0 < 60 * args.minutes:
        idx = torch.randint(0, X.shape[0], (256,))
        loss = (net(X[idx]) - Y[idx]).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        if step % 2000 == 0:
            for g in opt.param_groups:
                g["lr"] *= 0.7
            print(f"step {step} ({time.time() - t0:.0f} s): validation PA-MPJPE mean / median {'%.1f / %.1f' % evaluate()} mm", flush=True)
    mean, median = evaluate()
    res = {"train_examples": int(X.shape[0]), "val_examples": int(Xv.shape[0]), "steps": step, "seconds": round(time.time() - t0, 1),
           "val_pa_mpjpe_mm": round(mean, 1), "val_median_pa_mpjpe_mm": round(median, 1)}  # fmt: skip
    print(json.dumps(res))
    pathlib.Path(args.out).write_text(json.dumps(res, indent=2) + "\n")


if __name__ == "__main__":
    main()
