"""Fitting bodies to evidence: objective terms, staged solvers, pipelines."""

from humanfield.fit.scan import FitConfig, FitResult, fit_body, frame_candidates, guess_units

__all__ = ["FitConfig", "FitResult", "fit_body", "frame_candidates", "guess_units"]
