"""The ceiling of the learned start's design: the fitter's learned path fed the true parts and
correspondences of the points in place of the network's (what a perfect network would give).

    .venv/bin/python benchmarks/learned_start_ceiling.py [--poses hard:crouch hard:sitting mocap] [--seed 100]

Prints, per held-out scan, the PVE of the body fitted to the correspondences alone, the final
PVE and the seconds of the fit (in process).
"""

from __future__ import annotations

import argparse
import json
import time

import torch


class Truth(torch.nn.Module):
    """Answers the true parts and codes of the fitter's 2,048 points, for every up axis."""

    def __init__(self, logits: torch.Tensor, code: torch.Tensor) -> None:
        super().__init__()
        self.logits, self.code = logits, code

    def forward(self, x):
        from humanfield.models.scan_start import ScanStartOutput

        return ScanStartOutput(self.logits[None].expand(x.shape[0], -1, -1), self.code[None].expand(x.shape[0], -1, -1))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--poses", nargs="+", default=["hard:crouch", "hard:sitting", "mocap"])
    ap.add_argument("--seed", type=int, default=100)
    args = ap.parse_args()

    from humanfield.body import load_body_model
    from humanfield.data.synthetic import make_scan
    from humanfield.fit import FitConfig
    from humanfield.fit.scan import _fit_search, learned_candidates
    from humanfield.models.scan_start import OUTLIER
    from humanfield.observe import scan_observation

    model = load_body_model()
    for kind in args.poses:
        scan = make_scan(model, args.seed, "naked", poses=kind)
        obs = scan_observation(scan.mesh)
        config = FitConfig(start="learned")
        g = torch.Generator().manual_seed(config.seed)  # the same 2,048 points as the fitter's
        idx = torch.randperm(obs.points.shape[0], generator=g)[:2048]
        body = scan.to_scan.inverse().apply(obs.points.double()[idx]).float()
        vid = torch.cdist(body, scan.vertices.float()).argmin(1)
        logits = torch.full((2048, OUTLIER + 1), -10.0)
        logits[torch.arange(2048), model.part[vid]] = 10.0
        net = Truth(logits, model.semantics[vid])
        seen = {}

        def watch(stage, params, frame, scan=scan, seen=seen):
            if stage == "learned start":
                with torch.no_grad():
                    v = model(params).vertices[0].double()
                seen["start"] = 1000 * float((scan.to_scan.inverse().compose(frame.inverse()).apply(v) - scan.vertices).norm(dim=-1).mean())

        t = time.perf_counter()
        fit = _fit_search(model, obs, config, on_stage=watch, learned=learned_candidates(obs, model, config, net=net))
        v = scan.to_scan.inverse().compose(fit.to_body.inverse()).apply(fit.vertices.double())
        print(json.dumps({"poses": kind, "seed": args.seed, "start_pve_mm": round(seen["start"], 1),
                          "pve_mm": round(1000 * float((v - scan.vertices).norm(dim=-1).mean()), 1),
                          "seconds": round(time.perf_counter() - t, 1), "converged": fit.report["converged"]}), flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
