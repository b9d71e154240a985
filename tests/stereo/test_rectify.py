"""Rectification: a synthetic raw rig, known 3-D points projected with OpenCV, round trips."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from smallcrop_pipelines.capture.rig import StereoRig, UnrectifiedRig
from smallcrop_pipelines.stereo.rectify import (
    Rectification,
    rectification_for,
    rectified_rig,
    rectify_pair,
    rectify_points,
)
from smallcrop_pipelines.stereo.reproject import depth_from_disparity, points_from_disparity

K_L = np.array([[800.0, 0.0, 322.0], [0.0, 805.0, 236.0], [0.0, 0.0, 1.0]])
K_R = np.array([[810.0, 0.0, 315.0], [0.0, 808.0, 244.0], [0.0, 0.0, 1.0]])
D_L = np.array([-0.12, 0.05, 0.001, -0.0005, 0.0])
D_R = np.array([-0.10, 0.03, -0.0008, 0.0004, 0.0])
R_LR = cv2.Rodrigues(np.array([0.01, -0.02, 0.005]))[0]
T_LR = np.array([-0.06, 0.001, 0.0005])  # the right camera ~6 cm to the right of the left one


def raw_rig(T: np.ndarray = T_LR) -> UnrectifiedRig:
    return UnrectifiedRig(640, 480, K_L, D_L, K_R, D_R, R_LR, np.asarray(T, dtype=np.float64))


@pytest.fixture(scope="module")
def rect() -> Rectification:
    return rectification_for(raw_rig())


def scene_points(n: int = 200, seed: int = 0) -> np.ndarray:
    """(n, 3) points of the raw left camera frame, 0.3-0.8 m away, inside both fields of view."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(0.3, 0.8, n)
    x = rng.uniform(-0.2, 0.15, n) * z
    y = rng.uniform(-0.2, 0.2, n) * z
    return np.c_[x, y, z]


def project(points: np.ndarray, side: str) -> np.ndarray:
    if side == "left":
        img, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), K_L, D_L)
    else:
        img, _ = cv2.projectPoints(points, cv2.Rodrigues(R_LR)[0], T_LR, K_R, D_R)
    return img.reshape(-1, 2)


class TestRectifiedRig:
    def test_conventions(self, rect):
        rig = rect.rig
        assert isinstance(rig, StereoRig)
        assert (rig.width, rig.height) == (640, 480)
        assert rig.baseline_m == pytest.approx(np.linalg.norm(T_LR), rel=1e-9)  # |T|
        assert rig.cx_right == rig.cx  # CALIB_ZERO_DISPARITY
        assert rig.fx == rig.fy > 0
        assert rect.P_right[0, 3] == pytest.approx(-rig.fx * rig.baseline_m)

    def test_alpha_zero_has_no_black_border(self, rect):
        white = np.full((480, 640), 255, dtype=np.uint8)
        left, right = rectify_pair(white, white, rect)
        # every rectified pixel comes from inside the raw image (bilinear edge: >= 1 px margin)
        assert left[2:-2, 2:-2].min() == 255 and right[2:-2, 2:-2].min() == 255

    def test_rectified_rig_of_either_kind(self, rect):
        assert rectified_rig(raw_rig()) == rect.rig
        assert rectified_rig(rect.rig) is rect.rig
        with pytest.raises(ValueError, match="rig"):
            rectified_rig({"fx": 1.0})

    def test_the_images_encoding_is_kept_through_rectification(self):
        from dataclasses import replace

        assert rectified_rig(raw_rig()).encoding == "srgb"
        assert rectified_rig(replace(raw_rig(), encoding=2.2)).encoding == 2.2

    def test_right_camera_on_the_left_is_rejected(self):
        with pytest.raises(ValueError, match=r"rig\.T.*swap"):
            rectification_for(raw_rig(np.array([0.06, 0.001, 0.0])))

    def test_vertical_rig_is_rejected(self):
        with pytest.raises(ValueError, match=r"rig\.T.*vertical"):
            rectification_for(raw_rig(np.array([-0.001, -0.06, 0.0])))

    def test_needs_unrectified_rig(self, rect):
        with pytest.raises(ValueError, match="UnrectifiedRig"):
            rectification_for(rect.rig)


class TestPointRoundTrip:
    def test_same_row_and_depth(self, rect):
        points = scene_points()
        left = rectify_points(project(points, "left"), "left", rect)
        right = rectify_points(project(points, "right"), "right", rect)
        assert left.shape == right.shape == (len(points), 2)
        assert np.abs(left[:, 1] - right[:, 1]).max() < 0.05  # px: horizontal epipolar lines
        disparity = left[:, 0] - right[:, 0]
        assert (disparity > 0).all()  # the right camera is to the right
        # depth of the rectified disparity = depth in the rectified left frame
        z_rect = (rect.R_left @ points.T).T[:, 2]
        z = rect.rig.fx * rect.rig.baseline_m / (disparity + rect.rig.doffs_px)
        np.testing.assert_allclose(z, z_rect, rtol=1e-6)

    def test_points_back_in_3d(self, rect):
        # one point through the dense path: put its disparity into a map, reproject, rotate back
        points = scene_points(5, seed=3)
        left = rectify_points(project(points, "left"), "left", rect)
        right = rectify_points(project(points, "right"), "right", rect)
        for p, ql, qr in zip(points, left, right, strict=True):
            u, v = int(round(ql[0])), int(round(ql[1]))
            disp = np.full((480, 640), np.nan, dtype=np.float32)
            disp[v, u] = ql[0] - qr[0]
            xyz_rect = points_from_disparity(disp, rect.rig)[v, u].astype(np.float64)
            # the map samples the pixel centre (u, v), not the exact sub-pixel (x, y): move along
            # the ray to compare the depth, then compare the ray direction at pixel resolution
            assert xyz_rect[2] == pytest.approx((rect.R_left @ p)[2], rel=1e-5)
            back = rect.R_left.T @ xyz_rect
            assert np.linalg.norm(back - p) < 1.5 * p[2] / rect.rig.fx  # within ~1 px at depth Z

    def test_depth_map_matches(self, rect):
        disp = np.full((480, 640), 60.0, dtype=np.float32)
        depth = depth_from_disparity(disp, rect.rig)
        assert depth[0, 0] == pytest.approx(rect.rig.fx * np.linalg.norm(T_LR) / 60.0, rel=1e-6)

    def test_strong_distortion_at_the_corners(self):
        # OpenCV's default 5 undistortion iterations leave 0.06 px here; rectify_points iterates
        # to convergence: map image-corner pixels to the rectified image and project them back
        dist = np.array([-0.3, 0.1, 0.0, 0.0, 0.0])
        rig = UnrectifiedRig(640, 480, K_L, dist, K_R, dist, R_LR, T_LR)
        rect = rectification_for(rig)
        raw = np.array([[3.0, 3.0], [636.0, 3.0], [3.0, 476.0], [636.0, 476.0], [320.0, 240.0]])
        for side, K, R in (("left", K_L, rect.R_left), ("right", K_R, rect.R_right)):
            q = rectify_points(raw, side, rect)
            P = rect.P_left if side == "left" else rect.P_right
            rays = np.c_[(q[:, 0] - P[0, 2]) / P[0, 0], (q[:, 1] - P[1, 2]) / P[1, 1], np.ones(len(q))]
            back, _ = cv2.projectPoints((R.T @ rays.T).T, np.zeros(3), np.zeros(3), K, dist)
            assert np.abs(back.reshape(-1, 2) - raw).max() < 1e-3

    def test_bad_input(self, rect):
        with pytest.raises(ValueError, match="side"):
            rectify_points(np.zeros((3, 2)), "middle", rect)
        with pytest.raises(ValueError, match="points_px"):
            rectify_points(np.zeros((3, 3)), "left", rect)
        assert rectify_points(np.zeros((0, 2)), "left", rect).shape == (0, 2)
        with pytest.raises(ValueError, match="rect"):
            rectify_points(np.zeros((3, 2)), "left", rect.rig)


class TestRectifyPair:
    @pytest.mark.parametrize("shape", [(480, 640), (480, 640, 3)])
    def test_shapes(self, rect, shape):
        rng = np.random.default_rng(0)
        left = rng.integers(0, 256, shape, dtype=np.uint8)
        right = rng.integers(0, 256, shape, dtype=np.uint8)
        left_r, right_r = rectify_pair(left, right, rect)
        assert left_r.shape == right_r.shape == shape
        assert left_r.dtype == right_r.dtype == np.uint8

    def test_images_agree_with_points(self, rect):
        # a bright blob at a projected point of each raw image lands where rectify_points says
        points = np.array([[0.05, -0.03, 0.5], [-0.08, 0.06, 0.4]])
        for side, idx in (("left", 0), ("right", 1)):
            raw = np.zeros((480, 640), dtype=np.float32)
            px = project(points, side)
            for x, y in px:
                cv2.circle(raw, (int(round(x * 16)), int(round(y * 16))), 16 * 3, 1.0, -1, cv2.LINE_AA, 4)
            raw = cv2.GaussianBlur(raw, (0, 0), 1.5)
            pair = rectify_pair(raw, raw, rect)
            expected = rectify_points(px, side, rect)
            image = pair[idx]
            for ex, ey in expected:
                x0, y0 = int(ex) - 8, int(ey) - 8
                win = image[y0 : y0 + 17, x0 : x0 + 17]
                ys, xs = np.mgrid[y0 : y0 + 17, x0 : x0 + 17]
                cx, cy = (win * xs).sum() / win.sum(), (win * ys).sum() / win.sum()
                assert abs(cx - ex) < 0.25 and abs(cy - ey) < 0.25, (side, cx, cy, ex, ey)

    @pytest.mark.parametrize("which", ["left", "right"])
    def test_wrong_size(self, rect, which):
        good = np.zeros((480, 640), dtype=np.uint8)
        bad = np.zeros((481, 640), dtype=np.uint8)
        args = (bad, good) if which == "left" else (good, bad)
        with pytest.raises(ValueError, match=which):
            rectify_pair(*args, rect)
