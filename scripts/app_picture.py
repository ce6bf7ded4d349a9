"""docs/images/app_photo.png and app_scan.png: the web app in headless Chromium.

    .venv/bin/python scripts/app_picture.py [SCAN.ply]

Starts ``humanfield serve`` on a free port, uploads examples/ryota.png and waits for the fit,
then (with SCAN.ply, e.g. a reconstruct's dressed.ply) uploads it as a scan; a screenshot of
each. Needs Chromium (apt-get install chromium) and playwright (the test extras).
"""

from __future__ import annotations

import pathlib
import socket
import subprocess
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
ARGS = ["--no-sandbox", "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run",
        "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"]  # fmt: skip


def wait(page, words: str, timeout: float = 300.0) -> None:
    t0 = time.time()
    while words not in page.locator("body").inner_text():
        if time.time() - t0 > timeout:
            raise SystemExit(f"no {words!r} after {timeout} s")
        time.sleep(0.5)


def main() -> None:
    from playwright.sync_api import sync_playwright

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "-m", "humanfield.cli.main", "serve", "--port", str(port)], stdout=subprocess.PIPE, text=True)
    try:
        for line in proc.stdout:
            if "open http://" in line:
                break
        out = ROOT / "docs" / "images"
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path="/usr/bin/chromium", headless=True, args=ARGS)
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(f"http://127.0.0.1:{port}")
            wait(page, "Waiting for a file", 60)
            page.locator("input[type=file]").set_input_files(str(ROOT / "examples" / "ryota.png"))
            wait(page, "done in")
            time.sleep(3)
            page.screenshot(path=str(out / "app_photo.png"))
            print(f"wrote {out / 'app_photo.png'}")
            if len(sys.argv) > 1:
                page.locator("input[type=file]").set_input_files(sys.argv[1])
                wait(page, "fit-scan")
                wait(page, "done in", 600)
                time.sleep(3)
                page.screenshot(path=str(out / "app_scan.png"))
                print(f"wrote {out / 'app_scan.png'}")
            browser.close()
    finally:
        proc.terminate()


if __name__ == "__main__":
    main()
