"""Networks of FisheyeDistanceNet: DCNv2, ResNet encoders, super-resolution decoder, distance and pose nets."""

from .decoder import DistanceDecoder, SubPixelUpsample, icnr_
from .deform import DeformConv2d, deform_conv2d
from .networks import DistanceNet, PoseNet, sigmoid_to_depth, sigmoid_to_distance
from .resnet import ResNetEncoder, count_deformable

__all__ = [
    "deform_conv2d",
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
]
