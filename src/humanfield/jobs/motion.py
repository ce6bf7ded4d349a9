"""Motion jobs: :func:`animate` (a fitted person moved by a clip, as an animated glTF or a
BVH), :func:`mocap_import` (a clip of any humanoid rig, BVH/glTF/FBX, to Anny parameters per
frame), :func:`mocap_export` (a motion as a BVH on Anny's skeleton), :func:`mocap_preview`."""

from __future__ import annotations

import dataclasses
import os
import pathlib
from typing import Any

from humanfield.errors import InputError
from humanfield.jobs.common import shape_vector
from humanfield.jobs.options import AnimateOptions, MocapExportOptions, MocapImportOptions, MocapPreviewOptions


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
    format: str = "glb"

    def write(self, out: str | os.PathLike) -> dict:
        """The animated, rigged ``.glb`` (one animation, a keyframe per kept frame), or with
        ``format="bvh"`` the motion as a BVH on Anny's skeleton; returns figures."""
        from humanfield.io import atomic_path
        from humanfield.io.gltf import write_rigged_body

        if self.format == "bvh":
            _write_bvh(self.model, self.frames, self.params.shape, self.fps, out)
            self.figures = {"joints": self.model.num_joints + 1, "frames": self.frames.batch_size}
            return self.figures
        if not str(out).lower().endswith(".glb"):
            raise InputError("--out must be a .glb file")
        with atomic_path(out) as tmp:
            self.figures = write_rigged_body(tmp, self.model, self.params, dressed=self.dressed, influences=self.influences,
                                             motion=self.frames, fps=self.fps)  # fmt: skip
        return self.figures

    def summary(self, out: str) -> str:
        if self.format == "bvh":
            return f"wrote {out}: the motion on Anny's skeleton, {self.figures['joints']} joints, {self.figures['frames']} frames at {self.fps:g} fps (metres, Y up)"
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
    fmt = o.format or ("bvh" if str(out_name).lower().endswith(".bvh") else "glb")
    if fmt not in ("glb", "bvh"):
        raise InputError(f"--format must be glb or bvh, got {fmt!r}")
    if out_name and not str(out_name).lower().endswith("." + fmt):
        raise InputError(f"--out must be a .{fmt} file")
    if o.fps is not None and not o.fps > 0:
        raise InputError("--fps must be positive")
    params, dressed = _person(person, o.dressed)
    model = load_body_model(params.model)
    model.check_params(params)
    clip = _read_clip(o.motion, o.fps)
    motion = mocap.retarget(clip, model, shape=params.shape[0].double())
    frames = motion.params
    if o.in_place:
        frames = mocap.start_at(frames, params)
    return AnimateResult(model, params, frames, motion.fps, dressed, o.influences, format=fmt)


def _read_clip(path, fps: float | None):
    """A clip from any supported file, kept at about ``fps`` frames per second."""
    from humanfield.data.motion_files import read_motion

    if fps is not None and not fps > 0:
        raise InputError("--fps must be positive")
    clip = read_motion(path)
    if fps is not None:
        clip = clip.subsample(max(1, int(round(clip.fps / fps))))
    return clip


def _write_bvh(model, frames, shape, fps: float, out) -> None:
    """T frames of BodyParams as a BVH on Anny's skeleton (the person's ``shape``)."""
    from humanfield.body import BodyParams
    from humanfield.data import mocap
    from humanfield.io import atomic_path

    if not str(out).lower().endswith(".bvh"):
        raise InputError("--out must be a .bvh file")
    T = frames.batch_size
    p = BodyParams(frames.global_orient, frames.body_pose, frames.transl, shape[:1].expand(T, -1), frames.model)
    clip = mocap.anny_to_bvh(model, p, fps=fps)
    with atomic_path(out) as tmp:
        pathlib.Path(tmp).write_text(mocap.format_bvh(clip, precision=6))


# ---------------------------------------------------------------------- mocap
@dataclasses.dataclass
class MocapResult:
    """``motion`` (:class:`~humanfield.data.mocap.Motion`: BodyParams per frame, fps, the
    driven joints) of a retargeted clip of ``frames`` frames."""

    motion: Any
    frames: int
    report: Any = None  # rigs.RigReport: which joint went where, units, rest pose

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
    """A clip (BVH of any humanoid rig, glTF/GLB, FBX) retargeted to Anny body parameters per
    frame (``shape``: the phenotypes of the body it drives); ``report`` on the result says
    which joint went where, the units and the rest pose found."""
    from humanfield.body import load_body_model
    from humanfield.data import mocap, rigs

    o = dataclasses.replace(options or MocapImportOptions(), **overrides)
    if out_name and not str(out_name).endswith(".npz"):
        raise InputError("--out must be an .npz file")
    clip = _read_clip(clip_path, o.fps)
    model = load_body_model()
    skeleton, report = rigs.plan(clip, model)
    motion = mocap.retarget(clip, model, shape=shape_vector(o.shape, model), skeleton=skeleton)
    return MocapResult(motion, clip.num_frames, report)


@dataclasses.dataclass
class ExportResult:
    """A motion (``frames``: BodyParams, T frames) at ``fps`` to write as a BVH on Anny's skeleton."""

    model: Any
    frames: Any
    fps: float

    def write(self, out: str | os.PathLike) -> None:
        _write_bvh(self.model, self.frames, self.frames.shape, self.fps, out)

    def summary(self, out: str) -> str:
        return f"wrote {out}: {self.frames.batch_size} frames at {self.fps:g} fps on Anny's skeleton ({self.model.num_joints + 1} joints, metres, Y up)"


def mocap_export(motion_path, options: MocapExportOptions | None = None, *, out_name: str = "", **overrides) -> ExportResult:
    """A motion as a BVH on Anny's skeleton: ``mocap import``'s .npz, or any clip (retargeted
    onto the mean body, or ``shape``)."""
    from humanfield.body import load_body_model
    from humanfield.data import mocap

    o = dataclasses.replace(options or MocapExportOptions(), **overrides)
    if out_name and not str(out_name).lower().endswith(".bvh"):
        raise InputError("--out must be a .bvh file")
    model = load_body_model()
    if str(motion_path).lower().endswith(".npz"):
        if o.fps is not None and not o.fps > 0:
            raise InputError("--fps must be positive")
        motion = mocap.load_motion(motion_path, model)
        step = max(1, int(round(motion.fps / o.fps))) if o.fps else 1
        return ExportResult(model, motion.params[::step] if step > 1 else motion.params, motion.fps / step)
    clip = _read_clip(motion_path, o.fps)
    motion = mocap.retarget(clip, model, shape=shape_vector(o.shape, model))
    return ExportResult(model, motion.params, motion.fps)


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
