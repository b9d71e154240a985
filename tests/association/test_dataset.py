"""Training data pieces: truth partners, the block-matcher faults, records on disk, simulator levels,
and the node features of a rendered capture."""

import numpy as np
import pytest

from smallcrop_pipelines.association.dataset import (
    HARD_LEVELS,
    DetectionNoise,
    load_records,
    noisy_disparity,
    record_from_labelled,
    save_records,
    season_specs,
    training_pairs,
    truth_partners,
)
from smallcrop_pipelines.association.features import Augment, observation_nodes
from smallcrop_pipelines.association.gnn import GNNConfig
from smallcrop_pipelines.capture.rig import StereoRig


def test_truth_partners_cover_target_fruitlets_only():
    fruit_a, target_a = np.array([5, 6, 7, 8]), np.array([True, True, False, True])
    fruit_b, target_b = np.array([7, 6, 9, 5]), np.array([False, True, True, True])
    matches, ua, ub = truth_partners(fruit_a, target_a, fruit_b, target_b)
    assert matches == [(0, 3), (1, 1)] and ua == [3] and ub == [2]


def test_noisy_disparity_has_noise_holes_at_edges_and_stays_close():
    rig = StereoRig(320, 240, 300.0, 300.0, 160.0, 120.0, 160.0, 0.06)
    depth = np.full((240, 320), 0.3, dtype=np.float32)
    depth[80:160, 100:200] = 0.2  # a near box: depth edges
    disp = noisy_disparity(depth, rig, np.random.default_rng(0), DetectionNoise(blotch_fraction=(0.05, 0.05)))
    truth = 300.0 * 0.06 / depth
    ok = np.isfinite(disp)
    assert 0.8 < ok.mean() < 0.97
    assert not ok[80, 150] and not ok[120, 100]  # the edge band
    assert np.median(np.abs(disp[ok] - truth[ok])) < 0.1


def test_season_specs_carry_the_simulator_levels_explicitly():
    from smallcrop_pipelines.sim import season

    specs = season_specs(1, 3, level_cycle=("default", "hard"))
    assert specs[0].levels == season.DEFAULT_LEVELS == season.SeasonLevels()
    assert specs[1].levels == HARD_LEVELS and specs[2].levels == season.DEFAULT_LEVELS
    assert specs[0].key() != specs[2].key()  # other seed
    assert season.DEFAULT_LEVELS.fruit_move_std_m == season.FRUIT_MOVE_STD_M  # nothing is patched


def test_records_round_trip_and_give_the_features_of_the_full_capture(labelled_captures, tmp_path):
    cfg = GNNConfig()
    recs = [record_from_labelled(lab, "4242") for lab in labelled_captures]
    save_records(tmp_path / "s.npz", recs, {"seed": 4242})
    back, meta = load_records(tmp_path / "s.npz")
    assert meta == {"seed": 4242} and training_pairs(back) == [(0, 1)]
    for lab, rec in zip(labelled_captures, back, strict=True):
        full = observation_nodes(lab.obs, config=cfg)
        cropped = rec.nodes(cfg)
        np.testing.assert_array_equal(full.detection, cropped.detection)
        # the record keeps the masks as one label map: where two (dilated) masks overlap, one loses
        # the shared pixels; everything else is the same
        np.testing.assert_allclose(full.positional[:, [0, 2, 3]], cropped.positional[:, [0, 2, 3]], atol=1e-4)
        assert np.abs(full.positional[:, 1] - cropped.positional[:, 1]).mean() < 2e-3
        np.testing.assert_allclose(full.visual, cropped.visual, atol=1e-5)
        np.testing.assert_allclose(full.centre, cropped.centre, atol=1e-5)


def test_features_are_normalised_by_the_tag_and_flip_mirrors_x(labelled_captures):
    cfg = GNNConfig()
    obs = labelled_captures[0].obs
    nodes = observation_nodes(obs, config=cfg)
    assert nodes.visual.shape == (len(obs.detections) + 1, 3, 32, 32)
    assert nodes.positional.shape == (len(obs.detections) + 1, 4, 64, 64)
    assert nodes.tag.tolist() == [1.0] + [0.0] * len(obs.detections)
    tag_xy = nodes.positional[0, 2:].mean(axis=(1, 2))
    assert np.all(np.abs(tag_xy) < 0.05)  # the tag sits at the origin of its own frame
    flipped = observation_nodes(obs, config=cfg, augment=Augment(flip=True))
    np.testing.assert_allclose(flipped.positional[:, 2], -nodes.positional[:, 2, :, ::-1], atol=1e-6)
    np.testing.assert_allclose(flipped.positional[:, 3], nodes.positional[:, 3, :, ::-1], atol=1e-6)
    np.testing.assert_allclose(flipped.centre[:, 0], -nodes.centre[:, 0])


@pytest.mark.parametrize("missing", ["image"])
def test_observation_without_pixels_is_refused(labelled_captures, missing):
    import dataclasses

    obs = dataclasses.replace(labelled_captures[0].obs, **{missing: None})
    with pytest.raises(ValueError, match="needs the capture's image"):
        observation_nodes(obs, config=GNNConfig())


def test_a_capture_without_detections_still_makes_a_training_pair(labelled_captures):
    import dataclasses

    from smallcrop_pipelines.association.dataset import LabelledCapture
    from smallcrop_pipelines.association.train import TrainConfig, make_sample

    lab = labelled_captures[0]
    empty_obs = dataclasses.replace(
        lab.obs, detections=[], centres_tag_m=np.zeros((0, 3)), depth_support=None
    )
    empty = record_from_labelled(LabelledCapture(empty_obs, np.zeros(0, np.int64), np.zeros(0, bool)), "x")
    other = record_from_labelled(labelled_captures[1], "x")
    for rng in (None, np.random.default_rng(0)):
        s = make_sample(empty, other, GNNConfig(), TrainConfig(), rng)
        assert len(s.a) == 1 and s.labels.matches == () and s.labels.unmatched_a == ()
        assert len(s.labels.unmatched_b) == int(s.target_b.sum())


def test_realistic_detector_faults_add_false_positives_and_wrong_classes_reproducibly():
    """The training faults (REALISTIC_NOISE): false positives with fresh ids and no target flag,
    part of the cluster classified out of it, scores in the classical detector's range; the same
    seed gives the same detections; the light model is unchanged (no extra random draws)."""
    from smallcrop_pipelines.association.dataset import (
        NOISE_MODELS,
        REALISTIC_NOISE,
        SeasonSpec,
        labelled_season,
    )

    assert not DetectionNoise().realistic and REALISTIC_NOISE.realistic
    assert NOISE_MODELS["light"] == DetectionNoise()
    heavy = DetectionNoise(
        false_positives=(4.0, 4.0), p_part_flip=1.0, part_flip_share=(0.5, 0.5), score_mean_range=(0.5, 0.6)
    )
    spec = SeasonSpec(seed=4243, n_clusters=2, days=("2024-05-18",), width=640, height=480, noise=heavy)
    caps = list(labelled_season(spec))
    again = list(labelled_season(spec))
    fp = np.concatenate([c.fruit_id < 0 for c in caps])
    target = np.concatenate([c.target for c in caps])
    assert fp.sum() >= 2 and not np.any(target[fp])
    assert len({int(f) for c in caps for f in c.fruit_id}) == sum(len(c.fruit_id) for c in caps)  # ids unique
    in_cluster = np.array([d.in_cluster for c in caps for d in c.obs.detections])
    assert np.any(target & ~in_cluster)  # part of a cluster out of it
    scores = np.array([d.score for c in caps for d in c.obs.detections])
    assert np.all((scores >= 0.35) & (scores <= 1.0)) and scores.mean() < 0.7
    for a, b in zip(caps, again, strict=True):
        np.testing.assert_array_equal(a.fruit_id, b.fruit_id)
        assert [d.score for d in a.obs.detections] == [d.score for d in b.obs.detections]
    # every detection has a centre in the tag frame or none, never garbage
    for c in caps:
        ok = np.isfinite(c.obs.centres_tag_m).all(axis=1)
        assert np.all(np.abs(c.obs.centres_tag_m[ok]) < 0.5)


def test_mixed_detector_faults_choose_a_model_per_capture_reproducibly():
    """``detector_faults: mixed`` (NoiseMix): each capture takes one model, chosen by a generator of
    its own seeded by the season; the same season gives the same choice and detections."""
    from smallcrop_pipelines.association.dataset import (
        MIXED_NOISE,
        NOISE_MODELS,
        REALISTIC_NOISE,
        NoiseMix,
        SeasonSpec,
        labelled_season,
    )

    assert NOISE_MODELS["mixed"] == MIXED_NOISE and MIXED_NOISE.models == (DetectionNoise(), REALISTIC_NOISE)
    with pytest.raises(ValueError):
        NoiseMix(())
    with pytest.raises(ValueError):
        NoiseMix((DetectionNoise(),), weights=(1.0, 2.0))
    picks = [MIXED_NOISE.pick(np.random.default_rng([1, k])) for k in range(40)]
    assert DetectionNoise() in picks and REALISTIC_NOISE in picks
    assert NoiseMix((REALISTIC_NOISE,), weights=(1.0,)).pick(np.random.default_rng(0)) == REALISTIC_NOISE

    heavy = DetectionNoise(false_positives=(6.0, 6.0))
    mix = NoiseMix((DetectionNoise(), heavy))
    base = dict(seed=4244, n_clusters=2, days=("2024-05-18", "2024-05-21"), width=640, height=480)
    spec = SeasonSpec(**base, noise=mix)
    assert spec.key() not in (SeasonSpec(**base).key(), SeasonSpec(**base, noise=heavy).key())
    caps = list(labelled_season(spec))
    chooser = np.random.default_rng([4244, 78])
    chosen = [mix.pick(chooser) for _ in caps]  # every capture's tag is found at this seed
    assert heavy in chosen and DetectionNoise() in chosen
    for cap, noise in zip(caps, chosen, strict=True):
        has_fp = bool(np.any(cap.fruit_id < 0))
        assert has_fp == (noise == heavy)
    again = list(labelled_season(spec))
    for a, b in zip(caps, again, strict=True):
        np.testing.assert_array_equal(a.fruit_id, b.fruit_id)
