"""Shared pieces of the command line: the error type, progress, argument helpers."""

from __future__ import annotations

import argparse
import contextlib
import sys
import time


class UserError(Exception):
    """A problem with the user's input: reported in one line, exit status 2."""


def _progress():
    """The library's ``(stage, fraction)`` callback for one command: a bar per stage on a
    terminal, one plain line per finished stage otherwise (:func:`humanfield.console.stage_reporter`)."""
    from humanfield.console import stage_reporter

    return stage_reporter()


def _training_progress(done: str = "percent"):
    """The training commands' rich progress bar (stderr): stage, bar, ``done`` ("percent" or
    "count" of the total), elapsed and remaining time, and the task's ``terms`` field."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    shown = TextColumn("{task.completed}/{task.total}" if done == "count" else "{task.percentage:>3.0f}%")
    cols = [TextColumn("{task.description}"), BarColumn(), shown, TimeElapsedColumn(), TimeRemainingColumn(), TextColumn("{task.fields[terms]}")]
    return Progress(*cols, redirect_stdout=False)


FIELDS = ("exact", "neural")


PRIORS = ("hand", "learned")


def _pose_prior(kind: str, model=None):
    """--pose-prior: None for the hand-set joint ranges (the fitters' default), or the learned
    prior (a VAE trained on CMU motion, shipped)."""
    if kind not in PRIORS:
        raise UserError(f"unknown pose prior {kind!r} (available: {', '.join(PRIORS)})")
    if kind == "hand":
        return None
    from humanfield.body import load_body_model
    from humanfield.models.pose_prior import load_pose_prior

    return load_pose_prior(model or load_body_model())


def _body_field(kind: str, model, params, checkpoint: str | None = None):
    """The field of one body: exact (MeshField of the posed mesh) or neural (imGHUM network)."""
    import torch

    from humanfield.fields import MeshField, NeuralField

    if kind not in FIELDS:
        raise UserError(f"unknown field {kind!r} (available: {', '.join(FIELDS)})")
    with torch.no_grad():
        if kind == "neural":
            return NeuralField(params, model, network=checkpoint)
        if checkpoint:
            raise UserError("--checkpoint applies to --field neural only")
        return MeshField.from_body(model(params))


def _build_field(kind: str, params_path: str, checkpoint: str | None = None):
    from humanfield.body import BodyParams, load_body_model

    params = BodyParams.load_json(params_path)
    model = load_body_model(params.model)
    model.check_params(params)
    if params.batch_size != 1:
        raise UserError(f"{params_path}: holds {params.batch_size} bodies; mesh takes one")
    return _body_field(kind, model, params, checkpoint)


def _numbered(path: str, i: int) -> str:
    import pathlib

    p = pathlib.Path(path)
    return str(p.with_name(f"{p.stem}_{i:03d}{p.suffix}"))


def _load_camera(path: str):
    """A camera from JSON: {K, R, t, width, height}, or a report holding one under "camera"."""
    import json
    import pathlib

    from humanfield.geometry.camera import Camera

    try:
        data = json.loads(pathlib.Path(path).read_text())
    except json.JSONDecodeError as exc:
        raise UserError(f"{path}: not JSON ({exc})") from None
    if isinstance(data, dict) and isinstance(data.get("camera"), dict):
        data = data["camera"]
    if not isinstance(data, dict):
        raise UserError(f"{path}: expected a JSON object with K, R, t, width, height")
    return Camera.from_dict(data)


@contextlib.contextmanager
def _output_dir(path: str):
    """A temporary directory next to ``path`` whose files move into ``path`` only on success."""
    import pathlib
    import shutil
    import tempfile

    out = pathlib.Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = pathlib.Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        yield tmp
        out.mkdir(exist_ok=True)
        for f in tmp.iterdir():
            f.replace(out / f.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _shape_arg(text: str | None, model):
    """--shape: a JSON object of phenotypes ({"height": 0.8}) or a list of S values; None: mean."""
    import json

    import torch

    shape = torch.full((model.num_shape,), 0.5)
    if not text:
        return shape
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise UserError(f"--shape is not JSON ({exc})") from None
    if isinstance(value, dict):
        for k, v in value.items():
            if k not in model.shape_names:
                raise UserError(f"--shape: unknown phenotype {k!r} (known: {', '.join(model.shape_names)})")
            shape[model.shape_names.index(k)] = float(v)
    elif isinstance(value, list) and len(value) == model.num_shape:
        shape = torch.tensor([float(v) for v in value])
    else:
        raise UserError(f"--shape must be an object of phenotypes or a list of {model.num_shape} numbers")
    if (shape < 0).any() or (shape > 1).any():
        raise UserError("--shape: phenotypes must lie in [0, 1]")
    return shape
