"""Ship an imGHUM training run as the default `--field neural` network: copy its weights into
the package, write its provenance (command, configuration, data, steps, minutes, held-out
figures) and the reference output that tests/test_imghum.py compares the shipped checkpoint
against.

    .venv/bin/python scripts/ship_imghum.py runs/imghum_real --eval-mocap FILE --eval-uniform FILE [--note "..."]

FILE: `humanfield eval imghum --checkpoint RUN/model.safetensors --bodies 100 --resolution 128
--poses mocap|uniform --out FILE` of that same checkpoint.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import shutil

ROOT = pathlib.Path(__file__).resolve().parents[1]


def reference_query():
    """The fixed query the reference output is of: one body of the pose set's test subjects on
    a population shape (`sample_people(..., split="test")`, seed 3) and 64 points around it
    (32 on its skin pushed 1 cm out and in along the normal, 32 uniform in its box)."""
    import torch

    from humanfield.body import load_body_model
    from humanfield.data.poses import sample_people
    from humanfield.geometry.sampling import sample_surface

    model = load_body_model()
    params = sample_people(model, 1, seed=3, split="test")
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        out = model(params)
        p, n, _, _ = sample_surface(out.vertices[0], out.faces, 16, generator=g)
        lo, hi = out.vertices[0].min(0).values, out.vertices[0].max(0).values
        box = lo + (hi - lo) * torch.rand(32, 3, generator=g, dtype=lo.dtype)
    pts = torch.cat([p + 0.01 * n, p - 0.01 * n, box]).float()[None]
    return model, params, pts


def reference_output(net) -> dict:
    import torch

    from humanfield.fields import NeuralField

    model, params, pts = reference_query()
    with torch.no_grad():
        s = NeuralField(params, model, network=net)(pts)
    return {"points": pts[0].tolist(), "sdf": s.sdf[0].tolist(), "semantics": s.semantics[0].tolist()}


def _summary(path: str | None) -> dict | None:
    if not path:
        return None
    d = json.loads(pathlib.Path(path).read_text())
    s = d["summary"]
    return {"bodies": d["bodies"], "poses": d["poses"], "resolution": d["resolution"], "iou": round(s["iou"]["mean"], 3),
            "chamfer_l2_x1e3": round(s["chamfer_x1e3"]["mean"], 3), "nc": round(s["nc"]["mean"], 3),
            "surface_sdf_mm": round(s["surface_sdf_mm"]["mean"], 2), "file": str(pathlib.Path(path).resolve().relative_to(ROOT))}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("run", help="a `humanfield train imghum --out` directory")
    ap.add_argument("--eval-mocap", required=True)
    ap.add_argument("--eval-uniform", required=True)
    ap.add_argument("--note", default="")
    args = ap.parse_args()

    import torch

    from humanfield.models.imghum import ImGHUM, default_checkpoint

    run = pathlib.Path(args.run)
    net = ImGHUM.load(run / "model.safetensors").requires_grad_(False)
    meta = net.checkpoint_metadata
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines() if line.strip()]
    # seconds restart at every resumed session: sum each session's last figure
    minutes = sum(r["seconds"] for r, nxt in zip(log, log[1:] + [None]) if nxt is None or nxt["seconds"] < r["seconds"]) / 60
    dest = default_checkpoint()
    shutil.copyfile(run / "model.safetensors", dest)
    run_cfg = json.loads(meta["run"])
    prov = {
        "command": "humanfield train imghum --config configs/imghum_real.json --out runs/imghum_real --threads 1",
        "config": run_cfg,
        "steps": int(meta["step"]),
        "schedule_steps": run_cfg["train"]["iterations"],
        "train_minutes": round(minutes, 1),
        "machine": "this project's 2-core CPU (no GPU), beside another training run",
        "data": {
            "bodies": run_cfg["data"]["bodies"],
            "people": "three quarters in frames of the pose set's training subjects (CMU 01, 03, 07, 131, 135; mirrored, "
                      "0.03 rad noise, limbs mixed across frames with p 0.3) on Anny's population shapes (ages 5-90), a quarter "
                      "the hand-set sampler's joint ranges and shapes",
            "samples_per_body": "512 on the skin, 256 near it (1-3 cm), 256 uniform in the padded box",
        },
        "held_out": {"test_subjects": _summary(args.eval_mocap), "hand_set_sampler": _summary(args.eval_uniform)},
        "torch": torch.__version__,
        "note": args.note,
    }  # fmt: skip
    dest.with_suffix(".json").write_text(json.dumps(prov, indent=1) + "\n")
    shipped = ImGHUM.load(dest).requires_grad_(False)
    (ROOT / "tests" / "data" / "imghum_reference.json").write_text(json.dumps(reference_output(shipped)))
    print(f"wrote {dest}, {dest.with_suffix('.json')} and tests/data/imghum_reference.json (step {prov['steps']})")


if __name__ == "__main__":
    main()
