"""What a user sees: stage lines, and no native-library noise unless --verbose."""

from __future__ import annotations

import io
import os
import pathlib
import subprocess
import sys
import threading

from humanfield.console import _PlainStages, native_quiet, stage_reporter

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_native_quiet_drops_fd2_writes_inside_only_and_nests_across_threads(capfd, monkeypatch):
    """C code writes to file descriptor 2, not sys.stderr: os.write(2, ...) stands in for it."""
    monkeypatch.delenv("HUMANFIELD_VERBOSE", raising=False)
    os.write(2, b"before\n")
    barrier = threading.Barrier(2)

    def inner():
        with native_quiet():
            barrier.wait()
            os.write(2, b"thread-inside\n")
            barrier.wait()

    with native_quiet():
        t = threading.Thread(target=inner)
        t.start()
        barrier.wait()
        os.write(2, b"inside\n")
        barrier.wait()
        t.join()
        os.write(2, b"still-inside\n")  # the thread's exit must not restore fd 2 early
    os.write(2, b"after\n")
    assert capfd.readouterr().err == "before\nafter\n"
    monkeypatch.setenv("HUMANFIELD_VERBOSE", "1")
    with native_quiet():
        os.write(2, b"shown\n")
    assert capfd.readouterr().err == "shown\n"


def test_plain_stages_print_one_line_per_finished_stage_in_order():
    out = io.StringIO()
    with stage_reporter(out, interactive=False) as progress:
        progress("load", 0.0)
        progress("load", 1.0)
        progress("load", 1.0)  # repeated completion: still one line
        for i in range(5):
            progress("fit", i / 4)
        progress("octree", 0.3)  # never reaches 1: closed when the block ends
    lines = out.getvalue().splitlines()
    assert [ln.split()[0] for ln in lines] == ["load", "fit", "octree"]
    assert all(ln.rstrip().endswith(" s") for ln in lines)
    p = _PlainStages(io.StringIO())
    p("a", 0.5)
    p("b", 0.5)  # a new stage closes the previous one
    assert p.stream.getvalue().split()[0] == "a"


def test_warp_and_mediapipe_are_silent_unless_verbose():
    """warp's C++ init and a real mediapipe detection on the example photo, in a fresh process:
    nothing on stderr by default; their own lines with HUMANFIELD_VERBOSE=1 (so the quiet run
    is quiet because of native_quiet, not because nothing was said)."""
    code = (
        "import numpy as np\n"
        "from PIL import Image\n"
        "from humanfield.fields._warp import warp\n"
        "warp()\n"
        "from humanfield.observe.photo import MediapipeDetector\n"
        f"rgb = np.asarray(Image.open({str(ROOT / 'examples' / 'ryota.png')!r}).convert('RGB').resize((256, 384)))\n"
        "assert MediapipeDetector(flip=False).detect(rgb) is not None\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("HUMANFIELD_VERBOSE", "GLOG_minloglevel", "TF_CPP_MIN_LOG_LEVEL")}
    quiet = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert quiet.returncode == 0, quiet.stderr
    assert quiet.stderr == ""
    loud = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env={**env, "HUMANFIELD_VERBOSE": "1"}, timeout=300)
    assert loud.returncode == 0, loud.stderr
    assert loud.stderr.strip() != ""
