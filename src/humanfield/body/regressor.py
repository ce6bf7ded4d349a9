"""Detector-calibrated landmark regressors: each detector landmark as a sparse convex
combination of body vertices, learned from the detector's own output on renders of random
bodies, so that a fit compares like with like (mediapipe's "hip" is not the body model's hip
joint, its "ear" not the ear's centre).

Learning (``calibrate``): for landmark l, detections x_il (pixels) on renders i with cameras
P_i = K_i [R_i | t_i] and the bodies' vertices V_i. The landmark is X_il = sum_v w_lv V_iv with
w >= 0, sum w = 1, over candidate vertices near the model's own definition of l. Each
detection gives two equations linear in w (the DLT rows (u P3 - P1) X = 0, (v P3 - P2) X = 0,
divided by the depth so they read in pixels); with a pull towards the initial definition they
are solved by non-negative least squares.
"""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np
import torch

DATA_DIR = pathlib.Path(__file__).parent / "data"
MEDIAPIPE_FILE = DATA_DIR / "mediapipe_blazepose33.safetensors"


@dataclasses.dataclass
class LandmarkRegressor:
    """K landmarks as sparse vertex combinations.

    Attributes:
        indices: (K, N) long vertex indices; weights: (K, N) float (rows sum to 1, >= 0).
        names: the K landmark names; detector: which detector it was calibrated for.
        info: calibration figures (offsets before and after, sample counts).
    """

    indices: torch.Tensor
    weights: torch.Tensor
    names: list[str]
    detector: str = ""
    info: dict = dataclasses.field(default_factory=dict)

    def __call__(self, output) -> torch.Tensor:
        """(B, K, 3) landmarks of a BodyOutput. Differentiable w.r.t. the vertices."""
        v = output.vertices
        w = self.weights.to(v)
        return (v[:, self.indices] * w[None, ..., None]).sum(2)

    def save(self, path: str | pathlib.Path) -> None:
        import json

        from safetensors.torch import save_file

        from humanfield.io import atomic_path

        meta = {"format": "humanfield.landmarks/1", "names": json.dumps(self.names), "detector": self.detector, "info": json.dumps(self.info)}
        with atomic_path(path) as tmp:
            save_file({"indices": self.indices.long().contiguous(), "weights": self.weights.float().contiguous()}, str(tmp), metadata=meta)

    @classmethod
    def load(cls, path: str | pathlib.Path) -> "LandmarkRegressor":
        import json

        from safetensors import safe_open

        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            if meta.get("format") != "humanfield.landmarks/1":
                raise ValueError(f"{path}: not a humanfield landmark regressor")
            return cls(f.get_tensor("indices"), f.get_tensor("weights"), json.loads(meta["names"]), meta.get("detector", ""), json.loads(meta.get("info", "{}")))


def default_landmarks(model):
    """The calibrated mediapipe regressor when it is shipped and fits ``model``'s mesh (Anny's
    variants with local modifiers share Anny's mesh: "anny-local" uses the "anny" regressor),
    else the model's own BlazePose definition (``keypoints['blazepose33']``)."""
    if MEDIAPIPE_FILE.is_file():
        reg = LandmarkRegressor.load(MEDIAPIPE_FILE)
        family = model.name.split("-")[0]
        if int(reg.indices.max()) < model.rest_vertices.shape[0] and reg.info.get("model") in (model.name, family):
            return reg
    return lambda output: output.keypoints["blazepose33"]


def candidates(rest_vertices: torch.Tensor, centre: torch.Tensor, radius: float, limit: int = 160) -> torch.Tensor:
    """Indices of up to ``limit`` rest-pose vertices within ``radius`` metres of ``centre``
    (at least the 16 nearest)."""
    d = (rest_vertices - centre).norm(dim=-1)
    order = torch.argsort(d)
    n = int(max(16, min(limit, int((d < radius).sum()))))
    return order[:n]


def solve_weights(
    rows: np.ndarray, prior: np.ndarray, pull: float = 1.0, sum_weight: float = 100.0
) -> np.ndarray:
    """Non-negative w (N,) minimising ||rows w||^2 + pull ||w - prior||^2 + sum_weight (sum w - 1)^2.

    ``rows`` (M, N): each row maps the candidate weights to a residual in pixels."""
    from scipy.optimize import nnls

    n = rows.shape[1]
    A = np.concatenate([rows, np.sqrt(pull) * np.eye(n), np.sqrt(sum_weight) * np.ones((1, n))])
    b = np.concatenate([np.zeros(rows.shape[0]), np.sqrt(pull) * prior, [np.sqrt(sum_weight)]])
    w, _ = nnls(A, b, maxiter=50 * n)
    s = w.sum()
    return w / s if s > 0 else prior


def dlt_rows(vertices: np.ndarray, P: np.ndarray, uv: np.ndarray, depth: float) -> np.ndarray:
    """(2, N) rows for one detection: vertices (N, 3) world, P (3, 4), uv (2,) pixels."""
    Xh = np.concatenate([vertices, np.ones((vertices.shape[0], 1))], 1)  # (N, 4)
    r1 = (uv[0] * P[2] - P[0]) @ Xh.T
    r2 = (uv[1] * P[2] - P[1]) @ Xh.T
    return np.stack([r1, r2]) / depth


def calibrate(
    vertex_sets: np.ndarray,
    projections: np.ndarray,
    detections: np.ndarray,
    confidence: np.ndarray,
    rest_vertices: torch.Tensor,
    rest_landmarks: torch.Tensor,
    initial: np.ndarray,
    names: list[str],
    radii: np.ndarray,
    min_confidence: float = 0.8,
    pull: float = 1.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Learn (indices (K, N), weights (K, N)) from M renders.

    Args:
        vertex_sets: (M, V, 3) body vertices (world).
        projections: (M, 3, 4) camera matrices K [R | t].
        detections: (M, K, 2) detected pixels; confidence (M, K).
        rest_vertices: (V, 3) mean rest body; rest_landmarks (K, 3) the initial definition on it.
        initial: (M, K, 3) the initial definition on each body (for depths).
        radii: (K,) candidate radius per landmark (metres).
    """
    K = detections.shape[1]
    cand = [candidates(rest_vertices, rest_landmarks[k], float(radii[k])) for k in range(K)]
    width = max(len(c) for c in cand)
    indices = torch.zeros(K, width, dtype=torch.long)
    weights = torch.zeros(K, width)
    rv = rest_vertices.double().numpy()
    for k in range(K):
        c = cand[k].numpy()
        # The prior: the candidates' weights that reproduce the initial landmark on the rest
        # body (a smooth blend of the nearest few).
        d = np.linalg.norm(rv[c] - rest_landmarks[k].double().numpy(), axis=1)
        prior = np.exp(-((d / max(d.min() + 1e-3, 0.01)) ** 2))
        prior /= prior.sum()
        rows = []
        for i in range(vertex_sets.shape[0]):
            if confidence[i, k] < min_confidence:
                continue
            z = float((projections[i, 2, :3] @ initial[i, k]) + projections[i, 2, 3])
            rows.append(dlt_rows(vertex_sets[i, c], projections[i], detections[i, k], z))
        w = prior if not rows else solve_weights(np.concatenate(rows), prior, pull)
        indices[k, : len(c)] = torch.from_numpy(c)
        indices[k, len(c) :] = int(c[0])
        weights[k, : len(c)] = torch.from_numpy(w).float()
    return indices, weights
