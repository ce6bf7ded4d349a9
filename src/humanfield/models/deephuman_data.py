"""Training examples for DeepHuman's vol2vol from the training-data engine (issue 7).

One example is a person of the engine (a real mocap pose on Anny, population shape, dressed or
not, a phone-like camera) seen through what a real photo's pipeline would give:

* **The body estimate** the pipeline would hand to vol2vol. ``body="perturbed"`` (default) is
  the true naked body with the errors of a single-view fit: noise on the driven joints'
  rotations and on the phenotypes, and a scale about the camera centre (which leaves the
  projection unchanged: single-view depth and size are one unknown). ``body="truth"`` is the
  true naked body. ``body="fitted"`` is the body that the photo pipeline itself
  (:func:`~humanfield.fit.photo.fit_photo`, the defaults of ``reconstruct``) fits to the
  render's evidence: the person mask, the engine's detector-like keypoints (the calibrated
  error, swap and miss statistics) and metric landmarks (the true ones with ``world_noise``
  metres of Gaussian error per axis; uncalibrated). Its errors are the ones a real photo's fit
  makes, at 5-13 s a fit on one core. The truth is then scaled about the camera centre to the fit's mean
  depth: single-view depth and size are one unknown, and the network can only learn the
  surface relative to the body it is given.
* **The grid**: camera-space, axis-aligned, cubic voxels around the *estimate*'s box grown by
  ``margin`` per side (room for clothes), as at inference where the truth is unknown.
* **The input volume**: the estimate's occupancy and nearest semantics code in that grid.
* **The column image**: the person mask (the true dressed silhouette) and the estimate's
  semantic map, rendered by the engine's camera and resampled at the grid's columns
  (:func:`columns_image`).
* **The truth**: the dressed person's occupancy in the same grid.

Stored compactly (occupancies bit-packed, the semantics recomputed when loaded from the
estimate's camera-space vertices at a stride of 2 voxels).
"""

from __future__ import annotations

import math
import pathlib
from typing import Callable

import numpy as np
import torch

from humanfield.geometry.camera import Camera
# The input geometry and the inference side live with the network's use, not its training data:
from humanfield.models.deephuman import SDF_CLAMP
from humanfield.models.deephuman_detail import DetailResult, Detailer, Vol2VolDataConfig, body_sdf, columns_image, grid_around, photo_colours  # noqa: F401


# ---------------------------------------------------------------------- pure functions
def pack(occ: torch.Tensor) -> np.ndarray:
    """(X, Y, Z) bool -> bit-packed uint8 (X Y Z / 8,)."""
    return np.packbits(occ.numpy().astype(bool).reshape(-1))


def unpack(bits: np.ndarray, shape: tuple[int, int, int]) -> torch.Tensor:
    n = int(np.prod(shape))
    return torch.from_numpy(np.unpackbits(bits)[:n].reshape(shape).astype(bool))


def sdf_int8(sdf: torch.Tensor) -> np.ndarray:
    """(X, Y, Z) signed distance (m, within +-SDF_CLAMP) -> int8 millimetres."""
    return (sdf * 1000).round().clamp(-127, 127).to(torch.int8).numpy()


def perturb_body(params, g: torch.Generator, joints: list[int], pose_noise: float, shape_noise: float):
    """``params`` (BodyParams, batch B) with the errors of a single-view fit: Gaussian
    rotation-vector noise on ``joints`` and on the root, phenotype noise (clamped)."""
    from humanfield.body import BodyParams

    B = params.body_pose.shape[0]
    pose = params.body_pose.clone()
    pose[:, joints] = pose[:, joints] + pose_noise * torch.randn(B, len(joints), 3, generator=g)
    orient = params.global_orient + 0.5 * pose_noise * torch.randn(B, 3, generator=g)
    shape = (params.shape + shape_noise * torch.randn(params.shape.shape, generator=g)).clamp(0, 1)
    return BodyParams(orient, pose, params.transl, shape)


def fit_cache_file(cache: str | pathlib.Path, model, engine, index: int, cfg: Vol2VolDataConfig) -> pathlib.Path:
    """Where :func:`fitted_bodies`' fits of engine batch ``index`` are kept: named by everything
    they depend on (the body model, the engine's split, seed, batch size, render size, dressed
    share and pose noise, the landmarks' error), so another configuration never reuses them."""
    e = engine.config
    return pathlib.Path(cache) / (f"fits-v1-{model.name}-{e.split}-s{engine.seed}-n{e.batch_size}-{e.width}x{e.height}"
                                  f"-d{e.dressed:g}-p{e.perturb:g}-w{cfg.world_noise:g}-{index:05d}.npz")  # fmt: skip


def _save_fits(path: pathlib.Path, est, rows: list, kept: list[int]) -> None:
    from humanfield.io import atomic_path

    arrays = {"kept": np.asarray(kept, dtype=np.int64)}
    if kept:
        arrays.update({k: getattr(est, k).numpy() for k in ("global_orient", "body_pose", "transl", "shape")})
        arrays["camera_R"] = np.stack([c.R[0].numpy() for c in rows])
        arrays["camera_t"] = np.stack([c.t[0].numpy() for c in rows])
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)


def _load_fits(path: pathlib.Path, model):
    from humanfield.body import BodyParams

    with np.load(path) as z:
        kept = [int(k) for k in z["kept"]]
        if not kept:
            return None, None, kept
        est = BodyParams(*(torch.from_numpy(z[k]).float() for k in ("global_orient", "body_pose", "transl", "shape")))
        R, t = torch.from_numpy(z["camera_R"]).float(), torch.from_numpy(z["camera_t"]).float()
    with torch.no_grad():
        v = model(est).vertices.float()
    return est, v @ R.transpose(1, 2) + t[:, None], kept


def fitted_bodies(model, batch: dict, cams: Camera, cfg: Vol2VolDataConfig, g: torch.Generator, cache: pathlib.Path | None = None):
    """The photo pipeline's fits of an engine batch's people (``body="fitted"``): BodyParams
    (batch B, each in its fit's camera frame: the camera at the origin looking along +Y,
    levelled) and their camera-space vertices (B, V, 3).

    Each fit sees what a real photo yields: the person mask, the detector-like keypoints and
    their confidences, and metric landmarks (hip-centred, camera axes) with ``world_noise``.
    The camera has the engine's intrinsics. A person the "detector" missed (fewer than 8
    keypoints of confidence >= 0.3; the engine's person misses zero them all) is not fitted:
    a real photo's pipeline stops there (no person). Returns the fits of the others and
    ``kept``, their indices in the batch. ``cache``: a file (:func:`fit_cache_file`) that holds
    the fits (their parameters and cameras, a few kB) if it exists, and gets them otherwise: a
    fit costs 5-13 s of one core, and kept fits let a campaign rebuild its examples at any
    resolution, on any machine."""
    if cache is not None and pathlib.Path(cache).is_file():
        return _load_fits(pathlib.Path(cache), model)
    from humanfield.body import BodyParams
    from humanfield.body.keypoints import BLAZEPOSE33_NAMES
    from humanfield.body.regressor import default_landmarks
    from humanfield.fit.photo import PhotoFitConfig, fit_photo
    from humanfield.observe.photo import Observation2D

    lm_fn = default_landmarks(model)
    params = BodyParams(batch["global_orient"], batch["body_pose"], batch["transl"], batch["shape"])
    with torch.no_grad():
        lm_c = cams.world_to_camera(lm_fn(model(params)).float())  # (B, 33, 3)
    hips = [BLAZEPOSE33_NAMES.index("left_hip"), BLAZEPOSE33_NAMES.index("right_hip")]
    world = lm_c - lm_c[:, hips].mean(1, keepdim=True)
    world = world + cfg.world_noise * torch.randn(world.shape, generator=g)
    W, H = cfg.width, cfg.height
    fit_cfg = PhotoFitConfig(hands=None)  # the fingers stay at rest (no hand crops at this size)
    rows, verts, cams_fit = [], [], []
    kept = [b for b in range(len(batch["dressed"])) if int((batch["keypoint_confidence"][b] >= 0.3).sum()) >= 8]
    for b in kept:
        mask = batch["mask"][b].numpy().astype(np.float32)
        ys, xs = np.nonzero(mask)
        box = (float(xs.min()), float(ys.min()), float(xs.max()), float(ys.max())) if len(xs) else (0.0, 0.0, W - 1.0, H - 1.0)
        obs = Observation2D(batch["keypoints"][b].numpy(), batch["keypoint_confidence"][b].numpy(), list(BLAZEPOSE33_NAMES), mask,
                            world[b].numpy(), box, [box], 0, (W, H), "engine")  # fmt: skip
        cam = Camera.photo(W, H, float(cams.fx[b]))
        fit = fit_photo(model, obs, cam, fit_cfg, landmarks=lm_fn)
        with torch.no_grad():
            verts.append(fit.camera.world_to_camera(model(fit.params).vertices.float())[0])
        rows.append(fit.params)
        cams_fit.append(fit.camera.to(dtype=torch.float32))
    est = None
    if kept:
        est = BodyParams(*(torch.cat([getattr(p, k).float() for p in rows]) for k in ("global_orient", "body_pose", "transl", "shape")))
    if cache is not None:
        _save_fits(pathlib.Path(cache), est, cams_fit, kept)
    if not kept:
        return None, None, kept
    return est, torch.stack(verts), kept


# ---------------------------------------------------------------------- examples
def examples_from_engine(model, engine, index: int, cfg: Vol2VolDataConfig, extras: bool = False, fine: bool = False,
                         fit_cache: str | pathlib.Path | None = None) -> list[dict]:  # fmt: skip
    """The examples (see the module doc) of engine batch ``index``: dicts of numpy arrays.
    ``extras`` adds, for benchmarks, "camera" (Camera), "mask" (H, W), with ``cfg.rgb`` "photo"
    (H, W, 3) uint8 (the engine's garment-shaded render), "estimate" (V, 3) and
    "truth_vertices" (V, 3) in the world (``fitted``: scaled to the fit's depth, as the truth's
    occupancy), and "estimate_params" (BodyParams). ``fine`` adds,
    for the normal refinement, "fine_image" (uint8 (4, 2Y, 2X): the column image at twice the
    columns) and "normals" (int8 (3, 2Y, 2X), x 127: the true dressed surface's camera-space
    normals there; the engine needs the "normals" output)."""
    from humanfield.body import BodyParams
    from humanfield.models.imphmr import POSE_JOINTS
    from humanfield.render.raster import parity_occupancy, rasterize

    batch = engine.batch(index)
    g = torch.Generator().manual_seed(1_000_003 * engine.seed + index)
    params = BodyParams(batch["global_orient"], batch["body_pose"], batch["transl"], batch["shape"])
    B = params.body_pose.shape[0]
    cams = _cameras(batch, cfg)
    faces = model.faces
    dressed = batch["dressed"]
    dressed_v = batch["vertices"]  # the engine's person, dressed where dressed
    true_c = cams.world_to_camera(dressed_v.float())
    people = list(range(B))
    if cfg.body == "fitted":
        cache = None if fit_cache is None else fit_cache_file(fit_cache, model, engine, index, cfg)
        est, est_c, people = fitted_bodies(model, batch, cams, cfg, g, cache)
        if not people:
            return []
        # Back to batch rows (the missed people's, their true surface, are never read).
        full = true_c.clone()
        full[people] = est_c
        est_c = full
        # The truth at the fit's depth (scaled about the camera centre: the same projection).
        s = torch.ones(B)
        s[people] = est_c[people, :, 2].mean(1) / true_c[people, :, 2].mean(1)
        true_c = true_c * s[:, None, None]
    else:
        with torch.no_grad():
            if cfg.body == "perturbed":
                joints = [model.joint_names.index(n) for n in POSE_JOINTS]
                est = perturb_body(params, g, joints, cfg.pose_noise, cfg.shape_noise)
                est_v = model(est).vertices
            else:
                est_v = model(params).vertices
        est_c = cams.world_to_camera(est_v.float())
        if cfg.body == "perturbed":  # the scale about the camera centre: same projection, other depth
            s = torch.exp(cfg.scale_noise * torch.randn(B, generator=g))
            est_c = est_c * s[:, None, None]
    # Renders: the person's mask and the estimate's semantic map, in the engine's camera.
    est_w = (est_c - cams.t[:, None]) @ cams.R  # back to the world (after the scale)
    ras = rasterize(est_w, faces, cams, attributes=True)
    sem_map = ras.interpolate(model.semantics.float(), faces)  # (B, H, W, 3)
    mask = batch["mask"].float()
    out = []
    for b in people:
        origin, voxel = grid_around(est_c[b], cfg.volume_shape, cfg.margin)
        body_occ = parity_occupancy((est_c[b] - origin) / voxel, faces, cfg.volume_shape)
        sdf = body_sdf(est_c[b], faces, body_occ, origin, voxel, SDF_CLAMP)
        true_occ = parity_occupancy((true_c[b] - origin) / voxel, faces, cfg.volume_shape)
        img = torch.cat([mask[b][None], sem_map[b].permute(2, 0, 1)], 0)
        depth = float(est_c[b, :, 2].mean())
        col = columns_image(img, cams[b], origin, voxel, cfg.volume_shape, depth)
        if cfg.rgb:
            colours = photo_colours(batch["image"][b], mask[b])
            rgb = columns_image(colours, cams[b], origin, voxel, cfg.volume_shape, depth)
        out.append({
            "body": pack(body_occ), "truth": pack(true_occ), "vertices": est_c[b].half().numpy(),
            "image": (col.clamp(0, 1) * 255).round().to(torch.uint8).numpy(), "origin": origin.numpy(),
            "voxel": np.float32(voxel), "dressed": bool(dressed[b]), "sdf": sdf_int8(sdf),
        })  # fmt: skip
        if cfg.rgb:
            out[-1]["rgb"] = (rgb.clamp(0, 1) * 255).round().to(torch.uint8).numpy()
        if fine:
            fimg = columns_image(img, cams[b], origin, voxel, cfg.volume_shape, depth, scale=2)
            nmap = columns_image(batch["normals"][b].permute(2, 0, 1).float(), cams[b], origin, voxel, cfg.volume_shape, depth, scale=2)
            nmap = torch.nn.functional.normalize(nmap, dim=0)  # bilinear blends of unit vectors
            out[-1].update({"fine_image": (fimg.clamp(0, 1) * 255).round().to(torch.uint8).numpy(),
                            "normals": (nmap * 127).round().to(torch.int8).numpy()})  # fmt: skip
            if cfg.rgb:
                frgb = columns_image(colours, cams[b], origin, voxel, cfg.volume_shape, depth, scale=2)
                out[-1]["fine_rgb"] = (frgb.clamp(0, 1) * 255).round().to(torch.uint8).numpy()
        if extras:
            ep = params if cfg.body == "truth" else est  # (fitted: in the fit's own camera frame)
            j = people.index(b) if cfg.body == "fitted" else b
            # (fitted: the truth at the fit's depth, as its occupancy was made)
            tv = (true_c[b] - cams.t[b]) @ cams.R[b]
            if cfg.rgb:
                out[-1]["photo"] = batch["image"][b].numpy()
            out[-1].update({"camera": cams[b], "mask": mask[b].numpy(), "estimate": est_w[b], "truth_vertices": tv,
                            "estimate_params": BodyParams(ep.global_orient[j : j + 1], ep.body_pose[j : j + 1], ep.transl[j : j + 1], ep.shape[j : j + 1])})  # fmt: skip
    return out


def _cameras(batch: dict, cfg: Vol2VolDataConfig) -> Camera:
    K = batch["K"]
    return Camera(K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], batch["R"], batch["t"], cfg.width, cfg.height)


def network_inputs(example: dict, shape: tuple[int, int, int], faces: torch.Tensor, semantics: torch.Tensor,
                   sdf: bool = False, rgb: bool = False) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:  # fmt: skip
    """A stored example -> (volume (4, Z, Y, X), column image (4, Y, X), truth (Z, Y, X) bool).
    ``sdf``: the volume gets a fifth channel, the body's signed distance / SDF_CLAMP (in
    [-1, 1]; a residual vol2vol's input, see :class:`~humanfield.models.deephuman.DeepHumanConfig`).
    ``rgb``: the column image gets the photo's colours as channels 4-6 (:func:`photo_colours`;
    examples made with ``Vol2VolDataConfig(rgb=True)``)."""
    from humanfield.data.engine import volume_semantics
    from humanfield.models.deephuman import volume_tensor

    occ = unpack(example["body"], shape)
    v = torch.from_numpy(np.asarray(example["vertices"], dtype=np.float32))
    origin = torch.from_numpy(np.asarray(example["origin"], dtype=np.float32))
    sem = volume_semantics(occ, v, faces, semantics, origin, float(example["voxel"]), 2)
    vol = volume_tensor(occ, sem)
    if sdf:
        if "sdf" not in example:
            raise ValueError("this example has no body signed distance (made before issue 36); remake the examples")
        d = torch.from_numpy(np.asarray(example["sdf"])).float() / (1000 * SDF_CLAMP)
        vol = torch.cat([vol, d.permute(2, 1, 0)[None]], 0)
    truth = unpack(example["truth"], shape).permute(2, 1, 0)
    img = torch.from_numpy(np.asarray(example["image"])).float() / 255.0
    if rgb:
        if "rgb" not in example:
            raise ValueError("this example has no photo colours; make the examples with Vol2VolDataConfig(rgb=True)")
        img = torch.cat([img, torch.from_numpy(np.asarray(example["rgb"])).float() / 255.0], 0)
    return vol, img, truth


def refiner_inputs(example: dict, rgb: bool = False) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A stored ``fine`` example -> (fine column image (4, 2Y, 2X) in [0, 1], true normals
    (3, 2Y, 2X) unit or zero, the pixels where they are defined (2Y, 2X) bool: inside the
    person's mask). ``rgb``: the image gets the photo's colours as channels 4-6."""
    img = torch.from_numpy(np.asarray(example["fine_image"])).float() / 255.0
    if rgb:
        if "fine_rgb" not in example:
            raise ValueError("this example has no photo colours; make the examples with Vol2VolDataConfig(rgb=True)")
        img = torch.cat([img, torch.from_numpy(np.asarray(example["fine_rgb"])).float() / 255.0], 0)
    n = torch.nn.functional.normalize(torch.from_numpy(np.asarray(example["normals"])).float(), dim=0)
    return img, n, (img[0] >= 0.5) & (n.norm(dim=0) > 0.5)


def make_examples(model, out_dir: str | pathlib.Path, count: int, split: str, seed: int, cfg: Vol2VolDataConfig = Vol2VolDataConfig(),
                  shard: int = 64, progress: Callable[[str, float], None] | None = None, fine: bool = False,
                  workers: int = 1, fit_cache: str | pathlib.Path | None = None) -> list[pathlib.Path]:  # fmt: skip
    """Write (or reuse) ``count`` examples of ``split``'s subjects in shards (.npz); returns
    their paths. Resumable: finished shards are kept. ``fine``: with the normal refinement's
    fine column image and true normals (:func:`examples_from_engine`). ``workers`` > 1 writes
    the missing shards in that many processes (one torch thread each; the same files as one
    process writes: a shard's examples depend on its index only). ``fit_cache``: a folder that
    keeps the photo pipeline's fits (``body="fitted"``; :func:`fit_cache_file`), reused when
    there."""
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    X, Y, Z = cfg.volume_shape
    # The noise levels name the shards too: a run with other errors must not reuse these.
    noise = {"perturbed": f"-p{cfg.pose_noise:g}-s{cfg.shape_noise:g}-k{cfg.scale_noise:g}", "fitted": f"-w{cfg.world_noise:g}"}.get(cfg.body, "")
    tag = (f"v2-{split}-{seed}-{X}x{Y}x{Z}-{cfg.body}{noise}-d{cfg.dressed:g}-m{cfg.margin:g}{'-fine' if fine else ''}{'-rgb' if cfg.rgb else ''}"
           f"{'' if shard == 64 else f'-n{shard}'}")  # fmt: skip
    shards = math.ceil(count / shard)
    paths = [out / f"{tag}-{s:04d}.npz" for s in range(shards)]
    todo = [s for s, p in enumerate(paths) if not _complete(p)]
    jobs = [(s, paths[s], min(shard, count - s * shard), s * shard // cfg.batch) for s in todo]
    done = shards - len(todo)
    if progress and todo:
        progress(f"{split} data", done / shards)
    if workers > 1 and len(jobs) > 1:
        import concurrent.futures
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")  # warp and torch threads do not survive fork
        with concurrent.futures.ProcessPoolExecutor(min(workers, len(jobs)), mp_context=ctx, initializer=_worker_init,
                                                    initargs=(model.name, split, seed, cfg, fine, fit_cache)) as pool:  # fmt: skip
            for f in concurrent.futures.as_completed([pool.submit(_worker_shard, job) for job in jobs]):
                f.result()
                done += 1
                if progress:
                    progress(f"{split} data", done / shards)
        return paths
    eng = _engine(model, split, seed, cfg, fine)
    for job in jobs:
        _write_shard(model, eng, cfg, fine, *job, fit_cache=fit_cache)
        done += 1
        if progress:
            progress(f"{split} data", done / shards)
    return paths


def _complete(path: pathlib.Path) -> bool:
    if not path.is_file():
        return False
    try:
        with np.load(path) as z:
            z["body"]
        return True
    except Exception:  # cut short by an interrupted run
        path.unlink()
        return False


def _engine(model, split: str, seed: int, cfg: Vol2VolDataConfig, fine: bool):
    from humanfield.data.engine import EngineConfig, TrainingDataEngine

    outputs = ("mask", "vertices") + (("normals",) if fine else ()) + (("keypoints",) if cfg.body == "fitted" else ()) + (("image",) if cfg.rgb else ())
    return TrainingDataEngine(model, EngineConfig(width=cfg.width, height=cfg.height, outputs=outputs, batch_size=cfg.batch, split=split,
                                                  dressed=cfg.dressed, perturb=0.0 if split != "train" else 0.03,
                                                  shading="garments" if cfg.rgb else "person"), seed=seed)  # fmt: skip


def _write_shard(model, eng, cfg: Vol2VolDataConfig, fine: bool, s: int, path: pathlib.Path, n: int, first: int, fit_cache=None) -> None:
    from humanfield.io import atomic_path

    rows: list[dict] = []
    k = 0
    while len(rows) < n:
        rows += examples_from_engine(model, eng, first + k, cfg, fine=fine, fit_cache=fit_cache)
        k += 1
    rows = rows[:n]
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **{key: np.stack([r[key] for r in rows]) for key in rows[0]})


_WORKER: dict = {}


def _worker_init(model_name: str, split: str, seed: int, cfg: Vol2VolDataConfig, fine: bool, fit_cache=None) -> None:
    import warnings

    warnings.filterwarnings("ignore")
    torch.set_num_threads(1)
    from humanfield.body import load_body_model

    model = load_body_model(model_name)
    _WORKER.update(model=model, engine=_engine(model, split, seed, cfg, fine), cfg=cfg, fine=fine, fit_cache=fit_cache)


def _worker_shard(job: tuple) -> None:
    w = _WORKER
    _write_shard(w["model"], w["engine"], w["cfg"], w["fine"], *job, fit_cache=w["fit_cache"])


def load_examples(paths: list[pathlib.Path]) -> list[dict]:
    """Stored shards -> a list of example dicts."""
    out = []
    for p in paths:
        with np.load(p) as z:
            cols = {k: z[k] for k in z.files}
        n = len(cols["body"])
        out += [{k: v[i] for k, v in cols.items()} for i in range(n)]
    return out
