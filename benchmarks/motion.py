"""Real-motion benchmarks (issue 12): BVH forward kinematics against bvhio, retargeting limb
directions over every shipped clip, the learned pose prior on held-out subjects, and the
training-data engine's throughput. Issue 37: every shipped clip in every rig convention (rigs)
and the import of a 10-minute 120 fps clip (import-speed).

    .venv/bin/python benchmarks/motion.py [--only fk retarget prior engine rigs import-speed] [--batches 20]

Prints one line per figure and writes benchmarks/results/motion.json (kept for the cases not
rerun).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import platform
import sys
import time

import numpy as np
import torch

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
CLIPS = ROOT / "data" / "mocap" / "cmu" / "bvh"
OUT = ROOT / "benchmarks" / "results" / "motion.json"


def case_fk() -> dict:
    """Every joint of every 10th frame of every clip, our FK against bvhio's, in metres."""
    import bvhio

    from humanfield.data import mocap

    worst, n = 0.0, 0
    t0 = time.perf_counter()
    for path in sorted(CLIPS.glob("*/*.bvh")):
        clip = mocap.parse_bvh(path)
        _, p = mocap.forward_kinematics(clip)
        root = bvhio.readAsHierarchy(str(path))
        joints = [(j.Name, j) for j, _, _ in root.layout()]
        for frame in range(0, clip.num_frames, 10):
            root.loadPose(frame)
            for name, j in joints:
                worst = max(worst, float(np.abs(np.array(list(j.PositionWorld)) - p[frame, clip.index(name)]).max()))
                n += 1
    return {"case": "fk-vs-bvhio", "joint_positions": n, "max_error_m": worst * mocap.CMU_UNIT_M, "target_m": 1e-6,
            "seconds": round(time.perf_counter() - t0, 1)}  # fmt: skip


def case_retarget(model) -> dict:
    """Anny's limb bones (upper arm, forearm, thigh, shin, foot; both sides) against the clip's,
    every frame of every shipped clip, the mean body."""
    from test_motion import limb_direction_errors

    from humanfield.data import mocap

    errs, per_clip = [], {}
    t0 = time.perf_counter()
    for path in sorted(CLIPS.glob("*/*.bvh")):
        clip = mocap.parse_bvh(path)
        motion = mocap.retarget(clip, model)
        e = limb_direction_errors(model, clip, motion)
        errs.append(e.reshape(-1))
        per_clip[path.stem] = round(float(e.mean()), 4)
    e = np.concatenate(errs)
    return {"case": "retarget-limb-directions", "bones": int(e.size), "mean_deg": float(e.mean()), "p95_deg": float(np.percentile(e, 95)),
            "max_deg": float(e.max()), "target": "mean <= 3 deg, p95 <= 8 deg", "seconds": round(time.perf_counter() - t0, 1),
            "per_clip_mean_deg": per_clip}  # fmt: skip


def case_prior(model) -> dict:
    from humanfield.models.pose_prior import evaluate_pose_prior, load_pose_prior

    prior = load_pose_prior(model)
    rows = {s: evaluate_pose_prior(model, prior, s) for s in ("val", "test")}
    return {"case": "pose-prior", "checkpoint": prior.info.get("config"), "train_seconds": prior.info.get("seconds"),
            "val": rows["val"], "test": rows["test"], "target": "AUC >= 0.95, MPJPE <= 25 mm"}  # fmt: skip


def _throughput(model, outputs: tuple[str, ...], batches: int, batch_size: int, workers: int) -> dict:
    from humanfield.data.engine import EngineConfig, EngineDataset, TrainingDataEngine

    cfg = EngineConfig(outputs=outputs, batch_size=batch_size)
    # Steady state: the clock starts when every worker has delivered its first batch (model
    # load, kernel compilation) and counts the batches after those. With prefetch_factor 1 at
    # most one further batch per worker can be ready by then, so the rate is overstated by at
    # most workers / batches.
    ds = EngineDataset(lambda: TrainingDataEngine(model, cfg, seed=0), batches=batches + workers)
    loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=workers, prefetch_factor=1 if workers else None)
    it = iter(loader)
    for _ in range(workers):
        next(it)
    t0 = time.perf_counter()
    n = 0
    for b in it:
        n += b["global_orient"].shape[0]
    dt = time.perf_counter() - t0
    return {"outputs": list(outputs), "examples": n, "seconds": round(dt, 2), "examples_per_s": round(n / dt, 1),
            "workers": workers, "batch_size": batch_size, "image": [cfg.width, cfg.height], "volume": list(cfg.volume_shape)}  # fmt: skip


def case_engine(model, batches: int) -> dict:
    torch.set_num_threads(1)
    light = _throughput(model, ("mask", "keypoints"), batches, 64, 2)
    heavy = _throughput(model, ("mask", "keypoints", "semantic_volume", "occupancy"), batches, 8, 2)
    maps = _throughput(model, ("mask", "keypoints", "heatmaps", "depth", "normals", "semantic_map", "image"), batches, 32, 2)
    return {"case": "engine-throughput", "mask_keypoints_128": light, "with_volumes_128x192x128": heavy, "all_2d_maps_128": maps,
            "target": ">= 100 examples/s mask + keypoints at 128^2; >= 5 examples/s with the volumes"}  # fmt: skip


def case_rigs(model, step: int = 4) -> dict:
    """Every shipped clip (every ``step``-th frame) written in every convention and variant
    (tests/test_rigs.py's list), imported, against the original's import: the mean and worst
    angle between Anny's limb directions; and the Blender-written files against their sources."""
    from test_rigs import FIXTURES, _pose_error, angles, limb_dirs, variants

    from humanfield.data import mocap, motion_files

    per: dict[str, list[float]] = {}
    worst: dict[str, float] = {}
    t0 = time.perf_counter()
    paths = sorted(CLIPS.glob("*/*.bvh"))
    for path in paths:
        clip = mocap.parse_bvh(path).subsample(step)
        ref = limb_dirs(model, mocap.retarget(clip, model, ground=False).params)
        for key, (v, _) in variants(clip).items():
            e = angles(limb_dirs(model, mocap.retarget(v, model, ground=False).params), ref)
            per.setdefault(key, []).append(float(e.mean()))
            worst[key] = max(worst.get(key, 0.0), float(e.max()))
    files = {}
    for fixture, source in (("walk_blender.fbx", "walk.bvh"), ("walk_blender.glb", "walk.bvh"), ("mixamo_apose_blender.fbx", "mixamo_apose_source.bvh")):
        got = mocap.retarget(motion_files.read_motion(FIXTURES / fixture), model, ground=False).params
        ref = mocap.retarget(mocap.parse_bvh(FIXTURES / source), model, ground=False).params
        e = _pose_error(model, got, ref)
        files[fixture] = {"mean_deg": float(e.mean()), "max_deg": float(e.max())}
    return {"case": "rigs", "clips": len(paths), "seconds": time.perf_counter() - t0,
            "variants": {k: {"mean_deg": float(np.mean(v)), "max_deg": worst[k]} for k, v in per.items()}, "blender_files": files}  # fmt: skip


def case_import_speed(model, minutes: float = 10.0, fps: int = 120) -> dict:
    """A clip of ``minutes`` at ``fps`` (a real CMU walk, 35_01, repeated) written as BVH and
    imported: parse, retarget, ground (the lowest skin point over every frame), save."""
    import dataclasses
    import tempfile

    from humanfield.data import mocap

    base = mocap.parse_bvh(CLIPS / "35" / "35_01.bvh")
    T = int(minutes * 60 * fps)
    clip = dataclasses.replace(base, motion=np.tile(base.motion, (T // base.num_frames + 1, 1))[:T], frame_time=1.0 / fps)
    with tempfile.TemporaryDirectory() as tmp:
        path = pathlib.Path(tmp) / "long.bvh"
        path.write_text(mocap.format_bvh(clip, precision=4))
        mocap.retarget(base, model)  # warm: the model's kernels and caches, as in a running session
        t = {"start": time.perf_counter()}
        parsed = mocap.parse_bvh(path)
        t["parse"] = time.perf_counter()
        motion = mocap.retarget(parsed, model, ground=False)
        t["retarget"] = time.perf_counter()
        low = mocap.lowest_point(model, motion.params)
        motion.params.transl[:, 2] -= low
        t["ground"] = time.perf_counter()
        mocap.save_motion(motion, pathlib.Path(tmp) / "long.npz")
        t["save"] = time.perf_counter()
        mb = path.stat().st_size / 1e6
    keys = list(t)
    stages = {k: t[k] - t[keys[i - 1]] for i, k in enumerate(keys) if i}
    return {"case": "import-speed", "frames": T, "fps": fps, "bvh_mb": mb, "seconds": t["save"] - t["start"],
            "stages_s": stages, "torch_threads": torch.get_num_threads()}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", choices=["fk", "retarget", "prior", "engine", "rigs", "import-speed"])
    ap.add_argument("--batches", type=int, default=20)
    args = ap.parse_args()
    from humanfield.body import load_body_model

    model = load_body_model()
    todo = args.only or ["fk", "retarget", "prior", "engine"]
    old = json.loads(OUT.read_text()).get("rows", []) if OUT.exists() else []
    rows = []
    for name in todo:
        r = {"fk": case_fk, "retarget": lambda: case_retarget(model), "prior": lambda: case_prior(model),
             "engine": lambda: case_engine(model, args.batches), "rigs": lambda: case_rigs(model),
             "import-speed": lambda: case_import_speed(model)}[name]()  # fmt: skip
        rows.append(r)
        print(json.dumps({k: v for k, v in r.items() if k not in ("per_clip_mean_deg", "variants")}), flush=True)
        for key, v in r.get("variants", {}).items():
            print(f"  {key:24s} mean {v['mean_deg']:.3f} deg, worst {v['max_deg']:.3f} deg", flush=True)
    fresh = {r["case"] for r in rows}
    meta = {"python": platform.python_version(), "torch": torch.__version__, "cpus": __import__("os").cpu_count(), "machine": platform.machine()}
    OUT.write_text(json.dumps({"meta": meta, "rows": [r for r in old if r["case"] not in fresh] + rows}, indent=1))
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
