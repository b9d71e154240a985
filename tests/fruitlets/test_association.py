import datetime as dt

import numpy as np
import pytest

from smallcrop_pipelines.capture.rig import StereoRig
from smallcrop_pipelines.fruitlets.association import CaptureObservation, build_tracks, hungarian_match
from smallcrop_pipelines.fruitlets.detections import FruitletDetection

DAY = dt.date(2024, 5, 1)


def _obs(day_offset, capture, centres_mm, in_cluster=None, tag=7):
    dets = [
        FruitletDetection(np.ones((2, 2), bool), (0, 0), 0.9, True if in_cluster is None else in_cluster[i])
        for i in range(len(centres_mm))
    ]
    return CaptureObservation(
        day=DAY + dt.timedelta(days=day_offset),
        capture=capture,
        tag_id=tag,
        detections=dets,
        centres_tag_m=np.asarray(centres_mm, dtype=float).reshape(-1, 3) / 1000.0,
    )


def test_hungarian_matches_nearest_within_the_gate_only():
    a = _obs(0, "a", [[0, 0, 0], [20, 0, 0], [40, 0, 0]])
    b = _obs(2, "b", [[41, 1, 0], [1, 0, 0], [80, 0, 0]])  # the third moved far: no match
    assert sorted(hungarian_match(a, b, gate_m=0.008)) == [(0, 1), (2, 0)]
    # non-cluster detections are not matched, nor are centres without a position
    c = _obs(3, "c", [[0, 0, 0], [np.nan, np.nan, np.nan]], in_cluster=[False, True])
    assert hungarian_match(a, c, in_cluster_only=True) == []
    assert hungarian_match(a, c) == [(0, 0)]


def test_tracks_follow_fruit_across_days_drop_and_newcomers():
    d0 = _obs(0, "x", [[0, 0, 0], [20, 0, 0], [40, 0, 0]])
    d1 = _obs(3, "y", [[40.5, 0, 0], [0.5, 0, 0]])  # fruit 1 abscised
    d2 = _obs(6, "z", [[1, 0, 0], [41, 0, 0], [60, 0, 0]])  # a newly found fruit at 60 mm
    tracks = build_tracks([d2, d0, d1], hungarian_match)  # any input order
    t = {k: v for k, v in tracks.items()}
    first = t[(d0.day, "x", 0)]
    assert t[(d1.day, "y", 1)] == first and t[(d2.day, "z", 0)] == first
    assert t[(d1.day, "y", 0)] == t[(d0.day, "x", 2)] == t[(d2.day, "z", 1)]
    assert t[(d2.day, "z", 2)] not in {t[(d0.day, "x", i)] for i in range(3)}
    # a track never holds two detections of one capture
    for obs in (d0, d1, d2):
        ids = [t[(obs.day, obs.capture, k)] for k in range(len(obs.detections))]
        assert len(set(ids)) == len(ids)


def test_a_fruit_hidden_for_one_day_rejoins_its_track_through_lookback():
    d0 = _obs(0, "x", [[0, 0, 0], [20, 0, 0]])
    d1 = _obs(1, "y", [[0.5, 0, 0]])  # the second fruit hidden
    d2 = _obs(2, "z", [[1, 0, 0], [20.5, 0, 0]])
    t = build_tracks([d0, d1, d2], hungarian_match)
    assert t[(d2.day, "z", 1)] == t[(d0.day, "x", 1)]
    t1 = build_tracks([d0, d1, d2], hungarian_match, lookback=1)
    assert t1[(d2.day, "z", 1)] != t1[(d0.day, "x", 1)]


def test_one_tag_only_and_one_to_one_matchers():
    with pytest.raises(ValueError, match="one tag"):
        build_tracks([_obs(0, "a", [[0, 0, 0]], tag=1), _obs(1, "b", [[0, 0, 0]], tag=2)], hungarian_match)
    with pytest.raises(ValueError, match="twice"):
        build_tracks(
            [_obs(0, "a", [[0, 0, 0]]), _obs(1, "b", [[0, 0, 0], [1, 0, 0]])], lambda a, b: [(0, 0), (0, 1)]
        )


def _sphere_disparity(rig, centre, radius, background_m=0.6):
    """Disparity of a sphere (near surface) in front of a far wall, and its image mask."""
    ys, xs = np.mgrid[: rig.height, : rig.width].astype(np.float64)
    d = np.stack([(xs - rig.cx) / rig.fx, (ys - rig.cy) / rig.fy, np.ones_like(xs)], axis=-1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    b = d @ centre
    disc = b**2 - (centre @ centre - radius**2)
    hit = disc > 0
    t = np.where(hit, b - np.sqrt(np.where(hit, disc, 0.0)), background_m / d[..., 2])
    z = t * d[..., 2]
    return (rig.fx * rig.baseline_m / z).astype(np.float32), hit


def test_fruit_centre_is_the_median_3d_point_of_the_mask_and_ignores_occluders():
    from smallcrop_pipelines.capture.rig import StereoRig
    from smallcrop_pipelines.fruitlets.centres import (
        MIN_CENTRE_POINTS,
        SURFACE_TO_CENTRE,
        camera_to_tag,
        fruit_centre_camera,
        fruit_centres_tag,
    )

    rig = StereoRig(320, 240, 400.0, 400.0, 160.0, 120.0, 160.0, 0.06)
    centre, radius = np.array([0.01, -0.005, 0.3]), 0.01
    disparity, hit = _sphere_disparity(rig, centre, radius)
    det = FruitletDetection.from_full_mask(hit, 0.9, True)
    c = fruit_centre_camera(det, disparity, rig)
    assert c.shape == (3,)
    # at the sphere's centre, not on its visible surface (the median surface point lies r/√2 in front)
    assert np.linalg.norm(c - centre) < 0.1 * radius
    surface = c - SURFACE_TO_CENTRE * radius * c / np.linalg.norm(c)
    assert centre[2] - radius < surface[2] < centre[2] - 0.5 * radius
    # a third of the fruit hidden by a leaf 10 cm nearer: the mask excludes the leaf, the centre barely moves
    ys, xs = np.nonzero(hit)
    leaf = np.zeros_like(hit)
    leaf[ys[xs < np.quantile(xs, 0.33)], xs[xs < np.quantile(xs, 0.33)]] = True
    occluded = disparity.copy()
    occluded[leaf] = rig.fx * rig.baseline_m / 0.2
    visible = FruitletDetection.from_full_mask(hit & ~leaf, 0.9, True)
    c2 = fruit_centre_camera(visible, occluded, rig)
    assert abs(c2[2] - c[2]) < 1e-3 and np.linalg.norm(c2[:2] - centre[:2]) < radius / 2
    # invalid disparities are skipped; too few valid ones give NaN
    holes = disparity.copy()
    holes[ys[::2], xs[::2]] = np.nan
    assert np.allclose(fruit_centre_camera(det, holes, rig), c, atol=1e-3)  # ~1 px at 0.3 m
    sparse = np.full_like(disparity, np.nan)
    sparse[ys[: MIN_CENTRE_POINTS - 1], xs[: MIN_CENTRE_POINTS - 1]] = disparity[
        ys[: MIN_CENTRE_POINTS - 1], xs[: MIN_CENTRE_POINTS - 1]
    ]
    assert np.all(np.isnan(fruit_centre_camera(det, sparse, rig)))
    # a mask reaching past the image border is clipped, not wrapped
    edge = FruitletDetection(np.ones((20, 20), bool), (rig.width - 10, 5), 0.9, True)
    assert np.all(np.isfinite(fruit_centre_camera(edge, disparity, rig)))
    # tag frame: T maps tag to camera
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, 0.25]
    np.testing.assert_allclose(camera_to_tag(c[None], T)[0], c - [0, 0, 0.25])
    both = fruit_centres_tag([det, visible], disparity, rig, T)
    assert both.shape == (2, 3) and np.allclose(both[0], c - [0, 0, 0.25])
    assert np.all(np.isnan(fruit_centres_tag([det], disparity, rig, None)))


RIG = StereoRig(640, 480, 500.0, 500.0, 320.0, 240.0, 320.0, 0.06)


def _disc(centre_px, radius_px):
    """A detection whose mask is a disc around ``centre_px``."""
    yy, xx = np.mgrid[:480, :640]
    return FruitletDetection.from_full_mask(
        (xx - centre_px[0]) ** 2 + (yy - centre_px[1]) ** 2 <= radius_px**2, 0.9, True
    )


def _seen(day_offset, capture, points_m, support, T=None):
    """An observation of fruit at tag-frame ``points_m`` (NaN rows: depth failed) from a camera
    0.25 m in front of the tag (or pose ``T``), each seen as a 10 px disc where it projects."""
    T = np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.25], [0, 0, 0, 1]], float) if T is None else T
    pts = np.asarray(points_m, float).reshape(-1, 3)
    dets = []
    for p in pts:
        c = T[:3, :3] @ np.nan_to_num(p) + T[:3, 3]
        dets.append(_disc((RIG.fx * c[0] / c[2] + RIG.cx, RIG.fy * c[1] / c[2] + RIG.cy), 10))
    return CaptureObservation(
        day=DAY + dt.timedelta(days=day_offset),
        capture=capture,
        tag_id=7,
        detections=dets,
        centres_tag_m=pts,
        T_camera_tag=T,
        rig=RIG,
        depth_support=np.asarray(support, float),
    )


def test_reprojection_stage_pairs_a_fruit_whose_depth_failed_in_one_capture():
    # fruit 0 everywhere; fruit 1 lost its depth in capture b: seen at the right pixel, centre
    # 30 mm too near (an occluder's disparity) with little valid disparity on its mask
    a = _seen(0, "a", [[0, 0, 0], [0.02, 0, 0]], [1.0, 1.0])
    wrong = _seen(2, "b", [[0, 0, 0], [0.02, 0, 0]], [1.0, 0.2])
    b = CaptureObservation(**{**wrong.__dict__, "centres_tag_m": np.array([[0, 0, 0], [0.0176, 0, -0.03]])})
    assert sorted(hungarian_match(a, b)) == [(0, 0), (1, 1)]
    assert hungarian_match(a, b, reprojection_tolerance=None) == [(0, 0)]  # the 3-D gate alone
    # a depth that is well supported is trusted: the same wrong centre is not re-paired
    trusted = CaptureObservation(**{**b.__dict__, "depth_support": np.array([1.0, 1.0])})
    assert hungarian_match(a, trusted) == [(0, 0)]
    # no centre at all: paired by where fruit 1 of capture a projects
    missing = CaptureObservation(**{**b.__dict__, "centres_tag_m": np.array([[0, 0, 0], [np.nan] * 3])})
    assert sorted(hungarian_match(a, missing)) == [(0, 0), (1, 1)]
    # ... but not a fruit beyond two radii (fruit 1, 5 mm in radius, fell; another one hangs
    # 12 mm beside where it was: 2.4 of its radii)
    other = _seen(2, "c", [[0, 0, 0], [0.032, 0, 0]], [1.0, 0.0])
    other = CaptureObservation(**{**other.__dict__, "centres_tag_m": np.array([[0, 0, 0], [np.nan] * 3])})
    assert hungarian_match(a, other) == [(0, 0)]
    # 8 mm (1.6 radii) off is within the budget of one fruit between two days (the tolerance's
    # derivation: half hidden, seen from elsewhere, swayed) and is paired; with 1 radius it is not
    near = _seen(2, "c", [[0, 0, 0], [0.028, 0, 0]], [1.0, 0.0])
    near = CaptureObservation(**{**near.__dict__, "centres_tag_m": np.array([[0, 0, 0], [np.nan] * 3])})
    assert sorted(hungarian_match(a, near)) == [(0, 0), (1, 1)]
    assert hungarian_match(a, near, reprojection_tolerance=1.0) == [(0, 0)]
    # without the tag pose or the rig there is no second stage
    no_rig = CaptureObservation(**{**missing.__dict__, "rig": None})
    assert hungarian_match(a, no_rig) == [(0, 0)]


def test_reprojection_stage_works_across_a_different_view():
    # the second capture looks from 30 degrees to the side: the weak fruit's true centre
    # projects into its silhouette there only if the pose is used
    th = np.radians(30)
    R = np.array([[np.cos(th), 0, np.sin(th)], [0, 1, 0], [-np.sin(th), 0, np.cos(th)]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [0, 0, 0.25]
    a = _seen(0, "a", [[0, 0, 0], [0.015, 0.005, 0.004]], [1.0, 1.0])
    b = _seen(3, "b", [[0.0005, 0, 0], [np.nan] * 3], [1.0, 0.0], T=T)
    # b's fruit 1 mask at the projection of its true centre
    c = R @ np.array([0.015, 0.005, 0.004]) + T[:3, 3]
    dets = list(b.detections)
    dets[1] = _disc((RIG.fx * c[0] / c[2] + RIG.cx, RIG.fy * c[1] / c[2] + RIG.cy), 10)
    b = CaptureObservation(**{**b.__dict__, "detections": dets})
    assert sorted(hungarian_match(a, b)) == [(0, 0), (1, 1)]


def test_ray_stage_pairs_a_fruit_whose_depth_failed_in_both_captures():
    from smallcrop_pipelines.fruitlets.association import ray_match

    # the second capture looks from 30 degrees to the side; fruit 1 has no depth in either capture
    th = np.radians(30)
    R = np.array([[np.cos(th), 0, np.sin(th)], [0, 1, 0], [-np.sin(th), 0, np.cos(th)]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [0, 0, 0.25]
    fruit = [0.015, 0.005, 0.004]
    a = _seen(0, "a", [[0, 0, 0], fruit], [1.0, 0.0])
    b = _seen(3, "b", [[0.0005, 0, 0], fruit], [1.0, 0.0], T=T)
    no_depth = np.array([[0, 0, 0], [np.nan] * 3])
    a = CaptureObservation(**{**a.__dict__, "centres_tag_m": no_depth})
    b = CaptureObservation(**{**b.__dict__, "centres_tag_m": no_depth + [[0.0005, 0, 0], [0, 0, 0]]})
    assert sorted(hungarian_match(a, b)) == [(0, 0), (1, 1)]
    assert hungarian_match(a, b, rays=False) == [(0, 0)]  # the first two stages cannot pair it
    assert ray_match(a, b, [(0, 0)]) == [(1, 1)]
    # moved 2 mm across the rays (0.4 of its 5 mm radius): still paired; a fruit 12 mm beside it
    # (2.4 radii: a neighbour, its own partner gone) is not
    for moved, paired in (([0.015, 0.007, 0.004], True), ([0.015, 0.017, 0.004], False)):
        c = _seen(3, "c", [[0.0005, 0, 0], moved], [1.0, 0.0], T=T)
        c = CaptureObservation(**{**c.__dict__, "centres_tag_m": b.centres_tag_m})
        assert (ray_match(a, c, [(0, 0)]) == [(1, 1)]) is paired
    # a depth that is well supported in one capture is the reprojection stage's, not this one's
    trusted = CaptureObservation(
        **{**b.__dict__, "centres_tag_m": np.array([[0.0005, 0, 0], fruit]), "depth_support": np.ones(2)}
    )
    assert ray_match(a, trusted, [(0, 0)]) == []
    # rays through one camera centre (the same pose both days) triangulate nothing
    same = CaptureObservation(**{**a.__dict__, "day": a.day + dt.timedelta(days=2), "capture": "s"})
    assert ray_match(a, same, [(0, 0)]) == []
    # no pose: nothing
    assert ray_match(a, CaptureObservation(**{**b.__dict__, "T_camera_tag": None})) == []


def test_depth_support_must_match_the_detections():
    with pytest.raises(ValueError, match="depth_support"):
        _seen(0, "a", [[0, 0, 0]], [1.0, 1.0])


def test_3d_stage_pairs_trusted_depths_before_weak_ones():
    # a weak centre (an occluder's disparity) lands 2.5 mm from fruit 0, whose partner, trusted,
    # is 2.7 mm away: the trusted pair wins; the weak one still pairs a fruit no trusted pair wants
    a = _obs(0, "a", [[0, 0, 0], [20, 0, 0]])
    b = _obs(2, "b", [[2.5, 0, 0], [2.7, 0, 0], [20.5, 0, 0]])
    b = CaptureObservation(**{**b.__dict__, "depth_support": np.array([0.2, 1.0, 0.2])})
    assert sorted(hungarian_match(a, b)) == [(0, 1), (1, 2)]
    trusted = CaptureObservation(**{**b.__dict__, "depth_support": np.ones(3)})
    assert sorted(hungarian_match(a, trusted)) == [(0, 0), (1, 2)]  # plain minimum distance


def test_depth_support_is_zero_for_a_sliver_beside_its_occluder():
    from smallcrop_pipelines.fruitlets.centres import (
        DEFAULT_HALF_WINDOW_PX,
        depth_support,
        half_window_of,
        inscribed_radius_px,
    )

    disparity = np.full((480, 640), 100.0, np.float32)
    fruit = _disc((320, 240), 20)
    assert depth_support(fruit, disparity, RIG) == 1.0
    # what is left of a fruit behind a leaf: a strip 9 px wide, every matching block on it
    # straddling the leaf's edge
    strip = np.zeros((480, 640), bool)
    strip[200:260, 300:309] = True
    sliver = FruitletDetection.from_full_mask(strip, 0.9, True)
    assert inscribed_radius_px(sliver.mask) == 5.0 and DEFAULT_HALF_WINDOW_PX == 5.0
    assert depth_support(sliver, disparity, RIG) == 0.0
    assert depth_support(sliver, disparity, RIG, half_window_px=0.0) == 1.0  # the rule off
    # matched at full resolution the block is half as wide: the strip keeps its depth
    full_res = half_window_of({"name": "sgbm", "block_size_px": 5, "downscale": 1})
    assert full_res == 2.5 and depth_support(sliver, disparity, RIG, half_window_px=full_res) == 1.0
    assert half_window_of(None) == half_window_of({"name": "torchscript"}) == DEFAULT_HALF_WINDOW_PX
    assert inscribed_radius_px(np.zeros((4, 4), bool)) == 0.0


def test_reprojection_stage_measures_a_hidden_fruit_in_its_own_radii():
    # fruit 1 (10 px in radius) is hidden in capture b but for a crescent 3 px wide on its left,
    # with no depth of its own: its centroid lies ~9 px from the fruit's centre, more than two of
    # the crescent's equivalent radii but well within two of the fruit's
    a = _seen(0, "a", [[0, 0, 0], [0.02, 0, 0]], [1.0, 1.0])
    b = _seen(2, "b", [[0, 0, 0], [0.02, 0, 0]], [1.0, 0.0])
    u = RIG.fx * 0.02 / 0.25 + RIG.cx
    crescent = _disc((u, RIG.cy), 10).full_mask((480, 640)) & (np.mgrid[:480, :640][1] < u - 7)
    dets = [b.detections[0], FruitletDetection.from_full_mask(crescent, 0.9, True)]
    b = CaptureObservation(
        **{**b.__dict__, "detections": dets, "centres_tag_m": np.array([[0, 0, 0], [np.nan] * 3])}
    )
    ys, xs = np.nonzero(crescent)
    offset, equivalent = abs(xs.mean() - u), np.sqrt(xs.size / np.pi)
    assert offset > 2 * equivalent and offset < 2 * dets[1].radius_px
    assert sorted(hungarian_match(a, b)) == [(0, 0), (1, 1)]
