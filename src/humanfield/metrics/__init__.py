"""Evaluation metrics. Distances in metres unless said otherwise; all functions take torch
tensors and are differentiable where it makes sense (Chamfer, P2S, MPJPE, PVE)."""

from __future__ import annotations

import torch

from humanfield.geometry.procrustes import procrustes_align


def _nn(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """For each point of a (N, 3): distance to and index of its nearest point in b (M, 3).

    The neighbour is found with a k-d tree (O(N log M), not the O(N M) distance matrix: 40 s
    against under a second for two 100k-point sets on 2 cores); the distance is recomputed in
    torch from that index, so it stays differentiable in both a and b.
    """
    from scipy.spatial import cKDTree

    if a.shape[0] == 0 or b.shape[0] == 0:
        raise ValueError(f"nearest neighbours need two non-empty point sets, got {a.shape[0]} and {b.shape[0]} points")
    _, k = cKDTree(b.detach().cpu().double().numpy()).query(a.detach().cpu().double().numpy(), workers=-1)
    k = torch.from_numpy(k).to(a.device)
    return (a - b[k]).norm(dim=-1), k


def chamfer_distance(a: torch.Tensor, b: torch.Tensor, norm: str = "l2") -> torch.Tensor:
    """Symmetric Chamfer distance between point sets a (N, 3) and b (M, 3).

    ``norm='l2'``: mean squared nearest-neighbour distance, averaged over both directions,
    ``(mean_a d^2 + mean_b d^2) / 2`` (m^2). This is the convention of imGHUM's tables
    ("Chamfer x 10^-3" is this value in m^2 times 10^3, as in Occupancy Networks / IF-Net).
    ``norm='l1'``: the same with unsquared distances (metres).
    """
    da, _ = _nn(a, b)
    db, _ = _nn(b, a)
    if norm == "l2":
        return 0.5 * ((da**2).mean() + (db**2).mean())
    if norm == "l1":
        return 0.5 * (da.mean() + db.mean())
    raise ValueError(f"norm must be 'l1' or 'l2', got {norm!r}")


def normal_consistency(a: torch.Tensor, na: torch.Tensor, b: torch.Tensor, nb: torch.Tensor) -> torch.Tensor:
    """Mean |cos| between each point's normal and its nearest neighbour's normal, both ways.

    a (N, 3) with unit normals na (N, 3); b (M, 3) with nb (M, 3). 1 is perfect.
    """
    _, ia = _nn(a, b)
    _, ib = _nn(b, a)
    ca = (na * nb[ia]).sum(-1).abs().mean()
    cb = (nb * na[ib]).sum(-1).abs().mean()
    return 0.5 * (ca + cb)


def point_to_surface(points: torch.Tensor, vertices: torch.Tensor, faces: torch.Tensor) -> torch.Tensor:
    """Mean distance (m) from points (N, 3) to a triangle mesh (exact closest-triangle distance)."""
    from humanfield.fields.mesh_field import MeshField

    f = MeshField(vertices, faces)
    return f(points[None].to(vertices.dtype), with_semantics=False).sdf.abs().mean()


def outer_faces(vertices: torch.Tensor, faces: torch.Tensor, eps: float = 0.002, accuracy: float = 2.0) -> torch.Tensor:
    """(F,) bool: the faces on the *outside* of a closed, possibly self-intersecting mesh
    ((V, 3) metres, faces (F, 3) counter-clockwise from outside): those whose centroid, moved
    ``eps`` metres along the face normal, lies outside the mesh by its generalised winding
    number (< 0.5). A self-intersecting mesh (overlapping garment offsets at the crotch or the
    armpits, an arm pressed into the torso) has faces *inside* its own volume: no camera or
    scanner sees them, and no reconstruction should have them, so a surface distance to the
    person measures against the outer faces only. Faces that straddle an intersection curve go
    by their centroid. Not differentiable."""
    from humanfield.fields.mesh_field import MeshField

    v = vertices.detach().double()
    t = v[faces]
    n = torch.nn.functional.normalize(torch.linalg.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), dim=1)
    probe = t.mean(1) + eps * n
    field = MeshField(v.float(), faces, sign="winding", accuracy=accuracy)
    return field.query(probe.float()[None], with_semantics=False).sdf[0] > 0


def p2s_s2p(
    scan_points: torch.Tensor, body_vertices: torch.Tensor, body_faces: torch.Tensor, body_points: torch.Tensor,
    scan_vertices: torch.Tensor, scan_faces: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """P2S: mean distance of scan samples to the body surface; S2P: of body samples to the scan."""
    return (
        point_to_surface(scan_points, body_vertices, body_faces),
        point_to_surface(body_points, scan_vertices, scan_faces),
    )


def fscore(a: torch.Tensor, b: torch.Tensor, threshold: float) -> torch.Tensor:
    """F-score at ``threshold`` metres: harmonic mean of precision (a near b) and recall."""
    da, _ = _nn(a, b)
    db, _ = _nn(b, a)
    precision = (da < threshold).double().mean()
    recall = (db < threshold).double().mean()
    if precision + recall == 0:
        return precision * 0
    return 2 * precision * recall / (precision + recall)


def mpjpe(pred: torch.Tensor, target: torch.Tensor, root: int | None = None) -> torch.Tensor:
    """Mean per-joint position error (m) of (..., J, 3) joints; ``root`` aligns that joint first."""
    if root is not None:
        pred = pred - pred[..., root : root + 1, :]
        target = target - target[..., root : root + 1, :]
    return (pred - target).norm(dim=-1).mean()


def pa_mpjpe(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """MPJPE after similarity Procrustes alignment of each (J, 3) prediction to its target."""
    return (procrustes_align(pred, target) - target).norm(dim=-1).mean()


def pve(pred_vertices: torch.Tensor, target_vertices: torch.Tensor) -> torch.Tensor:
    """Per-vertex error (m): mean distance between corresponding vertices (same topology)."""
    return (pred_vertices - target_vertices).norm(dim=-1).mean()


def esv(predictions: torch.Tensor) -> torch.Tensor:
    """Entanglement score over views: how much a prediction changes with the viewing direction.

    Args:
        predictions: (S, K, D) for S subjects, K viewing directions and D view-independent
            parameters (body pose and shape, global orientation removed).
    Returns:
        mean over subjects and parameters of the standard deviation across the K views
        (population std). 0 means the prediction is independent of the view (disentangled).
    ImpHMR's ESV is this with D = the shape coefficients (the mean over them of their standard
    deviation over the viewing directions, then over subjects): for Anny, the 6 phenotypes.
    The seed does not say population or sample deviation; this is the population one.
    """
    if predictions.ndim != 3 or predictions.shape[1] < 2:
        raise ValueError("predictions must have shape (S, K >= 2, D)")
    return predictions.std(dim=1, unbiased=False).mean()


def iou_occupancy(occ_a: torch.Tensor, occ_b: torch.Tensor) -> torch.Tensor:
    """IoU of two boolean occupancy tensors of one shape."""
    inter = (occ_a & occ_b).sum()
    union = (occ_a | occ_b).sum()
    return inter.double() / union.clamp_min(1).double()


def volumetric_iou(field_a, field_b, samples: int = 100_000, seed: int = 0, bounds: torch.Tensor | None = None) -> torch.Tensor:
    """Volumetric IoU of two single fields, by uniform samples in the union of their boxes."""
    box = bounds if bounds is not None else torch.stack(
        [torch.minimum(field_a.bounds[0, 0], field_b.bounds[0, 0]), torch.maximum(field_a.bounds[0, 1], field_b.bounds[0, 1])]
    ).double()
    g = torch.Generator().manual_seed(seed)
    pts = box[0] + (box[1] - box[0]) * torch.rand(samples, 3, generator=g, dtype=torch.float64)
    with torch.no_grad():
        a = field_a(pts[None].to(field_a.bounds.dtype), with_semantics=False).sdf[0] < 0
        b = field_b(pts[None].to(field_b.bounds.dtype), with_semantics=False).sdf[0] < 0
    return iou_occupancy(a, b)


def iou_zshift(occ_pred: torch.Tensor, occ_gt: torch.Tensor, max_shift: int | None = None) -> tuple[torch.Tensor, int]:
    """DeepHuman's IoU with the best shift along the depth axis.

    Args:
        occ_pred, occ_gt: (X, Y, Z) boolean voxel grids, Z the camera depth axis.
        max_shift: largest shift tried in voxels (default: Z // 4).
    Returns:
        (best IoU, best shift in voxels): the prediction shifted by ``shift`` voxels along Z
        (vacated voxels empty) best matches the ground truth; depth is ambiguous from one image.
    """
    if occ_pred.shape != occ_gt.shape or occ_pred.ndim != 3:
        raise ValueError("occupancy grids must be 3D and of the same shape")
    z = occ_pred.shape[2]
    max_shift = z // 4 if max_shift is None else max_shift
    best, best_s = torch.tensor(-1.0, dtype=torch.float64), 0
    for s in range(-max_shift, max_shift + 1):
        shifted = torch.zeros_like(occ_pred)
        if s >= 0:
            shifted[:, :, s:] = occ_pred[:, :, : z - s]
        else:
            shifted[:, :, : z + s] = occ_pred[:, :, -s:]
        v = iou_occupancy(shifted, occ_gt)
        if v > best:
            best, best_s = v, s
    return best, best_s


__all__ = [
    "chamfer_distance", "normal_consistency", "point_to_surface", "p2s_s2p", "fscore",
    "mpjpe", "pa_mpjpe", "pve", "esv", "iou_occupancy", "volumetric_iou", "iou_zshift", "outer_faces",
]
