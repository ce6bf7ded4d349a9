"""Ship an ImpHMR training run: copy its network into the package and write its provenance
(configuration, data, steps, time, and its accuracy on the held-out validation subjects).

    .venv/bin/python scripts/ship_imphmr.py .cache/imphmr_run [--data DIR] [--esv-subjects 20]
"""

from __future__ import annotations

import argparse
import json
import pathlib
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
    shards = sorted(p for p in data.glob(f"val-*-{net.cfg.input_size}-*.safetensors") if ("-w-" in p.name) == net.cfg.world_input)
    val = load(shards)
    model = load_body_model()
    t = time.perf_counter()
    metrics = evaluate_regressor(net, BodyHead(model), val, esv_subjects=args.esv_subjects)
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines() if line.strip()]
    depth_std, phen_rmse = validation_errors(net, val)
    dest = default_checkpoint()
    # The measured errors travel with the network: the lifter's depth (fit/photo.py's depth
    # term) and the phenotypes' (the fit's prior where the photo cannot decide).
    from humanfield.models.imphmr import save_network

    extra = {k: v for k, v in meta.items() if k not in ("format", "config")}
    extra["shape_rmse"] = json.dumps([round(x, 4) for x in phen_rmse])
    if depth_std is not None:
        extra["lifted_depth_std_m"] = json.dumps([round(x, 4) for x in depth_std])
    save_network(dest, net, extra)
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
        "lifted_depth_std_m": depth_std,
        "shape_rmse": phen_rmse,
        "last_log": log[-1] if log else None,
        "torch": torch.__version__,
        "note": args.note,
    }
    dest.with_suffix(".json").write_text(json.dumps(prov, indent=2))
    print(json.dumps(prov["validation"]), file=sys.stderr)
    print(f"wrote {dest} and {dest.with_suffix('.json')}")


def validation_errors(net, val) -> tuple[list[float] | None, list[float]]:
    """One pass over the validation examples (with their world landmarks when the network reads
    them): the lifting path's root-mean-square depth error (m) about the hips per landmark (33,;
    None without the path) and the phenotypes' (clamped to 0..1, as the regressor uses them)
    root-mean-square error (S,)."""
    import torch

    from humanfield.models.imphmr import predict_params
    from humanfield.models.imphmr_train import ImpHMRTrainConfig, inputs, world_of

    net.eval()
    sq_depth, sq_shape, n = 0.0, 0.0, 0
    for s in range(0, val["mask"].shape[0], 128):
        b = {k: v[s : s + 128] for k, v in val.items()}
        w = world_of(b, ImpHMRTrainConfig(), None, False)
        with torch.no_grad():
            p = predict_params(net, inputs(b, net.cfg.input_size, net.cfg.heatmap_sigma), False, w.get("world"), w.get("world_ok"))
        if p.get("lifted") is not None:
            sq_depth = sq_depth + ((p["lifted"][..., 2] - b["kp3d"][..., 2]) ** 2).sum(0)
        sq_shape = sq_shape + ((p["shape"].clamp(0, 1) - b["shape"]) ** 2).sum(0)
        n += b["mask"].shape[0]
    depth = (sq_depth / n).sqrt().tolist() if isinstance(sq_depth, torch.Tensor) else None
    return depth, (sq_shape / n).sqrt().tolist()


if __name__ == "__main__":
    main()
