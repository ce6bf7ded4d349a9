import numpy as np
import pytest
import torch
import trimesh

from humanfield.fields import MeshField, SphereField
from humanfield.geometry import closest_point_naive, sample_surface


def _near_points(vertices, faces, n, sigma, seed=0):
    g = torch.Generator().manual_seed(seed)
    pts, _, _, _ = sample_surface(vertices, faces, n, generator=g)
    return pts + torch.randn(pts.shape, generator=g, dtype=pts.dtype) * sigma


def _open3d_sdf(vertices, faces, pts):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.numpy().astype(np.float32)), o3d.core.Tensor(faces.numpy().astype(np.uint32)))
    return torch.as_tensor(scene.compute_signed_distance(o3d.core.Tensor(pts.numpy().astype(np.float32))).numpy())


def test_meshfield_matches_open3d_on_a_body(neutral_output):
    v, f = neutral_output.vertices[0], neutral_output.faces
    pts = torch.cat([_near_points(v, f, 40000, 0.02), (torch.rand(10000, 3, generator=torch.Generator().manual_seed(1)) - 0.5) * 2.2])
    ours = MeshField.from_body(neutral_output)(pts[None], with_semantics=False).sdf[0]
    ref = _open3d_sdf(v, f, pts)
    assert torch.allclose(ours.abs(), ref.abs(), atol=1e-5)
    away = ref.abs() > 1e-3
    assert (torch.sign(ours) == torch.sign(ref))[away].float().mean() >= 0.9999


def test_meshfield_distance_matches_brute_force(posed_output):
    v, f = posed_output.vertices[0].double(), posed_output.faces
    pts = _near_points(v, f, 300, 0.05, seed=2)
    d, _, _ = closest_point_naive(pts, v, f)
    ours = MeshField(v, f)(pts[None], with_semantics=False).sdf[0]
    assert torch.allclose(ours.abs(), d, atol=1e-9)


def test_hybrid_sign_equals_winding_number_on_self_intersecting_pose(posed_output):
    v, f = posed_output.vertices[0], posed_output.faces
    # Near points and far ones (closest features: edges and vertices), more than F of them so
    # that the hybrid path (not the winding number it takes for small queries) runs.
    lo, hi = v.min(0).values - 0.3, v.max(0).values + 0.3
    far = lo + (hi - lo) * torch.rand(20000, 3, generator=torch.Generator().manual_seed(5))
    pts = torch.cat([_near_points(v, f, 60000, 0.03, seed=4), far])
    assert pts.shape[0] >= f.shape[0]
    w = MeshField(v, f, sign="winding")(pts[None], with_semantics=False).sdf[0]
    h = MeshField(v, f, sign="hybrid")(pts[None], with_semantics=False).sdf[0]
    assert torch.allclose(w.abs(), h.abs(), atol=1e-6)
    assert (torch.sign(w) == torch.sign(h)).float().mean() >= 0.9999


def test_hybrid_sign_equals_winding_number_next_to_a_hole(posed_output):
    # An 8 cm hole: around it the winding number is fractional, so the hybrid must not trust
    # pseudo-normals farther out, nor a coarser winding number.
    v, f = posed_output.vertices[0], posed_output.faces
    centre = v[1000]
    f = f[(v[f].mean(1) - centre).norm(dim=1) > 0.04]
    g = torch.Generator().manual_seed(0)
    pts = torch.cat([_near_points(v, f, 40000, 0.02, seed=1), centre + torch.randn(20000, 3, generator=g) * 0.05])
    w = MeshField(v, f, sign="winding")(pts[None], with_semantics=False).sdf[0]
    h = MeshField(v, f, sign="hybrid")(pts[None], with_semantics=False).sdf[0]
    clear = w.abs() > 1e-5
    assert torch.equal(torch.sign(w)[clear], torch.sign(h)[clear])


def test_hybrid_sign_equals_winding_number_on_a_marching_cubes_scan(body_model):
    # Extracted surfaces have fins and spikes whose sides' normals nearly cancel: there a
    # float32 closest point on the wrong side of the feature flips a pseudo-normal's sign.
    from humanfield.data.synthetic import make_scan

    scan = make_scan(body_model, seed=4, frame="body")
    v, f = scan.mesh.vertices.float(), scan.mesh.faces
    g = torch.Generator().manual_seed(2)
    lo, hi = v.min(0).values - 0.3, v.max(0).values + 0.3
    pts = torch.cat([_near_points(v, f, 40000, 0.01, seed=3), lo + (hi - lo) * torch.rand(40000, 3, generator=g)])
    w = MeshField(v, f, sign="winding")(pts[None], with_semantics=False).sdf[0]
    h = MeshField(v, f, sign="hybrid")(pts[None], with_semantics=False).sdf[0]
    clear = w.abs() > 1e-5
    assert torch.equal(torch.sign(w)[clear], torch.sign(h)[clear])


def _tetrahedron():
    v = torch.tensor([[1.0, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=torch.float64) * 0.3
    f = torch.tensor([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2]])
    return v, f


def test_pseudo_normal_sign_is_exact_at_sharp_edges_and_vertices():
    # A tetrahedron's dihedral angle is 70.5 degrees: outside a sharp edge or vertex the closest
    # face's own normal often points away from the point; only the edge's and vertex's
    # pseudo-normals give the right side. Inside = on the inner side of all four planes.
    v, f = _tetrahedron()
    g = torch.Generator().manual_seed(0)
    pts = (torch.rand(40000, 3, generator=g, dtype=torch.float64) - 0.5) * 2.0
    tri = v[f]
    n = torch.linalg.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert ((n * (tri[:, 0] - v.mean(0))).sum(-1) > 0).all()  # outward, counter-clockwise faces
    height = ((pts[:, None, :] - tri[None, :, 0]) * n[None]).sum(-1)  # (N, 4), > 0 outside a plane
    inside = (height < 0).all(dim=1)
    clear = height.abs().min(dim=1).values / n.norm(dim=-1).max() > 1e-6
    for mode in ("normal", "hybrid"):
        field = MeshField(v.float(), f, sign=mode)
        sdf = field(pts.float()[None], with_semantics=False).sdf[0]
        assert torch.equal((sdf < 0)[clear], inside[clear]), mode
        # Sharp features were hit: the closest face's own normal alone gets some signs wrong.
        if mode == "normal":
            face = field._last_face
            own = (n[face] * (pts - tri[face, 0])).sum(-1) < 0
            assert (own != inside)[clear].sum() > 100


def test_pseudo_normal_sign_on_a_coarse_torus_equals_the_winding_number():
    # Saddle vertices and concave edges (the hole), points near and far.
    mesh = trimesh.creation.torus(major_radius=0.5, minor_radius=0.2, major_sections=12, minor_sections=6)
    v, f = torch.tensor(mesh.vertices, dtype=torch.float32), torch.tensor(mesh.faces)
    g = torch.Generator().manual_seed(1)
    pts = torch.cat([(torch.rand(30000, 3, generator=g) - 0.5) * torch.tensor([2.0, 2.0, 1.0]), _near_points(v, f, 30000, 0.02, seed=2)])
    w = MeshField(v, f, sign="winding")(pts[None], with_semantics=False).sdf[0]
    p = MeshField(v, f, sign="normal")(pts[None], with_semantics=False).sdf[0]
    clear = w.abs() > 1e-5
    assert torch.equal(torch.sign(w)[clear], torch.sign(p)[clear])
    assert torch.allclose(w.abs(), p.abs(), atol=1e-6)


def test_edge_neighbours_against_a_naive_edge_map():
    from humanfield.fields._warp import edge_neighbours

    mesh = trimesh.creation.icosphere(subdivisions=2)
    faces = np.delete(mesh.faces, [3, 40, 41], axis=0)  # three holes' rims have edges of one face
    faces = np.concatenate([faces, faces[:1]])  # and one edge of three faces (non-manifold)
    users: dict = {}
    for i, tri in enumerate(faces):
        for k in range(3):
            users.setdefault(frozenset((tri[k], tri[(k + 1) % 3])), []).append(i)
    got = edge_neighbours(faces)
    for i, tri in enumerate(faces):
        for k in range(3):
            u = users[frozenset((tri[k], tri[(k + 1) % 3]))]
            want = [j for j in u if j != i][0] if len(u) == 2 else -1
            assert got[i, k] == want


def test_buried_faces_found_by_rays_equal_those_found_by_probes(posed_output):
    from humanfield.fields._warp import buried_faces

    field = MeshField.from_body(posed_output)
    v, f = field._v_np[0], field._f_np
    by_probes = buried_faces(field._meshes[0], v, f, closed=False)
    by_rays = buried_faces(field._meshes[0], v, f, closed=True, parallel=field._parallel)
    assert by_probes.sum() > 0  # the sampled pose does intersect itself
    assert np.array_equal(by_probes, by_rays)


def test_sphere_mesh_against_analytic_field():
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.5)
    v = torch.tensor(sphere.vertices, dtype=torch.float64)
    f = torch.tensor(sphere.faces)
    g = torch.Generator().manual_seed(0)
    pts = (torch.rand(20000, 3, generator=g, dtype=torch.float64) - 0.5) * 2.0
    ours = MeshField(v, f)(pts[None], with_semantics=False).sdf[0]
    exact = SphereField(torch.zeros(3, dtype=torch.float64), torch.tensor(0.5, dtype=torch.float64))(pts[None]).sdf[0]
    # The polygon lies inside the sphere by at most the depth of a triangle's circumcentre:
    # r - sqrt(r^2 - R^2) with circumradius R <= edge / sqrt(3).
    edge = float(np.linalg.norm(sphere.vertices[sphere.edges[:, 0]] - sphere.vertices[sphere.edges[:, 1]], axis=1).max())
    sag = 0.5 - np.sqrt(0.25 - edge**2 / 3)
    assert (ours - exact).abs().max() <= sag + 1e-9
    assert (torch.sign(ours) == torch.sign(exact))[exact.abs() > sag].all()


def test_chunked_queries_agree_and_batches_agree(posed_output, neutral_output):
    v = torch.cat([posed_output.vertices, neutral_output.vertices])
    f = posed_output.faces
    pts = _near_points(posed_output.vertices[0], f, 5000, 0.05)
    big = MeshField(v, f, chunk=1 << 20)(pts[None].expand(2, -1, -1))
    small = MeshField(v, f, chunk=777)(pts[None].expand(2, -1, -1))
    assert torch.equal(big.sdf, small.sdf)
    single = MeshField(v[1], f)(pts[None])
    assert torch.equal(single.sdf[0], big.sdf[1])
    sel = MeshField(v, f).select(1)(pts[None])
    assert torch.equal(sel.sdf[0], big.sdf[1])


def test_semantics_and_part_at_surface(neutral_output):
    o = neutral_output
    field = MeshField.from_body(o)
    s = field(o.vertices[:, :2000].clone())
    assert s.sdf.abs().max() < 1e-6
    assert torch.allclose(s.semantics[0], o.semantics[:2000], atol=1e-5)
    assert torch.equal(s.part[0], o.part[:2000])


def test_gradcheck_points_and_vertices_float64():
    sphere = trimesh.creation.icosphere(subdivisions=1, radius=0.4)
    v = torch.tensor(sphere.vertices, dtype=torch.float64) + torch.tensor([0.01, -0.02, 0.03], dtype=torch.float64)
    f = torch.tensor(sphere.faces)
    sem = torch.rand(len(v), 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    g = torch.Generator().manual_seed(3)
    pts = (torch.rand(1, 12, 3, generator=g, dtype=torch.float64) - 0.5) * 1.2

    def sdf_of_points(p):
        return MeshField(v, f)(p, with_semantics=False).sdf

    def outputs_of_vertices(vv):
        s = MeshField(vv, f, semantics=sem)(pts)
        return s.sdf, s.semantics

    assert torch.autograd.gradcheck(sdf_of_points, (pts.clone().requires_grad_(True),), eps=1e-6, atol=1e-6)
    assert torch.autograd.gradcheck(outputs_of_vertices, (v.clone().requires_grad_(True),), eps=1e-6, atol=1e-6)


def test_meshfield_rejects_bad_input():
    with pytest.raises(ValueError, match="faces"):
        MeshField(torch.zeros(3, 3), torch.zeros(0, 3, dtype=torch.long))
    with pytest.raises(ValueError, match="NaN"):
        MeshField(torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, float("nan"), 0]]), torch.tensor([[0, 1, 2]]))
    with pytest.raises(ValueError, match="out of range"):
        MeshField(torch.zeros(3, 3), torch.tensor([[0, 1, 5]]))
    field = MeshField(torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]), torch.tensor([[0, 1, 2]]))
    with pytest.raises(ValueError, match="shape"):
        field(torch.zeros(5, 3))


def test_a_moved_mesh_field_answers_as_a_fresh_one(body_model):
    from humanfield.body import sample_bodies
    from humanfield.fields import MeshField

    a, b = (body_model(p).vertices for p in (sample_bodies(body_model, 1, seed=1), sample_bodies(body_model, 1, seed=2)))
    g = torch.Generator().manual_seed(0)
    q = (torch.rand(1, 4000, 3, generator=g) - 0.5) * torch.tensor([1.0, 1.0, 2.2]) + torch.tensor([0.0, 0.0, 0.9])
    old = MeshField(a, body_model.faces)
    old(q, with_semantics=False)  # warm: the BVH of pose a is used before the move
    moved = old.moved(b)
    fresh = MeshField(b, body_model.faces)
    got, ref = moved(q, with_semantics=False).sdf, fresh(q, with_semantics=False).sdf
    assert torch.allclose(got, ref, atol=1e-6)
    with pytest.raises(RuntimeError, match="moved"):
        old(q, with_semantics=False)
    with pytest.raises(ValueError, match="shape"):
        moved.moved(b[:, :10])


def test_meshfield_workers_run_no_torch_op_so_they_start_no_openmp_team():
    """Queries split over MeshField's worker threads (march, query_outside, ray_cast) with
    non-contiguous float64 points: the process gains no thread beyond the pool's own. (A torch
    op on a worker, e.g. the copy a non-contiguous slice needs, gives it an OpenMP team; libgomp
    then throttles every team's spin-waits and the main thread's small torch ops ran 2x slower
    afterwards: the dressed layer's training inside reconstruct, docs/benchmarks.md.)"""
    import os

    import humanfield.fields.mesh_field as mf
    from humanfield.fields import MeshField

    if not os.path.isdir("/proc/self/task"):
        raise RuntimeError("this test counts threads in /proc/self/task (Linux)")
    sphere = trimesh.creation.icosphere(subdivisions=3)
    field = MeshField(torch.from_numpy(sphere.vertices).float(), torch.from_numpy(sphere.faces).long())
    g = torch.Generator().manual_seed(0)
    pts = (torch.randn(3, 60000, generator=g, dtype=torch.float64) * 0.6).T  # (N, 3), not contiguous
    assert not pts.is_contiguous()
    list(mf._pool().map(lambda x: x, range(8)))  # the pool's threads exist before counting
    torch.rand(1_000_000).sort()  # and the main thread's own OpenMP team
    before = len(os.listdir("/proc/self/task"))
    d = field.march(pts[None], 0.5)[0]
    s = field.query_outside(pts[None], with_semantics=False).sdf[0]
    t = field.ray_cast(pts[None], torch.nn.functional.normalize(pts, dim=1)[None], torch.full((1, pts.shape[0]), 2.0))
    assert len(os.listdir("/proc/self/task")) == before
    ref = (pts.norm(dim=1) - 1.0).abs().clamp_max(0.5)  # the unit icosphere: distances near |p| - 1
    assert float((d.double() - ref).abs().max()) < 0.02 and float((s.abs().double().clamp_max(0.5) - ref).abs().max()) < 0.02
    assert t.shape == (1, pts.shape[0])
