"""Seconds per stage of warm ``reconstruct`` calls on one photo (the model, detector and regressor
loaded once), median over ``--runs``; appends a row to results/reconstruct_stages.jsonl.

    .venv/bin/python benchmarks/reconstruct_stages.py --init regress --runs 3

To compare two commits on the same machine minutes apart, check the other one out elsewhere and
run this file with ``PYTHONPATH=OTHER/src`` (the row records which source tree ran).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import subprocess
import time


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--photo", default=str(pathlib.Path(__file__).resolve().parents[1] / "examples" / "ryota.png"))
    ap.add_argument("--init", default="regress", choices=["fit", "regress"])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--checkpoint", help="with --init regress: an ImpHMR checkpoint (default: the shipped one)")
    ap.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results" / "reconstruct_stages.jsonl"))
    args = ap.parse_args()

    import humanfield
    from humanfield.body import load_body_model
    from humanfield.fit.reconstruct import ReconstructConfig, reconstruct
    from humanfield.observe.photo import load_photo

    model = load_body_model("anny")
    photo = load_photo(args.photo)
    cfg = ReconstructConfig(init=args.init, regressor=args.checkpoint)
    reconstruct(photo, model, config=cfg)  # warm-up: detector, regressor and kernels loaded
    rows = [reconstruct(photo, model, config=cfg).report["seconds"] for _ in range(args.runs)]
    src = pathlib.Path(humanfield.__file__).resolve().parents[2]
    try:
        commit = subprocess.run(["git", "-C", str(src), "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    except OSError:
        commit = None
    row = {
        "date": time.strftime("%Y-%m-%d %H:%M"), "photo": pathlib.Path(args.photo).name, "init": args.init, "checkpoint": args.checkpoint, "runs": args.runs,
        "source": str(src), "commit": commit, "median_seconds": {k: round(statistics.median(r.get(k, 0.0) for r in rows), 3) for k in rows[0]},
        "totals": [r["total"] for r in rows],
    }  # fmt: skip
    print(json.dumps(row))
    with open(args.out, "a") as fh:
        fh.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
