"""``humanfield daemon start|stop|status``: the warm process of :mod:`humanfield.daemon`,
which runs the job commands (reconstruct, fit-scan, ...) for the CLI."""

from __future__ import annotations

import argparse


def add_parser(sub) -> None:
    p = sub.add_parser("daemon", help="a warm process that runs reconstruct, fit-scan and the other file commands without paying "
                                      "the imports each time (start, stop, status)")  # fmt: skip
    p.add_argument("action", choices=["start", "stop", "status"])
    p.set_defaults(func=cmd_daemon)


def cmd_daemon(args: argparse.Namespace) -> None:
    import json

    from humanfield import daemon

    path = daemon.socket_path()
    if args.action == "status":
        r = daemon.ask({"status": True})
        if r is None:
            print("humanfield daemon: not running")
            return
        info = json.loads(r.get("out", "{}"))
        state = "current" if info.get("fingerprint") == daemon.fingerprint() else "stale (started from other source files; it stops at its next command)"
        print(f"humanfield daemon: running, pid {info.get('pid')}, {state}; socket {path}")
        return
    if args.action == "stop":
        r = daemon.ask({"stop": True})
        print("humanfield daemon: stopped" if r is not None else "humanfield daemon: not running")
        return
    if daemon.ask({"status": True}) is not None:
        print(f"humanfield daemon: already running (socket {path})")
        return
    pid, seconds = daemon.start()
    print(f"humanfield daemon: ready in {seconds:.1f} s (pid {pid}); reconstruct, regress, fit-scan, fit-points, ... now start warm. "
          "Stop it with: humanfield daemon stop")  # fmt: skip
