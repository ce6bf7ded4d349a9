"""Ship an ImpHMR training run: copy its network into the package and write its provenance
(configuration, data, steps, time, and its accuracy on the held-out validation subjects).

    .venv/bin/python scripts/ship_imphmr.py .cache/imphmr_run [--data DIR] [--esv-subjects 20]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import shutil
import sys
import time


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run", help="a `humanfield train imphmr --out` directory")
    ap.add_argument("--data", help="its data cache (default: $HUMANFIELD_CACHE_DIR/imphmr_data)")
    ap.add_argument("--esv-subjects", type=int, default=20)
    ap.add_argument("--note", default="", help="free text kept in the provenance (e.g. the legs of a resumed run)")
    args = ap.parse_args()

    import torch

    from humanfield.body import load_body_model
    from humanfield.models.imphmr import default_checkpoint
    from humanfield.models.imphmr_train import BodyHead, evaluate_regressor, load, load_network
    from humanfield.paths import cache_dir

    run = pathlib.Path(args.run)
    net, meta = load_network(run / "model.safetensors")
    data = pathlib.Path(args.data) if args.data else cache_dir() / "imphmr_data"
    val = load(sorted(data.glob(f"val-*-{net.cfg.input_size}-*.safetensors")))
    model = load_body_model()
    t = time.perf_counter()
    metrics = evaluate_regressor(net, BodyHead(model), val, esv_subjects=args.esv_subjects)
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines() if line.strip()]
    dest = default_checkpoint()
    shutil.copyfile(run / "model.safetensors", dest)
    prov = {
        "checkpoint": dest.name,
        "bytes": dest.stat().st_size,
        "run": json.loads(meta["run"]),
        "step": int(meta["step"]),
        "train_seconds_of_last_session": float(meta.get("train_seconds", 0)),
        "data_seconds": float(meta.get("data_seconds", 0)),
        "threads": meta.get("threads"),
        "train_subjects": meta.get("train_subjects"),
        "val_subjects": meta.get("val_subjects"),
        "validation": {"examples": int(val["mask"].shape[0]), "esv_subjects": args.esv_subjects, **metrics, "eval_seconds": time.perf_counter() - t},
        "last_log": log[-1] if log else None,
        "torch": torch.__version__,
        "note": args.note,
    }
    dest.with_suffix(".json").write_text(json.dumps(prov, indent=2))
    print(json.dumps(prov["validation"]), file=sys.stderr)
    print(f"wrote {dest} and {dest.with_suffix('.json')}")


if __name__ == "__main__":
    main()
