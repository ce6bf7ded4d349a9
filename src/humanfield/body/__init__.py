"""The body layer: parameters, the BodyModel interface (Anny by default), keypoints, parts,
per-vertex semantics and a sampler of plausible random bodies."""

from humanfield.body.keypoints import BLAZEPOSE33_NAMES, COCO17_NAMES, COCO_FEET_NAMES
from humanfield.body.model import AnnyBody, BodyModel, load_body_model, standing_height
from humanfield.body.output import BodyOutput
from humanfield.body.params import BodyParams
from humanfield.body.parts import PART_COLORS, PART_NAMES
from humanfield.body.sampler import SamplerConfig, sample_bodies

__all__ = [
    "AnnyBody",
    "BodyModel",
    "BodyOutput",
    "BodyParams",
    "SamplerConfig",
    "sample_bodies",
    "load_body_model",
    "standing_height",
    "PART_NAMES",
    "PART_COLORS",
    "COCO17_NAMES",
    "COCO_FEET_NAMES",
    "BLAZEPOSE33_NAMES",
]
