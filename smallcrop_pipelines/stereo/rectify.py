"""Undistortion and rectification of a raw stereo pair (thesis §3.2) with OpenCV.

:func:`rectification_for` turns an :class:`~smallcrop_pipelines.capture.rig.UnrectifiedRig`
(raw ``K``, distortion, and ``x_right = R @ x_left + T``) into a :class:`Rectification`: the
rectified :class:`~smallcrop_pipelines.capture.rig.StereoRig` and the remap tables of both
images. Rectification uses ``cv2.stereoRectify`` with ``CALIB_ZERO_DISPARITY`` (both rectified
cameras share ``fx, fy, cx, cy``, so ``cx_right == cx``) and ``alpha = 0`` (the rectified images
are zoomed so that they hold valid pixels only, no black border), at the raw image size.

Sign convention: the rectified right camera sits at ``+baseline_m`` along the rectified x axis
of the left camera, so disparities ``x_left - x_right`` of points in front of the rig are
positive (``T[0] < 0`` in OpenCV's convention). A rig whose "right" camera is on the left, or
that is mainly vertical, is rejected rather than silently giving negative disparities.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from smallcrop_pipelines.capture.rig import Rig, StereoRig, UnrectifiedRig

#: Termination of the iterative inversion of the distortion model in :func:`rectify_points`
#: (OpenCV's default of 5 fixed iterations leaves 0.06 px at the corners of a 640 × 480 image with
#: ``k1 = -0.3, k2 = 0.1``, and 0.9 px with ``k1 = -0.4, k2 = 0.2``).
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)


@dataclass(frozen=True, eq=False)
class Rectification:
    """Everything needed to rectify images and points of one raw rig.

    Attributes:
        rig: the rectified rig (same ``width × height`` as the raw one; ``cx_right == cx``;
            ``baseline_m == |T|``).
        raw: the raw rig it was computed from.
        R_left, R_right: (3, 3) float64 rotations from each raw camera frame to its rectified
            frame (``R1``, ``R2`` of ``cv2.stereoRectify``). A point ``X`` of the raw left frame
            is ``R_left @ X`` in the rectified left frame, the frame of
            :func:`~smallcrop_pipelines.stereo.reproject.points_from_disparity`.
        P_left, P_right: (3, 4) float64 projection matrices of the rectified cameras
            (``P_right[0, 3] = -fx * baseline_m``).
        left_map1, left_map2, right_map1, right_map2: ``cv2.remap`` tables of each image in
            OpenCV's fixed-point format (``CV_16SC2``: map1 (H, W, 2) int16 pixel coordinates,
            map2 (H, W) uint16 1/32-px interpolation indices), mapping rectified to raw pixels.
    """

    rig: StereoRig
    raw: UnrectifiedRig
    R_left: np.ndarray
    R_right: np.ndarray
    P_left: np.ndarray
    P_right: np.ndarray
    left_map1: np.ndarray
    left_map2: np.ndarray
    right_map1: np.ndarray
    right_map2: np.ndarray


def _stereo_rectify(rig: UnrectifiedRig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, StereoRig]:
    size = (int(rig.width), int(rig.height))
    R1, R2, P1, P2, _Q, _roi1, _roi2 = cv2.stereoRectify(
        np.asarray(rig.K_left, dtype=np.float64),
        np.asarray(rig.dist_left, dtype=np.float64),
        np.asarray(rig.K_right, dtype=np.float64),
        np.asarray(rig.dist_right, dtype=np.float64),
        size,
        np.asarray(rig.R, dtype=np.float64),
        np.asarray(rig.T, dtype=np.float64).reshape(3, 1),
        flags=cv2.CALIB_ZERO_DISPARITY,
        alpha=0.0,
        newImageSize=size,
    )
    if abs(P2[1, 3]) > abs(P2[0, 3]):
        raise ValueError(
            f"rig.T = {np.asarray(rig.T).tolist()}: the cameras are stacked vertically; only "
            "side-by-side (horizontal) stereo rigs are supported"
        )
    if P2[0, 3] >= 0:
        raise ValueError(
            f"rig.T = {np.asarray(rig.T).tolist()}: the right camera is to the left of the left "
            "camera (OpenCV convention needs T[0] < 0); swap the left and right images and "
            "calibrations"
        )
    fx = float(P1[0, 0])
    rect = StereoRig(
        width=int(rig.width),
        height=int(rig.height),
        fx=fx,
        fy=float(P1[1, 1]),
        cx=float(P1[0, 2]),
        cy=float(P1[1, 2]),
        cx_right=float(P2[0, 2]),
        baseline_m=float(-P2[0, 3] / P2[0, 0]),
        encoding=rig.encoding,
    )
    return R1, R2, P1, P2, rect


def rectified_rig(rig: Rig) -> StereoRig:
    """The rectified rig of either kind of rig.

    Args:
        rig: a :class:`StereoRig` (returned unchanged) or an :class:`UnrectifiedRig`
            (rectified as by :func:`rectification_for`, without computing remap tables).

    Raises:
        ValueError: ``rig`` is neither, or is vertical / has its cameras swapped.
    """
    if isinstance(rig, StereoRig):
        return rig
    if isinstance(rig, UnrectifiedRig):
        return _stereo_rectify(rig)[4]
    raise ValueError(f"rig must be a StereoRig or UnrectifiedRig (got {type(rig).__name__})")


def rectification_for(rig: UnrectifiedRig) -> Rectification:
    """Rectification and remap tables of a raw rig.

    Args:
        rig: the raw rig (CONTRACTS.md §1, ``rectified: false``).

    Returns:
        The :class:`Rectification` (rectified rig of the same image size, rotations,
        projections and remap tables, about 6 bytes per pixel per image).

    Raises:
        ValueError: ``rig`` is not an :class:`UnrectifiedRig`, or is vertical, or its right
            camera is on the left.
    """
    if not isinstance(rig, UnrectifiedRig):
        raise ValueError(f"rig must be an UnrectifiedRig (got {type(rig).__name__})")
    R1, R2, P1, P2, rect = _stereo_rectify(rig)
    size = (int(rig.width), int(rig.height))
    maps = []
    for K, dist, R, P in ((rig.K_left, rig.dist_left, R1, P1), (rig.K_right, rig.dist_right, R2, P2)):
        maps.extend(
            cv2.initUndistortRectifyMap(
                np.asarray(K, dtype=np.float64), np.asarray(dist, dtype=np.float64), R, P, size, cv2.CV_16SC2
            )
        )
    return Rectification(rect, rig, R1, R2, P1, P2, *maps)


def _check_rectification(rect: object) -> Rectification:
    if not isinstance(rect, Rectification):
        raise ValueError(f"rect must be a Rectification (got {type(rect).__name__})")
    return rect


def rectify_pair(left: np.ndarray, right: np.ndarray, rect: Rectification) -> tuple[np.ndarray, np.ndarray]:
    """Undistort and rectify a raw pair.

    Args:
        left, right: raw (H, W) or (H, W, C) images (uint8, uint16 or float32) of the rig's
            ``height × width``.
        rect: from :func:`rectification_for`.

    Returns:
        ``(left_r, right_r)``: rectified images of the same shape and dtype (bilinear
        interpolation), in which a scene point has the same row in both images.

    Raises:
        ValueError: naming ``left`` or ``right`` when its size is not the rig's.
    """
    rect = _check_rectification(rect)
    expected = (rect.raw.height, rect.raw.width)
    out = []
    for name, image, m1, m2 in (
        ("left", left, rect.left_map1, rect.left_map2),
        ("right", right, rect.right_map1, rect.right_map2),
    ):
        if not isinstance(image, np.ndarray) or image.ndim not in (2, 3):
            raise ValueError(
                f"{name} must be an (H, W) or (H, W, C) array (got {getattr(image, 'shape', image)!r})"
            )
        if image.shape[:2] != expected:
            raise ValueError(f"{name} has (height, width) = {image.shape[:2]}, the rig's is {expected}")
        out.append(cv2.remap(image, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT))
    return out[0], out[1]


def rectify_points(points_px: np.ndarray, side: str, rect: Rectification) -> np.ndarray:
    """Map raw pixel coordinates of one camera to its rectified image.

    Args:
        points_px: (N, 2) float ``(x, y)`` = (column, row) in px of the raw ``side`` image.
        side: ``"left"`` or ``"right"``.
        rect: from :func:`rectification_for`.

    Returns:
        (N, 2) float64 ``(x, y)`` in the rectified ``side`` image. The distortion model is
        inverted iteratively to 1e-12 (normalised units), so round trips are exact to well
        under 0.01 px inside the image.

    Raises:
        ValueError: ``side`` unknown or ``points_px`` not (N, 2).
    """
    rect = _check_rectification(rect)
    if side == "left":
        K, dist, R, P = rect.raw.K_left, rect.raw.dist_left, rect.R_left, rect.P_left
    elif side == "right":
        K, dist, R, P = rect.raw.K_right, rect.raw.dist_right, rect.R_right, rect.P_right
    else:
        raise ValueError(f"side must be 'left' or 'right' (got {side!r})")
    pts = np.asarray(points_px, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"points_px must have shape (N, 2) (got {pts.shape})")
    if len(pts) == 0:
        return np.zeros((0, 2), dtype=np.float64)
    out = cv2.undistortPoints(
        pts.reshape(-1, 1, 2),
        np.asarray(K, dtype=np.float64),
        np.asarray(dist, dtype=np.float64),
        R=R,
        P=P,
        criteria=_UNDISTORT_CRITERIA,
    )
    return out.reshape(-1, 2).astype(np.float64)
