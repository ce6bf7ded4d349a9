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

from humanfield.geometry.rotations import rigid_to_homogeneous as _homogeneous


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
            raise NotImplementedError(
                f"ReducedLandmarks handles Anny's 'local-ref' and 'local-bone' pose parameterizations, not {param!r} "
                "(for the regressor: ik_steps=0, or regress --ik-steps 0)"
            )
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
            # F_b = W0_a(b)^-1 W0_b for an undriven b, the identity for a driven b (its own pose
            # is W_b itself); group[b, j] = 1 where b's transform is carried by driven joint j.
            own = [b if b in pos else anchor(b) for b in range(nb)]
            W0_inv = inv(W0)
            undriven = torch.tensor([b not in pos for b in range(nb)])
            F = torch.where(undriven[:, None, None], W0_inv[:, own] @ W0, torch.eye(4, dtype=dtype))
            group = torch.zeros(nb, len(driven), dtype=dtype)
            group[torch.arange(nb), torch.tensor([pos[b] for b in own])] = 1.0
            jd = torch.tensor(driven[1:])
            pre = W0_inv[:, [anchor(j) for j in driven[1:]]] @ W0[:, jd] @ inv(post[:, jd])
            self._pre = torch.cat([pre0[:, None], pre], 1)  # (B, Jd, 4, 4)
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
        # sub[i, d] = 1 where driven joint d is i or below it (what turning i carries along).
        self._sub = torch.zeros(len(driven), len(driven), dtype=dtype)
        for d in driven:
            b = d
            while True:
                self._sub[pos[b], pos[d]] = 1.0
                if b == 0:
                    break
                b = anchor(b)
        self._post_inv = torch.linalg.inv(self._post)

    def _poses(self, root: torch.Tensor, local: torch.Tensor) -> torch.Tensor:
        """(B, Jd, 4, 4) posed transforms W of the driven joints (root first, then ``joints``)."""
        K = self._pre[:, 1:] @ _homogeneous(local) @ self._post[:, 1:]  # (B, J, 4, 4)
        W = self._pre[:, :1] @ _homogeneous(root)[:, None] @ self._post[:, :1]  # (B, 1, 4, 4)
        for idx, par in self._levels:
            W = torch.cat([W, W[:, par] @ K[:, idx - 1]], 1)
        return W[:, self._unorder]

    def __call__(self, root: torch.Tensor, local: torch.Tensor) -> torch.Tensor:
        """root (B, 3, 3), local (B, J, 3, 3) rotation matrices -> (B, K, 3) landmarks (metres)."""
        return torch.einsum("bjxy,bkjy->bkx", self._poses(root, local)[:, :, :3], self._g)

    def jacobian(self, root: torch.Tensor, local: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Landmarks (B, K, 3) and their Jacobian (B, K, 3, 3 (J + 1)) with respect to rotation
        vectors that turn the root as exp(d) @ root and each joint as local @ exp(d) (root
        first, then ``joints``), at d = 0. Closed form: turning joint i rotates everything
        it carries about the pivot o_i of the frame G_i = W_i Post_i^-1 (for the root, Pre_0) by
        the axis R_Gi d, so each landmark moves by (R_Gi d) x (S_ki - s_ki o_i), where S_ki and s_ki
        sum its shares (spatial and homogeneous) over the joints that i carries (tested against
        forward-mode differentiation). No autograd."""
        W = self._poses(root, local)
        G = torch.cat([self._pre[:, :1], W[:, 1:] @ self._post_inv[:, 1:]], 1)  # (B, Jd, 4, 4)
        c = torch.einsum("bjxy,bkjy->bkjx", W[:, :, :3], self._g)  # (B, K, Jd, 3): each joint's share
        S = torch.einsum("bkdx,id->bkix", c, self._sub)
        s = torch.einsum("bkd,id->bki", self._g[..., 3], self._sub)
        v = S - s[..., None] * G[:, None, :, :3, 3]  # (B, K, Jd, 3)
        axes = G[:, None, :, :3, :3].transpose(-1, -2).expand(-1, v.shape[1], -1, -1, -1)  # rows: the frame's axes R_G e_c
        jac = torch.cross(axes, v[..., None, :].expand_as(axes), dim=-1)  # (B, K, Jd, 3 c, 3 x)
        B, K, Jd = jac.shape[:3]
        return c.sum(2), jac.permute(0, 1, 4, 2, 3).reshape(B, K, 3, 3 * Jd)
