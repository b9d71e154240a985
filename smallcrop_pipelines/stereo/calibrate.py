"""Stereo calibration from chessboard pairs (``smallcrop calibrate``, CONTRACTS.md §7).

A pairs folder holds ``left<NAME>.png|jpg`` and ``right<NAME>.png|jpg`` (``left01.jpg`` pairs with
``right01.jpg``: the rest of the file name, without the extension, matches the two). The board is
given by its **inner** corners, ``COLSxROWS`` (OpenCV's sample board is 9x6), and the side of a
square in millimetres; the resulting rig is in metres (CONTRACTS.md §1, ``rectified: false``).

Steps: find the inner corners in both images (``cv2.findChessboardCorners`` then
``cv2.cornerSubPix``), calibrate each camera (``cv2.calibrateCamera``, 5 distortion terms
``k1, k2, p1, p2, k3``), then refine both cameras and their relative pose together
(``cv2.stereoCalibrate`` with the single-camera results as the initial guess).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from smallcrop_pipelines.capture.frames import read_image
from smallcrop_pipelines.capture.rig import UnrectifiedRig
from smallcrop_pipelines.errors import InputError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
MIN_PAIRS = 3

_FIND_FLAGS = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-3)
_CALIB_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 200, 1e-9)


@dataclass(frozen=True, eq=False)
class CalibrationResult:
    """Result of :func:`calibrate_stereo`.

    Attributes:
        rig: the raw rig (``T`` in metres, OpenCV ``x_right = R @ x_left + T``).
        rms_px: RMS reprojection error of all corners in both images after
            ``cv2.stereoCalibrate``, px.
        used: names of the pairs used (the part of the file name after ``left``/``right``,
            e.g. ``"01"``), sorted.
        skipped: ``(name, reason)`` of every pair (or lone image) left out.
        image_points: name → ``(left, right)`` detected corners, each (N, 2) float32 ``(x, y)``
            px of the raw image, in the same board order (``N = board_cols * board_rows``).
        object_points: (N, 3) float32 board corners in metres (``z = 0``), in that order.
    """

    rig: UnrectifiedRig
    rms_px: float
    used: list[str]
    skipped: list[tuple[str, str]]
    image_points: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    object_points: np.ndarray | None = None


def board_points_m(board_cols: int, board_rows: int, square_mm: float) -> np.ndarray:
    """(cols * rows, 3) float32 inner-corner coordinates of the board in metres, row by row."""
    grid = np.zeros((board_rows * board_cols, 3), dtype=np.float32)
    grid[:, :2] = np.mgrid[0:board_cols, 0:board_rows].T.reshape(-1, 2) * (square_mm / 1000.0)
    return grid


def _pairs(folder: Path) -> tuple[dict[str, tuple[Path, Path]], list[tuple[str, str]]]:
    sides: dict[str, dict[str, list[Path]]] = {"left": {}, "right": {}}
    for path in sorted(folder.iterdir()):
        if not path.is_file() or path.suffix.lower() not in IMAGE_SUFFIXES:
            continue
        for side in ("left", "right"):
            if path.stem.startswith(side):
                sides[side].setdefault(path.stem[len(side) :], []).append(path)
    pairs: dict[str, tuple[Path, Path]] = {}
    skipped: list[tuple[str, str]] = []
    for name in sorted(set(sides["left"]) | set(sides["right"])):
        lefts, rights = sides["left"].get(name, []), sides["right"].get(name, [])
        if not lefts or not rights:
            lone = (lefts or rights)[0].name
            skipped.append((name, f"{lone} has no {'right' if lefts else 'left'} image to pair with"))
        elif len(lefts) > 1 or len(rights) > 1:
            names = ", ".join(p.name for p in lefts + rights)
            skipped.append((name, f"ambiguous: {names}"))
        else:
            pairs[name] = (lefts[0], rights[0])
    return pairs, skipped


def _find_corners(grey: np.ndarray, pattern: tuple[int, int]) -> np.ndarray | None:
    found, corners = cv2.findChessboardCorners(grey, pattern, flags=_FIND_FLAGS)
    if not found:
        return None
    corners = corners.reshape(-1, 2).astype(np.float32)
    grid = corners.reshape(pattern[1], pattern[0], 2)
    spacing = min(
        float(np.median(np.linalg.norm(np.diff(grid, axis=1), axis=2))),
        float(np.median(np.linalg.norm(np.diff(grid, axis=0), axis=2))),
    )
    # Half-window of the sub-pixel search: 20 % of the corner spacing, clamped to 2..11 px. A
    # larger window reaches the neighbouring squares' edges on foreshortened boards: OpenCV's
    # sample value 11 px moved some corners of its own 640×480 set (spacing 33–42 px) by 3–6 px
    # (stereo RMS 0.44 px, vertical disparity RMS 0.26 px; with 20 %: 0.20 px and 0.14 px).
    half = int(np.clip(round(0.2 * spacing), 2, 11))
    refined = cv2.cornerSubPix(grey, corners.reshape(-1, 1, 2), (half, half), (-1, -1), _SUBPIX_CRITERIA)
    return refined.reshape(-1, 2)


def same_board_order(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """``right``'s corners in the board order of ``left``.

    The detector's order of a ``cols × rows`` board is fixed up to a half-turn (it may start at
    the opposite corner). In a stereo pair both cameras are upright and see the board with
    nearly the same orientation, so the first-to-last-corner vectors of the two images point
    the same way unless one order is reversed.

    Args:
        left, right: (N, 2) corners of the same board in the left and right image.

    Returns:
        ``right``, reversed when its first-to-last vector opposes ``left``'s.
    """
    if float(np.dot(left[-1] - left[0], right[-1] - right[0])) < 0:
        return right[::-1].copy()
    return right


def calibrate_stereo(
    pairs_dir: str | Path, board_cols: int, board_rows: int, square_mm: float
) -> CalibrationResult:
    """Calibrate a stereo rig from chessboard image pairs.

    Args:
        pairs_dir: folder with ``left*.png|jpg`` and ``right*.png|jpg`` (matched by the rest of
            the name).
        board_cols, board_rows: number of *inner* corners along a board row and column (9, 6 for
            OpenCV's sample board), each >= 2.
        square_mm: side of one board square in millimetres, > 0.

    Returns:
        The :class:`CalibrationResult`. A pair is skipped (with its reason) when an image is
        missing, unreadable, of a different size than the first pair, or when the board is not
        found in both of its images.

    Raises:
        ValueError: ``board_cols``/``board_rows``/``square_mm`` invalid.
        InputError: ``pairs_dir`` is not a folder, holds no pairs, or fewer than 3 pairs with
            the board found in both images.
    """
    for name, value in (("board_cols", board_cols), ("board_rows", board_rows)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 2:
            raise ValueError(f"{name} must be an integer >= 2 inner corners (got {value!r})")
    if not (isinstance(square_mm, int | float) and math.isfinite(square_mm) and square_mm > 0):
        raise ValueError(f"square_mm must be a finite number > 0 mm (got {square_mm!r})")
    folder = Path(pairs_dir)
    if not folder.is_dir():
        raise InputError(folder, None, "not a folder of chessboard pairs")
    pairs, skipped = _pairs(folder)
    if not pairs:
        raise InputError(folder, None, "no left*/right* image pairs (.png, .jpg) to calibrate from")

    pattern = (board_cols, board_rows)
    size: tuple[int, int] | None = None
    image_points: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for name, (left_path, right_path) in pairs.items():
        try:
            left, right = read_image(left_path), read_image(right_path)
        except InputError as err:
            skipped.append((name, str(err)))
            continue
        if left.shape != right.shape:
            skipped.append((name, f"{left_path.name} and {right_path.name} differ in size"))
            continue
        pair_size = (left.shape[1], left.shape[0])
        if size is None:
            size = pair_size
        elif pair_size != size:
            skipped.append(
                (name, f"{pair_size[0]}×{pair_size[1]} differs from the first pair's {size[0]}×{size[1]}")
            )
            continue
        corners = []
        for path, image in ((left_path, left), (right_path, right)):
            found = _find_corners(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), pattern)
            if found is None:
                skipped.append((name, f"{board_cols}x{board_rows} board not found in {path.name}"))
                break
            corners.append(found)
        if len(corners) < 2:
            continue
        left_c, right_c = corners
        image_points[name] = (left_c, same_board_order(left_c, right_c))

    used = sorted(image_points)
    if len(used) < MIN_PAIRS:
        reasons = "; ".join(f"{n}: {r}" for n, r in skipped) or "none skipped"
        raise InputError(
            folder,
            "pairs",
            f"only {len(used)} pair(s) with the board found in both images, need at least "
            f"{MIN_PAIRS} ({reasons})",
        )
    assert size is not None
    board = board_points_m(board_cols, board_rows, float(square_mm))
    obj = [board] * len(used)
    img_l = [image_points[n][0].reshape(-1, 1, 2) for n in used]
    img_r = [image_points[n][1].reshape(-1, 1, 2) for n in used]
    _, K1, D1, _, _ = cv2.calibrateCamera(obj, img_l, size, None, None, criteria=_CALIB_CRITERIA)
    _, K2, D2, _, _ = cv2.calibrateCamera(obj, img_r, size, None, None, criteria=_CALIB_CRITERIA)
    rms, K1, D1, K2, D2, R, T, _E, _F = cv2.stereoCalibrate(
        obj,
        img_l,
        img_r,
        K1,
        D1,
        K2,
        D2,
        size,
        flags=cv2.CALIB_USE_INTRINSIC_GUESS,
        criteria=_CALIB_CRITERIA,
    )
    rig = UnrectifiedRig(
        width=size[0],
        height=size[1],
        K_left=np.asarray(K1, dtype=np.float64),
        dist_left=np.asarray(D1, dtype=np.float64).ravel()[:5],
        K_right=np.asarray(K2, dtype=np.float64),
        dist_right=np.asarray(D2, dtype=np.float64).ravel()[:5],
        R=np.asarray(R, dtype=np.float64),
        T=np.asarray(T, dtype=np.float64).ravel(),
    )
    return CalibrationResult(
        rig=rig,
        rms_px=float(rms),
        used=used,
        skipped=sorted(skipped),
        image_points=image_points,
        object_points=board,
    )
