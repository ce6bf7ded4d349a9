"""Fields: the ``Field`` interface and its implementations."""

from humanfield.fields.base import Field, FieldSample, SphereField
from humanfield.fields.mesh_field import MeshField
from humanfield.fields.neural import NeuralField

__all__ = ["Field", "FieldSample", "MeshField", "NeuralField", "SphereField"]
