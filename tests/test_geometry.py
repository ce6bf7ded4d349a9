import math

import roma
import torch

from humanfield.geometry import closest_point_on_triangles, procrustes_align, sample_surface


def test_closest_point_matches_dense_barycentric_search():
    g = torch.Generator().manual_seed(0)
    tri = torch.randn(200, 3, 3, generator=g, dtype=torch.float64)
    p = torch.randn(200, 3, generator=g, dtype=torch.float64) * 2
    cp, bary = closest_point_on_triangles(p, tri[:, 0], tri[:, 1], tri[:, 2])
    # Reference: the best of a fine barycentric lattice (an independent, naive search).
    n = 120
    i, j = torch.meshgrid(torch.arange(n + 1), torch.arange(n + 1), indexing="ij")
    keep = (i + j) <= n
    u, v = (i[keep] / n).double(), (j[keep] / n).double()
    w = torch.stack([1 - u - v, u, v], dim=-1)  # (L, 3)
    lattice = torch.einsum("lk,tkd->tld", w, tri)
    ref = (lattice - p[:, None]).norm(dim=-1).min(dim=1).values
    got = (cp - p).norm(dim=-1)
    assert torch.all(got <= ref + 1e-12)
    edge = (tri[:, 1] - tri[:, 0]).norm(dim=-1).max()
    assert torch.all(ref - got <= edge / n * 1.5)
    assert torch.allclose(bary.sum(-1), torch.ones(200, dtype=torch.float64))
    assert torch.allclose((bary[..., None] * tri).sum(1), cp)
    assert (bary >= -1e-12).all()


def test_procrustes_recovers_similarity():
    g = torch.Generator().manual_seed(1)
    x = torch.randn(30, 3, generator=g, dtype=torch.float64)
    rot = roma.rotvec_to_rotmat(torch.tensor([0.3, -1.2, 0.5], dtype=torch.float64))
    y = 1.7 * x @ rot.T + torch.tensor([0.1, 2.0, -3.0], dtype=torch.float64)
    assert torch.allclose(procrustes_align(x, y), y, atol=1e-10)


def test_surface_samples_lie_on_the_mesh_and_are_area_uniform():
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    v = torch.tensor(sphere.vertices, dtype=torch.float64)
    f = torch.tensor(sphere.faces)
    pts, nrm, _, _ = sample_surface(v, f, 20000, generator=torch.Generator().manual_seed(0))
    r = pts.norm(dim=-1)
    assert r.max() <= 1 + 1e-9 and r.min() > 0.98
    # Area-uniform on a sphere: the mean of z is ~0 and of z^2 ~1/3.
    assert abs(pts[:, 2].mean()) < 0.02
    assert abs((pts[:, 2] ** 2).mean() - 1 / 3) < 0.02
    assert ((nrm * pts).sum(-1) > 0.95).all()
    assert math.isclose(float(nrm.norm(dim=-1).mean()), 1.0, rel_tol=1e-9)


def test_rotvec_to_rotmat_equals_roma_and_the_hand_computed_quarter_turn():
    """The fused Rodrigues against roma (values and gradients, large, small and zero angles,
    float32 and float64) and a case by hand: a quarter turn about z takes x to y."""
    from humanfield.geometry.rotations import rotvec_to_rotmat

    quarter = rotvec_to_rotmat(torch.tensor([0.0, 0.0, math.pi / 2], dtype=torch.float64))
    assert torch.allclose(quarter @ torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64), torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), atol=1e-12)
    g = torch.Generator().manual_seed(0)
    for dtype in (torch.float64, torch.float32):
        r = torch.cat([3.0 * torch.randn(40, 3, generator=g), 1e-8 * torch.randn(4, 3, generator=g), torch.zeros(2, 3)]).to(dtype).reshape(2, 23, 3)
        a = r.clone().requires_grad_(True)
        b = r.clone().requires_grad_(True)
        ours, ref = rotvec_to_rotmat(a), roma.rotvec_to_rotmat(b)
        assert ours.shape == (2, 23, 3, 3)
        tol = 1e-12 if dtype == torch.float64 else 2e-6
        assert (ours - ref).abs().max() < tol
        w = torch.randn(ours.shape, generator=g).to(dtype)
        (ours * w).sum().backward()
        (ref * w).sum().backward()
        assert torch.isfinite(a.grad).all()
        assert (a.grad - b.grad).abs().max() < (1e-10 if dtype == torch.float64 else 1e-4)
    r = torch.tensor([[0.4, -0.3, 1.1]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(rotvec_to_rotmat, (r,))


def test_rigid_to_homogeneous_builds_the_4x4_block_matrix():
    from humanfield.geometry.rotations import rigid_to_homogeneous

    R = roma.random_rotmat(5, dtype=torch.float64).reshape(5, 3, 3)
    t = torch.randn(5, 3, dtype=torch.float64)
    M = rigid_to_homogeneous(R, t)
    p = torch.randn(5, 3, dtype=torch.float64)
    ph = torch.cat([p, torch.ones(5, 1, dtype=torch.float64)], -1)
    assert torch.allclose((M @ ph[..., None])[..., 0], torch.cat([(R @ p[..., None])[..., 0] + t, torch.ones(5, 1, dtype=torch.float64)], -1))
    assert (M[:, 3] == torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64)).all()
    assert (rigid_to_homogeneous(R)[:, :3, 3] == 0).all()
    assert rigid_to_homogeneous(R[None], t[0]).shape == (1, 5, 4, 4)  # a translation broadcast over the batch
