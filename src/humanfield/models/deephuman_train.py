"""Training and evaluation of DeepHuman's vol2vol (:mod:`humanfield.models.deephuman`) on the
examples of :mod:`humanfield.models.deephuman_data`.

The first stage of the seed's schedule: H alone, with the weighted occupancy loss (gamma) and
the front and side silhouette losses (lambda_FS, lambda_SS). Adam; resumable (``last.safetensors``
holds the network, Adam's state and the step); data-parallel under torchrun (each process takes
its share of every batch, gradients averaged), as for imGHUM and ImpHMR.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import time
from typing import Callable

import torch
from torch import nn

from humanfield.models.deephuman import (  # the network and its loader stand apart from training
    DeepHuman,
    DeepHumanConfig,
    coarse_and_refined,
    load_network,
    normal_loss,
    save_network,
    silhouette_losses,
    weighted_bce,
)
from humanfield.models.deephuman_data import Vol2VolDataConfig, load_examples, make_examples, network_inputs


@dataclasses.dataclass(frozen=True)
class Vol2VolTrainConfig:
    """Attributes: train/val example counts and seeds (validation: the held-out "test" mocap
    subjects), steps, batch, Adam's learning rate (the paper's 2e-4) and ``lr_final`` (None:
    constant; else a cosine decay to it at ``steps``), the loss weights (gamma, lambda_FS,
    lambda_SS), the model seed, and how often to log and save.

    ``init``: a vol2vol checkpoint whose network this run starts from (a fine-tune; its
    optimiser state is not kept). ``mix_examples`` > 0: that many training examples of the
    run's ``mix`` data (e.g. the perturbed bodies a first run was trained on) drawn for a
    ``mix_share`` of each batch's examples, so a fine-tune on a few costly examples keeps what
    the many cheap ones taught. ``fit_cache``: the folder of the photo pipeline's kept fits
    (``body="fitted"``; e.g. a campaign's committed ones, made by scripts/deephuman_fits.py).
    ``mirror``: the share of training examples seen mirrored left to right (:func:`mirror_inputs`).
    ``mask_jitter``: the share of training examples whose column mask is grown or shrunk by one
    column (:func:`jitter_mask`; the detector's mask is off by about 2 % of the person's height,
    ``benchmarks/run.py --only deephuman-mask-error``). ``val_every`` > 0: the held-out IoU
    every that many steps, in the log (the campaign's curve)."""

    train_examples: int = 2048
    val_examples: int = 64
    data_seed: int = 0
    val_seed: int = 1
    steps: int = 20000
    batch: int = 2
    lr: float = 2e-4
    lr_final: float | None = None
    gamma: float = 0.7
    w_front: float = 0.1
    w_side: float = 0.1
    seed: int = 0
    log_every: int = 50
    save_every: int = 500
    init: str | None = None
    mix_examples: int = 0
    mix_seed: int = 0
    mix_share: float = 0.5
    fit_cache: str | None = None
    mirror: float = 0.0
    mask_jitter: float = 0.0
    val_every: int = 0


@dataclasses.dataclass(frozen=True)
class Vol2VolRun:
    model: DeepHumanConfig = DeepHumanConfig()
    data: Vol2VolDataConfig = Vol2VolDataConfig()
    train: Vol2VolTrainConfig = Vol2VolTrainConfig()
    mix: Vol2VolDataConfig | None = None  # the data of ``train.mix_examples`` (same volume shape)

    def to_dict(self) -> dict:
        return json.loads(json.dumps(dataclasses.asdict(self)))

    @classmethod
    def from_dict(cls, d: dict) -> "Vol2VolRun":
        def tup(x):
            return tuple(x) if isinstance(x, list) else x

        m = {k: tup(v) for k, v in d.get("model", {}).items()}
        dd = {k: tup(v) for k, v in d.get("data", {}).items()}
        mix = d.get("mix")
        mix = None if mix is None else Vol2VolDataConfig(**{k: tup(v) for k, v in mix.items()})
        return cls(DeepHumanConfig(**m), Vol2VolDataConfig(**dd), Vol2VolTrainConfig(**d.get("train", {})), mix)


def loss_terms(net: DeepHuman, vol: torch.Tensor, img: torch.Tensor, truth: torch.Tensor, cfg: Vol2VolTrainConfig) -> dict[str, torch.Tensor]:
    logits = net.vol2vol(vol, img)[:, 0]
    front, side = silhouette_losses(logits, truth)
    terms = {"occupancy": weighted_bce(logits, truth, cfg.gamma), "front": front, "side": side}
    terms["total"] = terms["occupancy"] + cfg.w_front * front + cfg.w_side * side
    return terms


class _Inputs:
    """Examples -> network tensors, the semantic volumes computed once and kept (uint8; the
    body's signed distance, with ``sdf``, as int8 / 127)."""

    def __init__(self, examples: list[dict], shape, faces, semantics, sdf: bool = False, rgb: bool = False) -> None:
        self.rows = []
        for e in examples:
            vol, img, truth = network_inputs(e, shape, faces, semantics, sdf=sdf, rgb=rgb)
            d = (vol[4:] * 127).round().to(torch.int8)
            self.rows.append(((vol[:4] * 255).round().to(torch.uint8), d, (img * 255).round().to(torch.uint8), truth))

    def __len__(self) -> int:
        return len(self.rows)

    def batch(self, idx) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        vs, ds, ims, ts = zip(*(self.rows[int(i)] for i in idx))
        vol = torch.cat([torch.stack(vs).float() / 255.0, torch.stack(ds).float() / 127.0], 1)
        return vol, torch.stack(ims).float() / 255.0, torch.stack(ts)


def mirror_inputs(vol: torch.Tensor, img: torch.Tensor, truth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """An example mirrored left to right: the volume (B, C, Z, Y, X), column image (B, 4, Y, X)
    and truth (B, Z, Y, X) flipped along X, and the semantic codes' lateral component (volume
    channel 1, image channel 1; 0.5 on the body's midline) reflected, 1 - x where the body is
    (the codes are zero elsewhere). The mirrored person is another plausible person seen the
    same way (a perspective camera's columns are near enough symmetric about the box)."""
    vol, img, truth = vol.flip(-1), img.flip(-1), truth.flip(-1)
    vol = vol.clone()
    vol[:, 1] = torch.where(vol[:, 0] > 0.5, 1.0 - vol[:, 1], vol[:, 1])
    img = img.clone()
    on = img[:, 1:4].sum(1) > 0
    img[:, 1] = torch.where(on, 1.0 - img[:, 1], img[:, 1])
    return vol, img, truth


def jitter_mask(img: torch.Tensor, grow: torch.Tensor) -> torch.Tensor:
    """Column images (B, C, Y, X) with the mask channel (0) grown (``grow`` True) or shrunk by
    one column (a 3 x 3 max or min filter): a detector's mask error at training time."""
    m = img[:, :1]
    up = nn.functional.max_pool2d(m, 3, 1, 1)
    down = -nn.functional.max_pool2d(-m, 3, 1, 1)
    out = img.clone()
    out[:, :1] = torch.where(grow.view(-1, 1, 1, 1), up, down)
    return out


def init_state(start: DeepHuman, net: DeepHuman) -> dict[str, torch.Tensor]:
    """``start``'s vol2vol weights for ``net``'s vol2vol: the same network configuration, or one
    whose column image has more channels after the same first ones (e.g. the photo's colours
    added): the image encoder's first convolution then gets zero weights for the new channels,
    so ``net`` starts as exactly ``start`` (it ignores them until trained)."""
    a, b = dataclasses.asdict(start.cfg), dataclasses.asdict(net.cfg)
    grown = b["image_channels"] > a["image_channels"]
    for k in ("image_channels", "refiner_channels"):
        a.pop(k), b.pop(k)
    if a != b or not (grown or start.cfg.image_channels == net.cfg.image_channels):
        raise ValueError("init: its network configuration differs from this run's model (beyond added image channels)")
    state = dict(start.vol2vol.state_dict())
    key = "image.convs.0.weight"
    if grown and key in state:
        w = net.vol2vol.state_dict()[key].clone().zero_()
        w[:, : state[key].shape[1]] = state[key]
        state[key] = w
    return state


def learning_rate(cfg: Vol2VolTrainConfig, step: int) -> float:
    """Adam's learning rate at ``step``: constant, or cosine from ``lr`` to ``lr_final``."""
    if cfg.lr_final is None:
        return cfg.lr
    t = min(step / max(cfg.steps, 1), 1.0)
    return cfg.lr_final + 0.5 * (cfg.lr - cfg.lr_final) * (1.0 + math.cos(math.pi * t))


THRESHOLDS = (0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5)


@torch.no_grad()
def evaluate(net: DeepHuman, inputs: _Inputs, max_shift: int | None = None, thresholds=THRESHOLDS) -> dict:
    """Mean IoU with z-shift (:func:`~humanfield.metrics.iou_zshift`) over ``inputs`` of vol2vol's
    occupancy (probability >= each of ``thresholds``) and of the body estimate's (the floor),
    against the truth. "threshold" is the best of them and "iou_zshift" its IoU; "iou_zshift_0.5"
    the plain 0.5 level; "body_kept" the share of the body's voxels occupied at the chosen
    level. (The weighted loss and the data's pose noise leave thin parts below 0.5: the level
    is chosen on these held-out subjects, not on the benchmark's.)"""
    from humanfield.metrics import iou_zshift

    net.eval()
    ious: dict[float, list[float]] = {t: [] for t in thresholds}
    floor, kept = [], []
    for i in range(len(inputs)):
        vol, img, truth = inputs.batch([i])
        p = torch.sigmoid(net.vol2vol(vol, img)[0, 0]).permute(2, 1, 0)
        t = truth[0].permute(2, 1, 0)
        for th in thresholds:
            ious[th].append(float(iou_zshift(p >= th, t, max_shift)[0]))
        body = (vol[0, 0] > 0.5).permute(2, 1, 0)
        floor.append(float(iou_zshift(body, t, max_shift)[0]))
        kept.append({th: float(((p >= th) & body).sum() / body.sum().clamp_min(1)) for th in thresholds})
    mean = {th: sum(v) / len(v) for th, v in ious.items()}
    best = max(mean, key=mean.get)
    return {"iou_zshift": mean[best], "threshold": best, "iou_zshift_0.5": mean.get(0.5), "iou_by_threshold": {str(k): v for k, v in mean.items()},
            "body_iou_zshift": sum(floor) / len(floor), "body_kept": sum(k[best] for k in kept) / len(kept), "examples": len(floor)}  # fmt: skip


def train(
    model,
    run: Vol2VolRun,
    out_dir: str | pathlib.Path,
    data_dir: str | pathlib.Path,
    max_seconds: float | None = None,
    on_log: Callable[[dict], None] | None = None,
    on_data: Callable[[str, float], None] | None = None,
    data_workers: int = 1,
) -> pathlib.Path:
    """Train (or resume) vol2vol; returns the path of ``model.safetensors``.

    ``out_dir``: ``config.json`` (a resumed run must match), ``last.safetensors`` (resumable
    state), ``model.safetensors`` (the network, with its provenance and the validation IoUs),
    ``log.jsonl``. ``data_workers``: processes that make the missing examples."""
    from humanfield.models.train import _average_gradients, _dist_setup, load_state, save_state

    cfg = run.train
    rank, world, _ = _dist_setup("cpu")
    if cfg.batch % world:
        raise ValueError(f"batch {cfg.batch} is not divisible by {world} processes")
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg_path = out / "config.json"
    if cfg_path.is_file():
        if json.loads(cfg_path.read_text()) != run.to_dict():
            raise ValueError(f"{cfg_path}: this run was started with another configuration; use a new --out")
    elif rank == 0:
        cfg_path.write_text(json.dumps(run.to_dict(), indent=2))
    t0 = time.perf_counter()
    if cfg.mix_examples and (run.mix is None or run.mix.volume_shape != run.data.volume_shape):
        raise ValueError("mix_examples needs the run's 'mix' data configuration, with the same volume_shape")
    # The costly fitted bodies come in shards of 16 (finer resume, even work for the workers).
    shard = 16 if run.data.body == "fitted" else 64
    say = on_data if rank == 0 else None
    tr = make_examples(model, data_dir, cfg.train_examples, "train", cfg.data_seed, run.data, shard=shard, progress=say, workers=data_workers, fit_cache=cfg.fit_cache)
    va = make_examples(model, data_dir, cfg.val_examples, "test", cfg.val_seed, run.data, shard=shard, progress=say, workers=data_workers,
                       fit_cache=cfg.fit_cache)  # fmt: skip
    shape = run.data.volume_shape
    sdf = run.model.output == "residual"
    rgb = run.data.rgb
    if rgb and run.model.image_channels != 7:
        raise ValueError("examples with the photo's colours (data.rgb) need model.image_channels=7 (and refiner_channels=4 to keep R's input)")
    data = _Inputs(load_examples(tr), shape, model.faces, model.semantics, sdf, rgb)
    val = _Inputs(load_examples(va), shape, model.faces, model.semantics, sdf, rgb)
    mixed = None
    if cfg.mix_examples:
        mp = make_examples(model, data_dir, cfg.mix_examples, "train", cfg.mix_seed, run.mix, progress=say, workers=data_workers)
        mixed = _Inputs(load_examples(mp), shape, model.faces, model.semantics, sdf, run.mix.rgb)
    data_seconds = time.perf_counter() - t0
    torch.manual_seed(cfg.seed)
    net = DeepHuman(run.model)
    if cfg.init:
        start, _ = load_network(cfg.init)
        net.vol2vol.load_state_dict(init_state(start, net))
    opt = torch.optim.Adam(net.vol2vol.parameters(), lr=cfg.lr)
    step = 0
    last = out / "last.safetensors"
    if last.is_file():
        step = load_state(last, net, opt)
    g = torch.Generator().manual_seed(cfg.seed * 7919 + step)
    share = cfg.batch // world
    t_train = time.perf_counter()
    log = (out / "log.jsonl").open("a") if rank == 0 else None
    try:
        while step < cfg.steps:
            if max_seconds is not None and time.perf_counter() - t_train > max_seconds:
                break
            net.train()
            for group in opt.param_groups:
                group["lr"] = learning_rate(cfg, step)
            idx = torch.randint(len(data), (cfg.batch,), generator=g)[rank * share : (rank + 1) * share]
            vol, img, truth = data.batch(idx)
            if mixed is not None:  # a share of the examples from the mix data, decided per example
                pick = (torch.rand(cfg.batch, generator=g) < cfg.mix_share)[rank * share : (rank + 1) * share]
                midx = torch.randint(len(mixed), (cfg.batch,), generator=g)[rank * share : (rank + 1) * share]
                if pick.any():
                    mv, mi, mt = mixed.batch(midx)
                    vol, img, truth = (torch.where(pick.view(-1, *[1] * (a.dim() - 1)), b, a) for a, b in ((vol, mv), (img, mi), (truth, mt)))
            if cfg.mirror > 0:
                flip = (torch.rand(cfg.batch, generator=g) < cfg.mirror)[rank * share : (rank + 1) * share]
                if flip.any():
                    mv, mi, mt = mirror_inputs(vol, img, truth)
                    vol, img, truth = (torch.where(flip.view(-1, *[1] * (a.dim() - 1)), b, a) for a, b in ((vol, mv), (img, mi), (truth, mt)))
            if cfg.mask_jitter > 0:
                jit = (torch.rand(cfg.batch, generator=g) < cfg.mask_jitter)[rank * share : (rank + 1) * share]
                grow = (torch.rand(cfg.batch, generator=g) < 0.5)[rank * share : (rank + 1) * share]
                if jit.any():
                    img = torch.where(jit.view(-1, 1, 1, 1), jitter_mask(img, grow), img)
            terms = loss_terms(net, vol, img, truth, cfg)
            opt.zero_grad()
            terms["total"].backward()
            if world > 1:
                _average_gradients(net.vol2vol, world)
            opt.step()
            step += 1
            if rank == 0 and (step % cfg.log_every == 0 or step == cfg.steps):
                row = {"step": step, "lr": float(f"{learning_rate(cfg, step - 1):.3g}"), "seconds": round(time.perf_counter() - t_train, 1), **{k: round(float(v.detach()), 5) for k, v in terms.items()}}
                log.write(json.dumps(row) + "\n")
                log.flush()
                if on_log:
                    on_log(row)
            if rank == 0 and cfg.val_every and step % cfg.val_every == 0:
                fig = evaluate(net, val)
                row = {"step": step, "seconds": round(time.perf_counter() - t_train, 1), "val_iou_zshift": round(fig["iou_zshift"], 4),
                       "val_threshold": fig["threshold"], "val_iou_0.5": round(fig["iou_zshift_0.5"], 4), "val_body_iou": round(fig["body_iou_zshift"], 4),
                       "val_body_kept": round(fig["body_kept"], 4)}  # fmt: skip
                log.write(json.dumps(row) + "\n")
                log.flush()
                if on_log:
                    on_log(row)
            if rank == 0 and step % cfg.save_every == 0:
                save_state(last, net, opt, step, run, moments=torch.bfloat16)
    finally:
        if log:
            log.close()
    path = out / "model.safetensors"
    if rank == 0:
        save_state(last, net, opt, step, run, moments=torch.bfloat16)
        figures = evaluate(net, val)
        meta = {"steps": step, "train_seconds": round(time.perf_counter() - t_train, 1), "data_seconds": round(data_seconds, 1),
                "train_examples": cfg.train_examples, "val_examples": cfg.val_examples, "data_seed": cfg.data_seed, "val_seed": cfg.val_seed,
                "run": json.dumps(run.to_dict()), "val": json.dumps(figures), "threshold": figures["threshold"]}  # fmt: skip
        save_network(path, net, meta)
        (out / "model.json").write_text(json.dumps({**meta, "run": run.to_dict(), "val": figures}, indent=2))
    return path


# ---------------------------------------------------------------------- the normal refinement
@dataclasses.dataclass(frozen=True)
class RefinerTrainConfig:
    """The seed's pre-training of R on a trained, frozen H: the normal loss between R's refined
    map and the true dressed surface's normals, over the person's pixels. Attributes: example
    counts and seeds (validation: held-out subjects), steps, batch, Adam's rate, how often to
    log and save. ``init``: a checkpoint with a trained R to start from (its R only: H is the
    ``--from`` one); ``body``: the examples' body estimate ("perturbed", "truth", "fitted";
    None: the kind H was trained on), e.g. the cheap perturbed examples for an R fine-tuned
    on an H that a fitted-body run refined. ``fit_cache``: the kept photo fits (as for H; with
    the seeds of H's examples, R reuses H's fits). ``rgb``: R also reads the photo's colours
    (the shading the visible side's normals come from; H must read them too,
    ``Vol2VolDataConfig(rgb=True)``); an ``init`` R without them starts with zero weights on
    them (:func:`refiner_init_state`)."""

    train_examples: int = 768
    val_examples: int = 32
    data_seed: int = 2
    val_seed: int = 3
    steps: int = 6000
    batch: int = 4
    lr: float = 2e-4
    seed: int = 0
    log_every: int = 50
    save_every: int = 500
    init: str | None = None
    body: str | None = None
    fit_cache: str | None = None
    rgb: bool = False


def refiner_init_state(start: DeepHuman, net: DeepHuman) -> dict[str, torch.Tensor]:
    """``start``'s R weights for ``net``'s R, which may read more image channels (the photo's
    colours after the mask and semantic code): the new channels' weights in R's first
    convolution and in its output layer (which sees the input again) start at zero, so ``net``'s
    R starts as ``start``'s."""
    a, b = start.refiner.channels, net.refiner.channels
    state = dict(start.refiner.state_dict())
    if a == b:
        return state
    if b < a:
        raise ValueError(f"init: its refinement reads {a} image channels, this one {b}")
    new = net.refiner.state_dict()
    first = new["down.0.weight"].clone().zero_()  # input: image (channels) then the coarse normals (3)
    first[:, :a], first[:, b:] = state["down.0.weight"][:, :a], state["down.0.weight"][:, a:]
    f = new["out.weight"].shape[1] - (b + 3)  # the output layer's input: the U-Net's features, then the input
    out = new["out.weight"].clone().zero_()
    out[:, : f + a], out[:, f + b :] = state["out.weight"][:, : f + a], state["out.weight"][:, f + a :]
    state.update({"down.0.weight": first, "out.weight": out})
    return state


def angle_errors_deg(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Angles (degrees) between (3, H, W) unit normal maps at the (H, W) mask's pixels."""
    cos = (pred * target).sum(0).clamp(-1.0, 1.0)
    return torch.rad2deg(torch.acos(cos[mask]))


@torch.no_grad()
def evaluate_refiner(net: DeepHuman, rows: list) -> dict:
    """Mean normal error (degrees) on held-out ``rows`` of H's coarse map and of R's refined
    map, over the person's pixels where the coarse map is defined (the comparison with and
    without R), and of R's map over all the person's pixels."""
    net.eval()
    c_err, r_err, r_all = [], [], []
    for vol, img, fine, n, m in rows:
        up, ref = coarse_and_refined(net, vol[None], img[None], fine[None])
        both = m & (up[0].norm(dim=0) > 0.5)
        c_err.append(angle_errors_deg(up[0], n, both))
        r_err.append(angle_errors_deg(ref[0], n, both))
        r_all.append(angle_errors_deg(ref[0], n, m))
    c, r, a = torch.cat(c_err), torch.cat(r_err), torch.cat(r_all)
    return {"coarse_deg": float(c.mean()), "refined_deg": float(r.mean()), "refined_all_deg": float(a.mean()),
            "coarse_median_deg": float(c.median()), "refined_median_deg": float(r.median()), "pixels": int(c.numel()), "examples": len(rows)}  # fmt: skip


def train_refiner(
    model,
    vol2vol_checkpoint: str | pathlib.Path,
    cfg: RefinerTrainConfig,
    out_dir: str | pathlib.Path,
    data_dir: str | pathlib.Path,
    max_seconds: float | None = None,
    on_log: Callable[[dict], None] | None = None,
    on_data: Callable[[str, float], None] | None = None,
) -> pathlib.Path:
    """Train (or resume) R on ``vol2vol_checkpoint``'s frozen H, on examples made with that
    checkpoint's data configuration; returns ``out_dir/model.safetensors``: H and R together,
    with H's provenance and R's (the normal errors with and without R in ``refiner_val``)."""
    from humanfield.models.deephuman_data import refiner_inputs
    from humanfield.models.train import load_state, save_state

    net, h_meta = load_network(vol2vol_checkpoint)
    run = Vol2VolRun.from_dict(json.loads(h_meta["run"]))
    if cfg.rgb:
        if not run.data.rgb:
            raise ValueError("a refinement that reads the photo's colours (rgb) needs a vol2vol trained on them (data.rgb)")
        h = net.vol2vol.state_dict()
        net = DeepHuman(dataclasses.replace(net.cfg, refiner_channels=None))  # R reads every channel H does
        net.vol2vol.load_state_dict(h)
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    record = {"vol2vol_checkpoint": str(vol2vol_checkpoint), "refiner": dataclasses.asdict(cfg)}
    cfg_path = out / "config.json"
    if cfg_path.is_file() and json.loads(cfg_path.read_text()) != record:
        raise ValueError(f"{cfg_path}: this run was started with another configuration; use a new --out")
    cfg_path.write_text(json.dumps(record, indent=2))
    t0 = time.perf_counter()
    shape = run.data.volume_shape
    data_cfg = run.data if cfg.body is None else dataclasses.replace(run.mix or run.data, body=cfg.body)
    if data_cfg.volume_shape != shape:
        raise ValueError(f"the refiner's examples ({data_cfg.volume_shape}) must match H's volume {shape}")
    if cfg.init:
        start, _ = load_network(cfg.init)
        net.refiner.load_state_dict(refiner_init_state(start, net))

    def rows_of(count: int, split: str, seed: int) -> list:
        paths = make_examples(model, data_dir, count, split, seed, data_cfg, progress=on_data, fine=True, fit_cache=cfg.fit_cache,
                              shard=16 if data_cfg.body == "fitted" else 64)  # fmt: skip
        rows = []
        for e in load_examples(paths):
            vol, img, _ = network_inputs(e, shape, model.faces, model.semantics, sdf=net.cfg.output == "residual", rgb=data_cfg.rgb)
            rows.append((vol, img, *refiner_inputs(e, rgb=cfg.rgb)))
        return rows

    data = rows_of(cfg.train_examples, "train", cfg.data_seed)
    val = rows_of(cfg.val_examples, "test", cfg.val_seed)
    data_seconds = time.perf_counter() - t0
    torch.manual_seed(cfg.seed)
    for p in net.vol2vol.parameters():
        p.requires_grad_(False)
    opt = torch.optim.Adam(net.refiner.parameters(), lr=cfg.lr)
    step = 0
    last = out / "last.safetensors"
    if last.is_file():
        step = load_state(last, net, opt)
    g = torch.Generator().manual_seed(cfg.seed * 7919 + step)
    t_train = time.perf_counter()
    with (out / "log.jsonl").open("a") as log:
        while step < cfg.steps:
            if max_seconds is not None and time.perf_counter() - t_train > max_seconds:
                break
            net.train()
            idx = torch.randint(len(data), (cfg.batch,), generator=g)
            vol, img, fine, n, m = (torch.stack(t) for t in zip(*(data[int(i)] for i in idx)))
            _, ref = coarse_and_refined(net, vol, img, fine)
            loss = normal_loss(ref, n, m)
            opt.zero_grad()
            loss.backward()
            opt.step()
            step += 1
            if step % cfg.log_every == 0 or step == cfg.steps:
                row = {"step": step, "seconds": round(time.perf_counter() - t_train, 1), "normal": round(float(loss.detach()), 5)}
                log.write(json.dumps(row) + "\n")
                log.flush()
                if on_log:
                    on_log(row)
            if step % cfg.save_every == 0:
                save_state(last, net, opt, step, run)
    save_state(last, net, opt, step, run)
    figures = evaluate_refiner(net, val)
    meta = {k: v for k, v in h_meta.items() if k not in ("format", "config")}
    meta.update({"refiner_steps": step, "refiner_train_seconds": round(time.perf_counter() - t_train, 1), "refiner_data_seconds": round(data_seconds, 1),
                 "refiner_run": json.dumps(record), "refiner_val": json.dumps(figures)})  # fmt: skip
    path = out / "model.safetensors"
    save_network(path, net, meta)
    (out / "model.json").write_text(json.dumps({**{k: v for k, v in meta.items() if k not in ("run", "val", "refiner_run", "refiner_val")},
                                                "refiner_run": record, "refiner_val": figures, "vol2vol_val": json.loads(h_meta.get("val", "{}"))}, indent=2))  # fmt: skip
    return path
