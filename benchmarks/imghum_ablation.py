"""Part-based vs single-MLP imGHUM at equal parameter count (the issue's ablation).

Both networks are trained with the same data, schedule and number of steps (small, so the
pair fits a 2-core CPU), then evaluated on the same held-out bodies:

    .venv/bin/python benchmarks/imghum_ablation.py [--iterations 1500] [--bodies 10]

Writes benchmarks/results/imghum_ablation.json (training seconds, the loss curve and the
evaluation summary of each).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import shutil
import time

import torch


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--iterations", type=int, default=1500)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--width", type=int, default=32)
    ap.add_argument("--depth", type=int, default=3)
    ap.add_argument("--bodies", type=int, default=10)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--work", default="runs/ablation")
    ap.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results" / "imghum_ablation.json"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    from humanfield.body import load_body_model
    from humanfield.models.evaluate import evaluate_imghum
    from humanfield.models.imghum import ImGHUM, ImGHUMConfig, parameter_count
    from humanfield.models.train import RunConfig, TrainConfig, train
    from humanfield.models.data import ImGHUMDataConfig
    from humanfield.paths import cache_dir

    model = load_body_model()
    data = ImGHUMDataConfig(bodies=6144)
    results = {}
    for kind in ("parts", "single"):
        run = RunConfig(
            model=ImGHUMConfig(parts=kind, width=args.width, depth=args.depth, activation="silu"),
            data=data,
            train=TrainConfig(iterations=args.iterations, bodies_per_batch=args.batch, lr=3e-3, lr_final=0.05, lambda_d=5.0,
                              checkpoint_every=10**9, log_every=100),
        )
        out = pathlib.Path(args.work) / kind
        shutil.rmtree(out, ignore_errors=True)
        t0 = time.perf_counter()
        path = train(model, run, out, cache_dir() / "imghum_data")
        seconds = time.perf_counter() - t0
        rep = evaluate_imghum(path, bodies=args.bodies, seed=7, resolution=args.resolution, samples=10_000, iou_samples=50_000, model=model)
        log = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
        results[kind] = {
            "parameters": parameter_count(ImGHUM.load(path)),
            "train_seconds": seconds,
            "summary": {k: v["mean"] for k, v in rep["summary"].items()},
            "per_part_sdf_mm": {k: v["sdf_mm"] for k, v in rep["per_part"].items()},
            "loss_curve": log,
        }
        print(kind, results[kind]["parameters"], f"{seconds:.0f} s", results[kind]["summary"], flush=True)
    record = {"command": "benchmarks/imghum_ablation.py " + " ".join(f"--{k} {v}" for k, v in vars(args).items() if k not in ("out", "work")),
              "threads": args.threads, "results": results}
    pathlib.Path(args.out).write_text(json.dumps(record, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
