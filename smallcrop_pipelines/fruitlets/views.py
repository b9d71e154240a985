"""The fruit seen from the right camera too: a second outline for sizing.

A fruitlet partly hidden in the left image is often less hidden in the right one. An occluder
in front of a fruit (a leaf, a nearer fruitlet) sits at a larger disparity, so between the two
images it moves against the fruit by the difference of their disparities: at the simulated
rig's 0.25 m and 6 cm baseline ``f·B·ΔZ/Z²`` ≈ 17 px for an occluder 1 cm nearer, about 70 % of a
7 mm fruit's radius. The sizing rules (:mod:`~smallcrop_pipelines.fruitlets.sizing`) size only an
outline at least 80 % seen; the right image's outline is a second chance for the fruit they left
out, and a second silhouette for the fruit they sized (its size is the mean of both).

Steps (all geometry from the left disparity; nothing is matched twice):

1. :func:`right_region`: the part of the right image where the tagged cluster's left detections
   and the tag lie, each shifted by its own disparity, with :data:`REGION_MARGIN_RADII` of the
   fruit's radius on every side (about a fifth of a 1440×1080 image on the simulator).
2. :func:`right_view_disparity`: the left disparity forward-warped into the right image in that
   region (a left pixel ``(x, y)`` of disparity ``d`` is the right pixel ``(x − d, y)``; where two
   land on one pixel the nearer wins; what the left camera did not see stays NaN). No second
   stereo match is run.
3. :func:`segment_right`: the capture's own segmenter on that region of the right image, with
   the warped disparity and the tag moved into the right image (``TagDetection.shifted``): the
   classical one on the crop (:func:`segment_crop`, with the crop's rig), Mask R-CNN on the
   whole image, keeping what lies in the region (it resizes its input to a fixed size, so a crop
   would show it the fruit larger than it learned them); detections in whole-image pixels.
4. :func:`match_views`: an in-cluster left detection's right twin is the right detection
   nearest to where its centre lands (``u − d``), within :data:`MATCH_RADIUS_FRACTION` of its
   radius, one to one (Hungarian).
5. :func:`size_views`: both views sized by the same rules
   (:func:`~smallcrop_pipelines.fruitlets.sizing.size_detection`), then
   :func:`~smallcrop_pipelines.fruitlets.sizing.combine_views`: the mean of the views that gave
   a size. The table row stays the left detection's.

Measured 2026-12-25 with ``benchmarks/detection.py --growth`` and ``--growth --left-only`` on nine
development seasons (seeds 1101, 2202, 3303, 4404, 5505, 6606, 7101, 7202, 8808; 40 clusters × 4
days 1, 4, 6, 8; perfect association): target fruit sized 2586 → 3054 (+18 %), size MAE 0.25 mm
either way. The two views' size errors of one fruit correlate 0.93 (silhouettes 13° apart), so
the mean of two is only a little steadier (growth error std of fruit sized from the left on both
days 0.152 → 0.148 mm); the fruit sized from the right image alone are harder ones (size error
std 0.34 mm against 0.31; growth error std 0.19–0.20 mm; most are fully visible, but
less than 80 % of their left outline counted as seen: rays without an edge of their own, or
something nearer just outside). Greene's abscise percent against the truth's, mean
absolute error in points (paired difference, s.e. over the nine seasons): Day 4–8 5.40 → 3.77
(−1.63, 0.83), Day 1–6 3.81 → 3.21, Day 1–8 2.32 → 2.19; Day 1–4 3.00 → 4.80 (+1.80, 0.69),
Day 4–6 8.97 → 8.84, Day 6–8 7.28 → 7.91; all 54 pairs 5.13 → 5.12 (−0.01, 0.38). More fruit
shrink the sampling error, the harder ones add noise, and on the short intervals the noise
decides. So the abscise percent gains nothing on average — the thesis's Day 4–8 pair gains, its
Day 1–4 pair loses — while every table and figure gets 18 % more sized fruit at the same
accuracy; the right view is on by default (``FruitletSegmenter.right_view``; off: the thesis's
left-image sizing). Segmentation then costs about 1.35× the left image's alone.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np
from scipy.optimize import linear_sum_assignment

from smallcrop_pipelines.capture.rig import StereoRig
from smallcrop_pipelines.fruitlets.centres import valid_mask_pixels
from smallcrop_pipelines.fruitlets.detections import FruitletDetection
from smallcrop_pipelines.fruitlets.sizing import FruitSize, combine_views, size_detection
from smallcrop_pipelines.fruitlets.tags import TagDetection, tag_disparity

#: Name prefix of the right image's detections beside the left ones' in a packed group
#: (:func:`~smallcrop_pipelines.fruitlets.detections.pack`).
RIGHT = "right_"
#: A right detection is a left one's twin when its centre is within this share of the left
#: detection's radius of where the left centre lands in the right image.
MATCH_RADIUS_FRACTION = 0.35
#: Margin of the right-image region around each shifted left detection, in its own radii: the
#: right outline may reach past the left mask's box by the part of the fruit the left view hid.
REGION_MARGIN_RADII = 1.5

Segment = Callable[[np.ndarray, np.ndarray, StereoRig, TagDetection], list[FruitletDetection]]
#: ``FruitletSegmenter.segment_region``'s signature: detections inside a region (``x0, y0, x1,
#: y1``) of an image, in whole-image pixels.
SegmentRegion = Callable[
    [np.ndarray, np.ndarray, StereoRig, TagDetection, tuple[int, int, int, int]], list[FruitletDetection]
]


def detection_disparity(det: FruitletDetection, disparity: np.ndarray, rig: StereoRig) -> float:
    """The fruit's disparity (px): the largest valid disparity of its own mask (its nearest
    surface), NaN when none."""
    _, _, shifted, _ = valid_mask_pixels(det, disparity, rig)
    return float(shifted.max()) - rig.doffs_px if shifted.size else float("nan")


def right_region(
    detections: Sequence[FruitletDetection],
    disparities: Sequence[float],
    tag: TagDetection | None,
    d_tag: float,
    shape: tuple[int, int],
) -> tuple[int, int, int, int] | None:
    """``(x0, y0, x1, y1)`` of the right image holding every in-cluster left detection with a
    disparity (and the tag) shifted into it, each with :data:`REGION_MARGIN_RADII` of its radius
    around it; None when no such detection or the region leaves the image. (Only the tagged
    cluster's fruit are sized twice: the growth model reads no others, and the neighbours and
    false detections elsewhere in the image would make the region most of it.)"""
    h, w = shape
    boxes = []
    for det, d in zip(detections, disparities, strict=True):
        if not (det.in_cluster and math.isfinite(d)):
            continue
        bx0, by0, bx1, by1 = det.box_xyxy
        m = REGION_MARGIN_RADII * max(det.radius_px, 1.0)
        boxes.append((bx0 - d - m, by0 - m, bx1 - d + m, by1 + m))
    if not boxes:
        return None
    if tag is not None and math.isfinite(d_tag):
        c = tag.corners_px
        m = 0.5 * float(max(np.ptp(c[:, 0]), np.ptp(c[:, 1])))  # the tag's white margin and more
        boxes.append(
            (c[:, 0].min() - d_tag - m, c[:, 1].min() - m, c[:, 0].max() - d_tag + m, c[:, 1].max() + m)
        )
    b = np.array(boxes)
    x0, y0 = int(max(0, math.floor(b[:, 0].min()))), int(max(0, math.floor(b[:, 1].min())))
    x1, y1 = int(min(w, math.ceil(b[:, 2].max()))), int(min(h, math.ceil(b[:, 3].max())))
    return (x0, y0, x1, y1) if x1 - x0 >= 8 and y1 - y0 >= 8 else None


def right_view_disparity(disparity: np.ndarray, region: tuple[int, int, int, int]) -> np.ndarray:
    """(H, W) float32: the left disparity forward-warped into the right image inside ``region``
    (``x0, y0, x1, y1`` of the right image; NaN elsewhere and where the left camera saw nothing
    that lands there). Each left pixel is splatted onto the two right pixels beside ``x − d``
    (so a surface stretched by the warp leaves no one-pixel cracks); the larger disparity wins."""
    h, w = disparity.shape
    x0, y0, x1, y1 = region
    out = np.full((h, w), np.nan, dtype=np.float32)
    rows = disparity[y0:y1]
    ys, xs = np.nonzero(np.isfinite(rows))
    d = rows[ys, xs].astype(np.float32)
    xr = np.floor(xs - d).astype(np.int64)
    width = x1 - x0
    flat = np.full((y1 - y0) * width, -np.inf, dtype=np.float32)
    for off in (0, 1):
        xi = xr + off
        ok = (xi >= x0) & (xi < x1)
        np.maximum.at(flat, ys[ok] * width + (xi[ok] - x0), d[ok])
    flat[np.isinf(flat)] = np.nan
    out[y0:y1, x0:x1] = flat.reshape(y1 - y0, width)
    return out


def crop_rig(rig: StereoRig, region: tuple[int, int, int, int]) -> StereoRig:
    """The rig of a crop ``region`` of an image: its size, the principal points shifted (the
    disparity offset, and so every depth, unchanged)."""
    x0, y0, x1, y1 = region
    return replace(
        rig, width=x1 - x0, height=y1 - y0, cx=rig.cx - x0, cy=rig.cy - y0, cx_right=rig.cx_right - x0
    )


def segment_crop(
    segment: Segment,
    image: np.ndarray,
    disparity: np.ndarray,
    rig: StereoRig,
    tag: TagDetection,
    region: tuple[int, int, int, int],
) -> list[FruitletDetection]:
    """``segment`` run on the ``region`` crop of an image (with the crop of its disparity, the
    crop's rig and the tag moved into the crop); its detections in whole-image pixels. Right for a
    segmenter whose scales come from the rig and the disparity, not from the image's size (the
    classical one)."""
    x0, y0, x1, y1 = region
    found = segment(
        np.ascontiguousarray(image[y0:y1, x0:x1]),
        disparity[y0:y1, x0:x1],
        crop_rig(rig, region),
        tag.shifted(-x0, -y0),
    )
    return [det.shifted(x0, y0) for det in found]


def segment_right(
    segment_region: SegmentRegion,
    right: np.ndarray,
    disparity: np.ndarray,
    rig: StereoRig,
    tag: TagDetection,
    left: Sequence[FruitletDetection],
) -> tuple[list[FruitletDetection], np.ndarray, tuple[int, int, int, int] | None]:
    """Detections of the right image near the left ones (steps 1–3 of the module docstring).

    Args:
        segment_region: the capture's segmenter on a region (``FruitletSegmenter.segment_region``;
            for a plain ``segment`` function, ``partial(segment_crop, segment)``).
        right: (H, W, 3) uint8 rectified right image.
        disparity: (H, W) float32 left disparity (px, NaN invalid).
        rig, tag: the capture's rectified rig and cluster tag (left image).
        left: the left image's detections.

    Returns:
        ``(detections, right_disparity, region)``: the right detections in right-image pixels,
        the warped disparity they were found and are sized with, and the region (None, and no
        detections, when no left detection has a disparity).
    """
    d_left = [detection_disparity(det, disparity, rig) for det in left]
    d_tag = tag_disparity(tag, disparity)
    if not math.isfinite(d_tag):  # no disparity on the tag: it hangs beside the cluster
        own = [d for det, d in zip(left, d_left, strict=True) if det.in_cluster and math.isfinite(d)]
        d_tag = float(np.median(own)) if own else float("nan")
    region = right_region(left, d_left, tag, d_tag, disparity.shape)
    if region is None:
        return [], np.full(disparity.shape, np.nan, dtype=np.float32), None
    warped = right_view_disparity(disparity, region)
    found = segment_region(right, warped, rig, tag.shifted(-d_tag, 0.0), region)
    return found, warped, region


def match_views(left_uvd: np.ndarray, left_radius: np.ndarray, right_uv: np.ndarray) -> np.ndarray:
    """(N,) int: for each left detection the index of its right twin, -1 for none.

    Args:
        left_uvd: (N, 3) left centres and disparities (px; a NaN disparity: no twin).
        left_radius: (N,) left radii (px).
        right_uv: (M, 2) right centres (px).
    """
    n, m = len(left_uvd), len(right_uv)
    out = np.full(n, -1, dtype=np.int64)
    if n == 0 or m == 0:
        return out
    expected = np.asarray(left_uvd, dtype=np.float64)[:, :2] - np.c_[left_uvd[:, 2], np.zeros(n)]
    dist = np.linalg.norm(expected[:, None, :] - np.asarray(right_uv, dtype=np.float64)[None], axis=2)
    gate = (MATCH_RADIUS_FRACTION * np.asarray(left_radius, dtype=np.float64))[:, None]
    ok = np.isfinite(dist) & (dist <= gate)
    cost = np.where(ok, dist, 1e9)
    rows, cols = linear_sum_assignment(cost)
    for r, c in zip(rows, cols, strict=True):
        if ok[r, c]:
            out[r] = c
    return out


def size_views(
    left: Sequence[FruitletDetection],
    right: Sequence[FruitletDetection],
    disparity: np.ndarray,
    right_disparity: np.ndarray | None,
    rig: StereoRig,
    **sizing,
) -> list[FruitSize]:
    """Each left detection's size from both views (steps 4–5 of the module docstring).

    Args:
        left, right: the capture's left detections and :func:`segment_right`'s right ones.
        disparity: the left disparity; ``right_disparity``: :func:`segment_right`'s (None when
            there are no right detections).
        sizing: keywords of :func:`~smallcrop_pipelines.fruitlets.sizing.size_detection`.

    Returns:
        One :func:`~smallcrop_pipelines.fruitlets.sizing.combine_views` size per left detection.
    """
    sizes = [size_detection(det, disparity, rig, **sizing) for det in left]
    twin = np.full(len(left), -1, dtype=np.int64)
    right_sizes: list[FruitSize] = []
    if right and right_disparity is not None:
        right_sizes = [size_detection(det, right_disparity, rig, **sizing) for det in right]
        uvd = np.array([[s.u_px, s.v_px, s.disparity_px] for s in sizes], dtype=np.float64).reshape(-1, 3)
        for k, det in enumerate(left):
            if not det.in_cluster:  # only the tagged cluster's fruit are looked for twice
                uvd[k, 2] = math.nan
            elif not math.isfinite(uvd[k, 2]):  # no disparity at the centre: the mask's own
                uvd[k, 2] = detection_disparity(det, disparity, rig)
        twin = match_views(
            uvd,
            np.array([d.radius_px for d in left], dtype=np.float64),
            np.array([[s.u_px, s.v_px] for s in right_sizes], dtype=np.float64).reshape(-1, 2),
        )
    return [
        combine_views(s, right_sizes[j] if j >= 0 else None)
        for s, j in zip(sizes, twin.tolist(), strict=True)
    ]
