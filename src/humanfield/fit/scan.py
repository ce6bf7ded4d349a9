"""Fit the body to a scan or a point cloud in any frame: hypotheses, then staged fitting.

Every stage runs on :mod:`humanfield.fit.solver` (batched hypotheses, stages as data):

0. **Hypotheses**: units from the extent; up axes and facing directions (8 yaws) crossed with
   starting poses that cover the real pose set's extremes (rest, arms raised, sitting,
   crouching, kicks...: :func:`humanfield.data.poses.load_pose_starts`), each a template body
   of matching height, scored by a rigid Chamfer alignment; the best ``hypotheses`` go on.
1. **Score** (batched): a short fit of orientation, translation, pose and shape of every
   hypothesis against a robust symmetric Chamfer whose matches must agree in normal direction
   (so an arm's side cannot stand in for the torso's front); the best ``starts`` continue.
2. **Pose** (batched, early stopping): the same with more points, until the loss stops
   improving; the best goes on, and so does the runner-up when the evidence cannot tell them
   apart (its loss within ``rival_ratio`` of the best, and a different body).
3. **All** (imGHUM eqs. 2-5): |S(v_i)| + ||grad S(v_i) - n_i|| over data samples through the
   body's exact field, the sign terms, a point-to-plane body-to-data term (full scans only),
   the free-space term (single views: what the sensor looked through is outside the body),
   and the priors. The fit with the lowest data-to-body distance wins.

A fit whose data are far from the body (``fail_fraction`` of the points more than
``fail_distance`` off it: a missed limb, a wrong basin) is reported ``converged: False`` with
the reason; it is never retried blindly.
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
from humanfield.fit.objectives import free_space_term, robust, sample_gamma, sign_terms, surface_terms
from humanfield.fit.solver import Context, Hypotheses, Stage, evaluate, rotation_angle, solve
from humanfield.geometry.rotations import rotvec_to_rotmat
from humanfield.geometry.transform import Similarity, rotation_about
from humanfield.geometry.triangles import vertex_normals
from humanfield.observe.scan import Observation3D

Progress = Callable[[str, float], None]


@dataclasses.dataclass
class FitConfig:
    """Options of :func:`fit_body`.

    Attributes:
        partial: the data shows one side only (a depth view): no body-to-data terms.
        hypotheses: (frame, pose) hypotheses kept after the rigid scoring.
        starts: hypotheses carried from the score stage into the pose stage.
        pose_starts: use the starting poses from real motion (else the rest pose only).
        iters_global, iters_score, iters_pose, iters_full: the most Adam steps per stage (the pose and full
            stages stop early once the loss stops improving: ``patience`` steps, ``tol``).
        samples: data points per step in the full stage; chamfer_points in the others.
        normal_match: metres a fully opposite normal adds to a Chamfer match (0: positions only).
        robust_scale: Geman-McClure scale (m) for data distances; None = plain L1 (scans).
        units: force the data's units ("m", "cm", "mm") instead of guessing.
        up: force the data's up axis ("x", "y", "z", "-x", "-y", "-z").
        seed: for the data subsets and the sign-term offsets.
        viewpoint: the sensor position in the data frame (single-view clouds; a depth
            camera's own frame has it at the origin): normals are turned towards it, body parts
            facing it must be near the data, and the space it looked through must be free.
        repair_rounds, repair_samples: while more than ``repair_fraction`` (None: ``fail_fraction``; 1 %
            by default: a hand or forearm is 1-3 % of a scan's surface, so a fit could leave one
            half a metre off and still pass as converged, 5 of 30 benchmark scans did) of the data lie
            farther than ``fail_distance`` from the pose stage's best body, up to
            ``repair_rounds`` times each limb is re-started from the rest pose, the real-motion
            starts and ``repair_samples`` sampler poses (and their mirrors), the ``repair_keep``
            variants that fit best as they are get a short fit; the repair is kept
            when it lowers the loss by 5 %.
        wide_hypotheses, wide_starts: a fit that does not converge is searched once more with
            this many hypotheses, this many carried into the pose stage (None: never).
        rival_ratio, retries: the runner-up of the pose stage also gets the full stage (at
            most ``retries`` of them) when its loss is within ``rival_ratio`` of the best and
            its body differs by more than 3 cm on average (another basin).
        fail_distance, fail_fraction: the fit is reported not converged when more than
            ``fail_fraction`` of the data lie farther than ``fail_distance`` metres from the body
            (times 4 with ``clothing``).
        clothing: the data may be dressed: the body may lie inside it but not outside, so
            data-to-body distances outside the body and body-to-data distances inside the
            data count only ``clothing_weight``.
        w_pose, w_pose_learned: weight of the hand-set pose prior's penalty, and of a learned
            prior's in its place (``pose_prior`` of :func:`fit_body`).
        w_free: weight of the free-space term (single views with a viewpoint).
        body_field: the body's field in the full stage's data terms: "exact" (``MeshField``
            of the posed mesh) or "neural" (the imGHUM network, ``NeuralField``).
        start: "learned": the scan-start network's per-point parts and correspondences
            (:mod:`humanfield.models.scan_start`) place the body, the search is the fallback
            when that fit does not converge; "search": the hypotheses and staged search only.
        start_checkpoint: the scan-start network (default: the shipped one).
        start_yaws: the network sees each cloud turned about the vertical this many times
            (evenly) and its part probabilities and codes are averaged (it is not
            rotation-equivariant; on eight held-out scans 4 turns labelled 86.8 % of the
            points right against 84.4 % for one, correspondence median 5.0 against 5.9 cm).
        starts_learned: up-axis hypotheses the learned start carries past the first third of
            its correspondence fit (those whose bodies explain the data best).
        iters_pose_learned: the most steps of the pose stage after the learned start (its
            correspondences have done most of that stage's work).
        iters_corr, w_corr, corr_scale: the most Adam steps of the learned start's fit to its
            correspondences, their weight beside the Chamfer term in the pose stage (and
            ``w_corr_full`` in the full stage), and
            their robust scale (m).
    """

    partial: bool = False
    hypotheses: int = 16
    starts: int = 4
    pose_starts: bool = True
    iters_global: int = 20
    iters_score: int = 30
    iters_pose: int = 150
    iters_full: int = 100
    patience: int = 20
    tol: float = 2e-3
    samples: int = 3000
    chamfer_points: int = 1500
    normal_match: float = 0.1
    robust_scale: float | None = None
    units: str | None = None
    up: str | None = None
    seed: int = 0
    clothing: bool = False
    clothing_weight: float = 0.2
    viewpoint: tuple[float, float, float] | None = None
    rival_ratio: float = 1.15
    wide_hypotheses: int | None = 48
    wide_starts: int = 12
    repair_rounds: int = 2
    repair_samples: int = 6
    repair_keep: int = 12
    retries: int = 1
    fail_distance: float = 0.03
    fail_fraction: float = 0.03
    repair_fraction: float | None = 0.01
    body_field: str = "exact"
    w_normal: float = 0.05
    w_sign: float = 0.05
    w_pose: float = 0.02
    w_pose_learned: float = 1e-4
    w_shape: float = 0.0005
    w_free: float = 1.0
    start: str = "search"
    start_checkpoint: str | None = None
    start_yaws: int = 4
    iters_corr: int = 150
    lr_corr: float = 0.05
    corr_prior: float = 0.1
    starts_learned: int = 2
    iters_pose_learned: int = 40
    w_corr: float = 0.3
    w_corr_full: float = 0.1
    corr_scale: float = 0.1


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



def start_poses(model, use_starts: bool = True) -> tuple[torch.Tensor, list[str]]:
    """(P, J, 3) starting poses and their names: the rest pose, then (``use_starts``) the
    shipped starts from real motion (training subjects; :func:`load_pose_starts`)."""
    poses, names = [torch.zeros(1, model.num_joints, 3)], ["rest"]
    if use_starts:
        from humanfield.data.poses import load_pose_starts

        st = load_pose_starts()
        poses.append(torch.from_numpy(st["body_pose"]).float())
        kinds = st["kind"] if "kind" in st else ["spread"] * len(st["clip"])
        names += [("" if k == "spread" else f"{k} ") + f"{c}:{f}{'m' if m else ''}" for c, f, m, k in zip(st["clip"], st["frame"], st["mirrored"], kinds)]
    return torch.cat(poses), names


def _template_bodies(model, poses: torch.Tensor, template: _Template) -> tuple[torch.Tensor, torch.Tensor]:
    """Vertices (T, P, V, 3) and heights (T, P) of the template shapes in every start pose."""
    t, p = template.shapes.shape[0], poses.shape[0]
    shape = template.shapes.float()[:, None].expand(t, p, -1).reshape(t * p, -1)
    pose = poses[None].expand(t, p, -1, -1).reshape(t * p, model.num_joints, 3)
    with torch.no_grad():
        v = model(BodyParams(torch.zeros(t * p, 3), pose, torch.zeros(t * p, 3), shape, model.name)).vertices.double()
    v = v.reshape(t, p, -1, 3)
    return v, v[..., 2].amax(-1) - v[..., 2].amin(-1)


def _up_candidates(pts: torch.Tensor, config: FitConfig) -> list[tuple[torch.Tensor, str]]:
    if config.up:
        name = config.up.lower().lstrip("+-")
        if name not in _AXES:
            raise ValueError(f"up must be x, y or z (optionally signed), got {config.up!r}")
        sign = -1.0 if config.up.startswith("-") else 1.0
        return [(sign * torch.tensor(_AXES[name], dtype=torch.float64), config.up)]
    ext = pts.amax(0) - pts.amin(0)
    ups = []
    for k, name in enumerate("xyz"):
        if ext[k] >= 0.45 * ext.max():  # a sitting or crouching person is nearly as wide as tall
            for sign in (1.0, -1.0):
                ups.append((sign * torch.tensor(_AXES[name], dtype=torch.float64), ("+" if sign > 0 else "-") + name))
    return ups


def _units(obs: Observation3D, config: FitConfig) -> tuple[str, float]:
    """The data's units (``config.units`` or guessed from the extent) and metres per unit;
    a ValueError when the data is not the size of a person."""
    pts = obs.points.double()
    ext = pts.amax(0) - pts.amin(0)
    units = config.units or guess_units(float(ext.max()))
    if units not in _UNITS:
        raise ValueError(f"units must be one of {', '.join(_UNITS)}, got {units!r}")
    scale = _UNITS[units]
    size = float(ext.max()) * scale
    if not 0.25 <= size <= 3.0:  # from a hand-sized part of a person to a tall one with arms raised
        across = f"{size:.3g} m" if units == "m" else f"{float(ext.max()):.3g} {units} ({size:.3g} m)"
        raise ValueError(f"{obs.source or 'the data'}: {across} across is not the size of a person "
                         f"(0.25-3 m){'' if config.units else '; give --units if the guess is wrong'}")  # fmt: skip
    return units, scale


def frame_candidates(obs: Observation3D, model, config: FitConfig = FitConfig(), template: _Template | None = None) -> list[dict]:
    """(frame, pose) hypotheses, best first: dicts with ``frame`` (data -> body Similarity,
    rigidly aligned to its template), ``pose`` ((J, 3) starting pose), ``shape`` ((S,)),
    ``score`` (robust rigid Chamfer, m) and ``label``. At most ``config.hypotheses``."""
    template = template or _Template(model)
    g = torch.Generator().manual_seed(config.seed)
    pts = obs.points.double()
    units, scale = _units(obs, config)
    poses, pose_names = start_poses(model, config.pose_starts)
    tv, th = _template_bodies(model, poses, template)
    sub = _subsample(pts * scale, 300, g)
    vsel = torch.randperm(tv.shape[2], generator=g)[:300]
    cands = []
    for up, ulabel in _up_candidates(pts, config):
        R_up = _rotation_to_z(up)
        q = sub @ R_up.T
        height = float(q[:, 2].max() - q[:, 2].min())
        ti = (th - height).abs().argmin(0)  # (P,) shape per pose matching the data's height
        for yaw in [45.0 * k for k in range(8)]:
            R = rotation_about((0, 0, 1), math.radians(yaw)) @ R_up
            qq = sub @ R.T
            for pi in range(poses.shape[0]):
                v = tv[ti[pi], pi]
                t = (v.amax(0) + v.amin(0)) / 2 - (qq.amax(0) + qq.amin(0)) / 2
                cands.append({"frame": Similarity(scale, R, t), "pose": poses[pi], "shape": template.shapes[ti[pi]].float(),
                              "verts": v[vsel], "label": f"units {units}, up {ulabel}, yaw {yaw:.0f}, start {pose_names[pi]}"})  # fmt: skip
    data = torch.stack([c["frame"].apply(sub / scale) for c in cands]).float()
    temps = torch.stack([c["verts"] for c in cands]).float()
    # Unrefined scores of every pair (cheap), then a batched rigid refinement of the best 64.
    with torch.no_grad():
        raw = []
        for s in range(0, len(cands), 128):
            d = torch.cdist(data[s : s + 128], temps[s : s + 128])
            raw.append(robust(d.min(2).values, 0.1).mean(1) + robust(d.min(1).values, 0.1).mean(1))
        raw = torch.cat(raw)
    # Every rest-pose frame is refined (the safe hypotheses), with the 64 best of the others.
    rest = torch.tensor([c["pose"].abs().sum() == 0 for c in cands])
    others = torch.nonzero(~rest)[:, 0]
    top = torch.cat([torch.nonzero(rest)[:, 0], others[torch.argsort(raw[others])[:64]]])
    w, t, score = _rigid_refine(data[top], temps[top])
    # Half the hypotheses are rest-pose frames at least 60 degrees apart (a wild start pose
    # can score well rigidly in a wrong frame and must not crowd the right frame out), the
    # rest are the best of all by score.
    order = torch.argsort(score).tolist()
    chosen: list[int] = []
    for k in order:
        if len(chosen) >= max(1, config.hypotheses // 2):
            break
        if bool(rest[top[k]]) and all(_angle(_refined_R(w, k, cands[int(top[k])]), _refined_R(w, j, cands[int(top[j])])) > math.radians(60) for j in chosen):
            chosen.append(k)
    chosen += [k for k in order if k not in chosen][: config.hypotheses - len(chosen)]
    chosen.sort(key=lambda k: float(score[k]))
    out = []
    for k in chosen:
        c = cands[int(top[k])]
        Rw = rotvec_to_rotmat(w[k : k + 1].double())[0]
        f = c["frame"]
        frame = Similarity(f.scale, Rw @ f.R.double(), Rw @ f.t.double() + t[k].double())
        out.append({"frame": frame, "pose": c["pose"], "shape": c["shape"], "score": float(score[k]), "label": c["label"]})
    return out


_NETWORKS: dict[str, object] = {}


def scan_start_network(path: str | None = None):
    """The scan-start network (``path``, else the shipped checkpoint), loaded once."""
    from humanfield.models.scan_start import ScanStartNet, default_checkpoint

    key = str(path or default_checkpoint())
    if key not in _NETWORKS:
        _NETWORKS[key] = ScanStartNet.load(key).requires_grad_(False)
    return _NETWORKS[key]


# The parts whose correspondences place the body rigidly: they move least with the pose.
_TRUNK = ("torso", "pelvis", "neck", "head")


def learned_candidates(obs: Observation3D, model, config: FitConfig = FitConfig(), net=None, template: _Template | None = None) -> dict:
    """The learned start: for every up-axis candidate, the network's per-point parts and
    correspondences on ``config.chamfer_points``-ish points of the data, a weighted Kabsch
    alignment of the mean body's matched trunk vertices onto them (the body's orientation) and
    the template shape of the data's height.

    Returns ``{"cands": [...], "index": (N,) data point indices, "vid": (C, N) matched vertices,
    "weight": (C, N) their weights, "seconds": float}``; each candidate is a dict as
    :func:`frame_candidates` gives (``frame`` Z-up and centred, ``pose`` the rest pose,
    ``shape``, ``score``: the weighted mean residual of the Kabsch fit in metres, ``label``)
    plus the body's ``orient`` and ``transl``; candidates best first."""
    from humanfield.body.parts import PART_NAMES
    from humanfield.geometry.procrustes import rigid_fit
    from humanfield.geometry.rotations import rotmat_to_rotvec
    from humanfield.models.scan_start import correspondences

    t0 = time.perf_counter()
    net = net or scan_start_network(config.start_checkpoint)
    template = template or _Template(model)
    g = torch.Generator().manual_seed(config.seed)
    units, scale = _units(obs, config)
    pts = obs.points.double() * scale
    ups = _up_candidates(obs.points.double(), config)
    count = 2048
    index = torch.randint(pts.shape[0], (count,), generator=g) if pts.shape[0] < count else torch.randperm(pts.shape[0], generator=g)[:count]
    frames, qs = [], []
    for up, _ in ups:
        R_up = _rotation_to_z(up)
        q = pts[index] @ R_up.T
        c = (q.amax(0) + q.amin(0)) / 2
        frames.append(Similarity(scale, R_up, -c))
        qs.append((q - c).float())
    with torch.no_grad():  # the points are already the network's 2048, centred: their order is index's
        out = _yaw_averaged(net, torch.stack(qs), config.start_yaws)
    trunk = torch.tensor([PART_NAMES.index(n) for n in _TRUNK])
    with torch.no_grad():
        rest = model(model.neutral_params(1)).vertices[0].double()
    cands, vids, weights = [], [], []
    for k, (frame, q) in enumerate(zip(frames, qs)):
        one = type(out)(out.part_logits[k], out.code[k])
        vid, w = correspondences(model, one)
        on_trunk = torch.isin(model.part[vid], trunk) & (w > 0)
        wk = torch.where(on_trunk, w, torch.zeros_like(w)) if int(on_trunk.sum()) >= 30 else w
        if float(wk.sum()) <= 0:
            continue
        R, t = rigid_fit(rest[vid], q.double(), wk.double())
        resid = ((rest[vid] @ R.T + t - q.double()).norm(dim=-1) * w).sum() / w.sum().clamp_min(1e-9)
        # Size from the trunk's spread against the mean body's (a crouching person's extent
        # says nothing of their height): the template of the matching height.
        wn = wk.double() / wk.double().sum()
        spread = lambda x: ((wn[:, None] * (x - (wn[:, None] * x).sum(0)) ** 2).sum()).sqrt()  # noqa: E731
        ratio = float(spread(q.double()) / spread(rest[vid]).clamp_min(1e-6))
        height = ratio * float(rest[:, 2].max() - rest[:, 2].min())
        shape = template.shapes[template.nearest(height)].float()
        orient = rotmat_to_rotvec(R.float()[None])[0]
        with torch.no_grad():  # translation: the matched vertices' centroid onto the data's
            v = model(BodyParams(orient[None], torch.zeros(1, model.num_joints, 3), torch.zeros(1, 3), shape[None], model.name)).vertices[0]
        ww = (w / w.sum().clamp_min(1e-9))[:, None].float()
        transl = (ww * (q - v[vid])).sum(0)
        cands.append({"frame": frame, "pose": torch.zeros(model.num_joints, 3), "shape": shape, "orient": orient, "transl": transl,
                      "score": float(resid), "label": f"units {units}, up {ups[k][1]}, learned start"})  # fmt: skip
        vids.append(vid)
        weights.append(w)
    if not cands:  # nothing confident: the caller falls back to the search
        return {"cands": [], "seconds": time.perf_counter() - t0}
    order = sorted(range(len(cands)), key=lambda i: -float(weights[i].mean()))  # the surest first (for the report)
    return {"cands": [cands[i] for i in order], "index": index, "vid": torch.stack([vids[i] for i in order]),
            "weight": torch.stack([weights[i] for i in order]).float(), "seconds": time.perf_counter() - t0}  # fmt: skip


def _yaw_averaged(net, points: torch.Tensor, turns: int):
    """The network's output on ``points`` (B, N, 3, Z up) averaged over ``turns`` even turns
    about Z: part probabilities (returned as log-probabilities) and codes (both are of the
    body, so the same in every turn). One batched call."""
    from humanfield.models.scan_start import ScanStartOutput, turn_about_z

    if turns <= 1:
        return net(points)
    b = points.shape[0]
    a = torch.arange(turns, dtype=points.dtype) * (2 * math.pi / turns)
    out = net(turn_about_z(points.repeat(turns, 1, 1), a.repeat_interleave(b)))  # turn-major: row t * b + i
    prob = out.part_prob.reshape(turns, b, *out.part_prob.shape[1:]).mean(0)
    code = out.code.reshape(turns, b, *out.code.shape[1:]).mean(0)
    return ScanStartOutput(prob.clamp_min(1e-12).log(), code)


def corr_term(ctx: Context) -> torch.Tensor:
    """(B,) weighted robust distance between the learned start's points and their matched
    body vertices (each hypothesis's frame)."""
    d, hyp = ctx.data, ctx.hyp
    f = hyp.tags["frame"]
    x = d["pts"][f][:, d["corr_index"]]
    if ctx.has_output:  # the step's full body is there already (the pose and full stages)
        v = _gather(ctx.output.vertices, d["corr_vid"][f])
    else:  # the correspondence stages: only the matched vertices are skinned
        support, local = d["corr_support"]
        v = _gather(hyp.model.vertices_at(ctx.params, support), local[f])
    w = d["corr_weight"][f]
    return (w * robust((x - v).norm(dim=-1), d["corr_scale"])).sum(1) / w.sum(1).clamp_min(1e-9)


def _refined_R(w: torch.Tensor, k: int, cand: dict) -> torch.Tensor:
    return rotvec_to_rotmat(w[k : k + 1].double())[0] @ cand["frame"].R.double()


def _rigid_refine(x: torch.Tensor, tv: torch.Tensor, steps: int = 20) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Batched rigid alignment y = R(w) x + t of data (B, N, 3) to templates (B, V, 3) under a
    robust symmetric Chamfer: (w (B, 3), t (B, 3), final score (B,))."""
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
    return w.detach(), t.detach()[:, 0], per.detach()


# ------------------------------------------------------------------------------------- terms
def _gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x (B, N, 3), idx (B, M) -> (B, M, 3)."""
    return torch.gather(x, 1, idx[..., None].expand(-1, -1, x.shape[-1]))


def _match(a: torch.Tensor, na: torch.Tensor | None, b: torch.Tensor, nb: torch.Tensor | None, lam: float, oriented: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest neighbours both ways between (B, N, 3) and (B, M, 3) under
    d^2 = |a - b|^2 + 2 lam^2 (1 - cos(na, nb)) (k-d trees on [x, lam n]); with unoriented
    normals the better of the two signs counts. Returns indices a->b (B, N) and b->a (B, M)
    (not differentiable)."""
    import numpy as np
    from scipy.spatial import cKDTree

    def feats(x, n, sign=1.0):
        x = x.detach()
        if lam <= 0 or n is None:
            return x.numpy()
        return torch.cat([x, sign * lam * n.detach()], -1).numpy()

    ia, ib = [], []
    for k in range(a.shape[0]):
        fa = feats(a[k], None if na is None else na[k])
        fb = feats(b[k], None if nb is None else nb[k])
        tb, ta = cKDTree(fb), cKDTree(fa)
        da, i1 = tb.query(fa, workers=-1)
        db, i2 = ta.query(fb, workers=-1)
        if not oriented and lam > 0 and na is not None and nb is not None:
            fa2 = feats(a[k], na[k], -1.0)
            da2, j1 = tb.query(fa2, workers=-1)
            i1 = np.where(da2 < da, j1, i1)
            db2, j2 = cKDTree(fa2).query(fb, workers=-1)
            i2 = np.where(db2 < db, j2, i2)
        ia.append(torch.from_numpy(i1))
        ib.append(torch.from_numpy(i2))
    return torch.stack(ia), torch.stack(ib)


def chamfer_term(ctx: Context) -> torch.Tensor:
    """(B,) robust Chamfer between each hypothesis's data (ctx.data["pts"][frame]) and its body
    (a vertex subset), matched with normals; single views: data->body plus the visible term."""
    d, hyp = ctx.data, ctx.hyp
    f = hyp.tags["frame"]
    g = d["gen"]
    n = d["chamfer_points"]
    scale = ctx.option("scale", d["scale"])
    idx = torch.randint(d["pts"].shape[1], (n,), generator=g)
    x = d["pts"][f][:, idx]
    nx = None if d["nrm"] is None else d["nrm"][f][:, idx]
    v_all = ctx.output.vertices
    vi = torch.randint(v_all.shape[1], (d["body_points"],), generator=g)
    v = v_all[:, vi]
    visible = d["partial"] and d["views"] is not None
    with torch.no_grad():  # the normals only choose matches and facing vertices: no graph through them
        n_all = vertex_normals(v_all, d["faces"]) if nx is not None or visible else None
    nv = n_all[:, vi] if nx is not None else None
    i, j = _match(x, nx, v, nv, d["normal_match"], d["oriented"])
    loss = robust((x - _gather(v, i)).norm(dim=-1), scale).mean(1)
    if not d["partial"]:
        loss = loss + robust((v - _gather(x, j)).norm(dim=-1), scale).mean(1)
    elif visible:
        loss = loss + _visible_term(v_all, d["faces"], vi, d["views"][f], x, scale, normals=n_all)
    return loss


def _visible_term(v: torch.Tensor, faces: torch.Tensor, idx: torch.Tensor, view: torch.Tensor, x: torch.Tensor, scale: float,
                  normals: torch.Tensor | None = None) -> torch.Tensor:
    """(B,) mean robust distance from the body vertices ``idx`` that face the sensor ``view``
    (B, 3) to the data x (B, N, 3): what the sensor should have seen must be in the data.
    ``normals``: the (B, V, 3) vertex normals of ``v`` when the caller has them already."""
    from scipy.spatial import cKDTree

    vs = v[:, idx]
    with torch.no_grad():  # which vertices face the sensor, and their nearest data points: indices only
        n = (vertex_normals(v, faces) if normals is None else normals)[:, idx]
        facing = ((n * (view[:, None] - vs)).sum(-1) > 0).to(vs.dtype)
        near = torch.stack([torch.from_numpy(cKDTree(x[k].numpy()).query(vs[k].numpy(), workers=-1)[1]) for k in range(vs.shape[0])])
    # the distance to the nearest data point, differentiable in the vertices as cdist's min is
    dd = (vs - _gather(x.detach(), near)).norm(dim=-1)
    return (facing * robust(dd, scale)).sum(1) / facing.sum(1).clamp_min(1)


def pose_prior_term(ctx: Context) -> torch.Tensor:
    return ctx.data["prior"](ctx.params.body_pose)


def shape_prior_term(ctx: Context) -> torch.Tensor:
    return shape_prior(ctx.params.shape)


def full_term(ctx: Context) -> torch.Tensor:
    """(B,) imGHUM eqs. 2-5 through each body's exact (or neural) field, the point-to-plane
    body-to-data term (full scans), the visible and free-space terms (single views)."""
    d, hyp = ctx.data, ctx.hyp
    cfg: FitConfig = d["config"]
    out = ctx.output
    faces = d["faces"]
    g = d["gen"]
    losses = []
    for b in range(hyp.size):
        fi = int(hyp.tags["frame"][b])
        pts, nrm = d["pts"][fi], None if d["nrm"] is None else d["nrm"][fi]
        v = out.vertices[b]
        if d["network"] is not None:
            from humanfield.fields import NeuralField

            field = NeuralField(ctx.params[b], hyp.model, network=d["network"])
        else:
            # Refit the BVH of this hypothesis's field from the last step rather than build anew.
            cache = d.setdefault("mesh_fields", {})
            prev = cache.get((id(hyp), b))
            field = prev.moved(v) if prev is not None and prev.vertices.shape[1] == v.shape[0] else MeshField(v, faces)
            cache[(id(hyp), b)] = field
        idx = torch.randint(pts.shape[0], (cfg.samples,), generator=g)
        sp, sn = pts[idx], None if nrm is None else nrm[idx]
        w_out = cfg.clothing_weight if cfg.clothing else 1.0
        dist, normal = surface_terms(field, sp, sn, cfg.robust_scale, w_out)
        loss = dist + cfg.w_normal * normal
        if sn is not None and cfg.w_sign > 0:
            m = max(1, cfg.samples // 3)  # winding-number signs: the costly queries
            gamma = sample_gamma(m, g, dtype=sp.dtype)
            plus, minus = sign_terms(field, sp[:m], sn[:m], gamma)
            loss = loss + cfg.w_sign * (plus + minus)
        vi = torch.randint(v.shape[0], (d["body_points"],), generator=g)
        if cfg.partial and d["views"] is not None:
            view = d["views"][fi : fi + 1]
            loss = loss + _visible_term(out.vertices[b : b + 1], faces, vi, view, sp[None], cfg.robust_scale or 0.05)[0]
            if cfg.w_free > 0:
                loss = loss + cfg.w_free * free_space_term(field, view[0], sp[: cfg.samples // 3], generator=g)
        if not cfg.partial:
            vs = v[vi]
            _, j = d["trees"][fi].query(vs.detach().numpy())
            j = torch.from_numpy(j)
            dv = vs - pts[j]
            dv = (dv * nrm[j]).sum(-1) if nrm is not None else dv.norm(dim=-1)  # point-to-plane
            r = robust(dv, cfg.robust_scale)
            if cfg.clothing and nrm is not None:
                r = torch.where(dv.detach() < 0, cfg.clothing_weight * r, r)  # body inside the data
            loss = loss + r.mean()
        losses.append(loss)
    return torch.stack(losses)


LIMBS = {
    "left leg": ("upperleg01.L", "lowerleg01.L", "foot.L"),
    "right leg": ("upperleg01.R", "lowerleg01.R", "foot.R"),
    "left arm": ("upperarm01.L", "lowerarm01.L", "wrist.L"),
    "right arm": ("upperarm01.R", "lowerarm01.R", "wrist.R"),
}
# Limbs that move together in the poses a standing start misses most (both arms over the head,
# a squat): re-started as one, since moving either alone explains too little to be kept.
LIMB_PAIRS = {
    "both arms": LIMBS["left arm"] + LIMBS["right arm"],
    "both legs": LIMBS["left leg"] + LIMBS["right leg"],
}


def _limb_library(model, config: FitConfig) -> tuple[torch.Tensor, list[str]]:
    """(L, J, 3) poses whose limbs a repair tries: the rest pose, the starts from real motion
    and a few of the sampler's (wide stances, arms out)."""
    from humanfield.body import sample_bodies

    poses, names = start_poses(model, config.pose_starts)
    extra = sample_bodies(model, config.repair_samples, seed=config.seed + 7).body_pose.float()
    return torch.cat([poses, extra]), names + [f"sampler {k}" for k in range(extra.shape[0])]


def limb_variants(hyp: Hypotheses, model, library: tuple[torch.Tensor, list[str]]) -> Hypotheses:
    """From one hypothesis, one per (limb, library pose, mirrored or not): the hypothesis with
    that limb's joints (:data:`LIMBS`, and both arms or both legs at once: :data:`LIMB_PAIRS`)
    taken from the library pose (mirrored: the other side's limb reflected). Near-duplicates of
    the current limb are left out."""
    from humanfield.data.mocap import mirror_params

    lib, lib_names = library
    names = model.joint_names
    with torch.no_grad():
        p0 = hyp.params()
        full = p0.body_pose[0].float()
        mir = mirror_params(BodyParams(torch.zeros(lib.shape[0], 3), lib, torch.zeros(lib.shape[0], 3), p0.shape.expand(lib.shape[0], -1), p0.model), names).body_pose.float()
        cur_mir = mirror_params(p0, names).body_pose[0].float()
    poses, labels = [], []
    for limb, bones in {**LIMBS, **LIMB_PAIRS}.items():
        idx = [names.index(b) for b in bones]
        sources = [(lib[k], lib_names[k]) for k in range(lib.shape[0])]
        if limb in LIMBS:  # a pair's mirror image is another library pose's pair, near enough
            sources += [(mir[k], lib_names[k] + " mirrored") for k in range(lib.shape[0])]
            sources.append((cur_mir, "the other side"))
        for src, sname in sources:
            if float((src[idx] - full[idx]).abs().max()) < 0.2:
                continue
            p = full.clone()
            p[idx] = src[idx]
            poses.append(p)
            labels.append(f"{hyp.labels[0]}; {limb} from {sname}")
    b = len(poses)
    with torch.no_grad():
        new = Hypotheses(model, p0.global_orient.expand(b, -1), p0.transl.expand(b, -1), torch.stack(poses), p0.shape.expand(b, -1),
                         free=hyp.free.tolist(), prior=hyp.prior, labels=labels)  # fmt: skip
    new.tags = {k: v[[0] * b] for k, v in hyp.tags.items()}
    return new


def _concat(a: Hypotheses, b: Hypotheses) -> Hypotheses:
    """The hypotheses of ``a`` then ``b`` (same model, free joints and prior)."""
    out = a.select(list(range(a.size)))
    for n in Hypotheses.LEAVES:
        setattr(out, n, torch.cat([getattr(a, n).detach(), getattr(b, n).detach()]).requires_grad_(True))
    out.base = torch.cat([a.base, b.base])
    out.labels = a.labels + b.labels
    out.tags = {k: torch.cat([a.tags[k], b.tags[k]]) for k in a.tags}
    return out


def _far_fraction(model, hyp: Hypotheses, pts: torch.Tensor, config: FitConfig, n: int = 5000) -> float:
    """Fraction of (a subset of) the data farther than ``fail_distance`` from the body's
    vertices (twice that with clothing; one hypothesis)."""
    from scipy.spatial import cKDTree

    with torch.no_grad():
        v = model(hyp.params()).vertices[0]
    sub = pts[torch.linspace(0, pts.shape[0] - 1, min(n, pts.shape[0])).long()]
    d, _ = cKDTree(v.numpy()).query(sub.numpy(), workers=-1)
    return float((d > _fail_limit(config)).mean())


SCAN_TERMS = {"chamfer": chamfer_term, "corr": corr_term, "full": full_term, "pose_prior": pose_prior_term, "shape_prior": shape_prior_term}


def _prior_weight(prior: PosePrior, config: FitConfig) -> float:
    return config.w_pose if isinstance(prior, HandSetPosePrior) else config.w_pose_learned


def default_scan_prior(model) -> HandSetPosePrior:
    """The scan fitters' default pose prior: the hand-set boxes widened to the ranges of the
    pose set's training subjects (:func:`humanfield.data.poses.motion_limits`). With the
    hand-set boxes alone every arm hanging at the side was pulled outwards (its 0.5-0.6 rad
    past the shoulder box cost more than the data term it lost): on three naked test-subject
    scans the upper arms ended 4-6 cm from the truth."""
    from humanfield.data.poses import motion_limits

    return HandSetPosePrior(model, extra_limits=motion_limits(model))


def fit_body(
    model,
    obs: Observation3D,
    config: FitConfig = FitConfig(),
    progress: Progress | None = None,
    on_stage: Callable[[str, BodyParams, Similarity], None] | None = None,
    pose_prior: PosePrior | None = None,
) -> FitResult:
    """Fit ``model`` to a scan or point cloud ``obs`` (any frame and units). See module doc.

    When the fit leaves data unexplained (not converged) and ``config.wide_hypotheses`` is set,
    the search runs once more with ``wide_hypotheses`` hypotheses and ``wide_starts`` of them
    carried into the pose stage (a person with both arms over the head scores worse rigidly in
    the right frame than a standing template in a wrong one, and falls out of the narrow
    search), and the fit that leaves less data unexplained is kept (``report["wide_search"]``).
    The cost is paid only by fits that need it.

    ``pose_prior``: any :class:`~humanfield.body.priors.PosePrior` (default: the hand-set one);
    a learned prior is weighted by ``config.w_pose_learned``.

    ``on_stage(name, params, frame)`` is called after each stage with the best hypothesis
    (and, with the learned start, once as "learned start" with the body fitted to the
    network's correspondences alone that explains the data best).
    The report holds seconds per stage, each stage's losses and kept hypotheses, the chosen
    frame, ``converged`` and (when not) ``failure``.

    With ``config.start == "learned"`` the scan-start network places the body first
    (:func:`learned_candidates`); when that fit does not converge the search runs as above and
    the fit that leaves less data unexplained is kept (``report["fallback"]``)."""
    if config.start not in ("learned", "search"):
        raise ValueError(f"start must be 'learned' or 'search', got {config.start!r}")
    if config.start == "learned":
        learned = learned_candidates(obs, model, config)
        if not learned["cands"]:
            fit = fit_body(model, obs, dataclasses.replace(config, start="search"), progress, on_stage, pose_prior)
            fit.report["start"] = "learned"
            fit.report["fallback"] = {"kept": "search", "reason": "the learned start saw no body points it was sure of"}
            return fit
        first = _fit_search(model, obs, config, progress, on_stage, pose_prior, learned=learned)
        first.report["start"] = "learned"
        if first.report["converged"]:
            return first
        second = fit_body(model, obs, dataclasses.replace(config, start="search"), progress, on_stage, pose_prior)
        a, b = first.report, second.report
        better = (b["data_far_fraction"], b["data_to_body_m"]) < (a["data_far_fraction"], a["data_to_body_m"])
        best = second if better else first
        secs = {k: a["seconds"].get(k, 0.0) + b["seconds"].get(k, 0.0) for k in set(a["seconds"]) | set(b["seconds"])}
        best.report["seconds"] = secs
        best.report["start"] = "learned"
        best.report["fallback"] = {"kept": "search" if better else "learned", "far_fraction_learned": a["data_far_fraction"],
                                   "far_fraction_search": b["data_far_fraction"], "frame_learned": a["frame"],
                                   "seconds": b["seconds"]["total"]}  # fmt: skip
        return best
    first = _fit_search(model, obs, config, progress, on_stage, pose_prior)
    if first.report["converged"] or not config.wide_hypotheses or config.wide_hypotheses <= config.hypotheses:
        return first
    wide_config = dataclasses.replace(config, hypotheses=config.wide_hypotheses, starts=max(config.starts, config.wide_starts))
    second = _fit_search(model, obs, wide_config, progress, on_stage, pose_prior)
    a, b = first.report, second.report
    better = (b["data_far_fraction"], b["data_to_body_m"]) < (a["data_far_fraction"], a["data_to_body_m"])
    best = second if better else first
    secs = {k: a["seconds"].get(k, 0.0) + b["seconds"].get(k, 0.0) for k in set(a["seconds"]) | set(b["seconds"])}
    best.report["seconds"] = secs
    best.report["wide_search"] = {
        "hypotheses": config.wide_hypotheses, "starts": wide_config.starts, "kept": "wide" if better else "first",
        "far_fraction_first": a["data_far_fraction"], "far_fraction_wide": b["data_far_fraction"],
        "frame_first": a["frame"], "frame_wide": b["frame"], "seconds": b["seconds"]["total"],
    }  # fmt: skip
    return best


def _fit_search(
    model,
    obs: Observation3D,
    config: FitConfig,
    progress: Progress | None = None,
    on_stage: Callable[[str, BodyParams, Similarity], None] | None = None,
    pose_prior: PosePrior | None = None,
    learned: dict | None = None,
) -> FitResult:
    """One search of :func:`fit_body` (hypotheses, stages, the best fit) with ``config`` as given;
    with ``learned`` (:func:`learned_candidates`) its hypotheses replace the search's and a fit
    to their correspondences replaces the global and score stages."""
    from scipy.spatial import cKDTree

    if config.body_field not in ("exact", "neural"):
        raise ValueError(f"body_field must be 'exact' or 'neural', got {config.body_field!r}")
    progress = progress or (lambda stage, f: None)
    t_start = time.perf_counter()
    seconds: dict[str, float] = {}
    g = torch.Generator().manual_seed(config.seed)
    template = _Template(model)
    cands = frame_candidates(obs, model, config, template) if learned is None else learned["cands"]
    seconds["frame"] = time.perf_counter() - t_start if learned is None else learned["seconds"]
    prior = pose_prior or default_scan_prior(model)
    w_pose = _prior_weight(prior, config)
    report: dict = {"candidates": [{"frame": c["label"], "score": round(c["score"], 5)} for c in cands[:8]]}
    frames = [c["frame"] for c in cands]

    pts = torch.stack([f.apply(obs.points.double()).float() for f in frames])
    nrm = None
    if obs.normals is not None:
        nrm = torch.stack([f.apply_vectors(obs.normals.double()).float() for f in frames])
    views = None
    if config.viewpoint is not None:
        views = torch.stack([f.apply(torch.tensor(config.viewpoint, dtype=torch.float64)).float() for f in frames])
        if nrm is not None and obs.mesh is None:  # normals towards the sensor
            nrm = torch.where(((nrm * (views[:, None] - pts)).sum(-1, keepdim=True) < 0), -nrm, nrm)
    network = None
    if config.body_field == "neural":
        from humanfield.models.imghum import ImGHUM, default_checkpoint

        network = ImGHUM.load(default_checkpoint()).requires_grad_(False)
    data = {
        "config": config, "gen": g, "pts": pts, "nrm": nrm, "views": views, "faces": model.faces, "prior": prior,
        "partial": config.partial, "scale": config.robust_scale or 0.05, "normal_match": config.normal_match,
        "oriented": obs.mesh is not None or config.viewpoint is not None, "network": network,
        "chamfer_points": 600, "body_points": 800,
    }  # fmt: skip
    orient = torch.stack([c.get("orient", torch.zeros(3)) for c in cands])
    transl = torch.stack([c.get("transl", torch.zeros(3)) for c in cands])
    hyp = Hypotheses(model, orient, transl, torch.stack([c["pose"] for c in cands]),
                     torch.stack([c["shape"] for c in cands]), free=prior.free, labels=[c["label"] for c in cands])  # fmt: skip
    hyp.tags["frame"] = torch.arange(len(cands))
    stages_report = []

    def stage(st: Stage, hyp: Hypotheses) -> Hypotheses:
        hyp, rep = solve(hyp, st, SCAN_TERMS, data, progress)
        stages_report.append(rep.to_dict())
        if on_stage:
            f = frames[int(hyp.tags["frame"][0])]
            on_stage(st.name, hyp.select([0]).params().detach(), f)
        return hyp

    priors = {"pose_prior": w_pose, "shape_prior": config.w_shape}
    lrs = {"transl": 0.5, "shape": 2.0, "pose": 2.0}
    t1 = time.perf_counter()
    pose_terms = {"chamfer": 1.0, **priors}
    if learned is None:
        # Rigid first (a pose moved before the frame settles twists limbs into wrong basins).
        hyp = stage(Stage("global", ("orient", "transl", "shape"), {"chamfer": 1.0, "shape_prior": config.w_shape}, config.iters_global,
                          lr=0.01, lr_scale=lrs), hyp)  # fmt: skip
        hyp = stage(Stage("score", ("orient", "transl", "pose", "shape"), {"chamfer": 1.0, **priors}, config.iters_score, lr=0.01,
                          lr_scale=lrs, keep=min(config.starts, hyp.size)), hyp)  # fmt: skip
    else:
        # The body onto the network's correspondences (IP-Net's fit to its own predictions):
        # no nearest-point matching, so no basin to fall into; the data terms then finish it.
        support, local = torch.unique(learned["vid"], return_inverse=True)
        data.update(corr_index=learned["index"], corr_vid=learned["vid"], corr_weight=learned["weight"], corr_scale=config.corr_scale,
                    corr_support=(support, local))  # fmt: skip
        corr_priors = {"pose_prior": w_pose * config.corr_prior, "shape_prior": config.w_shape}
        # Every up axis a short while, then the ones whose bodies explain the data best (the
        # network's own agreement cannot tell: on a person upside down its answers shrink
        # towards the trunk and agree with themselves well), then the rest of the steps.
        first = max(1, config.iters_corr // 3)
        hyp = stage(Stage("corr", ("orient", "transl", "pose", "shape"), {"corr": 1.0, **corr_priors}, first, lr=config.lr_corr,
                          lr_scale=lrs, eta_min=0.5), hyp)  # fmt: skip
        with torch.no_grad():
            explained = evaluate(hyp, SCAN_TERMS, {"chamfer": 1.0}, data)[0]
        hyp = hyp.select(torch.argsort(explained)[: config.starts_learned])
        hyp = stage(Stage("corr refine", ("orient", "transl", "pose", "shape"), {"corr": 1.0, **corr_priors}, config.iters_corr - first,
                          lr=0.5 * config.lr_corr, lr_scale=lrs, patience=config.patience, tol=config.tol, rank_by=("corr",)), hyp)  # fmt: skip
        with torch.no_grad():  # the learned start's answer: the body that explains the data best
            explained_after = evaluate(hyp, SCAN_TERMS, {"chamfer": 1.0}, data)[0]
        hyp = hyp.select(torch.argsort(explained_after))
        if on_stage:
            on_stage("learned start", hyp.select([0]).params().detach(), frames[int(hyp.tags["frame"][0])])
        report["learned_start"] = {"seconds_network": learned["seconds"], "seconds_corr": sum(r["seconds"] for r in stages_report[-2:]),
                                   "up_axes": [c["label"] for c in cands], "chamfer_after_corr": [round(float(x), 5) for x in explained],
                                   "kept": hyp.labels}  # fmt: skip
        if config.w_corr > 0:
            pose_terms["corr"] = config.w_corr
    data.update(chamfer_points=config.chamfer_points, body_points=2 * config.chamfer_points)
    iters_pose = config.iters_pose if learned is None else min(config.iters_pose, config.iters_pose_learned)
    hyp = stage(Stage("pose", ("orient", "transl", "pose", "shape"), pose_terms, iters_pose, lr=0.01,
                      lr_scale=lrs, patience=config.patience, tol=config.tol, keep=hyp.size), hyp)  # fmt: skip
    # A limb in the wrong basin (a leg swung the wrong way, an arm down that is up) leaves
    # data far from the body: re-start the limbs from other poses and keep what explains more.
    repairs = []
    losses = stages_report[-1]["losses"]
    for _ in range(config.repair_rounds):
        far = _far_fraction(model, hyp.select([0]), pts[int(hyp.tags["frame"][0])], config)
        if far <= (config.fail_fraction if config.repair_fraction is None else config.repair_fraction):
            break
        data.update(chamfer_points=600, body_points=800)
        cand = limb_variants(hyp.select([0]), model, _limb_library(model, config))
        with torch.no_grad():  # one look at every variant, then a short fit of the best few
            first = torch.cat([evaluate(cand.select(list(range(s, min(s + 64, cand.size)))), SCAN_TERMS, {"chamfer": 1.0}, data)[0]
                               for s in range(0, cand.size, 64)])  # fmt: skip
        cand = cand.select(torch.argsort(first)[: config.repair_keep])
        cand = stage(Stage("repair", ("orient", "transl", "pose", "shape"), {"chamfer": 1.0, **priors}, config.iters_score, lr=0.01,
                           lr_scale=lrs, keep=2), cand)  # fmt: skip
        data.update(chamfer_points=config.chamfer_points, body_points=2 * config.chamfer_points)
        cand = stage(Stage("repair pose", ("orient", "transl", "pose", "shape"), {"chamfer": 1.0, **priors}, config.iters_pose,
                           lr=0.01, lr_scale=lrs, patience=config.patience, tol=config.tol), cand)  # fmt: skip
        with torch.no_grad():
            before = float(evaluate(hyp.select([0]), SCAN_TERMS, {"chamfer": 1.0, **priors}, data)[0][0])
            after = float(evaluate(cand.select([0]), SCAN_TERMS, {"chamfer": 1.0, **priors}, data)[0][0])
        repairs.append({"far_fraction": far, "tried": cand.labels[0], "loss_before": before, "loss_after": after})
        if after >= 0.95 * before:
            break
        hyp = _concat(cand.select([0]), hyp)
        with torch.no_grad():
            now = evaluate(hyp, SCAN_TERMS, {"chamfer": 1.0, **priors}, data)[0]
        order = torch.argsort(now)
        hyp, losses = hyp.select(order), [float(now[i]) for i in order]
    if repairs:
        report["repairs"] = repairs
    seconds["global_and_pose"] = time.perf_counter() - t1
    report["starts"] = [{"frame": l, "loss": x} for l, x in zip(hyp.labels, losses)]

    # The best, and rivals the evidence cannot rule out: a loss within rival_ratio and a body
    # that differs (another basin, not the same fit twice).
    keep = [0]
    with torch.no_grad():
        vb = model(hyp.params()).vertices
        back = [frames[int(f)].inverse().apply(vb[i].double()) for i, f in enumerate(hyp.tags["frame"])]  # data frame
    for i in range(1, hyp.size):
        if len(keep) > config.retries or losses[i] > config.rival_ratio * losses[0]:
            break
        if all(float((back[i] - back[k]).norm(dim=-1).mean()) * frames[0].scale > 0.03 for k in keep):
            keep.append(i)
    hyp = hyp.select(keep)
    t2 = time.perf_counter()
    data["trees"] = {int(f): cKDTree(pts[int(f)].numpy()) for f in hyp.tags["frame"]}
    data["body_points"] = config.chamfer_points * 2
    if nrm is not None and obs.mesh is None and config.viewpoint is None:
        # Point-cloud normals may have any sign: orient them by the bodies found so far.
        with torch.no_grad():
            vb = model(hyp.params()).vertices
        nrm = nrm.clone()
        for b, f in enumerate(hyp.tags["frame"]):
            grad = _field_gradients(MeshField(vb[b], model.faces), pts[int(f)])
            nrm[int(f)] = torch.where(((nrm[int(f)] * grad).sum(-1) < 0)[:, None], -nrm[int(f)], nrm[int(f)])
        data["nrm"] = nrm
    full_terms = {"full": 1.0, **priors}
    if learned is not None and config.w_corr_full > 0:
        full_terms["corr"] = config.w_corr_full
    hyp = stage(Stage("full", ("orient", "transl", "pose", "shape"), full_terms, config.iters_full, lr=0.01,
                      lr_scale=lrs, eta_min=0.1, patience=config.patience, tol=config.tol, rank_by=("full",)), hyp)  # fmt: skip
    # The fit that explains the data best (robust mean data-to-body distance).
    results = []
    with torch.no_grad():
        vb = model(hyp.params()).vertices
        sub_i = torch.randperm(pts.shape[1], generator=g)[:5000]
        for b, f in enumerate(hyp.tags["frame"]):
            dd = MeshField(vb[b], model.faces).query_outside(pts[int(f)][sub_i][None], with_semantics=False).sdf[0]
            err = float(robust(dd, config.robust_scale).mean()) if config.robust_scale else float(dd.mean())
            results.append((err, b, dd))
    results.sort(key=lambda r: r[0])
    fit_err, b, dd = results[0]
    report["attempts"] = [{"frame": hyp.labels[i], "data_to_body_m": e} for e, i, _ in results]
    best = hyp.select([b])
    fi = int(best.tags["frame"][0])
    params = best.params().detach()
    with torch.no_grad():
        vertices = model(params).vertices[0]
    seconds["full"] = time.perf_counter() - t2
    seconds["total"] = time.perf_counter() - t_start
    limit = _fail_limit(config)
    far = float((dd > limit).double().mean())
    converged = far <= config.fail_fraction
    report.update({
        "frame": best.labels[0], "to_body": frames[fi].to_dict(), "loss_pose_stage": losses[0], "loss_full_stage": stages_report[-1]["losses"][0],
        "data_to_body_m": fit_err, "data_far_fraction": far, "converged": converged, "stages": stages_report, "seconds": seconds,
    })  # fmt: skip
    if not converged:
        report["failure"] = (f"{100 * far:.1f}% of the data lie more than {100 * limit:.0f} cm from the fitted body "
                             f"(allowed {100 * config.fail_fraction:.0f}%): a limb or pose was probably missed")  # fmt: skip
    return FitResult(params, frames[fi], vertices, model.faces, report)


def _fail_limit(config: FitConfig) -> float:
    """Metres beyond which data counts as unexplained by the body: ``fail_distance``, times 4
    for dressed data (a dress or a coat hangs 10 cm and more off the legs; at 2x every dress
    of the benchmark was reported failed and got no dressed surface, with the body itself
    7-10 mm from the truth)."""
    return config.fail_distance * (4.0 if config.clothing else 1.0)


def _angle(R1: torch.Tensor, R2: torch.Tensor) -> float:
    """Angle (radians) of the rotation between two rotation matrices."""
    return rotation_angle(R1, R2)


def _field_gradients(field, points: torch.Tensor, chunk: int = 50000) -> torch.Tensor:
    out = []
    for s in range(0, points.shape[0], chunk):
        p = points[s : s + chunk].detach().clone().requires_grad_(True)
        sdf = field(p[None], with_semantics=False).sdf
        (gr,) = torch.autograd.grad(sdf.sum(), p)
        out.append(torch.nn.functional.normalize(gr, dim=-1))
    return torch.cat(out)
