"""The jobs' options: one dataclass per job, with the defaults that the CLI documents.

Plain data (numbers, strings, paths, lists): no torch, no model, so the CLI can build them
and send them to the daemon (:mod:`humanfield.daemon`) or a Ray worker before anything heavy
is imported. They are checked when a job runs (:class:`humanfield.errors.InputError`, with the
CLI's own wording: an option is named by its flag).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence, TypeVar

T = TypeVar("T")


def to_dict(options: Any) -> dict:
    """An options dataclass as a JSON-ready dict (tuples become lists)."""
    return dataclasses.asdict(options)


def from_dict(cls: type[T], data: dict) -> T:
    """``cls`` from :func:`to_dict`'s dict; unknown keys are refused (``TypeError``)."""
    return cls(**data)


@dataclasses.dataclass
class ReconstructOptions:
    """``reconstruct``: one photo to a fitted body, a dressed surface and DeepHuman's products.

    Attributes:
        fov: field of view across the photo's longer side, degrees (None: EXIF, else 55).
        focal: focal length in pixels (overrides ``fov`` and EXIF).
        height: the person's height in metres, a metric scale cue (0.4 to 2.6).
        gender: what the user knows: "female", "male" or Anny's value 0 (male) .. 1 (female);
            held exactly (None: the population's prior).
        age: the person's age in years (1 to 100), held exactly (None: an adult's prior).
        bbox: (u0, v0, u1, v1) pixels around the person to fit when the photo shows several.
        dressed: also fit the dressed surface (``dressed.ply``, reposable).
        hands: look for the hands and fit the fingers (else they are left relaxed).
        shape_space: "phenotypes" (Anny's six) or "proportions" (also limb lengths, shoulder
            and hip width, torso length).
        pose_prior: "hand" (joint ranges) or "learned" (the VAE trained on CMU motion).
        init: "auto" (the regressor's start where it applies, Anny's phenotypes, else the
            fitter's), "fit" (facing and seated starts) or "regress" (the ImpHMR regressor's
            body first); ``report.json``'s "init" says which ran.
        checkpoint: with ``init="regress"``, an ImpHMR ``model.safetensors`` (None: shipped).
        detail: "none", "vol2vol" (DeepHuman's learned occupancy: ``detailed.ply``,
            ``occupancy.npz``) or "full" (the default: its visible side moved by the normal
            refinement).
        detail_checkpoint: a vol2vol ``model.safetensors`` (None: the shipped one).
    """

    fov: float | None = None
    focal: float | None = None
    height: float | None = None
    gender: str | float | None = None
    age: float | None = None
    bbox: Sequence[float] | None = None
    dressed: bool = True
    hands: bool = True
    shape_space: str = "phenotypes"
    pose_prior: str = "hand"
    init: str = "auto"
    checkpoint: str | None = None
    detail: str = "full"
    detail_checkpoint: str | None = None


@dataclasses.dataclass
class RegressOptions:
    """``regress``: photos to bodies with the learned ImpHMR regressor alone, in one batch.

    Attributes:
        checkpoint: an ImpHMR ``model.safetensors`` (None: the shipped one).
        quick: one detector pass per photo (no mirrored pass, the most prominent person only).
        ik_steps: Gauss-Newton steps onto the lifted 3D landmarks (None: 4; 0: none).
        fov, focal: the camera, as in :class:`ReconstructOptions`.
    """

    checkpoint: str | None = None
    quick: bool = False
    ik_steps: int | None = None
    fov: float | None = None
    focal: float | None = None


@dataclasses.dataclass
class FitOptions:
    """``fit-scan``: the body fitted to a scan (triangles) in any frame and units, plus a
    dressed residual surface.

    Attributes:
        units: "m", "cm" or "mm" (None: guessed from the size).
        up: the input's up axis, "x", "y", "z", "-x", "-y" or "-z" (None: tried).
        clothing: the person wears clothes: keep the body inside them (the CLI's ``--dressed``).
        residual: also fit the dressed residual layer (``dressed.ply``, reposable).
        resolution: marching-cubes resolution of ``dressed.ply``.
        effort: scale of the optimisation steps (0.3 quick, 2 thorough).
        seed: random seed of the data subsets.
        retries: further frame hypotheses when the fit stays far from the data.
        pose_prior: "hand" or "learned".
        shape_space: "phenotypes" (Anny's 6) or "local" (also 36 MakeHuman local modifiers).
        body_field: the body's field in the final data terms, "exact" or "neural".
        start: "learned" (the scan-start network places the body first; the search is its
            fallback: the default, it measures better on scans of people in real poses, see
            docs/benchmarks.md) or "search" (hypotheses and a staged search only).
    """

    units: str | None = None
    up: str | None = None
    clothing: bool = False
    residual: bool = True
    resolution: int = 256
    effort: float = 1.0
    seed: int = 0
    retries: int = 2
    pose_prior: str = "hand"
    shape_space: str = "phenotypes"
    body_field: str = "exact"
    start: str = "learned"


@dataclasses.dataclass
class FitPointsOptions(FitOptions):
    """``fit-points``: as :class:`FitOptions`, for a point cloud.

    Attributes:
        complete: the cloud covers the whole body (default: one view, unseen parts free).
        viewpoint: the sensor's position (x, y, z) in the cloud's frame; tells front from back
            (None: a .pcd file's VIEWPOINT, else estimated from the cloud).
        use_viewpoint: False fits a single view without a sensor position (no free-space term;
            the CLI's ``--no-viewpoint``).
        start: as :class:`FitOptions` ("learned" by default: on 10 single views of test
            subjects PVE 57.0 mm mean against the search's 76.6, 2026-12-22).
    """

    complete: bool = False
    viewpoint: Sequence[float] | None = None
    use_viewpoint: bool = True
    start: str = "learned"


@dataclasses.dataclass
class ReposeOptions:
    """``repose``: a fit-scan / fit-points result in a new pose and/or shape.

    Attributes:
        params: new body parameters (a JSON file; pose and shape).
        shape: new phenotypes: JSON text, a JSON file, or a dict, e.g. ``{"weight": 0.8}``.
        resolution: marching-cubes resolution.
        frame: "data" (the input's frame and units) or "body" (the body world, metres, Z up).
    """

    params: str | None = None
    shape: Any = None
    resolution: int = 256
    frame: str = "data"


@dataclasses.dataclass
class AnimateOptions:
    """``animate``: a fitted person moved by a motion clip, as an animated, rigged glTF (or
    the retargeted motion as a BVH on Anny's skeleton).

    Attributes:
        motion: the clip (.bvh of any humanoid rig, .glb/.gltf, .fbx), retargeted onto the person.
        fps: keep about this many frames per second (None: all of the clip's).
        influences: skinning weights per vertex, 4, 8 or 12 (12: Anny's own deformation).
        dressed: include the dressed surface when the person has one.
        in_place: keep the person where the fit put them (the clip's root path starts there).
        format: "glb" (the rigged, animated person) or "bvh" (the motion on Anny's skeleton, in
            metres, Y up); None: from the output file's extension.
    """

    motion: str
    fps: float | None = None
    influences: int = 4
    dressed: bool = True
    in_place: bool = False
    format: str | None = None


@dataclasses.dataclass
class MeshOptions:
    """``mesh``: a body's implicit field meshed at any resolution.

    Attributes:
        resolution: cells per axis of the cube grid (8 to 2048).
        field: "exact" (the posed body's exact SDF) or "neural" (the imGHUM network).
        checkpoint: the imGHUM network for ``field="neural"`` (None: the shipped one).
        dense: the dense reference (full grid + scikit-image) instead of the octree.
        report: also write the figures (resolution, seconds, queries, ...) to this JSON file.
    """

    resolution: int = 256
    field: str = "exact"
    checkpoint: str | None = None
    dense: bool = False
    report: str | None = None


@dataclasses.dataclass
class RenderOptions:
    """``render``: a body (or any mesh) to a PNG by sphere tracing its field.

    Attributes:
        params: body parameters JSON (None: the neutral body); ``mesh``: a mesh file instead.
        up: up axis of a ``mesh`` file, "z" or "y" (Y-up data facing +z, e.g. glTF).
        index: which body of a multi-body parameter file.
        field, checkpoint: as in :class:`MeshOptions`.
        size: image width and height per view (8 to 8192 pixels).
        kind: "normal", "normalmap", "depth", "semantics", "parts" or "silhouette".
        view: "front", "side", "back" or "turntable"; ``yaw``: degrees instead of ``view``.
        pitch: camera pitch in degrees (positive looks down); ``fov``: vertical, degrees.
        method: "auto", "sphere" or "raycast".
        supersample: render at N times the size and average (1 to 4).
        transparent: transparent background (RGBA).
        camera: render through this camera (JSON: K, R, t, width, height) instead of a view.
        overlay: a photo to draw the render over (needs ``camera``); ``alpha``: its opacity.
        report: also write seconds and the cameras to this JSON file.
    """

    params: str | None = None
    mesh: str | None = None
    up: str = "z"
    index: int = 0
    field: str = "exact"
    checkpoint: str | None = None
    size: int = 512
    kind: str = "normal"
    view: str = "front"
    yaw: float | None = None
    pitch: float = 0.0
    fov: float = 30.0
    method: str = "auto"
    supersample: int = 1
    transparent: bool = False
    camera: str | None = None
    overlay: str | None = None
    alpha: float = 0.6
    report: str | None = None


@dataclasses.dataclass
class SampleOptions:
    """``sample``: plausible random bodies.

    Attributes:
        seed: random seed (same seed, same bodies); ``count``: how many.
        poses: "mocap" (real CMU poses), "prior" (the learned pose prior) or "uniform" (the
            hand-set joint ranges).
        shapes: "population" or "sampler" (None: "sampler" with uniform poses, else "population").
        split: mocap subjects to draw from: "all", "train", "val" or "test".
        adult_fraction, pose_scale, yaw_range: the hand-set sampler's settings.
        params_out: also write the body parameters to this JSON file.
    """

    seed: int = 0
    count: int = 1
    poses: str = "mocap"
    shapes: str | None = None
    split: str = "all"
    adult_fraction: float = 0.75
    pose_scale: float = 1.0
    yaw_range: float = 0.0
    params_out: str | None = None


@dataclasses.dataclass
class SyntheticScanOptions:
    """``synthetic-scan``: a synthetic scan of a random body with known truth.

    Attributes:
        seed; kind: "naked", "dressed" or "limb"; resolution: marching cubes (32 to 512);
        noise: vertex noise along the normals (metres); holes: how many;
        frame: "random" (units, up axis, yaw, offset) or "body"; truth: also write the true
        parameters and the body-to-scan transform to this JSON file.
    """

    seed: int = 0
    kind: str = "naked"
    resolution: int = 160
    noise: float = 0.001
    holes: int = 0
    frame: str = "random"
    truth: str | None = None


@dataclasses.dataclass
class MocapImportOptions:
    """``mocap import``: a motion clip (BVH of any humanoid rig, glTF/GLB, FBX) retargeted to
    Anny body parameters per frame.

    Attributes:
        fps: keep about this many frames per second (None: all).
        shape: phenotypes as JSON text or a dict, e.g. ``{"height": 0.8}`` (None: the mean body).
        report: also say which joint went where, the units and the rest pose found.
    """

    fps: float | None = None
    shape: Any = None
    report: bool = False


@dataclasses.dataclass
class MocapExportOptions:
    """``mocap export``: a motion (``mocap import``'s .npz, or any clip, retargeted) written as
    a BVH on Anny's skeleton (metres, Y up; Blender and the other tools import it).

    Attributes:
        fps: keep about this many frames per second (None: all).
        shape: for a clip input, the phenotypes of the body it drives (None: the mean body).
    """

    fps: float | None = None
    shape: Any = None


@dataclasses.dataclass
class MocapPreviewOptions:
    """``mocap preview``: a few frames of a pose file side by side.

    Attributes:
        count: frames spread evenly over the clip; frames: these indices instead;
        size: panel size in pixels.
    """

    count: int = 6
    frames: Sequence[int] | None = None
    size: int = 256


@dataclasses.dataclass
class EvalOptions:
    """``eval``: a learned model against held-out data.

    Attributes:
        what: "imghum" (IoU, Chamfer, NC, semantics on held-out bodies), "pose-prior" (AUC and
            MPJPE on held-out subjects) or "imphmr" (3D errors on held-out subjects' renders).
        data: imphmr: the training-data cache holding the validation shards.
        flip: imphmr: also the mirror-averaged prediction.
        esv_subjects: imphmr: ESV over the phenotypes from 360 rendered views of this many.
        checkpoint: the model's file (None: the shipped one).
        bodies, seed, resolution: imghum: held-out bodies, their sampler seed, the octree's
            marching-cubes resolution.
        poses: imghum: "mocap" (the pose set's test subjects, population shapes) or "uniform"
            (the hand-set sampler: the legacy case).
        report: also write the full report as JSON here.
    """

    what: str = "imghum"
    data: str | None = None
    flip: bool = False
    esv_subjects: int = 0
    checkpoint: str | None = None
    bodies: int = 100
    seed: int = 7
    resolution: int = 256
    report: str | None = None
    poses: str = "mocap"

