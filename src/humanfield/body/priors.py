"""Pose and shape priors for fitting.

:class:`PosePrior` is the interface every pose prior offers (the fitters take any of them):
``log_prob`` (a score, higher for more plausible poses), ``penalty`` (what a fitter adds to its
loss, >= 0, differentiable), ``sample``, and ``encode`` / ``decode`` where the prior has a
latent space. Two implementations:

* :class:`HandSetPosePrior`: zero inside the sampler's hand-set joint ranges (below);
* ``humanfield.models.pose_prior.LearnedPosePrior``: a VAE trained on real motion (CMU mocap).
"""

from __future__ import annotations

import abc
import dataclasses
import functools

import torch

from humanfield.body.sampler import hinge_limits, pose_limits


class PosePrior(abc.ABC):
    """A prior over body poses (B, J, 3) of rotation vectors (``body_pose`` of ``BodyParams``).

    Attributes:
        free: joint indices a fitter should optimise (the others stay at rest).
    """

    free: list[int]

    @abc.abstractmethod
    def log_prob(self, pose: torch.Tensor) -> torch.Tensor:
        """(B,) plausibility score of (B, J, 3) poses, up to a constant. Differentiable."""

    @abc.abstractmethod
    def penalty(self, pose: torch.Tensor) -> torch.Tensor:
        """(B,) non-negative fitting penalty of (B, J, 3) poses. Differentiable."""

    def __call__(self, pose: torch.Tensor) -> torch.Tensor:
        return self.penalty(pose)

    @abc.abstractmethod
    def sample(self, count: int, seed: int = 0) -> torch.Tensor:
        """(count, J, 3) poses drawn from the prior, reproducibly by seed."""

    def encode(self, pose: torch.Tensor) -> torch.Tensor:
        """(B, L) latent code of (B, J, 3) poses, where the prior has a latent space."""
        raise NotImplementedError(f"{type(self).__name__} has no latent space")

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        """(B, J, 3) poses of (B, L) latent codes, where the prior has a latent space."""
        raise NotImplementedError(f"{type(self).__name__} has no latent space")


class HandSetPosePrior(PosePrior):
    """Penalty on a pose (B, J, 3) of rotation vectors that is zero inside plausible ranges.

    * Ball joints (hips, shoulders, spine, neck, wrists, ankles, clavicles): squared excess
      over the sampler's per-component box.
    * Hinges (elbows, knees): squared excess of the angle along the hinge axis over its
      flexion range, plus the squared off-axis rotation.
    * Every other joint (fingers, face, toes): squared rotation (they stay at rest unless the
      data insists).
    * A small squared norm on all fitted joints breaks ties towards the rest pose.

    ``free`` lists the joint indices a fitter optimises: the ball joints and hinges.
    ``widen`` > 1 scales the ball boxes about the rest pose and the hinges' flexion range (up to
    15 %), for real people who go past the sampler's ranges (a crouch flexes the hips ~2 rad,
    the sampler draws up to 1.4).
    ``extra_limits`` (joint indices, lo (K, 3), hi (K, 3)), e.g. the ranges of real motion
    (``humanfield.data.poses.motion_limits``): each box becomes the smallest box holding both
    (a joint with no hand-set box gets this one and becomes free); for a hinge the box is of its
    rotation off the hinge axis, which then costs only its excess over the box (it is at least
    +-0.15 rad).
    """

    def __init__(self, model, rest_weight: float = 0.01, widen: float = 1.0,
                 extra_limits: tuple[list[int], torch.Tensor, torch.Tensor] | None = None) -> None:  # fmt: skip
        if widen < 1.0:
            raise ValueError("widen must be at least 1")
        idx, lo, hi = pose_limits(model)
        lo, hi = lo * widen, hi * widen
        hinges = hinge_limits(model)
        # Off the hinge axis: squared (0 to 0.15 rad free) unless real motion's box says more.
        hinge_ids = [h[0] for h in hinges]
        self.off_lo = torch.full((len(hinges), 3), -0.15)
        self.off_hi = torch.full((len(hinges), 3), 0.15)
        self.off_box = torch.zeros(len(hinges), dtype=torch.bool)
        if extra_limits is not None:
            lo, hi = lo.clone(), hi.clone()
            for j, elo, ehi in zip(extra_limits[0], extra_limits[1].to(lo), extra_limits[2].to(hi)):
                if j in hinge_ids:
                    k = hinge_ids.index(j)
                    self.off_lo[k], self.off_hi[k] = torch.minimum(self.off_lo[k], elo), torch.maximum(self.off_hi[k], ehi)
                    self.off_box[k] = True
                elif j in idx:
                    k = idx.index(j)
                    lo[k], hi[k] = torch.minimum(lo[k], elo), torch.maximum(hi[k], ehi)
                else:
                    idx = idx + [j]
                    lo, hi = torch.cat([lo, elo[None]]), torch.cat([hi, ehi[None]])
        self.ball = torch.tensor(idx)
        self.lo, self.hi = lo, hi
        self.hinge = torch.tensor([h[0] for h in hinges])
        self.axis = torch.stack([h[1] for h in hinges])
        self.amin = torch.tensor([h[2] for h in hinges])
        self.amax = torch.tensor([h[3] for h in hinges]) * min(widen, 1.15)
        self.free = sorted(set(idx) | set(self.hinge.tolist()))
        mask = torch.ones(model.num_joints, dtype=torch.bool)
        mask[self.free] = False
        self.fixed = torch.nonzero(mask).flatten()
        self.rest_weight = rest_weight
        self._model = model

    def log_prob(self, pose: torch.Tensor) -> torch.Tensor:
        """Minus the penalty (an unnormalised log density that is flat inside the ranges)."""
        return -self.penalty(pose)

    def sample(self, count: int, seed: int = 0) -> torch.Tensor:
        """The sampler's poses (uniform inside the ranges, ``widen`` not applied)."""
        from humanfield.body.sampler import sample_bodies

        return sample_bodies(self._model, count, seed=seed).body_pose

    def penalty(self, pose: torch.Tensor) -> torch.Tensor:
        """(B,) penalty of a (B, J, 3) pose. Differentiable."""
        lo, hi = self.lo.to(pose), self.hi.to(pose)
        ball = pose[:, self.ball]
        e = (torch.relu(lo - ball) ** 2 + torch.relu(ball - hi) ** 2).sum((1, 2))
        h = pose[:, self.hinge]
        axis = self.axis.to(pose)
        angle = (h * axis).sum(-1)
        off = h - angle[..., None] * axis
        e = e + (torch.relu(self.amin.to(pose) - angle) ** 2 + torch.relu(angle - self.amax.to(pose)) ** 2).sum(1)
        box = torch.relu(self.off_lo.to(pose) - off) ** 2 + torch.relu(off - self.off_hi.to(pose)) ** 2
        e = e + torch.where(self.off_box.to(pose.device)[:, None], box, off**2).sum((1, 2))
        e = e + (pose[:, self.fixed] ** 2).sum((1, 2))
        return e + self.rest_weight * (pose[:, self.free] ** 2).sum((1, 2))


def shape_prior(shape: torch.Tensor, centre: float = 0.5) -> torch.Tensor:
    """(B,) weak squared pull of phenotypes (B, S) towards ``centre``; ranges are enforced by
    the fitters' sigmoid parameterisation."""
    return ((shape - centre) ** 2).sum(-1)


ADULT_AGE_YEARS = 35.0  # the photo prior's age when nobody says: an adult


@dataclasses.dataclass(frozen=True)
class PhenotypePrior:
    """A Gaussian prior over a body model's phenotypes, from Anny's own population model.

    Attributes:
        names: the phenotype names (the model's ``shape_names``).
        centre: (S,) prior means (Anny's 0..1 units).
        std: (S,) prior spreads (inf: no prior).
        fixed: (S,) bool, the phenotypes a user gave (kept exactly at ``centre``).
        source: per phenotype "user", "prior" or "photo" (what decides it in a fit).
    """

    names: tuple[str, ...]
    centre: torch.Tensor
    std: torch.Tensor
    fixed: torch.Tensor
    source: tuple[str, ...]

    def with_estimate(self, value: torch.Tensor, std: torch.Tensor, label: str) -> "PhenotypePrior":
        """This prior with the "prior" phenotypes whose estimate ``value`` (S,) has a measured
        error ``std`` (S,) below the prior's spread replaced by that estimate (source
        ``label``); the others, and the user's, as they were. ``value`` must be the posterior
        of an estimator trained on the same population (a learned regressor), not a second
        independent measurement: it replaces the prior rather than multiplying it."""
        use = torch.tensor([src == "prior" for src in self.source]) & ~self.fixed & (std < self.std)
        if not bool(use.any()):
            return self
        centre = torch.where(use, value.to(self.centre), self.centre)
        spread = torch.where(use, std.to(self.std), self.std)
        source = tuple(label if u else src for u, src in zip(use.tolist(), self.source))
        return dataclasses.replace(self, centre=centre, std=spread, source=source)

    def penalty(self, shape: torch.Tensor) -> torch.Tensor:
        """(B,) sum of squared standardised deviations of (B, S) phenotypes (fixed and unprior'd
        ones excluded). Differentiable."""
        w = torch.where(torch.isfinite(self.std) & ~self.fixed, 1.0 / self.std.clamp_min(1e-6) ** 2, torch.zeros_like(self.std))
        return (w.to(shape) * (shape - self.centre.to(shape)) ** 2).sum(-1)

    def apply(self, shape: torch.Tensor) -> torch.Tensor:
        """(B, S) phenotypes with the fixed ones replaced by their given values."""
        return torch.where(self.fixed.to(shape.device), self.centre.to(shape), shape)

    def report(self) -> dict:
        return {n: s for n, s in zip(self.names, self.source)}


@functools.lru_cache(maxsize=2)
def shape_distribution(base):
    """Anny's population model (``anny.shape_distribution.SimpleShapeDistribution``) of an Anny
    model (``AnnyBody._model(torch.float64)``), built once."""
    import anny.shape_distribution

    return anny.shape_distribution.SimpleShapeDistribution(base)


def anny_age(model, years: float) -> float:
    """Anny's age phenotype (0..1) of an age in years (its own morphological-age mapping)."""
    dist = shape_distribution(model._model(torch.float64))
    return float(dist.morphological_age_mapping.morphological_to_anny_age(torch.tensor([float(years)], dtype=torch.float64)).clamp(0, 1)[0])


def phenotype_prior(model, gender: float | None = None, age_years: float | None = None, photo: tuple[str, ...] = ("age", "height", "proportions"),
                    age_std: float = 0.25, gender_std: float = 0.15) -> PhenotypePrior:  # fmt: skip
    """The population's prior over phenotypes for a photo fit (issue 35).

    Given ``gender`` (Anny's 0 = male .. 1 = female) and ``age_years`` when the user knows them
    (then kept exactly), else an androgynous 0.5 (spread ``gender_std``) and an adult of
    :data:`ADULT_AGE_YEARS` (spread ``age_std`` in Anny's units): muscle, weight, height and
    proportions centred on the means of Anny's WHO-calibrated Beta distributions given that age
    (the average of the boys' and girls' tables for an unknown gender, the one side's for a
    given one), spread by their standard deviations. Phenotypes in ``photo`` are decided by the
    photo (no prior beyond the ranges); the others ("prior") keep the prior's pull: clothes hide
    muscle and weight, and a single photo says little of gender. Models without Anny's six
    phenotypes (local modifiers) get no prior on the extra ones.
    """
    names = tuple(model.shape_names)
    S = len(names)
    centre = torch.full((S,), 0.5)
    std = torch.full((S,), float("inf"))
    fixed = torch.zeros(S, dtype=torch.bool)
    source = ["photo"] * S
    dist = shape_distribution(model._model(torch.float64))
    a = anny_age(model, age_years if age_years is not None else ADULT_AGE_YEARS)
    age_t = torch.tensor([a], dtype=torch.float64)
    g = 0.5 if gender is None else float(gender)
    means, stds = {}, {}
    for key in ("height", "weight", "muscle", "proportions"):
        parts = []
        for side, share in (("boys", 1.0 - g), ("girls", g)):
            if share <= 0:
                continue
            b = getattr(dist, f"{side}_conditional_{key}_distribution").get_torch_distribution(age_t)
            parts.append((share, float(b.mean[0]), float(b.variance[0])))
        tot = sum(p[0] for p in parts)
        m = sum(p[0] * p[1] for p in parts) / tot
        var = sum(p[0] * (p[2] + (p[1] - m) ** 2) for p in parts) / tot
        means[key], stds[key] = m, var**0.5
    for i, n in enumerate(names):
        if n == "gender":
            centre[i], std[i] = g, gender_std
            if gender is not None:
                fixed[i], source[i] = True, "user"
        elif n == "age":
            centre[i], std[i] = a, age_std
            if age_years is not None:
                fixed[i], source[i] = True, "user"
        elif n in means:
            centre[i], std[i] = means[n], stds[n]
        else:
            continue
        if not fixed[i]:
            source[i] = "photo" if n in photo else "prior"
            if n in photo and n != "age":
                std[i] = float("inf")
    return PhenotypePrior(names, centre, std, fixed, tuple(source))
