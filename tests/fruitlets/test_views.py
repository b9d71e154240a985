"""The right image as a second view for sizing: warping, the crop, matching and combining."""

import math
from functools import partial

import numpy as np
import pytest

from smallcrop_pipelines.capture.rig import StereoRig
from smallcrop_pipelines.fruitlets.classical import segment_fruitlets
from smallcrop_pipelines.fruitlets.detections import FruitletDetection, pack, unpack
from smallcrop_pipelines.fruitlets.sizing import NO_DISPARITY, OCCLUDED_OUTLINE, FruitSize, combine_views
from smallcrop_pipelines.fruitlets.tags import TagDetection
from smallcrop_pipelines.fruitlets.views import (
    RIGHT,
    crop_rig,
    match_views,
    right_view_disparity,
    segment_crop,
    segment_right,
    size_views,
)
from smallcrop_pipelines.resources.segmentation import ClassicalSegmenter
from tests.fruitlets.scenes import draw_sphere

RIG = StereoRig(  # the scenes' values are proportional to the light
    width=480,
    height=360,
    fx=600.0,
    fy=600.0,
    cx=240.0,
    cy=180.0,
    cx_right=240.0,
    baseline_m=0.06,
    encoding="linear",
)
Z_M = 0.25


def _d(z: float) -> float:
    return RIG.fx * RIG.baseline_m / z


def _view(eye: str, sphere_uv, radius_m: float, band, seed: int = 0):
    """A matte green sphere lit from the camera, a leaf band 3 cm in front of it and a tag, on a
    dark card 5 cm behind; ``eye="right"`` draws every object ``d`` px to the left, ``d`` its own
    disparity (what the right camera of the rig sees). Returns the image and, for the left eye,
    the disparity."""
    h, w = RIG.height, RIG.width
    ys, xs = np.mgrid[:h, :w].astype(np.float64)
    rng = np.random.default_rng(seed)
    shift = (lambda z: _d(z)) if eye == "right" else (lambda z: 0.0)
    image = np.full((h, w, 3), 35.0) + rng.normal(0, 2.0, (h, w, 3))
    depth = np.full((h, w), Z_M + 0.05)
    # the tag (only its corners and disparity are used)
    tx, ty, side = 250 - shift(Z_M), 150, 50
    tag_box = (xs >= tx - 8) & (xs < tx + side + 8) & (ys >= ty - 8) & (ys < ty + side + 8)
    image[tag_box] = 230
    image[(xs >= tx) & (xs < tx + side) & (ys >= ty) & (ys < ty + side)] = 10
    depth[tag_box] = Z_M
    corners = np.array([[tx, ty + side], [tx + side, ty + side], [tx + side, ty], [tx, ty]], dtype=float)
    tag = TagDetection(7, corners, corners.mean(axis=0), 0, 90.0)
    u, v = sphere_uv[0] - shift(Z_M - radius_m), sphere_uv[1]
    draw_sphere(image, depth, u, v, radius_m, Z_M, RIG.fx)
    z_band = Z_M - 0.03
    x0, x1 = band[0] - shift(z_band), band[1] - shift(z_band)
    leaf = (xs >= x0) & (xs < x1) & (ys >= v - 40) & (ys < v + 40)
    image[leaf] = np.array([40.0, 110.0, 30.0]) + rng.normal(0, 6.0, (int(leaf.sum()), 3))
    depth[leaf] = z_band
    disparity = (RIG.fx * RIG.baseline_m / depth).astype(np.float32)
    return np.clip(image, 0, 255).astype(np.uint8), disparity, tag


def _segment(image, disparity, rig, tag):
    return [f.detection for f in segment_fruitlets(image, disparity, rig, tag)]


def test_right_view_disparity_moves_each_surface_by_its_disparity_and_leaves_the_unseen_empty():
    disparity = np.full((40, 200), 20.0, dtype=np.float32)
    disparity[10:30, 100:120] = 40.0  # a near square in front of a plane
    warped = right_view_disparity(disparity, (0, 0, 200, 40))
    # the square lands 40 px left, the plane 20 px left
    assert np.all(warped[10:30, 61:79] == 40.0)
    assert np.all(warped[:10, :179] == 20.0)
    # right of the square the right camera sees plane the left one saw behind the square: unknown
    assert np.all(np.isnan(warped[12:28, 82:98]))
    # and nothing lands in the last 20 columns (the plane's pixels would come from beyond the image)
    assert np.all(np.isnan(warped[:, 181:]))
    # outside the region nothing is computed
    part = right_view_disparity(disparity, (50, 5, 150, 35))
    assert np.all(np.isnan(part[:5])) and np.all(np.isnan(part[:, :50]))
    np.testing.assert_array_equal(part[5:35, 50:150], warped[5:35, 50:150])


def test_a_fruit_hidden_by_a_leaf_in_the_left_image_is_sized_from_the_right_one():
    radius_m, uv = 0.006, (340.0, 170.0)
    r_px = radius_m * RIG.fx / Z_M
    band = (uv[0] - r_px - 6, uv[0] - 0.4 * r_px)  # hides the fruit's left third from the left camera
    left, disparity, tag = _view("left", uv, radius_m, band)
    right, _, _ = _view("right", uv, radius_m, band)
    segmenter = ClassicalSegmenter()  # as the fruitlet_masks asset calls it
    found = segmenter.segment(left, disparity, RIG, tag)
    assert len(found) == 1
    right_found, right_disp, region = segment_right(
        segmenter.segment_region, right, disparity, RIG, tag, found
    )
    assert (
        region is not None
        and (region[2] - region[0]) * (region[3] - region[1]) < 0.5 * RIG.width * RIG.height
    )
    assert len(right_found) == 1
    (size,) = size_views(found, right_found, disparity, right_disp, RIG)
    assert size.diameter_left_mm != size.diameter_left_mm  # NaN: the left outline is too hidden
    assert size.sized_from == "right" and size.outcome is None
    expected = 2 * radius_m * 1000 * (1 - radius_m / Z_M)  # silhouette at the nearest point's depth
    assert size.diameter_mm == pytest.approx(expected, rel=0.05)
    assert size.diameter_mm == size.diameter_right_mm
    # the row stays the left detection's: its centre is the left image's
    assert abs(size.u_px - uv[0]) < 3.0
    # without a right detection it stays unsized, with the left view's reason
    (alone,) = size_views(found, [], disparity, None, RIG)
    assert alone.sized_from is None and alone.outcome.startswith(OCCLUDED_OUTLINE)


def test_a_fruit_seen_whole_in_both_images_is_sized_from_both():
    radius_m, uv = 0.006, (340.0, 170.0)
    band = (100.0, 110.0)  # the leaf far from the fruit
    left, disparity, tag = _view("left", uv, radius_m, band)
    right, _, _ = _view("right", uv, radius_m, band)
    found = _segment(left, disparity, RIG, tag)
    assert found[0].in_cluster  # (the leaf's end is a weak blob of no cluster: never sized twice)
    right_found, right_disp, _ = segment_right(
        partial(segment_crop, _segment), right, disparity, RIG, tag, found
    )
    sizes = size_views(found, right_found, disparity, right_disp, RIG)
    assert [s.sized_from for s in sizes[1:]] == [None] * (len(found) - 1)
    size = sizes[0]
    assert size.sized_from == "both"
    assert size.diameter_mm == pytest.approx(0.5 * (size.diameter_left_mm + size.diameter_right_mm))
    assert abs(size.diameter_left_mm - size.diameter_right_mm) < 0.15


def test_segment_right_hands_the_segmenter_a_crop_with_its_rig_and_tag_and_shifts_back():
    disparity = np.full((360, 480), 100.0, dtype=np.float32)
    mask = np.zeros((360, 480), dtype=bool)
    mask[150:170, 300:320] = True
    left = [FruitletDetection.from_full_mask(mask, 0.9, True)]
    corners = np.array([[250, 200], [300, 200], [300, 150], [250, 150]], dtype=float)
    tag = TagDetection(3, corners, corners.mean(axis=0), 0, 80.0)
    seen = {}

    def fake(image, disp, rig, t):
        seen.update(shape=image.shape, disp=disp.shape, rig=rig, tag=t)
        sub = np.zeros(disp.shape, dtype=bool)
        sub[5:9, 5:9] = True
        return [FruitletDetection.from_full_mask(sub, 0.5, False)]

    right = np.zeros((360, 480, 3), dtype=np.uint8)
    found, warped, region = segment_right(partial(segment_crop, fake), right, disparity, RIG, tag, left)
    x0, y0, x1, y1 = region
    assert seen["shape"][:2] == seen["disp"] == (y1 - y0, x1 - x0)
    assert seen["rig"] == crop_rig(RIG, region) and seen["rig"].doffs_px == RIG.doffs_px
    # the tag moved 100 px left into the right image, then into the crop
    np.testing.assert_allclose(seen["tag"].corners_px, corners - [100 + x0, y0])
    # the fruit (x 300..320) lands at 200..220; the region holds it with a margin, and the tag
    assert x0 < 200 and x1 > 220 and x0 <= 150 - 25
    assert found[0].origin == (x0 + 5, y0 + 5)
    assert np.all(warped[y0:y1, x0:x1][np.isfinite(warped[y0:y1, x0:x1])] == 100.0)
    # no in-cluster detection: no region, nothing segmented
    other = [FruitletDetection.from_full_mask(mask, 0.9, False)]
    seen.clear()
    assert segment_right(partial(segment_crop, fake), right, disparity, RIG, tag, other)[0] == [] and not seen


def test_views_are_matched_one_to_one_within_a_third_of_the_radius():
    left = np.array([[300.0, 100.0, 50.0], [330.0, 100.0, 50.0], [100.0, 50.0, np.nan]])
    radius = np.array([12.0, 12.0, 12.0])
    right = np.array([[281.0, 100.0], [251.0, 101.0], [50.0, 50.0]])
    np.testing.assert_array_equal(match_views(left, radius, right), [1, 0, -1])  # lands at u - d
    # a right detection further off than the gate is no twin
    np.testing.assert_array_equal(match_views(left[:1], radius[:1], np.array([[256.0, 100.0]])), [-1])
    assert match_views(left, radius, np.zeros((0, 2))).tolist() == [-1, -1, -1]


def _size(diameter_mm, d=100.0, outcome=None):
    return FruitSize(10.0, 20.0, 30.0, 29.0, 0.0, d, diameter_mm, 40, outcome, 0.9, diameter_mm * 10)


def test_combining_views_takes_the_mean_of_those_that_gave_a_size():
    both = combine_views(_size(6.0), _size(6.4))
    assert both.diameter_mm == pytest.approx(6.2) and both.diameter_px == pytest.approx(62.0)
    assert (both.sized_from, both.diameter_left_mm, both.diameter_right_mm) == ("both", 6.0, 6.4)
    left = combine_views(_size(6.0), None)
    assert (left.sized_from, left.diameter_mm) == ("left", 6.0) and math.isnan(left.diameter_right_mm)
    hidden = _size(math.nan, d=math.nan, outcome=NO_DISPARITY)
    right = combine_views(hidden, _size(7.0, d=90.0))
    assert (right.sized_from, right.diameter_mm, right.outcome, right.disparity_px) == (
        "right",
        7.0,
        None,
        90.0,
    )
    none = combine_views(hidden, _size(math.nan, outcome="x"))
    assert none.sized_from is None and none.outcome == NO_DISPARITY and math.isnan(none.diameter_mm)


def test_two_lists_of_detections_pack_side_by_side():
    a = FruitletDetection(np.ones((3, 4), bool), (5, 6), 0.7, True)
    b = FruitletDetection(np.ones((2, 2), bool), (1, 2), 0.4, False, fit_points=np.zeros((6, 2)))
    arrays = {**pack([a]), **pack([b, a], prefix=RIGHT)}
    assert [d.origin for d in unpack(arrays)] == [(5, 6)]
    assert [d.origin for d in unpack(arrays, prefix=RIGHT)] == [(1, 2), (5, 6)]
    assert unpack(pack([a]), prefix=RIGHT) == []
