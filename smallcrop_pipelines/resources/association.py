"""Cross-day fruitlet associators: one abstract resource, chosen from :data:`ASSOCIATION_BACKENDS`.

An associator matches the fruitlets of an earlier and a later capture of the same cluster tag
(:class:`~smallcrop_pipelines.fruitlets.association.CaptureObservation`); the ``fruitlet_tracks``
asset turns its pairwise matches into tracks with
:func:`~smallcrop_pipelines.fruitlets.association.build_tracks`.

* :class:`HungarianAssociator`: minimum-distance matching of tag-relative 3-D centres with a gate,
  then the fruit left paired by reprojection (one's centre within two radii of the other's
  silhouette centre).
* :class:`AttentionalAssociator` (``gnn``): the attentional graph neural network of thesis §5.2.4
  (:mod:`smallcrop_pipelines.association`), with the project's shipped weights by default; by
  default (``baseline+gnn`` in the benchmark) after the Hungarian baseline: its pairs (8 mm gate,
  then its reprojection stage) are accepted first (``anchors: fill``) and the network pairs the
  detections left, within :data:`~smallcrop_pipelines.association.FILL_GATE_M`.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Any, ClassVar, Literal

import dagster as dg
from pydantic import Field

from smallcrop_pipelines.association import DEFAULT_MATCH_THRESHOLD as DEFAULT_GNN_THRESHOLD
from smallcrop_pipelines.association import DEFAULT_PAIR_RULE, FILL_GATE_M
from smallcrop_pipelines.association import DEFAULT_WEIGHTS as DEFAULT_GNN_WEIGHTS
from smallcrop_pipelines.fruitlets.association import (
    DEFAULT_GATE_M,
    REPROJECTION_TOLERANCE,
    CaptureObservation,
    hungarian_match,
)
from smallcrop_pipelines.fruitlets.detections import FruitletDetection
from smallcrop_pipelines.fruitlets.tags import TagDetection


class FruitletAssociator(dg.ConfigurableResource, ABC):
    """Matches fruitlets of two captures of one cluster."""

    #: True when :meth:`match` needs the observations' image, disparity and rig.
    needs_pixels: ClassVar[bool] = False

    @abstractmethod
    def match(self, previous: CaptureObservation, current: CaptureObservation) -> list[tuple[int, int]]:
        """One-to-one pairs (detection id in ``previous``, detection id in ``current``)."""

    @abstractmethod
    def describe(self) -> dict[str, Any]:
        """JSON-able description for run metadata; ``"name"`` is the registry key."""

    def pixel_window(
        self, detections: Sequence[FruitletDetection], tag: TagDetection | None, shape: tuple[int, int]
    ) -> tuple[int, int, int, int] | None:
        """For associators that need pixels: the part ``(x0, y0, x1, y1)`` of a capture of
        ``shape`` (H, W) that :meth:`match` looks at, so that only it is read; None: all of it."""
        return None


class HungarianAssociator(FruitletAssociator):
    """Hungarian matching of fruit centres in the tag frame, with a distance gate (the baseline)."""

    gate_m: float = Field(
        default=DEFAULT_GATE_M, description="Centres farther apart than this (metres, tag frame) never match."
    )
    in_cluster_only: bool = Field(
        default=False,
        description=(
            "Match only detections classified in the tagged cluster. Off by default: the tag-frame "
            "position tells fruit apart, and a fruit misclassified on one day would lose its track."
        ),
    )

    reprojection_tolerance: float | None = Field(
        default=REPROJECTION_TOLERANCE,
        gt=0.0,
        description=(
            "Second stage for the fruit the 3-D gate left unmatched: pair them where one's centre, "
            "projected into the other capture, lies within this many radii of the other's "
            "mask centroid (1 = inside its silhouette; 2, the default, is where a touching "
            "neighbour's centre lies). For fruit whose stereo depth failed in one capture. null: the "
            "3-D stage alone."
        ),
    )

    def match(self, previous: CaptureObservation, current: CaptureObservation) -> list[tuple[int, int]]:
        return hungarian_match(
            previous,
            current,
            gate_m=self.gate_m,
            in_cluster_only=self.in_cluster_only,
            reprojection_tolerance=self.reprojection_tolerance,
        )

    def describe(self) -> dict[str, Any]:
        return {
            "name": "hungarian",
            "gate_m": self.gate_m,
            "in_cluster_only": self.in_cluster_only,
            "reprojection_tolerance": self.reprojection_tolerance,
        }


class AttentionalAssociator(FruitletAssociator):
    """The attentional graph neural network associator (thesis §5.2.4): looks at the pixels.

    Loads its weights once per process (checksum checked, ``torch.load(weights_only=True)``);
    torch is imported only when it first matches.
    """

    needs_pixels: ClassVar[bool] = True

    weights: str = Field(
        default=str(DEFAULT_GNN_WEIGHTS),
        description="Weights file written by the association_model asset (a .sha256 file beside it).",
    )
    match_threshold: float = Field(
        default=DEFAULT_GNN_THRESHOLD,
        ge=0.0,
        lt=1.0,
        description="Mutual best pairs whose assignment probability is above this are matched.",
    )
    pair_rule: Literal["either", "both", "all"] = Field(
        default=DEFAULT_PAIR_RULE,
        description=(
            "Which mutual-best pairs are kept: 'all' (any class, the default: detectors' cluster classes "
            "are often wrong), 'either' (one detection in the cluster), 'both' (the thesis's rule)."
        ),
    )
    gate_m: float = Field(
        default=FILL_GATE_M,
        ge=0.0,
        description=(
            "The network's pairs whose tag-frame centres are farther apart never match (metres; 0: no "
            "gate). The default suits the default anchors; with anchors 'off', 0.03 was the network's own."
        ),
    )
    anchors: Literal["off", "fill", "veto"] = Field(
        default="fill",
        description=(
            "Geometric anchors: the Hungarian pairs within anchor_gate_m. 'fill' (the default): "
            "accepted first, with the reprojection stage's pairs, then the network's mutual best pairs "
            "among the remaining detections; 'veto': the network's pairs minus those that contradict "
            "an anchor, then the reprojection stage; 'off': the network alone (then the reprojection "
            "stage)."
        ),
    )
    anchor_gate_m: float = Field(
        default=DEFAULT_GATE_M,
        gt=0.0,
        description=(
            "Gate of the anchors (metres, tag frame). The default is the Hungarian baseline's: the "
            "network decides only what the baseline leaves. 0.004 (ANCHOR_GATE_M, derived from the rig "
            "and crop) gives the network every pair that is not certain."
        ),
    )
    reprojection_tolerance: float | None = Field(
        default=REPROJECTION_TOLERANCE,
        gt=0.0,
        description=(
            "The Hungarian baseline's reprojection stage with this tolerance (radii of the "
            "mask; see the hungarian associator): with 'fill' anchors part of them (before the network), "
            "else for what the network leaves. null: the network's (and anchors') pairs alone."
        ),
    )
    device: str = Field(default="auto", description='"auto" (CUDA when available), "cpu", "cuda", ...')

    def _matcher(self) -> Any:
        from smallcrop_pipelines.association.inference import matcher_for

        return matcher_for(self.weights, self.device)

    def match(self, previous: CaptureObservation, current: CaptureObservation) -> list[tuple[int, int]]:
        return self._matcher().match(
            previous,
            current,
            threshold=self.match_threshold,
            rule=self.pair_rule,
            gate_m=self.gate_m,
            anchor_gate_m=0.0 if self.anchors == "off" else self.anchor_gate_m,
            anchor_mode="fill" if self.anchors == "off" else self.anchors,
            reprojection_tolerance=self.reprojection_tolerance,
        )

    def pixel_window(
        self, detections: Sequence[FruitletDetection], tag: TagDetection | None, shape: tuple[int, int]
    ) -> tuple[int, int, int, int] | None:
        """The nodes' :func:`~smallcrop_pipelines.association.features.node_window` (the whole
        capture without a tag: the features then place nodes relative to the image centre)."""
        from smallcrop_pipelines.association.features import NODE_WINDOW_MARGIN, node_window

        if tag is None:
            return None
        context = self._matcher().model.config.visual_context
        return node_window(detections, tag, shape, margin=max(NODE_WINDOW_MARGIN, context))

    def describe(self) -> dict[str, Any]:
        matcher = self._matcher()
        return {
            "name": "gnn",
            "weights": self.weights,
            "sha256": matcher.sha256,
            "match_threshold": self.match_threshold,
            "pair_rule": self.pair_rule,
            "gate_m": self.gate_m,
            "anchors": self.anchors,
            **({"anchor_gate_m": self.anchor_gate_m} if self.anchors != "off" else {}),
            "reprojection_tolerance": self.reprojection_tolerance,
            "device": str(matcher.device),
        }


#: Associators by the name used in resource presets.
ASSOCIATION_BACKENDS: dict[str, type[FruitletAssociator]] = {
    "hungarian": HungarianAssociator,
    "gnn": AttentionalAssociator,
}
