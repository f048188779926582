"""Networks of FisheyeDistanceNet: DCNv2, ResNet encoders, super-resolution decoder, distance and pose nets."""

from .decoder import DistanceDecoder, SubPixelUpsample, icnr_
from .deform import DeformConv2d, deform_conv2d, deform_conv2d_reference
from .networks import DistanceNet, PoseNet, sigmoid_to_depth, sigmoid_to_distance
from .precision import autocast, resolve_precision, to_float32
from .resnet import ResNetEncoder, count_deformable

__all__ = [
    "deform_conv2d",
    "deform_conv2d_reference",
    "DeformConv2d",
    "ResNetEncoder",
    "count_deformable",
    "DistanceDecoder",
    "SubPixelUpsample",
    "icnr_",
    "DistanceNet",
    "PoseNet",
    "sigmoid_to_distance",
    "sigmoid_to_depth",
    "resolve_precision",
    "autocast",
    "to_float32",
]
