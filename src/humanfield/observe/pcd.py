"""PCL's point cloud files (.pcd, format 0.7): ascii, binary and binary_compressed data.

The header's VIEWPOINT (tx ty tz qw qx qy qz) is the sensor's pose in the cloud's frame, so a
depth view saved by PCL, Open3D or a ROS tool carries where it was seen from.
"""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np

_TYPES = {("F", 4): np.float32, ("F", 8): np.float64, ("U", 1): np.uint8, ("U", 2): np.uint16, ("U", 4): np.uint32,
          ("U", 8): np.uint64, ("I", 1): np.int8, ("I", 2): np.int16, ("I", 4): np.int32, ("I", 8): np.int64}  # fmt: skip


@dataclasses.dataclass
class PCDCloud:
    """A PCD file's points (N, 3), normals (N, 3) or None, and the sensor position (3,) from
    VIEWPOINT (None when the header has none)."""

    points: np.ndarray
    normals: np.ndarray | None
    viewpoint: np.ndarray | None


def lzf_decompress(data: bytes, size: int) -> bytes:
    """LibLZF's decompression (what PCL's binary_compressed uses) of ``data`` into ``size``
    bytes. Raises ValueError on a corrupt stream."""
    out = bytearray(size)
    i = o = 0
    n = len(data)
    while i < n:
        ctrl = data[i]
        i += 1
        if ctrl < 32:  # a literal run of ctrl + 1 bytes
            length = ctrl + 1
            if i + length > n or o + length > size:
                raise ValueError("corrupt LZF data (literal run past the end)")
            out[o : o + length] = data[i : i + length]
            i += length
            o += length
        else:  # a back reference
            length = ctrl >> 5
            if length == 7:
                length += data[i]
                i += 1
            ref = o - ((ctrl & 0x1F) << 8) - data[i] - 1
            i += 1
            length += 2
            if ref < 0 or o + length > size:
                raise ValueError("corrupt LZF data (back reference out of range)")
            for k in range(length):  # may overlap itself: byte by byte
                out[o + k] = out[ref + k]
            o += length
    if o != size:
        raise ValueError(f"corrupt LZF data ({o} bytes, the header says {size})")
    return bytes(out)


def read_pcd(path: str | pathlib.Path) -> PCDCloud:
    """Read a .pcd file (x y z fields required; normal_x/y/z used when present). Raises
    ValueError with a one-line reason for anything it cannot read."""
    path = pathlib.Path(path)
    raw = path.read_bytes()
    header: dict[str, list[str]] = {}
    pos = 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0:
            raise ValueError(f"{path}: the PCD header has no DATA line")
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
        if key.upper() == "DATA":
            break
    try:
        fields = header["FIELDS"]
        sizes = [int(x) for x in header["SIZE"]]
        types = [x.upper() for x in header["TYPE"]]
        counts = [int(x) for x in header.get("COUNT", ["1"] * len(fields))]
        npts = int(header["POINTS"][0]) if "POINTS" in header else int(header["WIDTH"][0]) * int(header.get("HEIGHT", ["1"])[0])
        mode = header["DATA"][0].lower()
    except (KeyError, IndexError, ValueError) as exc:
        raise ValueError(f"{path}: incomplete PCD header ({exc})") from None
    if not (len(fields) == len(sizes) == len(types) == len(counts)):
        raise ValueError(f"{path}: the PCD header's FIELDS, SIZE, TYPE and COUNT disagree in length")
    if not {"x", "y", "z"} <= set(fields):
        raise ValueError(f"{path}: the PCD file has no x y z fields (has {' '.join(fields)})")
    try:
        dts = [np.dtype(_TYPES[(t, s)]) for t, s in zip(types, sizes)]
    except KeyError:
        raise ValueError(f"{path}: unsupported PCD field types {list(zip(types, sizes))}") from None
    # One column per field component: name (or name_k for COUNT > 1).
    cols = []
    for f, dt, c in zip(fields, dts, counts):
        cols += [(f if c == 1 else f"{f}_{k}", dt) for k in range(c)]
    body = raw[pos:]
    if mode == "ascii":
        text = body.decode("ascii", errors="replace").split()
        need = npts * len(cols)
        if len(text) < need:
            raise ValueError(f"{path}: {len(text)} numbers in the ascii data, the header says {need}")
        table = np.array(text[:need], dtype=np.float64).reshape(npts, len(cols))
        data = {name: table[:, k] for k, (name, _) in enumerate(cols)}
    elif mode == "binary":
        rec = np.dtype([(name, dt) for name, dt in cols])
        if len(body) < npts * rec.itemsize:
            raise ValueError(f"{path}: the binary data is shorter than {npts} points")
        arr = np.frombuffer(body, dtype=rec, count=npts)
        data = {name: arr[name].astype(np.float64) for name, _ in cols}
    elif mode == "binary_compressed":
        if len(body) < 8:
            raise ValueError(f"{path}: the compressed data has no size header")
        csize, usize = (int(x) for x in np.frombuffer(body[:8], dtype="<u4"))
        flat = lzf_decompress(body[8 : 8 + csize], usize)
        data, off = {}, 0  # stored field by field (a column after another)
        for name, dt in cols:
            n = npts * dt.itemsize
            if off + n > len(flat):
                raise ValueError(f"{path}: the decompressed data is shorter than the header says")
            data[name] = np.frombuffer(flat[off : off + n], dtype=dt).astype(np.float64)
            off += n
    else:
        raise ValueError(f"{path}: unknown PCD DATA mode {mode!r} (ascii, binary or binary_compressed)")
    pts = np.stack([data["x"], data["y"], data["z"]], axis=1)
    nrm = None
    if {"normal_x", "normal_y", "normal_z"} <= set(data):
        nrm = np.stack([data["normal_x"], data["normal_y"], data["normal_z"]], axis=1)
    view = None
    if "VIEWPOINT" in header:
        try:
            vp = [float(x) for x in header["VIEWPOINT"]]
        except ValueError:
            raise ValueError(f"{path}: VIEWPOINT must be 7 numbers") from None
        if len(vp) != 7:
            raise ValueError(f"{path}: VIEWPOINT must be 7 numbers (tx ty tz qw qx qy qz)")
        view = np.array(vp[:3])
    return PCDCloud(pts, nrm, view)
