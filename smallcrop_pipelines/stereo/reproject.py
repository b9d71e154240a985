"""Disparity → depth → 3-D points in the rectified left camera frame, and back.

Thesis eq. 3.3 with the principal-point offset of CONTRACTS.md §1: for a left pixel ``(u, v)``
(column, row) with disparity ``d = x_left - x_right`` in px,

    Z = fx * baseline_m / (d + cx_right - cx),   X = (u - cx) Z / fx,   Y = (v - cy) Z / fy,

in metres, OpenCV camera axes (x right, y down, z forward). Pixel ``(u, v)`` is the centre of
column ``u``, row ``v`` (OpenCV's convention: integer coordinates are pixel centres).
"""

from __future__ import annotations

import numpy as np

from smallcrop_pipelines.capture.rig import StereoRig


def _check_rig(rig: object) -> StereoRig:
    if not isinstance(rig, StereoRig):
        raise ValueError(
            f"rig must be a rectified StereoRig (got {type(rig).__name__}; rectify with "
            "smallcrop_pipelines.stereo.rectify.rectified_rig first)"
        )
    return rig


def _check_map(name: str, values: object) -> np.ndarray:
    arr = np.asarray(values)
    if arr.ndim != 2:
        raise ValueError(f"{name} must be a 2-D (H, W) array (got shape {arr.shape})")
    if not np.issubdtype(arr.dtype, np.floating):
        raise ValueError(f"{name} must be a float array with NaN for invalid (got {arr.dtype})")
    return arr


def depth_from_disparity(disparity_px: np.ndarray, rig: StereoRig) -> np.ndarray:
    """Depth of every left pixel from its disparity.

    Args:
        disparity_px: (H, W) float disparity in px, NaN where invalid.
        rig: the rectified rig the disparity was computed for.

    Returns:
        (H, W) float32 depth ``Z`` in metres, NaN where the disparity is non-finite or
        ``d + cx_right - cx <= 0`` (at or beyond infinity).

    Raises:
        ValueError: ``disparity_px`` not a 2-D float array, or ``rig`` not a :class:`StereoRig`.
    """
    rig = _check_rig(rig)
    disp = _check_map("disparity_px", disparity_px).astype(np.float64)
    shifted = disp + rig.doffs_px
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = rig.fx * rig.baseline_m / shifted
    depth[~(np.isfinite(shifted) & (shifted > 0))] = np.nan
    return depth.astype(np.float32)


def disparity_from_depth(depth_m: np.ndarray, rig: StereoRig) -> np.ndarray:
    """Disparity in px of depths in metres (inverse of :func:`depth_from_disparity`).

    Args:
        depth_m: float array of any shape, metres; non-finite or ``<= 0`` give NaN.
        rig: the rectified rig.

    Returns:
        float64 array of the same shape, ``fx * baseline_m / Z - (cx_right - cx)`` in px.
    """
    rig = _check_rig(rig)
    depth = np.asarray(depth_m, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        disp = rig.fx * rig.baseline_m / depth - rig.doffs_px
    disp[~(np.isfinite(depth) & (depth > 0))] = np.nan
    return disp


def points_from_disparity(disparity_px: np.ndarray, rig: StereoRig) -> np.ndarray:
    """3-D point of every left pixel, in the rectified left camera frame.

    Args:
        disparity_px: (H, W) float disparity in px, NaN where invalid; ``(H, W)`` must be the
            rig's ``(height, width)`` (pixel coordinates are those of the rig).
        rig: the rectified rig.

    Returns:
        (H, W, 3) float32 ``X, Y, Z`` in metres (OpenCV axes), all three NaN where the depth is
        invalid (see :func:`depth_from_disparity`).

    Raises:
        ValueError: shape not ``(rig.height, rig.width)``, not a float array, or a bad rig.
    """
    rig = _check_rig(rig)
    disp = _check_map("disparity_px", disparity_px)
    if disp.shape != (rig.height, rig.width):
        raise ValueError(
            f"disparity_px has shape {disp.shape}, the rig's images are "
            f"(height, width) = ({rig.height}, {rig.width})"
        )
    depth = depth_from_disparity(disp, rig).astype(np.float64)
    v, u = np.mgrid[0 : rig.height, 0 : rig.width]
    points = np.empty((rig.height, rig.width, 3), dtype=np.float32)
    points[..., 0] = (u - rig.cx) * depth / rig.fx
    points[..., 1] = (v - rig.cy) * depth / rig.fy
    points[..., 2] = depth
    return points


def points_to_pixels(points_m: np.ndarray, rig: StereoRig) -> np.ndarray:
    """Project 3-D points of the rectified left camera frame into the left image.

    Args:
        points_m: (..., 3) float ``X, Y, Z`` in metres.
        rig: the rectified rig.

    Returns:
        (..., 3) float64 ``u, v, d``: left-image column and row in px and the disparity in px
        (``x_left - x_right``); NaN for points with ``Z <= 0`` or non-finite coordinates. The
        right-image column is ``u - d``.

    Raises:
        ValueError: last axis not of length 3.
    """
    rig = _check_rig(rig)
    pts = np.asarray(points_m, dtype=np.float64)
    if pts.ndim < 1 or pts.shape[-1] != 3:
        raise ValueError(f"points_m must have shape (..., 3) (got {pts.shape})")
    x, y, z = pts[..., 0], pts[..., 1], pts[..., 2]
    ok = np.isfinite(pts).all(axis=-1) & (z > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.stack(
            [rig.fx * x / z + rig.cx, rig.fy * y / z + rig.cy, rig.fx * rig.baseline_m / z - rig.doffs_px],
            axis=-1,
        )
    out[~ok] = np.nan
    return out
