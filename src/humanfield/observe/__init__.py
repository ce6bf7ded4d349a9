"""Evidence from the world: scans and point clouds (3D); images come with issue 5."""

from humanfield.observe.scan import (
    Observation3D,
    clean_mesh,
    estimate_normals,
    load_observation,
    points_observation,
    scan_observation,
)

__all__ = ["Observation3D", "clean_mesh", "estimate_normals", "load_observation", "points_observation", "scan_observation"]
