"""Ship a DeepHuman run: copy its network (vol2vol H, with the normal refinement R when the run
has one) into the package and write its provenance beside it: the configurations, the data, the
steps and seconds of each stage, and the held-out validation figures that the trainers measured.

    .venv/bin/python scripts/ship_deephuman.py .cache/dh_norm [--vol2vol-run .cache/dh_v2] [--note TEXT]

The run is a `humanfield train deephuman-normals --out` directory (H + R) or a
`humanfield train deephuman --out` directory (H alone).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import shutil
import sys


def _last_log(run: pathlib.Path, key: str | None = None) -> dict | None:
    """The run's last log row (with ``key``: the last row holding it, e.g. a held-out one)."""
    path = run / "log.jsonl"
    if not path.is_file():
        return None
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    rows = [r for r in rows if key is None or key in r]
    return rows[-1] if rows else None


BODIES = {
    "perturbed": "a perturbed true body (joint-rotation, phenotype and scale noise)",
    "truth": "the true naked body",
    "fitted": "the photo pipeline's own fit of each render (fit_photo on the mask, detector-like keypoints and noisy metric landmarks)",
}


def _trained_on(run: dict) -> str:
    """What the network's inputs were, in words, from its run configuration."""
    data, train, mix = run["data"], run.get("train", {}), run.get("mix")
    text = ("synthetic dressed Anny people (issue 7's engine) in CMU mocap poses of the training subjects; inputs: the person mask and "
            f"the semantic volume and map of {BODIES[data['body']]} (no RGB)")  # fmt: skip
    model = run.get("model", {})
    if model.get("output") == "residual":
        text += (f"; H predicts the clothing on the body (its signed distance plus growth, removal bounded to {model.get('removal_bound', 0.03):g} m), "
                 f"clamped in training to the mask's visual hull dilated by {model.get('hull_dilation', 1)} columns; at inference "
                 "(Detailer.predict) to the photo's perspective hull, every camera ray through the mask made to meet the surface, "
                 "and the removal bounded to 1 cm on the lower legs, feet and head")  # fmt: skip
    if train.get("mirror"):
        text += f"; {train['mirror']:.0%} of the examples mirrored"
    if train.get("init"):
        text += f"; fine-tuned from {train['init']}"
    if mix and train.get("mix_examples"):
        text += f"; {train.get('mix_share', 0.5):.0%} of each batch's examples from {train['mix_examples']} of {BODIES[mix['body']]}"
    return text


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run", help="the run directory holding model.safetensors and model.json")
    ap.add_argument("--vol2vol-run", help="the vol2vol run the refinement was trained on (for its last log row)")
    ap.add_argument("--note", default="", help="free text kept in the provenance")
    args = ap.parse_args()

    import torch

    from humanfield.fit.reconstruct import default_detail_checkpoint
    from humanfield.models.deephuman_data import Detailer

    run = pathlib.Path(args.run)
    src = run / "model.safetensors"
    if not src.is_file():
        sys.exit(f"error: {src} not found; train first (humanfield train deephuman / deephuman-normals)")
    det = Detailer.load(src)  # refuses a file that is not a DeepHuman network
    dest = default_detail_checkpoint()
    shutil.copyfile(src, dest)
    prov = {
        "checkpoint": dest.name,
        "bytes": dest.stat().st_size,
        "has_refiner": det.has_refiner,
        **json.loads((run / "model.json").read_text()),
        "last_log": _last_log(run),
        "vol2vol_last_log": _last_log(pathlib.Path(args.vol2vol_run)) if args.vol2vol_run else None,
        "vol2vol_last_val": _last_log(pathlib.Path(args.vol2vol_run), "val_iou_zshift") if args.vol2vol_run else None,
        "trained_on": _trained_on(json.loads(det.meta["run"])),
        "torch": torch.__version__,
        "note": args.note,
    }
    dest.with_suffix(".json").write_text(json.dumps(prov, indent=2, default=float))
    print(f"wrote {dest} ({prov['bytes'] / 1e6:.1f} MB) and {dest.with_suffix('.json')}")


if __name__ == "__main__":
    main()
