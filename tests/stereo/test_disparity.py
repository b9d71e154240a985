"""Disparity ranges and SGBM: hand-computed ranges, bad input, shapes, a plane at known depth,
the noise estimate and the texture filter (pure noise, noisy and weak texture, the exact rule)."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from smallcrop_pipelines.capture.rig import StereoRig
from smallcrop_pipelines.stereo import disparity as disparity_module
from smallcrop_pipelines.stereo.disparity import (
    FRUITLET_DEPTH_TOLERANCE,
    FRUITLET_WORKING_DISTANCE_M,
    MIN_TEXTURE_SNR,
    PROBE_MIN_MATCHES,
    TEXTURE_FLOOR_DN,
    depth_range_m,
    disparity_range_px,
    estimate_noise_dn,
    local_std_dn,
    matched_noise_dn,
    scene_depths_m,
    search_band,
    sgbm_disparity,
    texture_window_px,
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


# --------------------------------------------------------------------------- texture filter


def _noisy(image: np.ndarray, sigma: float, seed: int) -> np.ndarray:
    """``image`` + white Gaussian noise of std ``sigma`` DN, rounded and clipped to uint8."""
    rng = np.random.default_rng(seed)
    noisy = np.asarray(image, dtype=np.float64) + rng.normal(0.0, sigma, np.shape(image))
    return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)


def _smooth_texture(shape: tuple[int, int], seed: int, up: int = 8) -> np.ndarray:
    """Random values in 40..215 DN upsampled ``up``x bicubically: texture, not pixel noise."""
    rng = np.random.default_rng(seed)
    h, w = shape
    coarse = rng.uniform(40, 215, (h // up + 3, w // up + 3)).astype(np.float32)
    return cv2.resize(coarse, None, fx=up, fy=up, interpolation=cv2.INTER_CUBIC)[:h, :w]


def _low_contrast(image: np.ndarray, contrast: float, sigma: float, seed: int) -> np.ndarray:
    """``100 + contrast * (image - 128)`` plus noise: the same texture, weaker."""
    return _noisy(100.0 + contrast * (image.astype(np.float64) - 128.0), sigma, seed)


class TestNoiseEstimate:
    @pytest.mark.parametrize("sigma", [1.0, 1.5, 3.0])
    def test_flat_image(self, sigma):
        image = _noisy(np.full((300, 400), 100.0), sigma, seed=0)
        # the rounding to 8 bits adds 1/12 DN^2 (measured within 3 %)
        assert estimate_noise_dn(image) == pytest.approx(math.sqrt(sigma**2 + 1 / 12), rel=0.1)

    @pytest.mark.parametrize("sigma", [1.5, 3.0])
    def test_textured_image_plus_known_noise(self, sigma):
        texture = _smooth_texture((300, 400), seed=1)
        assert estimate_noise_dn(np.rint(texture).astype(np.uint8)) < 0.5  # texture is not noise
        assert np.std(texture) > 10 * sigma  # ... though it is far stronger than the noise
        assert estimate_noise_dn(_noisy(texture, sigma, seed=2)) == pytest.approx(sigma, rel=0.2)

    def test_middlebury_plus_known_noise(self):
        from smallcrop_pipelines.capture.frames import read_image

        mb = Path(__file__).resolve().parents[1] / "data" / "middlebury2014_motorcycle_Q" / "im0.png"
        grey = cv2.cvtColor(read_image(mb), cv2.COLOR_RGB2GRAY)
        assert estimate_noise_dn(grey) < 1.0  # a clean image (measured 0.74 DN)
        assert estimate_noise_dn(_noisy(grey, 2.0, seed=3)) == pytest.approx(2.0, rel=0.2)  # 2.24

    def test_rgb_is_measured_in_grey(self):
        # independent noise per channel: the grey image's noise is sigma * |(0.299, 0.587, 0.114)|
        rgb = _noisy(np.full((300, 400, 3), 100.0), 2.0, seed=4)
        expected = math.sqrt((2.0 * math.hypot(0.299, 0.587, 0.114)) ** 2 + 2 / 12)  # two roundings
        assert estimate_noise_dn(rgb) == pytest.approx(expected, rel=0.1)

    def test_degenerate_and_bad_input(self):
        assert estimate_noise_dn(np.zeros((2, 50), np.uint8)) == 0.0
        assert estimate_noise_dn(np.full((50, 50), 7, np.uint8)) == 0.0
        with pytest.raises(ValueError, match="image must be uint8"):
            estimate_noise_dn(np.zeros((50, 50), np.float32))


class TestTextureHelpers:
    def test_window_and_matched_noise(self):
        assert texture_window_px(5) == 21 and texture_window_px(3) == 13 and texture_window_px(1) == 5
        assert matched_noise_dn(2.0, 1, 1) == 2.0  # no resampling
        assert matched_noise_dn(2.0, 2, 2) == pytest.approx(math.sqrt(1.0 + 1 / 12))

    def test_local_std(self):
        checker = (np.indices((40, 40)).sum(axis=0) % 2 * 2).astype(np.uint8)  # 0/2 DN
        std = local_std_dn(checker, 11)
        assert std.shape == (40, 40) and std.dtype == np.float32
        np.testing.assert_allclose(std[5:-5, 5:-5], 1.0, atol=1e-3)  # 61 vs 60 px of each
        assert np.all(local_std_dn(np.full((20, 30, 3), 9, np.uint8), 5) == 0)


class TestTextureFilter:
    @pytest.mark.parametrize("downscale", [1, 2])
    def test_pure_noise_is_not_matched(self, downscale):
        # two independent noise images on a dark constant: nothing to match
        left = _noisy(np.full((240, 320, 3), 10.0), 1.5, seed=5)
        right = _noisy(np.full((240, 320, 3), 10.0), 1.5, seed=6)
        args = {"min_disparity_px": 0, "num_disparities": 64, "downscale": downscale}
        unfiltered = sgbm_disparity(left, right, min_texture_snr=None, **args)
        filtered = sgbm_disparity(left, right, **args)
        # measured: 11 % / 23 % "valid" without the filter, none with it
        assert np.isfinite(unfiltered).mean() > 0.05
        assert np.isfinite(filtered).mean() < 0.002

    @pytest.mark.parametrize("downscale", [1, 2])
    def test_noisy_textured_plane_keeps_its_pixels_and_depth(self, downscale):
        clean_l, clean_r, truth = plane_pair(SMALL, 0.26, 0.34, seed=1)  # slanted, d = 132.5..99.9
        left, right = _noisy(clean_l, 1.5, seed=7), _noisy(clean_r, 1.5, seed=8)
        lo, num = working_range_px(SMALL, 2 / (1 / 0.26 + 1 / 0.34))
        disp = sgbm_disparity(left, right, min_disparity_px=lo, num_disparities=num, downscale=downscale)
        cols = np.arange(SMALL.width)[None, :]
        matchable = (cols - truth >= 0) & (cols >= 4) & (cols < SMALL.width - 4)
        valid = np.isfinite(disp) & matchable
        assert valid.sum() >= 0.9 * matchable.sum()
        depth = depth_from_disparity(disp, SMALL)
        true_depth = SMALL.fx * SMALL.baseline_m / (truth + SMALL.doffs_px)
        assert np.median(np.abs(depth[valid] / true_depth[valid] - 1)) < 0.005
        assert np.median(np.abs(disp[valid] - truth[valid])) < 0.5

    @pytest.mark.parametrize("sigma,kept", [(0.5, True), (1.5, True), (3.0, False)])
    def test_threshold_follows_the_noise_of_the_matched_image(self, sigma, kept):
        # one weak texture (3 % contrast) under three noise levels, matched at half resolution,
        # where the area averaging halves the noise: SGBM matches all three; the filter keeps
        # the texture while it is >= 2x the matched image's noise (a full-resolution window
        # would drop it already at 1.5 DN: measured 0 % kept)
        clean_l, clean_r, truth = plane_pair(SMALL, 0.3, seed=1)
        left, right = (_low_contrast(im, 0.03, sigma, seed=s) for im, s in ((clean_l, 9), (clean_r, 10)))
        lo, num = working_range_px(SMALL, 0.3)
        args = {"min_disparity_px": lo, "num_disparities": num, "downscale": 2}
        unfiltered = sgbm_disparity(left, right, min_texture_snr=None, **args)
        filtered = sgbm_disparity(left, right, **args)
        cols = np.arange(SMALL.width)[None, :]
        matchable = (cols - truth >= 0) & (cols >= 4) & (cols < SMALL.width - 4)
        assert (np.abs(unfiltered - truth) <= 1)[matchable].mean() > 0.95
        kept_share = np.isfinite(filtered)[matchable].mean()
        assert kept_share > 0.9 if kept else kept_share < 0.05

    @pytest.mark.parametrize("sigma", [1.5, 0.0])
    def test_rule_at_full_resolution(self, sigma):
        # downscale=1: invalid exactly where the 4-block (21 px) std is below
        # max(2 sigma_hat, 1 DN); sigma = 0 with a black left half: sigma_hat = 0, the 1 DN floor
        clean_l, clean_r, _ = plane_pair(SMALL, 0.3, seed=3, grey=True)
        left, right = _noisy(clean_l, sigma, seed=11), _noisy(clean_r, sigma, seed=12)
        left[100:250, 250:400] = _noisy(np.full((150, 150), 60.0), sigma, seed=13)  # a flat patch
        right[100:250, 136:286] = left[100:250, 250:400]  # at d = 114 px, as the plane
        if sigma == 0.0:
            left[:, :200] = 0
            right[:, :200] = 0
        noise = estimate_noise_dn(left)
        threshold = max(MIN_TEXTURE_SNR * noise, TEXTURE_FLOOR_DN)
        assert threshold == (TEXTURE_FLOOR_DN if sigma == 0 else pytest.approx(2 * noise))
        lo, num = working_range_px(SMALL, 0.3)
        args = {"min_disparity_px": lo, "num_disparities": num, "downscale": 1}
        unfiltered = sgbm_disparity(left, right, min_texture_snr=None, **args)
        filtered = sgbm_disparity(left, right, **args)
        weak = local_std_dn(left, 21) < threshold
        assert weak[120:230, 270:380].all() and weak.mean() < 0.5
        np.testing.assert_array_equal(np.isnan(filtered), np.isnan(unfiltered) | weak)
        kept = np.isfinite(filtered)
        np.testing.assert_array_equal(filtered[kept], unfiltered[kept])

    def test_none_disables_the_filter(self, monkeypatch):
        left = _noisy(np.full((120, 160), 10.0), 1.5, seed=14)
        right = _noisy(np.full((120, 160), 10.0), 1.5, seed=15)
        args = {"min_disparity_px": 0, "num_disparities": 32, "downscale": 1}
        filtered = sgbm_disparity(left, right, **args)

        def boom(*args, **kwargs):
            raise AssertionError("texture filter used with min_texture_snr=None")

        monkeypatch.setattr(disparity_module, "estimate_noise_dn", boom)
        monkeypatch.setattr(disparity_module, "_local_variance", boom)
        unfiltered = sgbm_disparity(left, right, min_texture_snr=None, **args)
        # the filter only ever removes pixels: what it keeps is OpenCV's value, bit for bit
        kept = np.isfinite(filtered)
        assert np.isfinite(unfiltered).sum() > 10 * max(1, kept.sum())
        assert np.isfinite(unfiltered[kept]).all()
        assert filtered[kept].tobytes() == unfiltered[kept].tobytes()

    @pytest.mark.parametrize("bad", [0, 0.0, -1.0, math.nan, math.inf, True, "2"])
    def test_bad_snr(self, bad):
        img = np.zeros((40, 64), dtype=np.uint8)
        with pytest.raises(ValueError, match="min_texture_snr"):
            sgbm_disparity(img, img, min_disparity_px=0, num_disparities=16, min_texture_snr=bad)

    def test_default(self):
        import inspect

        default = inspect.signature(sgbm_disparity).parameters["min_texture_snr"].default
        assert default == MIN_TEXTURE_SNR == 2.0 and TEXTURE_FLOOR_DN == 1.0


class TestSearchBand:
    """The scene's subject from sparse matches, and the band widened only when it lies outside."""

    BAND = (FRUITLET_WORKING_DISTANCE_M, FRUITLET_DEPTH_TOLERANCE)  # 0.159–0.371 m

    @pytest.mark.parametrize("z", [0.22, 0.3, 0.5])
    def test_sparse_depths_of_a_plane(self, z):
        left, right, _ = plane_pair(SMALL, z, seed=3)
        depths = scene_depths_m(left, right, SMALL)
        assert depths.size >= PROBE_MIN_MATCHES
        assert np.median(depths) == pytest.approx(z, rel=0.01)
        assert np.mean(np.abs(depths / z - 1) < 0.03) > 0.9

    def test_subject_inside_the_band_keeps_it(self):
        left, right, _ = plane_pair(SMALL, 0.26, seed=4)
        band = search_band(left, right, SMALL, *self.BAND)
        assert band.source == "configured" and band.working_distance_m == FRUITLET_WORKING_DISTANCE_M
        assert band.subject_depth_m == pytest.approx(0.26, rel=0.02)
        assert band.depth_tolerance == FRUITLET_DEPTH_TOLERANCE and band.matches >= PROBE_MIN_MATCHES

    @pytest.mark.parametrize("z", [0.5, 0.35, 0.16])  # beyond, at the far edge, at the near edge
    def test_subject_outside_or_at_the_edge_widens_the_band_to_take_it_in(self, z):
        left, right, _ = plane_pair(SMALL, z, seed=5)
        band = search_band(left, right, SMALL, *self.BAND)
        assert band.source == "scene" and band.subject_depth_m == pytest.approx(z, rel=0.02)
        near, far = depth_range_m(band.working_distance_m, band.depth_tolerance)
        configured = depth_range_m(*self.BAND)
        subject = depth_range_m(band.subject_depth_m, FRUITLET_DEPTH_TOLERANCE)
        assert near == pytest.approx(min(configured[0], subject[0]))
        assert far == pytest.approx(max(configured[1], subject[1]))
        lo, num = working_range_px(SMALL, band.working_distance_m, band.depth_tolerance)
        assert lo < SMALL.disparity_px(z) < lo + num - 1
        disp = sgbm_disparity(left, right, min_disparity_px=lo, num_disparities=num, downscale=1)
        assert np.nanmedian(depth_from_disparity(disp, SMALL)) == pytest.approx(z, rel=0.01)

    @pytest.mark.parametrize("z", [0.1, 0.12])
    def test_a_subject_too_near_for_its_own_band_gets_the_nearest_matchable_one(self, z):
        # about 0.1 m, the subject's band would start at 0.06 m, a disparity of 594 px in a 480 px
        # image: the band starts at the nearest depth matchable in the image instead, and holds z
        left, right, _ = plane_pair(SMALL, z, seed=9)
        band = search_band(left, right, SMALL, *self.BAND)
        assert band.source == "scene" and band.subject_depth_m == pytest.approx(z, rel=0.02)
        near, far = depth_range_m(band.working_distance_m, band.depth_tolerance)
        assert near == pytest.approx(SMALL.depth_m(SMALL.width - 2.0)) and far == pytest.approx(0.371)
        lo, num = working_range_px(SMALL, band.working_distance_m, band.depth_tolerance)
        assert lo < SMALL.disparity_px(z) < lo + num - 1
        disp = sgbm_disparity(left, right, min_disparity_px=lo, num_disparities=num, downscale=1)
        assert np.nanmedian(depth_from_disparity(disp, SMALL)) == pytest.approx(z, rel=0.01)

    @staticmethod
    def _before_backdrop(z_subject: float, z_back: float, share: float, seed: int):
        """A pair whose right ``share`` of the left image is a plane at ``z_subject`` and the rest
        one at ``z_back`` (in the right image the subject hides the backdrop from its left edge's
        match on); returns (left, right, first subject column)."""
        near_l, near_r, _ = plane_pair(SMALL, z_subject, seed=seed)
        far_l, far_r, _ = plane_pair(SMALL, z_back, seed=seed + 1)
        cut = int((1 - share) * SMALL.width)
        edge = cut - int(SMALL.disparity_px(z_subject))
        left = np.concatenate([far_l[:, :cut], near_l[:, cut:]], axis=1)
        right = np.concatenate([far_r[:, :edge], near_r[:, edge:]], axis=1)
        return left, right, cut

    def test_a_backdrop_behind_the_subject_does_not_move_the_band(self):
        # a subject at 0.28 m in 30 % of the image, a backdrop at 0.55 m: most matches lie
        # outside the band, but the subject (the nearer matches) inside
        left, right, _ = self._before_backdrop(0.28, 0.55, 0.3, seed=6)
        depths = scene_depths_m(left, right, SMALL)
        assert np.mean(depths > 0.45) > 0.5
        band = search_band(left, right, SMALL, *self.BAND)
        assert band.source == "configured"
        assert band.subject_depth_m == pytest.approx(0.28, rel=0.03)

    def test_a_subject_misjudged_on_a_far_canopy_keeps_what_the_band_covered(self):
        # a cluster at 0.3 m in 20 % of the image, a canopy at 1.5 m: the subject quantile lands
        # on the canopy, and the band grows to take it in without losing the cluster
        left, right, cut = self._before_backdrop(0.3, 1.5, 0.2, seed=10)
        band = search_band(left, right, SMALL, *self.BAND)
        assert band.source == "scene" and band.subject_depth_m > 1.0
        near, far = depth_range_m(band.working_distance_m, band.depth_tolerance)
        assert near == pytest.approx(0.159) and far > 1.5
        lo, num = working_range_px(SMALL, band.working_distance_m, band.depth_tolerance)
        disp = sgbm_disparity(left, right, min_disparity_px=lo, num_disparities=num, downscale=1)
        cluster = depth_from_disparity(disp, SMALL)[:, cut + 8 : -8]
        assert np.nanmedian(cluster) == pytest.approx(0.3, rel=0.01)

    def test_too_few_matches_keep_the_band(self):
        flat = np.full((SMALL.height, SMALL.width, 3), 90, np.uint8)
        band = search_band(flat, flat, SMALL, *self.BAND)
        assert band.source == "configured" and band.working_distance_m == FRUITLET_WORKING_DISTANCE_M
        assert band.matches < PROBE_MIN_MATCHES and math.isnan(band.subject_depth_m)
        assert set(band.to_dict()) == {
            "working_distance_m",
            "depth_tolerance",
            "source",
            "matches",
            "subject_depth_m",
        }

    def test_downscaled_probe_and_bad_input(self):
        left, right, _ = plane_pair(SMALL, 0.5, seed=8)
        assert np.median(scene_depths_m(left, right, SMALL, downscale=2)) == pytest.approx(0.5, rel=0.02)
        with pytest.raises(ValueError, match="downscale"):
            scene_depths_m(left, right, SMALL, downscale=0)
        with pytest.raises(ValueError, match="left"):
            scene_depths_m(left.astype(np.float32), right, SMALL)
