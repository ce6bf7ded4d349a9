"""The project's own bad-input suite: odd and broken inputs across every command.

Each case states its outcome. Refused: exit status 2, exactly one message line on stderr
(``humanfield COMMAND: error: ...``; the plain per-stage progress lines may come before it),
no traceback, and nothing written at ``--out``. Accepted: exit 0 and the complete output.
Every case runs under a time limit (SIGALRM), so a hang fails the test instead of stalling it.
Photos in odd encodings are also checked to decode to the same pixels as the 8-bit original,
which is what makes the rest of the pipeline see the same person.
"""

from __future__ import annotations

import json
import pathlib
import re
import signal
import struct
import zlib

import numpy as np
import pytest
from PIL import Image

ROOT = pathlib.Path(__file__).resolve().parents[1]
RYOTA = ROOT / "examples" / "ryota.png"
CLIP = ROOT / "data" / "mocap" / "cmu" / "bvh" / "131" / "131_04.bvh"
STAGE_LINE = re.compile(r"^  \S.* +\d+\.\d s$")
LIMIT_S = 120  # per case; refusals take about a second


class Hang(Exception):
    pass


def _run(argv: list[str], capsys, limit: int = LIMIT_S) -> tuple[int, list[str]]:
    from humanfield.cli.main import main

    def alarm(signum, frame):
        raise Hang(f"{argv[0]} did not finish within {limit} s")

    old = signal.signal(signal.SIGALRM, alarm)
    signal.alarm(limit)
    try:
        capsys.readouterr()
        rc = main(argv)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    err = capsys.readouterr().err
    return rc, [ln for ln in err.splitlines() if ln.strip() and not STAGE_LINE.match(ln)]


def _png_header_only(path: pathlib.Path, width: int, height: int) -> None:
    """A PNG that declares width x height pixels in a few bytes (a decompression bomb)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\x00" * 1000)) + chunk(b"IEND", b""))


def _obj(path: pathlib.Path, v: np.ndarray, f: np.ndarray) -> None:
    lines = [f"v {a:.6g} {b:.6g} {c:.6g}" for a, b, c in v] + [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f]
    path.write_text("\n".join(lines) + "\n")


def _grid(n: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """A flat n x n square of 2 (n-1)^2 triangles, 1.7 units wide."""
    x, y = np.meshgrid(np.linspace(0, 1.7, n), np.linspace(0, 1.7, n))
    v = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], 1)
    i = np.arange(n * n).reshape(n, n)[:-1, :-1].ravel()
    f = np.concatenate([np.stack([i, i + 1, i + n], 1), np.stack([i + 1, i + n + 1, i + n], 1)])
    return v, f


def _sphere(radius: float, n: int = 2000) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    return np.asarray(s.vertices), np.asarray(s.faces)


BVH_HEAD = """HIERARCHY
ROOT Hips
{
 OFFSET 0 0 0
 CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation
 JOINT Spine
 {
  OFFSET 0 10 0
  CHANNELS 3 Zrotation Yrotation Xrotation
  End Site
  {
   OFFSET 0 10 0
  }
 }
}
"""


def _make(d: pathlib.Path) -> dict[str, pathlib.Path]:
    """Every odd input file, made once for the module."""
    rng = np.random.default_rng(0)
    p: dict[str, pathlib.Path] = {}

    def put(name: str) -> pathlib.Path:
        p[name] = d / name
        return p[name]

    raw = RYOTA.read_bytes()
    put("empty.png").write_bytes(b"")
    put("text.png").write_text("not an image")
    put("truncated.png").write_bytes(raw[: len(raw) // 2])
    put("corrupt.png").write_bytes(raw[:64] + rng.integers(0, 256, 4000, dtype=np.uint8).tobytes())
    _png_header_only(put("bomb.png"), 24000, 24000)
    Image.fromarray(rng.integers(0, 256, (384, 256, 3), dtype=np.uint8)).save(put("noise.png"))
    Image.fromarray(np.full((300, 200, 3), 90, np.uint8)).save(put("blank.png"))
    Image.fromarray(np.full((10, 200, 3), 90, np.uint8)).save(put("sliver.png"))
    put("folder.png").mkdir()
    # Odd but valid encodings of the example photo.
    im = Image.open(RYOTA).convert("RGB")
    a = np.asarray(im)
    Image.fromarray(a[..., 0].astype(np.uint16) * 257).save(put("gray16.png"))
    Image.fromarray(a[..., 0].astype(np.uint16) * 257).save(put("gray16.tiff"))
    Image.fromarray(a[..., 0].astype(np.float32) / 255.0).save(put("float.tiff"))
    im.convert("CMYK").save(put("cmyk.jpg"), quality=95)
    im.save(put("animated.gif"), save_all=True, append_images=[Image.fromarray(255 - a)], duration=100)
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90 clockwise to display": stored turned the other way
    im.rotate(90, expand=True).save(put("rotated.jpg"), exif=exif, quality=95)
    im.rotate(90, expand=True).convert("CMYK").save(put("rotated_cmyk.jpg"), exif=exif, quality=95)
    Image.fromarray(np.dstack([a, np.full(a.shape[:2], 255, np.uint8)])).save(put("rgba.png"))
    im.convert("LA").save(put("gray_alpha.png"))
    im.convert("P").save(put("palette.png"))
    # Meshes.
    put("one_triangle.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    put("nan.obj").write_text("v nan 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n")
    put("bad_index.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
    put("empty.obj").write_bytes(b"")
    put("degenerate.obj").write_text("".join(f"v {i} 0 0\n" for i in range(300)) + "".join(f"f {i + 1} {i + 2} {i + 3}\n" for i in range(298)))
    _obj(put("plane.obj"), *_grid())
    v, f = _sphere(1.0)
    _obj(put("pebble.obj"), v * 0.01, f)  # 2 cm across, in metres
    _obj(put("house.obj"), v * 6.0, f)  # 12 m across, in metres
    put("garbage.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 100\n" + rng.bytes(300))
    put("scan.abc").write_text("v 0 0 0\n")
    # Point clouds.
    np.savetxt(put("one_point.xyz"), np.tile([[0.1, 0.2, 0.3]], (1000, 1)))
    put("empty.xyz").write_text("")
    np.savetxt(put("line.xyz"), np.stack([np.zeros(1000), np.zeros(1000), np.linspace(0, 1.7, 1000)], 1))
    np.savetxt(put("flat.xyz"), np.concatenate([rng.uniform(0, 1.7, (1000, 2)), np.zeros((1000, 1))], 1))
    np.savetxt(put("all_nan.xyz"), np.full((1000, 3), np.nan))
    np.savetxt(put("few.xyz"), rng.normal(size=(50, 3)))
    np.savetxt(put("two_columns.xyz"), rng.normal(size=(500, 2)))
    put("words.xyz").write_text("a b c\nd e f\n")
    np.savez(put("no_points.npz"), other=rng.normal(size=(500, 3)))
    np.save(put("flat2d.npy"), rng.normal(size=(500, 2)))
    np.save(put("pickled.npy"), np.array([{"a": 1}] * 300, dtype=object), allow_pickle=True)
    put("bad.pcd").write_text("# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4\nTYPE F F F\nWIDTH 10\nPOINTS 10\nDATA ascii\n1 2 3\n")
    np.savetxt(put("dust.xyz"), rng.normal(size=(1000, 3)) * 0.002)  # 1 cm of points, in metres
    # Parameter files.
    put("broken.json").write_text('{"pose": [1, 2')
    put("list.json").write_text("[1, 2, 3]")
    put("missing_field.json").write_text(json.dumps({"global_orient": [[0, 0, 0]], "transl": [[0, 0, 0]], "shape": [[0.5] * 6]}))
    put("words.json").write_text(json.dumps({"global_orient": "up", "body_pose": [], "transl": [[0, 0, 0]], "shape": [[0.5] * 6]}))
    put("short_pose.json").write_text(json.dumps({"global_orient": [[0, 0, 0]], "body_pose": [[[0, 0, 0]] * 5], "transl": [[0, 0, 0]], "shape": [[0.5] * 6]}))
    put("nan_shape.json").write_text(json.dumps({"global_orient": [[0, 0, 0]], "body_pose": [[[0, 0, 0]] * 103], "transl": [[0, 0, 0]], "shape": [[float("nan")] * 6]}))
    # A fit directory (for animate) and motion clips.
    put("fit").mkdir()
    zero = {"global_orient": [[0, 0, 0]], "body_pose": [[[0, 0, 0]] * 103], "transl": [[0, 0, 0]], "shape": [[0.5] * 6]}
    (p["fit"] / "params.json").write_text(json.dumps({"body": zero}))
    put("empty.bvh").write_text("")
    put("image.bvh").write_bytes(raw[:2000])
    put("no_motion.bvh").write_text(BVH_HEAD)
    put("unbalanced.bvh").write_text(BVH_HEAD.replace("}\n}\n", "}\n", 1) + "MOTION\nFrames: 1\nFrame Time: 0.1\n" + "0 " * 9 + "\n")
    put("short_frame.bvh").write_text(BVH_HEAD + "MOTION\nFrames: 2\nFrame Time: 0.1\n" + "0 " * 9 + "\n" + "0 " * 5 + "\n")
    put("words.bvh").write_text(BVH_HEAD + "MOTION\nFrames: 1\nFrame Time: 0.1\n" + "a " * 9 + "\n")
    cmu = CLIP.read_text()
    put("no_frames.bvh").write_text(cmu[: cmu.index("MOTION")] + "MOTION\nFrames: 0\nFrame Time: 0.1\n")  # a real skeleton
    chain = "".join(f"JOINT j{k}\n{{\nOFFSET 0 1 0\nCHANNELS 3 Zrotation Yrotation Xrotation\n" for k in range(4)) + "}\n" * 4
    put("chain.bvh").write_text("HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\nCHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation\n"
                                + chain + "}\nMOTION\nFrames: 1\nFrame Time: 0.1\n" + "0 " * 18 + "\n")  # fmt: skip
    put("still.gltf").write_text(json.dumps({"asset": {"version": "2.0"}, "nodes": [{"name": "hips"}, {"name": "head"}]}))
    put("clip.mp4").write_bytes(b"\0\0\0\x18ftypmp42")
    put("nan_offset.bvh").write_text(BVH_HEAD.replace("OFFSET 0 10 0", "OFFSET 0 nan 0", 1) + "MOTION\nFrames: 1\nFrame Time: 0.1\n" + "0 " * 9 + "\n")
    return p


@pytest.fixture(scope="module")
def odd(tmp_path_factory, body_model) -> dict[str, pathlib.Path]:
    # body_model: Anny is built (about a minute on a fresh cache) before any case's time limit runs.
    return _make(tmp_path_factory.mktemp("odd"))


# (case, command line with {name} for the odd files and {out} for the output path)
REFUSED = [
    ("photo: missing", "reconstruct {d}/nothing.png --out {out}"),
    ("photo: empty file", "reconstruct {empty.png} --out {out}"),
    ("photo: text named .png", "reconstruct {text.png} --out {out}"),
    ("photo: truncated", "reconstruct {truncated.png} --out {out}"),
    ("photo: corrupt", "reconstruct {corrupt.png} --out {out}"),
    ("photo: 24000x24000 bomb", "reconstruct {bomb.png} --out {out}"),
    ("photo: noise", "reconstruct {noise.png} --out {out}"),
    ("photo: no person", "reconstruct {blank.png} --out {out}"),
    ("photo: 10 px sliver", "reconstruct {sliver.png} --out {out}"),
    ("photo: a folder", "reconstruct {folder.png} --out {out}"),
    ("photo: height 7 m", f"reconstruct {RYOTA} --out {{out}} --height 7"),
    ("photo: fov 0", f"reconstruct {RYOTA} --out {{out}} --fov 0"),
    ("photo: gender banana", f"reconstruct {RYOTA} --out {{out}} --gender banana"),
    ("photo: gender 2", f"reconstruct {RYOTA} --out {{out}} --gender 2"),
    ("photo: age 300 years", f"reconstruct {RYOTA} --out {{out}} --age 300"),
    ("photo: box off the image", f"reconstruct {RYOTA} --out {{out}} --bbox 5000 5000 6000 6000"),
    ("scan: missing", "fit-scan {d}/nothing.obj --out {out}"),
    ("scan: empty", "fit-scan {empty.obj} --out {out}"),
    ("scan: one triangle", "fit-scan {one_triangle.obj} --out {out}"),
    ("scan: NaN vertices", "fit-scan {nan.obj} --out {out}"),
    ("scan: face index out of range", "fit-scan {bad_index.obj} --out {out}"),
    ("scan: degenerate triangles", "fit-scan {degenerate.obj} --out {out}"),
    ("scan: a flat square", "fit-scan {plane.obj} --out {out}"),
    ("scan: 2 cm pebble in metres", "fit-scan {pebble.obj} --out {out} --units m"),
    ("scan: 12 m house in metres", "fit-scan {house.obj} --out {out} --units m"),
    ("scan: garbage PLY", "fit-scan {garbage.ply} --out {out}"),
    ("scan: unknown format", "fit-scan {scan.abc} --out {out}"),
    ("cloud: 1000 copies of one point", "fit-points {one_point.xyz} --out {out}"),
    ("cloud: empty", "fit-points {empty.xyz} --out {out}"),
    ("cloud: a line", "fit-points {line.xyz} --out {out}"),
    ("cloud: a plane", "fit-points {flat.xyz} --out {out}"),
    ("cloud: all NaN", "fit-points {all_nan.xyz} --out {out}"),
    ("cloud: 50 points", "fit-points {few.xyz} --out {out}"),
    ("cloud: two columns", "fit-points {two_columns.xyz} --out {out}"),
    ("cloud: words", "fit-points {words.xyz} --out {out}"),
    ("cloud: npz without points", "fit-points {no_points.npz} --out {out}"),
    ("cloud: (N, 2) npy", "fit-points {flat2d.npy} --out {out}"),
    ("cloud: pickled npy", "fit-points {pickled.npy} --out {out}"),
    ("cloud: PCD with a malformed header", "fit-points {bad.pcd} --out {out}"),
    ("cloud: 1 cm of dust in metres", "fit-points {dust.xyz} --out {out} --units m"),
    ("params: broken JSON", "render --params {broken.json} --out {out}"),
    ("params: a list", "render --params {list.json} --out {out}"),
    ("params: a field missing", "mesh --params {missing_field.json} --out {out}"),
    ("params: words for numbers", "render --params {words.json} --out {out}"),
    ("params: 5 joints", "render --params {short_pose.json} --out {out}"),
    ("params: NaN shape", "render --params {nan_shape.json} --out {out}"),
    ("motion: empty BVH", "mocap import {empty.bvh} --out {out}"),
    ("motion: an image named .bvh", "mocap import {image.bvh} --out {out}"),
    ("motion: no MOTION section", "mocap import {no_motion.bvh} --out {out}"),
    ("motion: unbalanced braces", "mocap import {unbalanced.bvh} --out {out}"),
    ("motion: a short frame line", "mocap import {short_frame.bvh} --out {out}"),
    ("motion: words for numbers", "mocap import {words.bvh} --out {out}"),
    ("motion: zero frames", "mocap import {no_frames.bvh} --out {out}"),
    ("motion: NaN offset", "mocap import {nan_offset.bvh} --out {out}"),
    ("motion: not a humanoid (a chain)", "mocap import {chain.bvh} --out {out}"),
    ("motion: a glTF with no animation", "mocap import {still.gltf} --out {out}"),
    ("motion: a video", "mocap import {clip.mp4} --out {out}"),
    ("motion: negative fps", f"mocap import {CLIP} --out {{out}} --fps -1"),
    ("repose: not a fit directory", "repose {d} --shape {{}} --out {out}"),
    ("animate: not a fit directory", f"animate {{d}} --motion {CLIP} --out {{out}}"),
    ("animate: an image for a motion", "animate {fit} --motion {image.bvh} --out {out}"),
]
OUT_SUFFIX = {"render": "x.png", "mesh": "x.ply", "mocap": "m.npz", "repose": "x.ply", "animate": "a.glb"}


def _argv(template: str, odd: dict[str, pathlib.Path], out: pathlib.Path) -> list[str]:
    d = next(iter(odd.values())).parent
    text = template.replace("{d}", str(d)).replace("{out}", str(out)).replace("{{}}", "{}").replace("{{out}}", str(out))
    for name, path in odd.items():
        text = text.replace("{" + name + "}", str(path))
    return text.split()


def test_the_suite_covers_every_command_with_at_least_40_cases():
    commands = {t.split()[0] for _, t in REFUSED}
    assert len(REFUSED) + len(DECODED) + 2 >= 40
    assert {"reconstruct", "fit-scan", "fit-points", "render", "mesh", "mocap", "repose", "animate"} <= commands


@pytest.mark.parametrize("case,template", REFUSED, ids=[c for c, _ in REFUSED])
def test_refused_in_one_line_with_nothing_written(case, template, odd, tmp_path, capsys):
    out = tmp_path / OUT_SUFFIX.get(template.split()[0], "out")
    argv = _argv(template, odd, out)
    rc, lines = _run(argv, capsys)
    assert rc == 2, (case, rc, lines)
    assert len(lines) == 1 and lines[0].startswith("humanfield ") and ": error: " in lines[0], lines
    assert "Traceback" not in lines[0]
    assert not out.exists(), f"{case}: wrote {out}"


DECODED = ["gray16.png", "gray16.tiff", "float.tiff", "cmyk.jpg", "animated.gif", "rotated.jpg", "rgba.png", "gray_alpha.png", "palette.png"]


@pytest.mark.parametrize("name", DECODED)
def test_odd_photo_encodings_decode_to_the_original_pixels(name, odd):
    """16-bit, float, CMYK, animated (first frame), EXIF-rotated, alpha and palette files of
    the example photo give its pixels (upright, 8-bit RGB) within the encoding's own loss."""
    from humanfield.observe.photo import load_photo

    ref = load_photo(RYOTA).rgb.astype(np.int16)
    got = load_photo(odd[name]).rgb.astype(np.int16)
    assert got.shape == ref.shape
    tol = {"palette.png": 4.0, "cmyk.jpg": 2.0, "rotated.jpg": 2.0}.get(name, 1.0)
    assert np.abs(got - ref).mean() < tol, (name, np.abs(got - ref).mean())


def test_rotated_cmyk_jpeg_reconstructs_completely(odd, tmp_path, capsys):
    """An EXIF-rotated CMYK JPEG goes through the whole photo pipeline: every file written."""
    out = tmp_path / "rec"
    rc, lines = _run(["reconstruct", str(odd["rotated_cmyk.jpg"]), "--out", str(out), "--no-hands", "--no-dressed"], capsys, limit=300)
    assert rc == 0 and lines == [], lines
    names = {p.name for p in out.iterdir()}
    assert {"params.json", "body.ply", "body.glb", "overlay.png", "silhouette.png", "semantic_volume.npz", "report.json"} <= names
    report = json.loads((out / "report.json").read_text())
    assert report["photo"]["width"] == 512 and report["photo"]["mode"] == "CMYK"
    assert report["mask_iou_vs_detector"]["body"] > 0.8


def test_the_size_check_reads_the_given_units(odd, tmp_path, capsys):
    """The 12 m object is refused in metres (above) and also in millimetres (1.2 cm): the size
    of a person is checked after the units, given or guessed."""
    out = tmp_path / "o"
    rc, lines = _run(["fit-scan", str(odd["house.obj"]), "--out", str(out), "--units", "mm"], capsys)
    assert rc == 2 and "not the size of a person" in lines[0] and not out.exists()


def test_a_photo_fit_without_confident_keypoints_is_refused_at_once(body_model):
    """The library path the CLI never reaches (detection stops first): fit_photo on an
    observation whose keypoints are all below the confidence threshold used to run for over
    ten minutes; it must refuse before any optimisation."""
    from humanfield.fit.photo import MIN_KEYPOINTS, fit_photo
    from humanfield.fit.photo import photo_camera
    from humanfield.observe.photo import MediapipeDetector, NoPersonError, load_photo, observe_photo

    photo = load_photo(RYOTA)
    obs = observe_photo(photo, MediapipeDetector())
    camera, _ = photo_camera(photo, None, None)
    conf = obs.confidence.copy()
    obs.confidence = conf * 0.0
    stages = []
    with pytest.raises(NoPersonError, match="keypoints are confident"):
        fit_photo(body_model, obs, camera, progress=lambda stage, f: stages.append(stage))
    keep = np.argsort(-conf)[: MIN_KEYPOINTS - 1]  # one short of enough
    obs.confidence = np.where(np.isin(np.arange(len(conf)), keep), conf, 0.0)
    with pytest.raises(NoPersonError):
        fit_photo(body_model, obs, camera, progress=lambda stage, f: stages.append(stage))
    assert stages == []  # refused before the first optimisation step
