"""The record every fruitlet detector/segmenter returns, and its packing into plain arrays.

A detection is a box, a score, a cluster / non-cluster class and a mask. The mask is stored as a
crop at integer pixel ``origin`` (x0, y0) so that a capture with dozens of fruitlets stays small;
:func:`pack` / :func:`unpack` turn a list of detections into flat arrays (for Zarr) and back.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np


@dataclass(frozen=True, eq=False)
class FruitletDetection:
    """One detected fruitlet in a rectified left image.

    Attributes:
        mask: (h, w) bool crop of the fruitlet's visible pixels.
        origin: (x0, y0) integer pixel of ``mask[0, 0]`` in the image.
        score: detector confidence in [0, 1].
        in_cluster: True when the fruitlet belongs to the tagged (target) cluster.
        fit_points: optional (K, 2) float image points (x, y) known to lie on the fruit's own
            outline (not on an occluder's edge); the sizing stage fits its ellipse to these when
            given, else to the mask's contour.
        outline_seen: optional share (0–1) of the fruit's outline that the detector saw
            unoccluded (the classical segmenter: its rays with an edge of the fruit's own); when
            ``None`` the sizing stage measures it on the mask's contour against the disparity.
    """

    mask: np.ndarray
    origin: tuple[int, int]
    score: float
    in_cluster: bool
    fit_points: np.ndarray | None = None
    outline_seen: float | None = None

    def __post_init__(self) -> None:
        if self.mask.ndim != 2 or self.mask.dtype != bool:
            raise ValueError(f"mask must be a 2-D bool array (got {self.mask.dtype} {self.mask.shape})")
        if not 0.0 <= float(self.score) <= 1.0:
            raise ValueError(f"score must lie in [0, 1] (got {self.score})")
        if self.fit_points is not None and (self.fit_points.ndim != 2 or self.fit_points.shape[1] != 2):
            raise ValueError(f"fit_points must be (K, 2) (got {self.fit_points.shape})")
        if self.outline_seen is not None and not 0.0 <= float(self.outline_seen) <= 1.0:
            raise ValueError(f"outline_seen must lie in [0, 1] (got {self.outline_seen})")

    @property
    def area_px(self) -> int:
        return int(self.mask.sum())

    @cached_property
    def radius_px(self) -> float:
        """The fruit's radius in px as the mask shows it: the larger of the mask's equivalent radius
        ``sqrt(area / pi)`` and half the longer side of its box (0 for an empty mask). The two agree
        for a whole disc; for a fruit partly hidden the box keeps the fruit's extent along the cut
        (a half disc: the full diameter), while the equivalent radius shrinks with the area seen (a
        crescent a fifth of the disc: under half the fruit's radius). Computed once per detection
        (the association's stages ask for it on every pair of captures; the mask is not changed
        after construction)."""
        area = self.area_px
        if area == 0:
            return 0.0
        box = self.box_xyxy
        return max(float(np.sqrt(area / np.pi)), 0.5 * float(max(box[2] - box[0], box[3] - box[1])))

    @cached_property
    def box_xyxy(self) -> np.ndarray:
        """(4,) float box ``x0, y0, x1, y1`` of the mask's pixels (x1, y1 exclusive); read-only,
        computed once per detection (the association's features and stages ask for it often)."""
        ys, xs = np.nonzero(self.mask)
        x0, y0 = self.origin
        if xs.size == 0:
            box = np.array([x0, y0, x0, y0], dtype=np.float64)
        else:
            box = np.array(
                [x0 + xs.min(), y0 + ys.min(), x0 + xs.max() + 1, y0 + ys.max() + 1], dtype=np.float64
            )
        box.setflags(write=False)
        return box

    def shifted(self, dx: int, dy: int) -> FruitletDetection:
        """The same detection in pixels shifted by (dx, dy) (e.g. into a crop: minus its top-left);
        a box and radius already computed come along (shifted; the radius does not change)."""
        out = replace(
            self,
            origin=(int(self.origin[0]) + int(dx), int(self.origin[1]) + int(dy)),
            fit_points=None
            if self.fit_points is None
            else self.fit_points + np.array([dx, dy], dtype=np.float64),
        )
        known = self.__dict__
        if "box_xyxy" in known:
            box = known["box_xyxy"] + np.array([dx, dy, dx, dy], dtype=np.float64)
            box.setflags(write=False)
            out.__dict__["box_xyxy"] = box
        if "radius_px" in known:
            out.__dict__["radius_px"] = known["radius_px"]
        return out

    def full_mask(self, shape: tuple[int, int]) -> np.ndarray:
        """(H, W) bool mask in the whole image (parts outside the image are cut)."""
        out = np.zeros(shape, dtype=bool)
        x0, y0 = self.origin
        h, w = self.mask.shape
        xa, ya = max(x0, 0), max(y0, 0)
        xb, yb = min(x0 + w, shape[1]), min(y0 + h, shape[0])
        if xb > xa and yb > ya:
            out[ya:yb, xa:xb] = self.mask[ya - y0 : yb - y0, xa - x0 : xb - x0]
        return out

    @staticmethod
    def from_full_mask(mask: np.ndarray, score: float, in_cluster: bool) -> FruitletDetection:
        """A detection from an (H, W) bool mask (cropped to its bounding box)."""
        ys, xs = np.nonzero(mask)
        if xs.size == 0:
            raise ValueError("empty mask")
        y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
        return FruitletDetection(
            mask=np.ascontiguousarray(mask[y0:y1, x0:x1], dtype=bool),
            origin=(int(x0), int(y0)),
            score=float(score),
            in_cluster=bool(in_cluster),
        )


def pack(detections: Sequence[FruitletDetection], prefix: str = "") -> dict[str, np.ndarray]:
    """Flat arrays of a list of detections (order kept: index = detection id), each name after
    ``prefix`` (two lists in one group: e.g. ``"right_"`` for the right image's).

    Returns:
        ``origin`` (N, 2) int32 (x0, y0); ``shape`` (N, 2) int32 (h, w); ``score`` (N,) float64;
        ``in_cluster`` (N,) bool; ``mask_bits`` (sum of h·w,) bool, the crops row-major one after
        another; ``fit_count`` (N,) int32 (-1: no fit points) and ``fit_points`` (sum, 2) float64;
        ``outline_seen`` (N,) float64 (NaN: not measured by the detector).
    """
    n = len(detections)
    fits = [d.fit_points for d in detections]
    arrays = {
        "fit_count": np.array([-1 if f is None else len(f) for f in fits], dtype=np.int32),
        "fit_points": (
            np.concatenate([f for f in fits if f is not None]).astype(np.float64)
            if any(f is not None for f in fits)
            else np.zeros((0, 2), dtype=np.float64)
        ),
        "origin": np.array([d.origin for d in detections], dtype=np.int32).reshape(n, 2),
        "shape": np.array([d.mask.shape for d in detections], dtype=np.int32).reshape(n, 2),
        "score": np.array([d.score for d in detections], dtype=np.float64),
        "in_cluster": np.array([d.in_cluster for d in detections], dtype=bool),
        "mask_bits": (np.concatenate([d.mask.ravel() for d in detections]) if n else np.zeros(0, dtype=bool)),
        "outline_seen": np.array(
            [np.nan if d.outline_seen is None else d.outline_seen for d in detections], dtype=np.float64
        ),
    }
    return {prefix + name: values for name, values in arrays.items()}


def unpack(arrays: dict[str, np.ndarray], prefix: str = "") -> list[FruitletDetection]:
    """The detections :func:`pack` packed (with ``prefix``; none packed with it: an empty list).

    Raises:
        ValueError: arrays of inconsistent lengths.
    """
    if prefix:
        if prefix + "origin" not in arrays:
            return []
        arrays = {k[len(prefix) :]: v for k, v in arrays.items() if k.startswith(prefix)}
    origin, shape = np.asarray(arrays["origin"]), np.asarray(arrays["shape"])
    score, in_cluster = np.asarray(arrays["score"]), np.asarray(arrays["in_cluster"])
    bits = np.asarray(arrays["mask_bits"], dtype=bool)
    n = len(score)
    if not (len(origin) == len(shape) == len(in_cluster) == n):
        raise ValueError("packed detections: origin, shape, score and in_cluster differ in length")
    sizes = shape.prod(axis=1) if n else np.zeros(0, dtype=np.int64)
    if int(sizes.sum()) != bits.size:
        raise ValueError(
            f"packed detections: mask_bits has {bits.size} values, the shapes need {int(sizes.sum())}"
        )
    fit_count = np.asarray(arrays.get("fit_count", np.full(n, -1)), dtype=np.int64)
    fit_xy = np.asarray(arrays.get("fit_points", np.zeros((0, 2))), dtype=np.float64).reshape(-1, 2)
    if len(fit_count) != n or int(fit_count.clip(0).sum()) != len(fit_xy):
        raise ValueError("packed detections: fit_count and fit_points do not agree")
    # (stores written before outline_seen existed have none: measured at sizing)
    seen = np.asarray(arrays.get("outline_seen", np.full(n, np.nan)), dtype=np.float64)
    if len(seen) != n:
        raise ValueError("packed detections: outline_seen differs in length")
    out: list[FruitletDetection] = []
    offset = fit_offset = 0
    for k in range(n):
        h, w = (int(v) for v in shape[k])
        fit = None
        if fit_count[k] >= 0:
            fit = fit_xy[fit_offset : fit_offset + fit_count[k]].copy()
            fit_offset += int(fit_count[k])
        out.append(
            FruitletDetection(
                mask=bits[offset : offset + h * w].reshape(h, w).copy(),
                origin=(int(origin[k, 0]), int(origin[k, 1])),
                score=float(score[k]),
                in_cluster=bool(in_cluster[k]),
                fit_points=fit,
                outline_seen=None if np.isnan(seen[k]) else float(seen[k]),
            )
        )
        offset += h * w
    return out
