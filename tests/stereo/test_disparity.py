"""Disparity ranges and SGBM: hand-computed ranges, bad input, shapes, a plane at known depth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from smallcrop_pipelines.capture.rig import StereoRig
from smallcrop_pipelines.stereo.disparity import (
    depth_range_m,
    disparity_range_px,
    sgbm_disparity,
    working_range_px,
)
from smallcrop_pipelines.stereo.reproject import depth_from_disparity
from tests.stereo.synthetic import plane_pair

# the production rig of CONTRACTS.md §1
PROD = StereoRig(1440, 1080, 1750.0, 1750.0, 720.0, 540.0, 720.0, 0.06)
# a small test rig with a principal-point offset (doffs = cx_right - cx = 6 px)
SMALL = StereoRig(480, 360, 600.0, 600.0, 238.0, 181.0, 244.0, 0.06)


class TestDepthRange:
    def test_rule(self):
        assert depth_range_m(0.3) == pytest.approx((0.2, 0.4))
        assert depth_range_m(0.2) == pytest.approx((0.2 * 2 / 3, 0.2 * 4 / 3))
        assert depth_range_m(1.0, 0.5) == pytest.approx((0.5, 1.5))

    @pytest.mark.parametrize("bad", [0.0, -0.2, math.nan, math.inf, True, "0.3"])
    def test_bad_distance(self, bad):
        with pytest.raises(ValueError, match="working_distance_m"):
            depth_range_m(bad)

    @pytest.mark.parametrize("bad", [0.0, 1.0, -0.1, 1.5])
    def test_bad_tolerance(self, bad):
        with pytest.raises(ValueError, match="depth_tolerance"):
            depth_range_m(0.3, bad)


class TestDisparityRange:
    def test_production_rig_by_hand(self):
        # 0.2 m: near 0.1333 m -> d = 105 / 0.1333 = 787.5 -> 789 with margin; far 0.2667 m ->
        # 393.75 -> 392; 789 - 392 + 1 = 398 -> 400 (25 x 16)
        assert working_range_px(PROD, 0.2) == (392, 400)
        # 0.3 m: 0.2 m -> 525 -> 526; 0.4 m -> 262.5 -> 261; 266 -> 272
        assert working_range_px(PROD, 0.3) == (261, 272)

    def test_doffs_shifts_the_range(self):
        shifted = StereoRig(1440, 1080, 1750.0, 1750.0, 720.0, 540.0, 750.0, 0.06)  # doffs = 30
        assert working_range_px(shifted, 0.3) == (261 - 30, 272)

    @pytest.mark.parametrize("rig", [PROD, SMALL])
    @pytest.mark.parametrize("near,far", [(0.15, 0.5), (0.35, 0.45), (0.3, 3.0)])
    def test_covers_true_disparities(self, rig, near, far):
        lo, num = disparity_range_px(rig, near, far)
        assert num % 16 == 0 and num > 0
        for z in np.linspace(near, far, 50):
            d = rig.fx * rig.baseline_m / z - (rig.cx_right - rig.cx)
            assert lo < d < lo + num - 1, (z, d, lo, num)
        # and not wastefully wider than the margins plus the rounding to 16
        span = rig.disparity_px(near) - rig.disparity_px(far)
        assert num < span + 2 + 2 + 16

    def test_far_at_infinity(self):
        lo, num = disparity_range_px(SMALL, 1.0, math.inf)
        assert lo == math.floor(-6.0) - 1  # a point at infinity has d = -(cx_right - cx) = -6 px
        assert lo + num - 1 >= math.ceil(600 * 0.06 / 1.0 - 6)

    @pytest.mark.parametrize(
        "near,far,name",
        [(0.0, 1.0, "near_m"), (-1.0, 1.0, "near_m"), (0.5, 0.5, "far_m"), (0.5, 0.4, "far_m")],
    )
    def test_bad_depths(self, near, far, name):
        with pytest.raises(ValueError, match=name):
            disparity_range_px(SMALL, near, far)

    def test_too_close(self):
        with pytest.raises(ValueError, match="near_m = 0.05 m gives a disparity of 714 px"):
            disparity_range_px(SMALL, 0.05, 1.0)

    def test_needs_rectified_rig(self):
        with pytest.raises(ValueError, match="rig"):
            disparity_range_px({"fx": 1}, 0.2, 0.4)


class TestSgbmBadInput:
    img = np.zeros((40, 64), dtype=np.uint8)

    @pytest.mark.parametrize(
        "left,right,kwargs,name",
        [
            (img, np.zeros((40, 65), np.uint8), {}, "right"),
            (img.astype(np.float32), img, {}, "left"),
            (img, img.astype(np.uint16), {}, "right"),
            (np.zeros((40, 64, 4), np.uint8), np.zeros((40, 64, 4), np.uint8), {}, "left"),
            (img, img, {"num_disparities": 20}, "num_disparities"),
            (img, img, {"num_disparities": 0}, "num_disparities"),
            (img, img, {"num_disparities": 16.0}, "num_disparities"),
            (img, img, {"min_disparity_px": 1.5}, "min_disparity_px"),
            (img, img, {"min_disparity_px": -64}, "min_disparity_px"),
            (img, img, {"min_disparity_px": 64}, "min_disparity_px"),
            (img, img, {"block_size_px": 4}, "block_size_px"),
            (img, img, {"block_size_px": 13}, "block_size_px"),
            (img, img, {"downscale": 0}, "downscale"),
            (img, img, {"mode": "fast"}, "mode"),
        ],
    )
    def test_names_the_argument(self, left, right, kwargs, name):
        args = {"min_disparity_px": 0, "num_disparities": 16, **kwargs}
        with pytest.raises(ValueError, match=name):
            sgbm_disparity(left, right, **args)


class TestSgbmShapes:
    @pytest.mark.parametrize("grey", [True, False])
    @pytest.mark.parametrize("downscale", [1, 2, 3])
    def test_shape_dtype_range(self, grey, downscale):
        rig = StereoRig(161, 121, 200.0, 200.0, 80.0, 60.0, 80.0, 0.05)  # odd size
        left, right, _ = plane_pair(rig, 0.5, grey=grey)  # d = 20 px
        lo, num = 3, 32
        disp = sgbm_disparity(left, right, min_disparity_px=lo, num_disparities=num, downscale=downscale)
        assert disp.shape == (121, 161) and disp.dtype == np.float32
        finite = disp[np.isfinite(disp)]
        assert finite.size > 0.3 * disp.size
        assert finite.min() >= lo and finite.max() <= lo + num - 1

    def test_all_invalid_outside_range(self):
        # the plane's disparity (20 px) is above the searched range -60..-29: whatever SGBM
        # finds, nothing outside the range may come out
        rig = StereoRig(320, 120, 200.0, 200.0, 160.0, 60.0, 160.0, 0.05)
        left, right, _ = plane_pair(rig, 0.5)
        disp = sgbm_disparity(left, right, min_disparity_px=-60, num_disparities=32, downscale=1)
        finite = disp[np.isfinite(disp)]
        assert finite.size == 0 or (finite.min() >= -60 and finite.max() <= -29)


class TestSgbmPlane:
    """A plane at known depth: SGBM + depth_from_disparity within 0.5 % of the true depth."""

    @pytest.mark.parametrize(
        "z_left,z_right,downscale",
        [
            (0.3, 0.3, 2),  # fronto-parallel, d = 114 px (sub-pixel: doffs 6 px, fx b = 36 px m)
            (0.2537, 0.2537, 1),  # d = 135.90 px, full resolution
            (0.26, 0.34, 2),  # slanted: d from 132.5 to 99.9 px
        ],
    )
    def test_depth_within_half_percent(self, z_left, z_right, downscale):
        left, right, truth = plane_pair(SMALL, z_left, z_right, seed=1)
        z_mid = 2 / (1 / z_left + 1 / z_right)
        lo, num = working_range_px(SMALL, z_mid)
        disp = sgbm_disparity(left, right, min_disparity_px=lo, num_disparities=num, downscale=downscale)
        depth = depth_from_disparity(disp, SMALL)
        true_depth = SMALL.fx * SMALL.baseline_m / (truth + SMALL.doffs_px)
        cols = np.arange(SMALL.width)[None, :]
        matchable = (cols - truth >= 0) & (cols >= 4) & (cols < SMALL.width - 4)
        valid = np.isfinite(depth) & matchable
        assert valid.sum() > 0.9 * matchable.sum()
        rel = np.abs(depth[valid] / true_depth[valid] - 1)
        assert np.median(rel) < 0.005
        assert np.median(np.abs(disp[valid] - truth[valid])) < 0.5  # px

    @pytest.mark.parametrize("downscale", [1, 2])
    @pytest.mark.parametrize("full_width", [True, False])
    def test_full_width_recovers_the_left_band(self, full_width, downscale):
        # d = 114 px, but the range reaches 178 px: OpenCV alone leaves columns < lo + num invalid
        left, right, truth = plane_pair(SMALL, 0.3, seed=2)
        lo, num = working_range_px(SMALL, 0.3)
        disp = sgbm_disparity(
            left, right, min_disparity_px=lo, num_disparities=num, downscale=downscale, full_width=full_width
        )
        band = disp[:, 120 : lo + num - 4]  # seen by both cameras, left of OpenCV's valid region
        if full_width:
            assert np.isfinite(band).mean() > 0.95
            assert np.nanmedian(np.abs(band - truth[:, 120 : lo + num - 4])) < 0.3
        else:
            assert np.isfinite(band).mean() < 0.05
        # columns < 100 have their match outside the right image (u < d): they must stay invalid
        # (measured with the mirrored padding: 0.04 % / 0.4 % valid; a replicated border: 4 % / 93 %)
        assert np.isfinite(disp[:, :100]).mean() < 0.02
