"""Ellipse sizing of a segmented fruitlet (thesis §5.2.3).

``diameter_mm = minor_axis_px · baseline_m / d · 1000`` with ``d`` the largest disparity in a
square window at the fruit centre (the fruit's nearest surface; the window keeps one bad
disparity from deciding), over the detection's own mask pixels only: an occluder in front of
part of the window must not lend the fruit its depth. With a principal-point offset (``cx_right != cx``) the same formula
reads ``minor_axis_px · Z / fx`` with ``Z`` the rig's depth of ``d`` (CONTRACTS.md §1), which is
what is computed.

The ellipse is ``cv2.fitEllipse`` on the detection's ``fit_points`` (its unoccluded outline)
when it has them, else on its mask's outer contour. A binary mask's contour runs through the
centres of its boundary pixels, half a pixel inside the true outline, so contour-fitted axes get
1 px added.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from smallcrop_pipelines.capture.rig import StereoRig
from smallcrop_pipelines.fruitlets.detections import FruitletDetection

#: Side of the disparity window at the fruit centre as a share of the minor axis (at least 3 px):
#: half the fruit, so that a few texture-less pixels at the centre do not leave it unsized.
WINDOW_FRACTION = 0.5
#: Fewest outline points an ellipse is fitted to.
MIN_FIT_POINTS = 6
NO_DISPARITY = "no valid disparity at the fruit centre"
NO_OUTLINE = "too few outline points for an ellipse"


@dataclass(frozen=True)
class FruitSize:
    """The size of one detection. ``diameter_mm`` is NaN when ``outcome`` says why."""

    u_px: float
    v_px: float
    major_px: float
    minor_px: float
    angle_deg: float
    disparity_px: float
    diameter_mm: float
    n_fit_points: int
    outcome: str | None


def outline_points(det: FruitletDetection) -> tuple[np.ndarray, float]:
    """(K, 2) points to fit and the axis correction in px (1 for mask contours, 0 for fit points)."""
    if det.fit_points is not None and len(det.fit_points) >= MIN_FIT_POINTS:
        return np.asarray(det.fit_points, dtype=np.float64), 0.0
    contours, _ = cv2.findContours(det.mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return np.zeros((0, 2)), 1.0
    c = max(contours, key=len).reshape(-1, 2).astype(np.float64)
    return c + np.asarray(det.origin, dtype=np.float64), 1.0


def centre_disparity(
    disparity: np.ndarray, u: float, v: float, side_px: int, mask: np.ndarray | None = None
) -> float:
    """Largest finite disparity in the ``side_px`` square window centred at (u, v); NaN if none.

    Args:
        mask: optional (H, W) bool: only these pixels count (the fruit's own visible pixels, so
            that a leaf in front of part of the window does not give the fruit its depth).
    """
    h, w = disparity.shape
    half = side_px // 2
    x, y = int(round(u)), int(round(v))
    rows = slice(max(0, y - half), min(h, y + half + 1))
    cols = slice(max(0, x - half), min(w, x + half + 1))
    win = disparity[rows, cols]
    ok = np.isfinite(win)
    if mask is not None:
        ok &= mask[rows, cols]
    return float(win[ok].max()) if ok.any() else float("nan")


def size_detection(
    det: FruitletDetection, disparity: np.ndarray, rig: StereoRig, *, window_fraction: float = WINDOW_FRACTION
) -> FruitSize:
    """Fit the ellipse and compute the diameter of one detection (see the module docstring)."""
    pts, correction = outline_points(det)
    if len(pts) < MIN_FIT_POINTS:
        box = det.box_xyxy
        u, v = 0.5 * (box[0] + box[2]), 0.5 * (box[1] + box[3])
        nan = float("nan")
        return FruitSize(u, v, nan, nan, nan, nan, nan, len(pts), NO_OUTLINE)
    (u, v), (a, b), angle = cv2.fitEllipse(pts.astype(np.float32).reshape(-1, 1, 2))
    major, minor = max(a, b) + correction, min(a, b) + correction
    side = max(3, int(round(window_fraction * minor)) | 1)
    d = centre_disparity(disparity, u, v, side, det.full_mask(disparity.shape))
    if not math.isfinite(d) or d + rig.doffs_px <= 0:
        return FruitSize(
            float(u),
            float(v),
            float(major),
            float(minor),
            float(angle),
            d,
            float("nan"),
            len(pts),
            NO_DISPARITY,
        )
    diameter = minor * rig.depth_m(d) / rig.fx * 1000.0
    return FruitSize(
        float(u), float(v), float(major), float(minor), float(angle), d, float(diameter), len(pts), None
    )
