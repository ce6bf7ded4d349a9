"""Batch jobs: the folder walk and naming, a real local Ray run (a good photo and bad files,
two workers), resuming, a crashing input that does not stop the batch, and CLI refusals."""

from __future__ import annotations

import json
import pathlib
import shutil

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
RYOTA = ROOT / "examples" / "ryota.png"


def test_jobs_walk_the_folder_and_name_each_result(tmp_path):
    from humanfield.batch import find_jobs

    (tmp_path / "in" / "sub").mkdir(parents=True)
    for name in ("a.png", "a.jpg", "sub/b.png", "notes.txt", ".hidden.png"):
        (tmp_path / "in" / name).write_bytes(b"x")
    jobs = find_jobs("reconstruct", tmp_path / "in", tmp_path / "out")
    got = {pathlib.Path(j.input).relative_to(tmp_path / "in").as_posix(): pathlib.Path(j.output).relative_to(tmp_path / "out").as_posix() for j in jobs}
    assert got == {"a.jpg": "a_jpg", "a.png": "a_png", "sub/b.png": "sub/b"}
    # Results written inside the input folder are not inputs of the next run.
    (tmp_path / "in" / "res" / "x").mkdir(parents=True)
    (tmp_path / "in" / "res" / "x" / "overlay.png").write_bytes(b"x")
    assert len(find_jobs("reconstruct", tmp_path / "in", tmp_path / "in" / "res")) == 3
    with pytest.raises(ValueError, match="no fit-scan inputs"):
        find_jobs("fit-scan", tmp_path / "in", tmp_path / "out")
    assert [pathlib.Path(j.input).name for j in find_jobs("fit-points", tmp_path / "in", tmp_path / "out")] == ["notes.txt"]
    with pytest.raises(ValueError, match="not a folder"):
        find_jobs("reconstruct", tmp_path / "nothing", tmp_path / "out")


def test_a_crashing_input_becomes_a_log_line(tmp_path, monkeypatch):
    from humanfield.batch import Job, run_job
    from humanfield.jobs import runner

    def boom(request, progress=None, echo=None):
        raise RuntimeError("kaboom\nsecond line")

    monkeypatch.setattr(runner, "run", boom)
    r = run_job("reconstruct", Job(str(RYOTA), str(tmp_path / "o")))
    assert r["status"] == "error" and r["error"] == "RuntimeError: kaboom" and not (tmp_path / "o").exists()


def test_the_batch_runner_stands_on_the_jobs_not_the_parser():
    """batch.py, the web app and the daemon import no module of humanfield.cli (AST, any
    import anywhere in the file)."""
    import ast

    src = ROOT / "src" / "humanfield"
    files = [src / "batch.py", src / "daemon.py", *sorted((src / "app").glob("*.py"))]
    for f in files:
        for node in ast.walk(ast.parse(f.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""] if isinstance(node, ast.ImportFrom) else []
            assert not any(n == "humanfield.cli" or n.startswith("humanfield.cli.") for n in names), (f.name, names)


def test_local_ray_batch_two_workers_then_resume(tmp_path):
    """Three photos on a local Ray instance with two workers: the real one is reconstructed
    (every file, as the single command writes them), the broken ones are logged with the
    command's own one-line message; the rerun skips the finished one and retries the rest."""
    from humanfield.batch import read_log, run_batch

    inputs = tmp_path / "in"
    inputs.mkdir()
    shutil.copy(RYOTA, inputs / "ryota.png")
    (inputs / "empty.png").write_bytes(b"")
    (inputs / "text.jpg").write_text("not a photo")
    out = tmp_path / "out"
    from humanfield.jobs import ReconstructOptions

    options = ReconstructOptions(hands=False, dressed=False)
    s = run_batch("reconstruct", inputs, out, options, workers=2)
    assert (s.ok, s.failed, s.skipped, s.workers) == (1, 2, 0, 2)
    log = {pathlib.Path(r["input"]).name: r for r in read_log(out / "batch.jsonl")}
    assert log["ryota.png"]["status"] == "ok" and log["ryota.png"]["error"] is None
    assert "not a readable image" in log["empty.png"]["error"] and log["text.jpg"]["status"] == "error"
    names = {p.name for p in (out / "ryota").iterdir()}
    assert {"params.json", "body.ply", "body.glb", "report.json", "overlay.png"} <= names
    assert not (out / "empty").exists() and not (out / "text").exists()
    report = json.loads((out / "ryota" / "report.json").read_text())
    assert report["mask_iou_vs_detector"]["body"] > 0.8
    s2 = run_batch("reconstruct", inputs, out, options, workers=1)
    assert (s2.ok, s2.failed, s2.skipped) == (0, 2, 1)
    recs = list(read_log(out / "batch.jsonl"))
    assert len(recs) == 6 and [r["status"] for r in recs[3:]].count("skipped") == 1


def test_cli_batch_refuses_bad_arguments_in_one_line(tmp_path, capsys):
    from humanfield.cli.main import main

    (tmp_path / "in").mkdir()
    shutil.copy(RYOTA, tmp_path / "in" / "r.png")
    cases = [
        ["batch", "reconstruct", str(tmp_path / "in"), "--out", str(tmp_path / "o"), "--workers", "0"],
        ["batch", "reconstruct", str(tmp_path / "in"), "--out", str(tmp_path / "o"), "--options=--no-such-flag"],
        ["batch", "reconstruct", str(tmp_path / "in"), "--out", str(tmp_path / "o"), "--options=--out elsewhere"],
        ["batch", "reconstruct", str(tmp_path / "in"), "--out", str(tmp_path / "o"), "--options", "'unclosed"],
        ["batch", "fit-scan", str(tmp_path / "in"), "--out", str(tmp_path / "o")],
        ["batch", "reconstruct", str(tmp_path / "missing"), "--out", str(tmp_path / "o")],
    ]
    for argv in cases:
        capsys.readouterr()
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("humanfield batch: error:"), (argv, err)
        assert not (tmp_path / "o").exists()
