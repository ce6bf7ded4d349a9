"""Rigged, skinned, animated glTF: re-read by a second library (pygltflib) and posed by our own
linear blend skinning from the file's data alone, against the body model's vertices; checked
by the Khronos glTF validator."""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import subprocess

import numpy as np
import pytest
import torch

from humanfield.body import BodyParams

ROOT = pathlib.Path(__file__).resolve().parents[1]
CLIP = ROOT / "data" / "mocap" / "cmu" / "bvh" / "131" / "131_04.bvh"
C = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # body world -> glTF axes


def _params(seed: int = 0) -> BodyParams:
    g = torch.Generator().manual_seed(seed)
    return BodyParams(0.4 * torch.randn(1, 3, generator=g), 0.25 * torch.randn(1, 103, 3, generator=g), torch.tensor([[0.2, -0.1, 0.9]]),
                      torch.rand(1, 6, generator=g), "anny")  # fmt: skip


class Glb:
    """A .glb read with pygltflib; ``accessor(i)`` decodes one accessor to numpy."""

    DTYPES = {5126: np.float32, 5123: np.uint16, 5121: np.uint8, 5125: np.uint32}
    WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}

    def __init__(self, path):
        import pygltflib

        self.g = pygltflib.GLTF2().load_binary(str(path))
        self.blob = self.g.binary_blob()

    def accessor(self, i: int) -> np.ndarray:
        a = self.g.accessors[i]
        v = self.g.bufferViews[a.bufferView]
        n = self.WIDTH[a.type]
        dt = np.dtype(self.DTYPES[a.componentType])
        start = (v.byteOffset or 0) + (a.byteOffset or 0)
        return np.frombuffer(self.blob, dtype=dt, count=a.count * n, offset=start).reshape(a.count, n)

    def locals_(self, trs: dict[int, tuple[np.ndarray, np.ndarray]] | None = None) -> np.ndarray:
        """(N, 4, 4) node-local matrices, from the nodes' TRS or ``trs`` overrides."""
        from scipy.spatial.transform import Rotation

        out = []
        for k, node in enumerate(self.g.nodes):
            t, q = trs[k] if trs and k in trs else (node.translation or [0, 0, 0], node.rotation or [0, 0, 0, 1])
            M = np.eye(4)
            M[:3, :3] = Rotation.from_quat(np.asarray(q, np.float64)).as_matrix()
            M[:3, 3] = t
            out.append(M)
        return np.stack(out)

    def skinned(self, mesh: int = 0, trs=None) -> np.ndarray:
        """The mesh's vertices posed by glTF's skinning rule from the file's data alone:
        sum_k w_k global(joint_k) inverseBind_k position (float64)."""
        local = self.locals_(trs)
        parent = {c: k for k, n in enumerate(self.g.nodes) for c in (n.children or [])}
        world = np.zeros_like(local)

        def glob(k):
            if not world[k].any():
                world[k] = local[k] if k not in parent else glob(parent[k]) @ local[k]
            return world[k]

        skin = self.g.skins[0]
        ibm = self.accessor(skin.inverseBindMatrices).astype(np.float64).reshape(-1, 4, 4).transpose(0, 2, 1)
        jm = np.stack([glob(j) for j in skin.joints]) @ ibm  # (J, 4, 4)
        prim = self.g.meshes[mesh].primitives[0]
        pos = self.accessor(prim.attributes.POSITION).astype(np.float64)
        out = np.zeros_like(pos)
        for s in range(3):
            joints = getattr(prim.attributes, f"JOINTS_{s}", None)
            if joints is None:
                continue
            j, w = self.accessor(joints).astype(np.int64), self.accessor(getattr(prim.attributes, f"WEIGHTS_{s}")).astype(np.float64)
            M = (w[..., None, None] * jm[j]).sum(1)
            out += (M[:, :3, :3] @ pos[..., None])[..., 0] + M[:, :3, 3]
        return out


def test_anny_is_linear_blend_skinning_of_its_rig(body_model):
    """The rig behind the body model reproduces its vertices exactly with every weight, and
    within known bounds with 4 or 8 per vertex (Anny uses up to 9)."""
    p = _params()
    sk = body_model.skinning(p)
    ref = body_model(p.to(dtype=torch.float64)).vertices[0]
    assert (sk.skin() - ref).norm(dim=1).max() < 1e-9
    assert (sk.skin(influences=12) - ref).norm(dim=1).max() < 1e-9
    assert (sk.skin(influences=8) - ref).norm(dim=1).max() < 3e-4
    assert (sk.skin(influences=4) - ref).norm(dim=1).max() > 1e-3  # 4 is an approximation: measured, not hidden
    assert sk.weights.shape[1] == 9 and torch.allclose(sk.weights.sum(1), torch.ones(len(sk.weights), dtype=torch.float64))


@pytest.mark.parametrize("influences", [12, 8, 4])
def test_rigged_glb_reimported_poses_to_the_body_models_vertices(body_model, tmp_path, influences):
    from humanfield.body.model import limit_influences
    from humanfield.io.gltf import write_rigged_body

    p = _params(1)
    fig = write_rigged_body(tmp_path / "b.glb", body_model, p, influences=influences)
    glb = Glb(tmp_path / "b.glb")
    got = glb.skinned()
    sk = body_model.skinning(p)
    ref = body_model(p.to(dtype=torch.float64)).vertices[0].numpy() @ C.T
    if influences == 12:  # every Anny weight (up to 9): the body model itself
        assert np.linalg.norm(got - ref, axis=1).max() < 1e-4  # 0.1 mm (float32 in the file)
    else:
        # Fewer: the body model's own blend with the same renormalised weights...
        lim = sk.skin(influences=influences).numpy() @ C.T
        assert np.linalg.norm(got - lim, axis=1).max() < 1e-4
        # ...which is the reported deviation from the full model.
        assert abs(np.linalg.norm(got - ref, axis=1).max() - fig["max_deviation_m"]) < 1e-4
    prim = glb.g.meshes[0].primitives[0]
    assert prim.attributes.COLOR_0 is not None and glb.accessor(prim.attributes.COLOR_0).shape == (len(ref), 4)
    w = glb.accessor(prim.attributes.WEIGHTS_0)
    assert w.shape == (len(ref), 4) and (getattr(prim.attributes, "JOINTS_1", None) is not None) == (influences >= 8)
    assert (getattr(prim.attributes, "JOINTS_2", None) is not None) == (influences == 12)
    assert len(glb.g.skins[0].joints) == 104 and glb.g.nodes[0].name == "root"
    idx, _ = limit_influences(sk.indices, sk.weights, influences)
    assert (glb.accessor(prim.attributes.JOINTS_0).astype(int) == idx[:, :4].numpy()).all()
    # Y up: the fitted person's head is above the feet in the file's frame.
    assert got[:, 1].max() - got[:, 1].min() > 1.0


def test_animation_keyframes_pose_the_person_like_the_model(body_model, tmp_path):
    """Every keyframe of the written animation, applied to the nodes, skins the person into the
    body model's vertices for that frame of the retargeted clip (all weights, <= 0.1 mm)."""
    from humanfield.data import mocap
    from humanfield.io.gltf import write_rigged_body

    person = _params(2)
    clip = mocap.parse_bvh(CLIP).subsample(25)
    motion = mocap.retarget(clip, body_model, shape=person.shape[0].double()).params
    fig = write_rigged_body(tmp_path / "a.glb", body_model, person, influences=12, motion=motion, fps=0.4)
    glb = Glb(tmp_path / "a.glb")
    assert len(glb.g.animations) == 1 and fig["frames"] == motion.batch_size
    anim = glb.g.animations[0]
    times = glb.accessor(anim.samplers[0].input)[:, 0]
    assert np.allclose(times, np.arange(motion.batch_size) / 0.4)
    values = {(c.target.node, c.target.path): glb.accessor(anim.samplers[c.sampler].output) for c in anim.channels}
    for k in (0, motion.batch_size - 1):
        trs = {j: (values[(j, "translation")][k], values[(j, "rotation")][k]) for j in range(104)}
        got = glb.skinned(trs=trs)
        frame = BodyParams(motion.global_orient[k : k + 1], motion.body_pose[k : k + 1], motion.transl[k : k + 1], person.shape, "anny")
        ref = body_model(frame.to(dtype=torch.float64)).vertices[0].numpy() @ C.T
        assert np.linalg.norm(got - ref, axis=1).max() < 1e-4, k


def test_dressed_surface_rides_on_the_nearest_body_weights(body_model, tmp_path):
    """The dressed mesh, skinned by its nearest body vertices' weights with its bind pose
    found by inverting that blend, is where it was at the fitted pose, and follows the body
    into another pose (it stays within its offset of the body)."""
    from scipy.spatial import cKDTree

    from humanfield.geometry.mesh import Mesh
    from humanfield.io.gltf import vertex_normals, write_rigged_body

    p = _params(3)
    out = body_model(p.to(dtype=torch.float64))
    n = torch.from_numpy(vertex_normals(out.vertices[0].numpy(), out.faces.numpy()).astype(np.float64))
    dressed = Mesh((out.vertices[0] + 0.02 * n).float(), out.faces)  # a 2 cm layer
    write_rigged_body(tmp_path / "d.glb", body_model, p, dressed=dressed, influences=12, body=False)
    glb = Glb(tmp_path / "d.glb")
    assert len(glb.g.meshes) == 1 and glb.g.meshes[0].name == "dressed"
    got = glb.skinned()
    assert np.linalg.norm(got - dressed.vertices.double().numpy() @ C.T, axis=1).max() < 1e-4
    # Another pose through the nodes: the rest pose (zero local rotations keep the bind).
    from humanfield.io.gltf import local_transforms

    sk = body_model.skinning(BodyParams(p.global_orient, torch.zeros_like(p.body_pose), p.transl, p.shape, "anny"))
    t, q = local_transforms(sk.posed_bones[0].numpy(), sk.bone_parents)
    moved = glb.skinned(trs={j: (t[j], q[j]) for j in range(104)})
    body_rest = body_model(BodyParams(p.global_orient, torch.zeros_like(p.body_pose), p.transl, p.shape, "anny").to(dtype=torch.float64)).vertices[0].numpy() @ C.T
    d, _ = cKDTree(body_rest).query(moved)
    assert np.median(d) < 0.03 and np.percentile(d, 99) < 0.06


def _validator():
    node = shutil.which("node")
    if node is None:
        # CI installs node (scripts/install.sh): there the validator must run, never be skipped.
        assert not os.environ.get("CI"), "node is missing in CI: scripts/install.sh should have installed Debian's nodejs"
        pytest.skip("node is not installed (scripts/install.sh installs it with Debian's nodejs)")
    modules = ROOT / ".tools" / "node_modules"
    assert (modules / "gltf-validator").is_dir(), "the glTF validator is missing: run scripts/install.sh (npm install --prefix .tools gltf-validator)"
    return node, modules


def _validate(path) -> dict:
    node, modules = _validator()
    r = subprocess.run([node, str(ROOT / "tests" / "gltf_validate.js"), str(path)], capture_output=True, text=True, timeout=120,
                       env={**os.environ, "NODE_PATH": str(modules)})  # fmt: skip
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_khronos_validator_accepts_rigged_animated_and_dressed_files(body_model, tmp_path):
    from humanfield.data import mocap
    from humanfield.geometry.mesh import Mesh
    from humanfield.io.gltf import write_rigged_body

    p = _params(4)
    motion = mocap.retarget(mocap.parse_bvh(CLIP).subsample(50), body_model, shape=p.shape[0].double()).params
    out = body_model(p)
    write_rigged_body(tmp_path / "b4.glb", body_model, p, influences=4)
    write_rigged_body(tmp_path / "a8.glb", body_model, p, influences=12, motion=motion, fps=0.2,
                      dressed=Mesh(out.vertices[0] * 1.01, out.faces))  # fmt: skip
    for name in ("b4.glb", "a8.glb"):
        r = _validate(tmp_path / name)
        assert r["errors"] == 0 and r["warnings"] == 0, r["messages"]
    broken = bytearray((tmp_path / "b4.glb").read_bytes())
    broken[40:60] = b"x" * 20  # inside the JSON chunk: the validator must notice
    (tmp_path / "broken.glb").write_bytes(bytes(broken))
    assert _validate(tmp_path / "broken.glb")["errors"] > 0


def test_cli_animate_writes_a_valid_animated_glb_and_refuses_bad_input(body_model, tmp_path, capsys):
    from humanfield.cli.main import main

    d = tmp_path / "fit"
    d.mkdir()
    p = _params(5)
    (d / "params.json").write_text(json.dumps({"body": p.to_dict()}))
    out = tmp_path / "anim.glb"
    assert main(["animate", str(d), "--motion", str(CLIP), "--out", str(out), "--fps", "1", "--in-place"]) == 0
    glb = Glb(out)
    assert len(glb.g.animations) == 1 and glb.g.meshes[0].name == "body"
    r = _validate(out)
    assert r["errors"] == 0 and r["warnings"] == 0, r["messages"]
    # --in-place: the first keyframe puts the root where the fit put it, facing the same way.
    anim = glb.g.animations[0]
    values = {(c.target.node, c.target.path): glb.accessor(anim.samplers[c.sampler].output) for c in anim.channels}
    root = glb.g.nodes[0]
    assert np.allclose(values[(0, "translation")][0], root.translation, atol=1e-5)
    assert abs(abs(float(np.dot(values[(0, "rotation")][0], root.rotation))) - 1.0) < 1e-5
    capsys.readouterr()
    for argv in (["animate", str(tmp_path), "--motion", str(CLIP), "--out", str(tmp_path / "x.glb")],
                 ["animate", str(d), "--motion", str(CLIP), "--out", str(tmp_path / "x.ply")],
                 ["animate", str(d), "--motion", str(d / "params.json"), "--out", str(tmp_path / "x.glb")]):  # fmt: skip
        assert main(argv) == 2
        assert len(capsys.readouterr().err.strip().splitlines()) == 1
        assert not (tmp_path / "x.glb").exists() and not (tmp_path / "x.ply").exists()
