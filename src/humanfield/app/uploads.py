"""What the web app accepts: checks on an uploaded file before anything reads it for real.

An upload is refused, with one sentence a person can act on, when it is too large, has a type
the app does not take, or (a photo) declares more pixels than the limit. Accepted bytes are
written under the session's own folder with a name the app chooses (``input.png``); the name
the browser sent is only shown, never used as a path.
"""

from __future__ import annotations

import dataclasses
import io
import pathlib

PHOTO, SCAN, POINTS, MOTION = "photo", "scan", "points", "motion"
# Suffixes that are only ever point clouds; the mesh formats (.ply, .obj, ...) hold either, and
# are told apart by whether the file has faces.
_POINT_ONLY = (".pcd", ".xyz", ".txt", ".pts", ".npy", ".npz")


class UploadError(ValueError):
    """An upload the app refuses; the message is shown to the person as it is."""


@dataclasses.dataclass(frozen=True)
class Limits:
    """Upload limits. ``max_bytes``: any file; ``max_pixels``: a photo's width x height, read
    from its header before it is decoded."""

    max_bytes: int = 50 * 2**20
    max_pixels: int = 40_000_000

    def describe(self) -> str:
        return f"up to {self.max_bytes / 2**20:g} MB; photos up to {self.max_pixels / 1e6:g} megapixels"


def accepted_suffixes() -> dict[str, tuple[str, ...]]:
    """Kind -> the suffixes the app takes for it (scans and clouds share the mesh formats)."""
    from humanfield.io import IMAGE_SUFFIXES, MESH_SUFFIXES
    from humanfield.observe.scan import POINT_SUFFIXES

    return {PHOTO: tuple(IMAGE_SUFFIXES), SCAN: tuple(MESH_SUFFIXES), POINTS: tuple(POINT_SUFFIXES), MOTION: (".bvh", ".fbx")}


def safe_display_name(name: str) -> str:
    """The browser's file name, for messages only: its last path part, printable, <= 80 chars."""
    base = name.replace("\\", "/").rsplit("/", 1)[-1]
    base = "".join(c for c in base if c.isprintable()) or "upload"
    return base if len(base) <= 80 else base[:38] + "..." + base[-39:]


def check_size(name: str, size: int, limits: Limits) -> None:
    """Refuse an empty or over-limit file (called on the size the browser declares, before the
    bytes arrive, and again on the bytes)."""
    shown = safe_display_name(name)
    if size <= 0:
        raise UploadError(f"{shown} is empty")
    if size > limits.max_bytes:
        raise UploadError(f"{shown} is {size / 2**20:.1f} MB; the limit is {limits.max_bytes / 2**20:g} MB")


def classify(name: str, data: bytes, limits: Limits, want: str | None = None) -> tuple[str, str]:
    """``(kind, suffix)`` for an upload: ``kind`` is photo, scan, points or motion. ``want``
    ("scan" or "points") settles a mesh format that could be either; by default a file with
    triangles is a scan and one without is a cloud. Raises :class:`UploadError`."""
    shown = safe_display_name(name)
    check_size(name, len(data), limits)
    suffix = pathlib.PurePath(shown).suffix.lower()
    kinds = accepted_suffixes()
    if not any(suffix in s for s in kinds.values()):
        every = sorted({s for v in kinds.values() for s in v})
        raise UploadError(f"{shown}: the app takes photos, scans, point clouds and motion clips ({' '.join(every)}), not {suffix or 'files without a suffix'}")
    if suffix in kinds[MOTION]:
        if suffix == ".bvh" and not data.lstrip()[:9].upper().startswith(b"HIERARCHY"):
            raise UploadError(f"{shown} is not a BVH file (it does not start with HIERARCHY)")
        if suffix == ".fbx" and not (data[:18] == b"Kaydara FBX Binary" or b"FBXHeaderExtension" in data[:4096]):
            raise UploadError(f"{shown} is not an FBX file (neither binary nor ASCII FBX)")
        return MOTION, suffix
    if suffix in kinds[PHOTO]:
        check_photo_header(shown, data, limits)
        return PHOTO, suffix
    if want in (SCAN, POINTS):
        if suffix not in kinds[want]:
            raise UploadError(f"{shown}: a {'scan' if want == SCAN else 'point cloud'} is one of {' '.join(kinds[want])}")
        return want, suffix
    if suffix in _POINT_ONLY:
        return POINTS, suffix
    return (SCAN if has_faces(data, suffix) else POINTS), suffix


def check_photo_header(shown: str, data: bytes, limits: Limits) -> None:
    """Read the image header only (Pillow opens lazily) and refuse what is not an image or has
    more than ``limits.max_pixels`` pixels, before anything decodes it."""
    import warnings

    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # Pillow's DecompressionBombWarning: we check below
            with Image.open(io.BytesIO(data)) as im:
                w, h = im.size
    except Image.DecompressionBombError:
        raise UploadError(f"{shown}: the image declares far more pixels than any photo (a decompression bomb?)") from None
    except Exception:
        raise UploadError(f"{shown} cannot be read as an image (damaged, or not the format its name says)") from None
    if w * h > limits.max_pixels:
        raise UploadError(f"{shown} is {w}x{h} ({w * h / 1e6:.0f} megapixels); the limit is {limits.max_pixels / 1e6:g} megapixels")


def has_faces(data: bytes, suffix: str) -> bool:
    """Whether a mesh-format file holds triangles (a scan) rather than points only. A file
    trimesh cannot parse counts as a scan: fit-scan's reader then gives the precise error."""
    import trimesh

    try:
        loaded = trimesh.load(io.BytesIO(data), file_type=suffix.lstrip("."), force="mesh", process=False)
    except Exception:
        return True
    faces = getattr(loaded, "faces", None)
    return faces is not None and len(faces) > 0


def save_upload(folder: str | pathlib.Path, kind: str, suffix: str, data: bytes) -> pathlib.Path:
    """Write accepted bytes as ``folder/<kind>/input<suffix>`` (a fresh sub-folder per upload
    kind; the browser's name is never a path). Returns the file's path."""
    root = pathlib.Path(folder).resolve()
    d = root / kind
    d.mkdir(parents=True, exist_ok=True)
    path = (d / f"input{suffix}").resolve()
    if root not in path.parents:  # cannot happen with the names above; kept as the rule's guard
        raise UploadError("refused: the upload would land outside the session's folder")
    path.write_bytes(data)
    return path
