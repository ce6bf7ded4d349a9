"""humanfield: 3D humans as signed-distance fields, on the open Anny body model.

The jobs are at the top level: ``humanfield.reconstruct("photo.png").write("out/")``,
``humanfield.fit_scan(...)``, ``humanfield.animate(...)`` (see :mod:`humanfield.jobs` and
docs/api.md), but for ``humanfield.jobs.render``: ``humanfield.render`` is the rendering room. They load lazily: ``import humanfield`` itself imports nothing heavy.

Rooms (lower never import higher): geometry -> body -> fields -> extract / render / metrics ->
observe / data -> fit -> models -> jobs -> cli / app / batch / daemon.
"""

__version__ = "0.1.0"


def __getattr__(name: str):
    # The jobs layer's names (reconstruct, FitOptions, InputError, ...) on first use.
    import importlib

    jobs = importlib.import_module("humanfield.jobs")
    # Not "render": humanfield.render is the rendering room (the job is humanfield.jobs.render).
    if name in jobs.__all__ and name != "render":
        return getattr(jobs, name)
    raise AttributeError(f"module 'humanfield' has no attribute {name!r}")
