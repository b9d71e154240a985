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
    with pytest.raises(ValueError, match="rule must be one of"):
        select_pairs(log_p, na, nb, None, None, threshold=0.2, rule="some")
