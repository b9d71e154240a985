"""PFM and Middlebury calib readers, and depth on Middlebury 2014 Motorcycle (quarter size) GT."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from smallcrop_pipelines.errors import InputError
from smallcrop_pipelines.stereo.datasets import read_middlebury_calib, read_pfm, write_pfm
from smallcrop_pipelines.stereo.reproject import depth_from_disparity, points_from_disparity

MB = Path(__file__).resolve().parents[1] / "data" / "middlebury2014_motorcycle_Q"


class TestPfm:
    def test_round_trip(self, tmp_path):
        arr = np.arange(12, dtype=np.float32).reshape(3, 4)
        arr[0, 1] = np.inf
        back = read_pfm(write_pfm(tmp_path / "a.pfm", arr))
        assert back.dtype == np.float32 and back.shape == (3, 4)
        np.testing.assert_array_equal(back, arr)
        colour = np.random.default_rng(0).random((2, 5, 3)).astype(np.float32)
        np.testing.assert_array_equal(read_pfm(write_pfm(tmp_path / "c.pfm", colour)), colour)

    def test_bottom_to_top_and_big_endian(self, tmp_path):
        # hand-made big-endian file: rows stored bottom first
        rows = np.array([[1.0, 2.0], [3.0, 4.0]], dtype=">f4")  # stored: bottom row [1, 2]
        (tmp_path / "b.pfm").write_bytes(b"Pf\n2 2\n1.0\n" + rows.tobytes())
        np.testing.assert_array_equal(read_pfm(tmp_path / "b.pfm"), [[3.0, 4.0], [1.0, 2.0]])

    def test_bad_files(self, tmp_path):
        (tmp_path / "x.pfm").write_bytes(b"P6\n2 2\n255\n" + bytes(12))
        with pytest.raises(InputError, match="x.pfm: header"):
            read_pfm(tmp_path / "x.pfm")
        (tmp_path / "short.pfm").write_bytes(b"Pf\n4 4\n-1.0\n" + bytes(8))
        with pytest.raises(InputError, match="short.pfm: data"):
            read_pfm(tmp_path / "short.pfm")
        with pytest.raises(InputError, match="not found"):
            read_pfm(tmp_path / "missing.pfm")


class TestMiddleburyCalib:
    def test_rig(self):
        rig = read_middlebury_calib(MB / "calib.txt")
        assert (rig.width, rig.height) == (741, 497)
        assert rig.fx == rig.fy == 999.421
        assert (rig.cx, rig.cy) == (294.182, 252.932)
        assert rig.doffs_px == pytest.approx(32.778)  # = cx1 - cx0 = 326.96 - 294.182
        assert rig.baseline_m == pytest.approx(0.193001)

    def test_bad_calib(self, tmp_path):
        text = (MB / "calib.txt").read_text().replace("doffs=32.778", "doffs=30")
        (tmp_path / "calib.txt").write_text(text)
        with pytest.raises(InputError, match="calib.txt: doffs"):
            read_middlebury_calib(tmp_path / "calib.txt")
        (tmp_path / "calib.txt").write_text("cam0=[1 0 0; 0 1 0; 0 0 1]\n")
        with pytest.raises(InputError, match="cam1: missing"):
            read_middlebury_calib(tmp_path / "calib.txt")


@pytest.fixture(scope="module")
def gt() -> np.ndarray:
    return read_pfm(MB / "disp0GT.pfm")


class TestMiddleburyGroundTruth:
    def test_orientation(self, gt):
        # unknown GT (inf) is exactly where mask0nocc.png is 0: checks the bottom-to-top flip
        mask = cv2.imread(str(MB / "mask0nocc.png"), cv2.IMREAD_GRAYSCALE)
        assert gt.shape == mask.shape == (497, 741)
        assert np.isinf(gt).any()
        np.testing.assert_array_equal(np.isinf(gt), mask == 0)

    def test_depth_formula(self, gt):
        rig = read_middlebury_calib(MB / "calib.txt")
        disp = np.where(np.isfinite(gt), gt, np.nan).astype(np.float32)
        depth = depth_from_disparity(disp, rig)
        finite = np.isfinite(disp)
        np.testing.assert_array_equal(np.isfinite(depth), finite)
        # Middlebury: Z [mm] = baseline [mm] * f / (d + doffs)
        expected_m = 193.001 * 999.421 / (disp[finite].astype(np.float64) + 32.778) / 1000
        np.testing.assert_allclose(depth[finite], expected_m, rtol=1e-6)
        # README: the GT's depths are 2.0-4.6 m
        assert 1.9 < depth[finite].min() and depth[finite].max() < 4.7

    def test_one_pixel_by_hand(self, gt):
        # row 250, column 400: d = 52.245483 px; Z = 192889.252421 / (52.245483 + 32.778)
        # = 2268.66 mm; X = (400 - 294.182) * 2.26866 / 999.421 = 0.240204 m,
        # Y = (250 - 252.932) * 2.26866 / 999.421 = -0.0066556 m
        assert gt[250, 400] == pytest.approx(52.245483, abs=1e-5)
        rig = read_middlebury_calib(MB / "calib.txt")
        disp = np.where(np.isfinite(gt), gt, np.nan).astype(np.float32)
        assert depth_from_disparity(disp, rig)[250, 400] == pytest.approx(2.26866, abs=1e-5)
        xyz = points_from_disparity(disp, rig)[250, 400]
        np.testing.assert_allclose(xyz, [0.240204, -0.0066556, 2.26866], rtol=2e-5)
