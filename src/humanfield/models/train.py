"""Training imGHUM: losses, schedule, resumable checkpoints, data parallelism.

Loss (imGHUM supplementary §2), per batch of bodies, on the network's blended field s:

    L = λo1 Lo1 + λo2 Lo2 + λe Le + λl Ll + λs Ls (+ λd Ld, ours)

* Lo1 = mean |s| on surface points; λo1 ramps linearly from ``lambda_o1`` to ``lambda_o1_final``;
* Lo2 = mean (1 - cos(∇s, n)) on surface points (gradient against the normal);
* Le = mean (|∇s| - 1)^2 on near and uniform points (eikonal);
* Ll = BCE(sigmoid(-α s), inside) on near and uniform points (sign label, α = ``label_sharpness``);
* Ls = mean L1 semantics error on surface and near points;
* Ld = mean |s - sdf| on near and uniform points. imGHUM trains on scans and has only signs
  off the surface; our data come from a mesh with exact distances, so we use them too.

Adam with exponential learning-rate decay (``lr`` -> ``lr * lr_final``). The schedule is a pure
function of the step, and each step's batch is drawn from a generator seeded by (seed, step),
so a resumed run continues exactly as an uninterrupted one would.

Data parallel: under ``torchrun --nproc_per_node N`` every process takes every N-th body of
the step's batch and the gradients are averaged with ``all_reduce`` after each backward pass
(we do not use the DistributedDataParallel wrapper: its reducer does not support the double
backward of the eikonal and normal terms, and parts that receive no points in a batch leave
parameters unused). Rank 0 writes checkpoints and the log.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import time
from typing import Callable

import torch

from humanfield.models.data import ImGHUMDataConfig
from humanfield.models.imghum import ImGHUM, ImGHUMConfig, Skeleton, options_from_dict

TERMS = ("o1", "o2", "e", "l", "s", "d")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimisation options. Loss weights default to imGHUM's (λo1 1 -> 50, λo2 1, λe 0.1,
    λl 0.1, λs 0.5) and Adam at 2e-4; ``lambda_d`` (exact distances) is ours. ``grad_clip``
    clips the global gradient norm (None: off, as in the shipped run, whose log shows a few
    transient spikes of the eikonal term at its high early learning rate)."""

    iterations: int = 20_000
    bodies_per_batch: int = 8
    lr: float = 2e-4
    lr_final: float = 0.1
    lambda_o1: float = 1.0
    lambda_o1_final: float = 50.0
    lambda_o2: float = 1.0
    lambda_e: float = 0.1
    lambda_l: float = 0.1
    lambda_s: float = 0.5
    lambda_d: float = 1.0
    label_sharpness: float = 100.0
    checkpoint_every: int = 500
    log_every: int = 50
    seed: int = 0
    init_seed: int = 0
    grad_clip: float | None = None

    def __post_init__(self) -> None:
        if self.iterations < 1 or self.bodies_per_batch < 1:
            raise ValueError("iterations and bodies_per_batch must be positive")
        if self.lr <= 0 or not 0 < self.lr_final <= 1:
            raise ValueError("lr must be positive and lr_final in (0, 1]")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        return options_from_dict(cls, d, "training")


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """Everything a training run depends on (the ``--config`` file: JSON or TOML with the
    sections ``model``, ``data`` and ``train``)."""

    model: ImGHUMConfig = ImGHUMConfig()
    data: ImGHUMDataConfig = ImGHUMDataConfig()
    train: TrainConfig = TrainConfig()

    def to_dict(self) -> dict:
        return {"model": self.model.to_dict(), "data": self.data.to_dict(), "train": self.train.to_dict()}

    @classmethod
    def from_dict(cls, d: dict) -> "RunConfig":
        unknown = set(d) - {"model", "data", "train"}
        if unknown:
            raise ValueError(f"unknown config sections: {sorted(unknown)} (expected model, data, train)")
        return cls(
            ImGHUMConfig.from_dict(d.get("model", {})),
            ImGHUMDataConfig.from_dict(d.get("data", {})),
            TrainConfig.from_dict(d.get("train", {})),
        )

    @classmethod
    def load(cls, path: str | pathlib.Path) -> "RunConfig":
        path = pathlib.Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such config file")
        text = path.read_text()
        if path.suffix == ".toml":
            import tomllib

            return cls.from_dict(tomllib.loads(text))
        return cls.from_dict(json.loads(text))


def schedule(cfg: TrainConfig, step: int) -> tuple[float, float]:
    """(learning rate, λo1) at a step (0-based)."""
    f = min(step / max(cfg.iterations - 1, 1), 1.0)
    return cfg.lr * cfg.lr_final**f, cfg.lambda_o1 + f * (cfg.lambda_o1_final - cfg.lambda_o1)


def batch_indices(cfg: TrainConfig, step: int, num_bodies: int) -> torch.Tensor:
    """The bodies of a step's batch: a pure function of (seed, step)."""
    g = torch.Generator().manual_seed(cfg.seed * 1_000_003 + step)
    return torch.randint(num_bodies, (cfg.bodies_per_batch,), generator=g)


def losses(net: ImGHUM, batch: dict[str, torch.Tensor], skel: Skeleton, cfg: TrainConfig) -> dict[str, torch.Tensor]:
    """The loss terms (unweighted) of one batch; differentiable w.r.t. the network."""
    sp, npnt, up = batch["surface_points"], batch["near_points"], batch["uniform_points"]
    ns, nn_ = sp.shape[1], npnt.shape[1]
    x = torch.cat([sp, npnt, up], dim=1).detach().requires_grad_(True)
    sdf, sem, _ = net(x, skel)
    (g,) = torch.autograd.grad(sdf.sum(), x, create_graph=True)
    s_surf, s_off = sdf[:, :ns], sdf[:, ns:]
    g_surf, g_off = g[:, :ns], g[:, ns:]
    gt_off = torch.cat([batch["near_sdf"], batch["uniform_sdf"]], dim=1)
    inside = (gt_off < 0).to(sdf.dtype)
    sem_gt = torch.cat([batch["surface_semantics"], batch["near_semantics"]], dim=1)
    return {
        "o1": s_surf.abs().mean(),
        "o2": (1 - torch.nn.functional.cosine_similarity(g_surf, batch["surface_normals"], dim=-1)).mean(),
        "e": (g_off.norm(dim=-1) - 1).square().mean(),
        "l": torch.nn.functional.binary_cross_entropy_with_logits(-cfg.label_sharpness * s_off, inside),
        "s": (sem[:, : ns + nn_] - sem_gt).abs().sum(-1).mean(),
        "d": (s_off - gt_off).abs().mean(),
    }


def total_loss(terms: dict[str, torch.Tensor], cfg: TrainConfig, lambda_o1: float) -> torch.Tensor:
    w = {"o1": lambda_o1, "o2": cfg.lambda_o2, "e": cfg.lambda_e, "l": cfg.lambda_l, "s": cfg.lambda_s, "d": cfg.lambda_d}
    return sum(w[k] * terms[k] for k in TERMS)


# ---------------------------------------------------------------------------- checkpoints
def save_state(path: pathlib.Path, net: ImGHUM, opt: torch.optim.Optimizer, step: int, run: RunConfig, moments: torch.dtype | None = None) -> None:
    """Network + Adam state + step in one safetensors file (no pickles). ``moments``: store
    Adam's moment tensors in this dtype (e.g. bfloat16, which keeps float32's range: a
    campaign's committed checkpoint at about half the size); loading casts them back."""
    from safetensors.torch import save_file

    from humanfield.io import atomic_path

    tensors = {f"model.{k}": v.detach().contiguous().cpu() for k, v in net.state_dict().items()}
    sd = opt.state_dict()
    for i, st in sd["state"].items():
        for k, v in st.items():
            t = torch.as_tensor(v).detach().contiguous().cpu()
            if moments is not None and k != "step" and t.is_floating_point():
                t = t.to(moments)
            tensors[f"optim.{i}.{k}"] = t
    meta = net.metadata()
    meta.update({"step": str(step), "run": json.dumps(run.to_dict()), "param_groups": json.dumps(sd["param_groups"])})
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata=meta)


def load_state(path: pathlib.Path, net: ImGHUM, opt: torch.optim.Optimizer) -> int:
    """Restore a :func:`save_state` file into ``net`` and ``opt``; returns the step."""
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        meta = f.metadata()
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    dev = next(net.parameters()).device
    net.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
    state: dict[int, dict] = {}
    for k, v in tensors.items():
        if k.startswith("optim."):
            _, i, name = k.split(".", 2)
            state.setdefault(int(i), {})[name] = v if name == "step" else v.to(dev, torch.float32 if v.dtype in (torch.bfloat16, torch.float16) else v.dtype)
    opt.load_state_dict({"state": state, "param_groups": json.loads(meta["param_groups"])})
    return int(meta["step"])


# ---------------------------------------------------------------------------- the loop
def _dist_setup(device: str) -> tuple[int, int, torch.device]:
    """(rank, world size, device) from torchrun's environment; single process otherwise."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    dev = torch.device(device)
    if world > 1:
        import torch.distributed as dist

        if dev.type == "cuda":
            dev = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
            torch.cuda.set_device(dev)
        if not dist.is_initialized():
            dist.init_process_group(backend="nccl" if dev.type == "cuda" else "gloo")
        return dist.get_rank(), world, dev
    return 0, 1, dev


def _average_gradients(net: torch.nn.Module, world: int) -> None:
    import torch.distributed as dist

    params = list(net.parameters())
    flat = torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1) for p in params])
    dist.all_reduce(flat)
    flat /= world
    i = 0
    for p in params:
        n = p.numel()
        p.grad = flat[i : i + n].view_as(p).clone()
        i += n


def train(
    model,
    run: RunConfig,
    out_dir: str | pathlib.Path,
    data_dir: str | pathlib.Path,
    device: str = "cpu",
    iterations: int | None = None,
    max_seconds: float | None = None,
    on_log: Callable[[dict], None] | None = None,
    on_data: Callable[[str, float], None] | None = None,
    snapshot_every: int | None = None,
) -> pathlib.Path:
    """Train (or resume) an imGHUM network; returns the path of the final ``model.safetensors``.

    Args:
        model: the body model (an ``AnnyBody``), used to build the network and the data.
        run: the configuration; ``out_dir/config.json`` records it, and a resumed run must match.
        out_dir: ``last.safetensors`` (resumable state), ``model.safetensors`` (the network),
            ``log.jsonl`` (loss terms every ``log_every`` steps).
        data_dir: where the training shards are cached (generated when missing).
        iterations: stop after this many steps in total (default: ``run.train.iterations``;
            the schedule always spans ``run.train.iterations``).
        max_seconds: stop (after checkpointing) once this much wall time has passed.
        snapshot_every: also keep ``snapshots/model-STEP.safetensors`` every this many steps
            (for learning curves).
    """
    from humanfield.models.data import generate_shards, load_shards
    from humanfield.models.imghum import build_imghum

    cfg = run.train
    rank, world, dev = _dist_setup(device)
    if cfg.bodies_per_batch % world:
        raise ValueError(f"bodies_per_batch {cfg.bodies_per_batch} is not divisible by {world} processes")
    out = pathlib.Path(out_dir)
    if rank == 0:
        out.mkdir(parents=True, exist_ok=True)
    cfg_path = out / "config.json"
    if cfg_path.is_file():
        old = json.loads(cfg_path.read_text())
        if old != json.loads(json.dumps(run.to_dict())):
            raise ValueError(f"{cfg_path}: this run was started with another configuration; use a new --out")
    elif rank == 0:
        cfg_path.write_text(json.dumps(run.to_dict(), indent=2))

    if rank == 0:
        paths = generate_shards(model, data_dir, run.data, progress=on_data)
    if world > 1:
        import torch.distributed as dist

        dist.barrier()
    if rank != 0:
        paths = generate_shards(model, data_dir, run.data)
    data = {k: v.to(dev) for k, v in load_shards(paths).items()}
    num_bodies = data["surface_points"].shape[0]

    net = build_imghum(model, run.model, seed=cfg.init_seed).to(dev)
    if "params.body_pose" in data:  # the pose as this network codes it (joints, Euler or 6D)
        from humanfield.models.imghum import pose_code

        data["skeleton.pose"] = pose_code(net.spec, data.pop("params.body_pose"))
    elif run.model.pose_joints != "sampler" or run.model.pose_code != "euler":
        raise ValueError("these training shards hold no body poses; regenerate them for this network's pose code")
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    step = 0
    last = out / "last.safetensors"
    if last.is_file():
        step = load_state(last, net, opt)
    stop = min(iterations or cfg.iterations, cfg.iterations)
    t0 = time.perf_counter()
    acc = {k: 0.0 for k in TERMS}
    acc_n = 0
    log = (out / "log.jsonl").open("a") if rank == 0 else None
    try:
        while step < stop:
            lr, lam = schedule(cfg, step)
            for group in opt.param_groups:
                group["lr"] = lr
            idx = batch_indices(cfg, step, num_bodies)[rank::world].to(dev)
            batch = {k: v[idx] for k, v in data.items() if not k.startswith("skeleton.")}
            skel = Skeleton.from_dict({k: v[idx] for k, v in data.items() if k.startswith("skeleton.")}, "skeleton.")
            terms = losses(net, batch, skel, cfg)
            loss = total_loss(terms, cfg, lam)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if world > 1:
                _average_gradients(net, world)
            if cfg.grad_clip:
                torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
            opt.step()
            step += 1
            for k in TERMS:
                acc[k] += float(terms[k].detach())
            acc_n += 1
            done = step >= stop or (max_seconds is not None and time.perf_counter() - t0 > max_seconds)
            if rank == 0 and (step % cfg.log_every == 0 or done):
                rec = {"step": step, "lr": lr, "lambda_o1": lam, "seconds": time.perf_counter() - t0}
                rec.update({k: acc[k] / max(acc_n, 1) for k in TERMS})
                log.write(json.dumps(rec) + "\n")
                log.flush()
                if on_log:
                    on_log(rec)
                acc = {k: 0.0 for k in TERMS}
                acc_n = 0
            if rank == 0 and (step % cfg.checkpoint_every == 0 or done):
                save_state(last, net, opt, step, run)
                net.save(out / "model.safetensors", {"step": str(step), "run": json.dumps(run.to_dict())})
            if rank == 0 and snapshot_every and (step % snapshot_every == 0 or done):
                net.save(out / "snapshots" / f"model-{step:06d}.safetensors", {"step": str(step), "run": json.dumps(run.to_dict())})
            if done:
                break
    finally:
        if log:
            log.close()
    if world > 1:
        import torch.distributed as dist

        dist.barrier()
    return out / "model.safetensors"
