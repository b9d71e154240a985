"""A fruitlet's 3-D centre for association: the median 3-D point of its mask's valid disparities,
moved from the fruit's visible surface to its centre.

Association compares where a fruit is on different days, in the cluster tag's frame. The centre
used for that starts from the per-axis median of the back-projected mask pixels that have a valid
disparity: unlike the sizing depth (the largest disparity in a window at the ellipse centre,
the fruit's near surface; :mod:`~smallcrop_pipelines.fruitlets.sizing`) it does not jump with
one bright pixel or with how much of the fruit the window covers, so the same fruit lands at
nearly the same point every day. Occluders in front of the fruit do not count: only the
detection's own mask pixels do.

That median lies on the surface the camera sees, not at the fruit's centre: for a sphere of
radius ``r`` seen whole, a point seen at a share ``ρ`` of the disc's radius from its centre lies
``r √(1 − ρ²)`` in front of the centre, and with ``ρ²`` uniform over the disc's area the median of
that is ``r / √2`` (:data:`SURFACE_TO_CENTRE`). The camera is somewhere else each day, so the
offset points a different way in the tag frame each day: left in, a 6 mm fruit's centre moves by
up to 2 × 2.1 mm between two views from opposite sides, a third of the 8 mm association gate.
The median point is therefore moved ``r / √2`` further along its viewing ray, ``r`` the detection's
radius (:attr:`~smallcrop_pipelines.fruitlets.detections.FruitletDetection.radius_px`: at least
half the box's longer side) at the median's depth (a box cut by an occluder or the image border
gives a shorter ``r``, so a smaller move, never a larger one). On the development seasons
(scratch comparison, the shipped weights, 8 mm gate) this raised the Hungarian baseline's matching
score by 0.1–0.4 points in every setting and detector; on the association benchmark's evaluation
seeds its 3-D stage alone moved by −0.9 to +0.8 points (BENCHMARKS.md, 2026-12-18): within noise.

How far a centre's depth can be trusted is :func:`depth_support`: the share of the mask with a
valid disparity, and none for a *sliver* — a mask no wider than SGBM's matching block (no pixel
farther than :func:`~smallcrop_pipelines.stereo.disparity.matching_half_window_px` from its
border). What is left of a fruit mostly hidden is such a strip beside its occluder, and there every
block straddles the occluder's edge: the disparity found is the nearer surface's carried over. On
the development seasons (300–305, the simulator's default levels, truth masks; scratch) one target
fruit's centre was 72 mm in front of the truth with 65 % of its mask valid — a sliver beside a
leaf, none of its pixels more than 5 px from its border, every disparity on it the leaf's — and it
missed its partner on all three other days; with weak depth the reprojection stage pairs it.
Nine target slivers had 50 % or more valid: that one, the others' centres 1–7 mm off (weak
depth costs them nothing when the 3-D stage pairs them anyway).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import cv2
import numpy as np

from smallcrop_pipelines.capture.rig import StereoRig
from smallcrop_pipelines.fruitlets.detections import FruitletDetection
from smallcrop_pipelines.stereo.disparity import matching_half_window_px

#: Fewest valid mask disparities that give a centre (fewer: NaN).
MIN_CENTRE_POINTS = 5
#: Median distance of a whole sphere's visible surface in front of its centre, in radii: the
#: median of ``√(1 − ρ²)`` with ``ρ²`` uniform on [0, 1] (module docstring).
SURFACE_TO_CENTRE = 2.0**-0.5
#: :func:`~smallcrop_pipelines.stereo.disparity.matching_half_window_px` of the pipeline's default
#: SGBM backend (5 px blocks matched at half resolution): the sliver width of :func:`depth_support`
#: when the disparity's backend does not say otherwise (:func:`half_window_of`).
DEFAULT_HALF_WINDOW_PX = matching_half_window_px()


def fruit_centre_camera(
    det: FruitletDetection, disparity: np.ndarray, rig: StereoRig, *, min_points: int = MIN_CENTRE_POINTS
) -> np.ndarray:
    """(3,) float64 camera-frame centre of a detection in metres (OpenCV axes of the rectified left
    camera): the per-axis median of the 3-D points of its mask pixels with a valid disparity,
    moved :data:`SURFACE_TO_CENTRE` radii further along its viewing ray (module docstring; the
    radius is the detection's :attr:`~FruitletDetection.radius_px` at the median's depth).

    Args:
        det: the detection (mask pixels in the full image's coordinates via its ``origin``).
        disparity: (H, W) float disparity px of the capture (NaN invalid), in the rig's pixels.
        rig: the rectified rig.
        min_points: fewest valid pixels (finite disparity in front of infinity) for a centre.

    Returns:
        The centre, or all-NaN when fewer than ``min_points`` mask pixels have a valid disparity.
    """
    xs, ys, d, _ = valid_mask_pixels(det, disparity, rig)
    if xs.size < max(1, min_points):
        return np.full(3, np.nan)
    z = rig.fx * rig.baseline_m / d
    x = (xs - rig.cx) * z / rig.fx
    y = (ys - rig.cy) * z / rig.fy
    surface = np.array([np.median(x), np.median(y), np.median(z)])
    radius_m = det.radius_px * surface[2] / rig.fx
    return surface + SURFACE_TO_CENTRE * radius_m * surface / np.linalg.norm(surface)


def depth_support(
    det: FruitletDetection,
    disparity: np.ndarray,
    rig: StereoRig,
    *,
    half_window_px: float = DEFAULT_HALF_WINDOW_PX,
) -> float:
    """Share (0–1) of a detection's mask pixels with a valid disparity: how well its centre's
    depth is supported (SGBM leaves smooth, untextured fruit mostly invalid, and what is left there
    is often an occluder's disparity carried over; see
    :data:`~smallcrop_pipelines.fruitlets.association.MIN_DEPTH_SUPPORT`). 0 for an empty mask, and
    for a sliver: a mask with no pixel farther than ``half_window_px`` from its border (half the
    disparity's matching block, :func:`half_window_of`; 0 turns this off), whose disparity is its
    occluder's (module docstring)."""
    xs, _, _, area = valid_mask_pixels(det, disparity, rig)
    if not area or (half_window_px > 0 and inscribed_radius_px(det.mask) <= half_window_px):
        return 0.0
    return xs.size / area


def inscribed_radius_px(mask: np.ndarray) -> float:
    """The largest distance (px, Euclidean) from a pixel of ``mask`` to the nearest pixel outside it
    (0 for an empty mask; the crop's edge counts as outside)."""
    if not mask.any():
        return 0.0
    padded = np.pad(mask.astype(np.uint8), 1)
    return float(cv2.distanceTransform(padded, cv2.DIST_L2, cv2.DIST_MASK_PRECISE).max())


def half_window_of(backend: Mapping[str, Any] | None) -> float:
    """The sliver width of :func:`depth_support` for a disparity made by ``backend`` (its
    ``describe()``, as the disparity asset stores it): half its matching block in capture px when
    it names a ``block_size_px`` (and ``downscale``, default 1), else
    :data:`DEFAULT_HALF_WINDOW_PX`."""
    if not backend or backend.get("block_size_px") is None:
        return DEFAULT_HALF_WINDOW_PX
    return matching_half_window_px(int(backend["block_size_px"]), int(backend.get("downscale") or 1))


def valid_mask_pixels(
    det: FruitletDetection, disparity: np.ndarray, rig: StereoRig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Full-image x, y and shifted disparity ``d + doffs`` (> 0) of the mask pixels with a valid
    disparity, and the mask's area in px (the part of the mask outside the image is cut)."""
    h, w = disparity.shape
    ox, oy = (int(v) for v in det.origin)
    mh, mw = det.mask.shape
    x0, y0, x1, y1 = max(ox, 0), max(oy, 0), min(ox + mw, w), min(oy + mh, h)
    area = int(det.mask.sum())
    if x1 <= x0 or y1 <= y0:
        empty = np.empty(0)
        return empty, empty, empty, area
    mask = det.mask[y0 - oy : y1 - oy, x0 - ox : x1 - ox]
    d = disparity[y0:y1, x0:x1].astype(np.float64) + rig.doffs_px
    ys, xs = np.nonzero(mask & np.isfinite(d) & (d > 0))
    return xs + x0, ys + y0, d[ys, xs], area


def camera_to_tag(points_camera: np.ndarray, T_camera_tag: np.ndarray | None) -> np.ndarray:
    """(N, 3) camera-frame points in the tag frame (all NaN when the pose is unknown)."""
    pts = np.asarray(points_camera, dtype=np.float64).reshape(-1, 3)
    if T_camera_tag is None:
        return np.full_like(pts, np.nan)
    R, t = T_camera_tag[:3, :3], T_camera_tag[:3, 3]
    return (pts - t) @ R


def depth_supports(
    detections: Sequence[FruitletDetection],
    disparity: np.ndarray,
    rig: StereoRig,
    *,
    half_window_px: float = DEFAULT_HALF_WINDOW_PX,
) -> np.ndarray:
    """(N,) :func:`depth_support` of every detection."""
    return np.array(
        [depth_support(d, disparity, rig, half_window_px=half_window_px) for d in detections],
        dtype=np.float64,
    )


def fruit_centres_tag(
    detections: Sequence[FruitletDetection],
    disparity: np.ndarray,
    rig: StereoRig,
    T_camera_tag: np.ndarray | None,
) -> np.ndarray:
    """(N, 3) :func:`fruit_centre_camera` of every detection in the tag frame (NaN rows: no centre
    or no tag pose)."""
    if T_camera_tag is None or not detections:
        return np.full((len(detections), 3), np.nan)
    cam = np.array([fruit_centre_camera(d, disparity, rig) for d in detections]).reshape(-1, 3)
    return camera_to_tag(cam, T_camera_tag)
