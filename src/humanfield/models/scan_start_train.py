"""Training of the learned scan start (:mod:`humanfield.models.scan_start`), resumable.

Data: a pool of examples from :func:`humanfield.data.scan_data.make_batch` (the pose set's
training subjects, population shapes, naked and dressed, full scans and single views, noise,
holes, outliers), cached in shards; every step takes a batch in a fixed per-epoch order and
turns each example by a random yaw (a pure function of the step), so a resumed run sees what
an uninterrupted one would. Held out: examples of the pose set's validation subjects.

Losses: cross-entropy of the part labels (17 classes: 16 parts and "outlier") and L1 of the
semantics codes of the points on the person. Held-out figures: part accuracy, outlier recall
and the correspondence error in metres on the mean body (the distance between the rest-pose
positions of the matched vertex and of the true skin point).
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import time
from typing import Callable

import torch

from humanfield.data.scan_data import ScanDataConfig, make_batch
from humanfield.models.scan_start import OUTLIER, ScanStartConfig, ScanStartNet, centre, correspondences, turn_about_z


@dataclasses.dataclass(frozen=True)
class ScanTrainConfig:
    """Optimisation. ``pool``: examples in the cached pool (a multiple of ``shard``)."""

    iterations: int = 60000
    batch: int = 8
    lr: float = 1e-3
    lr_final: float = 0.05
    w_code: float = 10.0
    pool: int = 16384
    shard: int = 256
    val: int = 128
    checkpoint_every: int = 500
    log_every: int = 250
    seed: int = 0


@dataclasses.dataclass(frozen=True)
class ScanRunConfig:
    model: ScanStartConfig = ScanStartConfig()
    data: ScanDataConfig = ScanDataConfig()
    train: ScanTrainConfig = ScanTrainConfig()

    def to_dict(self) -> dict:
        return {"model": self.model.to_dict(), "data": self.data.to_dict(), "train": dataclasses.asdict(self.train)}

    @classmethod
    def from_dict(cls, d: dict) -> "ScanRunConfig":
        return cls(ScanStartConfig.from_dict(d.get("model", {})), ScanDataConfig.from_dict(d.get("data", {})),
                   ScanTrainConfig(**d.get("train", {})))  # fmt: skip


def _pool_key(data: ScanDataConfig, train: ScanTrainConfig) -> str:
    import hashlib

    blob = json.dumps({"data": data.to_dict(), "shard": train.shard, "seed": train.seed}, sort_keys=True)
    return "scan-" + hashlib.sha1(blob.encode()).hexdigest()[:10]


def _write_shard(model, data: ScanDataConfig, seed: int, index: int, size: int, path: pathlib.Path) -> None:
    from safetensors.torch import save_file

    from humanfield.io import atomic_path

    cfg = dataclasses.replace(data, batch_size=size)
    b = make_batch(model, cfg, seed, index)
    label = torch.where(b.outlier, torch.full_like(b.part, OUTLIER), b.part).to(torch.int8)
    tensors = {"points": b.points.half(), "codes": b.codes.half(), "label": label.contiguous(), "single": b.single, "dressed": b.dressed}
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata={"format": "humanfield.scan_data/1", "config": json.dumps(cfg.to_dict())})


def pool(model, root: pathlib.Path, data: ScanDataConfig, train: ScanTrainConfig, split: str, count: int,
         progress: Callable[[str, float], None] | None = None) -> dict[str, torch.Tensor]:  # fmt: skip
    """The cached examples of ``split`` (generated when missing): points (P, N, 3) float32,
    codes (P, N, 3), label (P, N) long (16: outlier), single / dressed (P,) bool."""
    from safetensors.torch import load_file

    cfg = dataclasses.replace(data, split=split)
    folder = pathlib.Path(root) / _pool_key(cfg, train)
    seed = train.seed * 1000 + {"train": 0, "val": 1, "test": 2}[split]
    n = math.ceil(count / train.shard)
    parts = []
    for i in range(n):
        path = folder / f"shard-{i:05d}.safetensors"
        if not path.is_file():
            _write_shard(model, cfg, seed, i, train.shard, path)
        parts.append(load_file(str(path)))
        if progress:
            progress(f"{split} data", (i + 1) / n)
    out = {k: torch.cat([p[k] for p in parts])[:count] for k in parts[0]}
    out["points"], out["codes"], out["label"] = out["points"].float(), out["codes"].float(), out["label"].long()
    return out


def batch_at(data: dict[str, torch.Tensor], cfg: ScanTrainConfig, step: int) -> dict[str, torch.Tensor]:
    """The training batch of ``step``: a fixed order per epoch, each example turned by a yaw."""
    p = data["points"].shape[0]
    per_epoch = max(p // cfg.batch, 1)
    epoch, k = divmod(step, per_epoch)
    order = torch.randperm(p, generator=torch.Generator().manual_seed(cfg.seed * 7919 + epoch))
    idx = order[k * cfg.batch : (k + 1) * cfg.batch]
    g = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step)
    yaw = 2 * math.pi * torch.rand(idx.numel(), generator=g)
    return {"points": centre(turn_about_z(data["points"][idx], yaw)), "codes": data["codes"][idx], "label": data["label"][idx]}


def losses(net: ScanStartNet, batch: dict[str, torch.Tensor], cfg: ScanTrainConfig) -> dict[str, torch.Tensor]:
    out = net(batch["points"])
    label = batch["label"]
    ce = torch.nn.functional.cross_entropy(out.part_logits.reshape(-1, OUTLIER + 1), label.reshape(-1))
    on = (label != OUTLIER).float()
    code = ((out.code - batch["codes"]).abs().sum(-1) * on).sum() / on.sum().clamp_min(1)
    return {"part": ce, "code": code, "loss": ce + cfg.w_code * code}


@torch.no_grad()
def evaluate(net: ScanStartNet, model, data: dict[str, torch.Tensor], chunk: int = 16) -> dict[str, float]:
    """Held-out figures: part accuracy and outlier recall (points), correspondence error
    (metres on the mean rest body: matched vertex vs the true skin point; median and mean
    over the points kept, their share), per single views and full scans too."""
    net.eval()
    rest = _rest_vertices(model)
    lo, hi = rest.amin(0), rest.amax(0)
    acc, rec, errs, kept, single_err, full_err = [], [], [], [], [], []
    for s in range(0, data["points"].shape[0], chunk):
        pts, codes, label = data["points"][s : s + chunk], data["codes"][s : s + chunk], data["label"][s : s + chunk]
        out = net(centre(pts))
        pred = out.part_logits.argmax(-1)
        on = label != OUTLIER
        acc.append((pred == label)[on].float().mean())
        if bool((~on).any()):
            rec.append((pred == OUTLIER)[~on].float().mean())
        for b in range(pts.shape[0]):
            one = type(out)(out.part_logits[b], out.code[b])
            vid, w = correspondences(model, one)
            use = (w > 0) & on[b]
            truth = lo + codes[b] * (hi - lo)
            e = (rest[vid] - truth).norm(dim=-1)[use]
            errs.append(e)
            kept.append(use.float().mean())
            (single_err if bool(data["single"][s + b]) else full_err).append(e.median() if e.numel() else torch.tensor(float("nan")))
    net.train()
    e = torch.cat(errs)
    return {
        "part_accuracy": float(torch.stack(acc).mean()), "outlier_recall": float(torch.stack(rec).mean()) if rec else float("nan"),
        "corr_median_m": float(e.median()), "corr_mean_m": float(e.mean()), "corr_kept": float(torch.stack(kept).mean()),
        "corr_median_single_m": float(torch.stack(single_err).nanmean()) if single_err else float("nan"),
        "corr_median_full_m": float(torch.stack(full_err).nanmean()) if full_err else float("nan"),
    }  # fmt: skip


def _rest_vertices(model) -> torch.Tensor:
    """(V, 3) the mean body in the rest pose (the semantics codes' frame)."""
    with torch.no_grad():
        return model(model.neutral_params(1)).vertices[0]


def _schedule(cfg: ScanTrainConfig, step: int) -> float:
    t = min(step / max(cfg.iterations, 1), 1.0)
    return cfg.lr * (cfg.lr_final ** t) if step > 200 else cfg.lr * (step + 1) / 201  # warm-up, then exponential


def train(model, run: ScanRunConfig, out_dir: str | pathlib.Path, data_dir: str | pathlib.Path | None = None,
          iterations: int | None = None, max_seconds: float | None = None,
          on_log: Callable[[dict], None] | None = None, on_data: Callable[[str, float], None] | None = None) -> pathlib.Path:  # fmt: skip
    """Train (or resume) the scan-start network. ``out_dir`` gets ``config.json``,
    ``last.safetensors`` (network, Adam state, step), ``model.safetensors`` and ``log.jsonl``
    (losses every ``log_every`` steps, held-out figures every ``checkpoint_every``). Returns
    the path of ``model.safetensors``."""
    from humanfield.models.train import load_state, save_state
    from humanfield.paths import cache_dir

    cfg = run.train
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg_path = out / "config.json"
    if cfg_path.is_file():
        if json.loads(cfg_path.read_text()) != json.loads(json.dumps(run.to_dict())):
            raise ValueError(f"{cfg_path}: this run was started with another configuration; use a new --out")
    else:
        cfg_path.write_text(json.dumps(run.to_dict(), indent=2))
    root = pathlib.Path(data_dir) if data_dir else cache_dir() / "scan_data"
    val = pool(model, root, run.data, cfg, "val", cfg.val, on_data)
    data = pool(model, root, run.data, cfg, "train", cfg.pool, on_data)
    torch.manual_seed(cfg.seed)
    net = ScanStartNet(run.model)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    last = out / "last.safetensors"
    step = load_state(last, net, opt) if last.is_file() else 0
    stop = min(iterations or cfg.iterations, cfg.iterations)
    t0 = time.perf_counter()
    acc: dict[str, float] = {}
    n = 0
    with (out / "log.jsonl").open("a") as log:
        while step < stop:
            for group in opt.param_groups:
                group["lr"] = _schedule(cfg, step)
            terms = losses(net, batch_at(data, cfg, step), cfg)
            opt.zero_grad(set_to_none=True)
            terms["loss"].backward()
            opt.step()
            step += 1
            for k, v in terms.items():
                acc[k] = acc.get(k, 0.0) + float(v.detach())
            n += 1
            done = step >= stop or (max_seconds is not None and time.perf_counter() - t0 > max_seconds)
            save = step % cfg.checkpoint_every == 0 or done
            if step % cfg.log_every == 0 or save:
                rec = {"step": step, "lr": opt.param_groups[0]["lr"], "seconds": round(time.perf_counter() - t0, 1)}
                rec.update({k: v / max(n, 1) for k, v in acc.items()})
                if save:
                    rec.update({f"val_{k}": v for k, v in evaluate(net, model, val).items()})
                    save_state(last, net, opt, step, run)
                    net.save(out / "model.safetensors", {"step": str(step), "run": json.dumps(run.to_dict())})
                log.write(json.dumps(rec) + "\n")
                log.flush()
                if on_log:
                    on_log(rec)
                acc, n = {}, 0
            if done:
                break
    return out / "model.safetensors"
