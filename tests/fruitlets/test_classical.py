"""The classical segmenter on analytic scenes: lit spheres beside a tag, with and without an occluder."""

import numpy as np
import pytest

from smallcrop_pipelines.capture.rig import StereoRig
from smallcrop_pipelines.fruitlets.classical import segment_fruitlets
from smallcrop_pipelines.fruitlets.sizing import size_detection
from smallcrop_pipelines.fruitlets.tags import TagDetection

RIG = StereoRig(
    width=480, height=360, fx=600.0, fy=600.0, cx=240.0, cy=180.0, cx_right=240.0, baseline_m=0.06
)
Z_M = 0.25


def _scene(spheres, occluder=None, seed=0):
    """Matte green spheres (centre px, radius m) lit from the camera on a dark grey card 5 cm behind,
    a tag to the left; returns image, disparity, tag."""
    h, w = RIG.height, RIG.width
    ys, xs = np.mgrid[:h, :w].astype(np.float64)
    rng = np.random.default_rng(seed)
    image = np.full((h, w, 3), 35.0) + rng.normal(0, 2.0, (h, w, 3))
    depth = np.full((h, w), Z_M + 0.05)
    for (u, v), radius_m in spheres:
        r_px = radius_m * RIG.fx / Z_M
        rho2 = ((xs - u) ** 2 + (ys - v) ** 2) / r_px**2
        inside = rho2 < 1
        shade = np.sqrt(np.clip(1 - rho2, 0, 1))
        image[inside] = (np.array([120.0, 190.0, 80.0]) * shade[inside, None]) + 15
        depth[inside] = Z_M - radius_m * shade[inside]
    if occluder is not None:
        x0, x1 = occluder
        band = (xs >= x0) & (xs < x1)
        image[band] = np.array([40.0, 110.0, 30.0]) + rng.normal(0, 6.0, (int(band.sum()), 3))
        depth[band] = Z_M - 0.03
    # the tag: a dark square with a white margin (only its corners and disparity are used here)
    tx, ty, side = 40, 140, 60
    image[ty - 8 : ty + side + 8, tx - 8 : tx + side + 8] = 230
    image[ty : ty + side, tx : tx + side] = 10
    corners = np.array([[tx, ty + side], [tx + side, ty + side], [tx + side, ty], [tx, ty]], dtype=float)
    tag = TagDetection(7, corners, corners.mean(axis=0), 0, 90.0)
    depth[ty - 8 : ty + side + 8, tx - 8 : tx + side + 8] = Z_M
    disparity = (RIG.fx * RIG.baseline_m / depth).astype(np.float32)
    return np.clip(image, 0, 255).astype(np.uint8), disparity, tag


@pytest.mark.parametrize("diameter_mm", [6.0, 12.0])
def test_a_lit_sphere_is_found_once_and_sized_from_its_outline(diameter_mm):
    image, disparity, tag = _scene([((300, 170), diameter_mm / 2000)])
    fruits = segment_fruitlets(image, disparity, RIG, tag)
    assert len(fruits) == 1
    det = fruits[0].detection
    assert det.in_cluster and 0 < det.score <= 1
    s = size_detection(det, disparity, RIG)
    # the sphere's silhouette seen from Z - r; the rule uses the nearest point's depth: ~r/Z low
    expected = diameter_mm * (1 - diameter_mm / 2000 / Z_M)
    assert s.diameter_mm == pytest.approx(expected, rel=0.04)
    assert abs(s.u_px - 300) < 1.0 and abs(s.v_px - 170) < 1.0


def test_an_occluder_in_front_is_left_out_of_the_fit():
    r_px = 0.006 * RIG.fx / Z_M  # a 12 mm fruit, 28.8 px radius
    image, disparity, tag = _scene([((300, 170), 0.006)], occluder=(300 + 0.45 * r_px, 480))
    fruits = segment_fruitlets(image, disparity, RIG, tag)
    assert len(fruits) >= 1
    fruit = min(fruits, key=lambda f: np.hypot(*(f.centre_px - [300, 170])))
    assert fruit.occluded.mean() > 0.15  # the rays into the occluder are marked
    s = size_detection(fruit.detection, disparity, RIG)
    # fitted on the free part of the outline, the size is that of the whole fruit
    assert s.diameter_mm == pytest.approx(12.0 * (1 - 0.006 / Z_M), rel=0.06)
    # while the visible mask stops at the occluder
    assert fruit.detection.box_xyxy[2] < 300 + 0.6 * r_px


def test_an_empty_scene_gives_no_fruit():
    image, disparity, tag = _scene([])
    assert segment_fruitlets(image, disparity, RIG, tag) == []
