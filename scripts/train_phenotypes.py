"""Train the phenotype network (:mod:`humanfield.models.phenotype_net`) on the ImpHMR training
shards (``humanfield train imphmr`` writes them; the mask, the landmarks and their confidence
are the inputs, the true phenotypes the targets). Resumable: ``OUT/last.safetensors`` holds the
network, Adam's state and the step (every batch is a pure function of the step); the held-out
curve (RMS error and R^2 per phenotype on the validation subjects' shards) is in
``OUT/log.jsonl``; ``--ship`` copies the newest network into the package with its figures.

    .venv/bin/python scripts/train_phenotypes.py --data ~/.cache/humanfield/imphmr_data --out runs/phenotypes --max-minutes 30
    .venv/bin/python scripts/train_phenotypes.py --data ... --out runs/phenotypes --ship
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys
import time

import torch


class _Run:  # what save_state records of the run
    def __init__(self, d: dict) -> None:
        self.d = d

    def to_dict(self) -> dict:
        return self.d


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="folder of ImpHMR shards (train-*.safetensors, val-*.safetensors)")
    ap.add_argument("--train-glob", default="train-*-64-*.safetensors")
    ap.add_argument("--val-glob", default="val-*-64-*.safetensors")
    ap.add_argument("--out", required=True)
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--lr-final", type=float, default=0.05)
    ap.add_argument("--eval-every", type=int, default=500)
    ap.add_argument("--max-minutes", type=float, default=None)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ship", action="store_true", help="write the run's network into the package (no training)")
    ap.add_argument("--init", help="start from this phenotype network (a fine-tune) instead of random weights")
    args = ap.parse_args()

    from humanfield.models.imphmr import mirror_inputs
    from humanfield.models.imphmr_train import inputs, load
    from humanfield.models.phenotype_net import CHECKPOINT, PhenotypeNet, save_phenotype_net
    from humanfield.models.train import load_state, save_state

    torch.set_num_threads(args.threads)
    data_dir, out = pathlib.Path(args.data).expanduser(), pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    keys = ("mask", "keypoints", "confidence", "shape")
    val_paths = sorted(data_dir.glob(args.val_glob))
    if not val_paths:
        print(f"no validation shards {args.val_glob} in {data_dir}", file=sys.stderr)
        return 2
    val = {k: v for k, v in load(val_paths).items() if k in keys}
    val_x = inputs(val, 64)

    net = PhenotypeNet(channels=val_x.shape[1])
    if args.init:
        from humanfield.models.phenotype_net import load_phenotype_net

        net = load_phenotype_net(args.init)[0].train()
    opt = torch.optim.Adam(net.parameters(), lr=args.lr)
    last = out / "last.safetensors"
    step = load_state(last, net, opt) if last.is_file() else 0

    def held_out() -> dict:
        net.eval()
        with torch.no_grad():
            p = torch.cat([net(val_x[s : s + 256]) for s in range(0, val_x.shape[0], 256)])
        net.train()
        y = val["shape"]
        rmse = ((p - y) ** 2).mean(0).sqrt()
        r2 = 1 - ((p - y) ** 2).mean(0) / ((y - y.mean(0)) ** 2).mean(0)
        return {"rmse": [round(float(v), 4) for v in rmse], "r2": [round(float(v), 3) for v in r2],
                "rmse_of_mean": [round(float(v), 4) for v in ((y - y.mean(0)) ** 2).mean(0).sqrt()]}  # fmt: skip

    if args.ship:
        from humanfield.models.phenotype_net import load_phenotype_net

        if not (out / "model.safetensors").is_file():
            print(f"no {out / 'model.safetensors'} to ship", file=sys.stderr)
            return 2
        net, meta = load_phenotype_net(out / "model.safetensors")
        fig = held_out()
        meta = {k: v for k, v in meta.items() if k not in ("format", "config")}
        save_phenotype_net(CHECKPOINT, net, {**meta, "input_size": 64, "rmse": fig["rmse"], "r2": fig["r2"], "rmse_of_mean": fig["rmse_of_mean"], "val_shards": [p.name for p in val_paths]})
        print(f"wrote {CHECKPOINT}: held-out RMSE {fig['rmse']} (the mean's {fig['rmse_of_mean']}), R^2 {fig['r2']}")
        return 0

    train_paths = sorted(data_dir.glob(args.train_glob))
    if not train_paths:
        print(f"no training shards {args.train_glob} in {data_dir}", file=sys.stderr)
        return 2
    data = {k: v for k, v in load(train_paths).items() if k in keys}
    n = data["mask"].shape[0]
    print(f"{n} training and {val_x.shape[0]} held-out examples; from step {step}", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    seconds0 = 0.0
    log_path = out / "log.jsonl"
    if log_path.is_file() and log_path.read_text().strip():
        seconds0 = json.loads(log_path.read_text().strip().splitlines()[-1]).get("seconds_total", 0.0)
    net.train()
    acc, acc_n = 0.0, 0
    while step < args.steps:
        for g_ in opt.param_groups:
            g_["lr"] = args.lr * args.lr_final ** (step / args.steps)
        g = torch.Generator().manual_seed(args.seed * 1_000_003 + step)
        idx = torch.randint(n, (args.batch,), generator=g)
        x = inputs({k: v[idx] for k, v in data.items()}, 64)
        flip = torch.rand(args.batch, generator=g) < 0.5  # a mirrored person has the same phenotypes
        if flip.any():
            x[flip] = mirror_inputs(x[flip])
        loss = ((net(x) - data["shape"][idx]) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        acc, acc_n = acc + float(loss.detach()), acc_n + 1
        over = args.max_minutes is not None and time.perf_counter() - t0 > 60 * args.max_minutes
        if step % args.eval_every == 0 or step == args.steps or over:
            rec = {"step": step, "loss": acc / acc_n, "seconds_total": round(seconds0 + time.perf_counter() - t0, 1), **held_out()}
            acc, acc_n = 0.0, 0
            with log_path.open("a") as f:
                f.write(json.dumps(rec) + "\n")
            print(json.dumps(rec), file=sys.stderr, flush=True)
            save_state(last, net, opt, step, _Run({"args": vars(args)}))
            save_phenotype_net(out / "model.safetensors", net, {"step": step, "input_size": 64, "train_shards": len(train_paths), "train_examples": n,
                                                                "seconds_total": rec["seconds_total"], "args": vars(args)})  # fmt: skip
        if over:
            break
    return 0


if __name__ == "__main__":
    sys.exit(main())
