"""``humanfield daemon``: the warm process runs a command exactly as the CLI would (same
files, same output, same exit status and error line), in the caller's folder, refuses when
started from other source files, and is bypassed when down."""

from __future__ import annotations

import json
import os
import pathlib
import socket
import subprocess
import sys

import pytest

EXE = str(pathlib.Path(sys.executable).with_name("humanfield"))


@pytest.fixture()
def daemon_env(tmp_path, body_model):
    env = dict(os.environ, HUMANFIELD_DAEMON_DIR=str(tmp_path / "d"), HUMANFIELD_DAEMON_SECONDS="1")
    yield env
    subprocess.run([EXE, "daemon", "stop"], env=env, capture_output=True, timeout=60)


def _run(args, env, cwd, **kw):
    return subprocess.run([EXE, *args], env=env, cwd=cwd, capture_output=True, text=True, timeout=600, **kw)


def test_daemon_runs_commands_like_the_cli(daemon_env, tmp_path):
    env = daemon_env
    assert "not running" in _run(["daemon", "status"], env, tmp_path).stdout
    r = _run(["daemon", "start"], env, tmp_path)
    assert r.returncode == 0 and "ready in" in r.stdout, r.stderr
    assert "running" in _run(["daemon", "status"], env, tmp_path).stdout
    assert oct((tmp_path / "d").stat().st_mode & 0o777) == "0o700"

    args = ["sample", "--seed", "3", "--count", "2", "--out", "people.ply", "--params-out", "people.json"]
    (tmp_path / "warm").mkdir()
    (tmp_path / "cold").mkdir()
    warm = _run(args, env, tmp_path / "warm")
    cold = _run(args, dict(env, HUMANFIELD_DAEMON="0"), tmp_path / "cold")
    assert warm.returncode == cold.returncode == 0, (warm.stderr, cold.stderr)
    assert "the daemon ran the command" in warm.stderr and "the daemon ran" not in cold.stderr
    assert warm.stdout == cold.stdout
    files = sorted(p.name for p in (tmp_path / "cold").iterdir())
    assert files and sorted(p.name for p in (tmp_path / "warm").iterdir()) == files  # relative paths: the caller's folder
    for name in files:
        assert (tmp_path / "warm" / name).read_bytes() == (tmp_path / "cold" / name).read_bytes(), name

    # Bad input: the same exit status and one-line error either way.
    bad = ["reconstruct", "missing.png", "--out", "x"]
    w, c = _run(bad, env, tmp_path), _run(bad, dict(env, HUMANFIELD_DAEMON="0"), tmp_path)
    assert w.returncode == c.returncode == 2
    strip = lambda s: [ln for ln in s.splitlines() if "the daemon ran" not in ln]  # noqa: E731
    assert strip(w.stderr) == strip(c.stderr) and len(strip(c.stderr)) == 1 and "error:" in c.stderr

    # Not forwarded: --help and commands outside the list run here.
    assert "the daemon ran" not in _run(["reconstruct", "--help"], env, tmp_path).stderr

    # A caller from other source files is refused and the daemon stops; the command then runs here.
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.connect(str(tmp_path / "d" / "sock"))
    request = {"job": "sample", "inputs": [], "out": "a.ply", "options": {}}
    s.sendall((json.dumps({"request": request, "cwd": str(tmp_path), "env": {}, "fingerprint": "other"}) + "\n").encode())
    assert json.loads(s.makefile().readline()) == {"stale": True}
    s.close()
    for _ in range(100):
        if not (tmp_path / "d" / "sock").exists():
            break
        import time

        time.sleep(0.1)
    assert not (tmp_path / "d" / "sock").exists() and not (tmp_path / "a.ply").exists()
    r = _run(args, env, tmp_path / "warm")
    assert r.returncode == 0 and "the daemon ran" not in r.stderr
    assert "not running" in _run(["daemon", "status"], env, tmp_path).stdout
