"""Learned models: imGHUM (a network for every body and pose)."""

from humanfield.models.imghum import ImGHUM, ImGHUMConfig, Skeleton, build_imghum, skeleton_from_params

__all__ = ["ImGHUM", "ImGHUMConfig", "Skeleton", "build_imghum", "skeleton_from_params"]
