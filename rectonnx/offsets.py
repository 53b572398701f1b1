"""The public face of the RectConv kernel geometry (geometry/kernels.py): `sample_points`
gives the rectified taps of kernels centred anywhere in a camera image, `layer_offsets`
one layer's DeformConv offsets."""

from .geometry.kernels import ConvGeometry, LayerOffsets, layer_offsets, sample_points

__all__ = ["ConvGeometry", "LayerOffsets", "layer_offsets", "sample_points"]
