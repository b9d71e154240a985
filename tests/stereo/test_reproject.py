"""Disparity -> depth -> points: exact numbers worked by hand, NaN rules, shapes, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from smallcrop_pipelines.capture.rig import StereoRig
from smallcrop_pipelines.stereo.reproject import (
    depth_from_disparity,
    disparity_from_depth,
    points_from_disparity,
    points_to_pixels,
)

# fx b = 1000 * 0.1 = 100 px m; doffs = cx_right - cx = 310 - 300 = 10 px
RIG = StereoRig(width=6, height=4, fx=1000.0, fy=800.0, cx=300.0, cy=200.0, cx_right=310.0, baseline_m=0.1)
SMALL = StereoRig(width=6, height=4, fx=1000.0, fy=800.0, cx=2.0, cy=1.0, cx_right=12.0, baseline_m=0.1)


class TestDepth:
    def test_by_hand(self):
        # Z = 100 / (d + 10): d = 40 -> 2.0 m, d = 90 -> 1.0 m, d = -5 -> 20 m (still in front)
        disp = np.array([[40.0, 90.0, -5.0]], dtype=np.float32)
        np.testing.assert_allclose(depth_from_disparity(disp, RIG), [[2.0, 1.0, 20.0]], rtol=1e-6)

    def test_doffs_matters(self):
        # the same disparity on a rig without the offset gives 100 / 40 = 2.5 m, not 2.0 m
        plain = StereoRig(6, 4, 1000.0, 800.0, 300.0, 200.0, 300.0, 0.1)
        assert depth_from_disparity(np.array([[40.0]]), plain)[0, 0] == pytest.approx(2.5)

    def test_invalid_is_nan(self):
        # d + doffs <= 0 (at or beyond infinity) and non-finite disparities -> NaN
        disp = np.array([[-10.0, -20.0, np.nan, np.inf, -np.inf]])
        assert np.isnan(depth_from_disparity(disp, RIG)).all()

    def test_dtype_shape(self):
        out = depth_from_disparity(np.full((3, 5), 40.0), RIG)
        assert out.dtype == np.float32 and out.shape == (3, 5)

    @pytest.mark.parametrize(
        "bad,match",
        [
            (np.zeros(5), "disparity_px"),
            (np.zeros((2, 2, 2)), "disparity_px"),
            (np.zeros((2, 2), int), "float"),
        ],
    )
    def test_bad_input(self, bad, match):
        with pytest.raises(ValueError, match=match):
            depth_from_disparity(bad, RIG)

    def test_needs_stereo_rig(self):
        with pytest.raises(ValueError, match="rig"):
            depth_from_disparity(np.zeros((2, 2)), object())

    def test_inverse(self):
        depth = np.array([0.5, 2.0, -1.0, 0.0, np.nan])
        disp = disparity_from_depth(depth, RIG)
        np.testing.assert_allclose(disp[:2], [190.0, 40.0])
        assert np.isnan(disp[2:]).all()


class TestPoints:
    def test_by_hand(self):
        # pixel (u, v) = (5, 3) with d = 40: Z = 100 / (40 + 10) = 2.0 m,
        # X = (5 - 2) * 2 / 1000 = 0.006 m, Y = (3 - 1) * 2 / 800 = 0.005 m
        disp = np.full((4, 6), np.nan, dtype=np.float32)
        disp[3, 5] = 40.0
        disp[0, 0] = 90.0  # Z = 1.0, X = (0 - 2) / 1000, Y = (0 - 1) / 800
        pts = points_from_disparity(disp, SMALL)
        assert pts.shape == (4, 6, 3) and pts.dtype == np.float32
        np.testing.assert_allclose(pts[3, 5], [0.006, 0.005, 2.0], rtol=1e-6)
        np.testing.assert_allclose(pts[0, 0], [-0.002, -0.00125, 1.0], rtol=1e-6)
        assert np.isnan(pts[1, 1]).all()
        assert np.isfinite(pts).all(axis=2).sum() == 2

    def test_shape_must_match_rig(self):
        with pytest.raises(ValueError, match=r"disparity_px has shape \(4, 5\)"):
            points_from_disparity(np.zeros((4, 5)), SMALL)

    def test_round_trip_through_pixels(self):
        rng = np.random.default_rng(0)
        disp = rng.uniform(0.0, 80.0, (4, 6))
        pts = points_from_disparity(disp, SMALL)
        uvd = points_to_pixels(pts, SMALL)
        v, u = np.mgrid[0:4, 0:6]
        np.testing.assert_allclose(uvd[..., 0], u, atol=1e-4)
        np.testing.assert_allclose(uvd[..., 1], v, atol=1e-4)
        np.testing.assert_allclose(uvd[..., 2], disp, atol=1e-3)

    def test_points_to_pixels_by_hand(self):
        # X = 0.2, Y = -0.1, Z = 2: u = 1000 * 0.1 + 300 = 400, v = 800 * -0.05 + 200 = 160,
        # d = 100 / 2 - 10 = 40
        out = points_to_pixels(np.array([[0.2, -0.1, 2.0], [0.0, 0.0, -1.0]]), RIG)
        np.testing.assert_allclose(out[0], [400.0, 160.0, 40.0])
        assert np.isnan(out[1]).all()
        with pytest.raises(ValueError, match="points_m"):
            points_to_pixels(np.zeros((3, 2)), RIG)
