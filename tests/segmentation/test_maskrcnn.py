"""The Mask R-CNN backend's core: no downloads, training lowers the loss, predictions, weight files."""

import hashlib
import io

import numpy as np
import pytest
import torch

from smallcrop_pipelines.errors import InputError
from smallcrop_pipelines.fruitlets.detections import FruitletDetection
from smallcrop_pipelines.segmentation import maskrcnn as mr
from smallcrop_pipelines.segmentation.evaluate import match_detections, total
from tests.segmentation.disks import ARCH, disk_samples, trained_disk_model


@pytest.fixture
def no_downloads(monkeypatch):
    """Any attempt to fetch weights fails the test."""
    import torchvision.models._api as api

    def refuse(*args, **kwargs):
        raise AssertionError("a download of weights was attempted")

    monkeypatch.setattr(torch.hub, "load_state_dict_from_url", refuse)
    monkeypatch.setattr(api.WeightsEnum, "get_state_dict", refuse)


def test_models_build_without_downloading_anything(no_downloads):
    from torchvision.models.detection import MaskRCNN

    small = mr.build_model(mr.MaskRCNNArch())
    assert isinstance(small, MaskRCNN)
    assert small.roi_heads.box_predictor.cls_score.out_features == mr.NUM_CLASSES
    assert small.roi_heads.mask_predictor.mask_fcn_logits.out_channels == mr.NUM_CLASSES
    assert sum(p.numel() for p in small.parameters()) < 3_000_000  # small enough for CPU training
    assert small.transform.min_size == (480,) and small.transform.max_size == 640
    assert [s[0] for s in small.rpn.anchor_generator.sizes] == [16, 32, 64]
    big = mr.build_model(mr.MaskRCNNArch(backbone="resnet50_fpn", anchor_sizes=(16, 32, 64, 128, 256)))
    assert big.roi_heads.box_predictor.cls_score.out_features == mr.NUM_CLASSES
    assert sum(p.numel() for p in big.parameters()) > 40_000_000


def test_architecture_is_checked_and_round_trips_through_json():
    arch = mr.MaskRCNNArch(min_size=200, max_size=300, anchor_sizes=[8, 16, 32])
    assert mr.MaskRCNNArch.from_dict(arch.to_dict()) == arch
    with pytest.raises(ValueError, match="one size per pyramid level"):
        mr.MaskRCNNArch(anchor_sizes=(16, 32))
    with pytest.raises(ValueError, match="backbone"):
        mr.MaskRCNNArch(backbone="vgg")
    with pytest.raises(ValueError, match="unknown architecture keys"):
        mr.MaskRCNNArch.from_dict({**arch.to_dict(), "colour": 1})


def test_a_few_training_steps_lower_the_loss():
    result = trained_disk_model()
    assert len(result.losses) == 40 and len(result.components) == 40
    assert set(result.components[0]) == {
        "loss_classifier",
        "loss_box_reg",
        "loss_mask",
        "loss_objectness",
        "loss_rpn_box_reg",
    }
    assert result.losses[0] == pytest.approx(sum(result.components[0].values()), rel=1e-5)
    first, last = np.mean(result.losses[:5]), np.mean(result.losses[-5:])
    assert last < 0.5 * first, (first, last)
    assert result.n_images == 8 and result.n_instances == sum(len(s.labels) for s in disk_samples(8, seed=0))
    assert not result.model.training


def test_predictions_are_disjoint_detections_that_find_the_disks():
    model = trained_disk_model().model
    counts = []
    for sample in disk_samples(4, seed=99):  # held out
        dets = mr.predict(model, sample.image, score_threshold=0.3)
        assert dets and all(isinstance(d, FruitletDetection) for d in dets)
        assert all(d.score >= 0.3 for d in dets)
        assert [d.score for d in dets] == sorted((d.score for d in dets), reverse=True)
        cover = np.zeros(sample.image.shape[:2], dtype=np.int32)
        for d in dets:
            cover += d.full_mask(cover.shape)
        assert cover.max() <= 1  # no pixel in two masks
        counts.append(match_detections(dets, sample.masks, sample.labels))
    summary = total(counts)
    assert summary.recall >= 0.8 and summary.precision >= 0.8, summary.to_dict()
    assert summary.class_accuracy >= 0.7, summary.to_dict()
    assert mr.predict(model, disk_samples(1, seed=5)[0].image, score_threshold=1.0) == []


def test_resolve_overlaps_lets_the_higher_score_win():
    yy, xx = np.mgrid[:40, :60]
    a = (xx - 20) ** 2 + (yy - 20) ** 2 <= 100
    b = (xx - 32) ** 2 + (yy - 20) ** 2 <= 100  # overlaps a
    dup = (xx - 21) ** 2 + (yy - 20) ** 2 <= 100  # almost a: a duplicate
    kept = mr.resolve_overlaps(np.stack([b, a, dup]), np.array([0.6, 0.9, 0.8]))
    assert [i for i, _ in kept] == [1, 0]  # a (0.9) first, then b; the duplicate is dropped
    np.testing.assert_array_equal(kept[0][1], a)
    np.testing.assert_array_equal(kept[1][1], b & ~a)
    exclude = np.zeros_like(a)
    exclude[:, :20] = True
    kept = mr.resolve_overlaps(np.stack([a]), np.array([0.9]), exclude=exclude, min_kept_fraction=0.3)
    np.testing.assert_array_equal(kept[0][1], a & ~exclude)
    assert mr.resolve_overlaps(np.stack([a]), np.array([0.9]), exclude=exclude, min_kept_fraction=0.6) == []


@pytest.fixture
def saved(tmp_path):
    result = trained_disk_model()
    path = tmp_path / "w" / "model.pt"
    sha = mr.save_weights(result.model, ARCH, path, extra={"note": "disks"})
    return result, path, sha


def test_save_load_round_trip_gives_identical_predictions(saved):
    result, path, sha = saved
    assert sha == hashlib.sha256(path.read_bytes()).hexdigest()
    loaded = mr.load_weights(path)
    assert loaded.arch == ARCH and loaded.file_sha256 == sha and loaded.extra == {"note": "disks"}
    image = disk_samples(1, seed=123)[0].image
    before = mr.predict(result.model, image, score_threshold=0.2)
    after = mr.predict(loaded.model, image, score_threshold=0.2)
    assert len(before) == len(after) > 0
    for x, y in zip(before, after, strict=True):
        assert x.score == y.score and x.in_cluster == y.in_cluster and x.origin == y.origin
        np.testing.assert_array_equal(x.mask, y.mask)


def _resave(path, payload):
    buf = io.BytesIO()
    torch.save(payload, buf)
    path.write_bytes(buf.getvalue())


def test_altered_content_fails_the_checksum(saved):
    _, path, _ = saved
    payload = torch.load(path, weights_only=True)
    name = next(iter(payload["state_dict"]))
    payload["state_dict"][name] = payload["state_dict"][name] + 1e-3  # recorded sha256 kept
    _resave(path, payload)
    with pytest.raises(InputError, match="checksum mismatch") as err:
        mr.load_weights(path)
    assert err.value.path == str(path) and err.value.field == "sha256"


def test_tensors_that_do_not_fit_the_architecture(saved):
    _, path, _ = saved
    payload = torch.load(path, weights_only=True)
    payload["state_dict"].pop(next(iter(payload["state_dict"])))
    payload["sha256"] = mr.content_sha256(ARCH, payload["state_dict"])  # consistent, but incomplete
    _resave(path, payload)
    with pytest.raises(InputError, match="does not fit") as err:
        mr.load_weights(path)
    assert err.value.field == "state_dict"


def test_missing_truncated_corrupt_and_foreign_files(saved, tmp_path):
    _, path, _ = saved
    data = path.read_bytes()
    with pytest.raises(InputError, match="not found") as err:
        mr.load_weights(tmp_path / "none.pt")
    assert err.value.path == str(tmp_path / "none.pt")
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="not a loadable") as err:
        mr.load_weights(path)
    assert err.value.path == str(path) and err.value.field is None
    path.write_bytes(b"\x00garbage" * 100)
    with pytest.raises(InputError, match="not a loadable"):
        mr.load_weights(path)
    flipped = bytearray(data)
    for k in range(len(data) // 3, len(data) // 3 + 64):  # inside the tensors' bytes
        flipped[k] ^= 0xFF
    path.write_bytes(bytes(flipped))
    with pytest.raises(InputError, match="checksum mismatch") as err:  # torch itself does not notice
        mr.load_weights(path)
    assert err.value.path == str(path) and err.value.field == "sha256"
    _resave(path, {"format": "something-else"})
    with pytest.raises(InputError, match="not a smallcrop Mask R-CNN") as err:
        mr.load_weights(path)
    assert err.value.field == "format"


class Payload:
    """An arbitrary object: unpickling it needs code, which weights_only loading refuses."""


def test_files_that_need_unpickling_code_are_refused(tmp_path):
    path = tmp_path / "evil.pt"
    _resave(path, {"format": mr.FORMAT, "object": Payload()})
    with pytest.raises(InputError, match="not a loadable"):
        mr.load_weights(path)


def test_train_rejects_empty_sets_and_bad_settings():
    with pytest.raises(ValueError, match="no training images"):
        mr.train([], arch=ARCH, settings=mr.TrainSettings(steps=1))
    with pytest.raises(ValueError, match="steps"):
        mr.TrainSettings(steps=0)


def test_crops_are_taken_at_the_networks_scale():
    import cv2

    sample = disk_samples(1, seed=4)[0]
    arch = mr.MaskRCNNArch(min_size=48, max_size=64)  # 96 x 128 images are shrunk by 0.5
    assert mr.network_scale(arch, 96, 128) == 0.5
    whole = mr.crop_sample(sample, arch, 200, np.random.default_rng(0))  # crop larger than the image
    assert whole.image.shape == (48, 64, 3) and len(whole.masks) == len(sample.masks)
    for m, full in zip(whole.masks, sample.masks, strict=True):
        np.testing.assert_array_equal(
            m, cv2.resize(full.astype(np.uint8), (64, 48), interpolation=cv2.INTER_NEAREST) > 0
        )
    rng = np.random.default_rng(1)
    for _ in range(5):
        crop = mr.crop_sample(sample, arch, 32, rng, p_centred=1.0)
        assert crop.image.shape == (32, 32, 3)
        assert len(crop.masks) >= 1 and crop.masks.shape[1:] == (32, 32)  # always around a disk
        assert set(crop.labels.tolist()) <= set(sample.labels.tolist())


def test_training_on_crops_restores_the_networks_resize():
    arch = mr.MaskRCNNArch(min_size=96, max_size=128)
    result = mr.train(
        disk_samples(2, seed=6), arch=arch, settings=mr.TrainSettings(steps=2, crop_px=64), device="cpu"
    )
    assert len(result.losses) == 2 and all(np.isfinite(result.losses))
    assert result.model.transform.min_size == (96,) and result.model.transform.max_size == 128
    with pytest.raises(ValueError, match="crop_px"):
        mr.TrainSettings(crop_px=8)
