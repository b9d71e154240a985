"""Local features of a capture's nodes (thesis §5.2.4.3): numpy/OpenCV in, arrays out.

The nodes of a capture are its cluster tag (node 0, when the capture has one) and its fruitlet
detections (nodes 1..N in detection order). For every node:

* **visual descriptor**: the RGB crop of its box grown by ``visual_context``, at the working
  resolution (images wider than :data:`WORK_WIDTH_PX` are first reduced, area-averaged, so that
  full-resolution captures look like the simulated training captures), resized to ``V × V``;
* **positional descriptor** ``4 × P × P``: over the box, (0) the disparity relative to the tag's
  (``(d / d_tag - 1) * 5``; invalid pixels take the box's median), (1) the segmentation (the
  detection's mask, or the tag's quad), (2, 3) the x and y pixel locations expressed in the
  tag's image frame (origin at the tag centre, axes along the tag's edges, unit 4 tag sides) —
  so the descriptor does not change with the camera's distance, roll or image size;
* **cluster score**: ``score`` for an in-cluster detection, ``1 - score`` otherwise (the
  probability of the cluster class); 1 for the tag;
* **tag flag** (eq. 5.3) and the tag-frame centre (for the optional centre encoder).

Augmentation (thesis §5.3.1.3) enters through :class:`Augment`: a mirror flip, per-box shifts
and scales (no aspect ratio kept) and score jitter; node dropping is done by the caller.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from smallcrop_pipelines.fruitlets.detections import FruitletDetection
from smallcrop_pipelines.fruitlets.tags import TagDetection

#: Images wider than this are reduced to it (area averaging) for the visual crops.
WORK_WIDTH_PX = 640
#: :func:`node_window`: every node's box grown this many times about its centre (at least the
#: visual context), plus this many px.
NODE_WINDOW_MARGIN = 2.5
NODE_WINDOW_PAD_PX = 16
#: Disparity channel: ``(d / d_tag - 1) * DISPARITY_GAIN``.
DISPARITY_GAIN = 5.0
#: x, y channels are in units of this many tag sides.
POSITION_UNIT_SIDES = 4.0
#: Tag-frame centres are given to the centre encoder in units of this many metres.
CENTRE_UNIT_M = 0.02


@dataclass(frozen=True)
class Augment:
    """Per-capture augmentation (thesis §5.3.1.3).

    Attributes:
        flip: mirror the capture horizontally (crops flipped, x negated) — apply to both
            captures of a pair alike.
        box_jitter: (N, 4) per detection: dx, dy (fractions of the box size), log scale x, y.
        score_jitter: (N,) added to the detection scores (then clipped to [0, 1]).
    """

    flip: bool = False
    box_jitter: np.ndarray | None = None
    score_jitter: np.ndarray | None = None


@dataclass
class NodeArrays:
    """The nodes of one capture as arrays (``K`` nodes: the tag first when present).

    Attributes:
        visual: (K, 3, V, V) float32 in [0, 1].
        positional: (K, 4, P, P) float32.
        score: (K,) float32.
        tag: (K,) float32 (1 for the tag node).
        centre: (K, 4) float32 (x, y, z in :data:`CENTRE_UNIT_M`, valid flag).
        detection: (K,) int64 detection id (-1 for the tag).
        in_cluster: (K,) bool (False for the tag).
    """

    visual: np.ndarray
    positional: np.ndarray
    score: np.ndarray
    tag: np.ndarray
    centre: np.ndarray
    detection: np.ndarray
    in_cluster: np.ndarray

    def __len__(self) -> int:
        return len(self.detection)

    def subset(self, keep: np.ndarray) -> NodeArrays:
        return NodeArrays(*(getattr(self, k)[keep] for k in self.__dataclass_fields__))


def _frame(
    tag: TagDetection | None, shape: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Tag image frame: centre (2,), unit x axis, unit y axis, side px (image-based without a tag)."""
    h, w = shape
    if tag is None:
        return np.array([w / 2.0, h / 2.0]), np.array([1.0, 0.0]), np.array([0.0, 1.0]), w / 10.0
    c = np.asarray(tag.corners_px, dtype=np.float64)
    ex = (c[1] + c[2]) - (c[0] + c[3])
    norm = np.linalg.norm(ex)
    ex = ex / norm if norm > 0 else np.array([1.0, 0.0])
    ey = np.array([-ex[1], ex[0]])
    return np.asarray(tag.center_px, dtype=np.float64), ex, ey, max(tag.side_px, 1.0)


def _tag_box(tag: TagDetection) -> np.ndarray:
    c = tag.corners_px
    return np.array([c[:, 0].min(), c[:, 1].min(), c[:, 0].max() + 1, c[:, 1].max() + 1], dtype=np.float64)


def _affine(box: np.ndarray, size: int, scale: float = 1.0) -> np.ndarray:
    """2×3 map from image px (times ``scale``) to a ``size × size`` grid over ``box`` (x0, y0, x1, y1)."""
    x0, y0, x1, y1 = box * scale
    sx = size / max(x1 - x0, 1e-3)
    sy = size / max(y1 - y0, 1e-3)
    # output pixel centre (i + 0.5) / size of the box: u_out = (u_in + 0.5 - x0) * sx - 0.5
    return np.array([[sx, 0.0, (0.5 - x0) * sx - 0.5], [0.0, sy, (0.5 - y0) * sy - 0.5]], dtype=np.float64)


def _grow(box: np.ndarray, factor: float) -> np.ndarray:
    cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
    hw, hh = (box[2] - box[0]) * factor / 2, (box[3] - box[1]) * factor / 2
    return np.array([cx - hw, cy - hh, cx + hw, cy + hh])


def _jittered(box: np.ndarray, jitter: np.ndarray | None) -> np.ndarray:
    if jitter is None:
        return box
    w, h = box[2] - box[0], box[3] - box[1]
    cx = (box[0] + box[2]) / 2 + jitter[0] * w
    cy = (box[1] + box[3]) / 2 + jitter[1] * h
    w, h = w * np.exp(jitter[2]), h * np.exp(jitter[3])
    return np.array([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2])


def node_window(
    detections: Sequence[FruitletDetection],
    tag: TagDetection | None,
    shape: tuple[int, int],
    *,
    margin: float = NODE_WINDOW_MARGIN,
    pad_px: int = NODE_WINDOW_PAD_PX,
) -> tuple[int, int, int, int]:
    """The part of a capture its nodes' features look at: ``(x0, y0, x1, y1)`` (ends exclusive,
    inside ``shape`` = (H, W)) covering every detection's and the tag's box grown by ``margin``
    about its centre plus ``pad_px``. With ``margin`` above the visual context, the features of
    an image cropped to this window are those of the whole image (the visual crops' 2 px of
    reduction border included); the whole image when there are no nodes."""
    h, w = shape
    boxes = [d.box_xyxy for d in detections] + ([_tag_box(tag)] if tag is not None else [])
    if not boxes:
        return 0, 0, w, h
    b = np.array(boxes, dtype=np.float64)
    centre = (b[:, :2] + b[:, 2:]) / 2
    half = (b[:, 2:] - b[:, :2]) * margin / 2 + pad_px
    lo, hi = (centre - half).min(axis=0), (centre + half).max(axis=0)
    x0, y0 = int(max(0, np.floor(lo[0]))), int(max(0, np.floor(lo[1])))
    x1, y1 = int(min(w, np.ceil(hi[0]))), int(min(h, np.ceil(hi[1])))
    return x0, y0, max(x0, x1), max(y0, y1)


def _visual_crop(image: np.ndarray, vbox: np.ndarray, size: int, scale: float) -> np.ndarray:
    """(3, size, size) float32 crop of ``vbox``; the region is first reduced by ``scale`` (area
    averaging) when the capture is wider than the working resolution."""
    h, w = image.shape[:2]
    if scale < 1.0:
        x0, y0 = int(max(0, np.floor(vbox[0]) - 2)), int(max(0, np.floor(vbox[1]) - 2))
        x1, y1 = int(min(w, np.ceil(vbox[2]) + 2)), int(min(h, np.ceil(vbox[3]) + 2))
        if x1 <= x0 or y1 <= y0:
            return np.zeros((3, size, size), dtype=np.float32)
        dsize = (max(1, round((x1 - x0) * scale)), max(1, round((y1 - y0) * scale)))
        region = cv2.resize(image[y0:y1, x0:x1], dsize, interpolation=cv2.INTER_AREA)
        sx, sy = dsize[0] / (x1 - x0), dsize[1] / (y1 - y0)
        box = np.array([(vbox[0] - x0) * sx, (vbox[1] - y0) * sy, (vbox[2] - x0) * sx, (vbox[3] - y0) * sy])
    else:
        region, box = image, vbox
    crop = cv2.warpAffine(
        region, _affine(box, size), (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
    )
    return crop.transpose(2, 0, 1).astype(np.float32) / 255.0


def _median(values: np.ndarray) -> float:
    """``np.median`` of a non-empty 1-D array of finite values, by one single-pivot partition (a
    fifth to a tenth of ``np.median``'s time on a box's few thousand values here, whose two-pivot
    partition is the slow part): the same value — the middle one, or the mean, in the array's
    precision, of the two middle ones (the lower one is the largest left of the upper one)."""
    mid = values.size // 2
    part = np.partition(values, mid)
    upper = part[mid]
    return float(upper if values.size % 2 else (part[:mid].max() + upper) / 2)


def reference_disparity(
    disparity: np.ndarray | None, tag: TagDetection | None, detections: Sequence[FruitletDetection]
) -> float:
    """The disparity the disparity channel is relative to: the tag's median (else the fruits')."""
    if disparity is None:
        return float("nan")
    h, w = disparity.shape
    if tag is not None:
        from smallcrop_pipelines.fruitlets.tags import tag_mask

        c = np.asarray(tag.corners_px)
        x0, y0 = int(max(0, np.floor(c[:, 0].min()) - 1)), int(max(0, np.floor(c[:, 1].min()) - 1))
        x1, y1 = int(min(w, np.ceil(c[:, 0].max()) + 2)), int(min(h, np.ceil(c[:, 1].max()) + 2))
        if x1 > x0 and y1 > y0:
            local = TagDetection(
                tag.tag_id, c - [x0, y0], tag.center_px - [x0, y0], tag.hamming, tag.decision_margin
            )
            quad = tag_mask(local, (y1 - y0, x1 - x0), margin=-0.05)
            values = disparity[y0:y1, x0:x1][quad]
            values = values[np.isfinite(values)]
            if values.size >= 10:
                return _median(values)
    values = []
    for d in detections:
        ox, oy = d.origin
        mh, mw = d.mask.shape
        sub = disparity[max(oy, 0) : oy + mh, max(ox, 0) : ox + mw]
        values.append(
            sub[d.mask[max(0, -oy) : max(0, -oy) + sub.shape[0], max(0, -ox) : max(0, -ox) + sub.shape[1]]]
        )
    flat = np.concatenate(values) if values else np.zeros(0)
    flat = flat[np.isfinite(flat)]
    return _median(flat) if flat.size else float("nan")


def node_arrays(
    image: np.ndarray,
    disparity: np.ndarray | None,
    detections: Sequence[FruitletDetection],
    tag: TagDetection | None,
    centres_tag_m: np.ndarray | None,
    *,
    visual_size: int = 32,
    positional_size: int = 64,
    visual_context: float = 1.5,
    augment: Augment | None = None,
    image_width: int | None = None,
) -> NodeArrays:
    """The nodes of one capture (see the module docstring).

    Args:
        image: (H, W, 3) uint8 RGB (or a crop of the capture: then detections' origins and the
            tag's corners are in the crop's pixels and ``image_width`` is the capture's width).
        disparity: (H, W) float disparity px (NaN invalid), or None (channel 0 is then zero).
        detections: the capture's detections (detection id = index).
        tag: the cluster tag, or None (no tag node; positions relative to the image centre).
        centres_tag_m: (N, 3) tag-frame centres (NaN unknown) or None.
        visual_size, positional_size, visual_context: as :class:`~.gnn.GNNConfig`.
        augment: training augmentation, or None.
        image_width: the capture's full width (default: the image's) for the working resolution.
    """
    aug = augment or Augment()
    h, w = image.shape[:2]
    full_w = image_width or w
    scale = min(1.0, WORK_WIDTH_PX / full_w)
    centre_px, ex, ey, side = _frame(tag, (h, w))
    d_ref = reference_disparity(disparity, tag, detections)

    boxes: list[np.ndarray] = []
    masks: list[tuple[np.ndarray, tuple[int, int]] | None] = []
    scores: list[float] = []
    flags: list[float] = []
    centres: list[np.ndarray] = []
    det_ids: list[int] = []
    in_cluster: list[bool] = []
    if tag is not None:
        boxes.append(_tag_box(tag))
        masks.append(None)
        scores.append(1.0)
        flags.append(1.0)
        centres.append(np.array([0.0, 0.0, 0.0, 1.0]))
        det_ids.append(-1)
        in_cluster.append(False)
    for k, det in enumerate(detections):
        box = _jittered(det.box_xyxy, None if aug.box_jitter is None else aug.box_jitter[k])
        boxes.append(box)
        masks.append((det.mask, det.origin))
        s = float(det.score) + (0.0 if aug.score_jitter is None else float(aug.score_jitter[k]))
        s = float(np.clip(s, 0.0, 1.0))
        scores.append(s if det.in_cluster else 1.0 - s)
        flags.append(0.0)
        c = None if centres_tag_m is None else np.asarray(centres_tag_m[k], dtype=np.float64)
        if c is not None and np.all(np.isfinite(c)):
            centres.append(np.array([*np.clip(c / CENTRE_UNIT_M, -10, 10), 1.0]))
        else:
            centres.append(np.zeros(4))
        det_ids.append(k)
        in_cluster.append(bool(det.in_cluster))
    k_nodes = len(boxes)
    V, P = visual_size, positional_size
    visual = np.zeros((k_nodes, 3, V, V), dtype=np.float32)
    positional = np.zeros((k_nodes, 4, P, P), dtype=np.float32)
    if k_nodes == 0:
        return NodeArrays(
            visual,
            positional,
            np.zeros(0, np.float32),
            np.zeros(0, np.float32),
            np.zeros((0, 4), np.float32),
            np.zeros(0, np.int64),
            np.zeros(0, bool),
        )

    vis_boxes = [_grow(b, visual_context) for b in boxes]

    disp = None if disparity is None else np.asarray(disparity, dtype=np.float32)
    with_disparity = disp is not None and np.isfinite(d_ref) and d_ref > 0
    sampled = np.empty((k_nodes, P, P), dtype=np.float32) if with_disparity else None
    for n, (box, vbox, mask) in enumerate(zip(boxes, vis_boxes, masks, strict=True)):
        visual[n] = _visual_crop(image, vbox, V, scale)
        # positional channels over the (jittered) box at the capture's resolution
        A = _affine(box, P)
        if sampled is not None:
            sampled[n] = cv2.warpAffine(
                disp, A, (P, P), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan
            )
        if mask is None:  # the tag's quad
            quad = np.zeros((P, P), dtype=np.uint8)
            corners = tag.corners_px @ A[:, :2].T + A[:, 2]  # type: ignore[union-attr]
            cv2.fillConvexPoly(quad, np.round(corners).astype(np.int32), 1)
            positional[n, 1] = quad
        else:
            m, (ox, oy) = mask
            Am = A.copy()
            Am[:, 2] += A[:, :2] @ np.array([ox, oy], dtype=np.float64)
            positional[n, 1] = cv2.warpAffine(
                m.astype(np.float32), Am, (P, P), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT
            )
    # the channels that need no resampling, for all nodes at once
    if sampled is not None:
        rel = (sampled / d_ref - 1.0) * DISPARITY_GAIN
        ok = np.isfinite(rel)
        channel = np.clip(rel, -5, 5)
        for n in np.flatnonzero(~ok.all(axis=(1, 2))):  # invalid pixels take the box's median
            channel[n][~ok[n]] = _median(rel[n][ok[n]]) if ok[n].any() else 0.0
        positional[:, 0] = channel
    b = np.array(boxes, dtype=np.float64)
    grid = (np.arange(P, dtype=np.float64) + 0.5) / P
    xs = b[:, 0:1] + grid * (b[:, 2:3] - b[:, 0:1]) - 0.5  # (K, P) pixel centres along x
    ys = b[:, 1:2] + grid * (b[:, 3:4] - b[:, 1:2]) - 0.5
    dx = xs[:, None, :] - centre_px[0]
    dy = ys[:, :, None] - centre_px[1]
    unit = side * POSITION_UNIT_SIDES
    positional[:, 2] = (dx * ex[0] + dy * ex[1]) / unit
    positional[:, 3] = (dx * ey[0] + dy * ey[1]) / unit
    centre_arr = np.array(centres, dtype=np.float32)
    if aug.flip:
        visual = visual[:, :, :, ::-1]
        positional = positional[:, :, :, ::-1].copy()
        positional[:, 2] *= -1.0
        centre_arr[:, 0] *= -1.0
    return NodeArrays(
        np.ascontiguousarray(visual),
        np.ascontiguousarray(positional),
        np.array(scores, dtype=np.float32),
        np.array(flags, dtype=np.float32),
        centre_arr,
        np.array(det_ids, dtype=np.int64),
        np.array(in_cluster, dtype=bool),
    )


def observation_nodes(obs, *, config, augment: Augment | None = None) -> NodeArrays:
    """:func:`node_arrays` of a :class:`~smallcrop_pipelines.fruitlets.association.CaptureObservation`.

    Raises:
        ValueError: the observation carries no image, or a crop without its rig.
    """
    if obs.image is None:
        raise ValueError(f"{obs.day} {obs.capture}: the gnn associator needs the capture's image")
    if tuple(obs.pixel_offset) != (0, 0) and obs.rig is None:
        raise ValueError(
            f"{obs.day} {obs.capture}: an image cropped at {tuple(obs.pixel_offset)} needs the rig "
            "(the capture's width sets the working resolution)"
        )
    return node_arrays(
        obs.image,
        obs.disparity,
        obs.pixel_detections(),
        obs.pixel_tag(),
        obs.centres_tag_m,
        visual_size=config.visual_size,
        positional_size=config.positional_size,
        visual_context=config.visual_context,
        augment=augment,
        image_width=obs.rig.width if obs.rig is not None else None,
    )
