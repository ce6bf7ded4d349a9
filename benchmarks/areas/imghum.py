"""The learned body model (imGHUM on Anny) against the exact bodies of held-out samples."""

from __future__ import annotations

import json

from areas.common import RESULTS


def case_imghum(bodies: int, resolution: int = 256, poses: str = "mocap", checkpoint: str | None = None) -> dict:
    """The shipped imGHUM checkpoint (or ``checkpoint``) on held-out bodies: ``poses`` mocap
    (the pose set's test subjects, population shapes: the default) or uniform (the hand-set
    sampler: the legacy case). Full report: results/imghum_eval[-uniform].json."""
    from humanfield.models.evaluate import evaluate_imghum

    rep = evaluate_imghum(checkpoint, bodies=bodies, seed=7, resolution=resolution, poses=poses)
    suffix = "" if poses == "mocap" else f"-{poses}"
    (RESULTS / f"imghum_eval{suffix}.json").write_text(json.dumps(rep, indent=1))
    s = rep["summary"]
    row = {"case": f"imghum-{bodies}-{resolution}{suffix}", "seconds": s["seconds"]["median"], "parameters": rep["parameters"], "poses": poses}
    for k in ("iou", "chamfer_x1e3", "nc", "surface_sdf_mm", "semantics_cm", "part_accuracy"):
        row[f"mean_{k}"] = s[k]["mean"]
        row[f"median_{k}"] = s[k]["median"]
    row["max_seconds"] = s["seconds"]["max"]
    row["worst_part_sdf_mm"] = max(rep["per_part"].items(), key=lambda kv: kv[1]["sdf_mm"])
    return row
