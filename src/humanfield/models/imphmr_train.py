"""Training data and the training loop of the ImpHMR regressor (:mod:`humanfield.models.imphmr`).

Data: the training-data engine's synthetic people (real CMU poses of the training subjects,
population shapes, half of them dressed, phone-like cameras with truncation) with the
detector-like landmarks (calibrated noise, dropouts, left-right swaps) and the person mask,
cropped as a photo is (:func:`~humanfield.models.imphmr.crop_box`). Each shard holds the crop's
mask (uint8), the landmarks in crop coordinates and their confidence, and the truth: the root
orientation in camera axes, the 23 regressed joints' rotations, the phenotypes, the true
landmarks in crop coordinates with their visibility, and the true 3D landmarks in camera axes
about the hips' midpoint. Validation shards come from the held-out subjects ("val").

Losses (the paper's weights as the start, see docs/imphmr.md): 2D landmarks through the
weak-perspective camera (300), 3D landmarks about the hips (300), rotation matrices of the root
and joints (60), phenotypes standardised by the population's spread (0.06), silhouette BCE (30);
and for an unseen view phi' drawn per example, the turned root, the pose, the shape and the
turned 3D landmarks with the same weights (``unseen``: their share).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import pathlib
import time
from typing import Callable

import torch

from humanfield.models.imphmr import (  # the network, its loader and BodyHead stand apart from training
    BodyHead,
    load_network,
    save_network,
    HIPS,
    POSE_JOINTS,
    ImpHMR,
    IK_STEPS,
    ImpHMRConfig,
    crop_box,
    crop_heatmaps,
    crop_inputs,
    lift_ik,
    mirror_landmarks,
    mirror_rotations,
    predict_params,
    MIRROR_JOINTS,
    MIRROR_LANDMARKS,
    split_params,
    to_crop,
    turn_orientation,
    yaw_matrix,
)

SHAPE_STD = 0.2  # phenotypes' spread over the population (0..1 scale), for the shape loss
TERMS = ("kp2d", "kp3d", "pose", "shape", "silhouette", "unseen", "lift")


@dataclasses.dataclass(frozen=True)
class ImpHMRTrainConfig:
    """Data and optimisation options (the shipped run records its own). ``unseen_ramp``: the
    unseen-view term's weight goes from 0 to ``unseen`` between these fractions of the run (on
    8 examples it slowed the seen view's fit twofold from the start)."""

    train_examples: int = 40_000
    val_examples: int = 1_000
    shard: int = 1024
    image: int = 128
    data_seed: int = 0
    val_seed: int = -1  # the validation shards' seed; -1: data_seed + 1
    batch: int = 32
    iterations: int = 12_000
    lr: float = 3e-4
    lr_final: float = 0.1
    lambda_2d: float = 300.0
    lambda_3d: float = 300.0
    lambda_pose: float = 60.0
    lambda_shape: float = 0.06
    lambda_silhouette: float = 30.0
    unseen: float = 0.5
    unseen_ramp: tuple[float, float] = (0.1, 0.3)
    mirror: float = 0.5  # share of each batch flipped left-right (exact, see mirror_examples)
    perturb: float = 0.03  # training poses' Gaussian joint noise, radians (the engine's)
    limb_mix: float = 0.0  # probability that each limb of a training pose is another frame's
    init: str = ""  # a network (save_network file) to start from instead of random weights
    lambda_lift: float = 300.0  # the lifting path's own 3D landmarks (models with keypoint_vector)
    lift_pretrain: int = 0  # steps of training the lifting path alone before the network (0: none)
    lift_batch: int = 256
    lift_lr: float = 1e-3
    view_dropout: float = 0.0  # share of examples whose feature maps the regressor does not see (it must use the lifted landmarks)
    world_dropout: float = 0.1  # share of training examples (world_input networks) shown without the detector's metric landmarks
    checkpoint_every: int = 500
    log_every: int = 50
    seed: int = 0
    # Renders through the real detector (generate_detected): train examples mixed in
    # ``detected_repeat`` times, and when given, the held-out set is the validation subjects'
    # renders through the detector (``detected_val``) instead of the simulated-noise one.
    detected_examples: int = 0
    detected_val: int = 1024
    detected_repeat: int = 1
    detected_image: int = 256

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class ImpHMRRun:
    model: ImpHMRConfig = ImpHMRConfig()
    train: ImpHMRTrainConfig = ImpHMRTrainConfig()

    def to_dict(self) -> dict:
        m, t = dataclasses.asdict(self.model), self.train.to_dict()
        m["channels"], t["unseen_ramp"] = list(m["channels"]), list(t["unseen_ramp"])
        return {"model": m, "train": t}

    @classmethod
    def from_dict(cls, d: dict) -> "ImpHMRRun":
        t = dict(d.get("train", {}))
        if "unseen_ramp" in t:
            t["unseen_ramp"] = tuple(t["unseen_ramp"])
        return cls(ImpHMRConfig.from_dict(d.get("model", {})), ImpHMRTrainConfig(**t))


# ---------------------------------------------------------------------- data
def examples_from_batch(model, batch: dict[str, torch.Tensor], landmarks, size: int) -> dict[str, torch.Tensor]:
    """Crop and truth tensors (see the module doc) from one engine batch (outputs mask and
    keypoints)."""
    from humanfield.body.params import BodyParams
    from humanfield.geometry.rotations import rotvec_to_rotmat

    mask, kp, conf = batch["mask"], batch["keypoints"], batch["keypoint_confidence"]
    box = crop_box(mask, kp, conf)
    x = crop_inputs(mask, kp, conf, box, size)
    R = batch["R"]
    orient = R @ rotvec_to_rotmat(batch["global_orient"])
    names = model.joint_names
    idx = [names.index(n) for n in POSE_JOINTS]
    pose = rotvec_to_rotmat(batch["body_pose"][:, idx])
    with torch.no_grad():
        p = BodyParams(batch["global_orient"], batch["body_pose"], batch["transl"], batch["shape"])
        lm = landmarks(model(p))  # world
    lm_c = lm @ R.transpose(1, 2) + batch["t"][:, None]
    lm_c = lm_c - lm_c[:, list(HIPS)].mean(1, keepdim=True)
    kt = to_crop(batch["keypoints_true"], box)
    vis = batch["keypoints_visible"] & (kt.abs() <= 1).all(-1)
    world = {"world": batch["keypoints_world"].float(), "world_ok": batch["keypoints_world_ok"]} if "keypoints_world" in batch else {}
    return {**world,
        "mask": (x[:, 0] * 255).round().to(torch.uint8),
        "keypoints": to_crop(kp, box).float(),
        "confidence": conf.float(),
        "orient": orient.float(),
        "pose": pose.float(),
        "shape": batch["shape"].float(),
        "kp2d": kt.float(),
        "visible": vis,
        "kp3d": lm_c.float(),
        "box": box,
    }


def detected_examples(model, batch: dict[str, torch.Tensor], landmarks, size: int, detector) -> dict[str, torch.Tensor] | None:
    """:func:`examples_from_batch` of an engine batch with outputs image, mask, keypoints, with
    the detector's own outputs in place of the simulated ones: each render goes through
    ``observe_photo`` (as a photo does) and its landmarks, confidences, metric (world)
    landmarks and person mask are the inputs; renders in which nobody is found are dropped
    (None when none is left). The truth is the engine's."""
    import numpy as np

    from humanfield.body.keypoints import BLAZEPOSE33_NAMES
    from humanfield.models.imphmr import Regressor
    from humanfield.observe.photo import NoPersonError, Photo, observe_photo

    keep, kps, confs, masks, obs_all = [], [], [], [], []
    for i in range(batch["image"].shape[0]):
        try:
            obs = observe_photo(Photo(batch["image"][i].numpy()), detector)
        except NoPersonError:
            continue
        order = [obs.names.index(n) for n in BLAZEPOSE33_NAMES]
        keep.append(i)
        kps.append(torch.as_tensor(np.asarray(obs.keypoints)[order], dtype=torch.float32))
        confs.append(torch.as_tensor(np.asarray(obs.confidence)[order], dtype=torch.float32))
        masks.append(torch.as_tensor(obs.mask > 0.5) if obs.mask is not None else batch["mask"][i].bool())
        obs_all.append(obs)
    if not keep:
        return None
    idx = torch.tensor(keep)
    sub = {k: v[idx] for k, v in batch.items() if isinstance(v, torch.Tensor) and v.shape[:1] == batch["image"].shape[:1]}
    sub.update(keypoints=torch.stack(kps), keypoint_confidence=torch.stack(confs), mask=torch.stack(masks))
    world, ok = Regressor.world(obs_all)
    sub["keypoints_world"], sub["keypoints_world_ok"] = world, ok
    return examples_from_batch(model, sub, landmarks, size)


def generate_detected(model, out_dir: str | pathlib.Path, split: str, count: int, seed: int, size: int, image: int = 256,
                      shard: int = 512, progress: Callable[[str, float], None] | None = None) -> list[pathlib.Path]:  # fmt: skip
    """Write (or reuse) shards of :func:`detected_examples`: ``count`` renders of ``split``'s
    subjects at ``image`` pixels (fewer examples where the detector finds nobody). They teach
    the network the detector's own errors, systematic ones included, which the calibrated
    noise of :func:`generate` draws independently per landmark."""
    from safetensors.torch import load_file, save_file

    from humanfield.body.regressor import default_landmarks
    from humanfield.data.engine import EngineConfig, TrainingDataEngine
    from humanfield.io import atomic_path
    from humanfield.observe.photo import MediapipeDetector

    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    landmarks = default_landmarks(model)
    bs = math.gcd(32, shard)  # engine batches tile the shards exactly
    eng = TrainingDataEngine(model, EngineConfig(width=image, height=image, outputs=("image", "mask", "keypoints"), batch_size=bs, split=split,
                                                 detector_noise="none"), seed=seed)  # fmt: skip
    det = None
    paths = []
    shards = math.ceil(count / shard)
    for s in range(shards):
        path = out / f"{split}-det-{seed}-{size}-{image}-j{len(POSE_JOINTS)}-w-{s:04d}.safetensors"
        paths.append(path)
        if path.is_file():
            try:
                load_file(str(path))
                continue
            except Exception:
                path.unlink()
        det = det or MediapipeDetector()
        n = min(shard, count - s * shard)
        parts, first = [], s * shard // bs
        for b in range(math.ceil(n / bs)):
            batch = eng.batch(first + b)
            left = n - b * bs
            if left < bs:
                batch = {k: (v[:left] if isinstance(v, torch.Tensor) and v.shape[:1] == (bs,) else v) for k, v in batch.items()}
            ex = detected_examples(model, batch, landmarks, size, det)
            if ex is not None:
                parts.append(ex)
        shard_t = {k: torch.cat([p[k] for p in parts]).contiguous() for k in parts[0]}
        with atomic_path(path) as tmp:
            save_file(shard_t, str(tmp), metadata={"split": split, "seed": str(seed), "size": str(size), "detector": det.name, "renders": str(n)})
        if progress:
            progress(f"{split} detected data", (s + 1) / shards)
    return paths


def generate(model, out_dir: str | pathlib.Path, cfg: ImpHMRTrainConfig, size: int, progress: Callable[[str, float], None] | None = None,
             splits: tuple[str, ...] = ("train", "val"), world: bool = False) -> dict[str, list[pathlib.Path]]:  # fmt: skip
    """Write (or reuse) the training and validation shards of ``splits``; returns their paths
    per split. ``world``: also the detector's metric landmarks (the engine's "world" output)."""
    from safetensors.torch import load_file, save_file

    from humanfield.body.regressor import default_landmarks
    from humanfield.data.engine import EngineConfig, TrainingDataEngine
    from humanfield.io import atomic_path

    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    landmarks = default_landmarks(model)
    paths: dict[str, list[pathlib.Path]] = {}
    val_seed = cfg.data_seed + 1 if cfg.val_seed < 0 else cfg.val_seed
    for split, count, seed in (("train", cfg.train_examples, cfg.data_seed), ("val", cfg.val_examples, val_seed)):
        if split not in splits:
            continue
        # Pose augmentation is for training only: the validation poses stay the subjects' own.
        aug = {"perturb": cfg.perturb, "limb_mix": cfg.limb_mix} if split == "train" else {}
        tag = "".join(f"-{k[0]}{v:g}" for k, v in aug.items() if v != EngineConfig.__dataclass_fields__[k].default) + ("-w" if world else "")
        outputs = ("mask", "keypoints") + (("world",) if world else ())
        eng = TrainingDataEngine(model, EngineConfig(width=cfg.image, height=cfg.image, outputs=outputs, batch_size=32, split=split, **aug), seed=seed)
        paths[split] = []
        shards = math.ceil(count / cfg.shard)
        for s in range(shards):
            path = out / f"{split}-{seed}-{size}-{cfg.image}-j{len(POSE_JOINTS)}{tag}-{s:04d}.safetensors"
            paths[split].append(path)
            if path.is_file():
                try:
                    load_file(str(path))
                    continue
                except Exception:  # a shard cut short by an interrupted run: make it again
                    path.unlink()
            n = min(cfg.shard, count - s * cfg.shard)
            parts, first = [], s * cfg.shard // 32
            for b in range(math.ceil(n / 32)):
                parts.append(examples_from_batch(model, eng.batch(first + b), landmarks, size))
            shard = {k: torch.cat([p[k] for p in parts])[:n].contiguous() for k in parts[0]}
            with atomic_path(path) as tmp:
                save_file(shard, str(tmp), metadata={"split": split, "seed": str(seed), "size": str(size)})
            if progress:
                progress(f"{split} data", (s + 1) / shards)
    return paths


def mirror_examples(b: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Stored examples of the left-right mirror image of each person (the crop flipped
    horizontally, x -> -x in camera axes): landmarks mirrored and their sides swapped, the root
    and joint rotations mirrored (:func:`~humanfield.models.imphmr.mirror_rotations`), the
    phenotypes kept. Exact for Anny's symmetric skeleton (tested through the body)."""
    L = MIRROR_LANDMARKS
    flip2 = torch.tensor([-1.0, 1.0])
    out = dict(b)
    out["mask"] = b["mask"].flip(-1)
    out["keypoints"] = b["keypoints"][:, L] * flip2
    out["confidence"] = b["confidence"][:, L]
    out["kp2d"] = b["kp2d"][:, L] * flip2
    out["visible"] = b["visible"][:, L]
    out["kp3d"] = mirror_landmarks(b["kp3d"])
    if "world" in b:
        out["world"] = mirror_landmarks(b["world"])
    out["orient"] = mirror_rotations(b["orient"])
    out["pose"] = mirror_rotations(b["pose"][:, MIRROR_JOINTS])
    return out


def mirror_some(b: dict[str, torch.Tensor], share: float, g: torch.Generator) -> dict[str, torch.Tensor]:
    """``b`` with a random ``share`` of its examples replaced by their mirror images."""
    if share <= 0:
        return b
    flip = torch.rand(b["mask"].shape[0], generator=g) < share
    if not flip.any():
        return b
    m = mirror_examples(b)
    return {k: torch.where(flip.view(-1, *([1] * (v.dim() - 1))), m[k], v) if k in m and v.dim() > 0 else v for k, v in b.items()}


def load(paths: list[pathlib.Path]) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    parts = [load_file(str(p)) for p in paths]
    return {k: torch.cat([p[k] for p in parts]) for k in parts[0]}


def inputs(data: dict[str, torch.Tensor], size: int, sigma: float = 1.5) -> torch.Tensor:
    """(B, 34, size, size) network inputs from stored crops (heatmaps drawn here)."""
    hm = crop_heatmaps(data["keypoints"], data["confidence"], size, sigma)
    return torch.cat([data["mask"].float()[:, None] / 255, hm], 1)


def loss_terms(net: ImpHMR, head: BodyHead, batch: dict[str, torch.Tensor], cfg: ImpHMRTrainConfig, g: torch.Generator) -> dict[str, torch.Tensor]:
    """The loss terms (unweighted means) of one batch."""
    size = net.cfg.input_size
    x = inputs(batch, size, net.cfg.heatmap_sigma)
    B = x.shape[0]
    phi = (torch.rand(B, generator=g) * 2 - 1) * math.pi
    keep = None
    if cfg.view_dropout > 0 and net.training:
        keep = (torch.rand(B, generator=g) >= cfg.view_dropout).to(x.dtype)
    out = net(x, [torch.zeros(B), phi], silhouette=True, keep=keep, **world_of(batch, cfg, g, net.training))
    seen, unseen = split_params(out["params"][0]), split_params(out["params"][1])
    lm, uv = head.landmarks(seen)
    vis = batch["visible"].float()
    terms = {
        "kp2d": (((uv - batch["kp2d"]) ** 2).sum(-1) * vis).sum() / vis.sum().clamp_min(1),
        "kp3d": ((lm - batch["kp3d"]) ** 2).sum(-1).mean(),
        "pose": ((seen["orient"] - batch["orient"]) ** 2).sum((1, 2)).mean() + ((seen["pose"] - batch["pose"]) ** 2).sum((2, 3)).mean(1).mean(),
        "shape": (((seen["shape"] - batch["shape"]) / SHAPE_STD) ** 2).sum(-1).mean(),
        "lift": ((out["lifted"] - batch["kp3d"]) ** 2).sum(-1).mean() if out["lifted"] is not None else torch.zeros(()),
    }
    sil = torch.nn.functional.adaptive_avg_pool2d(out["silhouette"], size)[:, 0]
    terms["silhouette"] = torch.nn.functional.binary_cross_entropy_with_logits(sil, batch["mask"].float() / 255)
    # The unseen view: the body turned by -phi, same pose and shape.
    R_turn = turn_orientation(batch["orient"], phi)
    lm_u, _ = head.landmarks(unseen)
    kp3d_u = batch["kp3d"] @ yaw_matrix(phi)  # R_y(phi)^T applied to row vectors
    terms["unseen"] = (
        cfg.lambda_pose * (((unseen["orient"] - R_turn) ** 2).sum((1, 2)).mean() + ((unseen["pose"] - batch["pose"]) ** 2).sum((2, 3)).mean(1).mean())
        + cfg.lambda_shape * (((unseen["shape"] - batch["shape"]) / SHAPE_STD) ** 2).sum(-1).mean()
        + cfg.lambda_3d * ((lm_u - kp3d_u) ** 2).sum(-1).mean()
    )
    return terms


def world_of(batch: dict[str, torch.Tensor], cfg: ImpHMRTrainConfig, g: torch.Generator, training: bool) -> dict[str, torch.Tensor]:
    """The network's world-landmark arguments of stored examples ({} without them); in training
    a ``cfg.world_dropout`` share of the examples is shown without them."""
    if "world" not in batch:
        return {}
    ok = batch["world_ok"].bool()
    if training and cfg.world_dropout > 0:
        ok = ok & (torch.rand(ok.shape[0], generator=g) >= cfg.world_dropout)
    return {"world": batch["world"], "world_ok": ok}


def unseen_weight(cfg: ImpHMRTrainConfig, step: int | None) -> float:
    """The unseen-view term's weight at ``step`` (None: the full weight)."""
    if step is None:
        return cfg.unseen
    a, b = (f * cfg.iterations for f in cfg.unseen_ramp)
    return cfg.unseen * min(1.0, max(0.0, (step - a) / max(b - a, 1e-9)))


def total(terms: dict[str, torch.Tensor], cfg: ImpHMRTrainConfig, step: int | None = None) -> torch.Tensor:
    return (
        cfg.lambda_2d * terms["kp2d"] + cfg.lambda_3d * terms["kp3d"] + cfg.lambda_pose * terms["pose"]
        + cfg.lambda_shape * terms["shape"] + cfg.lambda_silhouette * terms["silhouette"] + unseen_weight(cfg, step) * terms["unseen"]
        + cfg.lambda_lift * terms["lift"]
    )  # fmt: skip


def mean_params(data: dict[str, torch.Tensor]) -> torch.Tensor:
    """The IEF start: the training data's mean root orientation and pose (projected back to
    rotations), mean shape and mean camera (from the 2D-3D landmark fit of each example)."""
    from humanfield.models.imphmr import rotmat_to_6d

    def mean_rot(R):
        U, _, Vh = torch.linalg.svd(R.mean(0))
        M = U @ Vh
        if torch.det(M) < 0:
            U[:, -1] = -U[:, -1]
            M = U @ Vh
        return M

    orient = mean_rot(data["orient"])
    pose = torch.stack([mean_rot(data["pose"][:, j]) for j in range(data["pose"].shape[1])])
    # s, t from least squares of kp2d ~ s (X + t) over visible landmarks, per example.
    X, u, w = data["kp3d"][..., :2], data["kp2d"], data["visible"].float()[..., None]
    n = w.sum(1).clamp_min(1)
    mx, mu = (X * w).sum(1) / n, (u * w).sum(1) / n
    s = ((X - mx[:, None]) * (u - mu[:, None]) * w).sum((1, 2)) / (((X - mx[:, None]) ** 2) * w).sum((1, 2)).clamp_min(1e-9)
    t = mu / s[:, None].clamp_min(1e-3) - mx
    cam = torch.cat([s.median().reshape(1), t.median(0).values])
    shape = torch.logit(data["shape"].mean(0).clamp(1e-3, 1 - 1e-3))
    return torch.cat([rotmat_to_6d(orient), rotmat_to_6d(pose).reshape(-1), shape, cam]).float()


# ---------------------------------------------------------------------- checkpoints and the loop
def grown_network(start: ImpHMR, cfg, name: str = "init") -> ImpHMR:
    """``start`` as a network of configuration ``cfg``: the same network when the
    configurations agree; when ``cfg`` only adds the lifting path (``keypoint_vector``), a
    network that computes exactly what ``start`` does (the new inputs of the latent layer start
    at zero) with the lifting path freshly initialised."""
    a, b = dataclasses.asdict(start.cfg), dataclasses.asdict(cfg)
    if a == b:
        return start
    if start.cfg.keypoint_vector and not start.cfg.world_input and cfg.world_input:
        # The lifting path's first layer gains the world columns (zero: the same function).
        if {k for k in a if a[k] != b[k]} != {"world_input"}:
            raise ValueError(f"{name}: its network configuration differs from this run's model section")
        net = ImpHMR(cfg)
        state = start.state_dict()
        w = state.pop("encoder.kp.inp.0.weight")
        missing, unexpected = net.load_state_dict(state, strict=False)
        assert missing == ["encoder.kp.inp.0.weight"] and not unexpected, (missing, unexpected)
        with torch.no_grad():
            new = net.encoder.kp.inp[0].weight
            new.zero_()
            new[:, : w.shape[1]] = w
        return net
    grow = not start.cfg.keypoint_vector and cfg.keypoint_vector
    if not grow or {k for k in a if a[k] != b[k]} - {"keypoint_vector", "keypoint_width", "lifted_to_ief"}:
        raise ValueError(f"{name}: its network configuration differs from this run's model section")
    net = ImpHMR(cfg)
    state = start.state_dict()
    grown = {k: state.pop(k) for k in ("encoder.out.weight", "ief.0.weight")}  # new input columns at the end
    missing, unexpected = net.load_state_dict(state, strict=False)
    assert not unexpected and all(k.startswith("encoder.kp.") or k in grown for k in missing), (missing, unexpected)
    new = net.state_dict()
    with torch.no_grad():
        for k, w in grown.items():
            new[k].zero_()
            new[k][:, : w.shape[1]] = w
    return net


def pretrain_lifter(net: ImpHMR, data: dict[str, torch.Tensor], val: dict[str, torch.Tensor], cfg: ImpHMRTrainConfig,
                    on_log: Callable[[dict], None] | None = None) -> dict[str, float]:  # fmt: skip
    """Train the lifting path alone (``cfg.lift_pretrain`` Adam steps of ``cfg.lift_batch``,
    mirrored like the network's batches) on its 3D landmarks; returns its validation loss
    (m^2, summed over x, y, z) before and after."""
    from humanfield.models.imphmr import keypoint_features

    lifter = net.encoder.kp
    size, sigma = net.cfg.input_size, net.cfg.heatmap_sigma

    def kp_of(b):  # = heatmap_keypoints of the heatmaps the network sees (tested), without drawing them
        return keypoint_features(b["keypoints"], b["confidence"], size, sigma)

    def lift(b, g=None):
        w = world_of(b, cfg, g, g is not None)
        return lifter(kp_of(b), w.get("world"), w.get("world_ok"))[1]

    def val_loss() -> float:
        was = lifter.training
        lifter.eval()
        acc = 0.0
        with torch.no_grad():
            for s in range(0, val["mask"].shape[0], 256):
                b = {k: v[s : s + 256] for k, v in val.items()}
                acc += float(((lift(b) - b["kp3d"]) ** 2).sum(-1).mean(1).sum())
        lifter.train(was)
        return acc / val["mask"].shape[0]

    before = val_loss()
    opt = torch.optim.Adam(lifter.parameters(), lr=cfg.lift_lr)
    n = data["mask"].shape[0]
    lifter.train()
    for step in range(cfg.lift_pretrain):
        for group in opt.param_groups:  # cosine decay to 0
            group["lr"] = cfg.lift_lr * 0.5 * (1 + math.cos(math.pi * step / cfg.lift_pretrain))
        g = torch.Generator().manual_seed(cfg.seed * 7_000_003 + step)
        idx = torch.randint(n, (cfg.lift_batch,), generator=g)
        b = mirror_some({k: v[idx] for k, v in data.items()}, cfg.mirror, g)
        loss = ((lift(b, g) - b["kp3d"]) ** 2).sum(-1).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if on_log and ((step + 1) % 500 == 0 or step + 1 == cfg.lift_pretrain):
            last = step + 1 == cfg.lift_pretrain or (step + 1) % 5000 == 0  # the held-out curve
            on_log({"lift_step": step + 1, "lift": float(loss.detach()), **({"lift_val": val_loss()} if last else {})})
    return {"before": before, "after": val_loss()}


def evaluate_loss(net: ImpHMR, head: BodyHead, data: dict[str, torch.Tensor], cfg: ImpHMRTrainConfig, batch: int = 64) -> dict[str, float]:
    """Mean loss terms over ``data`` (eval mode, fixed unseen views)."""
    was = net.training
    net.eval()
    g = torch.Generator().manual_seed(12345)
    acc = {k: 0.0 for k in TERMS}
    n = data["mask"].shape[0]
    with torch.no_grad():
        for s in range(0, n, batch):
            b = {k: v[s : s + batch] for k, v in data.items()}
            t = loss_terms(net, head, b, cfg, g)
            for k in TERMS:
                acc[k] += float(t[k]) * b["mask"].shape[0]
    net.train(was)
    return {k: v / n for k, v in acc.items()}


def evaluate_regressor(net: ImpHMR, head: BodyHead, data: dict[str, torch.Tensor], batch: int = 64, esv_subjects: int = 0, esv_views: int = 360,
                       flip: bool = False, ik_steps: int = IK_STEPS) -> dict[str, float]:  # fmt: skip
    """The seen view's accuracy on ``data`` (validation shards: held-out subjects): 3D landmark
    errors in mm (PA-MPJPE over the 33 landmarks, and about the hips' midpoint), the root's
    angle error in degrees, the phenotypes' mean absolute error, the 2D error in crop units;
    with ``esv_subjects``, ESV over the phenotypes from ``esv_views`` rendered directions.
    ``flip``: the mirror-averaged prediction (:func:`~humanfield.models.imphmr.predict_params`).
    With the lifting path also its own landmarks' PA-MPJPE ("lifted_pa_mpjpe_mm") and the body
    after ``ik_steps`` of :func:`~humanfield.models.imphmr.lift_ik` ("ik_*", what
    :class:`~humanfield.models.imphmr.Regressor` returns)."""
    from humanfield.metrics import esv, pa_mpjpe

    net.eval()
    n = data["mask"].shape[0]
    rows = {"pa_mpjpe_mm": [], "mpjpe_hips_mm": [], "orient_deg": [], "shape_mae": [], "kp2d": []}
    per = []
    with torch.no_grad():
        for s in range(0, n, batch):
            b = {k: v[s : s + batch] for k, v in data.items()}
            x = inputs(b, net.cfg.input_size, net.cfg.heatmap_sigma)
            w = world_of(b, ImpHMRTrainConfig(), None, False)
            p = predict_params(net, x, flip, w.get("world"), w.get("world_ok"))
            lm, uv = head.landmarks(p)
            for i in range(lm.shape[0]):
                rows["pa_mpjpe_mm"].append(1000 * float(pa_mpjpe(lm[i].double(), b["kp3d"][i].double())))
            if "lifted" in p:  # the lifting path's own 3D landmarks (not a body), and the body solved onto them
                rows.setdefault("lifted_pa_mpjpe_mm", []).extend(1000 * float(pa_mpjpe(p["lifted"][i].double(), b["kp3d"][i].double())) for i in range(lm.shape[0]))
                if ik_steps:
                    lm_k, _ = head.landmarks(lift_ik(head, p, ik_steps))
                    rows.setdefault("ik_pa_mpjpe_mm", []).extend(1000 * float(pa_mpjpe(lm_k[i].double(), b["kp3d"][i].double())) for i in range(lm.shape[0]))
                    rows.setdefault("ik_mpjpe_hips_mm", []).extend((1000 * (lm_k - b["kp3d"]).norm(dim=-1).mean(1)).tolist())
            if net.cfg.lifted_to_ief:  # the body from the lifted landmarks alone (the feature map hidden)
                lm_h, _ = head.landmarks(split_params(net(x, keep=torch.zeros(x.shape[0]))["params"][0]))
                rows.setdefault("view_hidden_pa_mpjpe_mm", []).extend(1000 * float(pa_mpjpe(lm_h[i].double(), b["kp3d"][i].double())) for i in range(lm.shape[0]))
            rows["mpjpe_hips_mm"] += (1000 * (lm - b["kp3d"]).norm(dim=-1).mean(1)).tolist()
            cos = ((p["orient"] * b["orient"]).sum((1, 2)) - 1) / 2
            rows["orient_deg"] += torch.rad2deg(torch.arccos(cos.clamp(-1, 1))).tolist()
            rows["shape_mae"] += (p["shape"] - b["shape"]).abs().mean(1).tolist()
            per.append((p["shape"] - b["shape"]).abs())
            vis = b["visible"].float()
            rows["kp2d"] += ((uv - b["kp2d"]).norm(dim=-1) * vis).sum(1).div(vis.sum(1).clamp_min(1)).tolist()
    res = {k: float(torch.tensor(v).mean()) for k, v in rows.items()}
    res["median_pa_mpjpe_mm"] = float(torch.tensor(rows["pa_mpjpe_mm"]).median())
    res["shape_mae_by_phenotype"] = [round(float(v), 4) for v in torch.cat(per).mean(0)]
    # What always answering the data's mean phenotypes would give, for comparison.
    res["shape_mae_of_mean"] = float((data["shape"] - data["shape"].mean(0)).abs().mean())
    if esv_subjects:
        b = {k: v[:esv_subjects] for k, v in data.items()}
        x = inputs(b, net.cfg.input_size, net.cfg.heatmap_sigma)
        with torch.no_grad():
            w = world_of(b, ImpHMRTrainConfig(), None, False)
            z, _, lifted = net.encoder(x, w.get("world"), w.get("world_ok"))
            shapes = []
            for k in range(esv_views):
                phi = torch.full((x.shape[0],), 2 * math.pi * k / esv_views)
                shapes.append(split_params(net.view(z, lifted, phi)[1])["shape"])
        res["esv"] = float(esv(torch.stack(shapes, 1)))
    return res


def train(
    model,
    run: ImpHMRRun,
    out_dir: str | pathlib.Path,
    data_dir: str | pathlib.Path,
    iterations: int | None = None,
    max_seconds: float | None = None,
    on_log: Callable[[dict], None] | None = None,
    on_data: Callable[[str, float], None] | None = None,
) -> pathlib.Path:
    """Train (or resume) the regressor; returns the path of ``model.safetensors``.

    ``out_dir``: ``config.json`` (a resumed run must match), ``last.safetensors`` (resumable
    state), ``model.safetensors`` (the network, with its provenance), ``log.jsonl``. Runs with
    torchrun as data-parallel processes (gloo/nccl): each takes its share of every batch."""
    from humanfield.models.train import _average_gradients, _dist_setup, load_state, save_state

    cfg = run.train
    rank, world, dev = _dist_setup("cpu")
    if cfg.batch % world:
        raise ValueError(f"batch {cfg.batch} is not divisible by {world} processes")
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg_path = out / "config.json"
    if cfg_path.is_file():
        if json.loads(cfg_path.read_text()) != json.loads(json.dumps(run.to_dict())):
            raise ValueError(f"{cfg_path}: this run was started with another configuration; use a new --out")
    elif rank == 0:
        cfg_path.write_text(json.dumps(run.to_dict(), indent=2))
    t_data = time.perf_counter()
    paths = generate(model, data_dir, cfg, run.model.input_size, progress=on_data if rank == 0 else None, world=run.model.world_input)
    if cfg.detected_examples > 0:
        det_seed = cfg.data_seed + 1000
        det_train = generate_detected(model, data_dir, "train", cfg.detected_examples, det_seed, run.model.input_size, cfg.detected_image,
                                      progress=on_data if rank == 0 else None)  # fmt: skip
        paths["val"] = generate_detected(model, data_dir, "val", cfg.detected_val, det_seed + 1, run.model.input_size, cfg.detected_image,
                                         progress=on_data if rank == 0 else None)  # fmt: skip
        paths["train"] = paths["train"] + det_train * cfg.detected_repeat
    data_seconds = time.perf_counter() - t_data
    data, val = load(paths["train"]), load(paths["val"])
    n = data["mask"].shape[0]
    torch.manual_seed(cfg.seed)
    if cfg.init:  # fine-tune: the start network's weights (its IEF start included)
        net = grown_network(load_network(cfg.init)[0], run.model, cfg.init).train()
    else:
        net = ImpHMR(run.model)
        net.mean_params.copy_(mean_params(data))
    head = BodyHead(model)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    step = 0
    last = out / "last.safetensors"
    if last.is_file():
        step = load_state(last, net, opt)
    stop = min(iterations or cfg.iterations, cfg.iterations)
    t_lift = time.perf_counter()
    lift_steps = 0
    if step == 0 and cfg.lift_pretrain and net.encoder.kp is not None:
        # The same seed on every process: the pretrained path is the same everywhere.
        t_p = time.perf_counter()

        def lift_log(rec: dict) -> None:  # into log.jsonl too (the held-out curve), then the caller's
            with (out / "log.jsonl").open("a") as f:
                f.write(json.dumps({**rec, "seconds": round(time.perf_counter() - t_p, 1)}) + "\n")
            if on_log:
                on_log(rec)

        pretrain_lifter(net, data, val, cfg, on_log=lift_log if rank == 0 else None)
        lift_steps = cfg.lift_pretrain
    lift_seconds = time.perf_counter() - t_lift
    t0 = time.perf_counter()
    log = (out / "log.jsonl").open("a") if rank == 0 else None
    acc, acc_n = {k: 0.0 for k in TERMS}, 0
    net.train()
    try:
        while step < stop:
            lr = cfg.lr * (cfg.lr_final ** (step / cfg.iterations))
            for group in opt.param_groups:
                group["lr"] = lr
            g = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step)
            idx = torch.randint(n, (cfg.batch,), generator=g)[rank::world]
            batch = mirror_some({k: v[idx] for k, v in data.items()}, cfg.mirror, g)
            terms = loss_terms(net, head, batch, cfg, g)
            loss = total(terms, cfg, step)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if world > 1:
                _average_gradients(net, world)
            torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
            opt.step()
            step += 1
            for k in TERMS:
                acc[k] += float(terms[k].detach())
            acc_n += 1
            done = step >= stop or (max_seconds is not None and time.perf_counter() - t0 > max_seconds)
            if rank == 0 and (step % cfg.log_every == 0 or done):
                rec = {"step": step, "lr": lr, "seconds": time.perf_counter() - t0, **{k: acc[k] / acc_n for k in TERMS}}
                if step % (cfg.log_every * 10) == 0 or done:
                    rec["val"] = evaluate_loss(net, head, val, cfg)
                log.write(json.dumps(rec) + "\n")
                log.flush()
                if on_log:
                    on_log(rec)
                acc, acc_n = {k: 0.0 for k in TERMS}, 0
            if rank == 0 and (step % cfg.checkpoint_every == 0 or done):
                save_state(last, net, opt, step, run)
                meta = {"step": step, "run": json.dumps(run.to_dict()), "train_seconds": round(time.perf_counter() - t0, 1),
                        "data_seconds": round(data_seconds, 1), "train_subjects": "pose set 'train' split", "val_subjects": "pose set 'val' split",
                        "threads": torch.get_num_threads(), "world": world, "host_cpus": os.cpu_count()}  # fmt: skip
                save_network(out / "model.safetensors", net, meta)
            if done:
                break
    finally:
        if log:
            log.close()
    if rank == 0 and stop == 0:  # a run of the lifting path alone (iterations 0): the network is its start plus that path
        meta = {"step": 0, "run": json.dumps(run.to_dict()), "train_seconds": 0.0, "data_seconds": round(data_seconds, 1),
                "lift_seconds": round(lift_seconds, 3), "lift_steps": lift_steps, "train_subjects": "pose set 'train' split", "val_subjects": "pose set 'val' split",
                "threads": torch.get_num_threads(), "world": world, "host_cpus": os.cpu_count()}  # fmt: skip
        save_network(out / "model.safetensors", net, meta)
    return out / "model.safetensors"
