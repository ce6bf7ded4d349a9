"""The pose set (real motion on Anny) and realistic random people.

The pose set is every frame of the CMU clips shipped in ``data/mocap/cmu`` (10 fps), retargeted
onto Anny's mean body by :func:`humanfield.data.mocap.retarget` and stored in the package
(``data/assets/cmu_poses.npz``, rebuilt by ``scripts/build_pose_set.py``). It is split by
*subject*, so the validation and test subjects are people the learned models never saw:

* train: 01 (playground climbing, hanging, sitting), 03 (walking on uneven terrain), 07 (walks),
  131 (walk, hop, duck, jump), 135 (martial-arts kata, kicks, punches);
* val: 05 (modern dance), 55 (lambada);
* test: 02 (walk, run, jump, punch, bend and scoop, swordplay, washing), 35 (walks and runs).

:func:`sample_people` draws people: shapes from Anny's population model (its WHO-calibrated
height and weight by age; :func:`population_shapes`) or the project's sampler, poses from the
pose set (mirrored at random, optionally perturbed), the learned prior, or the uniform sampler.
"""

from __future__ import annotations

import dataclasses
import functools
import pathlib

import numpy as np
import torch

from humanfield.body.params import BodyParams

SPLITS: dict[str, tuple[str, ...]] = {
    "train": ("01", "03", "07", "131", "135"),
    "val": ("05", "55"),
    "test": ("02", "35"),
}
POSE_SET_FORMAT = "humanfield.pose_set/1"


def pose_set_path() -> pathlib.Path:
    return pathlib.Path(__file__).resolve().parent / "assets" / "cmu_poses.npz"


@dataclasses.dataclass
class PoseSet:
    """Frames of real motion on Anny's mean body.

    Attributes:
        global_orient: (N, 3) root rotation vectors (Z up, the clip's own heading).
        body_pose: (N, J, 3) rotation vectors of all of Anny's joints (undriven ones at rest).
        transl: (N, 3) root translation, metres, ground at z = 0 per clip.
        subject, clip: (N,) CMU subject and clip names; frame: (N,) index within the clip.
        driven: the joints the clips set (the rest are at rest).
        joint_names: Anny's joints.
    """

    global_orient: torch.Tensor
    body_pose: torch.Tensor
    transl: torch.Tensor
    subject: np.ndarray
    clip: np.ndarray
    frame: np.ndarray
    driven: list[str]
    joint_names: list[str]

    def __len__(self) -> int:
        return int(self.global_orient.shape[0])

    def select(self, index) -> "PoseSet":
        index = torch.as_tensor(index)
        ix = index.numpy()
        return PoseSet(self.global_orient[index], self.body_pose[index], self.transl[index], self.subject[ix],
                       self.clip[ix], self.frame[ix], self.driven, self.joint_names)  # fmt: skip

    def split(self, name: str) -> "PoseSet":
        if name not in SPLITS:
            raise ValueError(f"unknown split {name!r} (available: {', '.join(SPLITS)})")
        return self.select(np.nonzero(np.isin(self.subject, SPLITS[name]))[0])

    def driven_index(self) -> torch.Tensor:
        return torch.tensor([self.joint_names.index(n) for n in self.driven])

    def params(self, shape: torch.Tensor | None = None) -> BodyParams:
        """All frames as BodyParams (shape (N, S) or the mean body)."""
        n = len(self)
        shape = torch.full((n, 6), 0.5) if shape is None else shape
        return BodyParams(self.global_orient, self.body_pose, self.transl, shape)


def build_pose_set(model, root: str | pathlib.Path, progress=None) -> dict[str, np.ndarray]:
    """Retarget every ``root/<subject>/<clip>.bvh`` onto Anny's mean body (the arrays
    :func:`load_pose_set` reads; :func:`save_pose_set` writes them)."""
    from humanfield.data.mocap import parse_bvh, retarget

    files = sorted(pathlib.Path(root).glob("*/*.bvh"))
    if not files:
        raise ValueError(f"{root}: no BVH clips under <subject>/<clip>.bvh")
    cols: dict[str, list] = {k: [] for k in ("global_orient", "driven_pose", "transl", "subject", "clip", "frame")}
    driven = None
    for k, f in enumerate(files):
        motion = retarget(parse_bvh(f), model)
        if driven is None:
            driven = motion.driven
        idx = [model.joint_names.index(n) for n in driven]
        T = motion.params.batch_size
        cols["global_orient"].append(motion.params.global_orient.numpy())
        cols["driven_pose"].append(motion.params.body_pose[:, idx].numpy())
        cols["transl"].append(motion.params.transl.numpy())
        cols["subject"] += [f.parent.name] * T
        cols["clip"] += [f.stem] * T
        cols["frame"].append(np.arange(T))
        if progress:
            progress("retarget", (k + 1) / len(files))
    return {
        "format": np.array(POSE_SET_FORMAT),
        "global_orient": np.concatenate(cols["global_orient"]).astype(np.float32),
        "driven_pose": np.concatenate(cols["driven_pose"]).astype(np.float32),
        "transl": np.concatenate(cols["transl"]).astype(np.float32),
        "subject": np.array(cols["subject"]),
        "clip": np.array(cols["clip"]),
        "frame": np.concatenate(cols["frame"]).astype(np.int32),
        "driven": np.array(driven),
        "joint_names": np.array(model.joint_names),
    }


def save_pose_set(arrays: dict[str, np.ndarray], path: str | pathlib.Path) -> None:
    with open(path, "wb") as fh:
        np.savez_compressed(fh, **arrays)


@functools.lru_cache(maxsize=2)
def _load_arrays(path: str) -> dict[str, np.ndarray]:
    p = pathlib.Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p}: the pose set is missing (rebuild it with scripts/build_pose_set.py)")
    with np.load(p, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def load_pose_set(split: str | None = None, path: str | pathlib.Path | None = None) -> PoseSet:
    """The shipped pose set (all subjects, or one split: "train", "val", "test")."""
    a = _load_arrays(str(path or pose_set_path()))
    names = [str(n) for n in a["joint_names"]]
    driven = [str(n) for n in a["driven"]]
    n = a["global_orient"].shape[0]
    pose = torch.zeros(n, len(names), 3)
    pose[:, [names.index(d) for d in driven]] = torch.from_numpy(a["driven_pose"])
    ps = PoseSet(torch.from_numpy(a["global_orient"]), pose, torch.from_numpy(a["transl"]), a["subject"].astype(str),
                 a["clip"].astype(str), a["frame"], driven, names)  # fmt: skip
    return ps.split(split) if split else ps


@functools.lru_cache(maxsize=4)
def _motion_limits(model, split: str, q: float) -> tuple[list[int], torch.Tensor, torch.Tensor]:
    from humanfield.body.sampler import hinge_limits

    ps = load_pose_set(split)
    if list(ps.joint_names) != list(model.joint_names):
        raise ValueError("the pose set was retargeted onto another skeleton than this model's")
    p = BodyParams(ps.global_orient, ps.body_pose, ps.transl, torch.full((len(ps), model.num_shape), 0.5))
    both = torch.cat([p.body_pose, mirror(p, ps.joint_names, torch.ones(len(ps), dtype=torch.bool)).body_pose]).float()
    idx = [ps.joint_names.index(n) for n in ps.driven if not n.startswith("toe")]
    vec = both[:, idx].clone()
    for j, axis, _, _ in hinge_limits(model):  # a hinge's box is of its rotation off the hinge axis
        if j in idx:
            h = vec[:, idx.index(j)]
            vec[:, idx.index(j)] = h - (h @ axis)[:, None] * axis
    bounds = torch.quantile(vec, torch.tensor([q, 1.0 - q]), dim=0)  # (2, K, 3)
    moves = ((bounds[1] - bounds[0]) > 1e-3).any(-1)  # the retarget leaves some at rest (pelvis sides)
    return [j for j, m in zip(idx, moves.tolist()) if m], bounds[0][moves], bounds[1][moves]


def motion_limits(model, split: str = "train", q: float = 0.01) -> tuple[list[int], torch.Tensor, torch.Tensor]:
    """Per-component rotation-vector ranges of the joints the pose set drives (toes aside), over
    its ``split`` subjects' frames and their mirrors: the ``q`` and ``1 - q`` quantiles (joints
    the retarget never moves are left out). For the elbows and knees (the hinges of
    :func:`humanfield.body.sampler.hinge_limits`) the ranges are of the rotation's part off
    the hinge axis (the retargeted elbows carry 0.4 rad of it, median).

    Returns (joint indices into ``body_pose``, lo (K, 3), hi (K, 3)) as
    :func:`humanfield.body.sampler.pose_limits` does, for
    :class:`humanfield.body.priors.HandSetPosePrior`'s ``extra_limits``. Why: people in real
    motion leave the sampler's hand-set boxes all the time (arms hanging at the sides are 0.5-0.6
    rad past the shoulder box, the retargeted clavicles sit 0.4-0.6 rad past theirs), and a
    fitter whose prior forbids that pulls every arm away from the data."""
    idx, lo, hi = _motion_limits(model, split, float(q))
    return list(idx), lo.clone(), hi.clone()


# --------------------------------------------------------------------------- people
def population_shapes(model, count: int, seed: int = 0, min_age: float = 5.0, max_age: float = 90.0) -> torch.Tensor:
    """(count, S) phenotypes from Anny's own population model (``anny.shape_distribution``:
    morphological age uniform in [min_age, max_age] years, gender uniform, height, weight,
    muscle and proportions from its WHO-calibrated Beta distributions given age and gender)."""
    dist = _shape_distribution(model._model(torch.float64))
    lo, hi = torch.tensor(float(min_age), dtype=torch.float64), torch.tensor(float(max_age), dtype=torch.float64)
    dist.morphological_age_distribution = torch.distributions.Uniform(lo, hi)
    # anny samples from torch's global generator: seed a forked copy so callers' streams stay.
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        _, pheno = dist.sample(count)
    # Local modifiers (an "anny-local" model) stay at 0.5, the unmodified body.
    return torch.stack([pheno[n].clamp(0, 1) if n in pheno else torch.full((count,), 0.5, dtype=torch.float64)
                        for n in model.shape_names], dim=1).float()  # fmt: skip


def _shape_distribution(base):
    from humanfield.body.priors import shape_distribution

    return shape_distribution(base)


def mirror(params: BodyParams, joint_names: list[str], flip: torch.Tensor) -> BodyParams:
    """Mirror the bodies where ``flip`` (B,) is true (left-right reflection)."""
    from humanfield.data.mocap import mirror_params

    m = mirror_params(params, joint_names)
    f = flip.to(params.dtype)
    sel = lambda a, b, w: a * (1 - w) + b * w  # noqa: E731
    return BodyParams(
        sel(params.global_orient, m.global_orient, f[:, None]),
        sel(params.body_pose, m.body_pose, f[:, None, None]),
        sel(params.transl, m.transl, f[:, None]),
        params.shape,
        params.model,
    )


def mocap_poses(
    model,
    count: int,
    seed: int = 0,
    split: str | None = "train",
    mirror_prob: float = 0.5,
    perturb: float = 0.0,
    yaw_range: float = np.pi,
    pose_set: PoseSet | None = None,
    limb_mix: float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Random frames of the pose set: (global_orient (B,3), body_pose (B,J,3), frame index (B,)).

    The heading is replaced by a uniform yaw in [-yaw_range, yaw_range] about the vertical
    (the root's tilt is kept: a bending or lying person stays so); ``perturb`` adds Gaussian
    noise (radians, per rotation-vector component) to the driven joints; half the frames are
    mirrored (``mirror_prob``). With ``limb_mix`` > 0 each limb (:func:`limb_groups`) is, with
    that probability and independently of the others, taken from another random frame: new
    combinations of the same real limb motions, for learned models to generalise beyond the
    few subjects' whole-body poses. The random draws for ``limb_mix`` = 0 are unchanged.
    """
    from humanfield.geometry.rotations import rotmat_to_rotvec, rotvec_to_rotmat

    ps = pose_set or load_pose_set(split)
    g = torch.Generator().manual_seed(int(seed))
    pick = torch.randint(len(ps), (count,), generator=g)
    flip = torch.rand(count, generator=g) < mirror_prob
    yaw = (2 * torch.rand(count, generator=g) - 1) * yaw_range
    noise = torch.randn(count, len(ps.driven), 3, generator=g) * perturb
    p = BodyParams(ps.global_orient[pick], ps.body_pose[pick].clone(), torch.zeros(count, 3), torch.full((count, model.num_shape), 0.5), model.name)
    p = mirror(p, ps.joint_names, flip)
    pose = p.body_pose
    if limb_mix > 0:
        groups = limb_groups(ps.driven, ps.joint_names)
        donor = torch.randint(len(ps), (count, len(groups)), generator=g)
        take = torch.rand(count, len(groups), generator=g) < limb_mix
        dflip = torch.rand(count, len(groups), generator=g) < mirror_prob
        for k, joints in enumerate(groups.values()):
            rows = torch.nonzero(take[:, k]).flatten()
            if rows.numel():
                d = BodyParams(ps.global_orient[donor[rows, k]], ps.body_pose[donor[rows, k]].clone(), torch.zeros(len(rows), 3),
                               torch.full((len(rows), model.num_shape), 0.5), model.name)  # fmt: skip
                d = mirror(d, ps.joint_names, dflip[rows, k])
                pose[rows[:, None], joints[None]] = d.body_pose[:, joints]
    if perturb > 0:
        di = ps.driven_index()
        pose[:, di] = pose[:, di] + noise
    # Heading: remove the root's own yaw (the heading of its forward axis), apply a random one:
    # R' = Rz(yaw) Rz(-heading) R keeps any tilt (a bending or lying person stays so).
    R = rotvec_to_rotmat(p.global_orient)
    fwd = -R[:, :, 1]  # the body's forward is -Y
    heading = torch.atan2(fwd[:, 0], -fwd[:, 1])  # 0 when facing -Y
    z = torch.zeros(count)
    turn = rotvec_to_rotmat(torch.stack([z, z, yaw - heading], dim=1))
    return rotmat_to_rotvec(turn @ R), pose, pick


def limb_groups(driven: list[str], joint_names: list[str]) -> dict[str, torch.Tensor]:
    """The driven joints of each limb, as indices into ``joint_names``: {"arm.L", "arm.R",
    "leg.L", "leg.R"} (a leg: the pelvis side, thigh, shin, foot and toes; an arm: every other
    joint of that side, from the clavicle to the wrist). The spine, neck and head belong to none."""
    leg = ("pelvis", "upperleg", "lowerleg", "foot", "toe")
    out: dict[str, list[int]] = {"arm.L": [], "arm.R": [], "leg.L": [], "leg.R": []}
    for n in driven:
        side = n.rsplit(".", 1)[-1] if "." in n else None
        if side in ("L", "R"):
            out[("leg." if n.startswith(leg) else "arm.") + side].append(joint_names.index(n))
    return {k: torch.tensor(v, dtype=torch.long) for k, v in out.items()}


POSE_SOURCES = ("mocap", "prior", "uniform")
SHAPE_SOURCES = ("population", "sampler")


def sample_people(
    model,
    count: int,
    seed: int = 0,
    poses: str = "mocap",
    shapes: str = "population",
    split: str | None = "train",
    perturb: float = 0.0,
    yaw_range: float = np.pi,
    prior=None,
    pose_scale: float = 1.0,
) -> BodyParams:
    """``count`` random people standing on the ground (lowest skin point at z = 0), centred
    horizontally at the origin, reproducible by seed.

    Args:
        poses: "mocap" (frames of the pose set's ``split``, mirrored at random, ``perturb``
            radians of noise; ``split`` None: every subject), "prior" (drawn from ``prior``, a :class:`PosePrior`; the root
            upright), or "uniform" (the hand-set sampler, ``pose_scale``).
        shapes: "population" (:func:`population_shapes`) or "sampler" (the project sampler's
            phenotype distribution).
        yaw_range: heading uniform in [-yaw_range, yaw_range] (0 faces -Y).
    """
    from humanfield.body.sampler import SamplerConfig, sample_bodies

    if poses not in POSE_SOURCES:
        raise ValueError(f"unknown pose source {poses!r} (available: {', '.join(POSE_SOURCES)})")
    if shapes not in SHAPE_SOURCES:
        raise ValueError(f"unknown shape source {shapes!r} (available: {', '.join(SHAPE_SOURCES)})")
    base = sample_bodies(model, count, seed=seed, config=SamplerConfig(pose_scale=pose_scale, yaw_range=yaw_range))
    shape = population_shapes(model, count, seed=seed + 1) if shapes == "population" else base.shape
    if poses == "mocap":
        orient, pose, _ = mocap_poses(model, count, seed=seed + 2, split=split, perturb=perturb, yaw_range=yaw_range)
    elif poses == "prior":
        if prior is None:
            raise ValueError("poses='prior' needs a pose prior")
        orient, pose = base.global_orient, prior.sample(count, seed=seed + 2).to(base.body_pose)
    else:
        orient, pose = base.global_orient, base.body_pose
    return _on_ground(model, orient, pose, shape)


def pose_starts_path() -> pathlib.Path:
    return pathlib.Path(__file__).resolve().parent / "assets" / "pose_starts.npz"


def build_pose_starts(model, count: int = 12, split: str = "train", stride: int = 4, neighbours: int = 15, categories: bool = True) -> dict[str, np.ndarray]:
    """Starting poses for fitting that cover the pose set's extremes (arms raised, sitting,
    crouching, kicks...): farthest-point sampling of the ``split``'s frames (every ``stride``-th,
    and their mirror images) in the space of root-relative joint positions of the mean body,
    from the rest pose; each pick is then replaced by the medoid of its ``neighbours`` nearest
    frames (so a single glitchy frame is never a start).

    With ``categories``, the medoid frame of each hard pose family follows (the same families
    the hard-pose benchmark draws from held-out subjects, here from ``split``): both arms above
    the head, the left knee raised and its mirror image (the right), a crouch, and a seated
    pose (the frames' median upper body on hips flexed 1.45 rad and knees 1.6 rad: the pose set
    has no one on a chair). A far-flung farthest-point pick is an extreme of one joint; these
    are the typical members of the families a person is scanned in.

    Returns {"body_pose": (N, J, 3), "subject", "clip", "frame", "mirrored", "kind": (N,)}
    ("kind": "spread" for the farthest-point picks, else the family; the rest pose is not among
    them)."""
    ps = load_pose_set(split)
    idx = np.arange(0, len(ps), stride)
    sub = ps.select(idx)
    n = len(sub)
    p = BodyParams(torch.zeros(n, 3), sub.body_pose.float(), torch.zeros(n, 3), torch.full((n, model.num_shape), 0.5), model.name)
    flip = torch.ones(n, dtype=torch.bool)
    both = mirror(p, ps.joint_names, flip)
    pose = torch.cat([p.body_pose, both.body_pose])
    src = np.concatenate([idx, idx])
    feats = []
    with torch.no_grad():
        for s in range(0, pose.shape[0], 256):
            q = pose[s : s + 256]
            b = q.shape[0]
            out = model(BodyParams(torch.zeros(b, 3), q, torch.zeros(b, 3), torch.full((b, model.num_shape), 0.5), model.name))
            j = out.joints
            feats.append((j - j[:, :1]).reshape(b, -1))
        rest = model(model.neutral_params(1)).joints
    x = torch.cat(feats).double()
    r = (rest - rest[:, :1]).reshape(1, -1).double()
    dmin = (x - r).norm(dim=1)
    picks = []
    for _ in range(count):
        k = int(dmin.argmax())
        picks.append(k)
        dmin = torch.minimum(dmin, (x - x[k]).norm(dim=1))
    chosen = []
    for k in picks:
        near = torch.topk((x - x[k]).norm(dim=1), neighbours, largest=False).indices
        dd = torch.cdist(x[near], x[near]).sum(1)
        chosen.append(int(near[dd.argmin()]))
    kinds = ["spread"] * len(chosen)
    poses = [pose[c] for c in chosen]
    if categories:
        names = ["root"] + list(model.joint_names)
        jz = x.reshape(x.shape[0], -1, 3)[..., 2]
        col = lambda nm: jz[:, names.index(nm)]  # noqa: E731
        head = col("head")
        height = head - jz.amin(1)
        families = {
            "arms_up": (col("wrist.L") > head + 0.1) & (col("wrist.R") > head + 0.1),
            "knee_raised": col("lowerleg01.L") - col("upperleg01.L") > -0.15,
            "crouch": height < 0.72 * height.median(),
        }
        g = torch.Generator().manual_seed(0)
        for fam, sel in families.items():
            members = torch.nonzero(sel)[:, 0]
            if members.numel() == 0:
                continue
            if members.numel() > 400:
                members = members[torch.randperm(members.numel(), generator=g)[:400]]
            k = int(members[torch.cdist(x[members], x[members]).sum(1).argmin()])
            chosen.append(k)
            kinds.append(fam)
            poses.append(pose[k])
            if fam == "knee_raised":  # its mirror image: the right knee raised
                k2 = (k + n) % (2 * n)
                chosen.append(k2)
                kinds.append(fam)
                poses.append(pose[k2])
        # Seated: the upper body of the median frame (the medoid of all), hips and knees bent.
        from humanfield.body.sampler import hinge_limits

        members = torch.randperm(x.shape[0], generator=g)[:400]
        k = int(members[torch.cdist(x[members], x[members]).sum(1).argmin()])
        sit = pose[k].clone()
        for bone in ("upperleg01.L", "upperleg01.R"):
            sit[model.joint_names.index(bone)] = torch.tensor([-1.45, 0.0, 0.0])
        for i, axis, lo, hi in hinge_limits(model):
            if model.joint_names[i].startswith("lowerleg"):
                sit[i] = 1.6 * axis
        for bone in ("foot.L", "foot.R"):
            sit[model.joint_names.index(bone)] = 0.0
        chosen.append(k)
        kinds.append("seated")
        poses.append(sit)
    ci = np.asarray(chosen)
    return {
        "body_pose": torch.stack(poses).numpy().astype(np.float32),
        "subject": ps.subject[src[ci]],
        "clip": ps.clip[src[ci]],
        "frame": ps.frame[src[ci]],
        "mirrored": (ci >= n),
        "kind": np.asarray(kinds),
    }


@functools.lru_cache(maxsize=1)
def load_pose_starts() -> dict[str, np.ndarray]:
    """The shipped starting poses (``scripts/build_pose_starts.py``; :func:`build_pose_starts`)."""
    with np.load(pose_starts_path(), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


HARD_POSES = ("arms_up", "knee_raised", "crouch", "sitting", "lying")


@functools.lru_cache(maxsize=4)
def _held_out_joints(model_name: str, splits: tuple[str, ...]):
    from humanfield.body import load_body_model

    model = load_body_model(model_name)
    ps = load_pose_set()
    ps = ps.select(np.nonzero(np.isin(ps.subject, sum((SPLITS[s] for s in splits), ())))[0])
    out = []
    with torch.no_grad():
        for s in range(0, len(ps), 256):
            b = min(256, len(ps) - s)
            p = BodyParams(ps.global_orient[s : s + b].float(), ps.body_pose[s : s + b].float(), torch.zeros(b, 3), torch.full((b, model.num_shape), 0.5), model.name)
            out.append(model(p).joints)
    return ps, torch.cat(out)


def hard_pose_frames(model, kind: str, splits: tuple[str, ...] = ("val", "test")) -> PoseSet:
    """Frames of the held-out subjects (never seen by the prior or the starts) in a hard
    pose: "arms_up" (both wrists 10 cm above the head joint, the skull's base: hands above the
    head, not at the ears), "knee_raised" (a knee within 15 cm of its
    hip's height), "crouch" (the head lower than 72 % of the median frame's). "sitting" and
    "lying" have no such frames; :func:`hard_people` makes them from any held-out frame."""
    ps, j = _held_out_joints(model.name, tuple(splits))
    names = ["root"] + list(model.joint_names)
    z = j[..., 2]
    col = lambda n: z[:, names.index(n)]  # noqa: E731
    head = col("head")
    if kind == "arms_up":
        sel = (col("wrist.L") > head + 0.1) & (col("wrist.R") > head + 0.1)
    elif kind == "knee_raised":
        sel = torch.maximum(col("lowerleg01.L") - col("upperleg01.L"), col("lowerleg01.R") - col("upperleg01.R")) > -0.15
    elif kind == "crouch":
        h = head - z.amin(1)
        sel = h < 0.72 * h.median()
    elif kind in ("sitting", "lying"):
        sel = torch.ones(len(ps), dtype=torch.bool)
    else:
        raise ValueError(f"unknown hard pose {kind!r} (available: {', '.join(HARD_POSES)})")
    return ps.select(torch.nonzero(sel)[:, 0])


def hard_people(model, kind: str, count: int, seed: int = 0) -> BodyParams:
    """``count`` people (population shapes) in held-out hard poses of ``kind`` (see
    :func:`hard_pose_frames`), reproducible by seed. "sitting": the frame's upper body on
    hips flexed 1.3-1.6 rad and knees 1.4-1.8 rad (the pose of a person on a chair); "lying":
    the frame's pose with the root turned 80-100 degrees about a horizontal axis (on the back,
    front or side). Half of them are mirrored; heading uniform."""

    ps = hard_pose_frames(model, kind)
    g = torch.Generator().manual_seed(int(seed) + 31)
    orient, pose, _ = mocap_poses(model, count, seed=seed, pose_set=ps, yaw_range=np.pi)
    if kind == "sitting":
        hip_knee = torch.rand(count, 2, generator=g)  # the draws in the order of earlier releases
        pose = chair_pose(model, pose, 1.3 + 0.3 * hip_knee[:, 0], 1.4 + 0.4 * hip_knee[:, 1])
    if kind == "lying":
        ang = torch.deg2rad(80 + 20 * torch.rand(count, generator=g))
        az = 2 * np.pi * torch.rand(count, generator=g)
        orient = lying_orient(orient, ang, az)
    shape = population_shapes(model, count, seed=seed + 1)
    return _on_ground(model, orient, pose, shape)


def chair_pose(model, pose: torch.Tensor, hip: torch.Tensor, knee: torch.Tensor, which: torch.Tensor | None = None) -> torch.Tensor:
    """``pose`` (B, J, 3) with the legs of a person on a chair: both hips flexed by ``hip``
    (B,) and both knees by ``knee`` (B,) radians, the feet at rest; rows where ``which``
    (B,) bool is False are kept. The upper body is the frame's own. Returns a new tensor."""
    from humanfield.body.sampler import hinge_limits

    pose = pose.clone()
    rows = torch.ones(pose.shape[0], dtype=torch.bool) if which is None else which
    hip, knee = hip.to(pose.dtype), knee.to(pose.dtype)
    for bone in ("upperleg01.L", "upperleg01.R"):
        j = model.joint_names.index(bone)
        pose[rows, j] = torch.stack([-hip, torch.zeros_like(hip), torch.zeros_like(hip)], 1)[rows]
    for i, axis, lo, hi in hinge_limits(model):
        if model.joint_names[i].startswith("lowerleg"):
            pose[rows, i] = (knee[:, None] * axis.to(pose.dtype))[rows]
    for bone in ("foot.L", "foot.R"):
        pose[rows, model.joint_names.index(bone)] = 0.0
    return pose


def lying_orient(orient: torch.Tensor, angle: torch.Tensor, azimuth: torch.Tensor, which: torch.Tensor | None = None) -> torch.Tensor:
    """Root rotations (B, 3) turned by ``angle`` (B,) radians about the horizontal axis at
    ``azimuth`` (B,) radians: a person standing becomes one lying (on the back, front or side
    by the axis). Rows where ``which`` (B,) bool is False are kept."""
    from humanfield.geometry.rotations import rotmat_to_rotvec, rotvec_to_rotmat

    axis = torch.stack([torch.cos(azimuth), torch.sin(azimuth), torch.zeros_like(azimuth)], 1).to(orient.dtype)
    turned = rotmat_to_rotvec(rotvec_to_rotmat(axis * angle.to(orient.dtype)[:, None]) @ rotvec_to_rotmat(orient))
    return turned if which is None else torch.where(which[:, None], turned, orient)


def _on_ground(model, orient: torch.Tensor, pose: torch.Tensor, shape: torch.Tensor) -> BodyParams:
    """Bodies (B,) translated so that each stands centred on x, y with its lowest point at z = 0."""
    params = BodyParams(orient.float(), pose.float(), torch.zeros(orient.shape[0], 3), shape.float(), model.name)
    with torch.no_grad():
        v = model(params).vertices
    lo, hi = v.amin(1), v.amax(1)
    shift = torch.stack([-(lo[:, 0] + hi[:, 0]) / 2, -(lo[:, 1] + hi[:, 1]) / 2, -lo[:, 2]], dim=1)
    return BodyParams(params.global_orient, params.body_pose, shift, params.shape, model.name)
