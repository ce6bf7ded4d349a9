"""Fit the body to a scan or a point cloud in any frame: initialisation, then staged fitting.

Stages (each an Adam loop over BodyParams):

0. **Frame**: units from the extent, candidate up axes and facing directions, each scored by
   a quick rigid Chamfer alignment of a height-matched template; the best ``starts`` go on.
1. **Global**: orientation, translation and shape against a symmetric Chamfer (k-d trees).
2. **Pose and shape**: the same plus the pose, with pose and shape priors; the best start wins.
3. **All** (imGHUM eqs. 2-5): |S(v_i)| + ||grad S(v_i) - n_i|| over data samples through the
   body's exact field, the sign terms, a point-to-plane body-to-data term (full scans only), and
   the priors. Partial clouds never penalise body parts the sensor did not see.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable

import torch

from humanfield.body import BodyParams
from humanfield.body.priors import HandSetPosePrior, PosePrior, shape_prior
from humanfield.fields import MeshField
from humanfield.fit.objectives import robust, sample_gamma, sign_terms, surface_terms
from humanfield.geometry.rotations import rotvec_to_rotmat
from humanfield.geometry.transform import Similarity, rotation_about
from humanfield.observe.scan import Observation3D

Progress = Callable[[str, float], None]


@dataclasses.dataclass
class FitConfig:
    """Options of :func:`fit_body`.

    Attributes:
        partial: the data shows one side only (a depth view): no body-to-data terms.
        starts: frame hypotheses carried into the pose stage (the best one is kept).
        iters_global, iters_pose, iters_full: Adam steps per stage.
        samples: data points per step in the full stage; chamfer_points in the others.
        robust_scale: Geman-McClure scale (m) for data distances; None = plain L1 (scans).
        units: force the data's units ("m", "cm", "mm") instead of guessing.
        up: force the data's up axis ("x", "y", "z", "-x", "-y", "-z").
        seed: for the data subsets and the sign-term offsets.
        viewpoint: the sensor position in the data frame (single-view clouds; a depth
            camera's own frame has it at the origin): normals are turned towards it, and body
            parts facing it must be near the data (the ones facing away are never penalised).
        retry_above, retries: when the mean data-to-body distance after the full stage
            exceeds ``retry_above`` metres (a wrong basin), the next frame hypotheses are tried
            (up to ``retries`` more) and the closest fit is kept.
        clothing: the data may be dressed: the body may lie inside it but not outside, so
            data-to-body distances outside the body and body-to-data distances inside the
            data count only ``clothing_weight``.
        w_pose, w_pose_learned: weight of the hand-set pose prior's penalty, and of a learned
            prior's in its place (``pose_prior`` of :func:`fit_body`; 1e-4 chosen on 4
            validation-subject mocap scans: PVE 69 mm mean against 86 mm hand-set and 92 mm at
            1e-3, the means dominated by wrong-basin failures).
        body_field: the body's field in the full stage's data terms: "exact" (``MeshField``
            of the posed mesh) or "neural" (the imGHUM network, ``NeuralField``; smooth
            everywhere, at the network's accuracy).
    """

    partial: bool = False
    starts: int = 2
    iters_global: int = 20
    iters_pose: int = 150
    iters_full: int = 100
    samples: int = 3000
    chamfer_points: int = 3000
    robust_scale: float | None = None
    units: str | None = None
    up: str | None = None
    seed: int = 0
    clothing: bool = False
    clothing_weight: float = 0.2
    viewpoint: tuple[float, float, float] | None = None
    retry_above: float = 0.006
    retries: int = 2
    body_field: str = "exact"
    w_normal: float = 0.05
    w_sign: float = 0.05
    w_pose: float = 0.02
    w_pose_learned: float = 1e-4
    w_shape: float = 0.0005


@dataclasses.dataclass
class FitResult:
    """A fitted body.

    Attributes:
        params: body parameters in the body world (metres, Z up).
        to_body: data frame -> body world (the data's units and axes undone).
        vertices: (V, 3) fitted body vertices, body world.
        faces: (F, 3).
        report: seconds per stage, losses, the chosen frame and its candidates.
    """

    params: BodyParams
    to_body: Similarity
    vertices: torch.Tensor
    faces: torch.Tensor
    report: dict


_UNITS = {"m": 1.0, "cm": 0.01, "mm": 0.001}
_AXES = {"x": (1, 0, 0), "y": (0, 1, 0), "z": (0, 0, 1)}


def guess_units(extent: float) -> str:
    """Units of a person-sized object from its largest extent: humans are 0.4-2.5 m."""
    if extent < 5.0:
        return "m"
    if extent < 400.0:
        return "cm"
    return "mm"


def _rotation_to_z(up: torch.Tensor) -> torch.Tensor:
    """A rotation taking the unit vector ``up`` to +Z (float64)."""
    z = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    up = torch.nn.functional.normalize(up.double(), dim=0)
    axis = torch.linalg.cross(up, z)
    s, c = float(axis.norm()), float(up @ z)
    if s < 1e-9:
        return torch.eye(3, dtype=torch.float64) if c > 0 else rotation_about((1, 0, 0), math.pi)
    return rotation_about(axis, math.atan2(s, c))


class _Template:
    """The rest-pose body at a few heights, for scoring frame hypotheses cheaply."""

    def __init__(self, model) -> None:
        p = model.neutral_params(9)
        ages = [0.3, 0.45, 0.6, 0.75, 0.85, 0.6, 0.6, 0.6, 0.6]
        heights = [0.5, 0.5, 0.5, 0.5, 0.5, 0.0, 0.25, 0.75, 1.0]
        p.shape[:, model.shape_names.index("age")] = torch.tensor(ages)
        p.shape[:, model.shape_names.index("height")] = torch.tensor(heights)
        with torch.no_grad():
            v = model(p).vertices.double()
        self.shapes = p.shape.double()
        self.vertices = v
        self.heights = v[..., 2].amax(1) - v[..., 2].amin(1)

    def nearest(self, height: float) -> int:
        return int((self.heights - height).abs().argmin())

    def nearest_shape(self, shape: torch.Tensor) -> int:
        return int((self.shapes - shape.double()).norm(dim=-1).argmin())


def _subsample(x: torch.Tensor, n: int, g: torch.Generator) -> torch.Tensor:
    if x.shape[0] <= n:
        return x
    return x[torch.randperm(x.shape[0], generator=g)[:n]]


def _chamfer(a: torch.Tensor, b: torch.Tensor, one_sided: bool = False, scale: float | None = None) -> torch.Tensor:
    """Mean robust nearest-neighbour distance a->b (+ b->a unless one_sided), via cdist."""
    d = torch.cdist(a, b)
    ab = robust(d.min(dim=1).values, scale).mean()
    if one_sided:
        return ab
    return ab + robust(d.min(dim=0).values, scale).mean()


def frame_candidates(obs: Observation3D, model, config: FitConfig, template: _Template) -> list[tuple[float, Similarity, int, str]]:
    """Scored data->body frame hypotheses, best first: (score, frame, template index, label)."""
    g = torch.Generator().manual_seed(config.seed)
    pts = obs.points.double()
    ext = pts.amax(0) - pts.amin(0)
    units = config.units or guess_units(float(ext.max()))
    if units not in _UNITS:
        raise ValueError(f"units must be one of {', '.join(_UNITS)}, got {units!r}")
    scale = _UNITS[units]
    if config.up:
        name = config.up.lower().lstrip("+-")
        if name not in _AXES:
            raise ValueError(f"up must be x, y or z (optionally signed), got {config.up!r}")
        sign = -1.0 if config.up.startswith("-") else 1.0
        ups = [(sign * torch.tensor(_AXES[name], dtype=torch.float64), config.up)]
    else:
        ups = []
        for k, name in enumerate("xyz"):
            if ext[k] >= 0.7 * ext.max():
                for sign in (1.0, -1.0):
                    ups.append((sign * torch.tensor(_AXES[name], dtype=torch.float64), ("+" if sign > 0 else "-") + name))
    sub = _subsample(pts * scale, 600, g)
    frames, shapes, labels = [], [], []
    for up, label in ups:
        R_up = _rotation_to_z(up)
        q = sub @ R_up.T
        height = float(q[:, 2].max() - q[:, 2].min())
        ti = template.nearest(height)
        for yaw in [45.0 * k for k in range(8)]:
            R = rotation_about((0, 0, 1), math.radians(yaw)) @ R_up
            qq = sub @ R.T
            tv = template.vertices[ti]
            t = (tv.amax(0) + tv.amin(0)) / 2 - (qq.amax(0) + qq.amin(0)) / 2
            frames.append(Similarity(scale, R, t))
            shapes.append(template.shapes[ti])
            labels.append(f"units {units}, up {label}, yaw {yaw:.0f}")
    data = [f.apply(sub / scale) for f in frames]
    # Phase 1, rigid (cheap, all hypotheses); phase 2, a short pose-aware fit of the best 8.
    rigid = _rigid_scores(data, torch.stack([template.vertices[template.nearest_shape(sh)] for sh in shapes]), g)
    keep = sorted(range(len(frames)), key=lambda i: rigid[i])[:8]
    views = None
    if config.viewpoint is not None:
        vp = torch.tensor(config.viewpoint, dtype=torch.float64)
        views = torch.stack([frames[i].apply(vp) for i in keep]).float()
    scores, states = _quick_fits(model, [data[i] for i in keep], torch.stack([shapes[i] for i in keep]), config, g, views=views)
    out = sorted(zip(scores, keep, states), key=lambda x: x[0])
    return [(sc, frames[i], st, labels[i]) for sc, i, st in out]


def _rigid_scores(data: list[torch.Tensor], templates: torch.Tensor, g: torch.Generator, steps: int = 25) -> list[float]:
    """Robust Chamfer after a batched rigid refinement of each hypothesis (B, N, 3) against
    its template (B, V, 3)."""
    x = torch.stack(data).float()
    tv = templates.float()[:, torch.randperm(templates.shape[1], generator=g)[:600]]
    b = x.shape[0]
    w = torch.zeros(b, 3, requires_grad=True)
    t = torch.zeros(b, 1, 3, requires_grad=True)
    opt = torch.optim.Adam([w, t], lr=0.03)
    for _ in range(steps):
        opt.zero_grad()
        y = x @ rotvec_to_rotmat(w).transpose(1, 2) + t
        d = torch.cdist(y, tv)
        per = robust(d.min(dim=2).values, 0.1).mean(1) + robust(d.min(dim=1).values, 0.1).mean(1)
        per.sum().backward()
        opt.step()
    return [float(v) for v in per.detach()]


def _visible_term(v: torch.Tensor, faces: torch.Tensor, idx: torch.Tensor, view: torch.Tensor, x: torch.Tensor, scale: float) -> torch.Tensor:
    """(B,) mean robust distance from the body vertices ``idx`` that face the sensor ``view``
    (B, 3) to the data x (B, N, 3): what the sensor should have seen must be in the data."""
    from humanfield.geometry import vertex_normals

    n = vertex_normals(v, faces)[:, idx]
    vs = v[:, idx]
    facing = ((n * (view[:, None] - vs)).sum(-1) > 0).to(vs.dtype).detach()
    d = torch.cdist(vs, x).min(dim=2).values
    return (facing * robust(d, scale)).sum(1) / facing.sum(1).clamp_min(1)


def _quick_fits(
    model, data: list[torch.Tensor], shapes: torch.Tensor, config: FitConfig, g: torch.Generator, iters: int = 30,
    views: torch.Tensor | None = None, prior: PosePrior | None = None,
) -> tuple[list[float], list]:
    """Score frame hypotheses by a short batched fit each (orientation, translation, pose and
    shape against a robust symmetric Chamfer): rigid scores cannot tell a posed person's
    facing, a little pose freedom can. Returns the final loss of each hypothesis."""
    prior = prior or HandSetPosePrior(model)
    w_pose = _prior_weight(prior, config)
    b = len(data)
    x = torch.stack(data).float()  # (B, N, 3)
    vidx = torch.randperm(model.faces.max().item() + 1, generator=g)[:800]
    orient = torch.zeros(b, 3, requires_grad=True)
    transl = torch.zeros(b, 3, requires_grad=True)
    pose = torch.zeros(b, len(prior.free), 3, requires_grad=True)
    s0 = shapes.float().clamp(0.02, 0.98)
    logit = torch.log(s0 / (1 - s0)).clone().requires_grad_(True)
    free = torch.tensor(prior.free)
    opt = torch.optim.Adam([{"params": [orient, logit, pose], "lr": 0.03}, {"params": [transl], "lr": 0.015}])
    for _ in range(iters):
        opt.zero_grad()
        full = torch.zeros(b, model.num_joints, 3).index_copy(1, free, pose)
        vall = model(BodyParams(orient, full, transl, torch.sigmoid(logit))).vertices
        v = vall[:, vidx]
        d = torch.cdist(x, v)
        per = robust(d.min(dim=2).values, 0.05).mean(1)
        if not config.partial:
            per = per + robust(d.min(dim=1).values, 0.05).mean(1)
        elif views is not None:
            per = per + _visible_term(vall, model.faces, vidx, views, x, 0.05)
        loss = per + w_pose * prior(full)
        loss.sum().backward()
        opt.step()
    # full (1, J, 3) poses: the fit that continues may free another set of joints (its prior's)
    full = torch.zeros(b, model.num_joints, 3).index_copy(1, free, pose.detach())
    states = [[orient[i : i + 1].detach().clone(), transl[i : i + 1].detach().clone(), full[i : i + 1].clone(), logit[i : i + 1].detach().clone()] for i in range(b)]
    return [float(v) for v in per.detach()], states


class _Params:
    """Optimised leaves -> BodyParams (free joints only; shape through a sigmoid)."""

    def __init__(self, model, prior: PosePrior, shape: torch.Tensor, frame_rot: torch.Tensor | None = None) -> None:
        self.model = model
        self.free = torch.tensor(prior.free)
        self.orient = torch.zeros(1, 3, requires_grad=True)
        self.transl = torch.zeros(1, 3, requires_grad=True)
        self.pose = torch.zeros(1, len(prior.free), 3, requires_grad=True)
        s = shape.float().clamp(0.02, 0.98)
        self.logit = torch.log(s / (1 - s)).reshape(1, -1).clone().requires_grad_(True)

    def params(self) -> BodyParams:
        pose = torch.zeros(1, self.model.num_joints, 3).index_put((torch.zeros_like(self.free), self.free), self.pose[0])
        return BodyParams(self.orient, pose, self.transl, torch.sigmoid(self.logit))

    def groups(self, stage: str, lr: float = 0.01) -> list[dict]:
        g = [{"params": [self.orient], "lr": lr}, {"params": [self.transl], "lr": 0.5 * lr}, {"params": [self.logit], "lr": 2 * lr}]
        if stage != "global":
            g.append({"params": [self.pose], "lr": 2 * lr})
        return g

    def state(self) -> list[torch.Tensor]:
        return [x.detach().clone() for x in (self.orient, self.transl, self.pose, self.logit)]

    def load(self, state: list[torch.Tensor]) -> None:
        """Load a saved state; its pose may be the free joints' (1, K, 3) or a full (1, J, 3)."""
        with torch.no_grad():
            for x, v in zip((self.orient, self.transl, self.pose, self.logit), state):
                if x is self.pose and v.shape[1] != x.shape[1]:
                    v = v[:, self.free]
                x.copy_(v)


def fit_body(
    model,
    obs: Observation3D,
    config: FitConfig = FitConfig(),
    progress: Progress | None = None,
    on_stage: Callable[[str, BodyParams, Similarity], None] | None = None,
    pose_prior: PosePrior | None = None,
) -> FitResult:
    """Fit ``model`` to a scan or point cloud ``obs`` (any frame and units). See module doc.

    ``pose_prior``: any :class:`~humanfield.body.priors.PosePrior` (default: the hand-set one);
    a learned prior is weighted by ``config.w_pose_learned``.

    ``on_stage(name, params, frame)`` is called after each stage (for inspection)."""
    from scipy.spatial import cKDTree

    progress = progress or (lambda stage, f: None)
    t_start = time.perf_counter()
    seconds: dict[str, float] = {}
    g = torch.Generator().manual_seed(config.seed)
    template = _Template(model)
    cands = frame_candidates(obs, model, config, template)
    seconds["frame"] = time.perf_counter() - t_start
    prior = pose_prior or HandSetPosePrior(model)
    w_pose = _prior_weight(prior, config)
    faces = model.faces
    report: dict = {"candidates": [{"frame": c[3], "score": c[0]} for c in cands[:8]]}

    def data_in(frame: Similarity):
        pts = frame.apply(obs.points.double()).float()
        nrm = frame.apply_vectors(obs.normals.double()).float() if obs.normals is not None else None
        if nrm is not None and config.viewpoint is not None and obs.mesh is None:
            vp = frame.apply(torch.tensor(config.viewpoint, dtype=torch.float64)).float()
            nrm = torch.where(((nrm * (vp - pts)).sum(-1) < 0)[:, None], -nrm, nrm)
        return pts, nrm

    def view_in(frame: Similarity):
        if config.viewpoint is None:
            return None
        return frame.apply(torch.tensor(config.viewpoint, dtype=torch.float64)).float()[None]

    vert_idx = torch.randperm(faces.max().item() + 1, generator=g)[: config.chamfer_points]

    view = None

    def chamfer_loss(p: _Params, pts: torch.Tensor, tree) -> tuple[torch.Tensor, object]:
        out = model(p.params())
        v = out.vertices[0]
        sub_d = pts[torch.randint(pts.shape[0], (config.chamfer_points,), generator=g)]
        # data -> body: nearest body vertex (indices from a k-d tree, distances in torch).
        _, i = cKDTree(v.detach().numpy()).query(sub_d.numpy())
        loss = robust((sub_d - v[torch.from_numpy(i)]).norm(dim=-1), config.robust_scale or 0.05).mean()
        if not config.partial:
            vs = v[vert_idx]
            _, j = tree.query(vs.detach().numpy())
            loss = loss + robust((vs - pts[torch.from_numpy(j)]).norm(dim=-1), config.robust_scale or 0.05).mean()
        elif view is not None:
            loss = loss + _visible_term(out.vertices, faces, vert_idx, view, sub_d[None], config.robust_scale or 0.05)[0]
        return loss, out

    def run(p: _Params, stage: str, iters: int, pts, nrm, tree, label: str) -> float:
        opt = torch.optim.Adam(p.groups(stage))
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, iters, eta_min=0.1 * 0.01)
        last = float("nan")
        for it in range(iters):
            opt.zero_grad()
            params = p.params()
            if stage == "full":
                loss = full_loss(p, params, pts, nrm, tree)
            else:
                loss, _ = chamfer_loss(p, pts, tree)
            if stage != "global":
                loss = loss + w_pose * prior(params.body_pose).sum()
            loss = loss + config.w_shape * shape_prior(params.shape).sum()
            loss.backward()
            opt.step()
            sched.step()
            last = float(loss.detach())
            progress(label, (it + 1) / iters)
        return last

    if config.body_field not in ("exact", "neural"):
        raise ValueError(f"body_field must be 'exact' or 'neural', got {config.body_field!r}")
    network = None
    if config.body_field == "neural":
        from humanfield.fields import NeuralField
        from humanfield.models.imghum import ImGHUM, default_checkpoint

        network = ImGHUM.load(default_checkpoint()).requires_grad_(False)

    def full_loss(p: _Params, params: BodyParams, pts, nrm, tree) -> torch.Tensor:
        out = model(params)
        v = out.vertices[0]
        if network is not None:
            field = NeuralField(params, model, network=network, output=out)
        else:
            field = MeshField(v, faces)
        idx = torch.randint(pts.shape[0], (config.samples,), generator=g)
        sp, sn = pts[idx], None if nrm is None else nrm[idx]
        w_out = config.clothing_weight if config.clothing else 1.0
        dist, normal = surface_terms(field, sp, sn, config.robust_scale, w_out)
        loss = dist / 0.01 * 0.01 + config.w_normal * normal  # metres, plus a dimensionless term
        if sn is not None and config.w_sign > 0:
            m = max(1, config.samples // 3)  # winding-number signs: the costly queries
            gamma = sample_gamma(m, g, dtype=sp.dtype)
            plus, minus = sign_terms(field, sp[:m], sn[:m], gamma)
            loss = loss + config.w_sign * (plus + minus)
        if config.partial and view is not None:
            vis = _visible_term(out.vertices, faces, vert_idx, view, sp[None], config.robust_scale or 0.05)[0]
            loss = loss + vis
        if not config.partial:
            vs = v[vert_idx]
            _, j = tree.query(vs.detach().numpy())
            j = torch.from_numpy(j)
            d = vs - pts[j]
            if nrm is not None:
                d = (d * nrm[j]).sum(-1)  # point-to-plane: unbiased for dense samples
            else:
                d = d.norm(dim=-1)
            r = robust(d, config.robust_scale)
            if config.clothing and nrm is not None:
                r = torch.where(d.detach() < 0, config.clothing_weight * r, r)  # body inside the data
            loss = loss + r.mean()
        return loss

    # Stages 1-2 from the best frame hypotheses; the full stage from the best of them, and
    # from the next ones while the data stay far from the body (a wrong basin).
    t1 = time.perf_counter()
    # The best hypothesis, and the best ones whose orientation differs by more than 60 degrees
    # (another basin: typically the same person seen from behind).
    distinct = [cands[0]]
    for c in cands[1:]:
        if all(_angle(c[1].R, o[1].R) > math.radians(60) for o in distinct):
            distinct.append(c)
    posed = []

    def pose_start(k: int) -> None:
        nonlocal view
        score, frame, state0, label = distinct[k]
        pts, nrm = data_in(frame)
        view = view_in(frame)
        tree = cKDTree(pts.numpy())
        p = _Params(model, prior, torch.full((model.num_shape,), 0.5))
        p.load(state0)
        run(p, "global", config.iters_global, pts, nrm, tree, f"global {k + 1}")
        if on_stage:
            on_stage(f"global {k + 1}", p.params().detach(), frame)
        loss = run(p, "pose", config.iters_pose, pts, nrm, tree, f"pose {k + 1}")
        if on_stage:
            on_stage(f"pose {k + 1}", p.params().detach(), frame)
        report.setdefault("starts", []).append({"frame": label, "loss": loss})
        posed.append((loss, p.state(), frame, label))

    for k in range(min(max(1, config.starts), len(distinct))):
        pose_start(k)
    seconds["global_and_pose"] = time.perf_counter() - t1
    t2 = time.perf_counter()
    tried, results = set(), []
    while True:
        k = min((i for i in range(len(posed)) if i not in tried), key=lambda i: posed[i][0], default=None)
        if k is None:
            if len(posed) < len(distinct) and len(posed) < config.starts + config.retries:
                pose_start(len(posed))
                continue
            break
        tried.add(k)
        loss, state, frame, label = posed[k]
        p = _Params(model, prior, torch.full((model.num_shape,), 0.5))
        p.load(state)
        pts, nrm = data_in(frame)
        view = view_in(frame)
        tree = cKDTree(pts.numpy())
        if nrm is not None and obs.mesh is None and config.viewpoint is None:
            # Point-cloud normals may have any sign: orient them by the body found so far.
            with torch.no_grad():
                field = MeshField(model(p.params()).vertices[0], faces)
            grad = _field_gradients(field, pts)
            nrm = torch.where(((nrm * grad).sum(-1) < 0)[:, None], -nrm, nrm)
        final = run(p, "full", config.iters_full, pts, nrm, tree, "full")
        if on_stage:
            on_stage("full", p.params().detach(), frame)
        params = p.params().detach()
        with torch.no_grad():
            vertices = model(params).vertices[0]
            sub = pts[torch.randperm(pts.shape[0], generator=g)[:5000]]
            d = MeshField(vertices, faces).query_outside(sub[None], with_semantics=False).sdf[0]
            fit_err = float(robust(d, config.robust_scale).mean()) if config.robust_scale else float(d.mean())
        results.append((fit_err, params, frame, label, loss, final, vertices))
        report.setdefault("attempts", []).append({"frame": label, "data_to_body_m": fit_err})
        # Clothes keep dressed data ~1-2 cm off the body: a wrong basin is farther still.
        if fit_err <= config.retry_above * (3.0 if config.clothing else 1.0):
            break
    fit_err, params, frame, label, loss, final, vertices = min(results, key=lambda r: r[0])
    seconds["full"] = time.perf_counter() - t2
    seconds["total"] = time.perf_counter() - t_start
    report.update({"frame": label, "to_body": frame.to_dict(), "loss_pose_stage": loss, "loss_full_stage": final, "data_to_body_m": fit_err, "seconds": seconds})
    return FitResult(params, frame, vertices, faces, report)


def _prior_weight(prior: PosePrior, config: FitConfig) -> float:
    return config.w_pose if isinstance(prior, HandSetPosePrior) else config.w_pose_learned


def _angle(R1: torch.Tensor, R2: torch.Tensor) -> float:
    """Angle (radians) of the rotation between two rotation matrices."""
    c = (float(torch.trace(R1.double() @ R2.double().T)) - 1) / 2
    return math.acos(max(-1.0, min(1.0, c)))


def _field_gradients(field, points: torch.Tensor, chunk: int = 50000) -> torch.Tensor:
    out = []
    for s in range(0, points.shape[0], chunk):
        p = points[s : s + chunk].detach().clone().requires_grad_(True)
        sdf = field(p[None], with_semantics=False).sdf
        (gr,) = torch.autograd.grad(sdf.sum(), p)
        out.append(torch.nn.functional.normalize(gr, dim=-1))
    return torch.cat(out)
