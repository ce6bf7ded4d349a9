"""Rendering any ``Field``: sphere-traced images, differentiable silhouettes, pictures."""

from humanfield.render.trace import RenderResult, render, sphere_trace, ray_box
from humanfield.render.silhouette import soft_silhouette

__all__ = ["RenderResult", "render", "sphere_trace", "ray_box", "soft_silhouette"]
