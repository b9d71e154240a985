"""The shipped default weights: checksum guard, identical captures, an empty capture, the resource."""

import dataclasses
import shutil

import numpy as np
import pytest

from smallcrop_pipelines.association import DEFAULT_WEIGHTS
from smallcrop_pipelines.association.inference import GNNMatcher, matcher_for
from smallcrop_pipelines.association.train import WeightsError, checksum_path, file_sha256, load_weights
from smallcrop_pipelines.fruitlets.association import build_tracks
from smallcrop_pipelines.resources.association import ASSOCIATION_BACKENDS, AttentionalAssociator


def test_shipped_weights_are_small_checked_and_load_with_weights_only():
    assert DEFAULT_WEIGHTS.is_file() and DEFAULT_WEIGHTS.stat().st_size < 5_000_000
    assert checksum_path(DEFAULT_WEIGHTS).read_text().split()[0] == file_sha256(DEFAULT_WEIGHTS)
    model, info = load_weights(DEFAULT_WEIGHTS)
    assert info["data"]["train_seeds"] and info["data"]["detector_faults"] == "mixed"
    assert model.config.centre_prior and model.config.centre_encoder
    # validation on light and realistic detector faults (false positives, wrong classes) mixed per capture
    assert info["final_val"]["matching_score"] > 0.85


def test_an_altered_or_unchecked_weights_file_is_refused(tmp_path):
    copy = tmp_path / "w.pt"
    shutil.copy(DEFAULT_WEIGHTS, copy)
    with pytest.raises(WeightsError, match="checksum file missing"):
        load_weights(copy)
    shutil.copy(checksum_path(DEFAULT_WEIGHTS), checksum_path(copy))
    load_weights(copy)
    data = bytearray(copy.read_bytes())
    data[len(data) // 2] ^= 0xFF
    copy.write_bytes(bytes(data))
    with pytest.raises(WeightsError, match="differs"):
        load_weights(copy)
    with pytest.raises(WeightsError, match="not found"):
        load_weights(tmp_path / "missing.pt")


def test_identical_captures_are_matched_perfectly(labelled_captures):
    """Every target-cluster fruitlet is matched to itself and to nothing else. (The loss covers the
    cluster's fruitlets only, as in the thesis, so pairs of other fruitlets are not learned.)"""
    matcher = matcher_for(DEFAULT_WEIGHTS, device="cpu")
    for cap in labelled_captures:
        obs = cap.obs
        twin = dataclasses.replace(obs)  # equal content, another object (no shared cache)
        pairs = matcher.match(obs, twin)
        target = {k for k in range(len(obs.detections)) if cap.target[k]}
        assert target and {(k, k) for k in target} <= set(pairs)
        assert all(i == j for i, j in pairs if i in target or j in target)


def test_against_an_empty_capture_everything_goes_to_the_dustbin(labelled_captures):
    matcher = GNNMatcher.load(DEFAULT_WEIGHTS, device="cpu")
    obs = labelled_captures[0].obs
    empty = dataclasses.replace(obs, detections=[], centres_tag_m=np.zeros((0, 3)), depth_support=None)
    for a, b in ((obs, empty), (empty, obs)):
        log_p, na, nb = matcher.log_assignment(a, b)
        p = np.exp(log_p)
        fruit_a, fruit_b = na.detection >= 0, nb.detection >= 0
        # a fruitlet's only place is the dustbin (Sinkhorn's row sums hold to ~1e-2 after T iterations)
        np.testing.assert_allclose(p[:-1][fruit_a, -1], 1.0, atol=1e-2)
        np.testing.assert_allclose(p[-1, :-1][fruit_b], 1.0, atol=1e-2)
        assert (
            p[:-1, :-1][fruit_a].max(initial=0.0) < 1e-3 and p[:-1, :-1][:, fruit_b].max(initial=0.0) < 1e-3
        )
        assert matcher.match(a, b) == []


@pytest.mark.parametrize("anchors", ["off", "fill"])
def test_the_gnn_resource_tracks_a_simulated_cluster(labelled_captures, anchors):
    assoc = ASSOCIATION_BACKENDS["gnn"](device="cpu", anchors=anchors)
    assert isinstance(assoc, AttentionalAssociator) and assoc.needs_pixels
    info = assoc.describe()
    assert info["name"] == "gnn" and info["sha256"] == file_sha256(DEFAULT_WEIGHTS)
    assert info["anchors"] == anchors
    first, second = labelled_captures
    tracks = build_tracks([second.obs, first.obs], assoc.match)
    fruit_track = {}
    for cap in (first, second):
        for k in range(len(cap.obs.detections)):
            fruit_track.setdefault(int(cap.fruit_id[k]), set()).add(tracks[(cap.obs.day, cap.obs.capture, k)])
    both = [
        f for f in fruit_track if f in set(first.fruit_id[first.target]) & set(second.fruit_id[second.target])
    ]
    assert both and all(len(fruit_track[f]) == 1 for f in both)  # each fruit seen on both days: one track


def test_the_inference_sinkhorn_gives_the_trained_assignment_on_real_scores(labelled_captures):
    """The numpy Sinkhorn used without gradients against torch's, on the shipped network's own
    scores (their spread is over 1000 on these captures, where a first, exp-domain version
    overflowed), every ordered pair of the fixture's captures and each capture with itself."""
    import torch

    from smallcrop_pipelines.association.inference import collate

    matcher = GNNMatcher.load(DEFAULT_WEIGHTS, device="cpu")
    nodes = [matcher.nodes(cap.obs) for cap in labelled_captures]
    for na in nodes:
        for nb in nodes:
            a, b = collate([na], matcher.device), collate([nb], matcher.device)
            with torch.no_grad():
                fast = matcher.model(a, b)
            with torch.enable_grad():
                slow = matcher.model(a, b).detach()
            assert torch.isfinite(fast).all()
            # torch iterates in float32: 50 iterations of it differ from float64 by ~1e-5
            assert torch.allclose(fast.exp(), slow.exp(), atol=2e-4)
            assert torch.equal(fast[0, :-1, :-1].argmax(dim=1), slow[0, :-1, :-1].argmax(dim=1))
