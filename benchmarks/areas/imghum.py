"""The learned body model (imGHUM on Anny) against the exact bodies of held-out samples."""

from __future__ import annotations

import json
import pathlib


def case_imghum(bodies: int, resolution: int = 256) -> dict:
    """The shipped imGHUM checkpoint on held-out bodies (full report: results/imghum_eval.json)."""
    from humanfield.models.evaluate import evaluate_imghum

    rep = evaluate_imghum(bodies=bodies, seed=7, resolution=resolution)
    (pathlib.Path(__file__).parent / "results" / "imghum_eval.json").write_text(json.dumps(rep, indent=1))
    s = rep["summary"]
    row = {"case": f"imghum-{bodies}-{resolution}", "seconds": s["seconds"]["median"], "parameters": rep["parameters"]}
    for k in ("iou", "chamfer_x1e3", "nc", "surface_sdf_mm", "semantics_cm", "part_accuracy"):
        row[f"mean_{k}"] = s[k]["mean"]
        row[f"median_{k}"] = s[k]["median"]
    row["max_seconds"] = s["seconds"]["max"]
    row["worst_part_sdf_mm"] = max(rep["per_part"].items(), key=lambda kv: kv[1]["sdf_mm"])
    return row
