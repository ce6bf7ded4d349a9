"""Batch throughput: `humanfield batch reconstruct` over N photos with 1 and 2 Ray workers.

    .venv/bin/python benchmarks/batch.py [--photos 40] [--workers 1 2] [--options "..."] \
        [--out benchmarks/results/batch_DATE.json]

The photos are the repository's real ones (examples/ and tests/data/photos/, the hand mask
left out) repeated to N files, so every run sees the same work. Each worker count runs in a
fresh output folder (nothing skipped); the figure is photos finished per minute of wall time,
Ray's start and the workers' model loading included.
"""

from __future__ import annotations

import argparse
import datetime
import json
import pathlib
import platform
import shutil
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]


def photos() -> list[pathlib.Path]:
    found = [ROOT / "examples" / "ryota.png"]
    found += sorted(p for p in (ROOT / "tests" / "data" / "photos").iterdir() if p.suffix.lower() in (".jpg", ".png") and "mask" not in p.name)
    return found


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--photos", type=int, default=40)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--options", default="", help="reconstruct options for every photo")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / f"batch_{datetime.date.today()}.json"))
    args = ap.parse_args()

    from humanfield.batch import read_log, run_batch

    src = photos()
    work = pathlib.Path(tempfile.mkdtemp(prefix="hf-batch-"))
    inputs = work / "in"
    inputs.mkdir()
    for i in range(args.photos):
        p = src[i % len(src)]
        shutil.copy(p, inputs / f"{i:03d}_{p.name}")
    rows = []
    for n in args.workers:
        out = work / f"out{n}"
        t = time.perf_counter()
        s = run_batch("reconstruct", inputs, out, args.options.split(), workers=n)
        wall = time.perf_counter() - t
        recs = [r for r in read_log(s.log) if r["status"] != "skipped"]
        per = sorted(r["seconds"] for r in recs if r["status"] == "ok")
        row = {"workers": n, "photos": args.photos, "ok": s.ok, "failed": s.failed, "wall_s": round(wall, 1),
               "photos_per_minute": round(60 * (s.ok + s.failed) / wall, 2),
               "median_photo_s": round(per[len(per) // 2], 2) if per else None,
               "errors": sorted({r["error"] for r in recs if r["error"]})}  # fmt: skip
        rows.append(row)
        print(f"{n} worker(s): {s.ok} ok, {s.failed} failed, {wall:.0f} s wall, {row['photos_per_minute']} photos/min, median {row['median_photo_s']} s a photo", flush=True)
    result = {"benchmark": "batch reconstruct", "date": str(datetime.date.today()), "machine": platform.processor() or platform.machine(),
              "cpus": __import__("os").cpu_count(), "options": args.options, "sources": [p.name for p in src], "rows": rows,
              "command": "python " + " ".join(sys.argv)}  # fmt: skip
    pathlib.Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}")
    shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
