"""Sizing of a segmented fruitlet (thesis §5.2.3, with the diameter taken from a circle).

``diameter_mm = diameter_px · baseline_m / d · 1000`` with ``d`` the largest disparity in a square
window at the fruit centre (the fruit's nearest surface; the window keeps one bad disparity from
deciding), over the detection's own mask pixels only: an occluder in front of part of the window
must not lend the fruit its depth. With a principal-point offset (``cx_right != cx``) the same
formula reads ``diameter_px · Z / fx`` with ``Z`` the rig's depth of ``d`` (CONTRACTS.md §1),
which is what is computed.

The outline is the detection's ``fit_points`` (its unoccluded outline) when it has them, else its
mask's outer contour. ``cv2.fitEllipse`` on it gives the ellipse of the table (``u_px, v_px``,
``major_px``, ``minor_px``) and the checks below. ``diameter_px`` is, by default
(:data:`DIAMETER_FIT` ``"circle"``), the diameter of the circle fitted to the same points
(:func:`fit_circle`: geometric least squares, soft-L1 weights); ``"minor_axis"`` takes the
ellipse's minor axis, as the thesis does. A binary mask's contour runs through the centres of its
boundary pixels, half a pixel inside the true outline, so contour-fitted widths get 1 px added.

Why a circle: an ellipse has two parameters more (axis ratio, angle), and on the arc a partly
hidden fruit shows they are poorly fixed — edge noise leaves the smaller of two uncertain axes
short (on half an outline with 0.5 px edge noise: minor axis −0.4 px ± 0.65, circle −0.0 ± 0.16;
``tests/fruitlets/test_sizing.py``). On the simulator's fruit (matched target fruit of
development season 5505, against the caliper truth, the largest equatorial diameter) the minor
axis was −0.20 mm low at ≥ 90 % of the outline seen, −0.39 at 70–80 %, −0.52 at 60–70 %; the
circle +0.07, −0.09, −0.17, with equal or smaller scatter. For growth what counts is how a
fruit's size error changes from day to day (the view changes): the std of that change on nine
development seasons (seeds 1101, 2202, 3303, 4404, 5505, 6606, 7101, 7202, 8808; 40 clusters × 4
days) was 0.148 → 0.135 mm at ≥ 90 % seen and 0.196 → 0.177 at ≥ 80 % (minor axis → circle;
about 0.13 mm of it is the silhouette of a slightly elongated fruit seen from another side, which
no fit removes). Greene's abscise percent with perfect association, mean absolute error over the
54 day pairs of those seasons: 5.93 points (minor axis) → 5.13 (circle), paired difference −0.81
(90 % interval over seasons −1.14 to −0.47); over the 2-day pairs 9.6 → 8.1; on Day 4–8 alone
5.1 → 5.4 (no gain there). The circle overstates an elongated fruit seen side-on by up to half
the difference of its axes, an error nearly the same on every day that cancels in growth (and in
the abscise rule, which is relative to the MFG).

A fruit the right image shows too (:mod:`~smallcrop_pipelines.fruitlets.views`) is sized there by
the same rules, and :func:`combine_views` takes the mean of the views that gave a size.

An outline whose ellipse is much flatter than a fruitlet can look is not sized: a fruitlet's
length is at most about 1.25× its diameter, so from any view its silhouette's minor/major axis
ratio is at least :data:`MIN_AXIS_RATIO` (0.8). A flatter ellipse means the visible outline was
cut — by an occluder at the fruit's own depth that the disparity cannot flag, or by a wrong
boundary — and its outline is then not the fruit's (on the simulator such outlines
had size errors of −0.7 ± 1.2 mm against −0.2 ± 0.4 mm for the others). The detection keeps its
row with ``diameter_mm`` NULL and the reason in ``outcome`` (:data:`FLAT_OUTLINE`), so it is
still counted and tracked, but gives no size for the growth model.

Nor is a fruit sized whose outline is mostly hidden: at least :data:`MIN_OUTLINE_SEEN` (80 %) of
it must be seen unoccluded (:data:`OCCLUDED_OUTLINE` otherwise). The share is the detector's own
(:attr:`FruitletDetection.outline_seen`: the classical segmenter's rays with an edge of the
fruit's own) or, for a detection without one (a Mask R-CNN or user mask), measured on the mask's
contour with the occlusion test of thesis §6.4.3 (:func:`contour_occluded`): a contour point is
an occlusion boundary when the disparity just outside it, along the normal away from the fruit
centre, is nearer than the fruit; the ellipse is then fitted to the unoccluded contour points
only, as the thesis does. Why 80 %: an ellipse fitted to a partial outline has to extrapolate the
hidden part, and where the visible arc ends at an occluder of the fruit's own depth or at a wrong
boundary its minor axis comes out short. The classical segmenter's size errors on the development
seasons (seeds 1101, 1202, 1303; 10 clusters × 4 days; target fruit) by share seen: std 0.28 mm
at ≥ 90 %, 0.30 at 80–90 %, 0.40 at 60–80 %, 0.63 at 50–60 %, 1.2 below. Growth over a few days
is 1–2 mm, so that noise pushes normal growers under the abscise line (half the MFG). Even with
the *true* masks, sizing every target fruit at least half visible put the abscise percent of
Day 4–8 6.5 points above the truth's (16.4 % against 9.9 %), sizing only the fully visible ones
0.7 points. The cost is selection: fewer fruit are sized (about half), and the fully seen ones
are not a random sample (a slow grower hidden behind its neighbours drops out), so on one day
pair the percentage can move either way. Mean absolute error of the abscise percent over all six
day pairs of a season, every outline against ≥ 80 %: 11.3 → 8.0 points on development seeds
7101 and 7202 (40 clusters × 4 days each), 10.0 → 6.5 on seeds 1101–1303; on Day 4–8 alone
+7.4 → +10.0 and +13.3 → +0.1 points (``benchmarks/detection.py`` caches these seasons; the
benchmark season's numbers are in BENCHMARKS.md).

Re-measured 2026-12-18 with the segmenter of then (``benchmarks/detection.py --growth
--min-outline-seen F``; seeds 1101–1303 at 10 clusters × 4 days and 4404, 5505 at 40 × 4; 1236
target fruit with a round outline): size-error std 0.27 mm at ≥ 90 % seen, 0.33 at 80–90 %,
0.33 at 70–80 %, 0.46 at 60–70 %, 0.60 below. The 70–80 % outlines are now as good as the
80–90 % ones, but a lower threshold did not bring the abscise percent closer (perfect association,
mean absolute error over the 30 day pairs: 7.6 points at 80 %, 7.9 at 70 %, 7.7 at 65 %, with
28, 36 and 40 fruit sized on both days per pair): the larger sample helps the pairs 4–7 days
apart (7.8 → 7.1 → 6.5) and the noise costs the 2-day ones (7.3 → 8.6 → 8.8), so 80 % stays.
With the circle (2026-12-22, the nine seasons above, mean absolute error over 54 day pairs): 6.25
points at 60 %, 6.30 at 65 %, 5.42 at 70 %, 5.06 at 75 %, 5.13 at 80 % (49 to 78 fruit sized on
both days per pair); 75 % and 80 % do not differ (paired −0.06), so 80 % stays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

from smallcrop_pipelines.capture.rig import StereoRig
from smallcrop_pipelines.fruitlets.detections import FruitletDetection

#: Side of the disparity window at the fruit centre as a share of the minor axis (at least 3 px):
#: half the fruit, so that a few texture-less pixels at the centre do not leave it unsized.
WINDOW_FRACTION = 0.5
#: Fewest outline points an ellipse (and circle) is fitted to.
MIN_FIT_POINTS = 6
#: Smallest minor/major axis ratio of a sized fruit's ellipse (module docstring).
MIN_AXIS_RATIO = 0.8
#: Smallest share of a sized fruit's outline seen unoccluded (module docstring).
MIN_OUTLINE_SEEN = 0.8
#: A contour point is occluded when the disparity just outside it (at these distances along its
#: outward normal, px) exceeds the fruit's by more than :data:`OCCLUDER_MARGIN_PX` (as the
#: classical segmenter's rays: ``ClassicalParams.occluder_margin_px``).
OUTSIDE_PX = (2.0, 3.5, 5.0)
OCCLUDER_MARGIN_PX = 1.5
NO_DISPARITY = "no valid disparity at the fruit centre"
FLAT_OUTLINE = "outline too flat for a fruitlet (partly hidden or cut)"
NO_OUTLINE = "too few outline points for an ellipse"
OCCLUDED_OUTLINE = "outline too occluded to size"
NO_CIRCLE = "outline points fit no circle"
#: How the diameter in px is taken from the outline (module docstring): ``"circle"`` (the default),
#: the diameter of the circle fitted to the outline points; ``"minor_axis"``, the ellipse's minor
#: axis (thesis §5.2.3).
DIAMETER_FITS = ("circle", "minor_axis")
DIAMETER_FIT = "circle"
#: ``FruitSize.sized_from``: the left image's outline, the right image's, or both (their mean).
SIZED_FROM = ("left", "right", "both")
#: Residual scale (px) of the circle fit's soft-L1 weights: points further off the circle than
#: this (a bump of a stalk, a neighbour's edge) count less and less.
CIRCLE_SCALE_PX = 1.0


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
    #: Share of the outline seen unoccluded (NaN: not measured).
    outline_seen: float = float("nan")
    #: The width in px that ``diameter_mm`` is computed from (the fitted circle's diameter or the
    #: minor axis, :data:`DIAMETER_FIT`; NaN: not fitted).
    diameter_px: float = float("nan")
    #: Which views gave ``diameter_mm`` (:data:`SIZED_FROM`; None: not sized, or one view's size
    #: not yet combined) and each view's own diameter (NaN: that view gave none), set by
    #: :func:`combine_views`.
    sized_from: str | None = None
    diameter_left_mm: float = float("nan")
    diameter_right_mm: float = float("nan")


def outline_points(det: FruitletDetection) -> tuple[np.ndarray, float]:
    """(K, 2) points to fit and the axis correction in px (1 for mask contours, 0 for fit points)."""
    if det.fit_points is not None and len(det.fit_points) >= MIN_FIT_POINTS:
        return np.asarray(det.fit_points, dtype=np.float64), 0.0
    contours, _ = cv2.findContours(det.mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return np.zeros((0, 2)), 1.0
    c = max(contours, key=len).reshape(-1, 2).astype(np.float64)
    return c + np.asarray(det.origin, dtype=np.float64), 1.0


def contour_occluded(points: np.ndarray, disparity: np.ndarray, fruit_disparity_px: float) -> np.ndarray:
    """Which outline ``points`` (K, 2) are occlusion boundaries (thesis §6.4.3): the disparity at
    :data:`OUTSIDE_PX` along the normal away from the points' centroid exceeds
    ``fruit_disparity_px`` by more than :data:`OCCLUDER_MARGIN_PX`, or the point is on the image
    border. With no fruit disparity, only the border counts."""
    h, w = disparity.shape
    pts = np.asarray(points, dtype=np.float64)
    normal = pts - pts.mean(axis=0)
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-9)
    occluded = (pts[:, 0] < 1) | (pts[:, 1] < 1) | (pts[:, 0] > w - 2) | (pts[:, 1] > h - 2)
    if not math.isfinite(fruit_disparity_px):
        return occluded
    outside = pts[:, None, :] + normal[:, None, :] * np.asarray(OUTSIDE_PX)[None, :, None]
    xs = np.clip(np.round(outside[..., 0]).astype(int), 0, w - 1)
    ys = np.clip(np.round(outside[..., 1]).astype(int), 0, h - 1)
    d = disparity[ys, xs]
    near = np.max(np.where(np.isfinite(d), d, -np.inf), axis=1)
    return occluded | (near > fruit_disparity_px + OCCLUDER_MARGIN_PX)


def fit_circle(
    points: np.ndarray, *, scale_px: float = CIRCLE_SCALE_PX, iterations: int = 30
) -> tuple[float, float, float]:
    """Geometric least-squares circle through (K, 2) ``points``: ``(cx, cy, r)`` in px.

    Starts from the algebraic (Kåsa) circle and minimises the points' distances to the circle by
    Gauss-Newton with soft-L1 weights ``1 / sqrt(1 + (residual / scale_px)²)`` (iteratively
    reweighted), so that a few points off the fruit's edge do not pull it. NaNs when the points fit
    no circle (fewer than three, or all on a line)."""
    p = np.asarray(points, dtype=np.float64)
    nan = (float("nan"),) * 3
    if len(p) < 3:
        return nan
    x, y = p[:, 0], p[:, 1]
    mx, my = x.mean(), y.mean()  # centred for conditioning
    x, y = x - mx, y - my
    a = np.column_stack([2 * x, 2 * y, np.ones_like(x)])
    sol, *_ = np.linalg.lstsq(a, x * x + y * y, rcond=None)
    cx, cy = float(sol[0]), float(sol[1])
    r2 = float(sol[2]) + cx * cx + cy * cy
    spread = float(np.sqrt(np.mean(x * x + y * y)))
    if not (math.isfinite(r2) and r2 > 0):
        return nan
    q = np.array([cx, cy, math.sqrt(r2)])
    for _ in range(iterations):
        dx, dy = x - q[0], y - q[1]
        dist = np.maximum(np.hypot(dx, dy), 1e-12)
        res = dist - q[2]
        w = 1.0 / np.sqrt(1.0 + (res / scale_px) ** 2)
        jac = np.column_stack([-dx / dist, -dy / dist, -np.ones_like(dx)])
        jw = jac * w[:, None]
        try:
            step = np.linalg.solve(jw.T @ jac, -jw.T @ res)
        except np.linalg.LinAlgError:
            return nan
        q = q + step
        if float(np.abs(step).max()) < 1e-6:
            break
    cx, cy, r = float(q[0]), float(q[1]), abs(float(q[2]))
    if not all(map(math.isfinite, (cx, cy, r))) or r > 1e3 * max(spread, 1e-9):  # points on a line
        return nan
    return cx + mx, cy + my, r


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
    min_outline_seen: float = MIN_OUTLINE_SEEN,
    diameter_fit: str = DIAMETER_FIT,
) -> FruitSize:
    """Fit the ellipse (and the circle) and compute the diameter of one detection (see the module
    docstring).

    ``min_outline_seen=0`` sizes every outline however much of it is hidden; ``diameter_fit`` is
    one of :data:`DIAMETER_FITS`."""
    if diameter_fit not in DIAMETER_FITS:
        raise ValueError(f"diameter_fit must be one of {DIAMETER_FITS} (got {diameter_fit!r})")
    pts, correction = outline_points(det)
    seen = float("nan") if det.outline_seen is None else float(det.outline_seen)
    mask = det.full_mask(disparity.shape)
    if correction and len(pts) >= MIN_FIT_POINTS:  # a mask contour: find its occluded part
        inside = disparity[mask & np.isfinite(disparity)]
        fruit_d = float(np.percentile(inside, 95)) if inside.size else float("nan")
        occluded = contour_occluded(pts, disparity, fruit_d)
        if det.outline_seen is None:
            seen = float(1.0 - occluded.mean())
        if (~occluded).sum() >= MIN_FIT_POINTS:
            pts = pts[~occluded]
    if len(pts) < MIN_FIT_POINTS:
        box = det.box_xyxy
        u, v = 0.5 * (box[0] + box[2]), 0.5 * (box[1] + box[3])
        nan = float("nan")
        return FruitSize(u, v, nan, nan, nan, nan, nan, len(pts), NO_OUTLINE, seen)
    (u, v), (a, b), angle = cv2.fitEllipse(pts.astype(np.float32).reshape(-1, 1, 2))
    major, minor = max(a, b) + correction, min(a, b) + correction
    width = minor if diameter_fit == "minor_axis" else 2.0 * fit_circle(pts)[2] + correction
    side = max(3, int(round(window_fraction * minor)) | 1)
    d = centre_disparity(disparity, u, v, side, mask)
    outcome = None
    if not math.isfinite(d) or d + rig.doffs_px <= 0:
        outcome = NO_DISPARITY
    elif not math.isfinite(width):
        outcome = NO_CIRCLE
    elif math.isfinite(seen) and seen < min_outline_seen:
        outcome = f"{OCCLUDED_OUTLINE}: {100 * seen:.0f} % seen < {100 * min_outline_seen:.0f} %"
    elif minor < min_axis_ratio * major:
        outcome = f"{FLAT_OUTLINE}: minor/major {minor / major:.2f} < {min_axis_ratio:.2f}"
    diameter = width * rig.depth_m(d) / rig.fx * 1000.0 if outcome is None else float("nan")
    return FruitSize(
        float(u),
        float(v),
        float(major),
        float(minor),
        float(angle),
        d,
        float(diameter),
        len(pts),
        outcome,
        seen,
        width,
    )


def combine_views(left: FruitSize, right: FruitSize | None) -> FruitSize:
    """One fruit's size from its left-image size and, when the right image showed it too, its
    right-image size (:mod:`~smallcrop_pipelines.fruitlets.views`).

    ``diameter_mm`` and ``diameter_px`` are the mean of the views that gave a size (one view:
    its own); the ellipse, centre and disparity stay the left image's (the fruit's table row is
    its left detection), except that a fruit sized only from the right takes the right view's
    disparity when the left has none. ``outcome`` is None when either view gave a size, else the
    left view's reason."""
    sized = [s for s in (left, right) if s is not None and math.isfinite(s.diameter_mm)]
    right_mm = float("nan") if right is None else right.diameter_mm
    if not sized:
        return replace(left, sized_from=None, diameter_left_mm=left.diameter_mm, diameter_right_mm=right_mm)
    from_left = math.isfinite(left.diameter_mm)
    which = "both" if len(sized) == 2 else ("left" if from_left else "right")
    d = left.disparity_px if math.isfinite(left.disparity_px) else sized[0].disparity_px
    return replace(
        left,
        disparity_px=d,
        diameter_mm=float(np.mean([s.diameter_mm for s in sized])),
        diameter_px=float(np.mean([s.diameter_px for s in sized])),
        outcome=None,
        sized_from=which,
        diameter_left_mm=left.diameter_mm,
        diameter_right_mm=right_mm,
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
        "diameter_px": _or_none(size.diameter_px),
        "disparity_px": size.disparity_px,
        "diameter_mm": _or_none(size.diameter_mm),
        "outcome": size.outcome,
        "n_fit_points": size.n_fit_points,
        "outline_seen": _or_none(size.outline_seen),
        "sized_from": size.sized_from,
        "diameter_left_mm": _or_none(size.diameter_left_mm),
        "diameter_right_mm": _or_none(size.diameter_right_mm),
    }


def _or_none(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None
