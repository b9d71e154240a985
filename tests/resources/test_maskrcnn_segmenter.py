"""The ``maskrcnn`` segmentation backend as a Dagster resource: loading, segmenting, describing."""

import hashlib

import dagster as dg
import numpy as np
import pytest
import torch

from smallcrop_pipelines.capture.rig import StereoRig
from smallcrop_pipelines.errors import InputError
from smallcrop_pipelines.fruitlets.detections import FruitletDetection
from smallcrop_pipelines.fruitlets.tags import TagDetection, tag_mask
from smallcrop_pipelines.resources.segmentation import FruitletSegmenter, MaskRCNNSegmenter
from smallcrop_pipelines.segmentation import maskrcnn as mr
from tests.segmentation.disks import ARCH, H, W, disk_samples, trained_disk_model

RIG = StereoRig(W, H, 150.0, 150.0, W / 2, H / 2, W / 2, 0.06)


def square_tag(cx: float, cy: float, half: float) -> TagDetection:
    corners = np.array(
        [[cx - half, cy + half], [cx + half, cy + half], [cx + half, cy - half], [cx - half, cy - half]]
    )
    return TagDetection(5, corners, np.array([cx, cy]), 0, 60.0)


FAR_TAG = square_tag(W - 6, 6, 3)  # in a corner, away from the disks


@pytest.fixture
def weights(tmp_path):
    path = tmp_path / "seg.pt"
    mr.save_weights(trained_disk_model().model, ARCH, path)
    return path


def test_segment_returns_the_networks_disjoint_detections(weights):
    seg = MaskRCNNSegmenter(weights_path=str(weights), score_threshold=0.3, device="cpu")
    assert isinstance(seg, FruitletSegmenter)
    sample = disk_samples(1, seed=77)[0]
    disparity = np.full((H, W), 20.0, dtype=np.float32)
    dets = seg.segment(sample.image, disparity, RIG, FAR_TAG)
    expected = mr.predict(
        trained_disk_model().model, sample.image, score_threshold=0.3, exclude=tag_mask(FAR_TAG, (H, W))
    )
    assert len(dets) == len(expected) >= len(sample.masks) - 1 >= 1
    for d, e in zip(dets, expected, strict=True):
        assert isinstance(d, FruitletDetection) and d.score >= 0.3
        assert (d.score, d.origin, d.in_cluster) == (e.score, e.origin, e.in_cluster)
        np.testing.assert_array_equal(d.mask, e.mask)
    # a stricter threshold keeps a subset
    strict = MaskRCNNSegmenter(weights_path=str(weights), score_threshold=0.9, device="cpu")
    assert all(d.score >= 0.9 for d in strict.segment(sample.image, disparity, RIG, FAR_TAG))


def test_a_region_is_segmented_on_the_whole_image_and_keeps_what_is_centred_in_it(weights):
    """The network resizes its input to a fixed size: the right view's region is not cropped (the
    fruit would look larger than the network learned them), the whole image is segmented."""
    seg = MaskRCNNSegmenter(weights_path=str(weights), score_threshold=0.3, device="cpu")
    sample = disk_samples(1, seed=77)[0]
    disparity = np.full((H, W), 20.0, dtype=np.float32)
    every = seg.segment(sample.image, disparity, RIG, FAR_TAG)
    x0, y0, x1, y1 = every[0].box_xyxy
    region = (int(x0), int(y0), int(x1) + 1, int(y1) + 1)
    inside = seg.segment_region(sample.image, disparity, RIG, FAR_TAG, region)
    assert 1 <= len(inside) < len(every) or len(every) == 1
    assert inside[0].origin == every[0].origin and inside[0].mask.shape == every[0].mask.shape
    assert seg.segment_region(sample.image, disparity, RIG, FAR_TAG, (0, 0, 1, 1)) == []


def test_tag_pixels_are_never_in_a_mask(weights):
    seg = MaskRCNNSegmenter(weights_path=str(weights), score_threshold=0.3, device="cpu")
    sample = disk_samples(1, seed=77)[0]
    disparity = np.zeros((H, W), dtype=np.float32)
    free = seg.segment(sample.image, disparity, RIG, FAR_TAG)
    # a tag over the best detection's centre: no mask may keep the tag's pixels
    x0, y0, x1, y1 = free[0].box_xyxy
    tag = square_tag((x0 + x1) / 2, (y0 + y1) / 2, (x1 - x0) / 4)
    covered = tag_mask(tag, (H, W))
    assert (free[0].full_mask((H, W)) & covered).any()
    for d in seg.segment(sample.image, disparity, RIG, tag):
        assert not (d.full_mask((H, W)) & covered).any()


def test_describe_names_the_backend_file_checksum_and_device(weights):
    info = MaskRCNNSegmenter(weights_path=str(weights)).describe()
    assert info["name"] == "maskrcnn" and info["weights_path"] == str(weights)
    assert info["sha256"] == hashlib.sha256(weights.read_bytes()).hexdigest()
    assert info["device"] == ("cuda:0" if torch.cuda.is_available() else "cpu")  # device "auto"
    assert info["arch"] == ARCH.to_dict() and info["score_threshold"] == 0.5


def test_weights_load_once_per_run(weights, monkeypatch):
    calls = []
    real = mr.load_weights

    def counting(path, **kwargs):
        calls.append(path)
        return real(path, **kwargs)

    monkeypatch.setattr(mr, "load_weights", counting)
    sample = disk_samples(1, seed=3)[0]

    @dg.asset
    def segmented(segmenter: FruitletSegmenter) -> dg.MaterializeResult:
        disparity = np.zeros((H, W), dtype=np.float32)
        n = [len(segmenter.segment(sample.image, disparity, RIG, FAR_TAG)) for _ in range(3)]
        return dg.MaterializeResult(metadata={"n": n[0], "backend": segmenter.describe()["name"]})

    seg = MaskRCNNSegmenter(weights_path=str(weights), score_threshold=0.3, device="cpu")
    result = dg.materialize([segmented], resources={"segmenter": seg})
    assert result.success and len(calls) == 1
    md = result.asset_materializations_for_node("segmented")[0].metadata
    assert md["backend"].value == "maskrcnn" and md["n"].value >= 1


def test_bad_weights_and_inputs(tmp_path, weights):
    missing = MaskRCNNSegmenter(weights_path=str(tmp_path / "none.pt"))
    with pytest.raises(InputError, match="not found") as err:
        missing.setup_for_execution(dg.build_init_resource_context())
    assert err.value.path == str(tmp_path / "none.pt")
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(weights.read_bytes()[:1000])
    with pytest.raises(InputError) as err:
        MaskRCNNSegmenter(weights_path=str(corrupt)).segment(
            np.zeros((H, W, 3), np.uint8), np.zeros((H, W), np.float32), RIG, FAR_TAG
        )
    assert err.value.path == str(corrupt)
    seg = MaskRCNNSegmenter(weights_path=str(weights), device="cpu")
    with pytest.raises(ValueError, match="rig's"):
        seg.segment(np.zeros((H + 1, W, 3), np.uint8), np.zeros((H + 1, W), np.float32), RIG, FAR_TAG)
    with pytest.raises(ValueError, match="uint8 RGB"):
        seg.segment(np.zeros((H, W), np.uint8), np.zeros((H, W), np.float32), RIG, FAR_TAG)
