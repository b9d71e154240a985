"""Fruitlet sizing (thesis ch. 5): cluster tags, detection and segmentation, ellipse sizing, association.

Pure algorithms (arrays in, arrays out, no Dagster): :mod:`.tags` (AprilTag cluster ids),
:mod:`.detections` (the detection record every segmentation backend returns),
:mod:`.classical` (the classical detector/segmenter), :mod:`.sizing` (ellipse fit and
``diameter_mm``), :mod:`.association` (cross-day matching baseline).
"""
