import math

import roma
import torch

from humanfield.fields import SphereField
from humanfield.metrics import (
    chamfer_distance, esv, fscore, iou_zshift, mpjpe, normal_consistency, outer_faces, pa_mpjpe, pve, volumetric_iou,
)


def _naive_chamfer(a, b):
    da = [min(float(((x - y) ** 2).sum()) for y in b) for x in a]
    db = [min(float(((y - x) ** 2).sum()) for x in a) for y in b]
    return 0.5 * (sum(da) / len(da) + sum(db) / len(db)), 0.5 * (
        sum(math.sqrt(d) for d in da) / len(da) + sum(math.sqrt(d) for d in db) / len(db)
    )


def _sphere_points(n, r, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.nn.functional.normalize(torch.randn(n, 3, generator=g, dtype=torch.float64), dim=-1) * r


def test_chamfer_against_naive_loop():
    g = torch.Generator().manual_seed(0)
    a = torch.randn(40, 3, generator=g, dtype=torch.float64)
    b = torch.randn(55, 3, generator=g, dtype=torch.float64)
    l2, l1 = _naive_chamfer(a, b)
    assert math.isclose(float(chamfer_distance(a, b)), l2, rel_tol=1e-12)
    assert math.isclose(float(chamfer_distance(a, b, norm="l1")), l1, rel_tol=1e-12)


def test_chamfer_of_concentric_spheres_is_the_gap():
    a = _sphere_points(3000, 1.0)
    b = _sphere_points(3000, 1.1, seed=1)
    # Every nearest neighbour lies about 0.1 away (radially), a bit more between samples.
    assert 0.1 <= float(chamfer_distance(a, b, norm="l1")) < 0.13
    assert float(normal_consistency(a, a, b, b / 1.1)) > 0.99


def test_fscore_hand_computed():
    a = torch.tensor([[0.0, 0, 0], [1, 0, 0], [5, 0, 0]])
    b = torch.tensor([[0.0, 0, 0.05], [1, 0, 0.5]])
    # precision: 1 of 3 within 0.1; recall: 1 of 2.
    p, r = 1 / 3, 1 / 2
    assert math.isclose(float(fscore(a, b, 0.1)), 2 * p * r / (p + r), rel_tol=1e-9)


def test_mpjpe_pa_mpjpe_pve():
    g = torch.Generator().manual_seed(2)
    x = torch.randn(17, 3, generator=g, dtype=torch.float64)
    assert math.isclose(float(mpjpe(x + torch.tensor([0.3, 0.4, 0.0], dtype=torch.float64), x)), 0.5, rel_tol=1e-12)
    assert float(mpjpe(x + 1.0, x, root=0)) < 1e-12
    rot = roma.rotvec_to_rotmat(torch.tensor([0.5, 0.1, -0.7], dtype=torch.float64))
    y = 0.8 * x @ rot.T + 2.0
    assert float(pa_mpjpe(y, x)) < 1e-10
    assert float(mpjpe(y, x)) > 0.5
    assert math.isclose(float(pve(x, x + torch.tensor([0.0, 0.0, 0.01], dtype=torch.float64))), 0.01, rel_tol=1e-9)


def test_esv():
    preds = torch.zeros(2, 4, 3, dtype=torch.float64)
    assert float(esv(preds)) == 0.0
    preds[0, :, 0] = torch.tensor([1.0, -1.0, 1.0, -1.0])
    assert math.isclose(float(esv(preds)), 1.0 / 6.0, rel_tol=1e-12)  # std 1 on 1 of 6 entries


def test_volumetric_iou_of_concentric_spheres():
    a = SphereField(torch.zeros(3, dtype=torch.float64), torch.tensor(1.0, dtype=torch.float64))
    b = SphereField(torch.zeros(3, dtype=torch.float64), torch.tensor(0.8, dtype=torch.float64))
    iou = float(volumetric_iou(a, b, samples=400_000))
    assert abs(iou - 0.8**3) < 0.01


def test_iou_zshift_finds_a_known_shift():
    gt = torch.zeros(20, 20, 40, dtype=torch.bool)
    gt[5:15, 5:15, 10:20] = True
    pred = torch.zeros_like(gt)
    pred[5:15, 5:15, 17:27] = True  # the same cube 7 voxels deeper
    iou, shift = iou_zshift(pred, gt)
    assert shift == -7 and float(iou) == 1.0
    pred2 = torch.zeros_like(gt)
    pred2[5:15, 5:15, 10:15] = True
    iou2, _ = iou_zshift(pred2, gt, max_shift=0)
    assert math.isclose(float(iou2), 0.5)


def test_nearest_neighbours_match_the_distance_matrix_and_carry_gradients():
    from humanfield.metrics import _nn

    g = torch.Generator().manual_seed(5)
    a = torch.randn(300, 3, generator=g, dtype=torch.float64, requires_grad=True)
    b = torch.randn(200, 3, generator=g, dtype=torch.float64)
    d, k = _nn(a, b)
    ref_d, ref_k = torch.cdist(a.detach(), b).min(dim=1)
    assert torch.equal(k, ref_k)
    assert torch.allclose(d.detach(), ref_d, atol=1e-12)
    d.sum().backward()  # d|a - b_k| / da is the unit vector from b_k to a
    unit = (a.detach() - b[k]) / ref_d[:, None]
    assert torch.allclose(a.grad, unit, atol=1e-10)


def test_surface_metrics_agree_with_the_metric_functions():
    from humanfield.fit.pipeline import surface_metrics

    a = _sphere_points(2000, 1.0)
    b = _sphere_points(1500, 1.05, seed=3)
    m = surface_metrics((a, a), (b, b / 1.05), samples=5000)
    assert math.isclose(m["chamfer_l2_x1e-3"], float(chamfer_distance(a, b)) * 1e3, rel_tol=1e-5)
    assert math.isclose(m["chamfer_l1_m"], float(chamfer_distance(a, b, norm="l1")), rel_tol=1e-5)
    assert math.isclose(m["normal_consistency"], float(normal_consistency(a, a, b, b / 1.05)), rel_tol=1e-5)
    naive_p2s = sum(float(((b - x) ** 2).sum(-1).min().sqrt()) for x in a) / len(a)
    assert math.isclose(m["p2s_m"], naive_p2s, rel_tol=1e-5)


def _icosphere(radius, centre, subdivisions=4):
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return torch.tensor(m.vertices, dtype=torch.float64) + torch.tensor(centre, dtype=torch.float64), torch.tensor(m.faces, dtype=torch.long)


def test_outer_faces_of_overlapping_spheres_match_the_analytic_union():
    # Two spheres pushed into each other as ONE mesh (as the engine's garment offsets overlap
    # at the crotch): the faces of each inside the other are inside the person. A face is
    # outside iff its centroid is outside the other sphere; faces that straddle the
    # intersection circle (corners on both sides) may go either way.
    va, fa = _icosphere(0.5, (0.0, 0.0, 0.0))
    vb, fb = _icosphere(0.4, (0.6, 0.1, 0.0))
    v = torch.cat([va, vb])
    f = torch.cat([fa, fb + len(va)])
    got = outer_faces(v, f)
    owner = torch.cat([torch.zeros(len(fa), dtype=torch.long), torch.ones(len(fb), dtype=torch.long)])
    centres, radii = torch.tensor([[0.0, 0.0, 0.0], [0.6, 0.1, 0.0]], dtype=torch.float64), torch.tensor([0.5, 0.4], dtype=torch.float64)
    other = 1 - owner
    corner_out = (v[f] - centres[other][:, None]).norm(dim=-1) > radii[other][:, None]  # (F, 3)
    straddle = corner_out.any(1) & ~corner_out.all(1)
    truth = (v[f].mean(1) - centres[other]).norm(dim=-1) > radii[other]
    assert int((~truth).sum()) > 200  # a real share of faces is buried
    assert torch.equal(got[~straddle], truth[~straddle])
    # A sphere wholly inside another: every face of the inner one is buried, none of the outer's.
    vi, fi = _icosphere(0.2, (0.05, 0.0, 0.0), subdivisions=2)
    got = outer_faces(torch.cat([va, vi]), torch.cat([fa, fi + len(va)]))
    assert bool(got[: len(fa)].all()) and not bool(got[len(fa):].any())
    # A closed mesh with no self-intersection keeps every face.
    assert bool(outer_faces(va, fa).all())
