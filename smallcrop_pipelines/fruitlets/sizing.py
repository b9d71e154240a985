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

An outline whose ellipse is much flatter than a fruitlet can look is not sized: a fruitlet's
length is at most about 1.25× its diameter, so from any view its silhouette's minor/major axis
ratio is at least :data:`MIN_AXIS_RATIO` (0.8). A flatter ellipse means the visible outline was
cut — by an occluder at the fruit's own depth that the disparity cannot flag, or by a wrong
boundary — and its minor axis is then not the fruit's diameter (on the simulator such outlines
had size errors of −0.7 ± 1.2 mm against −0.2 ± 0.4 mm for the others). The detection keeps its
row with ``diameter_mm`` NULL and the reason in ``outcome`` (:data:`FLAT_OUTLINE`), so it is
still counted and tracked, but gives no size for the growth model.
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
#: Smallest minor/major axis ratio of a sized fruit's ellipse (module docstring).
MIN_AXIS_RATIO = 0.8
NO_DISPARITY = "no valid disparity at the fruit centre"
FLAT_OUTLINE = "outline too flat for a fruitlet (partly hidden or cut)"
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
    det: FruitletDetection,
    disparity: np.ndarray,
    rig: StereoRig,
    *,
    window_fraction: float = WINDOW_FRACTION,
    min_axis_ratio: float = MIN_AXIS_RATIO,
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
    outcome = None
    if minor < min_axis_ratio * major:
        diameter = float("nan")
        outcome = f"{FLAT_OUTLINE}: minor/major {minor / major:.2f} < {min_axis_ratio:.2f}"
    return FruitSize(
        float(u), float(v), float(major), float(minor), float(angle), d, float(diameter), len(pts), outcome
    )


def size_record(det: FruitletDetection, size: FruitSize) -> dict[str, object]:
    """The ``fruitlet_sizes`` columns of one sized detection (class, score, ellipse, disparity,
    diameter — NULL when not sized — and why not)."""
    return {
        "in_cluster": det.in_cluster,
        "score": det.score,
        "u_px": size.u_px,
        "v_px": size.v_px,
        "major_px": size.major_px,
        "minor_px": size.minor_px,
        "disparity_px": size.disparity_px,
        "diameter_mm": size.diameter_mm if math.isfinite(size.diameter_mm) else None,
        "outcome": size.outcome,
        "n_fit_points": size.n_fit_points,
    }
