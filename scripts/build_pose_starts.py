"""Rebuild the fitters' starting poses from the shipped pose set (training subjects only).

    .venv/bin/python scripts/build_pose_starts.py [--out src/humanfield/data/assets/pose_starts.npz]

humanfield.data.poses.build_pose_starts: farthest-point sampling of root-relative joint
positions, each pick snapped to the medoid of its neighbours; tests/test_fit.py checks that a
rebuild matches the shipped file.
"""

import argparse
import pathlib
import time

import numpy as np


def main() -> int:
    from humanfield.body import load_body_model
    from humanfield.data.poses import build_pose_starts, pose_starts_path

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(pose_starts_path()))
    ap.add_argument("--count", type=int, default=12)
    args = ap.parse_args()
    t0 = time.perf_counter()
    arrays = build_pose_starts(load_body_model(), count=args.count)
    out = pathlib.Path(args.out)
    np.savez_compressed(out, **arrays)
    for c, f, m, k in zip(arrays["clip"], arrays["frame"], arrays["mirrored"], arrays["kind"]):
        print(f"  {k:12s} {c} frame {f}{' (mirrored)' if m else ''}")
    print(f"wrote {out}: {len(arrays['subject'])} starts in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
