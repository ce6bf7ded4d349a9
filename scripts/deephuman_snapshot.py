"""A DeepHuman campaign's training state -> a network file the Detailer loads (and the normal
refinement's trainer starts from), with the run's configuration, its step and a surface level.

    .venv/bin/python scripts/deephuman_snapshot.py campaigns/deephuman_v2/last.safetensors runs/dh_v2_final.safetensors --threshold 0.25

The state (``humanfield train deephuman``'s ``last.safetensors``) holds the model, the optimizer
and the data order; the network file holds the model alone. ``--threshold``: the probability
level of the surface (the campaign's held-out log names the best one per evaluation).
"""

from __future__ import annotations

import argparse
import json
import pathlib


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("state", help="a campaign's last.safetensors")
    ap.add_argument("out", help="the network file to write")
    ap.add_argument("--threshold", type=float, default=0.5, help="the surface's probability level (default 0.5)")
    args = ap.parse_args()

    from safetensors import safe_open

    from humanfield.models.deephuman import DeepHuman, DeepHumanConfig, save_network

    with safe_open(args.state, framework="pt") as f:
        meta = f.metadata() or {}
        if "run" not in meta or "step" not in meta:
            raise SystemExit(f"error: {args.state} is not a DeepHuman training state (no run or step in its metadata)")
        tensors = {k[len("model."):]: f.get_tensor(k) for k in f.keys() if k.startswith("model.")}
    run = json.loads(meta["run"])
    net = DeepHuman(DeepHumanConfig.from_dict(run["model"]))
    net.load_state_dict(tensors)
    save_network(pathlib.Path(args.out), net, {"run": json.dumps(run), "threshold": args.threshold, "steps": meta["step"]})
    print(f"wrote {args.out}: step {meta['step']}, threshold {args.threshold:g}")


if __name__ == "__main__":
    main()
