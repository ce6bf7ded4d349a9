"""The ``BodyModel`` interface and its default implementation on Anny.

Anny (Apache-2.0 code, CC0 MakeHuman assets) is built once (~50 s) and cached by anny under
``humanfield.paths.anny_cache_dir()``; later loads take about a second.
"""

from __future__ import annotations

import abc
import contextlib
import dataclasses
import functools
import math
import threading

import numpy as np
import torch

from humanfield.body.keypoints import (
    BLAZEPOSE33_NAMES,
    BLAZEPOSE_SOURCES,
    COCO17_NAMES,
    COCO_FEET_NAMES,
)
from humanfield.body.output import BodyOutput
from humanfield.body.params import BodyParams
from humanfield.body.parts import PART_NAMES, bone_to_part
from humanfield.geometry.rotations import rigid_to_homogeneous, rotvec_to_rotmat


class BodyModel(abc.ABC):
    """A differentiable parametric body: ``BodyParams`` -> ``BodyOutput``.

    Implementations hold no per-body state: every parameter is an argument of ``forward``.
    """

    name: str
    joint_names: list[str]  # J posed joints (root excluded; the root is ``global_orient``)
    shape_names: list[str]  # S shape-code entries
    part_names: list[str]

    @property
    @abc.abstractmethod
    def faces(self) -> torch.Tensor:
        """(F, 3) long triangle indices."""

    @property
    @abc.abstractmethod
    def semantics(self) -> torch.Tensor:
        """(V, 3) per-vertex semantics code in [0, 1]^3 (float32)."""

    @property
    @abc.abstractmethod
    def part(self) -> torch.Tensor:
        """(V,) long per-vertex part label."""

    @abc.abstractmethod
    def forward(self, params: BodyParams) -> BodyOutput:
        """Pose and shape the body. Differentiable w.r.t. every field of ``params``."""

    def __call__(self, params: BodyParams) -> BodyOutput:
        return self.forward(params)

    def vertices_at(self, params: BodyParams, index: torch.Tensor) -> torch.Tensor:
        """(B, K, 3) posed vertices ``index`` (K,): ``self(params).vertices[:, index]`` (a model
        may compute them alone, faster)."""
        return self(params).vertices[:, index]

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    @property
    def num_shape(self) -> int:
        return len(self.shape_names)

    def neutral_params(self, batch_size: int = 1, dtype: torch.dtype = torch.float32) -> BodyParams:
        """Rest pose, shape code 0.5 (the mean body), at the origin."""
        return BodyParams(
            global_orient=torch.zeros(batch_size, 3, dtype=dtype),
            body_pose=torch.zeros(batch_size, self.num_joints, 3, dtype=dtype),
            transl=torch.zeros(batch_size, 3, dtype=dtype),
            shape=torch.full((batch_size, self.num_shape), 0.5, dtype=dtype),
            model=self.name,
        )

    def check_params(self, params: BodyParams) -> None:
        """Raise ``ValueError`` if ``params`` do not fit this model."""
        if params.model != self.name:
            raise ValueError(f"parameters are for body model {params.model!r}, not {self.name!r}")
        if params.num_joints != self.num_joints:
            raise ValueError(f"body_pose has {params.num_joints} joints, {self.name} expects {self.num_joints}")
        if params.shape.shape[1] != self.num_shape:
            raise ValueError(f"shape has {params.shape.shape[1]} entries, {self.name} expects {self.num_shape}")


def _largest_component(faces: np.ndarray, num_vertices: int) -> np.ndarray:
    """Vertex indices of the largest face-connected component (anny ships eyes and teeth as
    separate closed shells inside the head; the body surface is the largest one).

    Vertices in no face count as components of their own. scipy's sparse graph search (a few
    milliseconds; trimesh's took 0.9 s of every command's start)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]]])
    graph = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(num_vertices, num_vertices))
    _, label = connected_components(graph, directed=False)
    return np.flatnonzero(label == np.bincount(label).argmax())


@dataclasses.dataclass
class Skinning:
    """A posed body's linear-blend-skinning rig (float64; body world, metres, Z up).

    bone_names, bone_parents: J bones (the root first; parent -1 for it).
    rest_bones: (J, 4, 4) bone-to-world transforms of the shaped body at rest (the bind pose).
    posed_bones: (B, J, 4, 4) the same bones posed.
    rest_vertices: (V, 3) the shaped body at rest.
    indices, weights: (V, K) each vertex's bones and weights (rows sum to 1; zeros pad).
    """

    bone_names: list[str]
    bone_parents: list[int]
    rest_bones: torch.Tensor
    posed_bones: torch.Tensor
    rest_vertices: torch.Tensor
    indices: torch.Tensor
    weights: torch.Tensor

    def skin(self, bones: torch.Tensor | None = None, influences: int | None = None) -> torch.Tensor:
        """(V, 3) vertices posed by ``bones`` ((J, 4, 4); default the first posed frame), with
        each vertex's ``influences`` largest weights renormalised (default: all of them)."""
        idx, w = limit_influences(self.indices, self.weights, influences)
        bones = self.posed_bones[0] if bones is None else bones
        M = (bones.double() @ torch.linalg.inv(self.rest_bones))[idx]  # (V, K, 4, 4)
        A = (w[..., None, None] * M).sum(1)
        return (A[:, :3, :3] @ self.rest_vertices[..., None])[..., 0] + A[:, :3, 3]


def limit_influences(indices: torch.Tensor, weights: torch.Tensor, influences: int | None) -> tuple[torch.Tensor, torch.Tensor]:
    """Keep each vertex's ``influences`` largest weights (all when None), renormalised to sum
    to 1; (V, n) bone indices and weights, the largest first, zero weights padded with bone 0."""
    w, order = torch.sort(weights.double(), dim=1, descending=True)
    idx = indices.long().gather(1, order)
    if influences is not None:
        if influences < 1:
            raise ValueError(f"influences must be at least 1, got {influences}")
        w, idx = w[:, :influences], idx[:, :influences]
        if w.shape[1] < influences:
            pad = influences - w.shape[1]
            w = torch.cat([w, torch.zeros(len(w), pad, dtype=w.dtype)], 1)
            idx = torch.cat([idx, torch.zeros(len(idx), pad, dtype=idx.dtype)], 1)
    w = w / w.sum(1, keepdim=True).clamp_min(1e-12)
    idx = torch.where(w > 0, idx, torch.zeros_like(idx))
    return idx, w


class AnnyBody(BodyModel):
    """Anny's full body (default rig and topology, six phenotypes), outer skin only.

    * ``joint_names``: the 103 non-root Anny bones; rotations use anny's ``local-ref``
      parameterisation (at rest, each joint's axes are the world axes).
    * ``shape_names``: gender, age, muscle, weight, height, proportions, each in [0, 1].
    * Vertices: the largest connected shell of the Anny mesh (13,348 vertices, 26,692
      triangles, watertight); the eyes and teeth shells inside the head are dropped.
    """

    name = "anny"

    def __init__(self, device: str | torch.device = "cpu", local_changes: tuple[str, ...] = (), name: str | None = None) -> None:
        """``local_changes``: MakeHuman local modifiers (anny's ``local_changes``, e.g.
        ``LOCAL_SHAPE``) added as shape dimensions after the six phenotypes; the model is then
        named ``name`` (default "anny-local"). Every variant has the same mesh and skeleton."""
        from humanfield.fields._warp import warp

        warp()  # anny initialises warp; do it first, quietly (banner, no-GPU warning)
        import anny
        import anny.paths

        from humanfield.paths import anny_cache_dir

        anny.paths.set_anny_cache_path(anny_cache_dir())
        self.device = torch.device(device)
        base = anny.Anny(local_changes=list(local_changes) if local_changes else "none").to(device=self.device, dtype=torch.float64)
        if local_changes:
            self.name = name or "anny-local"
        self._models: dict[torch.dtype, torch.nn.Module] = {torch.float64: base}
        self._lock = threading.Lock()
        self.bone_labels: list[str] = list(base.bone_labels)
        self.bone_parents: list[int] = [int(x) for x in base.bone_parents]  # into bone_labels; -1 for the root
        self.joint_names = self.bone_labels[1:]
        self.phenotype_names = list(base.phenotype_labels)
        # Local modifiers in anny's own order; in BodyParams each is u in [0, 1] with 0.5 the
        # unmodified body: anny's value 2u - 1 in [-1, 1] (the range MakeHuman's sliders have).
        self.local_names = list(getattr(base, "local_change_labels", None) or [])
        self.shape_names = self.phenotype_names + self.local_names
        self.part_names = list(PART_NAMES)

        full_faces = base.faces.cpu().numpy().astype(np.int64)
        num_full = base.template_vertices.shape[0]
        keep = _largest_component(full_faces, num_full)
        remap = -np.ones(num_full, dtype=np.int64)
        remap[keep] = np.arange(len(keep))
        face_keep = np.all(remap[full_faces] >= 0, axis=1)
        self._keep = torch.as_tensor(keep, device=self.device)
        self._faces = torch.as_tensor(remap[full_faces[face_keep]], device=self.device)

        # Keypoint regressor (COCO-17 + feet): dense (K, V_full) weights.
        kp = anny.KeypointsRegressor.coco(base, labels=COCO_FEET_NAMES)
        self._coco_weights = {torch.float64: kp.regression_weights.detach().to(torch.float64)}

        # Mean rest body: semantics, parts, keypoint vertex picks.
        with torch.no_grad():
            rest = base(**self._shape_kwargs(torch.full((1, len(self.shape_names)), 0.5, dtype=torch.float64)))
        rest_v_full = rest["vertices"][0]
        rest_v = rest_v_full[self._keep]
        lo, hi = rest_v.min(0).values, rest_v.max(0).values
        self._semantics = ((rest_v - lo) / (hi - lo)).to(torch.float32)
        self.rest_vertices = rest_v.to(torch.float32)
        self.rest_joints = rest["bone_poses"][0, :, :3, 3].to(torch.float32)  # (J+1, 3)

        bone_part = torch.tensor([PART_NAMES.index(bone_to_part(b)) for b in self.bone_labels], device=self.device)
        w = base.vertex_bone_weights[self._keep]
        idx = base.vertex_bone_indices[self._keep]
        dominant = idx.gather(1, w.argmax(dim=1, keepdim=True))[:, 0]
        self._part = bone_part[dominant.long()]
        self.dominant_bone = dominant.long()  # (V,) index into bone_labels of each vertex's main bone

        self._blaze = self._blazepose_definition(rest_v, (self._coco_weights[torch.float64] @ rest_v_full).float())

    # ---------------------------------------------------------------- properties
    @property
    def faces(self) -> torch.Tensor:
        return self._faces

    @property
    def semantics(self) -> torch.Tensor:
        return self._semantics

    @property
    def part(self) -> torch.Tensor:
        return self._part

    # ---------------------------------------------------------------- internals
    def _blazepose_definition(self, rest_v: torch.Tensor, coco: torch.Tensor) -> list[tuple[str, int]]:
        """For each BlazePose landmark: ("coco", index) | ("bone", index) | ("vertex", index)."""
        rest_v = rest_v.float()
        head = self._part == PART_NAMES.index("head")
        head_idx = torch.nonzero(head)[:, 0]

        def nearest_head_vertex(p: torch.Tensor) -> int:
            d = (rest_v[head_idx] - p).norm(dim=-1)
            return int(head_idx[d.argmin()])

        c = {n: coco[i] for i, n in enumerate(COCO_FEET_NAMES)}
        fwd = torch.tensor([0.0, -1.0, 0.0])
        picks: dict[str, torch.Tensor] = {}
        for side, sgn in (("left", 1.0), ("right", -1.0)):
            e = c[f"{side}_eye"]
            inward = torch.tensor([-sgn, 0.0, 0.0])
            picks[f"{side}_eye_inner"] = e + 0.014 * inward + 0.01 * fwd
            picks[f"{side}_eye_outer"] = e - 0.014 * inward + 0.01 * fwd
            nose = c["nose"]
            picks[f"mouth_{side}"] = nose + torch.tensor([0.024 * sgn, 0.012, -0.045])
        out: list[tuple[str, int]] = []
        for name in BLAZEPOSE33_NAMES:
            kind, key = BLAZEPOSE_SOURCES[name]
            if kind == "coco":
                out.append(("coco", COCO_FEET_NAMES.index(key)))
            elif kind == "bone":
                out.append(("bone", self.bone_labels.index(key)))
            else:
                out.append(("vertex", nearest_head_vertex(picks[key])))
        return out

    def _model(self, dtype: torch.dtype) -> torch.nn.Module:
        with self._lock:
            if dtype not in self._models:
                import copy

                self._models[dtype] = copy.deepcopy(self._models[torch.float64]).to(dtype=dtype)
                self._coco_weights[dtype] = self._coco_weights[torch.float64].to(dtype)
            return self._models[dtype]

    def _shape_kwargs(self, shape: torch.Tensor) -> dict[str, torch.Tensor]:
        """BodyParams.shape (B, S) -> anny's phenotype and local-change arguments."""
        k = len(self.phenotype_names)
        out = {"phenotype_kwargs": shape[:, :k]}
        if self.local_names:
            out["local_changes_kwargs"] = 2.0 * shape[:, k:] - 1.0
        return out

    _REST_CACHE = 16  # rest bodies kept (a fit's pose-only stages reuse one)

    def _rest(self, model: torch.nn.Module, shape: torch.Tensor) -> dict[str, torch.Tensor]:
        """Anny's rest body (vertices and bone poses) of shape codes (B, S). When ``shape``
        needs no gradient it is computed once per value and kept (a fit that moves only the
        pose, like the fingers' fit, then pays for the kinematics and skinning alone)."""
        kw = self._shape_kwargs(shape)

        def compute() -> dict[str, torch.Tensor]:
            _, ph, lc, fa = model.get_tensor_inputs(None, kw["phenotype_kwargs"], kw.get("local_changes_kwargs"), None)
            rest = model.get_rest_model(model._get_phenotype_blendshape_coefficients(ph, lc, fa))
            return {"rest_vertices": rest["rest_vertices"], "rest_bone_poses": rest["rest_bone_poses"]}

        if shape.requires_grad:
            return compute()
        # Keyed by the model too: the sliced models are shallow copies of the full one.
        key = (id(model), shape.dtype, tuple(shape.shape), shape.detach().cpu().numpy().tobytes())
        cache = self.__dict__.setdefault("_rest_cache", {})
        if key not in cache:
            with torch.no_grad():
                rest = compute()
            if len(cache) >= self._REST_CACHE:
                cache.pop(next(iter(cache)))
            cache[key] = rest
        return cache[key]

    def _run(self, model: torch.nn.Module, pose: torch.Tensor, shape: torch.Tensor) -> dict[str, torch.Tensor]:
        """Anny's forward pass (``model(pose_parameters=pose, ...)``, the same numbers) in its
        three steps: rest body, kinematics, skinning. (B, J+1, 4, 4) pose transforms and (B, S)
        shape codes -> {"vertices": (B, V, 3), "bone_poses": (B, J+1, 4, 4)}."""
        rest = self._rest(model, shape)
        bone_transforms, bone_poses = model.get_bone_transforms(pose, rest["rest_bone_poses"])
        rest_v = rest["rest_vertices"].expand(bone_transforms.shape[0], -1, -1)
        dense = getattr(model, "_humanfield_dense_weights", None)
        if dense is not None:
            from anny.skinning.skinning import dense_linear_blend_skinning

            vertices = dense_linear_blend_skinning(rest_v, dense.to(rest_v.dtype), bone_transforms)
        else:
            vertices = model.get_skinned_vertices(rest_v, bone_transforms)
        return {"vertices": vertices, "bone_poses": bone_poses}

    # ---------------------------------------------------------------- landmarks only
    def _sliced(self, full_idx: torch.Tensor, dtype: torch.dtype) -> torch.nn.Module:
        """Anny with only the vertices ``full_idx`` (indices of the full mesh): the same bones
        (their rest positions have blendshapes of their own), a fraction of the skinning."""
        import copy

        key = (hash(full_idx.cpu().numpy().tobytes()), int(full_idx.numel()), dtype)
        base = self._model(dtype)  # takes the lock itself (not re-entrant)
        with self._lock:
            cache = self.__dict__.setdefault("_sliced_models", {})
            if key not in cache:
                sub = copy.copy(base)  # shares parameters; the per-vertex buffers are replaced
                sub._buffers = dict(base._buffers)
                v = base.template_vertices.shape[0]
                for name, buf in base._buffers.items():
                    if buf is None:
                        continue
                    if buf.ndim >= 1 and buf.shape[0] == v:
                        sub._buffers[name] = buf[full_idx]
                    elif name == "blendshapes":
                        sub._buffers[name] = buf[:, full_idx]
                # Dense skinning weights: for a few thousand vertices one matrix product over
                # the bones is faster than warp's sparse kernel (its launch costs milliseconds).
                from anny.skinning.skinning import dense_bone_weights

                sub._humanfield_dense_weights = dense_bone_weights(
                    sub._buffers["vertex_bone_weights"], sub._buffers["vertex_bone_indices"].long(), base.bone_count
                )
                cache[key] = sub
            return cache[key]

    def _default_landmark_support(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The BlazePose-33 landmarks as (33, N) weights over N full-mesh vertices (plus the
        bones, handled apart): COCO regressor rows pruned to the largest weights that hold
        99.9 % of each row's mass and renormalised (moves a keypoint well under 1 mm: their
        vertices lie within centimetres), head-vertex picks as one-hot rows."""
        if "_lm_support" in self.__dict__:
            return self._lm_support
        W = self._coco_weights[torch.float64]
        rows = []
        for k in range(W.shape[0]):
            w = W[k]
            order = torch.argsort(w.abs(), descending=True)
            mass = torch.cumsum(w.abs()[order], 0) / w.abs().sum()
            n = int((mass < 0.999).sum()) + 1
            keep = torch.zeros_like(w)
            keep[order[:n]] = w[order[:n]]
            rows.append(keep / keep.sum())
        pruned = torch.stack(rows)
        dense = torch.zeros(len(self._blaze), W.shape[1], dtype=torch.float64)
        for r, (kind, i) in enumerate(self._blaze):
            if kind == "coco":
                dense[r] = pruned[i]
            elif kind == "vertex":
                dense[r, self._keep[i]] = 1.0
        support = torch.nonzero(dense.abs().sum(0) > 0)[:, 0]
        self._lm_support = (support, dense[:, support])
        return self._lm_support

    def landmarks(self, params: BodyParams, regressor=None) -> torch.Tensor:
        """(B, K, 3) landmarks without skinning the whole mesh: only the vertices they use.

        ``regressor``: a :class:`~humanfield.body.regressor.LandmarkRegressor` (indices into
        this model's vertices), exactly ``regressor(self(params))``; None: the model's own
        BlazePose-33 (``self(params).keypoints["blazepose33"]`` up to the COCO rows'
        pruning, under 1 mm). Differentiable like :meth:`forward`; several times faster
        (about 2,000 of 13,718 vertices are skinned)."""
        self.check_params(params)
        params = params.to(device=self.device)
        dtype = params.dtype
        if regressor is not None:
            full = self._keep[regressor.indices.to(self.device)]  # (K, M) full-mesh indices
            support, inverse = torch.unique(full, return_inverse=True)
        else:
            support, weights = self._default_landmark_support()
        model = self._sliced(support, dtype)
        root = rigid_to_homogeneous(rotvec_to_rotmat(params.global_orient), params.transl)
        local = rigid_to_homogeneous(rotvec_to_rotmat(params.body_pose))
        out = self._run(model, torch.cat([root[:, None], local], dim=1), params.shape)
        v = out["vertices"]  # (B, N, 3)
        if regressor is not None:
            w = regressor.weights.to(v)
            return (v[:, inverse] * w[None, ..., None]).sum(2)
        lm = torch.einsum("kn,bnd->bkd", weights.to(v), v)
        joints = out["bone_poses"][..., :3, 3]
        bones = [(r, i) for r, (kind, i) in enumerate(self._blaze) if kind == "bone"]
        if bones:
            rows = torch.tensor([r for r, _ in bones])
            lm = lm.index_copy(1, rows.to(lm.device), joints[:, [i for _, i in bones]])
        return lm

    def hand_points(self, params: BodyParams, sides: tuple[str, ...] = ("left", "right")) -> torch.Tensor:
        """(B, 21 * len(sides), 3) mediapipe hand landmarks (:mod:`humanfield.body.hands`) of
        ``sides``, skinning only the ten fingertip vertices. Equal to
        ``hand_keypoints(model, model(params))``; differentiable like :meth:`forward`."""
        from humanfield.body.hands import hand_rig

        self.check_params(params)
        params = params.to(device=self.device)
        rigs = [hand_rig(self, s) for s in sides]
        tips = sorted({v for r in rigs for v in r.tip_vertices})
        row = {v: k for k, v in enumerate(tips)}
        model = self._sliced(self._keep[torch.tensor(tips)], params.dtype)
        root = rigid_to_homogeneous(rotvec_to_rotmat(params.global_orient), params.transl)
        local = rigid_to_homogeneous(rotvec_to_rotmat(params.body_pose))
        out = self._run(model, torch.cat([root[:, None], local], dim=1), params.shape)
        joints = out["bone_poses"][..., :3, 3]
        return torch.cat([r.points(joints, out["vertices"], row) for r in rigs], dim=1)

    def vertices_at(self, params: BodyParams, index: torch.Tensor) -> torch.Tensor:
        """(B, K, 3) posed vertices ``index`` ((K,) indices into this model's vertices), equal to
        ``self(params).vertices[:, index]`` (tested), skinning only those. Differentiable like
        :meth:`forward`; for a few thousand vertices several times faster (fitting a body to
        point correspondences needs no other vertex)."""
        self.check_params(params)
        params = params.to(device=self.device)
        support, inverse = torch.unique(index.to(self.device), return_inverse=True)
        model = self._sliced(self._keep[support], params.dtype)
        root = rigid_to_homogeneous(rotvec_to_rotmat(params.global_orient), params.transl)
        local = rigid_to_homogeneous(rotvec_to_rotmat(params.body_pose))
        v = self._run(model, torch.cat([root[:, None], local], dim=1), params.shape)["vertices"]
        return v[:, inverse]

    # ---------------------------------------------------------------- forward
    def rest_frames(self, shape: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """A person's (S,) rest (bind) bone poses (J+1, 4, 4) and the reference orientations
        (J+1, 3, 3) that a zero pose gives the bones (Anny's "local-ref" convention): at zero
        pose a bone's world rotation is U_c, not its rest R_c. float64 numpy."""
        sk = self.skinning(BodyParams(torch.zeros(1, 3), torch.zeros(1, self.num_joints, 3), torch.zeros(1, 3),
                                      torch.as_tensor(shape, dtype=torch.float32).reshape(1, -1), self.name))  # fmt: skip
        P = sk.rest_bones.numpy()
        U = getattr(self._model(torch.float64), "reference_bone_orientations", None)
        return P, (P[:, :3, :3].copy() if U is None else U.to(torch.float64).cpu().numpy())

    def lowest_bounds(self, params: BodyParams, cutoff: float = math.inf) -> torch.Tensor:
        """(B,) per frame a lower bound (m) of the body's lowest skin height, cheap for long
        clips (no mesh): float64, no gradient; one person (every frame's shape equal).
        ``cutoff``: bounds above it may be looser (a bone whose sphere stays above it in every
        frame is bounded by its sphere alone), which callers that only need the frames below
        it can afford.

        A skinned vertex is a blend of its bones' rigid copies, so it lies no lower than the
        lowest point of each bone's rigidly moved hull of the rest vertices it influences; the
        bound is the least of those (tight where the skin is rigid, as on the feet). Only the
        bones' vertical axes are needed: Anny's "local-ref" chain gives a bone's world
        rotation away from its reference orientation as G_c = G_p D_c (D_c the pose's
        rotation; G_0 = U_0^T D_0) and its head height as z_c = z_p + (G_p q_c)_z, q_c the
        reference head offset (anny.utils.kinematics); bones at rest cost nothing."""
        self.check_params(params)
        p = params.to(device=self.device, dtype=torch.float64)
        if not bool((p.shape == p.shape[:1]).all()):
            raise ValueError("lowest_bounds: every frame must have the same shape (one person, many poses)")
        from scipy.spatial import ConvexHull, QhullError

        model = self._model(torch.float64)
        key = ("lowest_bounds", p.shape[0].numpy().tobytes())
        cache = self.__dict__.setdefault("_bound_cache", {})
        with torch.no_grad():
            if key not in cache:
                sk = self.skinning(p[:1])
                P = sk.rest_bones
                R, h = P[:, :3, :3].numpy(), P[:, :3, 3].numpy()
                U = getattr(model, "reference_bone_orientations", None)
                U = R if U is None else U.to(torch.float64).cpu().numpy()
                parent = list(self.bone_parents)
                q_off = [None if q < 0 else (U[q] @ R[q].T @ (h[c] - h[q]) if parent[q] >= 0 else h[c] - h[q]) for c, q in enumerate(parent)]
                hulls = []
                for b in range(len(parent)):
                    pts = sk.rest_vertices[((sk.indices == b) & (sk.weights > 0)).any(1)].numpy()
                    if len(pts) > 4:
                        try:
                            pts = pts[ConvexHull(pts).vertices]
                        except QhullError:
                            pass
                    hulls.append((U[b] @ R[b].T @ (pts - h[b]).T) if len(pts) else None)  # (3, H) in G's frame
                radii = [None if hb is None else float(np.linalg.norm(hb, axis=0).max()) for hb in hulls]
                cache.clear()
                cache[key] = (U, parent, q_off, hulls, radii)
            U, parent, q_off, hulls, radii = cache[key]
            rv = torch.cat([p.global_orient[:, None], p.body_pose], 1)  # (B, J+1, 3)
            moved = (rv.abs().amax(0) > 0).nonzero()[:, 0].tolist()
            from scipy.spatial.transform import Rotation

            rvm = rv[:, moved].numpy()
            D = dict(zip(moved, Rotation.from_rotvec(rvm.reshape(-1, 3)).as_matrix().reshape(rvm.shape[:2] + (3, 3)).transpose(1, 0, 2, 3))) if moved else {}
            tr = p.transl.numpy()
            B = rv.shape[0]
            g = [None] * len(parent)  # per bone: (B, 3) the third row of G_c
            z = [None] * len(parent)  # per bone: (B,) its head height
            bound = np.full(B, np.inf)
            for c, q in enumerate(parent):
                if q < 0:
                    g[c] = (U[c][:, 2] @ D[c]) if c in D else np.broadcast_to(U[c][:, 2], (B, 3))
                    z[c] = tr @ U[c][:, 2]
                else:
                    g[c] = (g[q][:, None, :] @ D[c])[:, 0] if c in D else g[q]
                    z[c] = z[q] + g[q] @ q_off[c]
                if hulls[c] is not None:
                    sphere = z[c] - radii[c]  # the bone's vertices lie within radii[c] of its head
                    if sphere.min() > cutoff:
                        bound = np.minimum(bound, sphere)
                    else:
                        bound = np.minimum(bound, (g[c] @ hulls[c]).min(1) + z[c])
        return torch.from_numpy(bound)

    def skinning(self, params: BodyParams) -> "Skinning":
        """The rig behind :meth:`forward`, for exporting a skinned body (float64, no gradient):
        the shaped rest (bind) body and bone poses, the posed bone poses, and the sparse
        skinning weights. ``forward``'s vertices are exactly the linear blend
        ``sum_k w_k posed[i_k] rest[i_k]^-1 rest_vertex`` (tested). A batch is one person in
        B poses (the shapes must agree)."""
        self.check_params(params)
        p = params.to(device=self.device, dtype=torch.float64)
        if not bool((p.shape == p.shape[:1]).all()):
            raise ValueError("skinning: every frame must have the same shape (one person, many poses)")
        model = self._model(torch.float64)
        with torch.no_grad():
            rest = self._rest(model, p.shape[:1])  # one rest body for all B poses
            root = rigid_to_homogeneous(rotvec_to_rotmat(p.global_orient), p.transl)
            local = rigid_to_homogeneous(rotvec_to_rotmat(p.body_pose))
            bones = rest["rest_bone_poses"].expand(p.batch_size, -1, -1, -1)
            _, posed = model.get_bone_transforms(torch.cat([root[:, None], local], dim=1), bones)
        return Skinning(
            bone_names=list(self.bone_labels),
            bone_parents=list(self.bone_parents),
            rest_bones=rest["rest_bone_poses"][0].cpu(),
            posed_bones=posed.cpu(),
            rest_vertices=rest["rest_vertices"][0][self._keep].cpu(),
            indices=model.vertex_bone_indices[self._keep].long().cpu(),
            weights=model.vertex_bone_weights[self._keep].double().cpu(),
        )

    def forward(self, params: BodyParams) -> BodyOutput:
        """Pose and shape Anny. Differentiable w.r.t. all parameters, float32 or float64."""
        self.check_params(params)
        params = params.to(device=self.device)
        dtype = params.dtype
        model = self._model(dtype)
        root = rigid_to_homogeneous(rotvec_to_rotmat(params.global_orient), params.transl)  # (B,4,4)
        local = rigid_to_homogeneous(rotvec_to_rotmat(params.body_pose))  # (B,J,4,4)
        pose = torch.cat([root[:, None], local], dim=1)
        out = self._run(model, pose, params.shape)
        v_full = out["vertices"]
        joints = out["bone_poses"][..., :3, 3]
        coco = torch.einsum("kv,bvd->bkd", self._coco_weights[dtype], v_full)
        vertices = v_full[:, self._keep]
        blaze = []
        for kind, i in self._blaze:
            src = coco if kind == "coco" else joints if kind == "bone" else vertices
            blaze.append(src[:, i])
        keypoints = {
            "coco17": coco[:, :17],
            "coco_feet": coco,
            "blazepose33": torch.stack(blaze, dim=1),
        }
        names = {"coco17": COCO17_NAMES, "coco_feet": COCO_FEET_NAMES, "blazepose33": BLAZEPOSE33_NAMES}
        return BodyOutput(
            vertices=vertices,
            faces=self._faces,
            joints=joints,
            keypoints=keypoints,
            keypoint_names=names,
            semantics=self._semantics,
            part=self._part,
            part_names=self.part_names,
            bone_transforms=out["bone_poses"],
        )


@functools.lru_cache(maxsize=4)
def standing_height(model: BodyModel, shape: torch.Tensor) -> torch.Tensor:
    """(B,) standing height (metres: top of the head to the soles) of bodies with phenotypes
    ``shape`` (B, S) in the rest pose. Differentiable in ``shape``."""
    from humanfield.body.params import BodyParams

    p = model.neutral_params(shape.shape[0])
    z = model(BodyParams(p.global_orient.to(shape), p.body_pose.to(shape), p.transl.to(shape), shape, model=model.name)).vertices[..., 2]
    return z.amax(1) - z.amin(1)


def load_body_model(name: str = "anny", device: str = "cpu") -> BodyModel:
    """The process-wide instance of a body model (built or loaded from cache once).

    Processes that build the same model at once (Ray workers, test workers on a fresh cache)
    take turns: anny writes its cache files in place, so a second process must not read one
    that is half written."""
    if name not in ("anny", "anny-local", "anny-proportions"):
        raise ValueError(f"unknown body model {name!r} (available: 'anny', 'anny-local', 'anny-proportions')")
    with _build_lock():
        if name == "anny":
            return AnnyBody(device=device)
        if name == "anny-local":
            return AnnyBody(device=device, local_changes=LOCAL_SHAPE)
        return AnnyBody(device=device, local_changes=PROPORTIONS, name=name)


@contextlib.contextmanager
def _build_lock():
    """An exclusive lock file in anny's cache folder for the time of a model's build or load
    (POSIX ``flock``; nothing where it is not available)."""
    from humanfield.paths import anny_cache_dir

    try:
        import fcntl
    except ImportError:  # not POSIX
        yield
        return
    with open(anny_cache_dir() / ".humanfield-build.lock", "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


# Local modifiers a scan can show (lengths, girths, torso, hips, stomach, chest, head, hands
# and feet scale): "anny-local"'s shape dimensions after the phenotypes. Faces, ears and the
# like are left out: a body scan rarely resolves them and they would only fit noise.
LOCAL_SHAPE = (
    "measure-upperarm-length-incr", "measure-lowerarm-length-incr", "measure-upperarm-circ-incr", "measure-wrist-circ-incr",
    "measure-upperleg-height-incr", "measure-lowerleg-height-incr", "measure-thigh-circ-incr", "measure-calf-circ-incr",
    "measure-knee-circ-incr", "measure-ankle-circ-incr", "measure-neck-circ-incr", "measure-neck-height-incr",
    "measure-shoulder-dist-incr", "measure-bust-circ-incr", "measure-underbust-circ-incr", "measure-waist-circ-incr",
    "measure-hips-circ-incr", "measure-napetowaist-dist-incr", "measure-waisttohip-dist-incr", "measure-frontchest-dist-incr",
    "torso-scale-depth-incr", "torso-scale-horiz-incr", "torso-vshape-incr", "hip-scale-horiz-incr", "hip-scale-depth-incr",
    "stomach-pregnant-incr", "buttocks-volume-incr", "breast-volume-vert-up", "torso-muscle-pectoral-incr",
    "head-scale-vert-incr", "head-scale-horiz-incr", "head-scale-depth-incr",
    "l-foot-scale-incr", "r-foot-scale-incr", "l-hand-scale-incr", "r-hand-scale-incr",
)  # fmt: skip

# What one photo can show of a body beyond the phenotypes: its proportions (limb lengths,
# shoulder and hip width, torso length), "anny-proportions"'s shape dimensions after the
# phenotypes (``reconstruct --shape-space proportions``). Girths and depths need more views.
PROPORTIONS = (
    "measure-upperarm-length-incr", "measure-lowerarm-length-incr", "measure-upperleg-height-incr",
    "measure-lowerleg-height-incr", "measure-shoulder-dist-incr", "hip-scale-horiz-incr", "measure-napetowaist-dist-incr",
)  # fmt: skip
