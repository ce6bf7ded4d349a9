"""The web app's timings, in headless Chromium (as a person would see them).

    .venv/bin/python benchmarks/app.py [--repeats 3] [--out benchmarks/results/app_DATE.json]

Per repeat, a fresh `humanfield serve`:
- **start:** from launching the process to its "open http://" line;
- **photo:** from uploading examples/ryota.png to the status "done" (fit, files, 3D view);
- **slider:** from moving the weight slider to the new body on the canvas;
- **clip frame:** from moving the clip-frame slider to the reposed body on the canvas
  (the first move parses and retargets the clip);
- **play:** from pressing *Play on the person* to "Playing" (animate, then the animated file
  sent to the browser);
- **browser fps:** frames the page draws per second with the person shown (headless Chromium
  renders WebGL in software, SwiftShader, on this machine's CPU; a browser on a GPU does not).

Once, in this process: **rebuild**, the server's own work for one slider move (the dressed
surface carried to the new shape and both rigged files written), on a fresh reconstruct of
the photo; the rest of the slider time is the browser's.

Needs Chromium (apt-get install chromium) and playwright (the test extras).
"""

from __future__ import annotations

import argparse
import datetime
import io
import json
import pathlib
import platform
import socket
import statistics
import subprocess
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
ARGS = ["--no-sandbox", "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run",
        "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"]  # fmt: skip


def _text(page) -> str:
    return page.locator("body").inner_text()


def _until(cond, timeout: float, what: str) -> float:
    t0 = time.perf_counter()
    while not cond():
        if time.perf_counter() - t0 > timeout:
            raise SystemExit(f"benchmark: no {what} after {timeout} s")
        time.sleep(0.1)
    return time.perf_counter() - t0


def _shot(page) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(page.screenshot())).convert("RGB")).astype(int)


def _slider_time(page, index: int, key: str, timeout: float = 120.0) -> float:
    before = _shot(page)
    s = page.get_by_role("slider").nth(index)
    s.focus()
    t0 = time.perf_counter()
    s.press(key)
    _until(lambda: (np.abs(_shot(page) - before).max(2)[:, :900] > 40).mean() > 0.002, timeout, "change on the canvas")
    return time.perf_counter() - t0


def run_once() -> dict:
    from playwright.sync_api import sync_playwright

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "humanfield.cli.main", "serve", "--port", str(port)], stdout=subprocess.PIPE, text=True)
    try:
        for line in proc.stdout:
            if "open http://" in line:
                break
        out = {"start_s": time.perf_counter() - t0}
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path="/usr/bin/chromium", headless=True, args=ARGS)
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(f"http://127.0.0.1:{port}")
            _until(lambda: "Waiting for a file" in _text(page), 60, "page")
            t = time.perf_counter()
            page.locator("input[type=file]").set_input_files(str(ROOT / "examples" / "ryota.png"))
            _until(lambda: "done in" in _text(page), 600, "fit")
            out["photo_s"] = time.perf_counter() - t
            time.sleep(2.0)
            out["slider_s"] = _slider_time(page, 3, "End")  # weight
            time.sleep(2.0)
            out["clip_frame_s"] = _slider_time(page, 7, "End")
            t = time.perf_counter()
            page.get_by_role("button", name="Play on the person").click()
            _until(lambda: "Playing" in _text(page), 600, "animation")
            out["play_s"] = time.perf_counter() - t
            page.get_by_role("button", name="Stop").click()
            time.sleep(2.0)
            out["browser_fps"] = page.evaluate("""() => new Promise(r => { let n = 0; const t0 = performance.now();
                function f() { n++; if (performance.now() - t0 < 3000) requestAnimationFrame(f); else r(n / 3); } requestAnimationFrame(f); })""")
            browser.close()
        return out
    finally:
        proc.terminate()


def rebuild_seconds(repeats: int = 5) -> float:
    """Median seconds of the server's work for one shape-slider move (see the module doc)."""
    import tempfile

    from humanfield.app import scene
    from humanfield.body import load_body_model
    from humanfield.jobs import reconstruct

    with tempfile.TemporaryDirectory() as d:
        reconstruct(ROOT / "examples" / "ryota.png").write(f"{d}/r")
        model = load_body_model()
        res = scene.load_result(f"{d}/r", "photo")
        times = []
        for k in range(repeats + 1):
            t = time.perf_counter()
            p = scene.with_shape(res.params, list(model.shape_names), {"weight": 0.5 + 0.1 * k})
            dressed = scene.follow_shape(res.dressed, model, res.params, p)
            scene.rigged_glb(f"{d}/b.glb", model, p)
            scene.rigged_glb(f"{d}/d.glb", model, p, dressed=dressed, body=False)
            times.append(time.perf_counter() - t)
        return statistics.median(times[1:])  # the first pays warm-up


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / f"app_{datetime.date.today()}.json"))
    args = ap.parse_args()
    runs = []
    for k in range(args.repeats):
        runs.append(run_once())
        print(f"run {k + 1}: " + ", ".join(f"{n} {v:.1f} s" if n.endswith("_s") else f"{n} {v:.1f}" for n, v in runs[-1].items()), flush=True)
    med = {n: statistics.median(r[n] for r in runs) for n in runs[0]}
    print("median: " + ", ".join(f"{n} {v:.1f} s" if n.endswith("_s") else f"{n} {v:.1f}" for n, v in med.items()))
    med["rebuild_s"] = rebuild_seconds()
    print(f"server rebuild for one slider move: {med['rebuild_s']:.2f} s")
    rec = {"date": str(datetime.date.today()), "machine": f"{platform.machine()}, {__import__('os').cpu_count()} cores", "runs": runs, "median": med,
           "command": "benchmarks/app.py --repeats " + str(args.repeats)}  # fmt: skip
    pathlib.Path(args.out).write_text(json.dumps(rec, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
