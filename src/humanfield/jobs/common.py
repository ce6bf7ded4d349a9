"""Pieces that several jobs share: the pose prior, a body's field, cameras and shapes from
JSON. Errors are :class:`~humanfield.errors.InputError` with the CLI's wording."""

from __future__ import annotations

from typing import Callable

from humanfield.errors import InputError

Progress = Callable[[str, float], None]
Echo = Callable[[str], None]

FIELDS = ("exact", "neural")
PRIORS = ("hand", "learned")


def no_progress(stage: str, fraction: float) -> None:
    """The ``(stage, fraction)`` callback that shows nothing."""


def pose_prior(kind: str, model=None):
    """``pose_prior`` option: None for the hand-set joint ranges (the fitters' default), or the
    learned prior (a VAE trained on CMU motion, shipped)."""
    if kind not in PRIORS:
        raise InputError(f"unknown pose prior {kind!r} (available: {', '.join(PRIORS)})")
    if kind == "hand":
        return None
    from humanfield.body import load_body_model
    from humanfield.models.pose_prior import load_pose_prior

    return load_pose_prior(model or load_body_model())


def body_field(kind: str, model, params, checkpoint: str | None = None):
    """The field of one body: exact (MeshField of the posed mesh) or neural (imGHUM network)."""
    import torch

    from humanfield.fields import MeshField, NeuralField

    if kind not in FIELDS:
        raise InputError(f"unknown field {kind!r} (available: {', '.join(FIELDS)})")
    with torch.no_grad():
        if kind == "neural":
            return NeuralField(params, model, network=checkpoint)
        if checkpoint:
            raise InputError("--checkpoint applies to --field neural only")
        return MeshField.from_body(model(params))


def field_of_params_file(kind: str, params_path: str, checkpoint: str | None = None):
    """The field (see :func:`body_field`) of the one body in a parameters JSON file."""
    from humanfield.body import BodyParams, load_body_model

    params = BodyParams.load_json(params_path)
    model = load_body_model(params.model)
    model.check_params(params)
    if params.batch_size != 1:
        raise InputError(f"{params_path}: holds {params.batch_size} bodies; mesh takes one")
    return body_field(kind, model, params, checkpoint)


def numbered(path: str, i: int) -> str:
    """``a.ply`` -> ``a_007.ply`` for the i-th of several outputs."""
    import pathlib

    p = pathlib.Path(path)
    return str(p.with_name(f"{p.stem}_{i:03d}{p.suffix}"))


def load_camera(path: str):
    """A camera from JSON: {K, R, t, width, height}, or a report holding one under "camera"."""
    import json
    import pathlib

    from humanfield.geometry.camera import Camera

    try:
        data = json.loads(pathlib.Path(path).read_text())
    except json.JSONDecodeError as exc:
        raise InputError(f"{path}: not JSON ({exc})") from None
    if isinstance(data, dict) and isinstance(data.get("camera"), dict):
        data = data["camera"]
    if not isinstance(data, dict):
        raise InputError(f"{path}: expected a JSON object with K, R, t, width, height")
    return Camera.from_dict(data)


def shape_vector(value, model):
    """Phenotypes (S,) from a JSON object of phenotypes ({"height": 0.8}, as text or a dict) or
    a list of S values; None: the mean body (0.5 each)."""
    import json

    import torch

    shape = torch.full((model.num_shape,), 0.5)
    if value is None or value == "":
        return shape
    if isinstance(value, str):
        try:
            value = json.loads(value)
        except json.JSONDecodeError as exc:
            raise InputError(f"--shape is not JSON ({exc})") from None
    if isinstance(value, dict):
        for k, v in value.items():
            if k not in model.shape_names:
                raise InputError(f"--shape: unknown phenotype {k!r} (known: {', '.join(model.shape_names)})")
            shape[model.shape_names.index(k)] = float(v)
    elif isinstance(value, list) and len(value) == model.num_shape:
        shape = torch.tensor([float(v) for v in value])
    else:
        raise InputError(f"--shape must be an object of phenotypes or a list of {model.num_shape} numbers")
    if (shape < 0).any() or (shape > 1).any():
        raise InputError("--shape: phenotypes must lie in [0, 1]")
    return shape


def check_out_dir(out) -> None:
    """A result folder may exist, but not as a file."""
    import pathlib

    out = pathlib.Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out} exists and is not a directory")
