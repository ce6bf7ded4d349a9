"""The web app (``humanfield serve``): its upload checks, job queue and view geometry against
independent references, then end to end in a real browser (Debian's Chromium, driven by
playwright): upload the example photo, see the body where the photo's camera puts it,
download the files and read them back, refuse bad uploads, reshape, play a clip."""

from __future__ import annotations

import io
import json
import math
import os
import pathlib
import shutil
import socket
import subprocess
import sys
import threading
import time
import zipfile

import numpy as np
import pytest
import torch

from humanfield.app import jobs, scene, uploads

ROOT = pathlib.Path(__file__).resolve().parents[1]
PHOTO = ROOT / "examples" / "ryota.png"
C = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # body world -> glTF axes


def _png(w: int = 8, h: int = 8) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (w, h), (10, 20, 30)).save(buf, "PNG")
    return buf.getvalue()


# ---- uploads ------------------------------------------------------------------------------
def test_upload_checks_refuse_with_one_sentence_and_classify_by_content(tmp_path):
    import trimesh

    lim = uploads.Limits(max_bytes=2**20, max_pixels=10_000)
    assert uploads.classify("me.PNG", _png(), lim) == ("photo", ".png")
    cases = {  # name, bytes -> words the refusal must contain
        ("empty.png", b""): "is empty",
        ("big.png", b"\0" * (2**20 + 1)): "the limit is 1 MB",
        ("broken.jpg", b"this is not a jpeg"): "cannot be read as an image",
        ("huge.png", _png(200, 100)): "the limit is 0.01 megapixels",
        ("notes.docx", b"PK\3\4"): "the app takes photos",
        ("noext", b"abc"): "files without a suffix",
        ("walk.bvh", b"MOTION\nFrames: 1"): "not a BVH file",
    }
    for (name, data), words in cases.items():
        with pytest.raises(uploads.UploadError, match=words):
            uploads.classify(name, data, lim)
    # A mesh format with triangles is a scan, without them a cloud; ``want`` overrides.
    box = trimesh.creation.box()
    tri = trimesh.exchange.ply.export_ply(box)
    pts = trimesh.exchange.ply.export_ply(trimesh.PointCloud(np.random.default_rng(0).random((300, 3))))
    assert uploads.classify("scan.ply", tri, lim) == ("scan", ".ply")
    assert uploads.classify("cloud.ply", pts, lim) == ("points", ".ply")
    assert uploads.classify("scan.ply", tri, lim, want="points") == ("points", ".ply")
    assert uploads.classify("c.xyz", b"0 0 0\n1 1 1\n", lim) == ("points", ".xyz")
    with pytest.raises(uploads.UploadError, match="a scan is one of"):
        uploads.classify("c.xyz", b"0 0 0\n", lim, want="scan")
    assert uploads.classify("w.bvh", b"  HIERARCHY\nROOT Hips", lim) == ("motion", ".bvh")
    fbx = (pathlib.Path(__file__).parent / "data" / "mocap" / "walk_blender.fbx").read_bytes()[:4096]
    assert uploads.classify("walk.FBX", fbx, lim) == ("motion", ".fbx")
    with pytest.raises(uploads.UploadError, match="not an FBX file"):
        uploads.classify("walk.fbx", b"HIERARCHY\n", lim)


def test_uploads_land_under_the_session_folder_whatever_the_name(tmp_path):
    for name in ("../../etc/passwd.png", "/abs/x.png", "..\\..\\win.png", "a\nb\x00c.png", "x" * 300 + ".png"):
        shown = uploads.safe_display_name(name)
        assert "/" not in shown and "\\" not in shown and len(shown) <= 80 and shown.isprintable()
        kind, suffix = uploads.classify(name, _png(), uploads.Limits())
        p = uploads.save_upload(tmp_path / "s", kind, suffix, b"data")
        assert p.resolve().parent.parent == (tmp_path / "s").resolve() and p.name == "input.png"
    assert sorted(q.relative_to(tmp_path).as_posix() for q in tmp_path.rglob("*") if q.is_file()) == ["s/photo/input.png"]


# ---- the job queue ------------------------------------------------------------------------
def test_job_queue_runs_in_order_one_at_a_time_per_session():
    q = jobs.JobQueue(workers=2, max_per_session=3)
    log, lock = [], threading.Lock()
    running: dict[str, int] = {}
    overlap = []

    def work(session, k):
        def run(progress):
            with lock:
                running[session] = running.get(session, 0) + 1
                overlap.append(running[session])
                log.append(("start", session, k))
            progress("step", 0.5)
            time.sleep(0.05)
            with lock:
                running[session] -= 1
                log.append(("end", session, k))
            if k == 2:
                raise jobs.JobError("bad input")
            if k == 3:
                raise RuntimeError("a bug")
            return k

        return run

    seen = []
    done = threading.Event()
    finished = []

    def on_done(job):
        finished.append(job)
        if len(finished) == 5:
            done.set()

    submitted = [q.submit(jobs.Job("a", f"a{k}", work("a", k), on_progress=lambda s, f: seen.append((s, f)), on_done=on_done)) for k in range(3)]
    submitted += [q.submit(jobs.Job("b", f"b{k}", work("b", k + 3), on_done=on_done)) for k in range(2)]
    with pytest.raises(jobs.JobError, match="already has 3 jobs"):
        q.submit(jobs.Job("a", "a3", work("a", 9)))
    assert done.wait(10)
    q.close()
    assert max(overlap) == 1  # never two jobs of one session at once...
    starts = [(s, k) for e, s, k in log if e == "start"]
    assert [k for s, k in starts if s == "a"] == [0, 1, 2]  # ...in the order submitted
    by = {j.label: j for j in submitted}
    assert by["a0"].state == "done" and by["a0"].result == 0 and by["a1"].result == 1
    assert by["a2"].state == "failed" and by["a2"].error == "bad input"
    assert by["b0"].state == "failed" and "internal error (RuntimeError: a bug)" in by["b0"].error
    assert by["b1"].state == "done" and by["b1"].result == 4
    assert ("step", 0.5) in seen


def test_job_queue_position_and_cancel():
    gate = threading.Event()
    q = jobs.JobQueue(workers=1)
    first = q.submit(jobs.Job("a", "first", lambda p: gate.wait(5)))
    time.sleep(0.1)
    second = q.submit(jobs.Job("b", "second", lambda p: 2))
    third = q.submit(jobs.Job("c", "third", lambda p: 3))
    assert first.state == "running" and q.position(first) == 0 and q.position(second) == 1 and q.position(third) == 2
    assert q.busy("c") and q.cancel_session("c") == 1 and third.state == "cancelled" and not q.busy("c")
    gate.set()
    t0 = time.time()
    while second.state != "done" and time.time() - t0 < 5:
        time.sleep(0.02)
    assert second.result == 2
    q.close()


# ---- view geometry ------------------------------------------------------------------------
def test_photo_view_projects_like_the_photos_camera(body_model):
    """The viewer's camera built from a report's K, R, t puts every body vertex on the pixel
    the photo's own pinhole model gives (same canvas size)."""
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("xyz", [-95.0, 3.0, 8.0], degrees=True).as_matrix()
    t = np.array([0.1, 0.7, 3.2])
    K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])  # centred, as reconstruct's
    cam = {"K": K.tolist(), "R": R.tolist(), "t": t.tolist(), "width": 640, "height": 480}
    v = body_model(body_model.neutral_params()).vertices[0].double().numpy()
    pix = (K @ (R @ v.T + t[:, None])).T
    ref = pix[:, :2] / pix[:, 2:]
    # OpenCV's pixel centres are at integers; three.js's canvas has them at +0.5.
    got = scene.project(v, scene.photo_view(cam), 640, 480) - 0.5
    assert np.abs(got - ref).max() < 1e-6


def test_front_view_frames_the_points_and_faces_them():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(500, 3)) * [0.2, 0.1, 0.5] + [1.0, 2.0, 0.9]
    view = scene.front_view(pts, facing=np.array([1.0, 0.0, 0.3]), fov=math.radians(40))
    p = scene.project(pts, view, 600, 600)
    assert np.isfinite(p).all() and p.min() > 0 and p.max() < 600  # all in the picture
    assert view.position[0] > pts[:, 0].max() and abs(view.position[2] - 0.5 * (pts[:, 2].min() + pts[:, 2].max())) < 1e-9
    assert np.allclose(scene.body_facing(np.zeros(3)), [0.0, -1.0, 0.0])
    assert np.allclose(scene.body_facing(np.array([0.0, 0.0, math.pi / 2])), [1.0, 0.0, 0.0], atol=1e-12)


def test_glb_to_world_turn_undoes_the_gltf_axes():
    from scipy.spatial.transform import Rotation

    from humanfield.io.gltf import C as C4

    w, x, y, z = scene.GLB_TO_WORLD_WXYZ
    R = Rotation.from_quat([x, y, z, w]).as_matrix()
    assert np.allclose(R @ C4[:3, :3], np.eye(3), atol=1e-12)


def test_reposed_and_reshaped_rigged_body_matches_the_model(body_model, tmp_path):
    """What the app shows after a slider or pose change: the rigged file posed from its own
    data is the body model at that shape and pose; the dressed surface follows the body."""
    from test_gltf import Glb

    from humanfield.body import BodyParams
    from humanfield.geometry.mesh import Mesh

    g = torch.Generator().manual_seed(3)
    fitted = BodyParams(0.3 * torch.randn(1, 3, generator=g), 0.2 * torch.randn(1, 103, 3, generator=g), torch.tensor([[0.0, 0.0, 0.9]]),
                        torch.rand(1, 6, generator=g), "anny")  # fmt: skip
    names = list(body_model.shape_names)
    new = scene.with_shape(fitted, names, {"weight": 1.0, "height": 0.1, "age": 7.0})
    assert new.shape[0, names.index("age")] == 1.0 and new.shape[0, names.index("gender")] == fitted.shape[0, names.index("gender")]
    rest = scene.rest_pose(new)
    scene.rigged_glb(tmp_path / "b.glb", body_model, new, pose=rest, semantic_colors=False)
    glb = Glb(tmp_path / "b.glb")
    ref = body_model(rest.to(dtype=torch.float64)).vertices[0].numpy() @ C.T
    lim = body_model.skinning(rest).skin(influences=4).numpy() @ C.T  # the file keeps 4 weights
    assert np.linalg.norm(glb.skinned() - lim, axis=1).max() < 1e-4
    assert np.linalg.norm(glb.skinned() - ref, axis=1).max() < 0.03
    assert glb.g.meshes[0].primitives[0].attributes.COLOR_0 is None
    # The body itself, carried to the new shape, is the new body; a surface 1 cm outside the
    # fitted body stays about 1 cm outside the new one (the offsets are translated, not turned).
    from scipy.spatial import cKDTree

    from humanfield.io.gltf import vertex_normals

    vf = body_model(fitted).vertices[0].double().numpy()
    vn = body_model(new).vertices[0].double().numpy()
    on = scene.follow_shape(Mesh(torch.as_tensor(vf).float(), body_model.faces), body_model, fitted, new)
    assert np.abs(on.vertices.double().numpy() - vn).max() < 1e-5
    dressed = Mesh(torch.as_tensor(vf + 0.01 * vertex_normals(vf, body_model.faces.numpy())).float(), body_model.faces)
    moved = scene.follow_shape(dressed, body_model, fitted, new)
    gap = cKDTree(vn).query(moved.vertices.double().numpy())[0]
    assert np.quantile(gap, 0.99) < 0.015 and np.median(np.abs(gap - 0.01)) < 0.002
    assert scene.follow_shape(dressed, body_model, fitted, fitted).vertices.sub(dressed.vertices).abs().max() < 1e-6


# ---- end to end, in Chromium --------------------------------------------------------------
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
BROWSER_ARGS = ["--no-sandbox", "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run",
                "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"]  # fmt: skip


def _browser_or_skip():
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        if os.environ.get("CI"):
            pytest.fail("playwright is not installed (scripts/install.sh installs the test extras)")
        pytest.skip("playwright is not installed")
    if CHROMIUM is None:
        if os.environ.get("CI"):
            pytest.fail("no chromium (scripts/install.sh installs Debian's package as root)")
        pytest.skip("no chromium on this machine (apt-get install chromium)")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def server(tmp_path_factory, body_model):
    _browser_or_skip()
    base = tmp_path_factory.mktemp("serve")
    (base / "tmp").mkdir()
    (base / "cwd").mkdir()
    port = _free_port()
    env = dict(os.environ, TMPDIR=str(base / "tmp"), PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "humanfield.cli.main", "serve", "--port", str(port), "--max-upload-mb", "3"],
                            cwd=base / "cwd", env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)  # fmt: skip
    lines: list[str] = []
    threading.Thread(target=lambda: [lines.append(ln) for ln in proc.stdout], daemon=True).start()
    t0 = time.time()
    while not any("open http://" in ln for ln in lines):
        if proc.poll() is not None or time.time() - t0 > 180:
            proc.kill()
            pytest.fail("humanfield serve did not start:\n" + "".join(lines))
        time.sleep(0.2)
    yield {"url": f"http://127.0.0.1:{port}", "base": base, "lines": lines, "proc": proc}
    proc.terminate()
    try:
        proc.wait(20)
    except subprocess.TimeoutExpired:
        proc.kill()


def _status(page) -> str:
    return page.locator("body").inner_text()


def _wait_text(page, words: str, timeout: float, fail_on: str | None = "Refused") -> str:
    t0 = time.time()
    while time.time() - t0 < timeout:
        text = _status(page)
        if words in text:
            return text
        if fail_on and fail_on in text:
            raise AssertionError(f"the app says: {[ln for ln in text.splitlines() if fail_on in ln or 'error' in ln]}")
        time.sleep(0.5)
    raise AssertionError(f"no {words!r} after {timeout} s; the page shows:\n{_status(page)[:2000]}")


def _shot(page) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(page.screenshot())).convert("RGB")).astype(int)


def _upload(page, path_or_payload) -> None:
    page.locator("input[type=file]").set_input_files(path_or_payload)


def _download(page, button: str, dest: pathlib.Path) -> pathlib.Path:
    with page.expect_download(timeout=60000) as dl:
        page.get_by_role("button", name=button, exact=True).click()
    dl.value.save_as(dest)
    return dest


def test_web_app_end_to_end_in_chromium(server, body_model, tmp_path):
    from playwright.sync_api import sync_playwright

    from test_gltf import Glb

    W, H = 1280, 800
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=BROWSER_ARGS)
        page = browser.new_page(viewport={"width": W, "height": H}, accept_downloads=True)
        page.goto(server["url"])
        _wait_text(page, "Waiting for a file", 60)
        assert page.evaluate("() => !!document.createElement('canvas').getContext('webgl2')"), "no WebGL in this Chromium"
        time.sleep(2.0)
        before = _shot(page)

        # A second tab (its own session) sends a photo with nobody in it right after the example
        # photo: it waits its turn behind the first, then gets the command's one-line refusal.
        # Both tabs are open before either upload, so the second job is queued while the first
        # runs (reconstruct takes seconds; opening a tab on a loaded machine can take as long).
        other = browser.new_page(viewport={"width": 900, "height": 700})
        other.goto(server["url"])
        _wait_text(other, "Waiting for a file", 60)
        from PIL import Image

        noise = io.BytesIO()
        Image.fromarray(np.random.default_rng(0).integers(0, 256, (384, 256, 3), dtype=np.uint8)).save(noise, "PNG")

        # The example photo: progress, then the body in the 3D view.
        _upload(page, str(PHOTO))
        _wait_text(page, "reconstruct ryota.png", 30)
        other.locator("input[type=file]").set_input_files({"name": "noise.png", "mimeType": "image/png", "buffer": noise.getvalue()})
        _wait_text(other, "queued, 1 job ahead", 30)
        text = _wait_text(page, "done in", 300, fail_on="Refused: reconstruct")
        assert "Mask IoU with the detector" in text
        refusal = _wait_text(other, "Refused: reconstruct noise.png", 120, fail_on=None)
        assert "Traceback" not in refusal
        line = next(ln for ln in refusal.splitlines() if "Refused: reconstruct noise.png" in ln)
        assert line.startswith("Refused: reconstruct noise.png: no person found") and "/" not in line, line
        other.close()
        time.sleep(3.0)  # the view's last frames
        after = _shot(page)

        # Every file: the zip holds the result folder; "Download" gives body.glb.
        z = zipfile.ZipFile(_download(page, "Download all (.zip)", tmp_path / "all.zip"))
        names = {pathlib.PurePath(n).name for n in z.namelist()}
        assert {"body.glb", "dressed.glb", "body.ply", "params.json", "report.json", "views.png", "semantic_volume.npz"} <= names
        body_path = _download(page, "Download", tmp_path / "body.glb")
        assert body_path.read_bytes() == z.read("result/body.glb")
        glb = Glb(body_path)
        posed = glb.skinned() @ C  # the file's own skinning, back to the body world (Z up)
        assert posed.shape == (body_model.rest_vertices.shape[-2], 3)
        report = json.loads(z.read("result/report.json"))
        from humanfield.body import BodyParams

        (tmp_path / "params.json").write_bytes(z.read("result/params.json"))
        ref = body_model(BodyParams.load_json(tmp_path / "params.json")).vertices[0].double().numpy()
        assert np.linalg.norm(posed - ref, axis=1).max() < 0.03  # 4 weights per vertex in the file

        # The canvas shows the body where the photo's camera puts it.
        canvas = page.evaluate("() => { const r = document.querySelector('canvas').getBoundingClientRect(); return [r.x, r.y, r.width, r.height]; }")
        cx, cy, cw, ch = canvas
        uv = scene.project(posed, scene.photo_view(report["camera"]), int(cw), int(ch)) + [cx, cy]
        x0, y0 = np.floor(uv.min(0)).astype(int)
        x1, y1 = np.ceil(uv.max(0)).astype(int)
        assert 0 <= x0 < x1 <= 900 and 0 <= y0 < y1 <= H, f"the body's box {x0, y0, x1, y1} is not in the free part of the canvas"
        changed = np.abs(after - before).max(2) > 40
        inside = changed[y0:y1, x0:x1].mean()
        mx, my = int(0.15 * (x1 - x0)) + 4, int(0.1 * (y1 - y0)) + 4
        ring = np.zeros_like(changed)
        ring[max(0, y0 - 3 * my) : y1 + 3 * my, max(0, x0 - 3 * mx) : x1 + 3 * mx] = True
        ring[max(0, y0 - my) : y1 + my, max(0, x0 - mx) : x1 + mx] = False
        ring[:, 900:] = False  # the GUI panel
        outside = changed[ring].mean()
        assert inside > 0.3, f"only {inside:.0%} of the body's box changed"
        assert outside < 0.03, f"{outside:.1%} of the ring around the body's box changed"

        # Bad uploads: one sentence each, and the view keeps the result.
        page.locator("input[type=file]").set_input_files({"name": "broken.png", "mimeType": "image/png", "buffer": b"not a png at all"})
        _wait_text(page, "cannot be read as an image", 30, fail_on=None)
        page.locator("input[type=file]").set_input_files({"name": "huge.png", "mimeType": "image/png", "buffer": os.urandom(4 * 2**20)})
        _wait_text(page, "the limit is 3 MB", 30, fail_on=None)
        page.locator("input[type=file]").set_input_files({"name": "notes.docx", "mimeType": "application/octet-stream", "buffer": b"PK\3\4"})
        _wait_text(page, "the app takes photos", 30, fail_on=None)

        # Reshape: the weight slider's ends give a wider and a narrower person.
        def area_after(key: str) -> float:
            ref_shot = _shot(page)
            slider = page.get_by_role("slider").nth(list(body_model.shape_names).index("weight"))
            slider.focus()
            slider.press(key)
            t0 = time.time()
            while time.time() - t0 < 60:
                time.sleep(1.0)
                now = _shot(page)
                if (np.abs(now - ref_shot).max(2)[:, :900] > 40).mean() > 0.002:
                    time.sleep(2.0)
                    now = _shot(page)
                    break
            return float((np.abs(now - before).max(2) > 40)[y0:y1, x0:x1].mean())

        heavy = area_after("End")
        light = area_after("Home")
        assert heavy > 1.1 * light, f"weight 1 covers {heavy:.0%} of the box, weight 0 {light:.0%}"

        # Repose: the 'Clip frame' slider puts the person in a pose from the chosen clip.
        still = _shot(page)
        frame = page.get_by_role("slider").nth(len(body_model.shape_names) + 1)
        frame.focus()
        frame.press("End")
        t0 = time.time()
        while (np.abs(_shot(page) - still).max(2)[:, :900] > 40).mean() < 0.005:
            assert time.time() - t0 < 90, "the clip-frame pose never showed"
            time.sleep(1.0)
        assert "could not show" not in _status(page)

        # A shipped motion clip, played on the person; the animated file is downloadable.
        page.get_by_role("button", name="Play on the person").click()
        _wait_text(page, "Playing", 180, fail_on="Refused: animate")
        z2 = zipfile.ZipFile(_download(page, "Download all (.zip)", tmp_path / "all2.zip"))
        anim = tmp_path / "anim.glb"
        anim.write_bytes(z2.read("result/anim.glb"))
        ga = Glb(anim)
        assert len(ga.g.animations) == 1 and ga.accessor(ga.g.animations[0].samplers[0].input).shape[0] > 5

        # Uploads and results lived in the session's folder only, which goes with the tab.
        tmp = server["base"] / "tmp"
        time.sleep(1.0)  # the second tab's folder goes with it
        sessions = list(tmp.glob("humanfield-session-*"))
        assert len(sessions) == 1
        inputs = [q for q in tmp.rglob("input*") if q.is_file()]
        assert inputs and all(sessions[0] in q.parents for q in inputs)
        assert not list(tmp.rglob("ryota.png")) and not list((server["base"] / "cwd").iterdir())
        page.close()
        t0 = time.time()
        while sessions[0].exists() and time.time() - t0 < 20:
            time.sleep(0.5)
        assert not sessions[0].exists(), "the session folder outlived its tab"
        browser.close()
    assert not any("Traceback" in ln for ln in server["lines"]), "".join(server["lines"])


def test_oversize_upload_is_refused_before_its_bytes_arrive(body_model, monkeypatch):
    """On the size the browser declares: the file is never assembled (nothing reaches the
    upload checks) and nothing stays buffered."""
    _browser_or_skip()
    from playwright.sync_api import sync_playwright

    from humanfield.app import server as app_server

    calls = []
    real = app_server.classify
    monkeypatch.setattr(app_server, "classify", lambda name, data, *a, **k: (calls.append(name), real(name, data, *a, **k))[1])
    app = app_server.App(app_server.AppConfig(port=_free_port(), limits=uploads.Limits(max_bytes=2**20)))
    try:
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=BROWSER_ARGS)
            page = browser.new_page()
            page.goto(f"http://127.0.0.1:{app.port}")
            _wait_text(page, "Waiting for a file", 60)
            page.locator("input[type=file]").set_input_files({"name": "big.png", "mimeType": "image/png", "buffer": os.urandom(12 * 2**20)})
            _wait_text(page, "big.png is 12.0 MB; the limit is 1 MB", 30, fail_on=None)
            time.sleep(3.0)  # the rest of the parts arrive and are dropped
            (session,) = app.sessions.values()
            assert calls == [] and session.client.gui._current_file_upload_states == {}
            page.locator("input[type=file]").set_input_files({"name": "small.png", "mimeType": "image/png", "buffer": b"tiny"})
            _wait_text(page, "small.png cannot be read as an image", 30, fail_on=None)
            assert calls == ["small.png"]
            browser.close()
    finally:
        app.stop()


def test_input_overlay_and_static_glb_land_in_the_body_world(tmp_path):
    """The scan or cloud drawn over a result goes through the report's ``to_body`` (file frame
    and units to the body world); a static mesh's GLB, turned by GLB_TO_WORLD_WXYZ, is back
    in the body world."""
    import trimesh
    from scipy.spatial.transform import Rotation

    from humanfield.geometry.mesh import Mesh
    from humanfield.geometry.transform import Similarity

    rng = np.random.default_rng(1)
    box = trimesh.creation.box(extents=(400.0, 300.0, 1700.0))  # millimetres
    box.export(tmp_path / "scan.ply")
    pts = rng.random((500, 3)) * [400.0, 300.0, 1700.0]
    np.savetxt(tmp_path / "cloud.xyz", pts)
    R = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    to_body = Similarity.from_dict({"scale": 0.001, "R": R.tolist(), "t": [0.1, -0.2, 0.9]})
    v, f = scene.input_overlay(tmp_path / "scan.ply", "scan", to_body)
    assert f is not None and len(f) == 12
    assert np.allclose(v, 0.001 * np.asarray(box.vertices) @ R.T + [0.1, -0.2, 0.9], atol=1e-6)
    v, f = scene.input_overlay(tmp_path / "cloud.xyz", "points", to_body)
    assert f is None and np.allclose(v, 0.001 * pts @ R.T + [0.1, -0.2, 0.9], atol=1e-6)

    mesh = Mesh(torch.as_tensor(rng.random((50, 3))).float(), torch.as_tensor(rng.integers(0, 50, (30, 3))), colors=torch.rand(50, 3))
    back = trimesh.load(io.BytesIO(scene.mesh_glb(mesh)), file_type="glb", force="mesh", process=False)
    w, x, y, z = scene.GLB_TO_WORLD_WXYZ
    world = np.asarray(back.vertices) @ Rotation.from_quat([x, y, z, w]).as_matrix().T
    assert np.allclose(world, mesh.vertices.numpy(), atol=1e-6)
    assert np.asarray(back.visual.vertex_colors).shape == (50, 4)


def test_serve_refuses_bad_options_in_one_line(capsys):
    from humanfield.cli.main import main

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        cases = {("--port", "70000"): "is not a port", ("--port", str(port)): "choose another --port",
                 ("--max-upload-mb", "0"): "must be positive", ("--workers", "0"): "at least 1"}  # fmt: skip
        for argv, words in cases.items():
            assert main(["serve", *argv]) == 2
            err = capsys.readouterr().err.strip().splitlines()
            assert len(err) == 1 and err[0].startswith("humanfield serve: error:") and words in err[0], err


def test_an_aborted_websocket_handshake_logs_no_traceback_but_other_errors_do():
    """A connection closed before its first request (websockets logs "opening handshake failed"
    from InvalidMessage <- EOFError) is dropped by the app's filter, which the app installs on
    websockets' server logger; the same message from any other exception, and other records,
    pass it."""
    import logging
    import sys

    from websockets.exceptions import InvalidMessage

    from humanfield.app.server import _DropAbortedHandshakes, _quiet_aborted_handshakes

    def record(msg, exc=None):
        info = (type(exc), exc, None) if exc is not None else None
        return logging.LogRecord("websockets.server", logging.ERROR, __file__, 1, msg, None, info)

    try:
        try:
            raise EOFError("stream ends after 0 bytes, before end of line")
        except EOFError as e:
            raise InvalidMessage("did not receive a valid HTTP request") from e
    except InvalidMessage:
        aborted = sys.exc_info()[1]
    f = _DropAbortedHandshakes()
    assert f.filter(record("opening handshake failed", aborted)) is False
    assert f.filter(record("opening handshake failed", ValueError("a real failure"))) is True
    assert f.filter(record("opening handshake failed")) is True
    assert f.filter(record("something else", aborted)) is True
    _quiet_aborted_handshakes()
    _quiet_aborted_handshakes()  # once only
    assert sum(isinstance(x, _DropAbortedHandshakes) for x in logging.getLogger("websockets.server").filters) == 1
