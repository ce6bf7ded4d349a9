"""A learned pose prior: a VPoser-style VAE over Anny's body pose, trained on real motion.

Input: the 6D rotations (first two columns of the rotation matrix, Zhou et al. 2019) of the 23
joints the CMU clips drive (legs, feet, spine, clavicles, arms, wrists, neck, head; toes and
fingers are left out: CMU did not capture fingers and has one toe joint). Encoder and decoder
are MLPs (2 x 512, leaky ReLU, as VPoser; a 64-d latent); the decoder's 6D output is made a
rotation by Gram-Schmidt. Training: squared Frobenius error of the rotation matrices, plus
``fk_weight`` x the squared joint-position error on Anny's mean skeleton (:class:`ChainFK`;
VPoser's vertex loss in spirit: it weighs the proximal joints whose errors move the whole
limb), plus beta x KL to N(0, I), on the pose set's *training subjects* with random left-right
mirroring and 0.03 rad of Gaussian noise. (A 300 s ablation on held-out subjects: without the
joint-position term encode-decode MPJPE is 63-84 mm; with it, 13 mm.)

``LearnedPosePrior`` implements :class:`humanfield.body.priors.PosePrior`:

* ``log_prob(pose) = -(|mu|^2 + |R - dec(mu)|^2 / sigma^2) / 2``, a deterministic ELBO-style
  score up to a constant (mu the encoder mean; sigma the training set's RMS reconstruction
  error per matrix entry, stored with the weights): low for poses far from the learned
  manifold or in unlikely parts of it;
* ``penalty(pose)``: ``-log_prob`` divided by the number of modelled joints, plus the squared
  rotation of every joint the prior does not model (they stay at rest), for fitters;
* ``sample``, ``encode`` (the mean), ``decode``.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib

import torch

from humanfield.body.priors import PosePrior

PRIOR_JOINTS = (
    "upperleg01.L", "lowerleg01.L", "foot.L", "upperleg01.R", "lowerleg01.R", "foot.R",
    "spine05", "spine04", "spine03", "spine02", "spine01",
    "clavicle.L", "upperarm01.L", "lowerarm01.L", "wrist.L",
    "clavicle.R", "upperarm01.R", "lowerarm01.R", "wrist.R",
    "neck01", "neck02", "neck03", "head",
)  # fmt: skip


def default_checkpoint() -> pathlib.Path:
    return pathlib.Path(__file__).resolve().parent / "data" / "pose_prior.safetensors"


@dataclasses.dataclass(frozen=True)
class PosePriorConfig:
    """Network and training options (the shipped run used these defaults)."""

    latent: int = 64
    width: int = 512
    beta: float = 0.0005
    iterations: int = 30_000
    batch: int = 256
    lr: float = 1e-3
    lr_final: float = 0.05
    weight_decay: float = 1e-5
    mirror: float = 0.5
    noise: float = 0.03
    fk_weight: float = 1000.0
    seed: int = 0


def rotvec_to_6d(rv: torch.Tensor) -> torch.Tensor:
    """(..., 3) rotation vectors -> (..., 6) first two matrix columns. Differentiable."""
    from humanfield.geometry.rotations import rotvec_to_rotmat

    R = rotvec_to_rotmat(rv)
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def sixd_to_rotmat(x: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (..., 3, 3) rotation by Gram-Schmidt. Differentiable."""
    a, b = x[..., :3], x[..., 3:]
    e1 = torch.nn.functional.normalize(a, dim=-1)
    e2 = torch.nn.functional.normalize(b - (e1 * b).sum(-1, keepdim=True) * e1, dim=-1)
    e3 = torch.linalg.cross(e1, e2, dim=-1)
    return torch.stack([e1, e2, e3], dim=-1)


class PoseVAE(torch.nn.Module):
    """Encoder (J*6 -> mu, logvar of L) and decoder (L -> J rotations)."""

    def __init__(self, joints: int, latent: int = 32, width: int = 512) -> None:
        super().__init__()
        self.joints, self.latent = joints, latent
        act = lambda: torch.nn.LeakyReLU(0.2)  # noqa: E731
        self.enc = torch.nn.Sequential(
            torch.nn.Linear(joints * 6, width), act(), torch.nn.Linear(width, width), act(), torch.nn.Linear(width, 2 * latent)
        )
        self.dec = torch.nn.Sequential(
            torch.nn.Linear(latent, width), act(), torch.nn.Linear(width, width), act(), torch.nn.Linear(width, joints * 6)
        )

    def encode(self, sixd: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, J, 6) -> mu, logvar (B, L)."""
        h = self.enc(sixd.flatten(1))
        return h[:, : self.latent], h[:, self.latent :].clamp(-10, 5)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """(B, L) -> (B, J, 3, 3) rotations."""
        return sixd_to_rotmat(self.dec(z).reshape(z.shape[0], self.joints, 6))


class LearnedPosePrior(PosePrior):
    """The VAE as a :class:`PosePrior` over Anny's full ``body_pose`` (see the module doc)."""

    def __init__(self, model, net: PoseVAE, sigma: float, joint_names: list[str], info: dict | None = None) -> None:
        self.model_joints = list(model.joint_names)
        self.joint_names = list(joint_names)
        self.index = torch.tensor([self.model_joints.index(n) for n in joint_names])
        self.net = net.eval()
        for p in self.net.parameters():
            p.requires_grad_(False)
        self.sigma = float(sigma)
        self.info = info or {}
        self.free = sorted(self.index.tolist())
        mask = torch.ones(len(self.model_joints), dtype=torch.bool)
        mask[self.index] = False
        self.fixed = torch.nonzero(mask).flatten()

    def _rot(self, pose: torch.Tensor) -> torch.Tensor:
        from humanfield.geometry.rotations import rotvec_to_rotmat

        return rotvec_to_rotmat(pose[:, self.index])

    def encode(self, pose: torch.Tensor) -> torch.Tensor:
        R = self._rot(pose.float())
        mu, _ = self.net.encode(torch.cat([R[..., :, 0], R[..., :, 1]], -1))
        return mu

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        from humanfield.geometry.rotations import rotmat_to_rotvec

        R = self.net.decode(z.float())
        pose = torch.zeros(z.shape[0], len(self.model_joints), 3, dtype=z.dtype)
        return pose.index_copy(1, self.index, rotmat_to_rotvec(R).to(z.dtype))

    def log_prob(self, pose: torch.Tensor) -> torch.Tensor:
        dtype = pose.dtype
        R = self._rot(pose.float())
        mu, _ = self.net.encode(torch.cat([R[..., :, 0], R[..., :, 1]], -1))
        rec = ((self.net.decode(mu) - R) ** 2).sum((1, 2, 3))
        return (-0.5 * ((mu**2).sum(-1) + rec / self.sigma**2)).to(dtype)

    def penalty(self, pose: torch.Tensor) -> torch.Tensor:
        lp = self.log_prob(pose)
        return -lp / len(self.joint_names) + (pose[:, self.fixed] ** 2).sum((1, 2))

    def sample(self, count: int, seed: int = 0) -> torch.Tensor:
        g = torch.Generator().manual_seed(int(seed))
        with torch.no_grad():
            return self.decode(torch.randn(count, self.net.latent, generator=g))


def load_pose_prior(model, path: str | pathlib.Path | None = None) -> LearnedPosePrior:
    """The shipped prior (or a checkpoint written by
    :func:`~humanfield.models.pose_prior_train.train_pose_prior`)."""
    from safetensors.torch import load_file

    path = pathlib.Path(path) if path else default_checkpoint()
    if not path.exists():
        raise FileNotFoundError(f"{path}: no pose-prior checkpoint")
    meta_path = path.with_suffix(".json")
    if not meta_path.exists():
        raise FileNotFoundError(f"{meta_path}: the checkpoint's description is missing")
    meta = json.loads(meta_path.read_text())
    cfg = meta["config"]
    net = PoseVAE(len(meta["joint_names"]), cfg["latent"], cfg["width"])
    net.load_state_dict(load_file(str(path)))
    return LearnedPosePrior(model, net, meta["sigma"], meta["joint_names"], info=meta)


class ChainFK(torch.nn.Module):
    """Joint positions of Anny's mean body for rotations of a subset of joints (the others at
    rest): world rotation G_c = G_p D_c (anny's world-aligned local rotations), head
    p_c = p_p + G_p (h_c - h_p). Only the bones on the way to the given end joints are kept.
    Differentiable; used as a training loss in metres."""

    def __init__(self, model, joint_names: list[str], ends: list[str]) -> None:
        super().__init__()
        names = ["root"] + list(model.joint_names)
        parent = list(model.bone_parents)
        heads = model.rest_joints.double()
        keep: set[int] = set()
        for n in list(joint_names) + list(ends):
            j = names.index(n)
            while j >= 0:
                keep.add(j)
                j = parent[j]
        self.order = sorted(keep)
        self.parent = [parent[j] for j in self.order]
        self.slot = {j: k for k, j in enumerate(self.order)}
        self.rot_of = {names.index(n): i for i, n in enumerate(joint_names)}
        self.register_buffer("offset", torch.stack([heads[j] - (heads[parent[j]] if parent[j] >= 0 else heads[j]) for j in self.order]).float())
        self.out = [self.slot[names.index(n)] for n in list(joint_names) + list(ends)]

    def forward(self, R: torch.Tensor) -> torch.Tensor:
        """(B, J, 3, 3) rotations of ``joint_names`` -> (B, K, 3) positions of those joints and
        the ends (root at the origin, no global rotation)."""
        b = R.shape[0]
        eye = torch.eye(3, dtype=R.dtype).expand(b, 3, 3)
        G, P = [], []
        for k, (j, p) in enumerate(zip(self.order, self.parent)):
            if p < 0:
                G.append(eye)
                P.append(torch.zeros(b, 3, dtype=R.dtype))
                continue
            gp, pp = G[self.slot[p]], P[self.slot[p]]
            P.append(pp + gp @ self.offset[k])
            G.append(gp @ R[:, self.rot_of[j]] if j in self.rot_of else gp)
        return torch.stack(P, 1)[:, self.out]


EVAL_JOINT_ENDS = ("finger3-1.L", "finger3-1.R", "toe3-1.L", "toe3-1.R", "eye.L", "eye.R")


def evaluate_pose_prior(model, prior: LearnedPosePrior, split: str = "test", uniform_seed: int = 7, count: int | None = None) -> dict:
    """Held-out figures of a learned prior.

    * ``auc``: ranking AUC of ``log_prob`` between the split's real poses (positives) and as
      many poses of the uniform sampler (:func:`humanfield.body.sample_bodies`, seed
      ``uniform_seed``): the probability that a random real pose scores above a random sampler
      pose (ties count half).
    * ``mpjpe_mm``: real poses encoded and decoded, joint position error on Anny's mean body
      (the bone heads of the modelled joints and of the hands, toes and eyes; root fixed), mean
      and 95th percentile.
    """
    from humanfield.body import BodyParams, sample_bodies
    from humanfield.data.poses import load_pose_set

    ps = load_pose_set(split)
    real = ps.body_pose if count is None else ps.body_pose[:count]
    n = real.shape[0]
    uni = sample_bodies(model, n, seed=uniform_seed).body_pose
    with torch.no_grad():
        lp_real = torch.cat([prior.log_prob(real[i : i + 2048]) for i in range(0, n, 2048)])
        lp_uni = torch.cat([prior.log_prob(uni[i : i + 2048]) for i in range(0, n, 2048)])
        auc = _auc(lp_real, lp_uni)
        rec = torch.cat([prior.decode(prior.encode(real[i : i + 2048])) for i in range(0, n, 2048)])
        # Undriven joints (toes) as in the data: the prior models the others.
        rec[:, prior.fixed] = real[:, prior.fixed]
        names = ["root"] + list(model.joint_names)
        pick = [names.index(j) for j in prior.joint_names + list(EVAL_JOINT_ENDS)]
        errs = []
        for i in range(0, n, 256):
            b = min(256, n - i)
            zeros = torch.zeros(b, 3)
            shape = torch.full((b, model.num_shape), 0.5)
            ja = model(BodyParams(zeros, real[i : i + b], zeros, shape)).joints[:, pick]
            jb = model(BodyParams(zeros, rec[i : i + b], zeros, shape)).joints[:, pick]
            errs.append((ja - jb).norm(dim=-1).mean(-1))
        e = torch.cat(errs) * 1000
    return {
        "split": split,
        "poses": n,
        "auc_vs_uniform_sampler": round(auc, 4),
        "log_prob_median": {"real": round(float(lp_real.median()), 2), "uniform_sampler": round(float(lp_uni.median()), 2)},
        "mpjpe_mm": {"mean": round(float(e.mean()), 2), "p95": round(float(e.quantile(0.95)), 2), "max": round(float(e.max()), 2)},
    }


def _auc(pos: torch.Tensor, neg: torch.Tensor) -> float:
    """Mann-Whitney AUC: P(pos > neg) + P(pos == neg) / 2."""
    allv = torch.cat([pos, neg]).double()
    order = torch.argsort(allv)
    ranks = torch.empty_like(allv)
    ranks[order] = torch.arange(1, len(allv) + 1, dtype=torch.float64)
    # average ranks of ties
    vals, inv, counts = torch.unique(allv, return_inverse=True, return_counts=True)
    sums = torch.zeros(len(vals), dtype=torch.float64).index_add_(0, inv, ranks)
    ranks = (sums / counts)[inv]
    r = ranks[: len(pos)].sum()
    return float((r - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))
