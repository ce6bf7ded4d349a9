"""Build what humanfield builds on first use, once, at install time: the Anny body models
(anny's own build of the MakeHuman assets: about a minute each here), warp's compiled kernels
and the marching-cubes tables, in ``$HUMANFIELD_CACHE_DIR`` (default ``~/.cache/humanfield``),
the cache that the commands and the tests share.

    .venv/bin/python scripts/warm_cache.py
"""

from __future__ import annotations

import time


def main() -> None:
    import torch

    from humanfield.console import native_quiet, quiet_native_logs
    from humanfield.paths import cache_dir

    quiet_native_logs()
    t0 = time.perf_counter()
    with native_quiet():
        from humanfield.body import load_body_model
        from humanfield.extract import extract_mesh
        from humanfield.fields import MeshField
        from humanfield.render import render
        from humanfield.render.raster import render_mesh
        from humanfield.render.views import view_cameras

        for name in ("anny", "anny-local", "anny-proportions"):  # the fitters' three shape spaces
            load_body_model(name)
        model = load_body_model()
        with torch.no_grad():
            out = model(model.neutral_params())
        field = MeshField.from_body(out)
        field(torch.rand(1, 64, 3) - 0.5)  # closest points, winding numbers
        extract_mesh(field, 32)  # marching-cubes tables
        cam = view_cameras(field, 0.0, width=32)
        render(field, cam, method="sphere")
        render_mesh(out.vertices[0], out.faces, cam)
    print(f"warmed the cache in {cache_dir()} ({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
