"""``humanfield serve``: the web app (viser: a three.js viewer driven from Python).

Each browser tab is a session with its own GUI, its own temporary folder (every upload and
result lives there, and is deleted when the tab closes) and its own place in the job queue
(:mod:`humanfield.app.jobs`). A job runs the library's own job in this process
(:func:`humanfield.jobs.run` of a :class:`humanfield.jobs.Request`), so the web app writes
exactly the files the command line writes, with the same checks and the same one-line errors.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import pathlib
import shutil
import tempfile
import threading
import time
import zipfile

import numpy as np

from humanfield.app import scene
from humanfield.app.jobs import Job, JobError, JobQueue
from humanfield.app.uploads import MOTION, PHOTO, POINTS, SCAN, Limits, UploadError, check_size, classify, safe_display_name, save_upload

COMMANDS = {PHOTO: "reconstruct", SCAN: "fit-scan", POINTS: "fit-points"}
_BACKGROUND_ID = "humanfield-app"


def shipped_clips() -> list[tuple[str, pathlib.Path]]:
    """The CMU clips in the source tree's ``data/mocap/cmu/bvh`` as ``(label, path)``, the
    label with CMU's description; empty when humanfield runs from an install without them."""
    root = pathlib.Path(__file__).resolve().parents[3] / "data" / "mocap" / "cmu"
    files = sorted((root / "bvh").glob("*/*.bvh")) if (root / "bvh").is_dir() else []
    desc: dict[str, str] = {}
    index = root / "descriptions.txt"
    if index.is_file():
        for row in csv.reader(line for line in index.read_text(errors="replace").splitlines() if line and not line.startswith("#")):
            if len(row) >= 2:
                desc[row[0].strip()] = row[1].strip()
    return [(f"{p.stem} {desc.get(p.stem, '')}".strip()[:60], p) for p in files]


@dataclasses.dataclass
class AppConfig:
    host: str = "127.0.0.1"
    port: int = 8080
    limits: Limits = dataclasses.field(default_factory=Limits)
    workers: int = 1
    root: str | None = None  # where session folders go (default: the system's temporary folder)


class Session:
    """One browser tab: its GUI, its folder, its result and what the view shows."""

    def __init__(self, app: "App", client) -> None:
        self.app, self.client = app, client
        self.id = f"client-{client.client_id}"
        self.dir = pathlib.Path(tempfile.mkdtemp(prefix="humanfield-session-", dir=app.root))
        self.result: scene.Result | None = None
        self.input_path: pathlib.Path | None = None
        self.input_kind: str | None = None
        self.motion_path: pathlib.Path | None = None
        self.anim_path: pathlib.Path | None = None
        self.job: Job | None = None
        self._view_lock = threading.Lock()
        self._pending_view = False
        self._view_running = False
        self._nodes: dict[str, object] = {}
        self.closed = False  # the tab has gone: a job still running finishes without showing anything
        self._build_gui()

    # ---- GUI ---------------------------------------------------------------------------
    def _build_gui(self) -> None:
        gui = self.client.gui
        limits = self.app.config.limits
        gui.add_markdown("**humanfield**: a photo, a scan or a point cloud to a 3D person.  \n"
                         f"Photos (png, jpg, webp, tif), scans (ply, obj, glb, stl, off), clouds (ply, pcd, xyz, npy, ...), BVH clips; {limits.describe()}.")  # fmt: skip
        self.upload = gui.add_upload_button("Upload a file", icon=None, hint="a photo of one person, a scan, a point cloud, or a BVH motion clip")
        self.mesh_as = gui.add_dropdown("Mesh files are", ("auto", "scans", "point clouds"), initial_value="auto",
                                        hint="a .ply / .obj / .glb with triangles is a scan by default, one without a cloud")  # fmt: skip
        self.detail = gui.add_checkbox("Detailed surface (photos)", True, hint="DeepHuman's learned detail (reconstruct --detail full); off: the outline's dressed layer only (--detail none)")
        self.status = gui.add_markdown("Waiting for a file.")
        self.bar = gui.add_progress_bar(0.0, visible=False)
        with gui.add_folder("View"):
            self.show_body = gui.add_checkbox("Body", True)
            self.show_dressed = gui.add_checkbox("Dressed", True)
            self.show_detailed = gui.add_checkbox("Detailed", True)
            self.show_input = gui.add_checkbox("Input (scan / cloud)", True)
            self.colours = gui.add_dropdown("Colours", ("semantic", "plain"), initial_value="semantic")
            self.pose = gui.add_dropdown("Pose", ("fitted", "rest (A-pose)", "clip frame"), initial_value="fitted",
                                         hint="clip frame: the pose at 'Clip frame' of the motion clip chosen below")  # fmt: skip
            self.reset_camera = gui.add_button("Reset camera")
        with gui.add_folder("Shape"):
            self.sliders = {}
            for name in self.app.model.shape_names:
                self.sliders[name] = gui.add_slider(name, 0.0, 1.0, 0.01, 0.5, disabled=True)
            self.reset_shape = gui.add_button("Fitted shape", disabled=True)
        with gui.add_folder("Motion"):
            clips = [label for label, _ in self.app.clips] or ["(no clips shipped)"]
            self.clip = gui.add_dropdown("Clip", tuple(["uploaded BVH"] + clips), initial_value=clips[0] if self.app.clips else "uploaded BVH")
            self.fps = gui.add_slider("Frames per second", 5.0, 30.0, 5.0, 10.0)
            self.frame = gui.add_slider("Clip frame (%)", 0.0, 100.0, 1.0, 0.0, disabled=True, hint="repose the person at this point of the clip")
            self.play = gui.add_button("Play on the person", disabled=True)
            self.stop = gui.add_button("Stop", disabled=True)
        with gui.add_folder("Files"):
            self.files = gui.add_dropdown("File", ("(none yet)",), initial_value="(none yet)")
            self.download = gui.add_button("Download", disabled=True)
            self.download_all = gui.add_button("Download all (.zip)", disabled=True)

        self.upload.on_upload(lambda e: self._on_upload())
        for h in (self.show_body, self.show_dressed, self.show_detailed, self.show_input):
            h.on_update(lambda e: self._apply_visibility())
        self.colours.on_update(lambda e: self.request_view())
        self.pose.on_update(lambda e: self.request_view())
        self.frame.on_update(lambda e: self._on_frame())
        self.clip.on_update(lambda e: self.request_view() if self.pose.value == "clip frame" else None)
        for s in self.sliders.values():
            s.on_update(lambda e: self.request_view())
        self.reset_shape.on_click(lambda e: self._reset_shape())
        self.reset_camera.on_click(lambda e: self._set_camera())
        self.play.on_click(lambda e: self._on_play())
        self.stop.on_click(lambda e: self._on_stop())
        self.download.on_click(lambda e: self._on_download())
        self.download_all.on_click(lambda e: self._on_download_all())

    def say(self, text: str) -> None:
        self.status.content = text

    def error(self, text: str) -> None:
        self.say(f"**Refused:** {text}")
        self.client.add_notification("Refused", text, color="red", auto_close_seconds=20.0)

    # ---- uploads and jobs --------------------------------------------------------------
    def _on_upload(self) -> None:
        f = self.upload.value
        want = {"scans": SCAN, "point clouds": POINTS}.get(self.mesh_as.value)
        try:
            kind, suffix = classify(f.name, f.content, self.app.config.limits, want=want)
        except UploadError as exc:
            self.error(str(exc))
            return
        shown = safe_display_name(f.name)
        if kind == MOTION:
            self.motion_path = save_upload(self.dir, "motion", suffix, f.content)
            self.clip.value = "uploaded BVH"
            self.say(f"Motion clip {shown} ready: press *Play on the person*." if self.result else f"Motion clip {shown} kept; upload a person first.")
            return
        if self.app.queue.busy(self.id):
            self.error("a job is already running in this session; wait for it to finish")
            return
        folder = self.dir / f"job-{int(time.time() * 1000)}"
        path = save_upload(folder, "upload", suffix, f.content)
        out = folder / "result"
        from humanfield.jobs import JOBS, Request

        options = JOBS[COMMANDS[kind]].options()
        if kind == PHOTO and not self.detail.value:
            options.detail = "none"
        request = Request(COMMANDS[kind], [str(path)], str(out), options)
        self._submit(f"{COMMANDS[kind]} {shown}", request, lambda: self._show_result(out, kind, path))

    def _submit(self, label: str, request, then) -> None:
        """Queue ``request`` (a :class:`humanfield.jobs.Request`); ``then()`` shows its result
        and returns the line to show."""
        from humanfield.errors import is_bad_input, one_line
        from humanfield.jobs import run as run_job

        def run(progress):
            try:
                run_job(request, progress=progress)
            except Exception as exc:
                if not is_bad_input(exc):
                    raise
                error = one_line(exc)
                for given in request.inputs:  # the server's upload path means nothing to the person
                    error = error.replace(f"{given}: ", "").replace(given, pathlib.Path(given).name)
            else:
                error = None
            if self.closed:  # whatever the job wrote after the tab closed goes too
                shutil.rmtree(self.dir, ignore_errors=True)
                return None
            if error is not None:
                raise JobError(error)
            return then()

        def progress(stage: str, fraction: float) -> None:
            if self.closed:
                return
            self.bar.visible = True
            self.bar.value = float(min(max(fraction, 0.0), 1.0) * 100.0)
            self.say(f"**{label}**: {stage} ...")

        def done(job: Job) -> None:
            if self.closed:
                return
            self.bar.visible = False
            if job.state == "failed":
                self.error(f"{label}: {job.error}")
            elif job.state == "done":
                self.say(f"**{label}**: done in {job.seconds:.1f} s. {job.result or ''}")

        self.bar.visible, self.bar.value, self.bar.animated = True, 0.0, True
        self.say(f"**{label}**: starting ...")
        try:
            self.job = self.app.queue.submit(Job(self.id, label, run, on_progress=progress, on_done=done))
        except JobError as exc:
            self.bar.visible = False
            self.error(str(exc))
            return
        ahead = self.app.queue.position(self.job)
        if self.job.state == "queued":  # not when it has already started (or ended) on a free worker
            self.say(f"**{label}**: queued" + (f", {ahead} job{'s' if ahead != 1 else ''} ahead" if ahead else "") + ".")

    def _show_result(self, out: pathlib.Path, kind: str, path: pathlib.Path) -> str:
        self.result = scene.load_result(out, kind)
        self.input_path, self.input_kind = path, kind
        self.anim_path = None
        shape = dict(zip(self.app.model.shape_names, self.result.params.shape[0].tolist()))
        self._fitted_shape = shape
        with self.client.atomic():
            for k, s in self.sliders.items():
                s.value, s.disabled = round(float(shape[k]), 2), False
            self.reset_shape.disabled = False
            self.play.disabled = self.frame.disabled = False
            self.download.disabled = self.download_all.disabled = False
            self._refresh_files()
        self._show_input()
        self._place_ground()
        self.request_view(wait=True)
        self._set_camera()
        r = self.result.report
        if kind == PHOTO:
            iou = r["mask_iou_vs_detector"]
            return f"Mask IoU with the detector: body {iou['body']:.3f}" + (f", dressed {iou['dressed']:.3f}" if iou.get("dressed") is not None else "") + "."
        text = f"Body to data (P2S): {1000 * r['body_vs_data']['p2s_m']:.1f} mm" if "body_vs_data" in r else ""
        if r.get("dressed_vs_data"):
            text += f", dressed {1000 * r['dressed_vs_data']['p2s_m']:.1f} mm"
        if r.get("converged") is False:
            text += f". The fit did not converge: {r.get('failure')}"
        return text + "." if text else ""

    def _refresh_files(self) -> None:
        names = self.result.files() + (["anim.glb"] if self.anim_path and self.anim_path.is_file() else [])
        self.files.options = tuple(names)
        self.files.value = "body.glb" if "body.glb" in names else names[0]

    # ---- the 3D view ---------------------------------------------------------------------
    def request_view(self, wait: bool = False) -> None:
        """Rebuild the body for the current sliders / pose / colours; the latest request wins
        (slider drags send many), one rebuild at a time."""
        if self.result is None:
            return
        with self._view_lock:
            self._pending_view = True
            start = not self._view_running
            self._view_running = True
        if start:
            threading.Thread(target=self._view_loop, daemon=True).start()
        t0 = time.time()
        while wait and time.time() - t0 < 120.0:  # until this request (and any after it) is shown
            with self._view_lock:
                if not self._view_running:
                    return
            time.sleep(0.05)

    def _view_loop(self) -> None:
        while True:
            with self._view_lock:
                if not self._pending_view:
                    self._view_running = False
                    return
                self._pending_view = False
            try:
                self._rebuild_body()
            except Exception as exc:  # a view must not kill the session
                import traceback

                traceback.print_exc()
                self.error(f"could not show the body ({type(exc).__name__}: {exc})")

    def _current_params(self):
        # A slider shows the fitted value to 0.01; left there, it means the fitted value itself.
        values = {k: (self._fitted_shape[k] if abs(float(s.value) - round(self._fitted_shape[k], 2)) < 1e-6 else float(s.value))
                  for k, s in self.sliders.items()}  # fmt: skip
        return scene.with_shape(self.result.params, list(self.app.model.shape_names), values)

    def _rebuild_body(self) -> None:
        model, res = self.app.model, self.result
        params = self._current_params()
        pose = scene.rest_pose(params) if self.pose.value.startswith("rest") else self._clip_pose(params) if self.pose.value == "clip frame" else None
        semantic = self.colours.value == "semantic"
        dressed = res.dressed
        if dressed is not None and not np.allclose(params.shape.numpy(), res.params.shape.numpy()):
            dressed = scene.follow_shape(dressed, model, res.params, params)
        tmp = self.dir / "view"
        tmp.mkdir(exist_ok=True)
        body = scene.rigged_glb(tmp / "body_view.glb", model, params, pose=pose, semantic_colors=semantic).read_bytes()
        dressed_glb = None
        if dressed is not None:
            dressed_glb = scene.rigged_glb(tmp / "dressed_view.glb", model, params, dressed=dressed, pose=pose, body=False).read_bytes()
        detailed = None
        if res.detailed is not None and pose is None and dressed is res.dressed:
            detailed = scene.mesh_glb(res.detailed, color=(200, 180, 160))
        if self.anim_path is not None:  # a new shape or pose ends the animation
            self.anim_path = None
        with self.client.atomic():
            self._put("/person/body", body)
            self._put("/person/dressed", dressed_glb)
            self._put("/person/detailed", detailed)
            self._put("/person/anim", None)
        self._apply_visibility()

    def _put(self, name: str, glb: bytes | None) -> None:
        old = self._nodes.pop(name, None)
        if old is not None:
            old.remove()
        if glb is not None:
            self._nodes[name] = self.client.scene.add_glb(name, glb, wxyz=scene.GLB_TO_WORLD_WXYZ)

    def _show_input(self) -> None:
        old = self._nodes.pop("/input", None)
        if old is not None:
            old.remove()
        if self.input_kind in (SCAN, POINTS):
            v, f = scene.input_overlay(self.input_path, self.input_kind, self.result.to_body)
            if f is not None:
                self._nodes["/input"] = self.client.scene.add_mesh_simple("/input", v, f, color=(120, 160, 220), opacity=0.45)
            else:
                self._nodes["/input"] = self.client.scene.add_point_cloud("/input", v, colors=(40, 90, 200), point_size=0.006)
        self._apply_visibility()

    def _place_ground(self) -> None:
        """A floor grid under the fitted person's feet (the body world's origin is the photo's
        camera, or the scan's own frame, not the floor)."""
        import torch

        with torch.no_grad():
            v = self.app.model(self.result.params).vertices[0].numpy()
        old = self._nodes.pop("/ground", None)
        if old is not None:
            old.remove()
        centre = (float(v[:, 0].mean()), float(v[:, 1].mean()), float(v[:, 2].min()))
        self._nodes["/ground"] = self.client.scene.add_grid("/ground", width=3.0, height=3.0, cell_size=0.25, section_size=1.0, position=centre)

    def _apply_visibility(self) -> None:
        anim = "/person/anim" in self._nodes
        shown = {"/person/body": self.show_body.value and not anim, "/person/dressed": self.show_dressed.value and not anim,
                 "/person/detailed": self.show_detailed.value and not anim, "/input": self.show_input.value, "/person/anim": anim}  # fmt: skip
        for name, node in list(self._nodes.items()):
            node.visible = bool(shown.get(name, True))

    def _set_camera(self) -> None:
        if self.result is None:
            return
        view = self.view()
        cam = self.client.camera
        with self.client.atomic():
            cam.fov = view.fov
            cam.up_direction = view.up
            cam.position = view.position
            cam.look_at = view.look_at

    def view(self) -> scene.View:
        """The camera the app puts the person in front of: the photo's own for a photo, a
        front view for a scan or cloud."""
        res = self.result
        if res.kind == PHOTO and "camera" in res.report:
            return scene.photo_view(res.report["camera"])
        import torch

        with torch.no_grad():
            v = self.app.model(res.params).vertices[0].numpy()
        return scene.front_view(v, scene.body_facing(res.params.global_orient[0].numpy()))

    def _motion_choice(self) -> tuple[pathlib.Path | None, str]:
        if self.clip.value == "uploaded BVH":
            return self.motion_path, "the uploaded clip"
        return dict(self.app.clips).get(self.clip.value), self.clip.value.split(" ", 1)[0]

    def _on_frame(self) -> None:
        if self.pose.value != "clip frame":
            self.pose.value = "clip frame"  # its own update rebuilds the view
        else:
            self.request_view()

    def _clip_pose(self, params):
        """The clip's pose at 'Clip frame', started where the person stands (None without a clip)."""
        from humanfield.data import mocap
        from humanfield.data.motion_files import read_motion

        path, label = self._motion_choice()
        if path is None:
            self.say("Choose a shipped clip or upload a BVH or FBX clip to pose the person from it.")
            return None
        key = (str(path), float(self.fps.value), tuple(round(x, 4) for x in params.shape[0].tolist()))
        if getattr(self, "_clip_cache", (None,))[0] != key:
            try:
                clip = read_motion(path)
                clip = clip.subsample(max(1, int(round(clip.fps / float(self.fps.value)))))
                frames = mocap.retarget(clip, self.app.model, shape=params.shape[0].double()).params
            except ValueError as exc:  # a BVH that is not a usable clip
                self.error(f"{label}: {str(exc).splitlines()[0]}")
                return None
            self._clip_cache = (key, frames)
        frames = mocap.start_at(self._clip_cache[1], self.result.params)
        i = int(round(float(self.frame.value) / 100.0 * (frames.batch_size - 1)))
        return frames[i]

    def _reset_shape(self) -> None:
        with self.client.atomic():
            for k, s in self.sliders.items():
                s.value = round(float(self._fitted_shape[k]), 2)
        self.request_view()

    # ---- motion ------------------------------------------------------------------------
    def _on_play(self) -> None:
        if self.result is None:
            return
        motion, label = self._motion_choice()
        if motion is None:
            self.error("upload a BVH clip first, or choose one of the shipped clips")
            return
        out = self.dir / "view" / "anim.glb"
        from humanfield.jobs import AnimateOptions, Request

        request = Request("animate", [str(self.result.folder)], str(out), AnimateOptions(motion=str(motion), fps=float(self.fps.value), in_place=True))

        def show() -> str:
            self.anim_path = out
            with self.client.atomic():
                self._put("/person/anim", out.read_bytes())
                self.stop.disabled = False
                self._refresh_files()
            self._apply_visibility()
            return "Playing (the viewer loops it); *Stop* returns to the fitted person; the file is under *Files* as anim.glb."

        self._submit(f"animate with {label}", request, show)

    def _on_stop(self) -> None:
        with self.client.atomic():
            self._put("/person/anim", None)
            self.stop.disabled = True
        self._apply_visibility()

    # ---- downloads ---------------------------------------------------------------------
    def _file(self, name: str) -> pathlib.Path | None:
        if self.result is None:
            return None
        if name == "anim.glb" and self.anim_path is not None:
            return self.anim_path
        p = self.result.folder / name
        return p if name in self.result.files() else None  # only names the folder listing gave

    def _on_download(self) -> None:
        p = self._file(self.files.value)
        if p is None:
            self.error(f"no file {self.files.value!r} in this result")
            return
        self.client.send_file_download(p.name, p.read_bytes(), save_immediately=True)

    def _on_download_all(self) -> None:
        if self.result is None:
            return
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
            for name in self.result.files():
                z.write(self.result.folder / name, f"result/{name}")
            if self.anim_path is not None and self.anim_path.is_file():
                z.write(self.anim_path, "result/anim.glb")
        self.client.send_file_download("humanfield_result.zip", buf.getvalue(), save_immediately=True)

    def close(self) -> None:
        self.closed = True
        self.app.queue.cancel_session(self.id)
        shutil.rmtree(self.dir, ignore_errors=True)


class App:
    """The server: the body model loaded once, the job queue, one :class:`Session` per tab."""

    def __init__(self, config: AppConfig) -> None:
        import viser

        from humanfield.body import load_body_model

        self.config = config
        self.root = config.root
        self.model = load_body_model()
        self.clips = shipped_clips()
        self.queue = JobQueue(workers=config.workers)
        self.sessions: dict[int, Session] = {}
        import contextlib

        _quiet_aborted_handshakes()
        with contextlib.redirect_stdout(io.StringIO()):  # viser's own address panel: serve() prints one line
            self.server = viser.ViserServer(host=config.host, port=config.port, label="humanfield", verbose=False)
        self.server.scene.set_up_direction("+z")
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)

    @property
    def port(self) -> int:
        return self.server.get_port()

    def _connect(self, client) -> None:
        session = Session(self, client)
        self.sessions[client.client_id] = session
        _refuse_large_uploads(client, session)

    def _disconnect(self, client) -> None:
        s = self.sessions.pop(client.client_id, None)
        if s is not None:
            s.close()

    def stop(self) -> None:
        self.queue.close()
        for s in list(self.sessions.values()):
            s.close()
        import contextlib

        with contextlib.redirect_stdout(io.StringIO()):  # viser's "(viser) Server stopped"
            self.server.stop()


def _refuse_large_uploads(client, session: Session) -> None:
    """Refuse an over-limit upload on the size the browser declares, before its bytes arrive
    (viser would buffer the whole file in memory). This uses viser's upload bookkeeping
    (private, checked by the tests); the bytes are checked again after the upload anyway."""
    from viser import _messages

    states = getattr(client.gui, "_current_file_upload_states", None)
    conn = getattr(client, "_websock_connection", None)
    if states is None or conn is None:
        return

    def on_start(client_id, message) -> None:
        try:
            check_size(message.filename, int(message.size_bytes), session.app.config.limits)
        except UploadError as exc:
            if message.size_bytes > 0:  # an empty file is refused by classify, with the same words
                states.pop(message.transfer_uuid, None)
                session.error(str(exc))

    conn.register_handler(_messages.FileTransferStartUpload, on_start)


class _DropAbortedHandshakes:
    """A logging filter for the websockets server (under viser): a connection closed before it
    sent any request (a browser's speculative preconnect, a port probe) is logged by websockets
    as "opening handshake failed" with three chained tracebacks; nothing failed, so drop it.
    Every other record passes."""

    def filter(self, record) -> bool:
        if record.getMessage() != "opening handshake failed" or not record.exc_info:
            return True
        exc = record.exc_info[1]
        while exc is not None:  # InvalidMessage <- EOFError: the peer sent nothing
            if isinstance(exc, EOFError):
                return False
            exc = exc.__cause__
        return True


def _quiet_aborted_handshakes() -> None:
    import logging

    for name in ("websockets.server", "websockets"):
        log = logging.getLogger(name)
        if not any(isinstance(f, _DropAbortedHandshakes) for f in log.filters):
            log.addFilter(_DropAbortedHandshakes())


def serve(config: AppConfig, ready=None) -> None:
    """Run the app until interrupted. ``ready(app)`` is called once it listens."""
    from humanfield.console import native_quiet

    with native_quiet():  # warp's and mediapipe's banners at first use
        app = App(config)
    print(f"humanfield serve: open http://{config.host}:{app.port} in a browser (Ctrl-C stops)", flush=True)
    if ready is not None:
        ready(app)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        print("humanfield serve: stopped", flush=True)
    finally:
        app.stop()
