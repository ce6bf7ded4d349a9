"""Landmarks of fixed shapes as a function of a few joints' rotations: Anny's kinematics and
skinning reduced, exactly, to the joints that move (for inverse kinematics).

Anny (``pose_parameterization`` "local-ref" or "local-bone") poses bone c as W_c = W_p K_c with
K_c = L_c D_c Post_c: L_c and Post_c are constants of the rest skeleton and D_c is the bone's
delta rotation. When only a set of driven joints moves (the root and the 25 joints that
:mod:`humanfield.models.imphmr` regresses), every other bone b is carried rigidly by its
nearest driven ancestor a(b): W_b = W_a(b) F_b with F_b = W0_a(b)^-1 W0_b, W0 being the poses at
identity deltas. A driven joint j follows W_j = W_a(j) Pre_j D_j Post_j with Pre_j =
W0_a(j)^-1 W0_j Post_j^-1. Skinning is linear in the bone transforms T_b = W_b P_b^-1 (P: rest
poses), and a landmark is a fixed combination of skinned vertices, so landmark k is
sum_j W_j g_kj with one homogeneous 4-vector g_kj per driven joint, computed once per shape.
A step of inverse kinematics then costs a chain of 26 4 x 4 products instead of Anny's 160-odd
bones and a few thousand skinned vertices (about 10x faster at batch 50).
"""

from __future__ import annotations

import torch


def _homogeneous(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotations -> (..., 4, 4) rigid transforms without translation."""
    top = torch.cat([R, R.new_zeros(R.shape[:-1] + (1,))], -1)
    bottom = R.new_zeros(R.shape[:-2] + (1, 4))
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], -2)


class ReducedLandmarks:
    """For shape codes ``shape`` (B, S) and a :class:`~humanfield.body.regressor.LandmarkRegressor`
    of ``body`` (an :class:`~humanfield.body.model.AnnyBody`), the map

        (root (B, 3, 3), local (B, J, 3, 3) rotations of ``joints``) -> (B, K, 3) landmarks,

    equal to ``body.landmarks(BodyParams(root, pose, 0, shape), regressor)`` with the other
    joints at rest and no translation (tested to 1e-5 m). Differentiable in the rotations;
    the shape is fixed (no gradient to it). float32."""

    def __init__(self, body, shape: torch.Tensor, regressor, joints) -> None:
        dtype = torch.float32
        full = body._keep[regressor.indices.to(body.device)]  # (K, M) full-mesh vertex indices
        support, inverse = torch.unique(full, return_inverse=True)
        model = body._sliced(support, dtype)
        param = getattr(model, "pose_parameterization", None)
        if param not in ("local-ref", "local-bone"):
            raise NotImplementedError(f"reduced kinematics for pose parameterization {param!r}")
        shape = shape.detach().to(device=body.device, dtype=dtype)
        rest = body._rest(model, shape)
        P = rest["rest_bone_poses"]  # (B, nb, 4, 4)
        B, nb = shape.shape[0], P.shape[-3]
        P = P.expand(B, -1, -1, -1)
        parents = list(body.bone_parents)
        if any(p >= c for c, p in enumerate(parents) if p >= 0):
            raise ValueError("the skeleton's bones are not listed parents first")
        driven = [0] + [1 + body.joint_names.index(n) for n in joints]
        if len(set(driven)) != len(driven):
            raise ValueError("a joint is named twice")
        pos = {b: i for i, b in enumerate(driven)}

        def anchor(b: int) -> int:  # the nearest driven strict ancestor
            a = parents[b]
            while a not in pos:
                a = parents[a]
            return a

        with torch.no_grad():
            eye = torch.eye(4, dtype=dtype, device=body.device).expand(B, nb, 4, 4)
            _, W0 = model.get_bone_transforms(eye, P)  # poses at identity deltas
            U = model.reference_bone_orientations
            U = P[..., :3, :3] if U is None else U.to(dtype).expand(B, nb, 3, 3)
            if param == "local-ref":  # K_c = [U_p^T | U_p^T q_c] D_c [U_c | 0]; W_0 = [U_0^T | 0] D_0 [U_0 | 0]
                post = _homogeneous(U)
                pre0 = _homogeneous(U[:, 0].transpose(-1, -2))
            else:  # local-bone: K_c = [U_p^T U_c | U_p^T q_c] D_c; W_0 = D_0
                post = _homogeneous(torch.eye(3, dtype=dtype).expand(B, nb, 3, 3))
                pre0 = post[:, 0]
            inv = torch.linalg.inv
            # F_b (undriven b, also the identity for a driven b: its own pose is W_b itself).
            F = torch.eye(4, dtype=dtype).repeat(B, nb, 1, 1)
            group = torch.zeros(nb, len(driven), dtype=dtype)
            for b in range(nb):
                if b in pos:
                    group[b, pos[b]] = 1.0
                else:
                    a = anchor(b)
                    F[:, b] = inv(W0[:, a]) @ W0[:, b]
                    group[b, pos[a]] = 1.0
            pre = [pre0] + [inv(W0[:, anchor(j)]) @ W0[:, j] @ inv(post[:, j]) for j in driven[1:]]
            self._pre = torch.stack(pre, 1)  # (B, Jd, 4, 4)
            self._post = post[:, driven]
            # a_kb: landmark k's share of bone b's transform (homogeneous rest vertices, weighted).
            dense = model._humanfield_dense_weights.to(dtype)  # (N, nb)
            v = rest["rest_vertices"].expand(B, -1, -1)
            vh = torch.cat([v, v.new_ones(v.shape[:-1] + (1,))], -1)  # (B, N, 4)
            w = regressor.weights.to(dtype=dtype, device=body.device)  # (K, M)
            a = torch.einsum("km,kmn,bkmx->bknx", w, dense[inverse], vh[:, inverse])  # (B, K, nb, 4)
            a = torch.einsum("bnxy,bkny->bknx", F @ inv(P), a)
            self._g = torch.einsum("bknx,nj->bkjx", a, group)  # (B, K, Jd, 4)
        # The driven tree level by level: each level's parents sit earlier in the running order.
        depth = {0: 0}
        for j in sorted(driven[1:]):  # parents first
            depth[j] = depth[anchor(j)] + 1
        order, self._levels = [0], []
        for d in range(1, max(depth.values()) + 1):
            level = [j for j in driven if depth[j] == d]
            self._levels.append((torch.tensor([pos[j] for j in level]), torch.tensor([order.index(pos[anchor(j)]) for j in level])))
            order += [pos[j] for j in level]
        self._unorder = torch.tensor([order.index(i) for i in range(len(driven))])
        self.joints = len(driven) - 1

    def __call__(self, root: torch.Tensor, local: torch.Tensor) -> torch.Tensor:
        """root (B, 3, 3), local (B, J, 3, 3) rotation matrices -> (B, K, 3) landmarks (metres)."""
        K = self._pre[:, 1:] @ _homogeneous(local) @ self._post[:, 1:]  # (B, J, 4, 4)
        W = self._pre[:, :1] @ _homogeneous(root)[:, None] @ self._post[:, :1]  # (B, 1, 4, 4)
        for idx, par in self._levels:
            W = torch.cat([W, W[:, par] @ K[:, idx - 1]], 1)
        W = W[:, self._unorder, :3]  # (B, Jd, 3, 4)
        return torch.einsum("bjxy,bkjy->bkx", W, self._g)
