"""Binary PLY of triangle meshes without trimesh (its import costs ~0.9 s of every command).

* :func:`write_ply`: binary little-endian, ``float x y z`` (as trimesh wrote them), optional
  ``uchar red green blue alpha``, faces as ``list uchar int vertex_indices``.
* :func:`read_ply`: the common layout only (binary little-endian, one vertex element of scalar
  properties, one face element holding one list property of triangles, nothing else); returns
  None for anything else, and callers fall back to trimesh, which reads every PLY variant.
"""

from __future__ import annotations

import os

import numpy as np

_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip


def write_ply(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None) -> None:
    """Write (V, 3) vertices, (F, 3) faces and optional (V, 3|4) uint8 colours as binary PLY."""
    v = np.ascontiguousarray(vertices, dtype="<f4").reshape(-1, 3)
    f = np.ascontiguousarray(faces, dtype="<i4").reshape(-1, 3)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(v)}", "property float x", "property float y", "property float z"]
    if colors is not None:
        c = np.asarray(colors, dtype=np.uint8).reshape(len(v), -1)
        if c.shape[1] == 3:
            c = np.concatenate([c, np.full((len(c), 1), 255, np.uint8)], axis=1)
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1"), ("alpha", "u1")]
        header += ["property uchar red", "property uchar green", "property uchar blue", "property uchar alpha"]
    header += [f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    vert = np.empty(len(v), dtype=fields)
    vert["x"], vert["y"], vert["z"] = v[:, 0], v[:, 1], v[:, 2]
    if colors is not None:
        for k, name in enumerate(("red", "green", "blue", "alpha")):
            vert[name] = c[:, k]
    face = np.empty(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"], face["i"] = 3, f
    with open(path, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(vert.tobytes())
        fh.write(face.tobytes())


def read_ply(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, np.ndarray | None] | None:
    """(vertices (V, 3) float64, faces (F, 3) int64, colours (V, 3) uint8 or None), or None when
    the file is not in the common layout (see module doc)."""
    with open(path, "rb") as fh:
        if fh.readline().strip() != b"ply":
            return None
        elements: list[tuple[str, int, list]] = []
        fmt = None
        while True:
            line = fh.readline()
            if not line:
                return None
            words = line.decode("ascii", "replace").split()
            if not words or words[0] in ("comment", "obj_info"):
                continue
            if words[0] == "end_header":
                break
            if words[0] == "format":
                fmt = words[1] if len(words) > 1 else None
            elif words[0] == "element" and len(words) == 3:
                elements.append((words[1], int(words[2]), []))
            elif words[0] == "property" and elements:
                elements[-1][2].append(words[1:])
            else:
                return None
        if fmt != "binary_little_endian" or [e[0] for e in elements] not in (["vertex", "face"], ["vertex"]):
            return None
        _, nv, vprops = elements[0]
        if any(len(p) != 2 or p[0] not in _TYPES for p in vprops):
            return None
        names = [p[1] for p in vprops]
        if not {"x", "y", "z"} <= set(names):
            return None
        vdtype = np.dtype([(p[1], "<" + _TYPES[p[0]]) for p in vprops])
        vert = np.frombuffer(fh.read(nv * vdtype.itemsize), dtype=vdtype, count=nv)
        v = np.stack([vert["x"], vert["y"], vert["z"]], axis=1).astype(np.float64)
        colors = np.stack([vert[c] for c in ("red", "green", "blue")], axis=1).astype(np.uint8) if {"red", "green", "blue"} <= set(names) else None
        if len(elements) == 1:
            return v, np.zeros((0, 3), np.int64), colors
        _, nf, fprops = elements[1]
        if len(fprops) != 1 or len(fprops[0]) != 4 or fprops[0][0] != "list" or fprops[0][1] not in _TYPES or fprops[0][2] not in _TYPES:
            return None
        fdtype = np.dtype([("n", "<" + _TYPES[fprops[0][1]]), ("i", "<" + _TYPES[fprops[0][2]], (3,))])
        raw = fh.read(nf * fdtype.itemsize)
        if len(raw) < nf * fdtype.itemsize:
            return None
        face = np.frombuffer(raw, dtype=fdtype, count=nf)
        if fh.read(1) or (nf and not bool((face["n"] == 3).all())):
            return None  # polygons other than triangles: the records are not of equal size
        f = face["i"].astype(np.int64)
        if nf and (f.min() < 0 or f.max() >= nv):
            return None
        return v, f, colors
