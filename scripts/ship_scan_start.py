"""Ship a scan-start training run: copy its network into the package, write its provenance
(command, configuration, data, steps, minutes, held-out figures) and the reference output that
tests/test_scan_start.py compares the shipped checkpoint against.

    .venv/bin/python scripts/ship_scan_start.py runs/scan_start [--note "..."]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import shutil

ROOT = pathlib.Path(__file__).resolve().parents[1]


def reference_input():
    """The fixed cloud the reference output is of: 512 points of a body of the pose set's
    validation subjects (scan-data stream 0, example 0, no noise), centred."""
    import dataclasses

    from humanfield.body import load_body_model
    from humanfield.data.scan_data import ScanDataConfig, make_batch
    from humanfield.models.scan_start import centre

    cfg = dataclasses.replace(ScanDataConfig(points=512, batch_size=1, split="val", dressed=0.0, noise=(0.0, 0.0), holes=0, outliers=0.0))
    return centre(make_batch(load_body_model(), cfg, seed=0, index=0).points)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run", help="a `humanfield train scan-start --out` directory")
    ap.add_argument("--note", default="")
    args = ap.parse_args()

    import torch

    from humanfield.models.scan_start import ScanStartNet, default_checkpoint

    run = pathlib.Path(args.run)
    net = ScanStartNet.load(run / "model.safetensors")
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines() if line.strip()]
    held = [r for r in log if "val_part_accuracy" in r]
    dest = default_checkpoint()
    shutil.copyfile(run / "model.safetensors", dest)
    minutes = sum(r["seconds"] for r, nxt in zip(log, log[1:] + [None]) if nxt is None or nxt["seconds"] < r["seconds"]) / 60
    prov = {
        "command": "humanfield train scan-start --config configs/scan_start.json --out runs/scan_start --threads 1",
        "machine": "this project's 2-core CPU (no GPU), beside another training run",
        "format": net.meta["format"],
        "config": json.loads(net.meta["run"]),
        "steps": int(net.meta["step"]),
        "train_minutes": round(minutes, 1),
        "data": {
            "people": "the pose set's training subjects (CMU 01, 03, 07, 131, 135; mirrored, 0.03 rad noise, limbs mixed "
                      "across frames with p 0.3), 15% hand-set sampler poses and, from step 4,000, 12% sat on a chair and 10% lying, "
                      "any yaw, Anny's population shapes (ages 5-90)",
            "views": "half full scans, half single depth views from any side (elevation -15..40 deg); noise 0-4 mm, holes, "
                     "up to 3% outliers; half dressed in the engine's outfits (shirts, trousers, skirts, dresses, hoods, hair)",
            "held_out": "the same on the validation subjects (CMU 05, 55); from step 4,500 with the sitting and lying shares "
                        "too (the curve's figures before and after are of different sets)",
        },
        "held_out": held[-1] if held else None,
        "held_out_curve": [{k: r[k] for k in ("step", "val_part_accuracy", "val_corr_median_m", "val_corr_mean_m")} for r in held],
        "torch": torch.__version__,
        "note": args.note,
    }  # fmt: skip
    dest.with_suffix(".json").write_text(json.dumps(prov, indent=1))
    x = reference_input()
    with torch.no_grad():
        out = net(x)
    ref = {"points": x[0, :8].tolist(), "part_logits": out.part_logits[0, :8].tolist(), "code": out.code[0, :8].tolist(),
           "part_argmax_all": out.part_logits[0].argmax(-1).tolist()}  # fmt: skip
    (ROOT / "tests" / "data" / "scan_start_reference.json").write_text(json.dumps(ref))
    print(f"wrote {dest}, {dest.with_suffix('.json')} and tests/data/scan_start_reference.json (step {prov['steps']})")


if __name__ == "__main__":
    main()
