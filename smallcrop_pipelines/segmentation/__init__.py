"""Learned fruitlet detection + instance segmentation (pure code: torch/torchvision, no Dagster).

Modules (import them directly; this package imports nothing heavy):

* :mod:`~smallcrop_pipelines.segmentation.coco` — COCO instance-segmentation JSON: read, write,
  RLE and polygon masks; the two categories ``fruitlet_cluster`` (1) and ``fruitlet_other`` (2).
* :mod:`~smallcrop_pipelines.segmentation.maskrcnn` — a torchvision Mask R-CNN (no pretrained
  weights, nothing downloaded): architecture, training loop, prediction to
  :class:`~smallcrop_pipelines.fruitlets.detections.FruitletDetection`, checksummed weight files.
* :mod:`~smallcrop_pipelines.segmentation.evaluate` — detection precision / recall by mask IoU.
"""
