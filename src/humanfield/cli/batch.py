"""``humanfield batch``: reconstruct / fit-scan / fit-points over a folder, on Ray."""

from __future__ import annotations

import argparse


def add_parser(sub) -> None:
    p = sub.add_parser("batch", help="run reconstruct, fit-scan or fit-points on every input in a folder, on Ray (local or a cluster); resumable")
    p.add_argument("kind", choices=["reconstruct", "fit-scan", "fit-points"])
    p.add_argument("input_dir", help="folder of inputs (searched recursively)")
    p.add_argument("--out", required=True, help="folder for one result folder per input and batch.jsonl (the log)")
    p.add_argument("--workers", type=int, help="Ray actors, each with the models loaded once (default: the CPU cores)")
    p.add_argument("--address", help="an existing Ray cluster (ray://HOST:10001 or auto); default: a local instance on this machine")
    p.add_argument("--options", default="", help="options for every input, as one string: --options=\"--no-hands --height 1.7\" (with '=' when it starts with a dash)")
    p.set_defaults(func=cmd_batch, commands=sub.choices)  # the commands' own parsers read --options


def cmd_batch(args: argparse.Namespace) -> None:
    import contextlib
    import io
    import os
    import shlex

    from humanfield.batch import find_jobs, run_batch
    from humanfield.cli.common import UserError, _progress

    if args.workers is not None and args.workers < 1:
        raise UserError("--workers must be at least 1")
    try:
        options = shlex.split(args.options)
    except ValueError as exc:
        raise UserError(f"--options: {exc}") from None
    bad = [o for o in options if o in ("--out", "-h", "--help")]
    if bad:
        raise UserError(f"--options: {bad[0]} is set by batch itself")
    # The options are read once, by the command's own parser, into the job's options.
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            parsed = args.commands[args.kind].parse_args(["INPUT", "--out", "OUT", *options])
    except SystemExit:
        msg = [ln for ln in err.getvalue().splitlines() if "error:" in ln]
        raise UserError(f"--options: {msg[-1].split('error:', 1)[1].strip() if msg else 'not valid for ' + args.kind}") from None
    parsed.command = args.kind  # what the top-level parser would have set
    job_options = parsed.request(parsed).options
    jobs = find_jobs(args.kind, args.input_dir, args.out)
    with _progress() as progress:
        s = run_batch(args.kind, args.input_dir, args.out, job_options, workers=args.workers, address=args.address, progress=progress,
                      verbose=bool(os.environ.get("HUMANFIELD_VERBOSE", "") not in ("", "0")))  # fmt: skip
    failed = f", {s.failed} failed (see {s.log})" if s.failed else ""
    skipped = f", {s.skipped} done before" if s.skipped else ""
    print(f"batch {args.kind}: {len(jobs)} inputs, {s.ok} ok{failed}{skipped}; {s.seconds:.0f} s on {s.workers} worker{'s' if s.workers != 1 else ''}"
          + (f" ({s.per_minute:.1f} per minute)" if s.ok + s.failed else ""))  # fmt: skip
