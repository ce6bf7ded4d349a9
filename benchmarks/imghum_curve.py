"""Learning curve of an imGHUM training run: every snapshot evaluated on the same held-out bodies.

    .venv/bin/python benchmarks/imghum_curve.py runs/imghum_cpu [--bodies 10] [--resolution 128]

Reads RUN/snapshots/model-STEP.safetensors (``humanfield train ... --snapshot-every N``) and
RUN/log.jsonl; writes benchmarks/results/imghum_curve.json: per snapshot the step, training
seconds, IoU, Chamfer x1e-3, normal consistency and surface |sdf| (mm).
"""

from __future__ import annotations

import argparse
import json
import pathlib


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run")
    ap.add_argument("--bodies", type=int, default=10)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--steps", type=int, nargs="+", help="only these snapshot steps (default: all)")
    ap.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results" / "imghum_curve.json"))
    args = ap.parse_args()

    from humanfield.body import load_body_model
    from humanfield.models.evaluate import evaluate_imghum

    run = pathlib.Path(args.run)
    log = {r["step"]: r for r in (json.loads(x) for x in (run / "log.jsonl").read_text().splitlines())}
    model = load_body_model()
    rows = []
    for snap in sorted((run / "snapshots").glob("model-*.safetensors")):
        step = int(snap.stem.split("-")[1])
        if args.steps and step not in args.steps:
            continue
        rep = evaluate_imghum(snap, bodies=args.bodies, seed=7, resolution=args.resolution, samples=10_000, iou_samples=50_000, model=model)
        s = rep["summary"]
        row = {"step": step, "train_seconds": log.get(step, {}).get("seconds")}
        row.update({k: s[k]["mean"] for k in ("iou", "chamfer_x1e3", "nc", "surface_sdf_mm", "semantics_cm")})
        rows.append(row)
        print(row, flush=True)
    steps = f" --steps {' '.join(map(str, args.steps))}" if args.steps else ""
    record = {"command": f"benchmarks/imghum_curve.py {args.run} --bodies {args.bodies} --resolution {args.resolution}{steps}", "rows": rows}
    pathlib.Path(args.out).write_text(json.dumps(record, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
