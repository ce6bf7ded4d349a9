"""Make (or extend) the photo pipeline's fits of engine renders that DeepHuman's vol2vol trains on.

    .venv/bin/python scripts/deephuman_fits.py --out campaigns/deephuman_v2/fits --split train --seed 0 --batches 0:200 [--config CFG]

One file per engine batch (:func:`humanfield.models.deephuman_data.fit_cache_file`): the fitted
parameters and cameras of its people, a few kB, so the costly part of the data (5-13 s of one
core a fit) is committed with the campaign and every later session, on any machine, rebuilds the
examples from them. Batches already there are skipped; ``--stride K --offset I`` lets K processes
share a range. The data configuration is the ``data`` block of a vol2vol run config (``--config``),
else the defaults with ``body="fitted"``.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", required=True)
    ap.add_argument("--split", default="train")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--batches", default="0:100", help="engine batch indices START:STOP")
    ap.add_argument("--config", help="a vol2vol run config (its 'data' block)")
    ap.add_argument("--stride", type=int, default=1)
    ap.add_argument("--offset", type=int, default=0)
    args = ap.parse_args()

    import torch

    torch.set_num_threads(1)
    import warnings

    warnings.filterwarnings("ignore")
    from humanfield.body import load_body_model
    from humanfield.models.deephuman_data import Vol2VolDataConfig, _cameras, _engine, fit_cache_file, fitted_bodies

    data = {"body": "fitted"}
    if args.config:
        data = json.loads(pathlib.Path(args.config).read_text()).get("data", data)
    cfg = Vol2VolDataConfig.from_dict(data)
    if cfg.body != "fitted":
        sys.exit(f"error: {args.config}: data.body must be 'fitted' for fits")
    model = load_body_model("anny")
    eng = _engine(model, args.split, args.seed, cfg, fine=False)
    start, stop = (int(x) for x in args.batches.split(":"))
    todo = [i for i in range(start + args.offset, stop, args.stride) if not fit_cache_file(args.out, model, eng, i, cfg).is_file()]
    print(f"{len(todo)} batches to fit ({args.split}, seed {args.seed}) into {args.out}", flush=True)
    t0 = time.perf_counter()
    for n, i in enumerate(todo):
        if fit_cache_file(args.out, model, eng, i, cfg).is_file():  # another process made it meanwhile
            continue
        batch = eng.batch(i)
        g = torch.Generator().manual_seed(1_000_003 * eng.seed + i)  # as examples_from_engine seeds it
        fitted_bodies(model, batch, _cameras(batch, cfg), cfg, g, fit_cache_file(args.out, model, eng, i, cfg))
        dt = time.perf_counter() - t0
        print(f"batch {i}: {n + 1}/{len(todo)}, {dt / (n + 1):.1f} s a batch, {dt / 60:.1f} min", flush=True)


if __name__ == "__main__":
    main()
