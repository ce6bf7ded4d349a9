"""``humanfield daemon start|stop|status``: a warm process that runs commands for the CLI.

A command's wall time on this CPU is mostly imports (torch 3.5-4.8 s; torch._dynamo, which
anny's roma and torch.optim's first optimizer both pull in, about 3 s; mediapipe 1.9 s; warp
0.9 s), paid again by every run. With the daemon running, ``humanfield reconstruct ...`` and
the other commands listed in :data:`FORWARDED` send their arguments to it over a Unix socket.
The daemon has those imports and the body model loaded already. It runs the command exactly
as the CLI would, in the caller's folder, and streams its output back. Exit statuses and
error lines are unchanged.

Safety rules:
- The socket lives in a folder only this user can enter (``HUMANFIELD_DAEMON_DIR``, by
  default ``daemon/`` in humanfield's cache folder).
- Only argument lists are accepted, with the caller's folder and ``HUMANFIELD_*`` settings.
- Commands run one at a time.
- A daemon started from other source files (the package was edited or upgraded) refuses, and
  is stopped; the command then runs in the caller's own process. So does any failure to reach
  the daemon. ``HUMANFIELD_DAEMON=0`` bypasses it.

Ctrl-C in the caller stops the wait, not the command: the daemon finishes it.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import socket
import sys
import time

# Commands whose start is dominated by imports and that read and write files only.
FORWARDED = ("reconstruct", "regress", "fit-scan", "fit-points", "repose", "animate", "mesh", "render", "sample", "synthetic-scan", "mocap", "eval")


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
    other files refuses to run commands."""
    root = pathlib.Path(__file__).resolve().parents[1]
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


def forward(argv: list[str]) -> int | None:
    """Run ``argv`` on the daemon when one is up and it is a forwarded command; returns its
    exit status, or None to run it here (no daemon, a stale one, or not a forwarded command)."""
    if os.environ.get("HUMANFIELD_DAEMON", "").strip() in ("0", "no", "false"):
        return None
    if not argv or argv[0] not in FORWARDED or any(a in ("-h", "--help") for a in argv):
        return None
    s = _connect()
    if s is None:
        return None
    env = {k: v for k, v in os.environ.items() if k.startswith("HUMANFIELD_")}
    try:
        _send(s, {"argv": argv, "cwd": os.getcwd(), "env": env, "fingerprint": fingerprint()})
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
                return int(msg["rc"])
            elif "stale" in msg:
                print("humanfield: the daemon was started from other source files; stopped it, running here", file=sys.stderr)
                return None
        return None  # the daemon went away mid-command: run it here
    except KeyboardInterrupt:
        print("humanfield: interrupted (the daemon finishes the command)", file=sys.stderr)
        return 130
    except (OSError, ValueError):
        return None
    finally:
        s.close()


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


def _serve_forever(path: pathlib.Path) -> None:
    import contextlib
    import io

    from humanfield.body import load_body_model
    from humanfield.cli.main import main
    from humanfield.console import native_quiet, quiet_native_logs

    quiet_native_logs()
    with native_quiet():
        load_body_model()
        try:  # the photo detector's imports (mediapipe) too, when present
            import humanfield.observe.photo  # noqa: F401
            import mediapipe  # noqa: F401
        except Exception:
            pass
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
            argv = [str(a) for a in msg.get("argv", [])]
            if not argv or argv[0] not in FORWARDED:
                _send(conn, {"err": "humanfield: the daemon runs only " + ", ".join(FORWARDED) + "\n"})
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
                    try:
                        rc = main(argv)
                    except SystemExit as exc:  # argparse's own errors and --help
                        rc = exc.code if isinstance(exc.code, int) else 2
                    except Exception as exc:  # a bug: the caller gets the traceback, as it would running alone
                        import traceback

                        traceback.print_exc()
                        rc = 1
                _send(conn, {"rc": rc, "seconds": time.perf_counter() - t0})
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


# ---- the command ---------------------------------------------------------------------------
def add_parser(sub) -> None:
    p = sub.add_parser("daemon", help="a warm process that runs reconstruct, fit-scan and the other file commands without paying "
                                      "the imports each time (start, stop, status)")  # fmt: skip
    p.add_argument("action", choices=["start", "stop", "status"])
    p.set_defaults(func=cmd_daemon)


def _ask(msg: dict) -> dict | None:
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


def cmd_daemon(args: argparse.Namespace) -> None:
    import subprocess

    from humanfield.cli.common import UserError

    path = socket_path()
    if args.action == "status":
        r = _ask({"status": True})
        if r is None:
            print("humanfield daemon: not running")
            return
        info = json.loads(r.get("out", "{}"))
        state = "current" if info.get("fingerprint") == fingerprint() else "stale (started from other source files; it stops at its next command)"
        print(f"humanfield daemon: running, pid {info.get('pid')}, {state}; socket {path}")
        return
    if args.action == "stop":
        r = _ask({"stop": True})
        print("humanfield daemon: stopped" if r is not None else "humanfield daemon: not running")
        return
    if _ask({"status": True}) is not None:
        print(f"humanfield daemon: already running (socket {path})")
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    os.chmod(path.parent, 0o700)
    log = open(path.parent / "log", "ab")
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "humanfield.cli.daemon", "--serve", str(path)], stdin=subprocess.DEVNULL, stdout=log,
                            stderr=log, start_new_session=True, env=dict(os.environ, HUMANFIELD_DAEMON="0"))  # fmt: skip
    while _ask({"status": True}) is None:
        if proc.poll() is not None:
            raise UserError(f"the daemon did not start (exit {proc.returncode}); see {path.parent / 'log'}")
        if time.perf_counter() - t0 > 300:
            proc.kill()
            raise UserError(f"the daemon did not start in 300 s; see {path.parent / 'log'}")
        time.sleep(0.2)
    print(f"humanfield daemon: ready in {time.perf_counter() - t0:.1f} s (pid {proc.pid}); {', '.join(FORWARDED[:4])}, ... now start warm. "
          "Stop it with: humanfield daemon stop")  # fmt: skip


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--serve":
        _serve_forever(pathlib.Path(sys.argv[2]))
