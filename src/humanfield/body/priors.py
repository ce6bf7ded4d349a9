"""Pose and shape priors for fitting: keep bodies inside the ranges the sampler draws from."""

from __future__ import annotations

import torch

from humanfield.body.sampler import hinge_limits, pose_limits


class PosePrior:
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
    """

    def __init__(self, model, rest_weight: float = 0.01, widen: float = 1.0) -> None:
        if widen < 1.0:
            raise ValueError("widen must be at least 1")
        idx, lo, hi = pose_limits(model)
        self.ball = torch.tensor(idx)
        self.lo, self.hi = lo * widen, hi * widen
        hinges = hinge_limits(model)
        self.hinge = torch.tensor([h[0] for h in hinges])
        self.axis = torch.stack([h[1] for h in hinges])
        self.amin = torch.tensor([h[2] for h in hinges])
        self.amax = torch.tensor([h[3] for h in hinges]) * min(widen, 1.15)
        self.free = sorted(set(idx) | set(self.hinge.tolist()))
        mask = torch.ones(model.num_joints, dtype=torch.bool)
        mask[self.free] = False
        self.fixed = torch.nonzero(mask).flatten()
        self.rest_weight = rest_weight

    def __call__(self, pose: torch.Tensor) -> torch.Tensor:
        """(B,) penalty of a (B, J, 3) pose. Differentiable."""
        lo, hi = self.lo.to(pose), self.hi.to(pose)
        ball = pose[:, self.ball]
        e = (torch.relu(lo - ball) ** 2 + torch.relu(ball - hi) ** 2).sum((1, 2))
        h = pose[:, self.hinge]
        axis = self.axis.to(pose)
        angle = (h * axis).sum(-1)
        off = h - angle[..., None] * axis
        e = e + (torch.relu(self.amin.to(pose) - angle) ** 2 + torch.relu(angle - self.amax.to(pose)) ** 2).sum(1)
        e = e + (off**2).sum((1, 2))
        e = e + (pose[:, self.fixed] ** 2).sum((1, 2))
        return e + self.rest_weight * (pose[:, self.free] ** 2).sum((1, 2))


def shape_prior(shape: torch.Tensor, centre: float = 0.5) -> torch.Tensor:
    """(B,) weak squared pull of phenotypes (B, S) towards ``centre``; ranges are enforced by
    the fitters' sigmoid parameterisation."""
    return ((shape - centre) ** 2).sum(-1)
