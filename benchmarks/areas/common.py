"""Shared pieces of the benchmark areas: the bodies every area measures on, timing, paths."""

from __future__ import annotations

import pathlib
import time

import torch


def _bodies(model, seed: int, poses: str = "uniform", count: int = 1):
    """Benchmark bodies: "uniform" (the hand-set sampler; the cases as first published) or
    "mocap" (held-out test-subject mocap poses, population shapes; case names end in -mocap)."""
    from humanfield.body import sample_bodies

    if poses == "uniform":
        return sample_bodies(model, count, seed=seed)
    from humanfield.data.poses import sample_people

    return sample_people(model, count, seed=seed, poses="mocap", split="test", yaw_range=0.0)


def _suffix(poses: str) -> str:
    return "" if poses == "uniform" else f"-{poses}"


def _body_field(seed: int = 0, poses: str = "uniform"):
    from humanfield.body import load_body_model
    from humanfield.fields import MeshField

    model = load_body_model()
    with torch.no_grad():
        out = model(_bodies(model, seed, poses))
    return MeshField.from_body(out), out


def _median_time(fn, reps: int = 5) -> float:
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return sorted(times)[len(times) // 2]


RESULTS = pathlib.Path(__file__).resolve().parents[1] / "results"


TESTDATA = pathlib.Path(__file__).resolve().parents[3] / "shared" / "testdata"
