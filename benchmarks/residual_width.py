"""Residual-layer settings on dressed synthetic scans: dressed P2S and training seconds.

Fits the body once per scan (FitConfig(clothing=True)), then trains the residual layer with
each setting and measures the extracted dressed surface against the scan (P2S, mm). The
figures behind ResidualTrainConfig's defaults (docs/fitting.md):

    .venv/bin/python benchmarks/residual_width.py --seeds 100 101     # ~8 min on 2 cores
"""

from __future__ import annotations

import argparse
import json
import time

SETTINGS = [
    {"width": 256, "fourier": 0},  # the paper's plain (s, c) input
    {"width": 128, "fourier": 0},
    {"width": 128, "fourier": 2},
    {"width": 128, "fourier": 3},  # the default
    {"width": 128, "fourier": 4},
    {"width": 96, "fourier": 2},
]


def main() -> None:
    from humanfield.body import load_body_model
    from humanfield.data.synthetic import make_scan
    from humanfield.extract import extract_mesh
    from humanfield.fields import MeshField
    from humanfield.fields.residual import ResidualField, ResidualTrainConfig, fit_residual
    from humanfield.fit import FitConfig, fit_body
    from humanfield.fit.pipeline import surface_metrics
    from humanfield.geometry.mesh import Mesh
    from humanfield.observe import scan_observation

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[100, 101])
    args = ap.parse_args()
    model = load_body_model()
    for seed in args.seeds:
        scan = make_scan(model, seed, "dressed")
        obs = scan_observation(scan.mesh)
        fit = fit_body(model, obs, FitConfig(clothing=True))
        out = model(fit.params)
        body = MeshField.from_body(out)
        data = Mesh(fit.to_body.apply(obs.mesh.vertices.double()), obs.mesh.faces)
        bm = Mesh(out.vertices[0].detach().double(), out.faces)
        print(json.dumps({"seed": seed, "outfit": scan.outfit, "body_p2s_mm": round(1000 * surface_metrics(data, bm)["p2s_m"], 2)}), flush=True)
        for kw in SETTINGS:
            t = time.perf_counter()
            mlp, _ = fit_residual(body, data.vertices.float(), data.faces, ResidualTrainConfig(**kw))
            train = time.perf_counter() - t
            dressed = extract_mesh(ResidualField(body, mlp), 256).mesh
            p2s = 1000 * surface_metrics(data, dressed)["p2s_m"]
            print(json.dumps({"seed": seed, **kw, "train_s": round(train, 1), "dressed_p2s_mm": round(p2s, 2)}), flush=True)


if __name__ == "__main__":
    main()
