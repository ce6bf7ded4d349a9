"""Motion jobs: :func:`animate` (a fitted person moved by a clip, as an animated glTF),
:func:`mocap_import` (a BVH clip to Anny parameters per frame), :func:`mocap_preview`."""

from __future__ import annotations

import dataclasses
import os
import pathlib
from typing import Any

from humanfield.errors import InputError
from humanfield.jobs.common import shape_vector
from humanfield.jobs.options import AnimateOptions, MocapImportOptions, MocapPreviewOptions


@dataclasses.dataclass
class AnimateResult:
    """The person (``params``, batch 1), the retargeted clip (``frames``: BodyParams, T
    frames, started where the person stands with ``in_place``) at ``fps``, and the dressed
    surface that rides on the skeleton (a Mesh in the body world, or None)."""

    model: Any
    params: Any
    frames: Any
    fps: float
    dressed: Any
    influences: int
    figures: dict = dataclasses.field(default_factory=dict)

    def write(self, out: str | os.PathLike) -> dict:
        """The animated, rigged ``.glb`` (one animation, a keyframe per kept frame); returns
        :func:`~humanfield.io.gltf.write_rigged_body`'s figures."""
        from humanfield.io import atomic_path
        from humanfield.io.gltf import write_rigged_body

        if not str(out).lower().endswith(".glb"):
            raise InputError("--out must be a .glb file")
        with atomic_path(out) as tmp:
            self.figures = write_rigged_body(tmp, self.model, self.params, dressed=self.dressed, influences=self.influences,
                                             motion=self.frames, fps=self.fps)  # fmt: skip
        return self.figures

    def summary(self, out: str) -> str:
        what = "body and dressed surface" if self.dressed is not None else "body"
        fig = self.figures
        return f"wrote {out}: {what}, {fig['joints']} joints, {fig['frames']} frames at {self.fps:g} fps, {self.influences} weights per vertex"


def _person(person, with_dressed: bool):
    """(params, dressed mesh in the body world or None) of a result folder or a job's result."""
    from humanfield.body import BodyParams

    if not isinstance(person, (str, os.PathLike)):  # a PhotoResult / FitResult of this layer
        return person.params, (person.dressed if with_dressed else None)
    d = pathlib.Path(person)
    if not (d / "params.json").is_file():
        raise InputError(f"{d}: no params.json (make the directory with reconstruct, fit-scan or fit-points)")
    params = BodyParams.load_json(d / "params.json")
    if params.batch_size != 1:
        raise InputError(f"{d}/params.json holds {params.batch_size} bodies; animate takes one person")
    dressed = None
    if with_dressed and (d / "dressed.ply").is_file():
        import json

        from humanfield.geometry.mesh import Mesh
        from humanfield.geometry.transform import Similarity
        from humanfield.io import load_mesh

        mesh = load_mesh(d / "dressed.ply")
        report = json.loads((d / "report.json").read_text()) if (d / "report.json").is_file() else {}
        if "to_body" in report:  # fit-scan / fit-points write dressed.ply in the input's frame
            to_body = Similarity.from_dict(report["to_body"])
            mesh = Mesh(to_body.apply(mesh.vertices.double()).float(), mesh.faces, colors=mesh.colors)
        dressed = mesh
    return params, dressed


def animate(person, options: AnimateOptions | None = None, *, out_name: str = "", **overrides) -> AnimateResult:
    """A fitted person moved by a BVH clip, retargeted onto their shape.

    Args:
        person: a result folder (``reconstruct``, ``fit-scan``, ``fit-points``: params.json,
            dressed.ply when present) or a :class:`~humanfield.jobs.photo.PhotoResult` /
            :class:`~humanfield.jobs.scan.FitResult`.
        options: :class:`AnimateOptions` (``motion`` is required), or its fields as keywords.
        out_name: the file the result will be written to, checked to end in .glb when given.
    """
    from humanfield.body import load_body_model
    from humanfield.data import mocap

    o = dataclasses.replace(options, **overrides) if options is not None else AnimateOptions(**overrides)
    if isinstance(person, (str, os.PathLike)) and not (pathlib.Path(person) / "params.json").is_file():
        raise InputError(f"{pathlib.Path(person)}: no params.json (make the directory with reconstruct, fit-scan or fit-points)")
    if out_name and not str(out_name).lower().endswith(".glb"):
        raise InputError("--out must be a .glb file")
    if o.fps is not None and not o.fps > 0:
        raise InputError("--fps must be positive")
    params, dressed = _person(person, o.dressed)
    model = load_body_model(params.model)
    model.check_params(params)
    clip = mocap.parse_bvh(o.motion)
    if o.fps is not None:
        clip = clip.subsample(max(1, int(round(clip.fps / o.fps))))
    motion = mocap.retarget(clip, model, shape=params.shape[0].double())
    frames = motion.params
    if o.in_place:
        frames = mocap.start_at(frames, params)
    return AnimateResult(model, params, frames, motion.fps, dressed, o.influences)


# ---------------------------------------------------------------------- mocap
@dataclasses.dataclass
class MocapResult:
    """``motion`` (:class:`~humanfield.data.mocap.Motion`: BodyParams per frame, fps, the
    driven joints) of a retargeted clip of ``frames`` frames."""

    motion: Any
    frames: int

    def write(self, out: str | os.PathLike) -> None:
        """An .npz with global_orient (T,3), body_pose (T,J,3), transl (T,3), shape (T,S), fps,
        joint_names."""
        from humanfield.data import mocap
        from humanfield.io import atomic_path

        with atomic_path(out) as tmp:
            mocap.save_motion(self.motion, tmp)

    def summary(self, out: str) -> str:
        return f"wrote {out}: {self.frames} frames at {self.motion.fps:g} fps, {len(self.motion.driven)} joints driven"


def mocap_import(clip_path, options: MocapImportOptions | None = None, *, out_name: str = "", **overrides) -> MocapResult:
    """A BVH clip (CMU/cgspeed or Anny skeleton) retargeted to Anny body parameters per frame
    (``shape``: the phenotypes of the body it drives)."""
    from humanfield.body import load_body_model
    from humanfield.data import mocap

    o = dataclasses.replace(options or MocapImportOptions(), **overrides)
    if out_name and not str(out_name).endswith(".npz"):
        raise InputError("--out must be an .npz file")
    clip = mocap.parse_bvh(clip_path)
    if o.fps is not None:
        if o.fps <= 0:
            raise InputError("--fps must be positive")
        clip = clip.subsample(max(1, int(round(clip.fps / o.fps))))
    model = load_body_model()
    motion = mocap.retarget(clip, model, shape=shape_vector(o.shape, model))
    return MocapResult(motion, clip.num_frames)


@dataclasses.dataclass
class PreviewResult:
    image: Any  # (H, W, 3) uint8

    def write(self, out: str | os.PathLike) -> None:
        from humanfield.io import save_image

        save_image(self.image, out)

    def summary(self, out: str) -> str:
        import numpy as np

        a = np.asarray(self.image)
        return f"wrote {out}: {a.shape[1]} x {a.shape[0]} px"


def mocap_preview(motion_path, options: MocapPreviewOptions | None = None, **overrides) -> PreviewResult:
    """A few frames of a pose file (``mocap import``'s .npz) side by side."""
    from humanfield.body import load_body_model
    from humanfield.data import mocap

    o = dataclasses.replace(options or MocapPreviewOptions(), **overrides)
    model = load_body_model()
    motion = mocap.load_motion(motion_path, model)
    frames = list(o.frames) if o.frames else o.count
    return PreviewResult(mocap.preview_strip(model, motion.params, frames, size=o.size))
