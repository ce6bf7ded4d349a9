"""Benchmarks (not tests), one module per area under ``benchmarks/areas/``:

- ``fields``: extraction (octree, dense), MeshField throughput and signs, the body's forward
  pass, rendering and soft silhouettes;
- ``scan``: fitting synthetic scans and clouds with known truth;
- ``photo``: real photos and renders with known truth;
- ``imphmr``: the regressor's speed and ESV;
- ``deephuman``: vol2vol on held-out people, the real photo, its speed;
- ``imghum``: the learned body model on held-out bodies.

    .venv/bin/python benchmarks/run.py [--quick] [--out benchmarks/results/latest.json]
    .venv/bin/python benchmarks/run.py --list
    .venv/bin/python benchmarks/run.py --only CASE[:ARG:...] [CASE ...]     e.g. photo:real:0 fit:naked:20

Each case runs in a fresh subprocess so its peak memory (ru_maxrss) is its own. Figures and
their history: docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import platform
import subprocess
import sys

import torch

from areas import deephuman, fields, imghum, imphmr, photo, scan

# case name -> (area module, the function of the case's colon-separated arguments)
CASES = {
    "extract": ("fields", lambda m, r, poses="uniform": fields.case_extract(m, int(r), poses)),
    "meshfield": ("fields", lambda n: fields.case_meshfield(int(n))),
    "signs": ("fields", lambda n=6: fields.case_signs(int(n))),
    "body": ("fields", lambda b: fields.case_body(int(b))),
    "render": ("fields", lambda n, poses="uniform": fields.case_render(int(n), poses)),
    "silhouette": ("fields", lambda n: fields.case_silhouette(int(n))),
    "fit": ("scan", lambda k, n, poses="mocap", prior="hand", start="search": scan.case_fit(k, int(n), poses, prior, start)),
    "photo": ("photo", lambda k, n=20, prior="hand", shape="phenotypes", init="fit": photo.case_photo(k, int(n), prior, shape, init)),
    "imphmr-speed": ("imphmr", lambda n=50: imphmr.case_imphmr_speed(int(n))),
    "esv": ("imphmr", lambda s=4, v=12: imphmr.case_esv(int(s), int(v))),
    "deephuman": ("deephuman", lambda n=32, fine="", body="": deephuman.case_deephuman(int(n), fine == "fine", body or None)),
    "deephuman-real": ("deephuman", lambda: deephuman.case_deephuman_real()),
    "deephuman-noise": ("deephuman", lambda n=3: deephuman.case_deephuman_noise(int(n))),
    "deephuman-speed": ("deephuman", lambda n=3: deephuman.case_deephuman_speed(int(n))),
    "deephuman-mask-error": ("deephuman", lambda: deephuman.case_mask_error()),
    "deephuman-fine": ("deephuman", lambda n=32, body="fitted", outline="outline": deephuman.case_deephuman_fine(int(n), body, outline == "outline")),
    "deephuman-train-gap": ("deephuman", lambda n=32: deephuman.case_deephuman_train_gap(int(n))),
    "deephuman-dressed": ("deephuman", lambda: deephuman.case_deephuman_dressed()),
    "deephuman-ceiling": ("deephuman", lambda n=32: deephuman.case_deephuman_ceiling(int(n))),
    "deephuman-real-masks": ("deephuman", lambda detail="": deephuman.case_deephuman_real_masks(detail)),
    "imghum": ("imghum", lambda n=100, r=256, poses="mocap", ckpt="": imghum.case_imghum(int(n), int(r), poses, ckpt or None)),
}  # fmt: skip


def _sub(name: str, *args) -> dict:
    cmd = [sys.executable, __file__, "--case", name, *map(str, args)]
    out = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--case", nargs="+", help=argparse.SUPPRESS)  # one case in this process (run.py runs each in a subprocess)
    ap.add_argument("--list", action="store_true", help="list the case names by area and exit")
    ap.add_argument("--only", nargs="+", help="run only these cases, e.g. render:512 silhouette:128 (writes --out too)")
    ap.add_argument("--quick", action="store_true", help="skip the slow dense 256 and 1M-point cases")
    ap.add_argument("--out", default=str(pathlib.Path(__file__).parent / "results" / "latest.json"))
    args = ap.parse_args()
    if args.list:
        for area in dict.fromkeys(a for a, _ in CASES.values()):
            print(f"{area}: " + ", ".join(n for n, (a, _) in CASES.items() if a == area))
        return
    if args.case:
        name, *rest = args.case
        fn = CASES[name][1]
        print(json.dumps(fn(*rest)))
        return
    rows = []
    if args.only:
        for spec in args.only:
            name, *rest = spec.split(":")
            rows.append(_sub(name, *rest))
            print(rows[-1], flush=True)
    for res in () if args.only else (128, 256, 512):
        rows.append(_sub("extract", "octree", res))
        print(rows[-1], flush=True)
    for res in () if args.only else (128,) if args.quick else (128, 256):
        rows.append(_sub("extract", "dense", res))
        print(rows[-1], flush=True)
    if not args.only:
        rows.append(_sub("meshfield", 100_000 if args.quick else 1_000_000))
        print(rows[-1], flush=True)
    for b in () if args.only else (1, 16, 64):
        rows.append(_sub("body", b))
        print(rows[-1], flush=True)
    if not args.only:
        for name, arg in (("render", 512), ("silhouette", 128)):
            rows.append(_sub(name, arg))
            print(rows[-1], flush=True)
        for kind, n in (("naked", 20), ("partial", 5), ("dressed", 3)):
            rows.append(_sub("fit", kind, n))
            print(rows[-1], flush=True)
        for kind, n in (("real", 0), ("synthetic", 20)):
            rows.append(_sub("photo", kind, n))
            print(rows[-1], flush=True)
        rows.append(_sub("imghum", 100, 256))
        print(rows[-1], flush=True)
    meta = {"python": platform.python_version(), "torch": torch.__version__, "cpus": __import__("os").cpu_count(), "machine": platform.machine()}
    path = pathlib.Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    if args.only and path.exists():
        # Partial runs update their rows of the existing file and keep the others.
        old = json.loads(path.read_text())
        fresh = {r["case"] for r in rows}
        rows = [r for r in old.get("rows", []) if r["case"] not in fresh] + rows
    path.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))
    from rich.console import Console
    from rich.table import Table

    table = Table(title="humanfield benchmarks")
    for col in ("case", "seconds", "field_queries", "peak_rss_mb", "other"):
        table.add_column(col)
    for r in rows:
        other = {k: (round(v, 4) if isinstance(v, float) else v) for k, v in r.items() if k not in ("case", "seconds", "field_queries", "peak_rss_mb")}
        table.add_row(r["case"], f"{r.get('seconds', float('nan')):.3f}", str(r.get("field_queries", "")), f"{r.get('peak_rss_mb', 0):.0f}", json.dumps(other))
    Console().print(table)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
