import numpy as np
import pytest

from smallcrop_pipelines.capture.rig import StereoRig
from smallcrop_pipelines.errors import InputError
from smallcrop_pipelines.fruitlets.tags import (
    TagDetection,
    cluster_tag,
    detect_tags,
    tag_mask,
    tag_pose_from_stereo,
)
from smallcrop_pipelines.sim.apriltag import tag_image

RIG = StereoRig(
    width=320, height=240, fx=400.0, fy=400.0, cx=160.0, cy=120.0, cx_right=160.0, baseline_m=0.06
)


def _canvas(*tags):
    img = np.full((240, 320), 90, dtype=np.uint8)
    for tag_id, x0, y0 in tags:
        t = tag_image(tag_id, px_per_cell=8)  # 10 cells incl. the white margin
        img[y0 : y0 + t.shape[0], x0 : x0 + t.shape[1]] = t
    return img


def test_detects_the_id_and_the_corners_in_this_projects_pixel_convention():
    tags = detect_tags(_canvas((42, 100, 60)))
    assert [t.tag_id for t in tags] == [42]
    # black border square: cells 1..9 of the 10-cell tag at 8 px/cell; pixel centres at integers,
    # so its outer edges lie at 100 + 8 - 0.5 and 100 + 72 - 0.5
    xs, ys = tags[0].corners_px[:, 0], tags[0].corners_px[:, 1]
    assert abs(xs.min() - 107.5) < 1.0 and abs(xs.max() - 171.5) < 1.0
    assert abs(ys.min() - 67.5) < 1.0 and abs(ys.max() - 131.5) < 1.0
    assert abs(tags[0].side_px - 64) < 1.5


def test_no_tag_and_two_ids_are_reported_not_guessed():
    with pytest.raises(InputError, match="no tag36h11") as err:
        cluster_tag(detect_tags(_canvas()), "day/c1/left.png")
    assert err.value.path == "day/c1/left.png" and err.value.field == "tag"
    with pytest.raises(InputError, match="ambiguous"):
        cluster_tag(detect_tags(_canvas((3, 10, 10), (5, 200, 120))), "x.png")


def _tilted_tag(rig=RIG, degrees=20.0, depth=0.3, half=0.02):
    """A tag plane through (0, 0, depth) with its normal tilted about y, its detection (corners
    from its geometry), its corners in the camera, its normal and its exact disparity map."""
    a = np.deg2rad(degrees)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    t = np.array([0.0, 0.0, depth])
    local = np.array([[-half, half, 0], [half, half, 0], [half, -half, 0], [-half, -half, 0]])
    corners_cam = local @ R.T + t
    px = np.column_stack(
        [
            corners_cam[:, 0] / corners_cam[:, 2] * rig.fx + rig.cx,
            corners_cam[:, 1] / corners_cam[:, 2] * rig.fy + rig.cy,
        ]
    )
    tag = TagDetection(1, px, px.mean(axis=0), 0, 80.0)
    ys, xs = np.mgrid[: rig.height, : rig.width].astype(np.float64)
    rays = np.stack([(xs - rig.cx) / rig.fx, (ys - rig.cy) / rig.fy, np.ones_like(xs)], axis=-1)
    n = R[:, 2]
    z = (n @ t) / (rays @ n)
    disparity = (rig.fx * rig.baseline_m / z).astype(np.float32)
    return tag, corners_cam, n, disparity


def test_tag_pose_ignores_an_outlier_blob_inside_the_quad():
    """A leaf in front of a third of the tag (much nearer than the plane) must not tilt the pose."""
    tag, corners_cam, n, disparity = _tilted_tag()
    c = tag.corners_px
    x0, x1 = int(c[:, 0].min()), int(c[:, 0].max())
    y0, y1 = int(c[:, 1].min()), int(c[:, 1].max())
    blob = disparity.copy()
    yy, xx = np.mgrid[: RIG.height, : RIG.width]
    leaf = (xx - (x0 + 0.3 * (x1 - x0))) ** 2 + (yy - (y0 + 0.35 * (y1 - y0))) ** 2 < (0.3 * (x1 - x0)) ** 2
    blob[leaf] = blob[leaf] * 1.15 + 0.05 * (xx[leaf] - x0)  # a nearer, differently tilted surface
    inside = tag_mask(tag, blob.shape, margin=-0.05)
    assert 0.2 < (leaf & inside).sum() / inside.sum() < 0.45
    T = tag_pose_from_stereo(tag, blob, RIG)
    assert T is not None
    assert np.degrees(np.arccos(min(1.0, abs(T[:3, 2] @ n)))) < 0.5
    assert np.allclose(T[:3, 3], corners_cam.mean(axis=0), atol=5e-4)
    # the same tag with noisy disparities and a few wild ones: still the plane
    rng = np.random.default_rng(3)
    noisy = (disparity + rng.normal(0, 0.2, disparity.shape)).astype(np.float32)
    wild = rng.random(disparity.shape) < 0.05
    noisy[wild] += rng.normal(0, 15, wild.sum()).astype(np.float32)
    T = tag_pose_from_stereo(tag, noisy, RIG)
    assert T is not None and np.degrees(np.arccos(min(1.0, abs(T[:3, 2] @ n)))) < 2.0


def test_tag_pose_reads_only_the_quad_and_is_fast_on_a_full_size_capture():
    import time

    rig = StereoRig(1440, 1080, 1700.0, 1700.0, 720.0, 540.0, 720.0, 0.06)
    tag, corners_cam, n, disparity = _tilted_tag(rig)
    T = tag_pose_from_stereo(tag, disparity, rig)
    assert T is not None and np.allclose(T[:3, 3], corners_cam.mean(axis=0), atol=1e-4)
    # pixels outside the quad do not matter
    outside = ~tag_mask(tag, disparity.shape, margin=0.0)
    scrambled = disparity.copy()
    scrambled[outside] = np.nan
    np.testing.assert_allclose(tag_pose_from_stereo(tag, scrambled, rig), T, atol=1e-12)
    best = float("inf")
    for _ in range(5):
        start = time.perf_counter()
        tag_pose_from_stereo(tag, disparity, rig)
        best = min(best, time.perf_counter() - start)
    assert best < 0.02  # ~4 ms on the shared 2-core machine (a 220 px tag); the full-image fit took ~60 ms


def test_tag_pose_from_stereo_recovers_a_tilted_plane():
    # tag plane through (0, 0, 0.3) with normal tilted 20 degrees about y; corners from its geometry
    a = np.deg2rad(20)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    t = np.array([0.0, 0.0, 0.3])
    half = 0.02
    local = np.array([[-half, half, 0], [half, half, 0], [half, -half, 0], [-half, -half, 0]])
    corners_cam = local @ R.T + t
    px = np.column_stack(
        [
            corners_cam[:, 0] / corners_cam[:, 2] * RIG.fx + RIG.cx,
            corners_cam[:, 1] / corners_cam[:, 2] * RIG.fy + RIG.cy,
        ]
    )
    tag = TagDetection(1, px, px.mean(axis=0), 0, 80.0)
    # disparity of the plane n.X = n.t at every pixel
    ys, xs = np.mgrid[:240, :320].astype(np.float64)
    rays = np.stack([(xs - RIG.cx) / RIG.fx, (ys - RIG.cy) / RIG.fy, np.ones_like(xs)], axis=-1)
    n = R[:, 2]
    z = (n @ t) / (rays @ n)
    disparity = (RIG.fx * RIG.baseline_m / z).astype(np.float32)
    T = tag_pose_from_stereo(tag, disparity, RIG)
    assert T is not None
    assert np.allclose(T[:3, 3], corners_cam.mean(axis=0), atol=1e-4)
    assert abs(abs(T[:3, 2] @ n) - 1) < 1e-6 and T[2, 2] > 0  # z along the normal, away from the camera
    assert tag_mask(tag, (240, 320)).sum() > 0
    # no disparity on the tag: no pose
    assert tag_pose_from_stereo(tag, np.full_like(disparity, np.nan), RIG) is None


def test_real_photos_keep_every_tag_through_the_confidence_filter():
    """Real tag photos (tests/data/apriltag_duckietown_dt, BSD-2-Clause): the pipeline's filter
    (hamming, decision margin) keeps every tag; one tag gives the cluster id, several are ambiguous."""
    import cv2
    import yaml

    from tests.sim.test_real_apriltags import DATA, EXPECTED_IDS

    info = yaml.safe_load((DATA / "test_info.yaml").read_text())
    grey = cv2.imread(str(DATA / info["sample_test"]["file"]), cv2.IMREAD_GRAYSCALE)
    found = detect_tags(grey)
    assert {t.tag_id for t in found} == EXPECTED_IDS["test_image.png"]
    with pytest.raises(InputError, match="ambiguous"):
        cluster_tag(found, "test_image.png")
    for name in [f for f in info["rotation_test"]["files"] if (DATA / f).is_file()]:
        one = detect_tags(cv2.imread(str(DATA / name), cv2.IMREAD_GRAYSCALE))
        assert cluster_tag(one, name).tag_id == 76
