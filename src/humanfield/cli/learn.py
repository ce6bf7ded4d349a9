"""The learned models: train, eval."""

from __future__ import annotations

import argparse

from humanfield.cli.common import UserError, _training_progress, cmd_job


def cmd_train(args: argparse.Namespace) -> None:
    """humanfield train imghum: train (or resume) the network; data are generated when missing."""
    import pathlib

    import torch

    from humanfield.body import load_body_model
    from humanfield.models.train import RunConfig, train
    from humanfield.paths import cache_dir

    if args.what == "pose-prior":
        return _train_pose_prior(args)
    if args.what == "imphmr":
        return _train_imphmr(args)
    if args.what == "deephuman":
        return _train_deephuman(args)
    if args.what == "deephuman-normals":
        return _train_deephuman_normals(args)
    if args.what == "scan-start":
        return _train_scan_start(args)
    if args.what != "imghum":
        raise UserError(f"unknown model {args.what!r} (available: imghum, pose-prior, imphmr, deephuman, deephuman-normals, scan-start)")
    run = RunConfig.load(args.config) if args.config else RunConfig()
    if args.threads:
        torch.set_num_threads(args.threads)
    data_dir = pathlib.Path(args.data) if args.data else cache_dir() / "imghum_data"
    with _training_progress("count") as bar:
        data_task = bar.add_task("training data", total=run.data.shards, terms="")
        stop = min(args.iterations or run.train.iterations, run.train.iterations)
        train_task = bar.add_task("training", total=stop, terms="")

        def on_data(stage: str, fraction: float) -> None:
            bar.update(data_task, completed=round(fraction * run.data.shards))

        def on_log(rec: dict) -> None:
            terms = " ".join(f"{k} {rec[k]:.4f}" for k in ("o1", "o2", "e", "l", "s", "d"))
            bar.update(train_task, completed=rec["step"], terms=terms)

        path = train(
            load_body_model(), run, args.out, data_dir, device=args.device, iterations=args.iterations,
            max_seconds=args.max_minutes * 60 if args.max_minutes else None, on_log=on_log, on_data=on_data,
            snapshot_every=args.snapshot_every,
        )
    print(f"wrote {path} (resumable state in {pathlib.Path(args.out) / 'last.safetensors'})")


def _run_config(cls, path: str | None):
    """A training run's settings: ``cls()``, or ``cls.from_dict`` of the JSON file ``--config``
    names; a file that cannot be read or does not fit is one line (UserError)."""
    import json
    import pathlib

    if not path:
        return cls()
    try:
        return cls.from_dict(json.loads(pathlib.Path(path).read_text()))
    except (OSError, json.JSONDecodeError, TypeError, ValueError) as exc:
        raise UserError(f"--config {path}: {exc}") from None


def _train_imphmr(args: argparse.Namespace) -> None:
    """humanfield train imphmr: the regressor on the engine's synthetic people (resumable)."""
    import pathlib

    import torch

    from humanfield.body import load_body_model
    from humanfield.models.imphmr_train import ImpHMRRun, train
    from humanfield.paths import cache_dir

    run = _run_config(ImpHMRRun, args.config)
    if args.threads:
        torch.set_num_threads(args.threads)
    data_dir = pathlib.Path(args.data) if args.data else cache_dir() / "imphmr_data"
    with _training_progress("percent") as bar:
        data_task = bar.add_task("training data", total=1.0, terms="")
        stop = min(args.iterations or run.train.iterations, run.train.iterations)
        train_task = bar.add_task("training", total=stop, terms="") if stop else None  # none: a run of the lifting path alone

        lift_task = None

        def on_log(rec: dict) -> None:
            nonlocal lift_task
            if "lift_step" in rec:  # the lifting path trained alone first
                if lift_task is None:
                    lift_task = bar.add_task("lifting path", total=run.train.lift_pretrain, terms="")
                val = f" val {rec['lift_val']:.4f}" if "lift_val" in rec else ""
                bar.update(lift_task, completed=rec["lift_step"], terms=f"lift {rec['lift']:.4f}{val}")
                return
            terms = " ".join(f"{k} {rec[k]:.4f}" for k in ("kp2d", "kp3d", "pose", "shape", "silhouette", "unseen", "lift"))
            if train_task is not None:
                bar.update(train_task, completed=rec["step"], terms=terms)

        path = train(
            load_body_model(), run, args.out, data_dir, iterations=args.iterations, max_seconds=args.max_minutes * 60 if args.max_minutes else None,
            on_log=on_log, on_data=lambda stage, f: bar.update(data_task, completed=f, description=stage),
        )
    last = pathlib.Path(args.out) / "last.safetensors"
    print(f"wrote {path}" + (f" (resumable state in {last})" if last.is_file() else " (a run of the lifting path alone: nothing to resume)"))


def _train_scan_start(args: argparse.Namespace) -> None:
    """humanfield train scan-start: the fitters' learned start on the engine's scans and views (resumable)."""
    import pathlib

    import torch

    from humanfield.body import load_body_model
    from humanfield.models.scan_start_train import ScanRunConfig, train
    from humanfield.paths import cache_dir

    run = _run_config(ScanRunConfig, args.config)
    if args.threads:
        torch.set_num_threads(args.threads)
    data_dir = pathlib.Path(args.data) if args.data else cache_dir() / "scan_data"
    with _training_progress("percent") as bar:
        data_task = bar.add_task("training data", total=1.0, terms="")
        stop = min(args.iterations or run.train.iterations, run.train.iterations)
        train_task = bar.add_task("training", total=stop, terms="")

        def on_log(rec: dict) -> None:
            terms = f"part {rec['part']:.3f} code {rec['code']:.4f}"
            if "val_corr_median_m" in rec:
                terms += f" | held-out accuracy {rec['val_part_accuracy']:.3f}, correspondence {100 * rec['val_corr_median_m']:.1f} cm"
            bar.update(train_task, completed=rec["step"], terms=terms)

        path = train(
            load_body_model(), run, args.out, data_dir, iterations=args.iterations, max_seconds=args.max_minutes * 60 if args.max_minutes else None,
            on_log=on_log, on_data=lambda stage, f: bar.update(data_task, completed=f, description=stage),
        )
    print(f"wrote {path} (resumable state in {pathlib.Path(args.out) / 'last.safetensors'})")


def _train_deephuman(args: argparse.Namespace) -> None:
    """humanfield train deephuman: vol2vol on the engine's dressed people (resumable)."""
    import dataclasses
    import json
    import pathlib

    import torch

    from humanfield.body import load_body_model
    from humanfield.models.deephuman_train import Vol2VolRun, train
    from humanfield.paths import cache_dir

    run = _run_config(Vol2VolRun, args.config)
    if args.iterations:
        run = dataclasses.replace(run, train=dataclasses.replace(run.train, steps=min(args.iterations, run.train.steps)))
    if args.threads:
        torch.set_num_threads(args.threads)
    data_dir = pathlib.Path(args.data) if args.data else cache_dir() / "deephuman_data"
    with _training_progress("percent") as bar:
        data_task = bar.add_task("training data", total=1.0, terms="")
        train_task = bar.add_task("training", total=run.train.steps, terms="")

        def on_log(rec: dict) -> None:
            if "val_iou_zshift" in rec:  # the held-out curve
                bar.console.print(f"step {rec['step']}: held-out IoU (z-shift) {rec['val_iou_zshift']:.3f} at {rec['val_threshold']} "
                                  f"(body {rec['val_body_iou']:.3f}, body voxels kept {rec['val_body_kept']:.1%})")  # fmt: skip
                return
            bar.update(train_task, completed=rec["step"], terms=" ".join(f"{k} {rec[k]:.4f}" for k in ("occupancy", "front", "side")))

        path = train(
            load_body_model(), run, args.out, data_dir, max_seconds=args.max_minutes * 60 if args.max_minutes else None,
            on_log=on_log, on_data=lambda stage, f: bar.update(data_task, completed=f, description=stage), data_workers=max(1, args.data_workers),
        )
    val = json.loads((pathlib.Path(args.out) / "model.json").read_text())["val"]
    print(f"wrote {path}: held-out IoU (z-shift) {val['iou_zshift']:.3f}, the body estimate's {val['body_iou_zshift']:.3f} "
          f"({val['examples']} examples; resumable state in {pathlib.Path(args.out) / 'last.safetensors'})")


def _train_deephuman_normals(args: argparse.Namespace) -> None:
    """humanfield train deephuman-normals --from VOL2VOL: DeepHuman's normal refinement R on a
    trained, frozen vol2vol (resumable)."""
    import dataclasses
    import json
    import pathlib

    import torch

    from humanfield.body import load_body_model
    from humanfield.models.deephuman_train import RefinerTrainConfig, train_refiner
    from humanfield.paths import cache_dir

    if not args.from_checkpoint:
        raise UserError("train deephuman-normals needs --from VOL2VOL.safetensors (a trained vol2vol: humanfield train deephuman)")
    if not pathlib.Path(args.from_checkpoint).is_file():
        raise UserError(f"--from {args.from_checkpoint}: no such file")
    cfg = RefinerTrainConfig()
    if args.config:
        try:
            cfg = dataclasses.replace(cfg, **json.loads(pathlib.Path(args.config).read_text()).get("train", {}))
        except (OSError, json.JSONDecodeError, TypeError, ValueError) as exc:
            raise UserError(f"--config {args.config}: {exc}") from None
    if args.iterations:
        cfg = dataclasses.replace(cfg, steps=min(args.iterations, cfg.steps))
    if args.threads:
        torch.set_num_threads(args.threads)
    data_dir = pathlib.Path(args.data) if args.data else cache_dir() / "deephuman_data"
    with _training_progress("percent") as bar:
        data_task = bar.add_task("training data", total=1.0, terms="")
        train_task = bar.add_task("training", total=cfg.steps, terms="")
        path = train_refiner(
            load_body_model(), args.from_checkpoint, cfg, args.out, data_dir, max_seconds=args.max_minutes * 60 if args.max_minutes else None,
            on_log=lambda rec: bar.update(train_task, completed=rec["step"], terms=f"normal {rec['normal']:.4f}"),
            on_data=lambda stage, f: bar.update(data_task, completed=f, description=stage),
        )
    val = json.loads((pathlib.Path(args.out) / "model.json").read_text())["refiner_val"]
    print(f"wrote {path}: held-out normal error {val['refined_deg']:.1f} degrees with the refinement, {val['coarse_deg']:.1f} without "
          f"({val['examples']} examples)")


def _train_pose_prior(args: argparse.Namespace) -> None:
    """humanfield train pose-prior: the VAE on the pose set's training subjects."""
    import dataclasses
    import json

    import torch

    from humanfield.body import load_body_model
    from humanfield.models.pose_prior import PosePriorConfig
    from humanfield.models.pose_prior_train import train_pose_prior

    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = PosePriorConfig()
    if args.config:
        try:
            cfg = dataclasses.replace(cfg, **json.loads(open(args.config).read()))
        except (OSError, json.JSONDecodeError, TypeError) as exc:
            raise UserError(f"--config {args.config}: {exc}") from None
    if args.iterations:
        cfg = dataclasses.replace(cfg, iterations=args.iterations)
    with _training_progress("count") as bar:
        task = bar.add_task("pose prior", total=cfg.iterations, terms="")
        meta = train_pose_prior(
            load_body_model(), args.out, cfg, max_minutes=args.max_minutes,
            progress=lambda step, r: bar.update(task, completed=step, terms=f"rec {r['rec']:.3f} kl {r['kl']:.2f} val_rec {r['val_rec']:.3f}"),
        )
    print(f"wrote {args.out}/pose_prior.safetensors: {meta['steps']} steps, {meta['seconds']:.0f} s, sigma {meta['sigma']:.4f}")


def request_eval(args: argparse.Namespace):
    """humanfield eval imghum|pose-prior|imphmr: a learned model against held-out data (the job
    :func:`humanfield.jobs.evaluate`)."""
    from humanfield.jobs import EvalOptions, Request

    o = EvalOptions(what=args.what, data=args.data, flip=args.flip, esv_subjects=args.esv_subjects, checkpoint=args.checkpoint, bodies=args.bodies,
                    seed=args.seed, resolution=args.resolution, report=args.report, poses=args.poses)  # fmt: skip
    return Request("eval", [], args.report or "", o)


def add_parsers(sub) -> None:
    """Add this group's commands to the ``humanfield`` subparsers."""
    p = sub.add_parser("train", help="train a learned model (imghum: the implicit body network, resumable; pose-prior: the VAE over real poses; imphmr: the image regressor, resumable; deephuman: vol2vol, resumable; deephuman-normals: its normal refinement, resumable; scan-start: the fitters' learned start, resumable)")
    p.add_argument("what", choices=["imghum", "pose-prior", "imphmr", "deephuman", "deephuman-normals", "scan-start"])
    p.add_argument("--from", dest="from_checkpoint", help="deephuman-normals: the trained vol2vol checkpoint whose H stays frozen")
    p.add_argument("--config", help="JSON or TOML with sections model, data, train (default: the built-in defaults)")
    p.add_argument("--out", required=True, help="run directory (checkpoints, log); an existing one is resumed")
    p.add_argument("--data", help="training-data cache (default: $HUMANFIELD_CACHE_DIR/imghum_data)")
    p.add_argument("--device", default="cpu", help="cpu or cuda (under torchrun: one GPU per process)")
    p.add_argument("--iterations", type=int, help="stop after this many steps in total (the schedule keeps the config's length)")
    p.add_argument("--max-minutes", type=float, help="checkpoint and stop after this much wall time")
    p.add_argument("--threads", type=int, help="CPU threads for torch")
    p.add_argument("--data-workers", type=int, default=1, help="deephuman: processes that make the missing training examples (one torch thread each)")
    p.add_argument("--snapshot-every", type=int, help="also keep snapshots/model-STEP.safetensors every N steps (learning curves)")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("eval", help="evaluate a learned model (imghum: IoU, Chamfer, NC, semantics on held-out bodies; pose-prior: AUC and MPJPE on held-out subjects; imphmr: 3D errors on held-out subjects' renders)")
    p.add_argument("what", choices=["imghum", "pose-prior", "imphmr"])
    p.add_argument("--data", help="imphmr: the training-data cache holding the validation shards (default: $HUMANFIELD_CACHE_DIR/imphmr_data)")
    p.add_argument("--flip", action="store_true", help="imphmr: also evaluate the mirror-averaged prediction")
    p.add_argument("--esv-subjects", type=int, default=0, help="imphmr: ESV over the phenotypes from 360 rendered views of this many examples")
    p.add_argument("--checkpoint", help="model.safetensors / pose_prior.safetensors (default: the shipped checkpoint)")
    p.add_argument("--bodies", type=int, default=100)
    p.add_argument("--seed", type=int, default=7, help="sampler seed of the held-out bodies (training uses 100000+)")
    p.add_argument("--resolution", type=int, default=256, help="octree marching-cubes resolution of the network's meshes")
    p.add_argument("--poses", default="mocap", choices=["mocap", "uniform"],
                   help="imghum: mocap (the pose set's held-out test subjects, population shapes) or uniform (the hand-set sampler, legacy)")
    p.add_argument("--report", help="write the full report (per body, per part) as JSON")
    p.set_defaults(func=cmd_job, request=request_eval)
