"""Training of the learned pose prior (:mod:`humanfield.models.pose_prior`: the VAE, its
loader and its evaluation stand apart from this): the pose set's training subjects, mirrored
and noised batches, the reconstruction, KL and forward-kinematics losses."""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time
from typing import Callable

import torch

from humanfield.models.pose_prior import ChainFK, EVAL_JOINT_ENDS, PRIOR_JOINTS, PosePriorConfig, PoseVAE


def _batch(pose: torch.Tensor, names: list[str], cfg: PosePriorConfig, g: torch.Generator) -> torch.Tensor:
    """A training batch of (B, J, 3) prior-joint rotation vectors, randomly mirrored."""
    from humanfield.data.mocap import _swap_side

    pick = torch.randint(pose.shape[0], (cfg.batch,), generator=g)
    x = pose[pick]
    flip = torch.rand(cfg.batch, generator=g) < cfg.mirror
    perm = [names.index(_swap_side(n)) for n in names]
    mirrored = x[:, perm] * x.new_tensor([1.0, -1.0, -1.0])
    x = torch.where(flip[:, None, None], mirrored, x)
    if cfg.noise > 0:
        x = x + cfg.noise * torch.randn(x.shape, generator=g)
    return x


def train_pose_prior(
    model,
    out: str | pathlib.Path,
    config: PosePriorConfig = PosePriorConfig(),
    max_minutes: float | None = None,
    progress: Callable[[int, dict], None] | None = None,
) -> dict:
    """Train the VAE on the pose set's training subjects; write ``out/pose_prior.safetensors``
    and ``out/pose_prior.json`` (config, sigma, joints, data, validation figures, seconds).
    Returns that description."""
    from safetensors.torch import save_file

    from humanfield.data.poses import SPLITS, load_pose_set
    from humanfield.geometry.rotations import rotvec_to_rotmat

    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    names = list(PRIOR_JOINTS)
    train = load_pose_set("train")
    val = load_pose_set("val")
    idx = torch.tensor([train.joint_names.index(n) for n in names])
    x_train, x_val = train.body_pose[:, idx], val.body_pose[:, idx]
    torch.manual_seed(config.seed)
    net = PoseVAE(len(names), config.latent, config.width)
    fk = ChainFK(model, names, list(EVAL_JOINT_ENDS)) if config.fk_weight > 0 else None
    opt = torch.optim.AdamW(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    gamma = config.lr_final ** (1.0 / max(config.iterations, 1))
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma)
    g = torch.Generator().manual_seed(config.seed)
    t0 = time.perf_counter()
    log = []
    step = 0
    for step in range(1, config.iterations + 1):
        x = _batch(x_train, names, config, g)
        R = rotvec_to_rotmat(x)
        mu, logvar = net.encode(torch.cat([R[..., :, 0], R[..., :, 1]], -1))
        z = mu + torch.randn(mu.shape, generator=g) * (0.5 * logvar).exp()
        Rh = net.decode(z)
        rec = ((Rh - R) ** 2).sum((1, 2, 3)).mean()
        kl = 0.5 * (mu**2 + logvar.exp() - 1 - logvar).sum(-1).mean()
        loss = rec + config.beta * kl * len(names)
        if fk is not None:
            # joint positions (metres): the error people see, dominated by proximal joints
            loss = loss + config.fk_weight * ((fk(Rh) - fk(R)) ** 2).sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 500 == 0 or step == config.iterations:
            with torch.no_grad():
                Rv = rotvec_to_rotmat(x_val)
                mv, _ = net.encode(torch.cat([Rv[..., :, 0], Rv[..., :, 1]], -1))
                val_rec = float(((net.decode(mv) - Rv) ** 2).sum((1, 2, 3)).mean())
            rec_ = {"step": step, "loss": float(loss.detach()), "rec": float(rec.detach()), "kl": float(kl.detach()), "val_rec": val_rec,
                    "seconds": round(time.perf_counter() - t0, 1)}  # fmt: skip
            log.append(rec_)
            if progress:
                progress(step, rec_)
        if max_minutes is not None and time.perf_counter() - t0 > 60 * max_minutes:
            break
    net.eval()
    with torch.no_grad():
        R = rotvec_to_rotmat(x_train)
        mu, _ = net.encode(torch.cat([R[..., :, 0], R[..., :, 1]], -1))
        err = ((net.decode(mu) - R) ** 2).sum((1, 2, 3)).mean()
    sigma = float((err / (len(names) * 9)).sqrt())
    meta = {
        "format": "humanfield.pose_prior/1",
        "config": dataclasses.asdict(config),
        "steps": step,
        "seconds": round(time.perf_counter() - t0, 1),
        "sigma": sigma,
        "joint_names": names,
        "data": {
            "pose_set": "humanfield/data/assets/cmu_poses.npz (CMU mocap, 10 fps, retargeted onto Anny's mean body)",
            "train_subjects": list(SPLITS["train"]),
            "train_frames": int(x_train.shape[0]),
            "val_subjects": list(SPLITS["val"]),
            "augmentation": f"left-right mirror with probability {config.mirror}",
        },
        "log": log,
        "acknowledgement": "The data used in this project was obtained from mocap.cs.cmu.edu. "
        "The database was created with funding from NSF EIA-0196217.",
    }
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(out / "pose_prior.safetensors"))
    (out / "pose_prior.json").write_text(json.dumps(meta, indent=1))
    return meta
