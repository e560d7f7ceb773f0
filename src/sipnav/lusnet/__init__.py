"""LUS-Net: the segmentation model (two attention U-Nets), its loss, data, training and inference."""

from .data import DatasetError, SegmentationDataset, load_sample, read_manifest
from .infer import Segmentation, Segmenter, default_onnx_path, default_weights_path, export_onnx, fan_bbox
from .loss import lusnet_loss
from .metrics import dice
from .model import CLASSES, AttentionUNet2d, LUSNet, LUSNetConfig
from .weights import WeightsError, interpolate_lusnet, load_lusnet, save_lusnet

__all__ = [
    "CLASSES",
    "AttentionUNet2d",
    "DatasetError",
    "LUSNet",
    "LUSNetConfig",
    "Segmentation",
    "SegmentationDataset",
    "Segmenter",
    "WeightsError",
    "default_onnx_path",
    "default_weights_path",
    "dice",
    "export_onnx",
    "fan_bbox",
    "interpolate_lusnet",
    "load_lusnet",
    "load_sample",
    "lusnet_loss",
    "read_manifest",
    "save_lusnet",
]
