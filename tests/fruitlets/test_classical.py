"""The classical segmenter on analytic scenes: lit spheres beside a tag, with and without an occluder."""

import numpy as np
import pytest

from smallcrop_pipelines.capture.rig import StereoRig
from smallcrop_pipelines.fruitlets.classical import ClassicalParams, segment_fruitlets
from smallcrop_pipelines.fruitlets.sizing import OCCLUDED_OUTLINE, size_detection
from smallcrop_pipelines.fruitlets.tags import TagDetection
from tests.fruitlets.scenes import draw_sphere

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
        draw_sphere(image, depth, u, v, radius_m, Z_M, RIG.fx)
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
    assert fruit.detection.outline_seen == pytest.approx(1 - fruit.occluded.mean())
    s = size_detection(fruit.detection, disparity, RIG, min_outline_seen=0.0)
    # fitted on the free part of the outline, the size is that of the whole fruit
    assert s.diameter_mm == pytest.approx(12.0 * (1 - 0.006 / Z_M), rel=0.06)
    # but by default an outline this hidden is not sized (sizing.MIN_OUTLINE_SEEN)
    default = size_detection(fruit.detection, disparity, RIG)
    assert np.isnan(default.diameter_mm) and default.outcome.startswith(OCCLUDED_OUTLINE)
    # while the visible mask stops at the occluder
    assert fruit.detection.box_xyxy[2] < 300 + 0.6 * r_px


def test_an_empty_scene_gives_no_fruit():
    image, disparity, tag = _scene([])
    assert segment_fruitlets(image, disparity, RIG, tag) == []


def test_a_flat_textured_disc_without_a_depth_bump_is_rejected():
    """A round patch with the fruit's colour and outline but lying flat (a leaf-texture blob) has
    no disparity bump; the same patch shaped as a sphere in depth is a fruit. (Fragments much
    smaller than the disc may remain: their expected bump is within the disparity noise.)"""
    diameter_m = 0.016  # a 16 mm disc: a sphere this size stands out 4 px of disparity at 0.25 m
    image, disparity, tag = _scene([((300, 170), diameter_m / 2)])
    fruits = segment_fruitlets(image, disparity, RIG, tag)
    assert len(fruits) == 1 and fruits[0].bump_px > 0.5 * fruits[0].bump_expected_px
    # flatten the disc's depth onto the plane of its rim
    ys, xs = np.mgrid[: RIG.height, : RIG.width]
    r_px = diameter_m / 2 * RIG.fx / Z_M
    disc = (xs - 300) ** 2 + (ys - 170) ** 2 < r_px**2
    flat = disparity.copy()
    flat[disc] = RIG.fx * RIG.baseline_m / Z_M
    found = segment_fruitlets(image, flat, RIG, tag)
    assert all(min(f.ellipse[1]) < r_px for f in found)  # nothing of the disc's size (2 r_px)


#: This module's rig images its fruit at 2.4 px/mm, which the segmenter upsamples ×2 (step 0 of
#: its docstring); these settings segment at the capture's own scale instead.
OWN_SCALE = ClassicalParams(min_px_per_mm=0.0)


@pytest.mark.parametrize("params", [OWN_SCALE, None], ids=["own scale", "upsampled"])
def test_a_fruit_crossed_by_a_stem_is_found_and_sized(params):
    """A thin stem in front of the fruit (nearer, darker green) hides a band of its outline; the
    rays into the stem are occluded and the fit on the rest gives the fruit's size."""
    image, disparity, tag = _scene([((300, 170), 0.006)])
    ys, xs = np.mgrid[: RIG.height, : RIG.width]
    stem = np.abs((xs - 300) + 0.5 * (ys - 170) - 8) < 2.5  # a 5 px wide slanted stem
    image[stem] = (60, 120, 40)
    disparity[stem] = RIG.fx * RIG.baseline_m / (Z_M - 0.02)
    fruits = segment_fruitlets(image, disparity, RIG, tag, params)
    fruit = min(fruits, key=lambda f: np.hypot(*(f.centre_px - [300, 170])))
    assert np.hypot(*(fruit.centre_px - [300, 170])) < 3.0
    if params is OWN_SCALE:
        # the rays that meet the stem first (a quarter of them here) see no outline of the fruit's own
        assert 0.6 < fruit.detection.outline_seen < 0.8
    else:
        # at twice the pixels the stem's 5 px are 10: most of those rays cross it and find the
        # fruit's own edge beyond
        assert fruit.detection.outline_seen >= 0.8
    s = size_detection(fruit.detection, disparity, RIG, min_outline_seen=0.6)
    assert s.diameter_mm == pytest.approx(12.0 * (1 - 0.006 / Z_M), rel=0.08)


def test_an_outsized_detection_in_a_cluster_is_dropped():
    """A cluster of 6 mm fruit and one 'fruit' over twice their size: the fruitlets of one cluster
    are of one growth stage, so the outsized one is not kept."""
    small = [((250, 120), 0.003), ((300, 110), 0.003), ((350, 125), 0.003)]
    image, disparity, tag = _scene([*small, ((300, 165), 0.008)])  # 2.3 cm from its neighbours
    fruits = segment_fruitlets(image, disparity, RIG, tag)
    assert len(fruits) == 3
    assert all(abs(f.centre_px[1] - 165) > 30 for f in fruits)


def test_the_batched_sampler_handles_more_points_than_remap_takes():
    from smallcrop_pipelines.fruitlets.classical import _sample

    img = np.arange(20 * 30, dtype=np.float32).reshape(20, 30)
    xs = np.tile(np.arange(29, dtype=np.float32), 40_000 // 29 + 1)[:40_000]  # inside the image
    ys = np.full(40_000, 5.0, np.float32)
    out = _sample(img, xs.reshape(200, 200), ys.reshape(200, 200))
    assert out.shape == (200, 200)
    np.testing.assert_allclose(out.ravel(), img[5, xs.astype(int)])


def test_the_sampler_gives_every_channel_alone_and_nan_outside_in_all_of_them():
    """Features and disparity are sampled as one four-channel image: each channel's samples are
    those of that channel sampled alone (a NaN in the disparity stays there), and a point
    outside the image is NaN in every channel."""
    from smallcrop_pipelines.fruitlets.classical import _sample

    rng = np.random.default_rng(3)
    img = rng.normal(size=(40, 50, 4)).astype(np.float32)
    img[rng.random((40, 50)) < 0.2, 3] = np.nan
    xs = rng.uniform(-3, 53, (30, 40)).astype(np.float32)
    ys = rng.uniform(-3, 43, (30, 40)).astype(np.float32)
    out = _sample(img, xs, ys)
    assert out.shape == (30, 40, 4)
    for c in range(4):
        alone = _sample(np.ascontiguousarray(img[..., c]), xs, ys)
        assert np.array_equal(out[..., c], alone, equal_nan=True)
    outside = (xs < -1) | (ys < -1) | (xs > 50) | (ys > 40)
    assert outside.any() and np.isnan(out[outside]).all()


def test_the_median_of_the_finite_samples_is_numpys_nanmedian():
    from smallcrop_pipelines.fruitlets.classical import _median_of_finite

    rng = np.random.default_rng(4)
    for trial in range(60):
        n, m = rng.integers(1, 30), rng.integers(1, 300)
        values = (rng.normal(size=(n, m, 3)) * 20).astype(np.float32)
        if trial % 3 == 0:
            values = np.round(values)  # ties
        finite = rng.random((n, m)) < rng.uniform(0.05, 1.0)
        finite[0] = False  # a row without any: NaN
        want = np.nanmedian(np.where(finite[..., None], values, np.nan)[1:], axis=1)
        got = _median_of_finite(values, finite)
        assert got.dtype == np.float32 and np.isnan(got[0]).all()
        assert np.array_equal(got[1:], want, equal_nan=True)


def _fruit(u, v, diameter_px, disparity_px, score=0.5):
    from smallcrop_pipelines.fruitlets.classical import ClassicalFruit
    from smallcrop_pipelines.fruitlets.detections import FruitletDetection

    det = FruitletDetection(np.ones((3, 3), dtype=bool), (int(u), int(v)), score, False)
    ellipse = ((u, v), (diameter_px, diameter_px), 0.0)
    return ClassicalFruit(det, np.array([u, v]), np.zeros((8, 2)), np.zeros(8, bool), ellipse, disparity_px)


def test_a_blob_nested_in_a_better_fruit_is_dropped_touching_fruit_are_kept():
    """Two fruitlets cannot interpenetrate: a patch on a fruit (its sphere's centre inside the
    fruit's) goes, a touching neighbour (centres R_a + R_b apart) stays."""
    from smallcrop_pipelines.fruitlets.classical import _drop_nested

    d = RIG.fx * RIG.baseline_m / Z_M
    fruit = _fruit(300, 170, 40, d, score=0.8)
    patch = _fruit(306, 168, 14, d, score=0.6)  # a blush on the fruit, at its surface's depth
    neighbour = _fruit(341, 170, 40, d, score=0.5)  # touching it (centres 41 px apart)
    no_depth = _fruit(304, 172, 14, float("nan"), score=0.4)  # cannot be placed: kept
    kept = _drop_nested([fruit, patch, neighbour, no_depth], RIG)
    assert kept == [fruit, neighbour, no_depth]


def test_a_detection_without_disparity_does_not_pick_the_tagged_cluster():
    """A detection without a disparity of its own is placed at the tag's depth, so it would be the
    one nearest the tag; the cluster is chosen among the placed detections instead."""
    from smallcrop_pipelines.fruitlets.classical import ClassicalParams, _classify_clusters

    image, disparity, tag = _scene([])
    d = RIG.fx * RIG.baseline_m / Z_M
    cluster = [_fruit(300 + 30 * i, 170, 25, d) for i in range(3)]  # 3-D: 1.25 cm apart, 1.9 cm from the tag
    stray = _fruit(120, 170, 25, float("nan"))  # right beside the tag, no disparity
    out = _classify_clusters([*cluster, stray], disparity, RIG, tag, ClassicalParams())
    assert [f.detection.in_cluster for f in out] == [True, True, True, False]


def _unmatched(disparity, centre, radius_m):
    """``disparity`` with the inside of the sphere at ``centre`` unmatched but for a thin ring."""
    ys, xs = np.mgrid[: RIG.height, : RIG.width]
    rho = np.hypot(xs - centre[0], ys - centre[1]) / (radius_m * RIG.fx / Z_M)
    holed = disparity.copy()
    holed[(rho < 0.8) & ((rho < 0.25) | (rho > 0.35))] = np.nan
    return holed


def test_a_sphere_without_valid_disparity_inside_is_rejected_with_nothing_lit_to_compare():
    """A round patch whose inside SGBM could not match is not taken for a fruit when no fruit of
    the capture was matched: there is nothing to tell a lit fruit from a shadow by."""
    image, disparity, tag = _scene([((300, 170), 0.006)])
    assert len(segment_fruitlets(image, disparity, RIG, tag)) == 1
    assert segment_fruitlets(image, _unmatched(disparity, (300, 170), 0.006), RIG, tag) == []


def test_an_unmatched_fruit_lit_like_the_others_is_kept_a_dark_patch_is_not():
    """Beside matched fruit, an unmatched round patch is kept when it is lit like them (a fruit
    that a stem in front hides from the right camera) and dropped when it is dark (a shadow between
    fruit, the unlit backdrop)."""
    from smallcrop_pipelines.fruitlets.classical import ClassicalParams

    spheres = [((220, 170), 0.005), ((300, 170), 0.005), ((380, 170), 0.005)]
    image, disparity, tag = _scene(spheres)
    holed = _unmatched(disparity, (300, 170), 0.005)
    assert len(segment_fruitlets(image, disparity, RIG, tag)) == 3
    fruits = segment_fruitlets(image, holed, RIG, tag)
    assert len(fruits) == 3 and any(np.hypot(*(f.centre_px - [300, 170])) < 3 for f in fruits)
    plain = ClassicalParams(min_relative_brightness=float("inf"))  # the valid-disparity rule alone
    assert len(segment_fruitlets(image, holed, RIG, tag, plain)) == 2

    r_px = 0.005 * RIG.fx / Z_M
    ys, xs = np.mgrid[: RIG.height, : RIG.width]
    patch = np.hypot(xs - 300, ys - 170) < r_px
    dark = image.copy()
    dark[patch] = (0.3 * dark[patch]).astype(np.uint8)  # lit 0.3 as brightly
    fruits, log = _explained(dark, holed, tag)
    assert len(fruits) == 2 and all(np.hypot(*(f.centre_px - [300, 170])) > 30 for f in fruits)
    at_patch = [e for e in log if np.hypot(e["x"] - 300, e["y"] - 170) < 5 and e["r"] > 0.5 * r_px]
    assert any(e["stage"] == "too little valid disparity" and e["brightness"] < 0 for e in at_patch)


def test_merged_coarse_and_remaining_rays_equal_one_full_trace():
    from smallcrop_pipelines.fruitlets.classical import (
        ClassicalParams,
        _merge_rays,
        _shading_invariant,
        _trace,
    )

    image, disparity, _ = _scene([((300, 170), 0.012)])  # radius 28.8 px: full-pass step 1 px
    p = ClassicalParams()
    feats = _shading_invariant(image, disparity)
    xs, ys, r = np.array([300.0, 150.0]), np.array([170.0, 250.0]), 28.8
    coarse = np.arange(0, p.n_rays, 3)
    rest = np.setdiff1d(np.arange(p.n_rays), coarse)
    a, ref = _trace(feats, disparity, xs, ys, r, p, image.shape[:2], RIG.fx, rays=coarse, step=1.0)
    keep = np.array([True, True])
    b, _ = _trace(feats, disparity, xs, ys, r, p, image.shape[:2], RIG.fx, rays=rest, ref=ref)
    full, _ = _trace(feats, disparity, xs, ys, r, p, image.shape[:2], RIG.fx, ref=ref)
    merged = _merge_rays(a, keep, coarse, b, rest, p.n_rays)
    np.testing.assert_allclose(merged.boundary, full.boundary, atol=1e-4)
    np.testing.assert_array_equal(merged.step, full.step)
    np.testing.assert_array_equal(merged.fruit_d, full.fruit_d)


def test_a_weak_outline_is_kept_on_a_spheres_depth_bump_only():
    """Below ``min_score`` (here raised over any outline's score), a detection stays when its depth
    bump is a sphere's; the same disc lying flat, or standing out twice a sphere's bump, does not."""
    from smallcrop_pipelines.fruitlets.classical import ClassicalParams

    diameter_m = 0.016
    image, disparity, tag = _scene([((300, 170), diameter_m / 2)])
    weak = ClassicalParams(min_score=1.01, min_score_sphere=0.25)
    fruits = segment_fruitlets(image, disparity, RIG, tag, weak)
    assert len(fruits) == 1 and fruits[0].detection.score < weak.min_score
    assert 0.8 <= fruits[0].bump_px / fruits[0].bump_expected_px <= 1.25
    off = ClassicalParams(min_score=1.01, min_score_sphere=1.01)  # the sphere rule disabled
    assert segment_fruitlets(image, disparity, RIG, tag, off) == []
    ys, xs = np.mgrid[: RIG.height, : RIG.width]
    r_px = diameter_m / 2 * RIG.fx / Z_M
    disc = (xs - 300) ** 2 + (ys - 170) ** 2 < r_px**2
    rim = RIG.fx * RIG.baseline_m / Z_M
    for gain in (0.0, 2.0):  # flat, or twice a sphere's relief
        d = disparity.copy()
        d[disc] = rim + gain * (disparity[disc] - rim)
        found = segment_fruitlets(image, d, RIG, tag, weak)
        assert all(min(f.ellipse[1]) < r_px for f in found)  # nothing of the disc's size (2 r_px)


def test_a_weak_detection_does_not_pick_the_tagged_cluster():
    """A detection kept below ``min_score`` (on its depth bump only) joins a cluster but cannot be
    the one that picks the tag's: the cluster is chosen among the confident detections."""
    from smallcrop_pipelines.fruitlets.classical import ClassicalParams, _classify_clusters

    image, disparity, tag = _scene([])
    d = RIG.fx * RIG.baseline_m / Z_M
    cluster = [_fruit(300 + 30 * i, 170, 25, d) for i in range(3)]  # 1.9 cm from the tag
    weak = _fruit(120, 170, 25, d, score=0.3)  # right beside the tag, a weak outline
    out = _classify_clusters([*cluster, weak], disparity, RIG, tag, ClassicalParams())
    assert [f.detection.in_cluster for f in out] == [True, True, True, False]
    # with min_score at the weak one's score it is confident and picks its own group
    out = _classify_clusters([*cluster, weak], disparity, RIG, tag, ClassicalParams(min_score=0.3))
    assert [f.detection.in_cluster for f in out] == [False, False, False, True]


def _explained(image, disparity, tag):
    from smallcrop_pipelines.fruitlets.classical import EXPLAIN_STAGES

    log: list[dict] = []
    fruits = segment_fruitlets(image, disparity, RIG, tag, explain=log)
    assert {e["stage"] for e in log} <= set(EXPLAIN_STAGES)
    return fruits, log


def test_explain_names_the_kept_fruit_and_changes_nothing():
    image, disparity, tag = _scene([((300, 170), 0.004), ((380, 200), 0.005)])
    fruits, log = _explained(image, disparity, tag)
    plain = segment_fruitlets(image, disparity, RIG, tag)
    assert [f.centre_px.tolist() for f in fruits] == [f.centre_px.tolist() for f in plain]
    kept = [e for e in log if e["stage"] == "kept"]
    assert len(kept) == len(fruits) == 2
    for f in fruits:
        assert any(np.hypot(e["x"] - f.centre_px[0], e["y"] - f.centre_px[1]) < 1e-6 for e in kept)


def test_explain_says_why_an_outsized_fruit_and_a_flat_disc_were_dropped():
    small = [((250, 120), 0.003), ((300, 110), 0.003), ((350, 125), 0.003)]
    image, disparity, tag = _scene([*small, ((300, 165), 0.008)])
    _, log = _explained(image, disparity, tag)
    assert any(e["stage"] == "too large for its cluster" and abs(e["y"] - 165) < 5 for e in log)

    diameter_m = 0.016
    image, disparity, tag = _scene([((300, 170), diameter_m / 2)])
    ys, xs = np.mgrid[: RIG.height, : RIG.width]
    r_px = diameter_m / 2 * RIG.fx / Z_M
    disparity[(xs - 300) ** 2 + (ys - 170) ** 2 < r_px**2] = RIG.fx * RIG.baseline_m / Z_M
    _, log = _explained(image, disparity, tag)
    at_disc = [e for e in log if np.hypot(e["x"] - 300, e["y"] - 170) < 5 and e["r"] > 0.7 * r_px]
    assert any(e["stage"] == "depth bump not a sphere's" for e in at_disc)
    assert not any(e["stage"] == "kept" for e in at_disc)


def test_the_fruits_disparity_is_its_own_surfaces_not_a_nearer_occluders():
    """Over a candidate's inner disc the fruit's nearest point counts, not something nearer that
    covers part of the disc (a touching fruit in front): values more than a sphere's span
    (0.2 d r / fx) and the margin above the disc's median are left out; with nothing in front the
    largest value is kept, and no valid value gives NaN."""
    from smallcrop_pipelines.fruitlets.classical import _fruit_disparity

    rng = np.random.default_rng(3)
    fruit = 290.0 + rng.uniform(-0.4, 0.4, (4, 300)).astype(np.float32)
    fruit[1, :100] = 297.0  # a third of the disc is a fruit in front, 7 px nearer
    fruit[2] = np.nan
    fruit[3, ::3] = np.nan
    d = _fruit_disparity(fruit, 20.0, 1750.0, 1.5)
    assert d[0] == pytest.approx(np.nanmax(fruit[0]))
    assert d[1] == pytest.approx(np.max(fruit[1, 100:]))  # the fruit's own nearest point
    assert np.isnan(d[2])
    assert d[3] == pytest.approx(np.nanmax(fruit[3]))
    # the sphere's own span is within the limit: a disc whose values rise 0.2 d r / fx is whole
    span = 290.0 * 0.2 * 20.0 / 1750.0
    ramp = np.linspace(290.0 - span / 2, 290.0 + span / 2, 300)[None]
    assert _fruit_disparity(ramp, 20.0, 1750.0, 0.0)[0] == pytest.approx(ramp.max())


def test_a_touching_fruit_in_front_is_left_out_of_the_fruit_behind_it():
    """A small fruit 2 cm nearer covers part of a large fruit's inner disc: the large fruit keeps
    its own depth, so the small one is not part of its mask, and is found as a fruit of its own.
    (With the disc's largest disparity as the fruit's, the large fruit took the small one's depth
    and the whole small fruit into its mask, and the small fruit was not found.)"""
    image, disparity, tag = _scene([((300, 170), 0.006)])  # 12 mm, 14.4 px radius
    ys, xs = np.mgrid[: RIG.height, : RIG.width]
    u, v, radius_m, z = 312.0, 170.0, 0.003, Z_M - 0.02
    r_px = radius_m * RIG.fx / z
    rho2 = ((xs - u) ** 2 + (ys - v) ** 2) / r_px**2
    front = rho2 < 1
    shade = np.sqrt(np.clip(1 - rho2, 0, 1))
    image[front] = (np.array([150.0, 200.0, 90.0]) * shade[front, None] + 15).astype(np.uint8)
    disparity[front] = (RIG.fx * RIG.baseline_m / (z - radius_m * shade[front])).astype(np.float32)
    fruits = segment_fruitlets(image, disparity, RIG, tag)
    masks = [f.detection.full_mask(disparity.shape) for f in fruits]
    big = min(range(len(fruits)), key=lambda i: np.hypot(*(fruits[i].centre_px - [300, 170])))
    own = RIG.fx * RIG.baseline_m / (Z_M - 0.006)  # the large fruit's nearest point
    assert fruits[big].disparity_px == pytest.approx(own, abs=2.5)
    assert (masks[big] & front).sum() < 0.05 * front.sum()
    assert any(i != big and (m & front).sum() > 0.7 * front.sum() for i, m in enumerate(masks))


def test_the_boundary_is_not_beyond_where_the_surface_behind_the_fruit_starts():
    """A fruit in front of a leaf of a colour near its own, whose edge to the dark backdrop is the
    strongest colour step on every ray: the disparity says the leaf starts at the fruit's
    silhouette, so the boundary is the fruit's (with ``depth_edge_px=inf``, colour alone, the
    leaf's edge is taken)."""
    from smallcrop_pipelines.fruitlets.classical import ClassicalParams, _shading_invariant, _trace

    h, w = RIG.height, RIG.width
    ys, xs = np.mgrid[:h, :w]
    rho = np.hypot(xs - 300, ys - 170)
    r_fruit, r_leaf = 14.4, 26.0
    image = np.full((h, w, 3), 8, np.uint8)
    image[rho < r_leaf] = (45, 80, 28)  # the leaf
    image[rho < r_fruit] = (120, 190, 80)  # the fruit, evenly lit
    disparity = np.full((h, w), RIG.fx * RIG.baseline_m / (Z_M + 0.05), np.float32)
    disparity[rho < r_leaf] = RIG.fx * RIG.baseline_m / (Z_M + 0.02)
    disparity[rho < r_fruit] = RIG.fx * RIG.baseline_m / (Z_M - 0.006)
    feats = _shading_invariant(image, disparity)
    x, y = np.array([300.0]), np.array([170.0])
    radius = {}
    for limit in (np.inf, ClassicalParams().depth_edge_px):
        p = ClassicalParams(depth_edge_px=limit)
        tr, _ = _trace(feats, disparity, x, y, r_fruit, p, (h, w), RIG.fx)
        radius[limit] = np.hypot(tr.boundary[0, :, 0] - 300, tr.boundary[0, :, 1] - 170)
        assert not tr.occluded.any()
    assert np.median(radius[np.inf]) == pytest.approx(r_leaf, abs=1.0)  # colour alone: the leaf
    assert np.abs(radius[ClassicalParams().depth_edge_px] - r_fruit).max() < 1.0


def test_the_consensus_arc_is_the_part_of_an_outline_one_circle_explains():
    from smallcrop_pipelines.fruitlets.classical import _consensus_arcs

    def _consensus_arc(boundary, free, r, tol, trials):  # one outline
        return _consensus_arcs(boundary[None], free[None], np.array([r]), np.array([tol]), trials)[0]

    theta = np.linspace(0, 2 * np.pi, 72, endpoint=False)
    circle = np.stack([100 + 20 * np.cos(theta), 80 + 20 * np.sin(theta)], axis=1)
    free = np.ones(72, dtype=bool)
    free[::9] = False  # some rays without an edge of the fruit's own
    # 30 % of the outline runs on beyond the fruit (a touching neighbour of its colour)
    bulge = (theta > 1.0) & (theta < 3.2)
    boundary = circle.copy()
    boundary[bulge] = np.stack([100 + 30 * np.cos(theta), 80 + 30 * np.sin(theta)], axis=1)[bulge]
    assert np.array_equal(_consensus_arc(boundary, free, 20.0, 1.6, 200), free & ~bulge)
    # a straight cut across the fruit (an occluder's edge): the round part is kept, the cut not
    cut = circle.copy()
    chord = cut[:, 0] > 110
    cut[chord, 0] = 110
    arc = _consensus_arc(cut, free, 20.0, 1.6, 200)
    on_circle = np.abs(np.hypot(cut[:, 0] - 100, cut[:, 1] - 80) - 20) <= 1.6
    assert arc[free & on_circle].mean() > 0.95 and arc[chord & ~on_circle].sum() <= 2
    assert _consensus_arc(boundary, np.arange(72) < 2, 20.0, 1.6, 200).sum() == 0  # no three points
    # many outlines at once (in batches) give each its own arc
    many = _consensus_arcs(
        np.stack([boundary, cut] * 40), np.stack([free] * 80), np.full(80, 20.0), np.full(80, 1.6), 200
    )
    assert np.array_equal(many[0::2], np.stack([free & ~bulge] * 40)) and np.array_equal(
        many[1::2], np.stack([arc] * 40)
    )


def test_the_limb_ratio_tells_a_sphere_under_the_flash_from_a_flat_disc():
    from smallcrop_pipelines.fruitlets.classical import _limb_ratio

    r_px = 0.006 * RIG.fx / Z_M
    image, _, _ = _scene([((300, 170), 0.006)])
    ys, xs = np.mgrid[: RIG.height, : RIG.width]
    disc = (xs - 300) ** 2 + (ys - 170) ** 2 < r_px**2
    ellipse = ((300.0, 170.0), (2 * r_px, 2 * r_px), 0.0)
    # the scene's sphere is 120·√(1-ρ²) + 15 per channel: (45 + 390·0.54) / (45 + 390·0.96)
    assert _limb_ratio(image, disc, (0, 0), ellipse) == pytest.approx(0.61, abs=0.03)
    image[disc] = (111, 167, 79)  # the same disc painted flat
    assert _limb_ratio(image, disc, (0, 0), ellipse) == pytest.approx(1.0, abs=0.03)
    assert np.isnan(_limb_ratio(image, disc & (xs < 290), (0, 0), ellipse))  # no centre left


def _cut_fruit():
    """A 12 mm fruit whose right part a dark leaf at the fruit's own front depth hides: the
    occlusion test cannot flag the leaf's edge, so the outline is a round arc and a straight cut."""
    image, disparity, tag = _scene([((300, 170), 0.006)])
    r_px = 0.006 * RIG.fx / Z_M
    ys, xs = np.mgrid[: RIG.height, : RIG.width]
    leaf = (
        ((xs - 300) + 0.3 * (ys - 170) > 0.3 * r_px) & (np.abs(ys - 170) < 2 * r_px) & (xs < 300 + 2 * r_px)
    )
    image[leaf] = (20, 45, 15)
    disparity[leaf] = RIG.fx * RIG.baseline_m / (Z_M - 0.006)
    return image, disparity, tag, leaf


@pytest.mark.parametrize("params", [OWN_SCALE, ClassicalParams()], ids=["own scale", "upsampled"])
def test_a_fruit_cut_by_a_leaf_at_its_depth_is_found_on_its_round_arc(params):
    from dataclasses import replace

    image, disparity, tag, leaf = _cut_fruit()
    at_centre = [
        f
        for f in segment_fruitlets(image, disparity, RIG, tag, params=params)
        if np.hypot(*(f.centre_px - [300, 170])) < 2
    ]
    assert len(at_centre) == 1
    fruit = at_centre[0]
    assert fruit.detection.outline_seen < 0.8  # the cut is not the fruit's outline
    mask = fruit.detection.full_mask(leaf.shape)
    assert (mask & leaf).sum() < 0.1 * mask.sum()  # the mask stops at the leaf (to its edge's blur)
    s = size_detection(fruit.detection, disparity, RIG, min_outline_seen=0.0)
    assert s.diameter_mm == pytest.approx(12.0 * (1 - 0.006 / Z_M), rel=0.06)
    # without the second chance on the round arc the whole fruit is not found (only fragments)
    plain = replace(params, consensus_trials=0)
    for f in segment_fruitlets(image, disparity, RIG, tag, params=plain):
        assert np.hypot(*(f.centre_px - [300, 170])) > 2 or min(f.ellipse[1]) < 20
    # and an arc that is not shaded as a sphere under the flash is not a fruit
    strict = replace(params, max_limb_ratio=0.5)
    log: list[dict] = []
    found = segment_fruitlets(image, disparity, RIG, tag, params=strict, explain=log)
    assert not any(np.hypot(*(f.centre_px - [300, 170])) < 2 for f in found)
    assert any(e["stage"] == "arc without a sphere's shading" and e["limb_ratio"] > 0.5 for e in log)


def _srgb_encoded(image):
    """The image as a camera would write it: linear values put through the sRGB curve."""
    v = image.astype(np.float64) / 255.0
    enc = np.where(v <= 0.0031308, 12.92 * v, 1.055 * v ** (1 / 2.4) - 0.055)
    return np.clip(np.rint(enc * 255.0), 0, 255).astype(np.uint8)


def test_the_segmenter_resource_decodes_the_rigs_encoding_so_an_srgb_capture_segments_as_the_linear_one():
    from dataclasses import replace

    from smallcrop_pipelines.resources.segmentation import ClassicalSegmenter

    image, disparity, tag = _scene([((300, 170), 0.003), ((360, 200), 0.004), ((250, 250), 0.0035)])
    seg = ClassicalSegmenter()
    linear = seg.segment(image, disparity, replace(RIG, encoding="linear"), tag)
    srgb = seg.segment(_srgb_encoded(image), disparity, replace(RIG, encoding="srgb"), tag)
    assert len(linear) == 3 and len(srgb) == len(linear)
    # why: the shading-invariant features' steps shrink under the sRGB curve (log brightness by
    # ~1/2.4) and come back when it is undone
    from smallcrop_pipelines.capture.rig import linear_rgb
    from smallcrop_pipelines.fruitlets.classical import _shading_invariant

    def brightness_step(img):
        f = _shading_invariant(img, disparity)[..., 2]
        return float(f[170, 300] - f[100, 420])  # fruit centre minus the card

    step = brightness_step(image)
    assert brightness_step(_srgb_encoded(image)) < 0.7 * step
    assert brightness_step(linear_rgb(_srgb_encoded(image), "srgb")) == pytest.approx(step, rel=0.05)
    for a, b in zip(linear, srgb, strict=True):
        sa, sb = size_detection(a, disparity, RIG), size_detection(b, disparity, RIG)
        assert abs(sa.u_px - sb.u_px) < 0.5 and abs(sa.v_px - sb.v_px) < 0.5
        assert sb.diameter_mm == pytest.approx(sa.diameter_mm, rel=0.03)


def test_the_working_scale_follows_the_px_per_mm_at_the_clusters_depth():
    from dataclasses import replace

    from smallcrop_pipelines.fruitlets.classical import MAX_UPSAMPLE, ClassicalParams, working_upsample

    thesis = replace(RIG, width=1440, height=1080, fx=1750.0, fy=1750.0)
    assert working_upsample(thesis, 0.2) == working_upsample(thesis, 0.35) == 1  # 8.75, 5 px/mm
    assert working_upsample(thesis, 0.5) == 2  # 3.5 px/mm
    half = replace(thesis, fx=875.0, fy=875.0)
    assert working_upsample(half, 0.265) == 2  # 3.3 px/mm -> 6.6
    assert working_upsample(RIG, Z_M) * RIG.fx / (Z_M * 1000) >= ClassicalParams().min_px_per_mm
    assert working_upsample(replace(RIG, fx=50.0), 1.0) == MAX_UPSAMPLE
    assert working_upsample(half, 0.265, min_px_per_mm=0.0) == 1  # 0: never
    big = replace(RIG, width=4000, height=3000, fx=500.0, fy=500.0)  # a 12 MP wide-angle camera
    assert working_upsample(big, 0.3) == 1  # 1.7 px/mm, but ×2 would pass MAX_UPSAMPLED_PIXELS
    assert (
        working_upsample(replace(big, width=1400, height=1050), 0.3) == 2
    )  # not 3 (1.7 px/mm): ×2 fills the room


def test_a_coarse_capture_is_segmented_upsampled_and_its_fruit_come_back_in_its_own_pixels():
    """This module's rig images the fruit at 2.4 px/mm, so the segmenter works on it upsampled
    ×2; what it returns is in the capture's pixels: centres, masks, fit points and the
    disparity, as a fruit drawn there has them."""
    from smallcrop_pipelines.fruitlets.classical import working_upsample

    assert working_upsample(RIG, Z_M) == 2
    spheres = [((300, 170), 0.004), ((300 + 0.008 * RIG.fx / Z_M, 170), 0.004)]  # two touching
    image, disparity, tag = _scene(spheres)
    log: list[dict] = []
    fruits = segment_fruitlets(image, disparity, RIG, tag, explain=log)
    assert len(fruits) == 2
    r_px = 0.004 * RIG.fx / Z_M  # 9.6 px
    cover = np.zeros((RIG.height, RIG.width), dtype=int)
    for f in sorted(fruits, key=lambda f: f.centre_px[0]):
        (u, v), _ = min(spheres, key=lambda s: np.hypot(s[0][0] - f.centre_px[0], s[0][1] - f.centre_px[1]))
        assert np.hypot(f.centre_px[0] - u, f.centre_px[1] - v) < 0.5
        dist = np.hypot(f.detection.fit_points[:, 0] - u, f.detection.fit_points[:, 1] - v)
        assert np.median(np.abs(dist - r_px)) < 0.6
        assert f.detection.area_px == pytest.approx(np.pi * r_px**2, rel=0.2)
        cover += f.detection.full_mask(cover.shape)
        assert f.disparity_px == pytest.approx(RIG.fx * RIG.baseline_m / (Z_M - 0.004), rel=0.02)
        s = size_detection(f.detection, disparity, RIG)
        assert s.diameter_mm == pytest.approx(8.0 * (1 - 0.004 / Z_M), rel=0.05)
    assert cover.max() == 1  # the masks still do not overlap
    kept = [e for e in log if e["stage"] == "kept"]
    assert sorted(round(e["x"]) for e in kept) == sorted(round(f.centre_px[0]) for f in fruits)
