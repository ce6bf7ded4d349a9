"""Rebuild the shipped pose set from the shipped CMU clips.

    .venv/bin/python scripts/build_pose_set.py [--out src/humanfield/data/assets/cmu_poses.npz]

Every clip in data/mocap/cmu/bvh/<subject>/ is retargeted onto Anny's mean body
(humanfield.data.mocap.retarget) and stored frame by frame with its subject, clip and frame
index; tests/test_motion.py checks that a rebuild matches the shipped file.
"""

import argparse
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]


def main() -> int:
    from humanfield.body import load_body_model
    from humanfield.data.poses import SPLITS, build_pose_set, pose_set_path, save_pose_set

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", default=str(ROOT / "data" / "mocap" / "cmu" / "bvh"))
    ap.add_argument("--out", default=str(pose_set_path()))
    args = ap.parse_args()
    t0 = time.perf_counter()
    arrays = build_pose_set(load_body_model(), args.clips)
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_pose_set(arrays, out)
    subj = arrays["subject"]
    counts = {k: int(sum((subj == s).sum() for s in v)) for k, v in SPLITS.items()}
    print(f"wrote {out}: {len(subj)} frames of {len(set(arrays['clip']))} clips ({counts}), "
          f"{out.stat().st_size / 1e6:.1f} MB, {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
