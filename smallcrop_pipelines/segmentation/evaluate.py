"""Detection quality by mask IoU: precision, recall and cluster-class accuracy (evaluation only)."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from smallcrop_pipelines.fruitlets.detections import FruitletDetection
from smallcrop_pipelines.segmentation.coco import CLUSTER


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two bool masks of one shape (0 when both are empty)."""
    union = int(np.count_nonzero(a | b))
    return int(np.count_nonzero(a & b)) / union if union else 0.0


@dataclass(frozen=True)
class MatchCounts:
    """Counts of one or more images.

    Attributes:
        tp: detections matched to a true fruitlet (IoU >= the threshold, one-to-one).
        fp: detections matched to none.
        fn: true fruitlets matched by none.
        class_correct: matched detections whose ``in_cluster`` equals the truth's.
        matched_iou_sum: sum of the IoUs of the matches.
    """

    tp: int = 0
    fp: int = 0
    fn: int = 0
    class_correct: int = 0
    matched_iou_sum: float = 0.0

    def __add__(self, other: MatchCounts) -> MatchCounts:
        return MatchCounts(
            self.tp + other.tp,
            self.fp + other.fp,
            self.fn + other.fn,
            self.class_correct + other.class_correct,
            self.matched_iou_sum + other.matched_iou_sum,
        )

    @property
    def precision(self) -> float:
        return self.tp / (self.tp + self.fp) if self.tp + self.fp else 0.0

    @property
    def recall(self) -> float:
        return self.tp / (self.tp + self.fn) if self.tp + self.fn else 0.0

    @property
    def class_accuracy(self) -> float:
        return self.class_correct / self.tp if self.tp else 0.0

    @property
    def mean_iou(self) -> float:
        return self.matched_iou_sum / self.tp if self.tp else 0.0

    def to_dict(self) -> dict[str, float]:
        return {
            "tp": self.tp,
            "fp": self.fp,
            "fn": self.fn,
            "precision": round(self.precision, 4),
            "recall": round(self.recall, 4),
            "class_accuracy": round(self.class_accuracy, 4),
            "mean_iou": round(self.mean_iou, 4),
        }


def match_detections(
    detections: Sequence[FruitletDetection],
    truth_masks: np.ndarray,
    truth_labels: Sequence[int],
    *,
    iou_threshold: float = 0.5,
) -> MatchCounts:
    """Greedy one-to-one matching, best score first, of detections to true masks by mask IoU.

    Args:
        detections: of one image.
        truth_masks: (N, H, W) bool true fruitlet masks of that image.
        truth_labels: (N,) their classes (1 ``fruitlet_cluster``, 2 ``fruitlet_other``).
        iou_threshold: a match needs at least this IoU.
    """
    truth_masks = np.asarray(truth_masks, dtype=bool)
    shape = truth_masks.shape[1:]
    free = list(range(len(truth_masks)))
    tp = fp = correct = 0
    iou_sum = 0.0
    for det in sorted(detections, key=lambda d: -d.score):
        full = det.full_mask(shape)
        best, best_iou = -1, iou_threshold
        for j in free:
            iou = mask_iou(full, truth_masks[j])
            if iou >= best_iou:
                best, best_iou = j, iou
        if best < 0:
            fp += 1
            continue
        free.remove(best)
        tp += 1
        iou_sum += best_iou
        correct += int(det.in_cluster == (int(truth_labels[best]) == CLUSTER))
    return MatchCounts(tp, fp, len(free), correct, iou_sum)


def total(counts: Iterable[MatchCounts]) -> MatchCounts:
    out = MatchCounts()
    for c in counts:
        out = out + c
    return out
