import math

import cv2
import numpy as np
import pytest

from smallcrop_pipelines.capture.rig import StereoRig
from smallcrop_pipelines.fruitlets.detections import FruitletDetection
from smallcrop_pipelines.fruitlets.sizing import (
    DIAMETER_FITS,
    FLAT_OUTLINE,
    NO_CIRCLE,
    NO_DISPARITY,
    OCCLUDED_OUTLINE,
    centre_disparity,
    contour_occluded,
    fit_circle,
    size_detection,
)

RIG = StereoRig(
    width=200, height=160, fx=1000.0, fy=1000.0, cx=100.0, cy=80.0, cx_right=100.0, baseline_m=0.06
)


def _disc_mask(cx, cy, r, shape=(160, 200)):
    ys, xs = np.mgrid[: shape[0], : shape[1]]
    return (xs - cx) ** 2 + (ys - cy) ** 2 <= r * r


def test_contour_fit_gives_the_diameter_from_the_fitted_width_baseline_and_disparity():
    # a 30 px disc at 0.3 m (d = 1000 * 0.06 / 0.3 = 200 px) is 30 * 0.3 / 1000 m = 9 mm wide
    det = FruitletDetection.from_full_mask(_disc_mask(90.3, 70.6, 15.0), 0.9, True)
    disparity = np.full((160, 200), 200.0, dtype=np.float32)
    for fit in DIAMETER_FITS:
        s = size_detection(det, disparity, RIG, diameter_fit=fit)
        assert s.outcome is None
        assert abs(s.minor_px - 30.0) < 0.6 and abs(s.diameter_px - 30.0) < 0.6
        assert abs(s.u_px - 90.3) < 0.3 and abs(s.v_px - 70.6) < 0.3
        assert abs(s.diameter_mm - s.diameter_px * 0.06 / 200.0 * 1000) < 1e-9
        assert abs(s.diameter_mm - 9.0) < 0.2
    assert size_detection(det, disparity, RIG, diameter_fit="minor_axis").diameter_px == s.minor_px
    with pytest.raises(ValueError, match="diameter_fit"):
        size_detection(det, disparity, RIG, diameter_fit="major_axis")


def test_fit_points_are_used_when_given_and_the_max_disparity_of_the_window_decides():
    theta = np.linspace(0, 2 * math.pi, 40, endpoint=False)
    pts = np.column_stack([100 + 14 * np.cos(theta), 80 + 12 * np.sin(theta)])  # 28 x 24 px ellipse
    det = FruitletDetection(_disc_mask(100, 80, 5)[70:91, 90:111], (90, 70), 0.8, True, fit_points=pts)
    disparity = np.full((160, 200), 150.0, dtype=np.float32)
    disparity[80, 100] = 160.0  # the fruit's nearest point
    s = size_detection(det, disparity, RIG, diameter_fit="minor_axis")
    assert abs(s.major_px - 28) < 1e-3 and abs(s.minor_px - 24) < 1e-3
    assert s.disparity_px == 160.0
    assert abs(s.diameter_mm - 24 * 0.06 / 160.0 * 1000) < 1e-6
    # the default circle's diameter lies between the ellipse's axes
    c = size_detection(det, disparity, RIG)
    assert 24.5 < c.diameter_px < 27.5 and abs(c.diameter_mm - c.diameter_px * 0.06 / 160.0 * 1000) < 1e-6


def test_an_outline_flatter_than_a_fruitlet_gives_no_size_and_says_why():
    theta = np.linspace(0, 2 * math.pi, 40, endpoint=False)
    pts = np.column_stack([100 + 20 * np.cos(theta), 80 + 12 * np.sin(theta)])  # 40 x 24: ratio 0.6
    det = FruitletDetection(_disc_mask(100, 80, 5)[70:91, 90:111], (90, 70), 0.8, True, fit_points=pts)
    s = size_detection(det, np.full((160, 200), 150.0, dtype=np.float32), RIG)
    assert math.isnan(s.diameter_mm) and s.outcome.startswith(FLAT_OUTLINE) and "0.60 < 0.80" in s.outcome
    assert abs(s.minor_px - 24) < 1e-3 and s.disparity_px == 150.0  # measured, only not taken as a size
    loose = size_detection(
        det, np.full((160, 200), 150.0, dtype=np.float32), RIG, min_axis_ratio=0.5, diameter_fit="minor_axis"
    )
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
    assert loose.outcome is None and abs(loose.diameter_px - 30.0) < 1.0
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


def test_the_circle_fit_recovers_a_circle_from_an_arc_and_shrugs_off_a_few_stray_points():
    rng = np.random.default_rng(3)
    theta = np.linspace(0.2, 0.2 + 0.6 * 2 * math.pi, 50)  # 60 % of the outline
    pts = np.column_stack([40 + 12 * np.cos(theta), 30 + 12 * np.sin(theta)]) + rng.normal(0, 0.2, (50, 2))
    cx, cy, r = fit_circle(pts)
    assert abs(cx - 40) < 0.3 and abs(cy - 30) < 0.3 and abs(r - 12) < 0.3
    # five points on a neighbour's edge, 6 px outside, move the soft-L1 fit little
    stray = np.column_stack([40 + 18 * np.cos(theta[:5]), 30 + 18 * np.sin(theta[:5])])
    assert abs(fit_circle(np.vstack([pts, stray]))[2] - 12) < 0.6


def test_on_half_an_outline_with_edge_noise_the_circle_is_unbiased_and_the_ellipse_minor_axis_short():
    """Why the diameter is the circle's: an ellipse's axis ratio is free, and on a noisy arc the
    smaller of its two axes comes out short (the minimum of two noisy estimates)."""
    circle, minor = [], []
    for k in range(100):
        rng = np.random.default_rng(k)
        t0 = rng.uniform(0, 2 * math.pi)
        theta = np.linspace(t0, t0 + math.pi, 40)  # half the outline, 0.5 px edge noise
        pts = np.column_stack([40 + 12 * np.cos(theta), 30 + 12 * np.sin(theta)]) + rng.normal(
            0, 0.5, (40, 2)
        )
        circle.append(fit_circle(pts)[2] - 12)
        (_, _), (a, b), _ = cv2.fitEllipse(pts.astype(np.float32).reshape(-1, 1, 2))
        minor.append(min(a, b) / 2 - 12)
    assert abs(np.mean(circle)) < 0.1 and np.std(circle) < 0.25
    assert np.mean(minor) < -0.2 and np.std(minor) > 2 * np.std(circle)


def test_points_that_fit_no_circle_give_nans_and_no_size():
    assert all(math.isnan(v) for v in fit_circle(np.array([[0.0, 0.0], [1.0, 1.0]])))
    line = np.column_stack([np.linspace(0, 30, 20), np.full(20, 5.0)])
    assert all(math.isnan(v) for v in fit_circle(line))
    # through the mask's centre, so that the disparity there is valid: the circle is what fails
    det = FruitletDetection(
        _disc_mask(100, 80, 5)[70:91, 90:111], (90, 70), 0.8, True, fit_points=line + [85.0, 75.0]
    )
    s = size_detection(det, np.full((160, 200), 150.0, dtype=np.float32), RIG)
    assert math.isnan(s.diameter_mm) and s.outcome == NO_CIRCLE and math.isnan(s.diameter_px)
