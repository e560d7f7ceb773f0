"""Perception: instances from masks and the anatomical feature map (AFM)."""

from .afm import AnatomicalFeatureMap, class_feature, match_instances, to_probe_point
from .instances import Instance, centroids_mm, instances_from_labels, instances_from_mask

__all__ = [
    "AnatomicalFeatureMap",
    "Instance",
    "centroids_mm",
    "class_feature",
    "instances_from_labels",
    "instances_from_mask",
    "match_instances",
    "to_probe_point",
]
