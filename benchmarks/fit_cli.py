"""`humanfield fit-scan` as a user runs it: wall time of a fresh process and body PVE, on
synthetic scans of the pose set's test subjects (population shapes, random units, up axis,
yaw and offset: `humanfield.data.synthetic.make_scan`).

    .venv/bin/python benchmarks/fit_cli.py [--count 20] [--kind naked|dressed] [--start learned|search] [--daemon]
                                           [--out benchmarks/results/fit_cli_DATE.json]

naked scans run with `--no-residual`, dressed ones with `--dressed` and the residual layer (the
issue-34 rows "fit-scan --no-residual" and "fit-scan with the residual layer"). Each command
runs as a fresh process (`HUMANFIELD_DAEMON=0`): its wall time includes the imports and the
model's loading; with `--daemon` (after `humanfield daemon start`) the commands go to the warm daemon. PVE: mean distance between body.ply's vertices and the true body's, in the
scan's frame, converted to mm. Seeds 100.. as `benchmarks/run.py`'s fit cases.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
EXE = str(pathlib.Path(sys.executable).with_name("humanfield"))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--count", type=int, default=20)
    ap.add_argument("--kind", choices=("naked", "dressed"), default="naked")
    ap.add_argument("--start", choices=("learned", "search"), default="learned")
    ap.add_argument("--poses", default="mocap")
    ap.add_argument("--out", default=None)
    ap.add_argument("--daemon", action="store_true", help="through a running `humanfield daemon` (warm imports and models) instead of fresh processes")
    args = ap.parse_args()

    import torch

    from humanfield.body import load_body_model
    from humanfield.data.synthetic import make_scan
    from humanfield.io import load_mesh, save_mesh

    model = load_body_model()
    rows = []
    env = dict(os.environ) if args.daemon else dict(os.environ, HUMANFIELD_DAEMON="0")
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(100, 100 + args.count):
            scan = make_scan(model, seed, args.kind, poses=args.poses)
            path = pathlib.Path(tmp) / f"scan{seed}.ply"
            save_mesh(scan.mesh, path)
            out = pathlib.Path(tmp) / f"fit{seed}"
            cmd = [EXE, "fit-scan", str(path), "--out", str(out), "--start", args.start]
            cmd += ["--no-residual"] if args.kind == "naked" else ["--dressed"]
            t = time.perf_counter()
            proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
            wall = time.perf_counter() - t
            row = {"seed": seed, "wall_s": round(wall, 1), "rc": proc.returncode}
            if proc.returncode == 0:
                body = load_mesh(out / "body.ply").vertices.double()
                truth = scan.to_scan.apply(scan.vertices.double())
                row["pve_mm"] = round(1000 * float((body - truth).norm(dim=-1).mean()) / scan.to_scan.scale, 1)
                report = json.loads((out / "report.json").read_text())
                fit = report.get("fit", report)
                row["converged"] = fit.get("converged")
                row["fallback"] = (fit.get("fallback") or {}).get("kept")
            else:
                row["error"] = proc.stderr.strip().splitlines()[-1:] or ["?"]
            rows.append(row)
            print(json.dumps(row), flush=True)
    ok = [r for r in rows if "pve_mm" in r]
    res = {
        "kind": args.kind, "start": args.start, "poses": args.poses, "count": args.count, "daemon": args.daemon, "date": datetime.date.today().isoformat(),
        "command": " ".join(sys.argv), "torch_threads": torch.get_num_threads(),
        "wall_s_median": round(statistics.median(r["wall_s"] for r in rows), 1),
        "pve_mm_mean": round(statistics.mean(r["pve_mm"] for r in ok), 1) if ok else None,
        "pve_mm_worst": max(r["pve_mm"] for r in ok) if ok else None,
        "not_converged": sum(1 for r in ok if r["converged"] is False), "failed": len(rows) - len(ok), "rows": rows,
    }  # fmt: skip
    print(json.dumps({k: v for k, v in res.items() if k != "rows"}))
    out = pathlib.Path(args.out or ROOT / "benchmarks" / "results" / f"fit_cli_{args.kind}_{args.start}_{res['date']}.json")
    out.write_text(json.dumps(res, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
