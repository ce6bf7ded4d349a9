"""Files in and out: meshes (PLY, OBJ, GLB with vertex colours), body parameters (JSON).

Writers are atomic (a temporary file, then a rename), so a failure leaves no partial file.
"""

from __future__ import annotations

import contextlib
import os
import pathlib
import tempfile

import numpy as np
import torch

from humanfield.geometry.mesh import Mesh

MESH_SUFFIXES = (".ply", ".obj", ".glb", ".stl", ".off")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike):
    """Yield a temporary path next to ``path``; rename it onto ``path`` only on success."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix, dir=path.parent)
    os.close(fd)
    try:
        yield pathlib.Path(tmp)
        # mkstemp makes the file private (0600); give it the usual permissions (umask applied).
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


@contextlib.contextmanager
def atomic_dir(path: str | os.PathLike):
    """Yield a temporary directory next to ``path``; its files move into the directory ``path``
    (made when missing) only on success, so a failure leaves no partial result folder."""
    import shutil

    out = pathlib.Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = pathlib.Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        yield tmp
        out.mkdir(exist_ok=True)
        for f in tmp.iterdir():
            f.replace(out / f.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def save_mesh(mesh: Mesh, path: str | os.PathLike) -> None:
    """Write a mesh (with vertex colours when present) as PLY, OBJ or GLB, by suffix."""
    path = pathlib.Path(path)
    if path.suffix.lower() not in (".ply", ".obj", ".glb"):
        raise ValueError(f"{path}: unsupported mesh format {path.suffix!r} (use .ply, .obj or .glb)")
    if path.suffix.lower() == ".ply":  # our own writer: no trimesh import
        from humanfield.io.ply import write_ply

        colors = None if mesh.colors is None else mesh.colors.cpu().numpy()
        with atomic_path(path) as tmp:
            write_ply(tmp, mesh.vertices.detach().cpu().numpy(), mesh.faces.cpu().numpy(), colors)
        return
    import trimesh
    tm = trimesh.Trimesh(
        vertices=mesh.vertices.detach().cpu().numpy().astype(np.float64),
        faces=mesh.faces.cpu().numpy(),
        process=False,
    )
    if mesh.colors is not None:
        c = mesh.colors.cpu().numpy().astype(np.uint8)
        tm.visual.vertex_colors = np.concatenate([c, np.full((len(c), 1), 255, np.uint8)], axis=1)
    with atomic_path(path) as tmp:
        tm.export(tmp, file_type=path.suffix.lower().lstrip("."))


def load_mesh(path: str | os.PathLike) -> Mesh:
    """Read a triangle mesh (PLY, OBJ, GLB, STL, OFF); ``ValueError`` with a clear message if the
    file is missing, empty, unreadable or holds no triangles."""
    path = pathlib.Path(path)
    if not path.exists():
        raise ValueError(f"{path}: no such file")
    if path.is_dir():
        raise ValueError(f"{path}: is a directory, not a mesh file")
    if path.stat().st_size == 0:
        raise ValueError(f"{path}: empty file")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise ValueError(f"{path}: unsupported mesh format {path.suffix!r} (use one of {', '.join(MESH_SUFFIXES)})")
    if path.suffix.lower() == ".ply":
        from humanfield.io.ply import read_ply

        fast = read_ply(path)
        if fast is not None and len(fast[1]):
            v, f, c = fast
            if not np.isfinite(v).all():
                raise ValueError(f"{path}: vertices contain NaN or infinite coordinates")
            return Mesh(torch.as_tensor(v, dtype=torch.float32), torch.as_tensor(f), colors=None if c is None else torch.as_tensor(c))
    import trimesh

    try:
        loaded = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many kinds for malformed files
        raise ValueError(f"{path}: not a readable mesh ({type(exc).__name__}: {exc})") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise ValueError(f"{path}: holds no triangles")
    v = np.asarray(loaded.vertices, dtype=np.float64)
    if not np.isfinite(v).all():
        raise ValueError(f"{path}: vertices contain NaN or infinite coordinates")
    colors = None
    vc = getattr(loaded.visual, "vertex_colors", None)
    if getattr(loaded.visual, "kind", None) == "vertex" and vc is not None and len(vc) == len(v):
        colors = torch.as_tensor(np.asarray(vc)[:, :3].astype(np.uint8))
    return Mesh(torch.as_tensor(v, dtype=torch.float32), torch.as_tensor(np.asarray(loaded.faces), dtype=torch.long), colors=colors)


def save_json(data, path: str | os.PathLike) -> None:
    """Atomically write JSON."""
    import json

    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(data, indent=1))


IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".webp", ".bmp", ".tif", ".tiff")


def save_image(image: np.ndarray, path: str | os.PathLike) -> None:
    """Atomically write an (H, W), (H, W, 3) or (H, W, 4) uint8 image; format from the suffix
    (PNG recommended; JPEG drops the alpha channel onto white)."""
    from PIL import Image

    path = pathlib.Path(path)
    suffix = path.suffix.lower()
    if suffix not in IMAGE_SUFFIXES:
        raise ValueError(f"{path}: unsupported image format {suffix or '(none)'} (use {', '.join(IMAGE_SUFFIXES)})")
    arr = np.asarray(image)
    if arr.dtype != np.uint8 or arr.ndim not in (2, 3) or (arr.ndim == 3 and arr.shape[2] not in (3, 4)):
        raise ValueError(f"image must be uint8 (H, W[, 3|4]), got {arr.dtype} {arr.shape}")
    img = Image.fromarray(arr)
    if suffix in (".jpg", ".jpeg") and img.mode == "RGBA":
        back = Image.new("RGB", img.size, (255, 255, 255))
        back.paste(img, mask=img.split()[3])
        img = back
    with atomic_path(path) as tmp:
        img.save(tmp, format=None if suffix != ".jpg" else "JPEG")


def load_image(path: str | os.PathLike) -> np.ndarray:
    """An image file as (H, W, 3) uint8 RGB, EXIF orientation applied."""
    from PIL import Image, ImageOps, UnidentifiedImageError

    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        with Image.open(path) as im:
            im = ImageOps.exif_transpose(im)
            return np.asarray(im.convert("RGB"))
    except (UnidentifiedImageError, OSError) as exc:
        raise ValueError(f"{path}: not a readable image ({exc})") from None


def body_mesh(output, index: int = 0) -> Mesh:
    """The Mesh of body ``index`` of a BodyOutput, coloured by its semantics code."""
    sem = output.semantics.detach().float()
    return Mesh(
        output.vertices[index].detach().float(),
        output.faces,
        colors=(sem * 255).round().to(torch.uint8),
        semantics=sem,
        part=output.part,
    )


__all__ = [
    "save_mesh",
    "load_mesh",
    "save_json",
    "save_image",
    "load_image",
    "atomic_path",
    "body_mesh",
    "MESH_SUFFIXES",
    "IMAGE_SUFFIXES",
]
