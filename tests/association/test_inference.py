"""Pair selection of the gnn matcher: mutual best, threshold, pair rules, the centre gate."""

import numpy as np
import pytest

from smallcrop_pipelines.association.features import NodeArrays
from smallcrop_pipelines.association.inference import select_pairs


def nodes(in_cluster: list[bool]) -> NodeArrays:
    k = len(in_cluster) + 1  # the tag first
    return NodeArrays(
        visual=np.zeros((k, 3, 1, 1), np.float32),
        positional=np.zeros((k, 4, 1, 1), np.float32),
        score=np.ones(k, np.float32),
        tag=np.array([1.0] + [0.0] * (k - 1), np.float32),
        centre=np.zeros((k, 4), np.float32),
        detection=np.arange(-1, k - 1),
        in_cluster=np.array([False, *in_cluster]),
    )


def log_p_of(pairs: dict[tuple[int, int], float], m: int, n: int) -> np.ndarray:
    p = np.full((m + 1, n + 1), 1e-6)
    for (i, j), v in pairs.items():
        p[i, j] = v
    return np.log(p)


@pytest.mark.parametrize(
    "rule,expected",
    [("either", [(0, 0), (1, 1)]), ("both", [(0, 0)]), ("all", [(0, 0), (1, 1), (2, 2)])],
)
def test_pair_rules(rule, expected):
    na, nb = nodes([True, True, False]), nodes([True, False, False])
    # node k + 1 holds detection k; node 0 (the tag) never pairs with a fruitlet
    log_p = log_p_of({(0, 0): 0.9, (1, 1): 0.9, (2, 2): 0.8, (3, 3): 0.7}, 4, 4)
    assert select_pairs(log_p, na, nb, None, None, threshold=0.2, rule=rule) == expected


def test_threshold_and_centre_gate():
    na, nb = nodes([True, True]), nodes([True, True])
    log_p = log_p_of({(1, 1): 0.9, (2, 2): 0.3}, 3, 3)
    assert select_pairs(log_p, na, nb, None, None, threshold=0.5) == [(0, 0)]
    centres_a = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    centres_b = np.array([[0.05, 0.0, 0.0], [np.nan, np.nan, np.nan]])
    assert select_pairs(log_p, na, nb, centres_a, centres_b, threshold=0.2) == [(1, 1)]  # 50 mm: gated
    assert select_pairs(log_p, na, nb, centres_a, centres_b, threshold=0.2, gate_m=0) == [(0, 0), (1, 1)]
    # with the baseline's later stages in play, a detection without a centre is theirs, not the
    # network's; an anchor without a centre stays
    assert select_pairs(log_p, na, nb, centres_a, centres_b, threshold=0.2, known_centres_only=True) == []
    kept = select_pairs(
        log_p, na, nb, centres_a, centres_b, threshold=0.2, anchors=[(1, 1)], known_centres_only=True
    )
    assert kept == [(1, 1)]
    with pytest.raises(ValueError, match="rule must be one of"):
        select_pairs(log_p, na, nb, None, None, threshold=0.2, rule="some")


# --------------------------------------------------------------------------- geometric anchors


def test_an_anchor_overrides_a_wrong_network_match_and_the_network_fills_in_the_rest():
    na, nb = nodes([True, True]), nodes([True, True])
    # the network pairs detection 0 with 1 (wrong) and would give detection 1 to detection 1 next
    log_p = log_p_of({(1, 2): 0.7, (2, 2): 0.5, (2, 1): 0.1}, 3, 3)
    assert select_pairs(log_p, na, nb, None, None, threshold=0.2) == [(0, 1)]
    # the tight-gate Hungarian pair (0, 0) holds; detection 1 is searched among the rest only
    assert select_pairs(log_p, na, nb, None, None, threshold=0.2, anchors=[(0, 0)]) == [(0, 0), (1, 1)]
    # "veto" drops the contradicting network pair and adds nothing
    assert select_pairs(log_p, na, nb, None, None, threshold=0.2, anchors=[(0, 0)], anchor_mode="veto") == []
    # a network pair that agrees with the anchor survives the veto
    agree = log_p_of({(1, 1): 0.8, (2, 2): 0.6}, 3, 3)
    assert select_pairs(agree, na, nb, None, None, threshold=0.2, anchors=[(0, 0)], anchor_mode="veto") == [
        (0, 0),
        (1, 1),
    ]
    with pytest.raises(ValueError, match="anchor_mode must be one of"):
        select_pairs(log_p, na, nb, None, None, threshold=0.2, anchors=[(0, 0)], anchor_mode="some")
    with pytest.raises(ValueError, match="one-to-one"):
        select_pairs(log_p, na, nb, None, None, threshold=0.2, anchors=[(0, 0), (1, 0)])


def _observation(centres_mm: list[tuple[float, float, float]], day: int):
    import datetime as dt

    from smallcrop_pipelines.fruitlets.association import CaptureObservation
    from smallcrop_pipelines.fruitlets.detections import FruitletDetection

    dets = [FruitletDetection(np.ones((3, 3), bool), (10 * k, 0), 0.9, True) for k in range(len(centres_mm))]
    return CaptureObservation(
        day=dt.date(2024, 5, day),
        capture="c",
        tag_id=1,
        detections=dets,
        centres_tag_m=np.array(centres_mm, dtype=float) / 1000.0,
    )


def test_the_matcher_anchors_tight_hungarian_pairs_and_the_network_matches_what_the_gate_misses():
    from smallcrop_pipelines.association.gnn import AttentionalAssociationNet, GNNConfig
    from smallcrop_pipelines.association.inference import GNNMatcher
    from smallcrop_pipelines.fruitlets.association import hungarian_match

    # fruit 0 stayed (1 mm: inside the 4 mm anchor gate); fruit 1 swung 10 mm (outside even the
    # Hungarian baseline's 8 mm gate); fruit 2 of the earlier capture fell off
    previous = _observation([(0, 0, 0), (12, 0, 0), (0, 15, 0)], 18)
    current = _observation([(1, 0, 0), (22, 0, 0)], 21)
    na, nb = nodes([True, True, True]), nodes([True, True])
    # the network is wrong about fruit 0 (pairs it with fruit 1's detection) and would pair fruit 1
    log_p = log_p_of({(1, 2): 0.7, (2, 2): 0.5, (3, 1): 0.1}, 4, 3)
    matcher = GNNMatcher(AttentionalAssociationNet(GNNConfig(dim=32, heads=4, layers=2)), anchor_gate_m=0.004)
    matcher.nodes = lambda obs: na if obs is previous else nb
    matcher.log_assignment = lambda a, b: (log_p, na, nb)

    assert hungarian_match(previous, current) == [(0, 0)]  # the baseline misses fruit 1
    assert matcher.match(previous, current, anchor_gate_m=0.0) == [(0, 1)]  # the network alone: wrong
    assert matcher.anchors(previous, current, 0.004) == [(0, 0)]
    assert matcher.match(previous, current) == [(0, 0), (1, 1)]  # both right
    assert matcher.match(previous, current, anchor_mode="veto") == []


def test_the_matcher_can_pair_what_the_network_leaves_by_reprojection():
    from smallcrop_pipelines.association.gnn import AttentionalAssociationNet, GNNConfig
    from smallcrop_pipelines.association.inference import GNNMatcher
    from smallcrop_pipelines.fruitlets.association import CaptureObservation
    from tests.fruitlets.test_association import _seen

    # fruit 1 has no depth in the later capture and the network leaves it unmatched
    previous = _seen(0, "a", [[0, 0, 0], [0.02, 0, 0]], [1.0, 1.0])
    current = _seen(2, "b", [[0, 0, 0], [0.02, 0, 0]], [1.0, 0.0])
    current = CaptureObservation(**{**current.__dict__, "centres_tag_m": np.array([[0, 0, 0], [np.nan] * 3])})
    na, nb = nodes([True, True]), nodes([True, True])
    log_p = log_p_of({(1, 1): 0.9, (2, 3): 0.9, (3, 2): 0.9}, 3, 3)
    matcher = GNNMatcher(AttentionalAssociationNet(GNNConfig(dim=32, heads=4, layers=2)))
    matcher.nodes = lambda obs: na if obs is previous else nb
    matcher.log_assignment = lambda a, b: (log_p, na, nb)
    assert matcher.match(previous, current) == [(0, 0)]
    assert matcher.match(previous, current, reprojection_tolerance=1.0) == [(0, 0), (1, 1)]
    matcher.reprojection_tolerance = 1.0
    assert matcher.match(previous, current) == [(0, 0), (1, 1)]
    assert matcher.match(previous, current, reprojection_tolerance=None) == [(0, 0)]


def test_with_fill_anchors_the_reprojection_stage_runs_before_the_network():
    from smallcrop_pipelines.fruitlets.association import CaptureObservation
    from tests.fruitlets.test_association import _seen

    # fruit 1 has no depth in the later capture; a third detection there (10 mm from fruit 1, a
    # neighbour come into view) is what the network wrongly pairs fruit 1 with
    previous = _seen(0, "a", [[0, 0, 0], [0.02, 0, 0]], [1.0, 1.0])
    current = _seen(2, "b", [[0, 0, 0], [0.02, 0, 0], [0.03, 0, 0]], [1.0, 0.0, 1.0])
    current = CaptureObservation(
        **{**current.__dict__, "centres_tag_m": np.array([[0, 0, 0], [np.nan] * 3, [0.03, 0, 0]])}
    )
    na, nb = nodes([True, True]), nodes([True, True, True])
    log_p = log_p_of({(1, 1): 0.9, (2, 3): 0.9, (3, 2): 0.9}, 3, 4)
    matcher = _baseline_then_network(previous, na, nb, log_p)
    # the baseline's two stages first: fruit 0 in 3-D, fruit 1 where its centre projects
    assert matcher.anchors(previous, current, 0.008, 2.0) == [(0, 0), (1, 1)]
    assert matcher.match(previous, current) == [(0, 0), (1, 1)]
    # the network first (no anchors): its wrong pair takes fruit 1, the stage after finds nothing
    assert matcher.match(previous, current, anchor_gate_m=0.0) == [(0, 0), (1, 2)]
    # veto anchors are the 3-D pairs alone; the stage runs after the network
    assert matcher.match(previous, current, anchor_mode="veto") == [(0, 0), (1, 2)]


def test_the_network_is_not_run_when_the_anchors_hold_every_detection_of_a_capture():
    from smallcrop_pipelines.association.gnn import AttentionalAssociationNet, GNNConfig
    from smallcrop_pipelines.association.inference import GNNMatcher

    previous = _observation([(0, 0, 0), (12, 0, 0)], 18)
    current = _observation([(1, 0, 0), (12, 5, 0), (30, 0, 0)], 21)  # a third fruit came into view
    na, nb = nodes([True, True]), nodes([True, True, True])
    matcher = GNNMatcher(AttentionalAssociationNet(GNNConfig(dim=32, heads=4, layers=2)), anchor_gate_m=0.008)
    matcher.nodes = lambda obs: na if obs is previous else nb

    def network(a, b):
        raise AssertionError("the network ran")

    matcher.log_assignment = network
    assert matcher.match(previous, current) == [(0, 0), (1, 1)]
    # with tight anchors fruit 1 (5 mm) is left over: the network is asked
    with pytest.raises(AssertionError, match="the network ran"):
        matcher.match(previous, current, anchor_gate_m=0.004, gate_m=0.03)


def test_the_ray_stage_pairs_what_the_network_and_the_anchors_left_after_the_network():
    from smallcrop_pipelines.fruitlets.association import CaptureObservation
    from tests.fruitlets.test_association import _seen

    # fruit 1 has no depth in either capture; the later one looks from 30 degrees to the side
    th = np.radians(30)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(th), 0, np.sin(th)], [0, 1, 0], [-np.sin(th), 0, np.cos(th)]]
    T[:3, 3] = [0, 0, 0.25]
    fruit = [0.015, 0.005, 0.004]
    previous = _seen(0, "a", [[0, 0, 0], fruit], [1.0, 0.0])
    current = _seen(3, "b", [[0.0005, 0, 0], fruit], [1.0, 0.0], T=T)
    no_depth = np.array([[0, 0, 0], [np.nan] * 3])
    previous = CaptureObservation(**{**previous.__dict__, "centres_tag_m": no_depth})
    current = CaptureObservation(
        **{**current.__dict__, "centres_tag_m": no_depth + [[0.0005, 0, 0], [0, 0, 0]]}
    )
    na, nb = nodes([True, True]), nodes([True, True])
    # the network sends fruit 1 to the dustbin: the anchors hold fruit 0 only, the ray stage adds 1
    matcher = _baseline_then_network(previous, na, nb, log_p_of({(1, 1): 0.9}, 3, 3))
    assert matcher.anchors(previous, current, 0.008, 2.0) == [(0, 0)]
    assert matcher.match(previous, current) == [(0, 0), (1, 1)]
    assert matcher.match(previous, current, reprojection_tolerance=None) == [(0, 0)]


def _baseline_then_network(previous, na, nb, log_p):
    """A small untrained matcher set up as the default combination (8 mm anchors with the
    reprojection stage, the network within 15 mm), whose network returns ``log_p`` on ``na``, ``nb``."""
    from smallcrop_pipelines.association.gnn import AttentionalAssociationNet, GNNConfig
    from smallcrop_pipelines.association.inference import GNNMatcher

    matcher = GNNMatcher(
        AttentionalAssociationNet(GNNConfig(dim=32, heads=4, layers=2)),
        gate_m=0.015,
        anchor_gate_m=0.008,
        reprojection_tolerance=2.0,
    )
    matcher.nodes = lambda obs: na if obs is previous else nb
    matcher.log_assignment = lambda a, b: (log_p, na, nb)
    return matcher
