"""The learned models' evaluation as a job: :func:`evaluate` (imGHUM on held-out bodies, the
pose prior on held-out subjects, ImpHMR on held-out subjects' renders)."""

from __future__ import annotations

import dataclasses
import os
from typing import Any

from humanfield.errors import InputError
from humanfield.jobs.common import Echo, Progress, no_progress
from humanfield.jobs.options import EvalOptions


@dataclasses.dataclass
class EvalResult:
    """``report`` (what ``--report`` writes) and ``lines`` (the summary the CLI prints after it)."""

    report: dict
    lines: list[str]

    def write(self, out: str | os.PathLike) -> None:
        from humanfield.io import save_json

        save_json(self.report, out)

    def summary(self) -> list[str]:
        return list(self.lines)


def evaluate(options: EvalOptions | None = None, *, progress: Progress | None = None, echo: Echo | None = None, **overrides) -> EvalResult:
    """Evaluate a learned model (``what``: "imghum", "pose-prior" or "imphmr"). ImpHMR's lines go
    to ``echo`` as each variant finishes (and a note when its validation set must be made)."""
    o = dataclasses.replace(options or EvalOptions(), **overrides)
    echo = echo or (lambda line: None)
    if o.what == "pose-prior":
        return _pose_prior(o)
    if o.what == "imphmr":
        return _imphmr(o, echo)
    if o.what != "imghum":
        raise InputError(f"unknown model {o.what!r} (available: imghum, pose-prior, imphmr)")
    from humanfield.models.evaluate import evaluate_imghum, summary_lines

    if o.bodies < 1:
        raise InputError("--bodies must be at least 1")
    if not 16 <= o.resolution <= 1024:
        raise InputError("--resolution must lie in [16, 1024]")
    report = evaluate_imghum(o.checkpoint, bodies=o.bodies, seed=o.seed, resolution=o.resolution, progress=progress or no_progress, poses=o.poses)
    return EvalResult(report, list(summary_lines(report)))


def _pose_prior(o: EvalOptions) -> EvalResult:
    from humanfield.body import load_body_model
    from humanfield.models.pose_prior import evaluate_pose_prior, load_pose_prior

    model = load_body_model()
    prior = load_pose_prior(model, o.checkpoint)
    report = {s: evaluate_pose_prior(model, prior, s) for s in ("val", "test")}
    lines = []
    for s, r in report.items():
        m = r["mpjpe_mm"]
        lines.append(f"{s} subjects ({r['poses']} poses): AUC vs uniform sampler {r['auc_vs_uniform_sampler']:.4f}, "
                     f"encode-decode MPJPE {m['mean']:.1f} mm mean, {m['p95']:.1f} mm p95")  # fmt: skip
    return EvalResult(report, lines)


def _imphmr(o: EvalOptions, echo: Echo) -> EvalResult:
    """The regressor on the validation shards (held-out mocap subjects)."""
    import json
    import pathlib

    from humanfield.body import load_body_model
    from humanfield.models.imphmr import BodyHead, default_checkpoint, load_network
    from humanfield.models.imphmr_train import evaluate_regressor, load
    from humanfield.paths import cache_dir

    ckpt = pathlib.Path(o.checkpoint) if o.checkpoint else default_checkpoint()
    if not ckpt.is_file():
        raise InputError(f"no regressor checkpoint at {ckpt}")
    net, meta = load_network(ckpt)
    data = pathlib.Path(o.data) if o.data else cache_dir() / "imphmr_data"
    model = load_body_model()
    paths = sorted(data.glob(f"val-*-{net.cfg.input_size}-*.safetensors"))
    if not paths:
        if o.data:
            raise InputError(f"no validation shards in {data} (humanfield train imphmr makes them)")
        # Make the checkpoint's own validation set (held-out subjects, its data seed + 1).
        from humanfield.models.imphmr_train import ImpHMRRun, generate

        run = ImpHMRRun.from_dict(json.loads(meta["run"])) if "run" in meta else ImpHMRRun()
        echo(f"making {run.train.val_examples} validation examples of the held-out subjects in {data} (once)")
        paths = generate(model, data, run.train, net.cfg.input_size, splits=("val",))["val"]
    report: dict[str, Any] = {}
    for flip in (False, True) if o.flip else (False,):
        r = evaluate_regressor(net, BodyHead(model), load(paths), esv_subjects=o.esv_subjects, flip=flip)
        report["flip" if flip else "plain"] = r
        echo(f"{'mirror-averaged' if flip else 'plain'}: PA-MPJPE {r['pa_mpjpe_mm']:.1f} mm (median {r['median_pa_mpjpe_mm']:.1f}), "
             f"MPJPE about the hips {r['mpjpe_hips_mm']:.1f} mm, root {r['orient_deg']:.1f} deg, phenotype MAE {r['shape_mae']:.3f} "
             f"(the mean's {r['shape_mae_of_mean']:.3f})" + (f", ESV {r['esv']:.4f}" if "esv" in r else "")
             + (f"; the lifting path's own landmarks {r['lifted_pa_mpjpe_mm']:.1f} mm" if "lifted_pa_mpjpe_mm" in r else "")
             + (f"; the body after inverse kinematics onto them (what `regress` gives) {r['ik_pa_mpjpe_mm']:.1f} mm, about the hips {r['ik_mpjpe_hips_mm']:.1f} mm" if "ik_pa_mpjpe_mm" in r else "")
             + (f"; the body with the feature map hidden {r['view_hidden_pa_mpjpe_mm']:.1f} mm" if "view_hidden_pa_mpjpe_mm" in r else ""))  # fmt: skip
    return EvalResult({"checkpoint": str(ckpt), "step": meta.get("step"), **report}, [])
