"""What a body model returns."""

from __future__ import annotations

import dataclasses

import torch


@dataclasses.dataclass
class BodyOutput:
    """Posed bodies of a batch.

    Attributes:
        vertices: (B, V, 3) metres, world frame (Z up, facing -Y).
        faces: (F, 3) long, counter-clockwise seen from outside (outward normals).
        joints: (B, J + 1, 3) joint (bone head) positions, root first, metres.
        keypoints: name of a keypoint set -> (B, K, 3) positions (metres); see ``keypoint_names``.
        keypoint_names: name of a keypoint set -> its K keypoint names.
        semantics: (V, 3) per-vertex semantics code in [0, 1]^3 (canonical rest-pose position of
            the vertex on the mean body, normalised per axis; DeepHuman eq. 1).
        part: (V,) long per-vertex body-part label, indexing ``part_names``.
        part_names: names of the parts.
        bone_transforms: (B, J + 1, 4, 4) world transforms of the bones (root first; rotation
            columns are the bone's axes, y along the bone; translation its head), or None for
            models without a skeleton.
    Vertices, joints and keypoints are differentiable with respect to every ``BodyParams`` field.
    """

    vertices: torch.Tensor
    faces: torch.Tensor
    joints: torch.Tensor
    keypoints: dict[str, torch.Tensor]
    keypoint_names: dict[str, list[str]]
    semantics: torch.Tensor
    part: torch.Tensor
    part_names: list[str]
    bone_transforms: torch.Tensor | None = None

    @property
    def batch_size(self) -> int:
        return self.vertices.shape[0]

    def keypoint(self, set_name: str, name: str) -> torch.Tensor:
        """(B, 3) position of one named keypoint of a set."""
        return self.keypoints[set_name][:, self.keypoint_names[set_name].index(name)]
