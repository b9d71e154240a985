"""Fruitlet detection + segmentation backends: one abstract resource, chosen from :data:`SEGMENTATION_BACKENDS`.

Every backend turns a rectified left image (plus its disparity, the rig and the capture's
cluster tag) into :class:`~smallcrop_pipelines.fruitlets.detections.FruitletDetection` records:
one mask per fruitlet with a score in [0, 1] and a cluster / non-cluster class.

* :class:`ClassicalSegmenter` (default): colour, shape and stereo cues
  (:mod:`smallcrop_pipelines.fruitlets.classical`); works on the project's simulated images.
* :class:`MaskRCNNSegmenter` (``maskrcnn``): a torchvision Mask R-CNN trained by the ``segmentation_model`` asset from
  COCO-format labels, or user-trained weights (:mod:`smallcrop_pipelines.segmentation.maskrcnn`).
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import dagster as dg
import numpy as np
from pydantic import Field, PrivateAttr

from smallcrop_pipelines.capture.rig import StereoRig, linear_rgb
from smallcrop_pipelines.fruitlets.detections import FruitletDetection
from smallcrop_pipelines.fruitlets.tags import TagDetection
from smallcrop_pipelines.fruitlets.views import segment_crop


class FruitletSegmenter(dg.ConfigurableResource, ABC):
    """Detector + instance segmenter of fruitlets.

    With ``right_view`` (the default) the ``fruitlet_masks`` asset also segments the right image
    around the tagged cluster, for a second outline of each fruit to size
    (:mod:`~smallcrop_pipelines.fruitlets.views`); ``right_view=False`` sizes from the left image
    only, as the thesis does."""

    right_view: bool = Field(
        default=True,
        description="Also segment the right image around the tagged cluster: a fruit hidden in the "
        "left image is sized from the right one, a fruit seen in both from the mean.",
    )

    @abstractmethod
    def segment(
        self, image: np.ndarray, disparity: np.ndarray, rig: StereoRig, tag: TagDetection
    ) -> list[FruitletDetection]:
        """Fruitlet detections of one capture.

        Args:
            image: (H, W, 3) uint8 RGB rectified left image of the rig's size.
            disparity: (H, W) float32 left disparity in px, NaN where invalid.
            rig: the rectified rig.
            tag: the capture's cluster tag (in-cluster fruitlets hang beside it).

        Returns:
            Detections, best score first; masks do not overlap.
        """

    def segment_region(
        self,
        image: np.ndarray,
        disparity: np.ndarray,
        rig: StereoRig,
        tag: TagDetection,
        region: tuple[int, int, int, int],
    ) -> list[FruitletDetection]:
        """Fruitlet detections inside ``region`` (``x0, y0, x1, y1``) of an image, in whole-image
        pixels (the right view's, :mod:`~smallcrop_pipelines.fruitlets.views`). This default
        segments the crop (:func:`~smallcrop_pipelines.fruitlets.views.segment_crop`): right for a
        backend whose scales come from the rig and the disparity."""
        return segment_crop(self.segment, image, disparity, rig, tag, region)

    @abstractmethod
    def describe(self) -> dict[str, Any]:
        """JSON-able description for run metadata; ``"name"`` is the registry key."""


def check_inputs(image: np.ndarray, disparity: np.ndarray, rig: StereoRig) -> None:
    """Raise ValueError unless ``image`` and ``disparity`` have the rig's size and dtypes."""
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image must be (H, W, 3) uint8 RGB (got {image.dtype} {image.shape})")
    if image.shape[:2] != (rig.height, rig.width) or disparity.shape != (rig.height, rig.width):
        raise ValueError(
            f"image {image.shape[:2]} and disparity {disparity.shape} must both be the rig's "
            f"({rig.height}, {rig.width})"
        )


class ClassicalSegmenter(FruitletSegmenter):
    """Blob detection at physical scales + star-shaped boundaries + 3-D cluster grouping
    (:func:`~smallcrop_pipelines.fruitlets.classical.segment_fruitlets`). Its detections carry
    their unoccluded outline as ``fit_points`` for the sizing stage. It segments
    :func:`~smallcrop_pipelines.capture.rig.linear_rgb` of the image, by the rig's ``encoding``
    (its colour and shading cues assume values proportional to the light)."""

    min_diameter_mm: float = Field(default=3.0, description="Smallest fruitlet diameter searched (mm).")
    max_diameter_mm: float = Field(default=40.0, description="Largest fruitlet diameter searched (mm).")
    min_score: float = Field(default=0.35, description="Detections scoring below this are dropped.")
    cluster_link_m: float = Field(
        default=0.025, description="Fruit centres closer than this (m) belong to one cluster."
    )

    def params(self):
        from smallcrop_pipelines.fruitlets.classical import ClassicalParams

        return ClassicalParams(
            min_diameter_mm=self.min_diameter_mm,
            max_diameter_mm=self.max_diameter_mm,
            min_score=self.min_score,
            cluster_link_m=self.cluster_link_m,
        )

    def segment(
        self, image: np.ndarray, disparity: np.ndarray, rig: StereoRig, tag: TagDetection
    ) -> list[FruitletDetection]:
        from smallcrop_pipelines.fruitlets.classical import segment_fruitlets

        check_inputs(image, disparity, rig)
        light = linear_rgb(image, rig.encoding)  # its cues assume values proportional to the light
        return [f.detection for f in segment_fruitlets(light, disparity, rig, tag, self.params())]

    def describe(self) -> dict[str, Any]:
        import dataclasses

        return {"name": "classical", "right_view": self.right_view, **dataclasses.asdict(self.params())}


class MaskRCNNSegmenter(FruitletSegmenter):
    """A torchvision Mask R-CNN (:mod:`smallcrop_pipelines.segmentation.maskrcnn`) from a weight file.

    The file is what the ``segmentation_model`` asset writes (or
    :func:`~smallcrop_pipelines.segmentation.maskrcnn.save_weights` for your own training): a
    plain state dict plus its architecture, checked against its recorded sha256 and loaded with
    ``torch.load(weights_only=True)`` once per run (in ``setup_for_execution``, or at the first
    ``segment`` outside a run). A missing, corrupt or altered file is an
    :class:`~smallcrop_pipelines.errors.InputError` naming it.

    Only the left image is used (not the disparity). Pixels of the cluster tag's printed square
    are removed from every mask; a detection that keeps less than half its pixels after that and
    after better-scored masks took theirs is dropped.
    """

    weights_path: str = Field(description="Weight file of the segmentation_model asset (or save_weights).")
    score_threshold: float = Field(default=0.5, description="Detections scored below this are dropped.")
    device: str = Field(
        default="auto", description="torch device: 'auto' (cuda when available, else cpu), 'cpu', 'cuda:0'..."
    )

    _loaded: Any = PrivateAttr(default=None)

    def setup_for_execution(self, context: dg.InitResourceContext) -> None:
        self._load()

    def _load(self) -> Any:
        if self._loaded is None:
            from smallcrop_pipelines.segmentation.maskrcnn import load_weights, resolve_device

            self._loaded = load_weights(self.weights_path, device=resolve_device(self.device))
        return self._loaded

    def segment(
        self, image: np.ndarray, disparity: np.ndarray, rig: StereoRig, tag: TagDetection
    ) -> list[FruitletDetection]:
        from smallcrop_pipelines.fruitlets.tags import tag_mask
        from smallcrop_pipelines.segmentation.maskrcnn import predict

        check_inputs(image, disparity, rig)
        loaded = self._load()
        return predict(
            loaded.model,
            image,
            score_threshold=self.score_threshold,
            exclude=tag_mask(tag, image.shape[:2]),
        )

    def segment_region(
        self,
        image: np.ndarray,
        disparity: np.ndarray,
        rig: StereoRig,
        tag: TagDetection,
        region: tuple[int, int, int, int],
    ) -> list[FruitletDetection]:
        """The whole image segmented, the detections whose box centre lies in ``region`` kept:
        the network resizes its input to a fixed size, so a crop would show it the fruit larger
        than it learned them."""
        x0, y0, x1, y1 = region
        kept = []
        for det in self.segment(image, disparity, rig, tag):
            bx0, by0, bx1, by1 = det.box_xyxy
            if x0 <= 0.5 * (bx0 + bx1) < x1 and y0 <= 0.5 * (by0 + by1) < y1:
                kept.append(det)
        return kept

    def describe(self) -> dict[str, Any]:
        import torch
        import torchvision

        loaded = self._load()
        return {
            "name": "maskrcnn",
            "weights_path": self.weights_path,
            "sha256": loaded.file_sha256,
            "content_sha256": loaded.content_sha256,
            "device": str(next(loaded.model.parameters()).device),
            "score_threshold": self.score_threshold,
            "right_view": self.right_view,
            "arch": loaded.arch.to_dict(),
            "torch": torch.__version__,
            "torchvision": torchvision.__version__,
        }


#: Backends by the name used in resource presets (``segmentation: {kind: ..., config: {...}}``).
SEGMENTATION_BACKENDS: dict[str, type[FruitletSegmenter]] = {
    "classical": ClassicalSegmenter,
    "maskrcnn": MaskRCNNSegmenter,
}
