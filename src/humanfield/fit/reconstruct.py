"""From one photo to a 3D human: detection, camera, body fit, dressed surface, and DeepHuman's
dense semantic representation (semantic map and semantic volume), as one call.

``reconstruct`` returns a :class:`Reconstruction` holding everything; ``write_outputs`` turns
it into the files ``humanfield reconstruct`` writes.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import pathlib
import time
from typing import Callable, Sequence

import numpy as np
import torch

from humanfield.fields.residual import ResidualTrainConfig
from humanfield.fit.dressed import DressedConfig, dressed_from_mask, outline_offsets
from humanfield.fit.photo import PhotoFit, PhotoFitConfig, fit_photo, photo_camera
from humanfield.geometry.camera import Camera
from humanfield.observe.photo import Detector, Observation2D, Photo, observe_photo

Progress = Callable[[str, float], None]
RENDER_MAX = 2048  # long side of overlay / semantic map renders (silhouette.png is upsampled)


@dataclasses.dataclass
class ReconstructConfig:
    """Options of :func:`reconstruct`.

    Attributes:
        fov, focal: the camera (degrees across the longer side / pixels); default EXIF or 55 deg.
        height: the person's height in metres, if known.
        gender, age: what the user knows (Anny's gender 0 male .. 1 female; years), held
            exactly by the fit (:class:`~humanfield.fit.photo.PhotoFitConfig`).
        bbox: (u0, v0, u1, v1) of the person to fit when the photo shows several.
        dressed: fit the dressed surface (residual layer) as well.
        shape_space: "phenotypes" (Anny's six) or "proportions" (also the seven local modifiers a
            photo shows: limb lengths, shoulder and hip width, torso length; the
            "anny-proportions" body model). Used when no ``model`` is given.
        hands: look for the hands near the wrists and fit the fingers to them
            (:mod:`humanfield.observe.hands`, :mod:`humanfield.fit.hands`).
        init: "fit" (the fitter's facing and seated starts) or "regress" (the learned ImpHMR
            regressor's body as the start, the usual starts as a fallback: see
            :func:`~humanfield.fit.photo.fit_photo`); ``regressor``: its checkpoint (default:
            the shipped one). ``regressor_phenotypes``: start from (and keep, where it measured
            better than the population) the phenotype network's muscle, weight and gender
            (:mod:`humanfield.models.phenotype_net`) instead of the regressor's own. Off: on the
            40 benchmark renders it gave PA-MPJPE 41.8 against 41.0 mm, PVE after scale 65.0
            against 63.9 mm, the share outside the mask 4.86 against 4.96 %; the shipped network,
            fine-tuned on the detector's renders: 41.6 against 41.3 mm, 64.8 against 64.6 mm,
            4.8 against 5.0 % (docs/benchmarks.md).
        dressed_resolution: marching-cubes resolution of the dressed mesh.
        volume_shape: the semantic volume's (x, y, z) size.
        detail: "none", "vol2vol" (DeepHuman's learned dressed occupancy from the fitted body's
            semantic volume and the person mask: ``detailed.ply``, ``occupancy.npz``; the dressed
            residual layer is then fitted to that surface instead of the outline) or "full"
            (the default: then the visible side moved to agree with the normal refinement's
            map; the checkpoint must have a trained refinement); ``detail_checkpoint``: its
            checkpoint (default: the shipped one).
    """

    fov: float | None = None
    focal: float | None = None
    height: float | None = None
    gender: float | None = None
    age: float | None = None
    bbox: Sequence[float] | None = None
    dressed: bool = True
    hands: bool = True
    shape_space: str = "phenotypes"
    init: str = "fit"
    regressor: str | None = None
    regressor_phenotypes: bool = False
    dressed_resolution: int = 128
    volume_shape: tuple[int, int, int] = (128, 192, 128)
    detail: str = "full"
    detail_checkpoint: str | None = None
    fit: PhotoFitConfig = dataclasses.field(default_factory=PhotoFitConfig)
    dressed_config: DressedConfig = dataclasses.field(default_factory=DressedConfig)


@dataclasses.dataclass
class Reconstruction:
    """Everything :func:`reconstruct` found (see ``write_outputs`` for the files)."""

    photo: Photo
    observation: Observation2D
    camera: Camera
    focal_source: str
    fit: PhotoFit
    output: object  # BodyOutput of the fitted body
    body_hit: np.ndarray  # (H, W) bool: the body's silhouette at the photo's resolution
    dressed_mlp: object | None
    dressed_mesh: object | None
    dressed_hit: np.ndarray | None
    volume: object
    report: dict
    body_render: object = None  # RenderResult of the body through the (render-sized) camera
    detail: object = None  # DetailResult (vol2vol) or None
    detail_mesh: object = None


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two (H, W) boolean masks (1.0 when both are empty)."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0


def outside_share(body: np.ndarray, mask: np.ndarray) -> float:
    """The share of the (H, W) boolean ``body`` silhouette's pixels outside ``mask`` (0 when
    the body covers nothing): the clothing-aware fit's bound, the body inside the person."""
    body, mask = np.asarray(body, bool), np.asarray(mask, bool)
    n = body.sum()
    return float((body & ~mask).sum() / n) if n else 0.0


def render_camera(camera: Camera, limit: int = RENDER_MAX) -> Camera:
    """The camera at most ``limit`` pixels on its long side (same view)."""
    s = min(1.0, limit / max(camera.width, camera.height))
    if s >= 1.0:
        return camera
    return camera.resized(max(1, round(camera.width * s)), max(1, round(camera.height * s)))


def _rest_vertices(model, params) -> torch.Tensor:
    """(V, 3) the fitted body's shape at rest (zero pose, orientation and translation): the
    frame the outline layer spreads its offsets in."""
    from humanfield.body import BodyParams

    with torch.no_grad():
        return model(BodyParams(torch.zeros(1, 3), torch.zeros_like(params.body_pose), torch.zeros(1, 3), params.shape, model.name)).vertices[0]


def _upsample_mask(mask: np.ndarray, width: int, height: int) -> np.ndarray:
    if mask.shape == (height, width):
        return mask
    from PIL import Image

    return np.asarray(Image.fromarray(mask.astype(np.uint8) * 255).resize((width, height), Image.NEAREST)) > 127


def reconstruct(
    photo: Photo,
    model=None,
    detector: Detector | None = None,
    config: ReconstructConfig = ReconstructConfig(),
    landmarks: Callable | None = None,
    progress: Progress | None = None,
    pose_prior=None,
) -> Reconstruction:
    """Photo -> body (and dressed surface) with every derived product. Raises
    :class:`~humanfield.observe.photo.NoPersonError` when nobody is found. ``pose_prior``: see
    :func:`~humanfield.fit.photo.fit_photo`."""
    from humanfield.body import load_body_model
    from humanfield.body.regressor import default_landmarks
    from humanfield.extract.volume import semantic_volume
    from humanfield.fields import MeshField
    from humanfield.fields.residual import ResidualField
    from humanfield.render.raster import render_mesh

    progress = progress or (lambda stage, f: None)
    if config.detail not in ("none", "vol2vol", "full"):
        raise ValueError(f"detail must be 'none', 'vol2vol' or 'full', got {config.detail!r}")
    if config.detail == "full":  # refused before the fit, not after it
        from humanfield.models.deephuman_detail import Detailer

        if not _cached(Detailer, None, config.detail_checkpoint or default_detail_checkpoint()).has_refiner:
            raise ValueError("detail 'full' needs a DeepHuman checkpoint with a trained normal refinement "
                             "(train one: humanfield train deephuman-normals --from CKPT --out RUN); use 'vol2vol'")  # fmt: skip
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    progress("load body model", 0.0)
    if model is None:
        if config.shape_space not in ("phenotypes", "proportions"):
            raise ValueError(f"shape_space must be 'phenotypes' or 'proportions', got {config.shape_space!r}")
        model = load_body_model("anny-proportions" if config.shape_space == "proportions" else "anny")
    seconds["load_model"] = time.perf_counter() - t0
    progress("load body model", 1.0)
    t = time.perf_counter()
    progress("detect person", 0.0)
    obs = observe_photo(photo, detector, bbox=config.bbox)
    seconds["detect"] = time.perf_counter() - t
    progress("detect person", 1.0)
    if config.hands:
        from humanfield.observe.hands import observe_hands

        t = time.perf_counter()
        progress("detect hands", 0.0)
        obs.hands = observe_hands(photo.rgb, obs)
        seconds["detect_hands"] = time.perf_counter() - t
        progress("detect hands", 1.0)
    camera, focal_source = photo_camera(photo, config.fov, config.focal)
    fit_cfg = config.fit if config.height is None else dataclasses.replace(config.fit, height=config.height)
    if config.gender is not None or config.age is not None:
        fit_cfg = dataclasses.replace(fit_cfg, gender=config.gender, age=config.age)
    landmarks = landmarks or default_landmarks(model)
    init = lifted = lifted_std = shape_std = None
    if config.init == "regress":
        from humanfield.models.imphmr import Regressor

        t = time.perf_counter()
        if model.name != "anny":
            raise ValueError("the regressor start needs the 'anny' body model (--shape-space phenotypes)")
        progress("regressor start", 0.0)
        reg = _regressor(Regressor, model, config.regressor, "default" if config.regressor_phenotypes else None)
        (init,), info = reg.predict([obs], [camera])
        if info.get("lifted") is not None:
            lifted, lifted_std = info["lifted"][0], reg.depth_std
        shape_std = reg.shape_std
        seconds["regress"] = time.perf_counter() - t
        progress("regressor start", 1.0)
    t = time.perf_counter()
    fit = fit_photo(model, obs, camera, fit_cfg, landmarks=landmarks, progress=progress, pose_prior=pose_prior, init=init,
                    lifted=lifted, lifted_std=lifted_std, shape_std=shape_std)  # fmt: skip
    seconds["fit"] = time.perf_counter() - t
    camera = fit.camera  # levelled: a camera tilt may have replaced the body's lean
    for k, v in fit.report["seconds"].items():
        if k != "total":
            seconds[f"fit_{k}"] = v

    with torch.no_grad():
        output = model(fit.params)
    rcam = render_camera(camera)
    t = time.perf_counter()
    # Rasterised (the sphere-traced picture pixel for pixel but the outline, at a fraction of
    # the cost); kept for the overlay and the semantic map.
    res = render_mesh(output.vertices[0], output.faces, rcam, semantics=output.semantics, part=output.part)
    body_hit = _upsample_mask(res.hit[0].numpy(), camera.width, camera.height)
    seconds["silhouette"] = time.perf_counter() - t
    det_mask = obs.mask >= 0.5 if obs.mask is not None else None

    def volume_of_body():
        t = time.perf_counter()
        vol = semantic_volume(output.vertices[0], output.faces, output.semantics, camera, config.volume_shape)
        return vol, time.perf_counter() - t

    # The semantic volume (mostly warp's ray casts, which release the GIL) is made on a thread
    # while the dressed layer trains (torch): each leaves the cores idle part of the time.
    with concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="humanfield-volume") as pool:
        volume_job = pool.submit(volume_of_body)
        mlp = dmesh = dhit = None
        dressed_info: dict = {}
        if config.dressed and obs.mask is not None and config.detail == "none":
            t = time.perf_counter()
            rest = _rest_vertices(model, fit.params)
            body_field = MeshField.from_body(output)  # one tree and sign table for both uses
            mlp, offsets, dressed_info = dressed_from_mask(
                output.vertices[0], output.faces, output.semantics, rest, output.part, camera, obs.mask, config.dressed_config, progress,
                body_field=body_field,
            )
            field = ResidualField(body_field, mlp)
            dmesh = _extract_dressed(field, output.vertices[0], float(offsets.max()), config.dressed_resolution, progress)
            dres = render_mesh(dmesh.vertices.float(), dmesh.faces, rcam)
            dhit = _upsample_mask(dres.hit[0].numpy(), camera.width, camera.height)
            seconds["dressed"] = time.perf_counter() - t
        progress("semantic volume", 0.0)
        volume, seconds["semantic_volume"] = volume_job.result()  # its own duration (overlapping)
        progress("semantic volume", 1.0)
    detail = detail_mesh = None
    if config.detail in ("vol2vol", "full") and obs.mask is not None:
        from humanfield.models.deephuman_detail import Detailer

        t = time.perf_counter()
        progress("detail (DeepHuman)", 0.0)
        # The outline layer's per-vertex offsets (what --detail none fits its layer to) are
        # blended into the network's growth and removal: right where the body is, the outline
        # is the better guess, and the network where it is not (docs/deephuman.md).
        rest = _rest_vertices(model, fit.params)
        offsets, _ = outline_offsets(output.vertices[0], output.faces, rest, output.part, camera, obs.mask, config.dressed_config)
        detail = _cached(Detailer, None, config.detail_checkpoint or default_detail_checkpoint()).predict(
            output.vertices[0], output.faces, output.semantics, camera, obs.mask, refine=config.detail == "full", parts=output.part,
            outline=offsets, image=photo.rgb,
        )
        detail_mesh = detail.mesh()
        seconds["detail"] = time.perf_counter() - t
        progress("detail (DeepHuman)", 1.0)
        if config.dressed:
            # The reposable dressed result: issue 4's residual layer fitted to vol2vol's surface
            # (instead of to the mask's outline), so that `humanfield repose` works as on scans.
            from humanfield.fields.residual import fit_residual

            t = time.perf_counter()
            body_field = MeshField.from_body(output)
            mlp, dressed_info = fit_residual(body_field, detail_mesh.vertices.float(), detail_mesh.faces, DETAIL_RESIDUAL, progress)
            field = ResidualField(body_field, mlp)
            dmesh = _extract_dressed(field, output.vertices[0], 0.1, config.dressed_resolution, progress)
            dres = render_mesh(dmesh.vertices.float(), dmesh.faces, rcam)
            dhit = _upsample_mask(dres.hit[0].numpy(), camera.width, camera.height)
            dressed_info = {**dressed_info, "source": "vol2vol"}
            seconds["dressed"] = time.perf_counter() - t
    seconds["total"] = time.perf_counter() - t0

    report = {
        "photo": {"path": photo.path, "width": photo.width, "height": photo.height, "mode": photo.source_mode},
        "camera": {**camera.to_dict(), "focal_source": focal_source},
        "person": obs.report(),
        "fit": {k: v for k, v in fit.report.items() if k != "seconds"},
        "mask_iou_vs_detector": {
            "body": mask_iou(body_hit, det_mask) if det_mask is not None else None,
            "dressed": mask_iou(dhit, det_mask) if (dhit is not None and det_mask is not None) else None,
        },
        "body_outside_mask_share": outside_share(body_hit, det_mask) if det_mask is not None else None,
        "init": {"used": config.init, "fallback_to_starts": bool((fit.report.get("init") or {}).get("used") == "starts")},
        "dressed": dressed_info or None,
        "semantic_volume": {"shape": list(config.volume_shape), "voxel_size_m": volume.voxel_size, "occupied": int(volume.occupancy.sum())},
        "body": {"shape": dict(zip(model.shape_names, [round(float(x), 4) for x in fit.params.shape[0]]))},
        "seconds": {k: round(v, 3) for k, v in seconds.items()},
        "to_body": {"scale": 1.0, "R": np.eye(3).tolist(), "t": [0.0, 0.0, 0.0]},
    }
    if detail is not None:
        report["detail"] = {"method": "full" if detail.normals is not None else "vol2vol", "grid": list(detail.probability.shape),
                            "voxel_size_m": detail.voxel, "threshold": detail.threshold,
                            "occupied": int(detail.occupancy.sum()), "body_occupied": int(detail.body.sum()),
                            "network_seconds": round(detail.seconds["network"], 3), "rays_filled": detail.rays_filled, "floaters_dropped": detail.floaters_dropped,
                            "outline_weight": detail.outline_weight}  # fmt: skip
        if detail.refine_info:
            report["detail"]["normal_refinement"] = {k: (round(v, 2) if isinstance(v, float) else v) for k, v in detail.refine_info.items()}
    return Reconstruction(photo, obs, camera, focal_source, fit, output, body_hit, mlp, dmesh, dhit, volume, report, res, detail, detail_mesh)


_REGRESSORS: dict = {}

# The residual layer fitted to vol2vol's surface: the photo's small layer (fit/dressed.py) on
# samples of the detailed surface. 200 steps at 5e-3 with 4 octaves underfit it (its silhouette
# fell 0.05-0.12 IoU short of detailed.ply's on real photos); 1,200 at 1e-2 with 6 octaves
# follow it within 0.02-0.07 for 1.8 s more (runs on 4 testdata people, 2026-12-24).
DETAIL_RESIDUAL = ResidualTrainConfig(surface_samples=20000, space_samples=4000, steps=1200, batch=1024, width=64, lr=1e-2, fourier=6)


def _regressor(cls, model, path, phenotypes=None):
    """``cls.load(model, path)``, kept for the next call with the same model and checkpoint
    file (unchanged on disk): a warm ``reconstruct`` loop loads the network once."""
    from humanfield.models.imphmr import default_checkpoint

    return _cached(cls, model, path or default_checkpoint(), phenotypes=phenotypes)


def _cached(cls, model, path, **options):
    """``cls.load(model, path, **options)`` (or ``cls.load(path)`` for ``model`` None), kept per
    class for the next call with the same model, options and unchanged checkpoint file."""
    f = pathlib.Path(path).resolve()
    st = f.stat() if f.is_file() else None
    key = (id(model), str(f), st and (st.st_mtime_ns, st.st_size), tuple(sorted(options.items())))
    slot = _REGRESSORS.get(cls)
    if slot is None or slot[0] != key or slot[1] is not model:
        net = cls.load(path) if model is None else cls.load(model, path, **options)
        _REGRESSORS[cls] = slot = (key, model, net)  # one network per class at a time
    return slot[2]


def default_detail_checkpoint() -> pathlib.Path:
    """The shipped vol2vol checkpoint's path (it may not exist: none is shipped yet)."""
    return pathlib.Path(__file__).resolve().parents[1] / "models" / "data" / "deephuman.safetensors"


def _extract_dressed(field, body_vertices: torch.Tensor, max_offset: float, resolution: int, progress):
    """The dressed field's mesh on a grid around the body grown by the largest trained offset
    (+ 2 cm for the network's error), instead of probing the field for its box (a 32^3 probe:
    0.14 s on ryota). Should the surface come within a voxel of that grid's side anyway, it is
    extracted again on the probed grid."""
    from humanfield.extract import extract_octree, make_grid
    from humanfield.extract.grid import grid_around

    v = body_vertices.detach().double()
    pad = min(field.max_offset, max(max_offset, 0.0) + 0.02)
    grid = grid_around(torch.stack([v.min(0).values - pad, v.max(0).values + pad]), resolution)
    mesh = extract_octree(field, resolution, grid=grid, progress=progress).mesh
    lo, hi = grid.origin, grid.origin + grid.voxel * resolution
    mv = mesh.vertices.double()
    if mv.shape[0] == 0 or ((mv - lo).min() < 1.5 * grid.voxel) or ((hi - mv).min() < 1.5 * grid.voxel):
        mesh = extract_octree(field, resolution, grid=make_grid(field, resolution), progress=progress).mesh
    return mesh


def coco17_pixels(rec: Reconstruction) -> dict:
    """The fitted body's COCO-17 keypoints projected to the photo's pixels, by name."""
    from humanfield.body.keypoints import COCO17_NAMES

    uv, z = rec.camera.to(dtype=torch.float32).project(rec.output.keypoints["coco17"].float())
    return {n: {"u": round(float(p[0]), 2), "v": round(float(p[1]), 2), "depth_m": round(float(d), 4)} for n, p, d in zip(COCO17_NAMES, uv[0], z[0])}


def write_outputs(rec: Reconstruction, out: pathlib.Path) -> list[str]:
    """Write the reconstruction's files into the directory ``out``; returns their names."""
    import json

    from humanfield.fields import MeshField
    from humanfield.io import body_mesh, save_image, save_json, save_mesh
    from humanfield.render.images import overlay, semantic_picture, shaded_picture, silhouette_picture, strip
    from humanfield.render.raster import render_mesh
    from humanfield.render.views import view_cameras

    out = pathlib.Path(out)
    params = rec.fit.params
    data = {"body": params.to_dict(), "camera": {**rec.camera.to_dict(), "focal_source": rec.focal_source}}
    save_json(data, out / "params.json")
    mesh = body_mesh(rec.output)
    save_mesh(mesh, out / "body.ply")
    # Rigged and skinned: Anny's skeleton in the fitted pose (glTF axes, Y up), for Blender,
    # game engines and `humanfield animate`.
    from humanfield.body import load_body_model
    from humanfield.io.gltf import write_rigged_body

    model = load_body_model(params.model)
    write_rigged_body(out / "body.glb", model, params)
    if rec.dressed_mesh is not None:
        save_mesh(rec.dressed_mesh, out / "dressed.ply")
        write_rigged_body(out / "dressed.glb", model, params, dressed=rec.dressed_mesh, body=False)
        rec.dressed_mlp.save(out / "residual.safetensors")
    if rec.detail is not None:
        save_mesh(rec.detail_mesh, out / "detailed.ply")
        rec.detail.save(out / "occupancy.npz")

    body = MeshField.from_body(rec.output)
    rcam = render_camera(rec.camera)
    out0 = rec.output
    res = rec.body_render if rec.body_render is not None else render_mesh(out0.vertices[0], out0.faces, rcam, semantics=out0.semantics, part=out0.part)
    small = _resize_rgb(rec.photo.rgb, rcam.width, rcam.height)
    save_image(overlay(small, shaded_picture(res), res.hit[0].numpy()), out / "overlay.png")
    save_image(semantic_picture(res), out / "semantic_map.png")
    save_image(silhouette_picture(rec.body_hit), out / "silhouette.png")
    if rec.dressed_hit is not None:
        save_image(silhouette_picture(rec.dressed_hit), out / "dressed_silhouette.png")

    # Front / side / back of the body, and of the dressed surface below it.
    views = []
    cams = view_cameras(body, [0.0, 90.0, 180.0], width=256, height=384, margin=0.08)
    dressed = None if rec.dressed_mesh is None else (rec.dressed_mesh.vertices.float(), rec.dressed_mesh.faces)
    detailed = None if rec.detail_mesh is None else (rec.detail_mesh.vertices.float(), rec.detail_mesh.faces)
    for mesh_vf, colour in (((out0.vertices[0], out0.faces), None), (dressed, (170, 190, 170)), (detailed, (190, 175, 150))):
        if mesh_vf is None:
            continue
        r = render_mesh(*mesh_vf, cams)
        row = [shaded_picture(r, i) if colour is None else shaded_picture(r, i, colour=colour) for i in range(3)]
        views.append(strip(row, gap=6))
    save_image(np.concatenate(views, axis=0) if len(views) > 1 else views[0], out / "views.png")

    save_json(coco17_pixels(rec), out / "keypoints_2d.json")
    rec.volume.save(out / "semantic_volume.npz")
    save_json(json.loads(json.dumps(rec.report, default=float)), out / "report.json")
    return sorted(p.name for p in out.iterdir())


def _resize_rgb(rgb: np.ndarray, width: int, height: int) -> np.ndarray:
    if rgb.shape[:2] == (height, width):
        return rgb
    from PIL import Image

    return np.asarray(Image.fromarray(rgb).resize((width, height), Image.LANCZOS))
