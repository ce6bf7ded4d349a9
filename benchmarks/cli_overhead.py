"""CLI overhead of `humanfield reconstruct` on the example photo: wall time minus the work.

    .venv/bin/python benchmarks/cli_overhead.py [--repeats 3] [--out benchmarks/results/cli_overhead_DATE.json]

- **work:** the command's own time in a warm process, with the imports done and the body model
  loaded: ``main([...])`` timed in this process, after one warm-up run.
- **cold:** ``humanfield reconstruct`` as a fresh process (``HUMANFIELD_DAEMON=0``), wall time;
  its overhead is cold minus the median work.
- **daemon:** the same command with ``humanfield daemon`` running, wall time. Its overhead is
  the wall time minus the work the daemon reports for that very run.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import pathlib
import re
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
PHOTO = ROOT / "examples" / "ryota.png"
EXE = str(pathlib.Path(sys.executable).with_name("humanfield"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / f"cli_overhead_{datetime.date.today()}.json"))
    args = ap.parse_args()
    import contextlib
    import io

    from humanfield.body import load_body_model
    from humanfield.cli.main import main as cli

    tmp = pathlib.Path(tempfile.mkdtemp())
    load_body_model()
    work = []
    for k in range(args.repeats + 1):
        t = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            assert cli(["reconstruct", str(PHOTO), "--out", str(tmp / f"w{k}")]) == 0
        if k:
            work.append(time.perf_counter() - t)
    print(f"work (warm, in-process): {', '.join(f'{w:.1f}' for w in work)} s", flush=True)
    cold = []
    for k in range(args.repeats):
        t = time.perf_counter()
        subprocess.run([EXE, "reconstruct", str(PHOTO), "--out", str(tmp / f"c{k}")], check=True, capture_output=True,
                       env=dict(os.environ, HUMANFIELD_DAEMON="0"))  # fmt: skip
        cold.append(time.perf_counter() - t)
    print(f"cold wall: {', '.join(f'{c:.1f}' for c in cold)} s", flush=True)
    subprocess.run([EXE, "daemon", "start"], check=True)
    daemon = []
    try:
        env = dict(os.environ, HUMANFIELD_DAEMON_SECONDS="1")
        for k in range(args.repeats + 1):
            t = time.perf_counter()
            r = subprocess.run([EXE, "reconstruct", str(PHOTO), "--out", str(tmp / f"d{k}")], check=True, capture_output=True, text=True, env=env)
            wall = time.perf_counter() - t
            m = re.search(r"the daemon ran the command in ([0-9.]+) s", r.stderr)
            if m is None:
                raise SystemExit("benchmark: the command did not run on the daemon:\n" + r.stderr)
            if k:  # the first call warms the daemon's caches, as the warm-up run above
                daemon.append({"wall_s": wall, "work_s": float(m.group(1)), "overhead_s": wall - float(m.group(1))})
    finally:
        subprocess.run([EXE, "daemon", "stop"], check=False)
    w = statistics.median(work)
    rec = {
        "date": str(datetime.date.today()), "machine": f"{os.cpu_count()} cores", "command": f"benchmarks/cli_overhead.py --repeats {args.repeats}",
        "work_s": work, "cold_wall_s": cold, "cold_overhead_s": statistics.median(cold) - w, "daemon": daemon,
        "daemon_overhead_s": statistics.median(d["overhead_s"] for d in daemon),
    }  # fmt: skip
    print(f"cold: overhead {rec['cold_overhead_s']:.2f} s (median wall {statistics.median(cold):.1f} s, work {w:.1f} s)")
    print(f"daemon: overhead {rec['daemon_overhead_s']:.2f} s (median wall {statistics.median(d['wall_s'] for d in daemon):.1f} s)")
    pathlib.Path(args.out).write_text(json.dumps(rec, indent=1) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
