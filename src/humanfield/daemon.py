"""A warm process that runs jobs for the CLI (``humanfield daemon start|stop|status``).

A command's wall time on this CPU is mostly imports (torch 3.5-4.8 s; torch._dynamo, which
anny's roma and torch.optim's first optimizer both pull in, about 3 s; mediapipe 1.9 s; warp
0.9 s), paid again by every run. With the daemon running, the ``humanfield`` program parses
its arguments into a job (:class:`humanfield.jobs.Request`) and sends it here over a Unix
socket; the daemon has those imports and the body model loaded already, runs the job with
:func:`humanfield.jobs.run` in the caller's folder, and streams its lines back. Files, lines,
exit statuses and error lines are those of the command run alone.

Safety rules:
- The socket lives in a folder only this user can enter (``HUMANFIELD_DAEMON_DIR``, by
  default ``daemon/`` in humanfield's cache folder).
- Only job requests (a job name, input paths, an output path, options as plain data) are
  accepted, with the caller's folder and ``HUMANFIELD_*`` settings.
- Jobs run one at a time.
- A daemon started from other source files (the package was edited or upgraded) refuses, and
  is stopped; the command then runs in the caller's own process. So does any failure to reach
  the daemon. ``HUMANFIELD_DAEMON=0`` bypasses it.

Ctrl-C in the caller stops the wait, not the job: the daemon finishes it.
"""

from __future__ import annotations

import json
import os
import pathlib
import socket
import sys
import time


def daemon_dir() -> pathlib.Path:
    """``HUMANFIELD_DAEMON_DIR``, else ``daemon/`` in humanfield's cache folder."""
    if os.environ.get("HUMANFIELD_DAEMON_DIR"):
        return pathlib.Path(os.environ["HUMANFIELD_DAEMON_DIR"]).expanduser()
    base = os.environ.get("HUMANFIELD_CACHE_DIR")
    root = pathlib.Path(base).expanduser() if base else pathlib.Path.home() / ".cache" / "humanfield"
    return root / "daemon"


def socket_path() -> pathlib.Path:
    return daemon_dir() / "sock"


def fingerprint() -> str:
    """Sizes and modification times of humanfield's own source files: a daemon started from
    other files refuses to run jobs."""
    root = pathlib.Path(__file__).resolve().parent
    parts = []
    stack = [root]
    while stack:
        d = stack.pop()
        with os.scandir(d) as it:
            for e in it:
                if e.is_dir() and e.name != "__pycache__":
                    stack.append(pathlib.Path(e.path))
                elif e.name.endswith(".py"):
                    st = e.stat()
                    parts.append(f"{e.path}:{st.st_size}:{st.st_mtime_ns}")
    import hashlib

    return hashlib.sha1("\n".join(sorted(parts)).encode()).hexdigest()


# ---- the caller's side ---------------------------------------------------------------------
def _connect(timeout: float | None = None) -> socket.socket | None:
    path = socket_path()
    if not path.exists():
        return None
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(2.0)
    try:
        s.connect(str(path))
    except OSError:
        s.close()
        return None
    s.settimeout(timeout)
    return s


def _send(s: socket.socket, msg: dict) -> None:
    s.sendall((json.dumps(msg) + "\n").encode())


def forward(request) -> int | None:
    """Run ``request`` (a :class:`humanfield.jobs.Request`) on the daemon when one is up;
    returns its exit status (0, or 1 after a bug's traceback), raises
    :class:`~humanfield.errors.InputError` with the job's one-line message for bad input, or
    returns None to run it here (no daemon, a stale one, or ``HUMANFIELD_DAEMON=0``)."""
    from humanfield.errors import InputError

    if os.environ.get("HUMANFIELD_DAEMON", "").strip() in ("0", "no", "false"):
        return None
    s = _connect()
    if s is None:
        return None
    env = {k: v for k, v in os.environ.items() if k.startswith("HUMANFIELD_")}
    try:
        _send(s, {"request": request.to_dict(), "cwd": os.getcwd(), "env": env, "fingerprint": fingerprint()})
        f = s.makefile("r", encoding="utf-8", errors="replace")
        for line in f:
            msg = json.loads(line)
            if "out" in msg:
                sys.stdout.write(msg["out"])
                sys.stdout.flush()
            elif "err" in msg:
                sys.stderr.write(msg["err"])
                sys.stderr.flush()
            elif "rc" in msg:
                if os.environ.get("HUMANFIELD_DAEMON_SECONDS") and "seconds" in msg:  # for benchmarks/cli_overhead.py
                    print(f"humanfield: the daemon ran the command in {msg['seconds']:.3f} s", file=sys.stderr)
                if msg.get("error") is not None:
                    raise InputError(msg["error"])
                return int(msg["rc"])
            elif "stale" in msg:
                print("humanfield: the daemon was started from other source files; stopped it, running here", file=sys.stderr)
                return None
        return None  # the daemon went away mid-job: run it here
    except KeyboardInterrupt:
        print("humanfield: interrupted (the daemon finishes the command)", file=sys.stderr)
        return 130
    except (OSError, ValueError):
        return None
    finally:
        s.close()


def ask(msg: dict) -> dict | None:
    """One control message (``{"status": true}`` or ``{"stop": true}``) and the daemon's
    answer, or None when no daemon answers."""
    s = _connect(timeout=30.0)
    if s is None:
        return None
    try:
        _send(s, msg)
        out = {}
        for line in s.makefile("r", encoding="utf-8"):
            m = json.loads(line)
            out.update(m)
            if "rc" in m:
                break
        return out
    except (OSError, ValueError):
        return None
    finally:
        s.close()


def start(timeout: float = 300.0) -> tuple[int, float]:
    """Start the daemon in the background and wait until it answers: ``(pid, seconds)``.
    Raises :class:`~humanfield.errors.InputError` when it does not come up."""
    import subprocess

    from humanfield.errors import InputError

    path = socket_path()
    path.parent.mkdir(parents=True, exist_ok=True)
    os.chmod(path.parent, 0o700)
    log = open(path.parent / "log", "ab")
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "humanfield.daemon", "--serve", str(path)], stdin=subprocess.DEVNULL, stdout=log,
                            stderr=log, start_new_session=True, env=dict(os.environ, HUMANFIELD_DAEMON="0"))  # fmt: skip
    while ask({"status": True}) is None:
        if proc.poll() is not None:
            raise InputError(f"the daemon did not start (exit {proc.returncode}); see {path.parent / 'log'}")
        if time.perf_counter() - t0 > timeout:
            proc.kill()
            raise InputError(f"the daemon did not start in {timeout:.0f} s; see {path.parent / 'log'}")
        time.sleep(0.2)
    return proc.pid, time.perf_counter() - t0


# ---- the daemon's side ---------------------------------------------------------------------
class _Stream:
    """A text stream that sends each write as a JSON line ``{kind: text}``."""

    def __init__(self, conn: socket.socket, kind: str) -> None:
        self.conn, self.kind = conn, kind

    def write(self, text: str) -> int:
        if text:
            _send(self.conn, {self.kind: text})
        return len(text)

    def flush(self) -> None:
        pass

    def isatty(self) -> bool:
        return False


def _execute(data: dict) -> dict:
    """Run one job request (its dict) here: the closing message ``{"rc": ..., "error": ...}``.
    The job's lines go to ``sys.stdout``, its stage lines and a bug's traceback to
    ``sys.stderr`` (both streamed to the caller)."""
    from humanfield.console import stage_reporter
    from humanfield.errors import BAD_INPUT, one_line
    from humanfield.jobs.runner import JOBS, Request, run

    try:
        request = Request.from_dict(data)
        if JOBS[request.job].progress:
            with stage_reporter() as progress:
                run(request, progress=progress, echo=print)
        else:
            run(request, echo=print)
    except BAD_INPUT as exc:
        return {"rc": 2, "error": one_line(exc)}
    except TypeError as exc:  # options that are not the job's
        return {"rc": 2, "error": one_line(exc)}
    except Exception:  # a bug: the caller gets the traceback, as it would running alone
        import traceback

        traceback.print_exc()
        return {"rc": 1}
    return {"rc": 0}


def serve_forever(path: pathlib.Path) -> None:
    """The daemon's loop: warm the imports and the body model, then answer on ``path``."""
    import contextlib

    from humanfield.body import load_body_model
    from humanfield.console import native_quiet, quiet_native_logs

    quiet_native_logs()
    with native_quiet():
        load_body_model()
        try:  # the photo detector's imports (mediapipe) too, when present
            import humanfield.observe.photo  # noqa: F401
            import mediapipe  # noqa: F401
        except Exception:
            pass
        import humanfield.jobs  # noqa: F401
    mine = fingerprint()
    if path.exists():
        path.unlink()
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    server.bind(str(path))
    os.chmod(path, 0o600)
    server.listen(8)
    (path.parent / "pid").write_text(str(os.getpid()))
    while True:
        conn, _ = server.accept()
        try:
            f = conn.makefile("r", encoding="utf-8")
            msg = json.loads(f.readline() or "{}")
            if msg.get("stop"):
                _send(conn, {"rc": 0})
                break
            if msg.get("status"):
                _send(conn, {"out": json.dumps({"pid": os.getpid(), "fingerprint": mine}) + "\n"})
                _send(conn, {"rc": 0})
                continue
            if msg.get("fingerprint") != mine:
                _send(conn, {"stale": True})
                break
            if not isinstance(msg.get("request"), dict):
                _send(conn, {"err": "humanfield: the daemon runs job requests only\n"})
                _send(conn, {"rc": 2})
                continue
            env = {k: str(v) for k, v in msg.get("env", {}).items() if k.startswith("HUMANFIELD_")}
            saved_env = {k: v for k, v in os.environ.items() if k.startswith("HUMANFIELD_")}
            cwd = os.getcwd()
            try:
                for k in saved_env:
                    os.environ.pop(k)
                os.environ.update(env)
                os.chdir(msg.get("cwd") or cwd)
                t0 = time.perf_counter()
                with contextlib.redirect_stdout(_Stream(conn, "out")), contextlib.redirect_stderr(_Stream(conn, "err")):
                    end = _execute(msg["request"])
                _send(conn, {**end, "seconds": time.perf_counter() - t0})
            finally:
                os.chdir(cwd)
                for k in [k for k in os.environ if k.startswith("HUMANFIELD_")]:
                    os.environ.pop(k)
                os.environ.update(saved_env)
        except (OSError, ValueError):
            pass  # the caller went away; the next one is served
        finally:
            conn.close()
    server.close()
    with contextlib.suppress(OSError):
        path.unlink()
    with contextlib.suppress(OSError):
        (path.parent / "pid").unlink()


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--serve":
        serve_forever(pathlib.Path(sys.argv[2]))
