"""Stereo calibration on OpenCV's real chessboard pairs (tests/data/opencv_stereo_chessboard)."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from smallcrop_pipelines.capture.frames import read_image
from smallcrop_pipelines.capture.rig import load_rig, save_rig
from smallcrop_pipelines.errors import InputError
from smallcrop_pipelines.resources.disparity import SgbmDisparity
from smallcrop_pipelines.stereo.calibrate import CalibrationResult, calibrate_stereo, same_board_order
from smallcrop_pipelines.stereo.rectify import rectification_for, rectify_pair, rectify_points

DATA = Path(__file__).resolve().parents[1] / "data" / "opencv_stereo_chessboard"
NAMES = ["01", "02", "03", "04", "05", "06", "07", "08", "09", "11", "12", "13", "14"]  # no 10


@pytest.fixture(scope="module")
def result() -> CalibrationResult:
    return calibrate_stereo(DATA, 9, 6, 25.0)


class TestRealChessboard:
    def test_all_pairs_used(self, result):
        assert result.used == NAMES
        assert result.skipped == []
        assert set(result.image_points) == set(NAMES)
        left, right = result.image_points["01"]
        assert left.shape == right.shape == (54, 2)

    def test_reprojection_error(self, result):
        # measured 0.200 px (OpenCV 5.1; OpenCV's own sample gets ~0.45 px with 11 px windows)
        assert 0.05 < result.rms_px < 0.3

    def test_rig(self, result):
        rig = result.rig
        assert (rig.width, rig.height) == (640, 480)
        # measured |T| = 0.08318 m if the squares are 25 mm; the right camera is to the right
        assert rig.baseline_m == pytest.approx(0.0832, rel=0.01)
        assert rig.T[0] < 0 and abs(rig.T[0]) > 0.99 * rig.baseline_m
        # left_intrinsics.yml (OpenCV's own calibration of the left camera) says fx = 535.9
        assert rig.K_left[0, 0] == pytest.approx(535.9, rel=0.01)
        assert rig.dist_left.shape == rig.dist_right.shape == (5,)

    def test_rectified_corners_share_rows(self, result):
        rect = rectification_for(result.rig)
        dy, disparities = [], []
        for name in result.used:
            left, right = result.image_points[name]
            ql, qr = rectify_points(left, "left", rect), rectify_points(right, "right", rect)
            dy.append(ql[:, 1] - qr[:, 1])
            disparities.append(ql[:, 0] - qr[:, 0])
        dy = np.concatenate(dy)
        # measured vertical disparity RMS 0.142 px (max 0.69 px) over 13 x 54 corners
        assert np.sqrt(np.mean(dy**2)) < 0.2
        assert (np.concatenate(disparities) > 0).all()

    def test_metric_reconstruction_of_the_board(self, result):
        # triangulate every pair's corners with the rectified rig: neighbouring corners must be
        # one square (25 mm) apart
        rect = rectification_for(result.rig)
        rig = rect.rig
        spacings = []
        for name in result.used:
            left, right = result.image_points[name]
            ql, qr = rectify_points(left, "left", rect), rectify_points(right, "right", rect)
            z = rig.fx * rig.baseline_m / (ql[:, 0] - qr[:, 0] + rig.doffs_px)
            xyz = np.c_[(ql[:, 0] - rig.cx) * z / rig.fx, (ql[:, 1] - rig.cy) * z / rig.fy, z].reshape(
                6, 9, 3
            )
            spacings.append(np.linalg.norm(np.diff(xyz, axis=1), axis=2).ravel())
            spacings.append(np.linalg.norm(np.diff(xyz, axis=0), axis=2).ravel())
        spacings = np.concatenate(spacings)
        # measured: median 25.007 mm, 95th percentile of |error| 0.35 mm (boards 0.26-0.36 m away)
        assert np.median(spacings) == pytest.approx(0.025, rel=0.002)
        assert np.percentile(np.abs(spacings - 0.025), 95) < 0.0007

    def test_dense_disparity_at_the_corners(self, result):
        # the round trip calibrate -> rectify images -> SGBM (default backend) -> disparity: at
        # every detected corner the dense disparity must agree with the corners' own disparity
        rect = rectification_for(result.rig)
        rig = rect.rig
        errors = []
        for name in result.used:
            left, right = result.image_points[name]
            ql, qr = rectify_points(left, "left", rect), rectify_points(right, "right", rect)
            corner_disp = ql[:, 0] - qr[:, 0]
            images = rectify_pair(
                read_image(DATA / f"left{name}.jpg"), read_image(DATA / f"right{name}.jpg"), rect
            )
            distance = float(np.median(rig.fx * rig.baseline_m / corner_disp))  # board at 0.27-0.40 m
            disp = SgbmDisparity(working_distance_m=distance).compute(*images, rig)
            xs, ys = ql[:, 0].astype(np.float32)[:, None], ql[:, 1].astype(np.float32)[:, None]
            sampled = cv2.remap(disp, xs, ys, cv2.INTER_LINEAR).ravel()
            assert np.isfinite(sampled).all(), name
            errors.append(np.abs(sampled - corner_disp))
        errors = np.concatenate(errors)
        # measured (downscale 2): median 0.23 px, 95th percentile 0.59 px, max 0.98 px
        assert np.median(errors) < 0.35
        assert errors.max() < 1.5

    def test_board_order_of_a_reversed_detection(self, result):
        left, right = result.image_points["05"]
        np.testing.assert_array_equal(same_board_order(left, right[::-1]), right)
        np.testing.assert_array_equal(same_board_order(left, right), right)

    def test_rig_round_trips_through_yaml(self, result, tmp_path):
        path = save_rig(result.rig, tmp_path / "rig.yaml")
        assert load_rig(path) == result.rig


def _copy(names: list[str], folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for name in names:
        for side in ("left", "right"):
            shutil.copy(DATA / f"{side}{name}.jpg", folder / f"{side}{name}.jpg")
    return folder


class TestPairsAndSkips:
    def test_skipped_pairs_are_reported(self, tmp_path):
        folder = _copy(["01", "03", "06", "09"], tmp_path / "pairs")
        blank = np.full((480, 640), 128, dtype=np.uint8)
        cv2.imwrite(str(folder / "left99.png"), blank)  # no board in either image
        cv2.imwrite(str(folder / "right99.png"), blank)
        shutil.copy(DATA / "left02.jpg", folder / "left02.jpg")  # no right02
        shutil.copy(DATA / "right04.jpg", folder / "right04.jpg")
        shutil.copy(DATA / "left05.jpg", folder / "left04.jpg")  # pair 04: board found in both
        (folder / "notes.txt").write_text("ignored")
        (folder / "left77.png").write_bytes(b"not an image")
        (folder / "right77.png").write_bytes(b"not an image")
        result = calibrate_stereo(folder, 9, 6, 25.0)
        assert result.used == ["01", "03", "04", "06", "09"]
        reasons = dict(result.skipped)
        assert set(reasons) == {"02", "77", "99"}
        assert "left02.jpg has no right image" in reasons["02"]
        assert "9x6 board not found in left99.png" in reasons["99"]
        assert "cannot decode" in reasons["77"]

    def test_too_few_pairs(self, tmp_path):
        folder = _copy(["01", "03"], tmp_path / "pairs")
        with pytest.raises(InputError, match="only 2 pair") as err:
            calibrate_stereo(folder, 9, 6, 25.0)
        assert err.value.path == str(folder) and err.value.field == "pairs"

    def test_wrong_board_finds_nothing(self, tmp_path):
        folder = _copy(["01", "03", "06"], tmp_path / "pairs")
        with pytest.raises(InputError, match="7x5 board not found"):
            calibrate_stereo(folder, 7, 5, 25.0)

    def test_no_pairs(self, tmp_path):
        with pytest.raises(InputError, match="no left"):
            calibrate_stereo(tmp_path, 9, 6, 25.0)
        with pytest.raises(InputError, match="not a folder"):
            calibrate_stereo(tmp_path / "missing", 9, 6, 25.0)

    @pytest.mark.parametrize(
        "args,name",
        [
            ((1, 6, 25.0), "board_cols"),
            ((9, 6.0, 25.0), "board_rows"),
            ((9, 6, 0.0), "square_mm"),
            ((9, 6, -1), "square_mm"),
        ],
    )
    def test_bad_arguments(self, args, name):
        with pytest.raises(ValueError, match=name):
            calibrate_stereo(DATA, *args)
