"""The library layer (issue 33): the example in docs/api.md runs, the command line's surface is
unchanged, the faces (app, batch, daemon) stand on the jobs and not the parser, no import cycle,
inference imports no trainer, and the CLI and the Python API write the same files."""

from __future__ import annotations

import ast
import json
import pathlib
import re
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
SRC = ROOT / "src" / "humanfield"


def _modules() -> dict[str, pathlib.Path]:
    mods = {}
    for f in SRC.rglob("*.py"):
        rel = f.relative_to(SRC.parent).with_suffix("")
        mods[".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)] = f
    return mods


def _imports(name: str, path: pathlib.Path, mods: dict) -> set[str]:
    """Every humanfield module ``name`` imports, anywhere in the file (also inside functions)."""
    pkg = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                base = ".".join(parts + ([base] if base else []))
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in mods else base for a in node.names]
        else:
            continue
        for t in targets:
            while t and t not in mods:
                t = t.rsplit(".", 1)[0] if "." in t else ""
            # A module importing its own package's __init__ is no edge (Python has run it first).
            if t and t != name and not (mods[t].name == "__init__.py" and name.startswith(t + ".")):
                out.add(t)
    return out


def _cyclic(graph: dict[str, set[str]]) -> list[str]:
    """The modules that reach themselves through imports (depth-first search from each)."""
    cyclic = []
    for start in graph:
        seen, stack = set(), list(graph[start])
        while stack:
            m = stack.pop()
            if m == start:
                cyclic.append(start)
                break
            if m not in seen:
                seen.add(m)
                stack.extend(graph.get(m, ()))
    return sorted(cyclic)


def test_no_import_cycle_in_the_package():
    assert _cyclic({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == ["a", "b", "c"]  # the checker finds one
    mods = _modules()
    graph = {m: _imports(m, f, mods) for m, f in mods.items()}
    assert "humanfield.jobs.runner" in graph["humanfield.cli.common"] and "humanfield.jobs" in graph["humanfield.cli.photo"]
    assert not _cyclic(graph), f"modules on an import cycle: {_cyclic(graph)}"


def test_faces_import_no_cli_and_inference_no_trainer():
    mods = _modules()
    faces = ["humanfield.batch", "humanfield.daemon"] + [m for m in mods if m.startswith("humanfield.app")]
    for m in faces:
        bad = [t for t in _imports(m, mods[m], mods) if t == "humanfield.cli" or t.startswith("humanfield.cli.")]
        assert not bad, (m, bad)
    trainers = {"humanfield.models.train", "humanfield.models.imphmr_train", "humanfield.models.deephuman_train", "humanfield.models.deephuman_data",
                "humanfield.models.pose_prior_train"}
    inference = ["humanfield.models.imphmr", "humanfield.models.deephuman", "humanfield.models.deephuman_detail", "humanfield.models.imghum",
                 "humanfield.fields.neural"] + [m for m in mods if m.startswith(("humanfield.fit", "humanfield.jobs"))]  # fmt: skip
    # The evaluation job (humanfield eval) runs the trainers' own validation code: not inference.
    inference.remove("humanfield.jobs.learn")
    for m in inference:
        bad = sorted(_imports(m, mods[m], mods) & trainers)
        assert not bad, (m, bad)


def test_jobs_import_nothing_heavy():
    import subprocess

    code = "import sys, humanfield, humanfield.jobs; hf = humanfield; hf.ReconstructOptions(); print(sorted(m for m in ('torch', 'numpy', 'mediapipe', 'warp') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == "[]"


def test_the_command_line_surface_is_unchanged():
    """Every parser's actions (flags, defaults, choices, types, help) and help text against the
    dump made from the parser before the jobs layer (tests/data/cli_surface.json)."""
    sys.path.insert(0, str(ROOT / "tests"))
    try:
        from cli_surface import surface
    finally:
        sys.path.pop(0)
    want = json.loads((ROOT / "tests" / "data" / "cli_surface.json").read_text())
    got = json.loads(json.dumps(surface()))
    assert sorted(got) == sorted(want)
    for name in want:
        assert got[name]["actions"] == want[name]["actions"], name
        assert got[name]["help"] == want[name]["help"], name


def test_requests_round_trip_as_json_and_refuse_strangers():
    import humanfield as hf

    r = hf.Request("fit-points", ["a.ply"], "out", hf.FitPointsOptions(viewpoint=[0.0, 1.0, 2.0], effort=0.5))
    back = hf.Request.from_dict(json.loads(json.dumps(r.to_dict())))
    assert back == hf.Request("fit-points", ["a.ply"], "out", hf.FitPointsOptions(viewpoint=[0.0, 1.0, 2.0], effort=0.5))
    with pytest.raises(ValueError, match="unknown job"):
        hf.Request.from_dict({"job": "rm", "inputs": [], "out": "x"})
    with pytest.raises(TypeError):
        hf.Request.from_dict({"job": "mesh", "inputs": [], "out": "x", "options": {"no_such_option": 1}})
    with pytest.raises(TypeError, match="options must be MeshOptions"):
        hf.run(hf.Request("mesh", ["p.json"], "x.ply", hf.RenderOptions()))
    assert set(hf.JOBS) >= {"reconstruct", "regress", "fit-scan", "fit-points", "repose", "animate", "render", "mesh"}


def test_bad_input_is_the_packages_own_error(tmp_path):
    import humanfield as hf

    with pytest.raises(hf.InputError, match="is not a person's height"):
        hf.reconstruct(ROOT / "examples" / "ryota.png", height=9.0)
    with pytest.raises(hf.InputError, match="--resolution must lie in"):
        hf.mesh(tmp_path / "p.json", resolution=4)
    with pytest.raises(hf.InputError, match="no params.json"):
        hf.animate(tmp_path, motion="clip.bvh")
    assert issubclass(hf.InputError, hf.HumanfieldError)


def test_the_cli_and_the_api_write_the_same_files(tmp_path, capsys, body_model):
    """``humanfield sample`` / ``mesh`` / ``render`` and the same jobs from Python: the same
    bytes, and the CLI's line is the result's summary."""
    import humanfield as hf
    from humanfield.cli.main import main

    assert main(["sample", "--seed", "4", "--out", str(tmp_path / "cli.ply"), "--params-out", str(tmp_path / "cli.json")]) == 0
    res = hf.sample(seed=4, params_out=str(tmp_path / "api.json"))
    assert res.write(tmp_path / "api.ply") == [str(tmp_path / "api.ply")]
    assert (tmp_path / "cli.ply").read_bytes() == (tmp_path / "api.ply").read_bytes()
    assert (tmp_path / "cli.json").read_bytes() == (tmp_path / "api.json").read_bytes()
    assert main(["mesh", "--params", str(tmp_path / "cli.json"), "--resolution", "48", "--out", str(tmp_path / "cli_mesh.ply")]) == 0
    m = hf.mesh(tmp_path / "api.json", resolution=48)
    m.write(tmp_path / "api_mesh.ply")
    assert (tmp_path / "cli_mesh.ply").read_bytes() == (tmp_path / "api_mesh.ply").read_bytes()
    assert main(["render", "--params", str(tmp_path / "cli.json"), "--size", "64", "--view", "side", "--out", str(tmp_path / "cli.png")]) == 0
    r = hf.jobs.render(params=str(tmp_path / "api.json"), size=64, view="side")
    r.write(tmp_path / "api.png")
    assert (tmp_path / "cli.png").read_bytes() == (tmp_path / "api.png").read_bytes()
    out = capsys.readouterr().out.splitlines()
    assert out[1].startswith(f"wrote {tmp_path / 'cli_mesh.ply'}: {m.stats['vertices']} vertices, {m.stats['faces']} faces, watertight=True"), out[1]
    assert re.fullmatch(r"wrote .*cli\.png: normal, side, 64x64, raycast, \d+\.\d\d s", out[2]), out[2]


def test_the_api_example_runs(tmp_path, monkeypatch):
    """The Python block of docs/api.md, as written there, from a copy of the repository root's
    inputs (examples/, data/mocap) in a scratch folder."""
    text = (ROOT / "docs" / "api.md").read_text()
    code = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    monkeypatch.chdir(tmp_path)
    (tmp_path / "examples").symlink_to(ROOT / "examples")
    (tmp_path / "data").symlink_to(ROOT / "data")
    namespace: dict = {}
    exec(compile(code, "docs/api.md", "exec"), namespace)
    person, fit, clip = namespace["person"], namespace["fit"], namespace["clip"]
    names = {p.name for p in (tmp_path / "out" / "ryota").iterdir()}
    assert {"params.json", "body.ply", "body.glb", "dressed.ply", "overlay.png", "report.json"} <= names
    assert person.report["mask_iou_vs_detector"]["body"] > 0.8
    assert {"params.json", "body.ply", "body.glb", "report.json", "preview.png"} <= {p.name for p in (tmp_path / "out" / "scan_fit").iterdir()}
    # The fit found the synthetic scan's body (its truth is known): within a few centimetres.
    assert fit.report["body_vs_data"]["p2s_m"] < 0.03, fit.report["body_vs_data"]
    assert clip.figures["frames"] > 10 and (tmp_path / "out" / "ryota_punch.glb").stat().st_size > 100_000
