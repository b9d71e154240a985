"""Real AprilTag photos (Duckietown dt-apriltags test images, BSD-2-Clause; see the README there).

``test_info.yaml`` gives each set's intrinsics and tag size; the expected ids are those listed in
the folder's README (the yaml has none). This pins the detector the pipelines use, and its
tag36h11 orientation convention, on real, rectified camera images.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from smallcrop_pipelines.sim.apriltag import make_detector

DATA = Path(__file__).resolve().parents[1] / "data" / "apriltag_duckietown_dt"
INFO = yaml.safe_load((DATA / "test_info.yaml").read_text())
EXPECTED_IDS = {  # from the README of the data folder
    "test_image.png": {60, 82, 318, 328, 387},
    "rotation": {76},
    "multiple": {22, 24, 58, 85, 144, 198},
}


@pytest.fixture(scope="module")
def detector():
    # full resolution: the default quad_decimate=2 misses the small, distant tags of these photos
    return make_detector(quad_decimate=1.0)


def _detect(detector, name: str, info: dict):
    img = cv2.imread(str(DATA / name), cv2.IMREAD_GRAYSCALE)
    assert img is not None and img.shape == (info["height"], info["width"])
    K = np.asarray(info["K"]).reshape(3, 3)
    return detector.detect(
        img,
        estimate_tag_pose=True,
        camera_params=(K[0, 0], K[1, 1], K[0, 2], K[1, 2]),
        tag_size=info["tag_size"],
    )


def _present(files):
    return [f for f in files if (DATA / f).is_file()]


def test_licence_kept():
    assert "BSD-2-Clause" in (DATA / "README.md").read_text()


def test_sample_image(detector):
    info = INFO["sample_test"]
    found = {d.tag_id for d in _detect(detector, info["file"], info)}
    assert found == EXPECTED_IDS["test_image.png"]


@pytest.mark.parametrize("name", _present(INFO["multiple_tags_test"]["files"]))
def test_multiple_tags(detector, name):
    found = {d.tag_id for d in _detect(detector, name, INFO["multiple_tags_test"])}
    assert len(found) >= 4 and found <= EXPECTED_IDS["multiple"]


@pytest.mark.parametrize("name", _present(INFO["rotation_test"]["files"]))
def test_rotation_images(detector, name):
    (det,) = _detect(detector, name, INFO["rotation_test"])
    assert det.tag_id in EXPECTED_IDS["rotation"]
    nominal = abs(float(name.removeprefix("test_image_rotation_").removesuffix(".png")))
    # the tag frame's yaw about the optical axis direction (README: |yaw| 0.9 / 25–28 / 54–57°)
    R = det.pose_R
    yaw = abs(np.rad2deg(np.arctan2(R[0, 2], R[2, 2])))
    assert yaw == pytest.approx(nominal, abs=6.0)
    assert 0.15 < float(det.pose_t[2, 0]) < 0.3


def test_some_files_present():
    assert len(_present(INFO["rotation_test"]["files"])) == 5
    assert len(_present(INFO["multiple_tags_test"]["files"])) == 5
