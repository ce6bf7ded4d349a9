"""One solver for every fitter: batched hypotheses, stages as data, objective terms as functions.

A fit is a list of :class:`Stage` s run by :func:`solve` over a :class:`Hypotheses` batch:

* :class:`Hypotheses` holds B candidate bodies at once (orientation, translation, pose as free
  joints or as a pose prior's latent code, a free correction of that code's pose, and shape
  through a sigmoid), each with a label; ``select`` keeps some of them.
* A term is a function ``term(ctx) -> (B,)`` of a :class:`Context` (the hypotheses, their
  ``BodyParams``, the body output computed once per step, the stage's progress, the evidence
  the fitter put in ``ctx.data``). Fitters keep their terms in a dict by name.
* A :class:`Stage` says which parameters move, which terms count with which weights, how many
  Adam steps at which learning rate, when to stop early (the batch's best loss no longer
  improves), and how many hypotheses go on (the lowest losses).

The scan, point-cloud and photo fitters (and the regressor's refinement) are each a choice of
terms and stages; none of them carries its own loop, container or retry logic.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable

import torch

from humanfield.body import BodyParams

Progress = Callable[[str, float], None]
PARAM_NAMES = ("orient", "transl", "pose", "delta", "shape")


class Hypotheses:
    """B candidate bodies optimised together.

    Args:
        model: the body model.
        orient, transl: (B, 3) root rotation vectors and translations (metres).
        pose: (B, J, 3) full poses (only ``free`` joints move; the others stay as given).
        shape: (B, S) phenotypes in (0, 1) (optimised through a logit).
        free: joint indices that move (default: all).
        prior: a pose prior with a latent space: the pose becomes its latent code (VPoser-style)
            and ``delta`` a free per-joint correction of the decoded free joints.
        labels: one name per hypothesis (reports).

    Leaves (all requiring grad): ``orient``, ``transl``, ``pose`` ((B, K, 3) free joints or
    (B, L) latent), ``delta`` ((B, K, 3)), ``logit`` ((B, S)).
    """

    def __init__(self, model, orient, transl, pose, shape, free=None, prior=None, labels=None) -> None:
        b = orient.shape[0]
        self.model = model
        self.free = torch.as_tensor(list(range(model.num_joints)) if free is None else list(free), dtype=torch.long)
        self.prior = prior
        self.base = pose.detach().float().clone()  # joints that do not move keep these values
        self.orient = orient.detach().float().clone().requires_grad_(True)
        self.transl = transl.detach().float().clone().requires_grad_(True)
        if prior is not None:
            with torch.no_grad():
                z = prior.encode(pose.float())
            self.pose = z.detach().clone().requires_grad_(True)
        else:
            self.pose = pose.detach().float()[:, self.free].clone().requires_grad_(True)
        self.delta = torch.zeros(b, len(self.free), 3, requires_grad=True)
        s = shape.detach().float().clamp(0.02, 0.98)
        self.logit = torch.log(s / (1 - s)).clone().requires_grad_(True)
        self.labels = list(labels) if labels is not None else [str(i) for i in range(b)]
        self.tags: dict[str, torch.Tensor] = {}  # per-hypothesis tensors (B, ...) that follow select()
        self.shape_fixed: tuple[torch.Tensor, torch.Tensor] | None = None  # (S,) bool, (S,) values: phenotypes held exactly

    LEAVES = ("orient", "transl", "pose", "delta", "logit")

    @property
    def size(self) -> int:
        return int(self.orient.shape[0])

    @property
    def latent(self) -> bool:
        return self.prior is not None

    def body_pose(self) -> torch.Tensor:
        """(B, J, 3) full pose (differentiable)."""
        if self.prior is not None:
            return self.prior.decode(self.pose).index_add(1, self.free, self.delta)
        return self.base.index_copy(1, self.free, self.pose)

    def shape(self) -> torch.Tensor:
        """(B, S) phenotypes (differentiable), the held ones (``shape_fixed``) at their values."""
        s = torch.sigmoid(self.logit)
        if self.shape_fixed is None:
            return s
        fixed, value = self.shape_fixed
        return torch.where(fixed, value.to(s), s)

    def params(self) -> BodyParams:
        return BodyParams(self.orient, self.body_pose(), self.transl, self.shape(), model=self.model.name)

    def leaves(self, names: tuple[str, ...]) -> dict[str, torch.Tensor]:
        table = {"orient": self.orient, "transl": self.transl, "pose": self.pose, "delta": self.delta, "shape": self.logit}
        for n in names:
            if n not in table:
                raise ValueError(f"unknown parameter {n!r} (available: {', '.join(PARAM_NAMES)})")
        return {n: table[n] for n in names if not (n == "delta" and self.prior is None)}

    def select(self, index) -> "Hypotheses":
        """A new batch holding the hypotheses ``index`` (a list or 1-D tensor), detached."""
        index = torch.as_tensor(index, dtype=torch.long).reshape(-1)
        new = object.__new__(Hypotheses)
        new.model, new.free, new.prior = self.model, self.free, self.prior
        new.base = self.base[index].clone()
        for n in self.LEAVES:
            setattr(new, n, getattr(self, n).detach()[index].clone().requires_grad_(True))
        new.labels = [self.labels[int(i)] for i in index]
        new.tags = {k: v[index] for k, v in self.tags.items()}
        new.shape_fixed = self.shape_fixed
        return new

    def state(self) -> dict[str, torch.Tensor]:
        return {n: getattr(self, n).detach().clone() for n in self.LEAVES}

    def load(self, state: dict[str, torch.Tensor]) -> None:
        with torch.no_grad():
            for n in self.LEAVES:
                getattr(self, n).copy_(state[n])


class Context:
    """What a term sees at one step: ``hyp``, ``params`` (BodyParams), ``output`` (the body
    model's output, computed at first use), ``fraction`` (0 -> 1 through the stage), ``stage``
    (the Stage) and ``data`` (the fitter's evidence and settings, a dict)."""

    def __init__(self, hyp: Hypotheses, stage: "Stage | None", fraction: float, data: dict) -> None:
        self.hyp, self.stage, self.fraction, self.data = hyp, stage, fraction, data
        self.params = hyp.params()
        self._output = None

    def option(self, name: str, default=None):
        """A stage option; a (start, end) pair is interpolated geometrically by ``fraction``
        (graduated non-convexity: e.g. a robust scale that starts wide and ends narrow)."""
        v = self.stage.options.get(name, default) if self.stage is not None else default
        if isinstance(v, tuple) and len(v) == 2:
            a, b = v
            return a * (b / a) ** self.fraction if a > 0 and b > 0 else a + (b - a) * self.fraction
        return v

    @property
    def has_output(self) -> bool:
        """Whether the body model's output was computed this step already (a term that needs a
        few vertices only may compute them itself when it was not)."""
        return self._output is not None

    @property
    def output(self):
        if self._output is None:
            self._output = self.hyp.model(self.params)
        return self._output


Term = Callable[[Context], torch.Tensor]


@dataclasses.dataclass
class Stage:
    """One Adam loop.

    Attributes:
        name: shown in progress and reports.
        params: which parameters move ("orient", "transl", "pose", "delta", "shape").
        terms: term name -> weight (terms with weight 0 are skipped).
        iters: the most Adam steps.
        lr: learning rate; lr_scale: per-parameter multipliers of it.
        eta_min: the cosine schedule's final learning rate, as a fraction of ``lr``.
        patience, tol: stop early once the batch's best loss, averaged over the last
            ``patience`` steps, is no more than ``tol`` (relative) below its average over the
            ``patience`` steps before (None: run every step).
        keep: after the stage, keep this many hypotheses, lowest loss first (None: all).
        options: settings the terms read (``ctx.stage.options``), e.g. a robust scale schedule.
        rank_by: the terms whose sum orders the hypotheses for ``keep`` and the report (None:
            the whole loss). Ranking by the data terms alone keeps a prior from preferring a
            plausible body that explains the data worse.
    """

    name: str
    params: tuple[str, ...]
    terms: dict[str, float]
    iters: int
    lr: float = 0.01
    lr_scale: dict[str, float] = dataclasses.field(default_factory=dict)
    eta_min: float = 0.1
    patience: int | None = None
    tol: float = 1e-3
    keep: int | None = None
    options: dict = dataclasses.field(default_factory=dict)
    rank_by: tuple[str, ...] | None = None


@dataclasses.dataclass
class StageReport:
    """What a stage did: steps run (of ``iters``), per-hypothesis final losses and per-term
    values (weighted, of the hypotheses kept, in rank order), the labels kept, seconds."""

    name: str
    steps: int
    iters: int
    losses: list[float]
    terms: dict[str, list[float]]
    kept: list[str]
    seconds: float

    def to_dict(self) -> dict:
        return {"stage": self.name, "steps": self.steps, "iters": self.iters, "losses": [round(x, 6) for x in self.losses],
                "terms": {k: [round(x, 6) for x in v] for k, v in self.terms.items()}, "kept": self.kept, "seconds": round(self.seconds, 3)}  # fmt: skip


def evaluate(hyp: Hypotheses, terms: dict[str, Term], weights: dict[str, float], data: dict, stage: "Stage | None" = None,
             fraction: float = 1.0) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:  # fmt: skip
    """(B,) total and per-term (B,) weighted values of ``weights``' terms at the current
    parameters (differentiable)."""
    ctx = Context(hyp, stage, fraction, data)
    total = torch.zeros(hyp.size)
    parts = {}
    for name, w in weights.items():
        if w == 0:
            continue
        if name not in terms:
            raise KeyError(f"no term {name!r} (available: {', '.join(sorted(terms))})")
        v = w * terms[name](ctx)
        parts[name] = v
        total = total + v
    return total, parts


def solve(hyp: Hypotheses, stage: Stage, terms: dict[str, Term], data: dict, progress: Progress | None = None) -> tuple[Hypotheses, StageReport]:
    """Run one stage over the batch; returns the hypotheses kept (``stage.keep``, lowest loss
    first; the same object when all are kept and their order unchanged) and its report."""
    t0 = time.perf_counter()
    progress = progress or (lambda name, fraction: None)
    leaves = hyp.leaves(stage.params)
    # Leaves the stage does not move need no gradient: the backward pass then skips them (and
    # a body model may reuse work that depends on them alone, e.g. the rest body of a fixed shape).
    moving = {id(x) for x in leaves.values()}
    frozen = [x for x in (getattr(hyp, n) for n in hyp.LEAVES) if id(x) not in moving and x.requires_grad]
    for x in frozen:
        x.requires_grad_(False)
    try:
        return _solve(hyp, stage, terms, data, progress, leaves, t0)
    finally:
        for x in frozen:
            x.requires_grad_(True)


def _solve(hyp, stage, terms, data, progress, leaves, t0):
    groups = [{"params": [x], "lr": stage.lr * stage.lr_scale.get(n, 1.0)} for n, x in leaves.items()]
    per = torch.zeros(hyp.size)
    parts: dict[str, torch.Tensor] = {}
    best_hist: list[float] = []
    steps = 0
    if groups and stage.iters > 0:
        opt = torch.optim.Adam(groups, fused=True)  # one kernel for all leaves: less per-step overhead
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, max(stage.iters, 1), eta_min=stage.eta_min * stage.lr)
        for it in range(stage.iters):
            opt.zero_grad()
            total, parts = evaluate(hyp, terms, stage.terms, data, stage, it / max(stage.iters - 1, 1))
            total.sum().backward()
            opt.step()
            sched.step()
            per = total.detach()
            steps = it + 1
            progress(stage.name, steps / stage.iters)
            best_hist.append(float(per.min()))
            p = stage.patience
            if p is not None and len(best_hist) >= 2 * p:
                # Losses from random data subsets are noisy: compare means of the last two windows.
                last, before = sum(best_hist[-p:]) / p, sum(best_hist[-2 * p : -p]) / p
                if before - last <= stage.tol * abs(before):
                    progress(stage.name, 1.0)
                    break
    with torch.no_grad():
        per, parts = evaluate(hyp, terms, stage.terms, data, stage, 1.0)
    rank = per if stage.rank_by is None else sum((parts[k] for k in stage.rank_by if k in parts), torch.zeros(hyp.size))
    order = torch.argsort(rank)
    keep = order[: stage.keep] if stage.keep is not None else torch.arange(hyp.size)
    out = hyp if stage.keep is None else hyp.select(keep)
    report = StageReport(stage.name, steps, stage.iters, [float(per[i]) for i in keep], {k: [float(v[i]) for i in keep] for k, v in parts.items()},
                         [hyp.labels[int(i)] for i in keep], time.perf_counter() - t0)  # fmt: skip
    return out, report


def run_stages(hyp: Hypotheses, stages: list[Stage], terms: dict[str, Term], data: dict, progress: Progress | None = None) -> tuple[Hypotheses, list[StageReport]]:
    """Run ``stages`` in order; returns the final hypotheses and every stage's report."""
    reports = []
    for st in stages:
        hyp, rep = solve(hyp, st, terms, data, progress)
        reports.append(rep)
    return hyp, reports


def rotation_angle(R1: torch.Tensor, R2: torch.Tensor) -> float:
    """Angle (radians) of the rotation between two rotation matrices."""
    c = (float(torch.trace(R1.double() @ R2.double().T)) - 1) / 2
    return math.acos(max(-1.0, min(1.0, c)))
