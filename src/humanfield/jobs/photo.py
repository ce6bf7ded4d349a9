"""Photo jobs: :func:`reconstruct` (one photo to a fitted, dressed 3D person) and
:func:`regress` (photos to bodies with the learned regressor alone)."""

from __future__ import annotations

import dataclasses
import os
import pathlib
import time
from typing import Any, Sequence

from humanfield.errors import InputError
from humanfield.jobs.common import Progress, check_out_dir, no_progress, pose_prior
from humanfield.jobs.options import ReconstructOptions, RegressOptions


def _check_camera(o) -> None:
    if getattr(o, "height", None) is not None and not 0.4 <= o.height <= 2.6:
        raise InputError(f"--height {o.height} m is not a person's height (0.4 to 2.6 m)")
    if o.fov is not None and not 1.0 <= o.fov <= 170.0:
        raise InputError(f"--fov {o.fov} must lie between 1 and 170 degrees")


def gender_value(gender) -> float | None:
    """Anny's gender value (0 male .. 1 female) of ``--gender`` (female, male or a number in
    [0, 1]); raises :class:`InputError`."""
    if gender is None:
        return None
    named = {"female": 1.0, "woman": 1.0, "f": 1.0, "male": 0.0, "man": 0.0, "m": 0.0}
    if isinstance(gender, str) and gender.strip().lower() in named:
        return named[gender.strip().lower()]
    try:
        g = float(gender)
    except (TypeError, ValueError):
        raise InputError(f"--gender {gender!r}: give female, male, or a number from 0 (male) to 1 (female)") from None
    if not 0.0 <= g <= 1.0:
        raise InputError(f"--gender {g:g} must lie between 0 (male) and 1 (female)")
    return g


def _check_person(o: ReconstructOptions) -> None:
    gender_value(o.gender)
    if o.age is not None and not 1.0 <= o.age <= 100.0:
        raise InputError(f"--age {o.age:g} years must lie between 1 and 100")


AUTO_INIT = "regress"  # what --init auto means where the regressor applies (measured: docs/photo.md, issue 35)


def resolve_init(o: ReconstructOptions) -> str:
    """``o.init`` with "auto" resolved: the regressor's start (:data:`AUTO_INIT`) where it
    applies (Anny's phenotypes and a checkpoint on disk), else the fitter's own starts."""
    if o.init != "auto":
        return o.init
    from humanfield.models.imphmr import default_checkpoint

    ckpt = pathlib.Path(o.checkpoint) if o.checkpoint else default_checkpoint()
    return AUTO_INIT if (o.shape_space == "phenotypes" and ckpt.is_file()) else "fit"


def _check_models(o: ReconstructOptions) -> None:
    """The checkpoints that ``init`` and ``detail`` need, before any work."""
    if o.init not in ("auto", "fit", "regress"):
        raise InputError(f"--init {o.init!r}: give auto, fit or regress")
    if o.init == "regress":
        from humanfield.models.imphmr import default_checkpoint

        ckpt = pathlib.Path(o.checkpoint) if o.checkpoint else default_checkpoint()
        if not ckpt.is_file():
            raise InputError(f"--init regress: no regressor checkpoint at {ckpt} (train one: humanfield train imphmr --out RUN)")
        if o.shape_space != "phenotypes":
            raise InputError("--init regress works with --shape-space phenotypes (the regressor predicts Anny's six phenotypes)")
    if o.detail in ("vol2vol", "full"):
        from humanfield.fit.reconstruct import default_detail_checkpoint

        dck = pathlib.Path(o.detail_checkpoint) if o.detail_checkpoint else default_detail_checkpoint()
        if not dck.is_file():
            raise InputError(f"--detail {o.detail}: no vol2vol checkpoint at {dck} (train one: humanfield train deephuman --out RUN, "
                             "then --detail-checkpoint RUN/model.safetensors)")
        if o.detail == "full":
            from safetensors import safe_open

            try:
                with safe_open(str(dck), framework="pt") as f:
                    trained = "refiner_val" in (f.metadata() or {})
            except Exception as exc:  # not a safetensors file
                raise InputError(f"--detail-checkpoint {dck}: {exc}") from None
            if not trained:
                raise InputError(f"--detail full: {dck} has no trained normal refinement (train one: humanfield train deephuman-normals "
                                 f"--from {dck} --out RUN; or use --detail vol2vol)")


@dataclasses.dataclass
class PhotoResult:
    """What :func:`reconstruct` found. ``reconstruction`` holds every array
    (:class:`~humanfield.fit.reconstruct.Reconstruction`: the observation, camera, fit, body
    output, silhouettes, dressed layer, semantic volume, DeepHuman's detail); the properties
    below are the ones most people want."""

    reconstruction: Any
    source: str  # the photo's path as given (or "<array>")
    options: ReconstructOptions = dataclasses.field(default_factory=ReconstructOptions)

    @property
    def params(self):
        """The fitted :class:`~humanfield.body.BodyParams` (batch 1; metres, the body world)."""
        return self.reconstruction.fit.params

    @property
    def camera(self):
        """The photo's :class:`~humanfield.geometry.camera.Camera` (OpenCV axes)."""
        return self.reconstruction.camera

    @property
    def body(self):
        """The fitted body as a :class:`~humanfield.geometry.mesh.Mesh` (V, 3) in metres, with
        semantic vertex colours."""
        from humanfield.io import body_mesh

        return body_mesh(self.reconstruction.output)

    @property
    def dressed(self):
        """The dressed surface (a Mesh in the body world, metres), or None."""
        return self.reconstruction.dressed_mesh

    @property
    def detailed(self):
        """DeepHuman's detailed surface (``detail`` "vol2vol" / "full"), or None."""
        return self.reconstruction.detail_mesh

    @property
    def report(self) -> dict:
        """``report.json``'s content: camera, person found, fit figures, mask IoU, seconds."""
        return self.reconstruction.report

    def write(self, out: str | os.PathLike, progress: Progress | None = None) -> list[str]:
        """Write the result folder (``params.json``, ``body.ply``/``.glb``, ``dressed.ply``/``.glb``,
        ``overlay.png``, ``views.png``, ``semantic_volume.npz``, ``report.json``, ...) all at once
        (a temporary folder renamed into place). Returns the file names."""
        from humanfield.fit.reconstruct import write_outputs
        from humanfield.io import atomic_dir

        progress = progress or no_progress
        check_out_dir(out)
        progress("write files", 0.0)
        with atomic_dir(out) as tmp:
            names = write_outputs(self.reconstruction, tmp)
        progress("write files", 1.0)
        return names

    def summary(self, out: str, files: int) -> str:
        """The CLI's closing line for this result written to ``out`` (``files`` files)."""
        r = self.report
        iou = r["mask_iou_vs_detector"]
        person = r["person"]
        kp = r["fit"]["keypoint_error_px"]
        extra = f", {person['people_found']} people found, fitted the {person['chosen_by']}" if person["people_found"] > 1 or self.options.bbox else ""
        dressed = f", dressed mask IoU {iou['dressed']:.3f}" if iou["dressed"] is not None else ""
        out_share = r.get("body_outside_mask_share")
        inside = f"body {100 * out_share:.1f} % outside the mask" if out_share is not None else f"mask IoU body {iou['body']:.3f}"
        return (f"wrote {out}/ ({files} files): keypoint error {kp['mean_confident']} px mean, "
                f"{inside}{dressed}{extra}, {r['seconds']['total']:.1f} s")  # fmt: skip


def reconstruct(photo, options: ReconstructOptions | None = None, *, progress: Progress | None = None, **overrides) -> PhotoResult:
    """One photo to a 3D human: the person's detection, the camera, the fitted body, the
    dressed surface, the semantic map and volume (and DeepHuman's detail when asked).

    Args:
        photo: a file path (PNG, JPEG, WebP, TIFF; any size) or a loaded
            :class:`~humanfield.observe.photo.Photo`.
        options: :class:`ReconstructOptions`; keyword ``overrides`` replace its fields
            (``reconstruct("a.png", hands=False)``).
        progress: ``(stage, fraction)`` callback.

    Raises :class:`~humanfield.errors.InputError` for a refused option, file or a photo
    without a person. Not differentiable (a fit).
    """
    from humanfield.fit.reconstruct import ReconstructConfig, reconstruct as run_reconstruction
    from humanfield.observe.photo import NoPersonError, Photo, load_photo

    o = dataclasses.replace(options or ReconstructOptions(), **overrides)
    _check_camera(o)
    _check_person(o)
    _check_models(o)
    source = str(photo) if not isinstance(photo, Photo) else (photo.path or "<array>")
    if not isinstance(photo, Photo):
        photo = load_photo(photo)
    config = ReconstructConfig(fov=o.fov, focal=o.focal, height=o.height, gender=gender_value(o.gender), age=o.age, bbox=o.bbox, dressed=o.dressed, hands=o.hands,
                               shape_space=o.shape_space, init=resolve_init(o), regressor=o.checkpoint, detail=o.detail,
                               detail_checkpoint=o.detail_checkpoint)  # fmt: skip
    try:
        rec = run_reconstruction(photo, config=config, progress=progress or no_progress, pose_prior=pose_prior(o.pose_prior))
    except NoPersonError as exc:
        raise InputError(f"{source}: {exc}") from None
    return PhotoResult(rec, source, o)


# ---------------------------------------------------------------------- regress
@dataclasses.dataclass
class RegressResult:
    """What :func:`regress` found, one entry per photo: ``bodies`` (BodyParams, batch 1 each),
    ``cameras``, ``outputs`` (one BodyOutput for the batch), the ``observations`` and a
    ``reports`` dict per photo."""

    photos: list
    stems: list[str]
    bodies: list
    cameras: list
    focal_sources: list[str]
    outputs: Any
    observations: list
    reports: list[dict]
    timing: dict
    started: float
    skipped: list[tuple[str, str]] = dataclasses.field(default_factory=list)  # (path, why): photos without a person
    multiple: bool = False  # one folder per photo (several were given)

    def write(self, out: str | os.PathLike) -> None:
        """``params.json``, ``body.ply``, ``overlay.png``, ``report.json`` in ``out`` (one
        folder per photo, named by its file name, when several; ``skipped.json`` lists the
        photos without a person)."""
        import json

        from humanfield.fit.reconstruct import _resize_rgb, render_camera
        from humanfield.io import atomic_dir, body_mesh, save_image, save_json, save_mesh
        from humanfield.render.images import overlay, shaded_picture
        from humanfield.render.raster import render_mesh

        check_out_dir(out)
        with atomic_dir(out) as tmp:
            for i, (photo, body, cam) in enumerate(zip(self.photos, self.bodies, self.cameras)):
                d = tmp / self.stems[i] if self.multiple or len(self.photos) > 1 else tmp
                d.mkdir(parents=True, exist_ok=True)
                save_json({"body": body.to_dict(), "camera": {**cam.to_dict(), "focal_source": self.focal_sources[i]}}, d / "params.json")
                save_mesh(body_mesh(self.outputs, i), d / "body.ply")
                rcam = render_camera(cam)
                res = render_mesh(self.outputs.vertices[i], self.outputs.faces, rcam)  # rasterised: no field to build
                save_image(overlay(_resize_rgb(photo.rgb, rcam.width, rcam.height), shaded_picture(res), res.hit[0].numpy()), d / "overlay.png")
                mask = self.observations[i].mask
                iou = None
                if mask is not None:
                    hit = _resize_mask(res.hit[0].numpy(), mask.shape)
                    m = mask > 0.5
                    iou = float((hit & m).sum() / max((hit | m).sum(), 1))
                report = dict(self.reports[i])
                report["mask_iou_vs_detector"] = None if iou is None else round(iou, 4)
                report["person"] = self.observations[i].report()
                save_json(json.loads(json.dumps(report, default=float)), d / "report.json")
            if self.skipped:
                save_json({"skipped": [{"photo": p, "reason": why} for p, why in self.skipped]}, tmp / "skipped.json")

    def summary(self, out: str) -> str:
        n = len(self.photos)
        total = time.perf_counter() - self.started
        left = ""
        if self.skipped:
            names = ", ".join(pathlib.Path(p).name for p, _ in self.skipped[:5]) + (", ..." if len(self.skipped) > 5 else "")
            left = f" ({len(self.skipped)} without a person left out: {names}; see skipped.json)"
        return (f"wrote {out}/: {n} photo{'s' if n > 1 else ''}{left}, network {self.timing['network_ms']:.1f} ms and inverse kinematics "
                f"{self.timing['ik_ms']:.0f} ms for the batch, {total:.1f} s in all")  # fmt: skip


def regress(photos: Sequence, options: RegressOptions | None = None, *, progress: Progress | None = None, **overrides) -> RegressResult:
    """Photos to bodies with the learned ImpHMR regressor alone (no fitting), the batch in one
    network pass. ``photos``: file paths. Raises :class:`~humanfield.errors.InputError`."""
    import torch

    from humanfield.body import load_body_model
    from humanfield.body.params import BodyParams
    from humanfield.fit.photo import photo_camera
    from humanfield.models.imphmr import IK_STEPS, Regressor, default_checkpoint
    from humanfield.observe.photo import MediapipeDetector, NoPersonError, load_photo, observe_photos

    o = dataclasses.replace(options or RegressOptions(), **overrides)
    paths = [str(p) for p in photos]
    _check_camera(o)
    ckpt = pathlib.Path(o.checkpoint) if o.checkpoint else default_checkpoint()
    if not ckpt.is_file():
        raise InputError(f"no regressor checkpoint at {ckpt} (train one: humanfield train imphmr --out RUN)")
    stems = [pathlib.Path(p).stem for p in paths]
    if len(set(stems)) != len(stems):
        raise InputError("two photos share a file name; their output folders would collide")
    t0 = time.perf_counter()
    model = load_body_model()
    if o.ik_steps is not None and o.ik_steps < 0:
        raise InputError(f"--ik-steps {o.ik_steps} must be 0 or more")
    reg = Regressor.load(model, ckpt, ik_steps=IK_STEPS if o.ik_steps is None else o.ik_steps)
    t_load = time.perf_counter() - t0
    loaded = [load_photo(path) for path in paths]
    # Photos are detected on every core, one detector per thread; one photo: its mirrored pass
    # on the second core; several: the cores are the photos'. quick: one pass, the first person.
    obs = observe_photos(loaded, lambda: MediapipeDetector(flip=not o.quick, parallel=len(loaded) == 1), max_people=1 if o.quick else 4)
    # A photo without a person is left out of a batch (and named in the summary and
    # skipped.json); a batch with nobody in it, or a single such photo, is an error.
    skipped = [(path, str(ob)) for path, ob in zip(paths, obs) if isinstance(ob, NoPersonError)]
    if len(skipped) == len(paths):
        raise InputError(f"{paths[0]}: {skipped[0][1]}" if len(paths) == 1 else f"no person found in any of the {len(paths)} photos")
    multiple = len(paths) > 1
    if skipped:
        keep = [i for i, ob in enumerate(obs) if not isinstance(ob, NoPersonError)]
        loaded, stems, obs = [loaded[i] for i in keep], [stems[i] for i in keep], [obs[i] for i in keep]
    cams, sources = [], []
    for photo in loaded:
        cam, src = photo_camera(photo, o.fov, o.focal)
        cams.append(cam)
        sources.append(src)
    t = time.perf_counter()
    bodies, timing = reg.predict(obs, cams)
    t_regress = time.perf_counter() - t
    with torch.no_grad():  # every body in one forward pass
        outputs = model(BodyParams.cat(bodies))
    reports = [{
        "checkpoint": {"path": str(ckpt), "step": reg.meta.get("step")},
        "seconds": {"load_model": round(t_load, 3), "detect": round(ob.seconds, 3), "regress_batch": round(t_regress, 3)},
        "network_ms_batch": round(timing["network_ms"], 2), "ik_ms_batch": round(timing["ik_ms"], 2), "ik_steps": reg.ik_steps,
        "photos_in_batch": len(loaded),
        # Which phenotypes the phenotype network gave (models.phenotype_net), the rest the regressor's.
        "phenotypes_from_phenotype_network": [n for n, u in zip(model.shape_names, reg.phenotype_use.tolist()) if u] if reg.phenotypes is not None else [],
    } for ob in obs]  # fmt: skip
    return RegressResult(loaded, stems, bodies, cams, sources, outputs, obs, reports, timing, t0, skipped, multiple)


def _resize_mask(hit, shape):
    import numpy as np
    from PIL import Image

    if hit.shape == tuple(shape):
        return hit
    return np.asarray(Image.fromarray(hit.astype(np.uint8) * 255).resize((shape[1], shape[0]), Image.NEAREST)) > 127
