"""docs/images/animate_ryota.png: the example photo's person moved by a CMU clip.

    .venv/bin/humanfield reconstruct examples/ryota.png --out ryota/
    .venv/bin/python scripts/animate_picture.py ryota/ data/mocap/cmu/bvh/02/02_05.bvh

Runs `humanfield animate` (12 weights, so the file's skinning is the body model's own,
tested to < 0.1 mm), then draws six of the file's keyframes, posed from the file: its node
rotations and translations and its skin, with the dressed surface.
"""

from __future__ import annotations

import pathlib
import subprocess
import sys
import tempfile

import numpy as np


def main() -> None:
    import pygltflib
    import torch
    from scipy.spatial.transform import Rotation

    from humanfield.io import save_image
    from humanfield.render.images import shaded_picture, strip
    from humanfield.render.raster import render_mesh
    from humanfield.render.views import view_cameras
    from humanfield.fields import MeshField

    folder, clip = sys.argv[1], sys.argv[2]
    out = pathlib.Path(sys.argv[3] if len(sys.argv) > 3 else "docs/images/animate_ryota.png")
    glb_path = pathlib.Path(tempfile.mkdtemp()) / "anim.glb"
    subprocess.run([sys.executable, "-m", "humanfield.cli.main", "animate", folder, "--motion", clip, "--out", str(glb_path),
                    "--fps", "10", "--influences", "12", "--in-place"], check=True)  # fmt: skip
    g = pygltflib.GLTF2().load_binary(str(glb_path))
    blob = g.binary_blob()
    dt = {5126: np.float32, 5123: np.uint16, 5125: np.uint32}
    width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4, "MAT4": 16}

    def acc(i):
        a = g.accessors[i]
        v = g.bufferViews[a.bufferView]
        return np.frombuffer(blob, dt[a.componentType], a.count * width[a.type], (v.byteOffset or 0) + (a.byteOffset or 0)).reshape(a.count, -1)

    anim = g.animations[0]
    vals = {(c.target.node, c.target.path): acc(anim.samplers[c.sampler].output) for c in anim.channels}
    T = len(acc(anim.samplers[0].input))
    J = len(g.skins[0].joints)
    parent = {c: k for k, n in enumerate(g.nodes) for c in (n.children or [])}
    ibm = acc(g.skins[0].inverseBindMatrices).astype(np.float64).reshape(-1, 4, 4).transpose(0, 2, 1)
    frames = np.linspace(0, T - 1, 6).round().astype(int)
    to_z_up = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # glTF's Y up back to the body world's Z up
    meshes = []
    for k in frames:
        world = np.zeros((J, 4, 4))
        for j in range(J):
            M = np.eye(4)
            M[:3, :3] = Rotation.from_quat(vals[(j, "rotation")][k]).as_matrix()
            M[:3, 3] = vals[(j, "translation")][k]
            world[j] = M if j not in parent else world[parent[j]] @ M
        jm = world @ ibm
        posed = []
        for mesh in g.meshes:
            pr = mesh.primitives[0]
            pos = acc(pr.attributes.POSITION).astype(np.float64)
            v = np.zeros_like(pos)
            for s in range(3):
                jj = getattr(pr.attributes, f"JOINTS_{s}", None)
                if jj is None:
                    continue
                w = acc(getattr(pr.attributes, f"WEIGHTS_{s}")).astype(np.float64)
                A = (w[..., None, None] * jm[acc(jj).astype(np.int64)]).sum(1)
                v += (A[:, :3, :3] @ pos[..., None])[..., 0] + A[:, :3, 3]
            posed.append((torch.from_numpy(v @ to_z_up.T).float(), torch.from_numpy(acc(pr.indices).reshape(-1, 3).astype(np.int64))))
        meshes.append(posed[-1])  # the dressed surface when present (drawn last in the file)
    allv = torch.cat([m[0] for m in meshes])
    cams = view_cameras(MeshField(allv, meshes[0][1][:1]), [20.0], width=220, height=330, margin=0.05)
    row = [shaded_picture(render_mesh(v, f, cams), 0, colour=(170, 190, 170)) for v, f in meshes]
    save_image(strip(row, gap=6), out)
    print(f"wrote {out}: frames {frames.tolist()} of {T}")


if __name__ == "__main__":
    main()
