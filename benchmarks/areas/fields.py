"""Fields, extraction and rendering: octree vs dense marching cubes, MeshField throughput and signs, the body's forward pass, pictures and soft silhouettes."""

from __future__ import annotations

import resource
import time

import torch

from areas.common import _bodies, _body_field, _median_time, _suffix


def case_extract(method: str, resolution: int, poses: str = "uniform") -> dict:
    from humanfield.extract import extract_mesh

    field, _ = _body_field(0, poses)
    extract_mesh(field, 32, method="octree")  # warm up kernels and tables
    field.query_count = 0
    t = time.perf_counter()
    r = extract_mesh(field, resolution, method=method)
    seconds = time.perf_counter() - t
    return {
        "case": f"extract-{method}-{resolution}{_suffix(poses)}",
        "seconds": seconds,
        "field_queries": r.stats["field_queries"],
        "vertices": r.stats["vertices"],
        "watertight": r.stats["watertight"],
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


def case_meshfield(points: int) -> dict:
    import numpy as np
    import open3d as o3d

    from humanfield.geometry import sample_surface

    field, out = _body_field(seed=3)
    v = out.vertices[0]
    g = torch.Generator().manual_seed(0)
    pts, _, _, _ = sample_surface(v, out.faces, points, generator=g)
    pts = pts + torch.randn(pts.shape, generator=g) * 0.01
    res = {"case": f"meshfield-{points}", "points": points, "noise_m": 0.01}
    for mode in ("hybrid", "winding", "normal"):
        field.sign = mode
        field(pts[None, :5000], with_semantics=False)
        t = time.perf_counter()
        field(pts[None], with_semantics=False)
        res[f"humanfield_{mode}_s"] = time.perf_counter() - t
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.numpy().astype(np.float32)), o3d.core.Tensor(out.faces.numpy().astype(np.uint32)))
    q = o3d.core.Tensor(pts.numpy())
    scene.compute_signed_distance(q[:1000])
    t = time.perf_counter()
    scene.compute_signed_distance(q)
    res["open3d_s"] = time.perf_counter() - t
    res["speedup_hybrid_vs_open3d"] = res["open3d_s"] / res["humanfield_hybrid_s"]
    return res


def case_signs(seeds: int) -> dict:
    """Sign agreement of the hybrid and pseudo-normal signs with the winding number's, around
    2 x ``seeds`` posed bodies (uniform and mocap poses): 200k near points (2 cm noise) and 100k
    in the box 30 cm around each; points within 10 um of the surface are not counted."""
    from humanfield.fields import MeshField
    from humanfield.geometry import sample_surface

    res = {"case": f"signs-{seeds}", "points": 0, "hybrid_disagree": 0, "normal_disagree": 0}
    for seed in range(seeds):
        for poses in ("uniform", "mocap"):
            _, out = _body_field(seed=seed, poses=poses)
            v = out.vertices[0]
            g = torch.Generator().manual_seed(seed)
            p, _, _, _ = sample_surface(v, out.faces, 200_000, generator=g)
            near = p + torch.randn(p.shape, generator=g) * 0.02
            lo, hi = v.min(0).values - 0.3, v.max(0).values + 0.3
            pts = torch.cat([near, lo + (hi - lo) * torch.rand(100_000, 3, generator=g)])[None]
            w = MeshField.from_body(out, sign="winding")(pts, with_semantics=False).sdf[0]
            counted = w.abs() > 1e-5
            res["points"] += int(counted.sum())
            for mode in ("hybrid", "normal"):
                s = MeshField.from_body(out, sign=mode)(pts, with_semantics=False).sdf[0]
                res[f"{mode}_disagree"] += int(((torch.sign(s) != torch.sign(w)) & counted).sum())
    return res


def case_body(batch: int) -> dict:
    from humanfield.body import load_body_model, sample_bodies

    model = load_body_model()
    p = sample_bodies(model, batch, seed=0)
    for n in ("global_orient", "body_pose", "transl", "shape"):
        getattr(p, n).requires_grad_(True)
    model(p).vertices.sum().backward()
    reps = 5
    t = time.perf_counter()
    for _ in range(reps):
        model(p)
    fwd = (time.perf_counter() - t) / reps
    t = time.perf_counter()
    for _ in range(reps):
        model(p).vertices.square().sum().backward()
    fb = (time.perf_counter() - t) / reps
    return {"case": f"body-{batch}", "batch": batch, "forward_s": fwd, "forward_backward_s": fb}


def case_render(size: int, poses: str = "uniform") -> dict:
    """A normal (shaded) picture of a posed body: ray-cast fast path and general sphere tracing."""
    from humanfield.body import load_body_model, sample_bodies
    from humanfield.fields import MeshField
    from humanfield.render import render
    from humanfield.render.images import shaded_picture
    from humanfield.render.views import view_cameras

    model = load_body_model()
    params = _bodies(model, 3, poses)
    with torch.no_grad():
        out = model(params)
    field = MeshField.from_body(out)
    cam = view_cameras(field, 30.0, width=size)
    shaded_picture(render(field, cam, method="raycast"))  # warm up kernels

    def fresh(method):
        # From parameters to picture: body, field (BVH), render, shading.
        with torch.no_grad():
            f = MeshField.from_body(model(params))
        return shaded_picture(render(f, cam, method=method))

    res = {"case": f"render-normal-{size}{_suffix(poses)}", "pixels": size * size}
    r = render(field, cam, method="raycast")
    res["hit_pixels"] = int(r.hit.sum())
    res["raycast_render_s"] = _median_time(lambda: render(field, cam, method="raycast"))
    res["raycast_params_to_picture_s"] = _median_time(lambda: fresh("raycast"))
    res["seconds"] = res["raycast_params_to_picture_s"]
    res["sphere_render_s"] = _median_time(lambda: render(field, cam, method="sphere"), reps=3)
    res["sphere_params_to_picture_s"] = _median_time(lambda: fresh("sphere"), reps=3)
    rs = render(field, cam, method="sphere")
    res["sphere_field_queries"] = rs.stats["queries"]
    res["sphere_unfinished_rays"] = rs.stats["unfinished"]
    # Accuracy against open3d's ray caster through the same rays.
    import numpy as np
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(out.vertices[0].numpy().astype(np.float32)), o3d.core.Tensor(out.faces.numpy().astype(np.uint32)))
    o, d = cam.rays()
    t_hit = torch.from_numpy(scene.cast_rays(o3d.core.Tensor(torch.cat([o[0], d[0]], -1).numpy()))["t_hit"].numpy()).double()
    ref_hit = torch.isfinite(t_hit).reshape(size, size)
    p = o[0].double() + torch.where(torch.isfinite(t_hit), t_hit, 0)[:, None] * d[0].double()
    ref_depth = (p @ cam.R[0].double().T + cam.t[0].double())[:, 2].reshape(size, size)
    for name, rr in (("raycast", r), ("sphere", rs)):
        hit = rr.hit[0]
        both = hit & ref_hit
        err = (rr.depth[0].double() - ref_depth).abs()[both]
        res[f"{name}_iou_vs_open3d"] = float((both.sum() / (hit | ref_hit).sum()))
        res[f"{name}_median_depth_error_m"] = float(err.median())
        res[f"{name}_p99_depth_error_m"] = float(err.quantile(0.99))
    return res


def case_silhouette(size: int) -> dict:
    """Differentiable silhouette and its backward pass to BodyParams (one fitting iteration)."""
    from humanfield.body import load_body_model, sample_bodies
    from humanfield.fields import MeshField
    from humanfield.render import render, soft_silhouette
    from humanfield.render.views import view_cameras

    model = load_body_model()
    params = sample_bodies(model, 1, seed=3)
    with torch.no_grad():
        target_field = MeshField.from_body(model(params))
    cam = view_cameras(target_field, 0.0, width=size)
    target = render(target_field, cam, with_semantics=False).hit.double()
    leaves = [params.global_orient, params.body_pose, params.transl, params.shape]
    for x in leaves:
        x.requires_grad_(True)
    parts = {}

    def step():
        for x in leaves:
            x.grad = None
        t0 = time.perf_counter()
        field = MeshField.from_body(model(params))
        t1 = time.perf_counter()
        b = soft_silhouette(field, cam)
        t2 = time.perf_counter()
        ((b - target) ** 2).mean().backward()
        t3 = time.perf_counter()
        parts.setdefault("body_and_field", []).append(t1 - t0)
        parts.setdefault("silhouette", []).append(t2 - t1)
        parts.setdefault("backward", []).append(t3 - t2)

    step()
    parts.clear()
    seconds = _median_time(step, reps=7)
    res = {"case": f"soft-silhouette-{size}", "seconds": seconds, "steps": 15, "eta": 5000.0}
    for k, v in parts.items():
        res[f"{k}_s"] = sorted(v)[len(v) // 2]
    # How the soft outline (b > 0.5) compares with the hard silhouette (docs/rendering.md).
    hard = target[0] > 0.5
    res["hard_pixels"] = int(hard.sum())
    with torch.no_grad():
        for steps, at in ((15, "last"), (15, "min"), (30, "last")):
            soft = soft_silhouette(target_field, cam, steps=steps, at=at)[0] > 0.5
            key = f"T{steps}_{at}"
            res[f"iou_{key}"] = float((soft & hard).sum() / (soft | hard).sum())
            res[f"extra_pixels_{key}"] = int((soft & ~hard).sum())
            res[f"missing_pixels_{key}"] = int((~soft & hard).sum())
    return res
