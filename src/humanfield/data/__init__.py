"""Synthetic data with known truth (scans, point clouds) for tests and benchmarks."""
