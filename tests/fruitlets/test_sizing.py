import math

import numpy as np

from smallcrop_pipelines.capture.rig import StereoRig
from smallcrop_pipelines.fruitlets.detections import FruitletDetection
from smallcrop_pipelines.fruitlets.sizing import (
    FLAT_OUTLINE,
    NO_DISPARITY,
    OCCLUDED_OUTLINE,
    centre_disparity,
    contour_occluded,
    size_detection,
)

RIG = StereoRig(
    width=200, height=160, fx=1000.0, fy=1000.0, cx=100.0, cy=80.0, cx_right=100.0, baseline_m=0.06
)


def _disc_mask(cx, cy, r, shape=(160, 200)):
    ys, xs = np.mgrid[: shape[0], : shape[1]]
    return (xs - cx) ** 2 + (ys - cy) ** 2 <= r * r


def test_contour_fit_gives_the_diameter_from_minor_axis_baseline_and_disparity():
    # a 30 px disc at 0.3 m (d = 1000 * 0.06 / 0.3 = 200 px) is 30 * 0.3 / 1000 m = 9 mm wide
    det = FruitletDetection.from_full_mask(_disc_mask(90.3, 70.6, 15.0), 0.9, True)
    disparity = np.full((160, 200), 200.0, dtype=np.float32)
    s = size_detection(det, disparity, RIG)
    assert s.outcome is None
    assert abs(s.minor_px - 30.0) < 0.6
    assert abs(s.u_px - 90.3) < 0.3 and abs(s.v_px - 70.6) < 0.3
    assert abs(s.diameter_mm - s.minor_px * 0.06 / 200.0 * 1000) < 1e-9
    assert abs(s.diameter_mm - 9.0) < 0.2


def test_fit_points_are_used_when_given_and_the_max_disparity_of_the_window_decides():
    theta = np.linspace(0, 2 * math.pi, 40, endpoint=False)
    pts = np.column_stack([100 + 14 * np.cos(theta), 80 + 12 * np.sin(theta)])  # 28 x 24 px ellipse
    det = FruitletDetection(_disc_mask(100, 80, 5)[70:91, 90:111], (90, 70), 0.8, True, fit_points=pts)
    disparity = np.full((160, 200), 150.0, dtype=np.float32)
    disparity[80, 100] = 160.0  # the fruit's nearest point
    s = size_detection(det, disparity, RIG)
    assert abs(s.major_px - 28) < 1e-3 and abs(s.minor_px - 24) < 1e-3
    assert s.disparity_px == 160.0
    assert abs(s.diameter_mm - 24 * 0.06 / 160.0 * 1000) < 1e-6


def test_an_outline_flatter_than_a_fruitlet_gives_no_size_and_says_why():
    theta = np.linspace(0, 2 * math.pi, 40, endpoint=False)
    pts = np.column_stack([100 + 20 * np.cos(theta), 80 + 12 * np.sin(theta)])  # 40 x 24: ratio 0.6
    det = FruitletDetection(_disc_mask(100, 80, 5)[70:91, 90:111], (90, 70), 0.8, True, fit_points=pts)
    s = size_detection(det, np.full((160, 200), 150.0, dtype=np.float32), RIG)
    assert math.isnan(s.diameter_mm) and s.outcome.startswith(FLAT_OUTLINE) and "0.60 < 0.80" in s.outcome
    assert abs(s.minor_px - 24) < 1e-3 and s.disparity_px == 150.0  # measured, only not taken as a size
    loose = size_detection(det, np.full((160, 200), 150.0, dtype=np.float32), RIG, min_axis_ratio=0.5)
    assert loose.outcome is None and abs(loose.diameter_mm - 24 * 0.06 / 150.0 * 1000) < 1e-6


def test_no_valid_disparity_at_the_centre_gives_no_size_and_says_why():
    det = FruitletDetection.from_full_mask(_disc_mask(50, 50, 10), 0.9, True)
    disparity = np.full((160, 200), np.nan, dtype=np.float32)
    disparity[:, 150:] = 100.0  # valid only far from the fruit
    s = size_detection(det, disparity, RIG)
    assert math.isnan(s.diameter_mm) and s.outcome == NO_DISPARITY
    assert math.isnan(centre_disparity(disparity, 50, 50, 5))


def test_a_mask_outline_cut_by_a_nearer_occluder_is_found_occluded_and_not_sized_by_default():
    """Thesis §6.4.3: contour points with something nearer just outside them are occlusion
    boundaries; the ellipse is fitted to the rest, and a mostly hidden outline gives no size."""
    disc = _disc_mask(90, 80, 15)
    disparity = np.full((160, 200), 150.0, dtype=np.float32)  # the backdrop, farther
    disparity[disc] = 200.0
    leaf = np.zeros_like(disc)
    leaf[:, 98:] = True  # a leaf in front hides the fruit's right third
    disparity[leaf] = 260.0
    det = FruitletDetection.from_full_mask(disc & ~leaf, 0.9, True)
    s = size_detection(det, disparity, RIG)
    assert 0.3 < s.outline_seen < 0.8  # the cut edge along the leaf is occluded, the arc is not
    assert math.isnan(s.diameter_mm) and s.outcome.startswith(OCCLUDED_OUTLINE)
    loose = size_detection(det, disparity, RIG, min_outline_seen=0.0)
    # fitted to the free arc only, the size is the whole fruit's (30 px at d = 200: 9 mm)
    assert loose.outcome is None and abs(loose.minor_px - 30.0) < 2.0
    # the same cut mask without the leaf's disparity (something of the fruit's own depth) looks free
    flat = np.where(leaf, 150.0, disparity).astype(np.float32)
    assert size_detection(det, flat, RIG, min_outline_seen=0.0).outline_seen > 0.95


def test_a_free_mask_outline_is_seen_whole_and_the_detector_share_wins_when_given():
    disc = _disc_mask(90, 80, 15)
    disparity = np.where(disc, 200.0, 150.0).astype(np.float32)
    det = FruitletDetection.from_full_mask(disc, 0.9, True)
    s = size_detection(det, disparity, RIG)
    assert s.outline_seen == 1.0 and s.outcome is None
    told = FruitletDetection(det.mask, det.origin, det.score, True, outline_seen=0.5)
    assert size_detection(told, disparity, RIG).outcome.startswith(OCCLUDED_OUTLINE)
    pts = np.array([[0.5, 50.0], [20.0, 50.0], [100.0, 0.5]])  # on the border, inside, on the border
    assert contour_occluded(pts, disparity, float("nan")).tolist() == [True, False, True]
