"""``humanfield serve``: the web app on this machine (127.0.0.1 by default)."""

from __future__ import annotations

import argparse


def add_parser(sub) -> None:
    p = sub.add_parser("serve", help="a local web app: upload a photo, scan or point cloud, watch the fit, turn the result in 3D, reshape it, "
                                     "play a motion clip on it, download every file")  # fmt: skip
    p.add_argument("--port", type=int, default=8080, help="port to listen on (default 8080; 0: any free port)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine only)")
    p.add_argument("--max-upload-mb", type=float, default=50.0, help="largest upload, in MB (default 50)")
    p.add_argument("--max-megapixels", type=float, default=40.0, help="largest photo, in megapixels (default 40)")
    p.add_argument("--workers", type=int, default=1, help="jobs run side by side across sessions (default 1; each session runs one at a time)")
    p.set_defaults(func=cmd_serve)


def cmd_serve(args: argparse.Namespace) -> None:
    from humanfield.cli.common import UserError

    if not 0 <= args.port <= 65535:
        raise UserError(f"--port {args.port} is not a port (0 to 65535)")
    if not args.max_upload_mb > 0 or not args.max_megapixels > 0:
        raise UserError("--max-upload-mb and --max-megapixels must be positive")
    if args.workers < 1:
        raise UserError("--workers must be at least 1")
    try:
        import viser  # noqa: F401
    except ImportError:
        raise UserError("the web app needs viser: pip install 'humanfield[app]' (or pip install viser)") from None
    import socket

    from humanfield.app.server import AppConfig, serve
    from humanfield.app.uploads import Limits

    if args.port == 0:  # any free port, chosen here so the printed address is the real one
        with socket.socket() as s:
            s.bind((args.host, 0))
            args.port = s.getsockname()[1]
    else:  # a clear message for a port in use (viser would move to another one silently)
        with socket.socket() as s:
            try:
                s.bind((args.host, args.port))
            except OSError as exc:
                raise UserError(f"cannot listen on {args.host}:{args.port} ({exc.strerror}); choose another --port") from None
    limits = Limits(max_bytes=int(args.max_upload_mb * 2**20), max_pixels=int(args.max_megapixels * 1e6))
    serve(AppConfig(host=args.host, port=args.port, limits=limits, workers=args.workers))
