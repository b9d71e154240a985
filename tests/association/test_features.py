"""Node features of a capture read as a crop (the pipeline's ``fruitlet_tracks`` reads only the
part of a capture the gnn looks at) are those of the whole capture."""

import datetime as dt

import cv2
import numpy as np
import pytest

from smallcrop_pipelines.association.features import node_window, observation_nodes
from smallcrop_pipelines.association.gnn import GNNConfig
from smallcrop_pipelines.capture.rig import StereoRig
from smallcrop_pipelines.fruitlets.association import CaptureObservation
from smallcrop_pipelines.fruitlets.detections import FruitletDetection
from smallcrop_pipelines.fruitlets.tags import TagDetection


def _detection(shape, centre, axes, score=0.8, in_cluster=True) -> FruitletDetection:
    full = np.zeros(shape, np.uint8)
    cv2.ellipse(full, centre, axes, 20.0, 0, 360, 1, -1)
    return FruitletDetection.from_full_mask(full.astype(bool), score, in_cluster)


def _capture(width: int, height: int, near_edge: bool) -> CaptureObservation:
    rng = np.random.default_rng(width)
    image = cv2.GaussianBlur(rng.integers(0, 255, (height, width, 3), dtype=np.uint8), (5, 5), 0)
    disparity = (40 + rng.normal(size=(height, width))).astype(np.float32)
    disparity[rng.random((height, width)) < 0.2] = np.nan
    s = width / 1440
    cx, cy = (int(60 * s), int(500 * s)) if near_edge else (int(700 * s), int(520 * s))
    dets = [
        _detection((height, width), (cx + int(dx * s), cy + int(dy * s)), (int(30 * s), int(26 * s)))
        for dx, dy in [(0, 0), (70, 10), (20, -80)]
    ]
    dets.append(
        _detection(
            (height, width), (cx + int(40 * s), cy + int(90 * s)), (int(20 * s), int(18 * s)), 0.6, False
        )
    )
    t = np.array([cx + 150 * s, cy - 40 * s])
    half = 25 * s
    corners = t + np.array([[-half, half], [half, half], [half, -half], [-half, -half]])
    tag = TagDetection(3, corners, t, 0, 80.0)
    rig = StereoRig(width, height, 1400.0 * s, 1400.0 * s, width / 2, height / 2, width / 2, 0.06)
    return CaptureObservation(
        day=dt.date(2024, 5, 18),
        capture="c000",
        tag_id=3,
        detections=dets,
        centres_tag_m=rng.normal(scale=0.01, size=(len(dets), 3)),
        tag=tag,
        image=image,
        disparity=disparity,
        rig=rig,
    )


@pytest.mark.parametrize(
    "width,height,near_edge", [(1440, 1080, False), (1440, 1080, True), (640, 480, False)]
)
def test_the_features_of_the_node_window_crop_are_those_of_the_whole_capture(width, height, near_edge):
    """At 1440 px the visual crops are reduced to the 640 px working width (the reduction's border
    included), at 640 px not; near the image's edge the window is cut by it."""
    whole = _capture(width, height, near_edge)
    config = GNNConfig()
    x0, y0, x1, y1 = node_window(
        whole.detections, whole.tag, (height, width), margin=max(2.5, config.visual_context)
    )
    assert (x1 - x0) * (y1 - y0) < 0.5 * width * height  # a real crop
    if near_edge:
        assert x0 == 0
    crop = CaptureObservation(
        **{
            **{
                f: getattr(whole, f)
                for f in ("day", "capture", "tag_id", "detections", "centres_tag_m", "tag", "rig")
            },
            "image": np.ascontiguousarray(whole.image[y0:y1, x0:x1]),
            "disparity": np.ascontiguousarray(whole.disparity[y0:y1, x0:x1]),
            "pixel_offset": (x0, y0),
        }
    )
    a, b = observation_nodes(whole, config=config), observation_nodes(crop, config=config)
    for field in ("visual", "positional", "score", "tag", "centre", "detection", "in_cluster"):
        assert np.array_equal(getattr(a, field), getattr(b, field)), field
    assert a.visual.any() and a.positional[:, 0].any()  # features were computed, not zeros
    assert np.array_equal(whole.weak_depth(), crop.weak_depth())
    # detections and the tag stay in the capture's pixels; the crop's are shifted
    assert crop.detections[0] is whole.detections[0]
    assert crop.pixel_detections()[0].origin == (
        whole.detections[0].origin[0] - x0,
        whole.detections[0].origin[1] - y0,
    )
    assert np.allclose(crop.pixel_tag().center_px, whole.tag.center_px - [x0, y0])


def test_node_window_without_nodes_is_the_whole_capture():
    assert node_window([], None, (480, 640)) == (0, 0, 640, 480)


def test_a_cropped_observation_without_its_rig_is_refused():
    import dataclasses

    whole = _capture(640, 480, False)
    crop = dataclasses.replace(
        whole,
        image=whole.image[10:, 20:],
        disparity=whole.disparity[10:, 20:],
        rig=None,
        pixel_offset=(20, 10),
    )
    with pytest.raises(ValueError, match="needs the rig"):
        observation_nodes(crop, config=GNNConfig())


@pytest.mark.parametrize("n", [*range(1, 12), 4095, 4096])
def test_the_box_median_is_numpys(n):
    from smallcrop_pipelines.association.features import _median

    rng = np.random.default_rng(n)
    for dtype in (np.float32, np.float64):
        values = (rng.standard_normal(n) * 7).astype(dtype)
        if n > 4:
            values[:3] = values[3]  # ties at any place
        assert _median(values) == float(np.median(values))


def test_positional_channels_follow_their_definition():
    """Channel 0: the disparity relative to the tag's, invalid pixels filled with the box's median of
    the valid ones; channels 2, 3: each sample point's position in the tag frame (4 tag sides)."""
    from smallcrop_pipelines.association.features import (
        DISPARITY_GAIN,
        POSITION_UNIT_SIDES,
        _affine,
        reference_disparity,
    )

    obs = _capture(640, 480, False)
    obs.disparity[:, : obs.detections[1].origin[0] + 8] = 41.0  # the first box wholly valid
    nodes = observation_nodes(obs, config=GNNConfig())
    P = nodes.positional.shape[-1]
    d_ref = reference_disparity(obs.disparity, obs.tag, obs.detections)
    tag = obs.tag
    ex = (tag.corners_px[1] + tag.corners_px[2]) - (tag.corners_px[0] + tag.corners_px[3])
    ex /= np.linalg.norm(ex)
    ey = np.array([-ex[1], ex[0]])
    filled = 0
    for k, det in enumerate(obs.detections):
        box = det.box_xyxy
        channel = nodes.positional[1 + k]  # node 0 is the tag
        sampled = cv2.warpAffine(
            obs.disparity,
            _affine(box, P),
            (P, P),
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=np.nan,
        )
        rel = (sampled / d_ref - 1.0) * DISPARITY_GAIN
        ok = np.isfinite(rel)
        assert np.allclose(channel[0][ok], np.clip(rel[ok], -5, 5), atol=1e-6)
        if not ok.all():
            filled += 1
            assert np.allclose(channel[0][~ok], np.median(rel[ok]), atol=1e-6)
        i, j = 17, 40  # one sample point: row i, column j
        x = box[0] + (j + 0.5) / P * (box[2] - box[0]) - 0.5
        y = box[1] + (i + 0.5) / P * (box[3] - box[1]) - 0.5
        offset = np.array([x, y]) - tag.center_px
        unit = tag.side_px * POSITION_UNIT_SIDES
        assert np.allclose(channel[2:, i, j], [offset @ ex / unit, offset @ ey / unit], atol=1e-5)
    assert 0 < filled < len(obs.detections)  # boxes with and without invalid pixels
