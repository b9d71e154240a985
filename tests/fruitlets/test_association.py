import datetime as dt

import numpy as np
import pytest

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
