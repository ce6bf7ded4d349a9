import json

import pytest
import torch

from humanfield.cli.main import main
from humanfield.geometry.mesh import Mesh
from humanfield.io import load_mesh, save_mesh


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".glb"])
def test_mesh_round_trip_with_colours(tmp_path, suffix):
    v = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    f = torch.tensor([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    c = torch.tensor([[255, 0, 0], [0, 255, 0], [0, 0, 255], [10, 20, 30]], dtype=torch.uint8)
    path = tmp_path / f"m{suffix}"
    save_mesh(Mesh(v, f, colors=c), path)
    m = load_mesh(path)
    assert m.num_faces == 4
    # Formats may reorder vertices; compare the sets of (position, colour).
    got = {tuple(p.tolist()) + tuple(q.tolist()) for p, q in zip(m.vertices.round(decimals=5), m.colors)}
    want = {tuple(p.tolist()) + tuple(q.tolist()) for p, q in zip(v, c)}
    assert got == want


def test_load_mesh_errors(tmp_path):
    with pytest.raises(ValueError, match="no such file"):
        load_mesh(tmp_path / "missing.ply")
    (tmp_path / "empty.ply").write_bytes(b"")
    with pytest.raises(ValueError, match="empty"):
        load_mesh(tmp_path / "empty.ply")
    (tmp_path / "junk.obj").write_text("this is not a mesh\n")
    with pytest.raises(ValueError):
        load_mesh(tmp_path / "junk.obj")
    (tmp_path / "x.txt").write_text("1 2 3")
    with pytest.raises(ValueError, match="unsupported"):
        load_mesh(tmp_path / "x.txt")


def test_cli_sample_then_mesh(tmp_path, capsys):
    body, params, out, report = (tmp_path / n for n in ("body.ply", "body.json", "b64.ply", "mesh.json"))
    assert main(["sample", "--seed", "0", "--out", str(body), "--params-out", str(params)]) == 0
    src = load_mesh(body)
    assert src.num_vertices == 13348 and src.colors is not None
    assert main(["mesh", "--params", str(params), "--resolution", "128", "--out", str(out), "--report", str(report)]) == 0
    r = json.loads(report.read_text())
    for key in ("resolution", "seconds", "field_queries", "vertices", "faces", "watertight"):
        assert key in r
    assert r["resolution"] == 128 and r["watertight"] is True
    m = load_mesh(out)
    assert m.num_vertices == r["vertices"] and m.colors is not None
    # The re-extracted surface lies on the sampled body: bounding boxes agree within a voxel.
    assert torch.allclose(m.vertices.min(0).values, src.vertices.min(0).values, atol=1.5 * r["voxel"])
    assert torch.allclose(m.vertices.max(0).values, src.vertices.max(0).values, atol=1.5 * r["voxel"])


def test_cli_bad_input_exits_2_without_output(tmp_path, capsys):
    out = tmp_path / "o.ply"
    assert main(["mesh", "--params", str(tmp_path / "nope.json"), "--out", str(out)]) == 2
    assert "error" in capsys.readouterr().err
    assert not out.exists()
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"global_orient": [[0, 0, 0]], "body_pose": [[[0, 0, 0]]], "transl": [[0, 0, 0]], "shape": [[0.5] * 6]}))
    assert main(["mesh", "--params", str(bad), "--out", str(out)]) == 2
    assert "joints" in capsys.readouterr().err
    assert not out.exists()
    assert main(["sample", "--out", str(tmp_path / "x.xyz")]) == 2
    assert not list(tmp_path.glob("*.xyz"))


def test_own_ply_reader_and_writer_against_trimesh(tmp_path):
    """The trimesh-free PLY path: our files read back by trimesh, trimesh's binary files read by
    ours, identically; layouts it does not handle (ASCII, quads, extra elements) fall back."""
    import numpy as np
    import trimesh

    from humanfield.io.ply import read_ply, write_ply

    g = np.random.default_rng(0)
    v = g.normal(size=(50, 3)).astype(np.float32).astype(np.float64)  # PLY stores float32, as trimesh does
    f = g.integers(0, 50, size=(80, 3))
    c = g.integers(0, 256, size=(50, 3)).astype(np.uint8)
    write_ply(tmp_path / "ours.ply", v, f, c)
    t = trimesh.load(tmp_path / "ours.ply", process=False)
    assert np.array_equal(np.asarray(t.vertices), v) and np.array_equal(np.asarray(t.faces), f)
    assert np.array_equal(np.asarray(t.visual.vertex_colors)[:, :3], c)
    tm = trimesh.Trimesh(vertices=v, faces=f, process=False)
    tm.visual.vertex_colors = np.concatenate([c, np.full((50, 1), 255, np.uint8)], 1)
    tm.export(tmp_path / "theirs.ply", encoding="binary")
    rv, rf, rc = read_ply(tmp_path / "theirs.ply")
    assert np.array_equal(rv, v) and np.array_equal(rf, f) and np.array_equal(rc, c)
    tm.export(tmp_path / "ascii.ply", encoding="ascii")
    assert read_ply(tmp_path / "ascii.ply") is None
    quads = trimesh.Trimesh(vertices=v[:8], faces=[[0, 1, 2], [2, 3, 0]], process=False)
    quads.export(tmp_path / "tri.ply", encoding="binary")
    raw = (tmp_path / "tri.ply").read_bytes()
    head, body = raw.split(b"end_header\n", 1)
    # turn the last triangle into a quad (count 4, one more index): the records no longer fit
    (tmp_path / "quad.ply").write_bytes(head + b"end_header\n" + body[:-13] + bytes([4]) + np.array([2, 3, 0, 1], "<i4").tobytes())
    assert read_ply(tmp_path / "quad.ply") is None
    from humanfield.io import load_mesh

    m = load_mesh(tmp_path / "theirs.ply")
    assert np.allclose(m.vertices.numpy(), v, atol=1e-6) and np.array_equal(m.faces.numpy(), f) and np.array_equal(m.colors.numpy(), c)
