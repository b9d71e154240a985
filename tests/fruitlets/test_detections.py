import numpy as np
import pytest

from smallcrop_pipelines.fruitlets.detections import FruitletDetection, pack, unpack


def _disc(shape, cx, cy, r):
    ys, xs = np.mgrid[: shape[0], : shape[1]]
    return (xs - cx) ** 2 + (ys - cy) ** 2 <= r * r


def test_pack_unpack_round_trip_keeps_masks_origins_and_fit_points():
    a = FruitletDetection.from_full_mask(_disc((60, 80), 20, 30, 6), score=0.9, in_cluster=True)
    b = FruitletDetection.from_full_mask(_disc((60, 80), 60, 15, 9), score=0.4, in_cluster=False)
    b = FruitletDetection(
        b.mask, b.origin, b.score, b.in_cluster, fit_points=np.array([[1.0, 2.0]] * 7), outline_seen=0.75
    )
    back = unpack(pack([a, b]))
    assert len(back) == 2
    for orig, got in zip([a, b], back, strict=True):
        assert np.array_equal(got.full_mask((60, 80)), orig.full_mask((60, 80)))
        assert got.origin == orig.origin and got.score == orig.score and got.in_cluster == orig.in_cluster
    assert back[0].fit_points is None and back[0].outline_seen is None
    assert np.array_equal(back[1].fit_points, b.fit_points) and back[1].outline_seen == 0.75
    assert unpack(pack([])) == []


def test_detections_packed_before_outline_seen_existed_unpack_without_it():
    packed = pack([FruitletDetection(_disc((20, 20), 10, 10, 3), (0, 0), 0.5, True, outline_seen=0.9)])
    del packed["outline_seen"]
    (det,) = unpack(packed)
    assert det.outline_seen is None
    with pytest.raises(ValueError, match="outline_seen"):
        FruitletDetection(np.ones((2, 2), bool), (0, 0), 0.5, True, outline_seen=1.5)


def test_box_and_full_mask_follow_the_origin():
    det = FruitletDetection.from_full_mask(_disc((50, 50), 25, 20, 4), score=0.5, in_cluster=True)
    assert det.origin == (21, 16)
    assert det.box_xyxy.tolist() == [21, 16, 30, 25]
    assert det.area_px == int(_disc((50, 50), 25, 20, 4).sum())


def test_inconsistent_packing_and_bad_scores_are_refused():
    packed = pack([FruitletDetection.from_full_mask(_disc((20, 20), 10, 10, 3), 0.5, True)])
    packed["mask_bits"] = packed["mask_bits"][:-1]
    with pytest.raises(ValueError, match="mask_bits"):
        unpack(packed)
    with pytest.raises(ValueError, match="score"):
        FruitletDetection(np.ones((2, 2), bool), (0, 0), 1.5, True)


def test_radius_is_the_fruits_when_part_of_it_is_hidden():
    whole = FruitletDetection.from_full_mask(_disc((60, 80), 40, 30, 10), 0.9, True)
    assert abs(whole.radius_px - 10.5) < 0.6  # a disc: its box's half side, its equivalent radius
    # the left half hidden: the box still spans the diameter vertically
    half_mask = _disc((60, 80), 40, 30, 10) & (np.mgrid[:60, :80][1] >= 40)
    half = FruitletDetection.from_full_mask(half_mask, 0.9, True)
    assert abs(half.radius_px - whole.radius_px) < 0.01
    assert np.sqrt(half.area_px / np.pi) < 0.75 * half.radius_px
    assert FruitletDetection(np.zeros((3, 3), bool), (0, 0), 0.5, True).radius_px == 0.0


def test_the_box_is_computed_once_and_follows_a_shift():
    det = FruitletDetection.from_full_mask(_disc((50, 50), 25, 20, 4), score=0.5, in_cluster=True)
    box = det.box_xyxy
    assert det.box_xyxy is box and not box.flags.writeable  # cached, and nobody changes it
    radius = det.radius_px
    moved = det.shifted(-5, 7)
    assert moved.box_xyxy.tolist() == [16, 23, 25, 32] and not moved.box_xyxy.flags.writeable
    assert moved.radius_px == radius
    fresh = FruitletDetection(moved.mask, moved.origin, moved.score, moved.in_cluster)  # no cache
    assert fresh.box_xyxy.tolist() == moved.box_xyxy.tolist() and fresh.radius_px == radius
