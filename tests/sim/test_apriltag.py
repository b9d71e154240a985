"""tag36h11 patterns: orientation verified against pupil_apriltags, not against OpenCV's bitmap."""

from __future__ import annotations

import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

from smallcrop_pipelines.sim import apriltag

FX, W, H = 800.0, 640, 480
CX, CY = (W - 1) / 2, (H - 1) / 2


def _fronto_parallel(cells: np.ndarray, size_m: float = 0.08, z_m: float = 0.5) -> np.ndarray:
    """Image of a tag whose frame equals the camera's, at depth z_m (exact cell sampling)."""
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    x, y = (u - CX) / FX * z_m, (v - CY) / FX * z_m
    cell = size_m / apriltag.BORDER_CELLS
    c = np.floor(x / cell + apriltag.TOTAL_CELLS / 2).astype(int)
    r = np.floor(y / cell + apriltag.TOTAL_CELLS / 2).astype(int)
    inside = (c >= 0) & (c < 10) & (r >= 0) & (r < 10)
    img = np.full((H, W), 128, np.uint8)
    img[inside] = np.where(cells[r[inside], c[inside]], 230, 20)
    return img


@pytest.fixture(scope="module")
def detector():
    return apriltag.make_detector()


class TestCells:
    def test_layout(self):
        cells = apriltag.tag_cells(0)
        assert cells.shape == (10, 10) and cells.dtype == bool
        ring = np.ones((10, 10), bool)
        ring[1:-1, 1:-1] = False
        assert cells[ring].all()  # white margin
        border = np.zeros((10, 10), bool)
        border[1:-1, 1:-1] = True
        border[2:-2, 2:-2] = False
        assert not cells[border].any()  # black border
        with pytest.raises(ValueError):
            cells[0, 0] = False  # read-only (cached)

    def test_ids_differ(self):
        codes = {apriltag.tag_cells(i)[2:8, 2:8].tobytes() for i in range(0, 587, 7)}
        assert len(codes) == len(range(0, 587, 7))

    def test_bad_input(self):
        for bad in (-1, 587, 1.5, True):
            with pytest.raises(ValueError, match="tag_id"):
                apriltag.tag_cells(bad)
        with pytest.raises(ValueError, match="family"):
            apriltag.tag_cells(0, family="tag16h5")

    @pytest.mark.parametrize("tag_id", [0, 1, 42, 300, 586])
    def test_orientation_matches_the_detector(self, detector, tag_id):
        """A tag drawn with the camera's axes must be detected with its id and pose_R = I.

        OpenCV's own bitmap of the same id (rotated 180°) is detected with pose_R = Rz(180°),
        which is what the 180° correction in tag_cells undoes.
        """
        cells = apriltag.tag_cells(tag_id)
        (det,) = detector.detect(
            _fronto_parallel(cells), estimate_tag_pose=True, camera_params=(FX, FX, CX, CY), tag_size=0.08
        )
        assert det.tag_id == tag_id
        np.testing.assert_allclose(det.pose_R, np.eye(3), atol=0.02)
        np.testing.assert_allclose(det.pose_t.ravel(), [0, 0, 0.5], atol=0.002)
        (raw,) = detector.detect(
            _fronto_parallel(np.rot90(cells, 2)),
            estimate_tag_pose=True,
            camera_params=(FX, FX, CX, CY),
            tag_size=0.08,
        )
        np.testing.assert_allclose(raw.pose_R, np.diag([-1.0, -1.0, 1.0]), atol=0.02)

    def test_opencv_bitmap_is_the_rotated_pattern(self):
        img = cv2.aruco.generateImageMarker(
            cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11), 5, 80, borderBits=1
        )
        opencv_cells = img.reshape(8, 10, 8, 10).mean(axis=(1, 3)) > 127
        np.testing.assert_array_equal(np.rot90(opencv_cells, 2), apriltag.tag_cells(5)[1:-1, 1:-1])

    def test_corner_order_matches_the_detector(self, detector):
        (det,) = detector.detect(_fronto_parallel(apriltag.tag_cells(9)), estimate_tag_pose=False)
        corners = apriltag.border_corners_tag_m(0.08)
        uv = corners[:, :2] / 0.5 * FX + [CX, CY]
        # the AprilTag library puts pixel centres at +0.5 (OpenCV: at integers)
        np.testing.assert_allclose(det.corners - 0.5, uv, atol=0.5)


class TestLookup:
    def test_lookup_matches_cells(self):
        size = 0.04
        cell = size / 8
        cells = apriltag.tag_cells(17)
        r, c = np.meshgrid(np.arange(10), np.arange(10), indexing="ij")
        centres = np.stack([(c.ravel() - 5 + 0.5) * cell, (r.ravel() - 5 + 0.5) * cell], axis=1)
        white, inside = apriltag.lookup_white(centres, 17, size)
        assert inside.all()
        np.testing.assert_array_equal(white, cells.ravel())

    def test_outside_is_white(self):
        white, inside = apriltag.lookup_white(np.array([[0.1, 0.0, 0.0], [0.0, -0.026, 0.0]]), 3, 0.04)
        assert not inside.any() and white.all()

    def test_quad_faces_minus_z(self):
        v, f = apriltag.quad_tag_m(0.03)
        n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        assert np.all(n[:, 2] < 0) and np.allclose(n[:, :2], 0)
        assert np.isclose(np.ptp(v[:, 0]), 0.03 * 10 / 8)


def test_detector_teardown_does_not_crash():
    """pupil_apriltags 1.0.4 frees the tag families before the detector (use after free in
    ``__del__``: a rare segfault). glibc's MALLOC_PERTURB_ scribbles over freed memory, which
    makes that bug crash at once; make_detector's detector must survive it."""
    code = (
        "import gc, numpy as np\n"
        "from smallcrop_pipelines.sim.apriltag import make_detector, tag_image\n"
        "img = np.pad(tag_image(3, 8), 20, constant_values=255)\n"
        "for i in range(5):\n"
        "    d = make_detector(quad_decimate=1.0 if i % 2 else 2.0)\n"
        "    assert [t.tag_id for t in d.detect(img)] == [3]\n"
        "    del d\n"
        "    gc.collect()\n"
        "print('ok')\n"
    )
    env = {**os.environ, "MALLOC_PERTURB_": "165"}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, env=env)
    assert done.returncode == 0 and done.stdout.strip() == "ok", done.stderr[-2000:]
