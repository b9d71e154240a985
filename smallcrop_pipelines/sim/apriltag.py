"""AprilTag tag36h11 patterns for the renderer.

The bit patterns come from OpenCV's dictionary (``cv2.aruco.DICT_APRILTAG_36h11``, the same 587
codes as the AprilTag library). OpenCV draws this family rotated by 180° relative to the
official AprilTag images, so :func:`tag_cells` turns it back; the orientation is verified
against ``pupil_apriltags`` (a fronto-parallel rendered tag must give ``pose_R ≈ I``), not
against the bitmap — see ``tests/sim/test_apriltag.py``.

Geometry (CONTRACTS.md §4): a tag is a flat square of ``TOTAL_CELLS`` × ``TOTAL_CELLS`` cells:
a one-cell white margin around the ``BORDER_CELLS``-wide black border (that width is
``size_m``, pupil_apriltags' ``tag_size``), which encloses the 6 × 6 data cells. The tag frame is
the detector's: origin at the centre, x to the right and y down as a viewer reads the pattern,
z into the tag (the pattern faces -z).
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

#: Width of the black border square in cells (the ``size_m`` of a tag).
BORDER_CELLS = 8
#: Width of the printed square including the one-cell white margin, in cells.
TOTAL_CELLS = 10
#: Number of codes of the family.
N_IDS = 587
#: Albedo of the printed white and black cells.
WHITE_ALBEDO = 0.85
BLACK_ALBEDO = 0.04


@lru_cache(maxsize=1)
def _dictionary() -> cv2.aruco.Dictionary:
    return cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)


@lru_cache(maxsize=1024)
def _cells_cached(tag_id: int) -> np.ndarray:
    px = 10  # pixels per cell of OpenCV's drawing; block-averaged back to cells
    img = cv2.aruco.generateImageMarker(_dictionary(), tag_id, BORDER_CELLS * px, borderBits=1)
    border = img.reshape(BORDER_CELLS, px, BORDER_CELLS, px).mean(axis=(1, 3)) > 127
    border = np.rot90(border, 2)  # OpenCV 5 draws tag36h11 rotated 180° from the official images
    cells = np.ones((TOTAL_CELLS, TOTAL_CELLS), dtype=bool)
    cells[1:-1, 1:-1] = border
    cells.setflags(write=False)
    return cells


def tag_cells(tag_id: int, family: str = "tag36h11") -> np.ndarray:
    """The cell grid of a tag, as a viewer reads the official image.

    Args:
        tag_id: 0..586.
        family: only ``tag36h11``.

    Returns:
        (10, 10) bool, read-only, ``True`` = white; rows top to bottom (tag +y), columns left to
        right (tag +x); the outer ring is the white margin, the next ring the black border.
    """
    if family != "tag36h11":
        raise ValueError(f"family must be 'tag36h11' (got {family!r})")
    if isinstance(tag_id, bool) or not isinstance(tag_id, int | np.integer) or not 0 <= tag_id < N_IDS:
        raise ValueError(f"tag_id must be an integer in 0..{N_IDS - 1} (got {tag_id!r})")
    return _cells_cached(int(tag_id))


def tag_image(tag_id: int, px_per_cell: int = 10) -> np.ndarray:
    """(10·k, 10·k) uint8 image of the tag with its white margin (255 white, 0 black)."""
    cells = tag_cells(tag_id).astype(np.uint8) * 255
    return np.kron(cells, np.ones((px_per_cell, px_per_cell), dtype=np.uint8))


def cell_size_m(size_m: float) -> float:
    """Width of one cell in metres for a tag whose black border is ``size_m`` wide."""
    return size_m / BORDER_CELLS


def lookup_white(points_tag_m: np.ndarray, tag_id: int, size_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Black/white of a tag at points in its own frame.

    Args:
        points_tag_m: (N, 2) or (N, 3) points in the tag frame, metres (z is ignored).
        tag_id: the tag's id.
        size_m: width of the black border, metres.

    Returns:
        ``(white, inside)``: (N,) bool each; ``inside`` is False outside the printed square
        (``white`` is then True, like a white card the tag is printed on).
    """
    p = np.asarray(points_tag_m, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] not in (2, 3):
        raise ValueError(f"points_tag_m must have shape (N, 2) or (N, 3) (got {p.shape})")
    if not size_m > 0:
        raise ValueError(f"size_m must be > 0 (got {size_m})")
    cells = tag_cells(tag_id)
    cell = cell_size_m(size_m)
    half = TOTAL_CELLS / 2
    col = np.floor(p[:, 0] / cell + half).astype(np.int64)
    row = np.floor(p[:, 1] / cell + half).astype(np.int64)
    inside = (col >= 0) & (col < TOTAL_CELLS) & (row >= 0) & (row < TOTAL_CELLS)
    white = np.ones(p.shape[0], dtype=bool)
    white[inside] = cells[row[inside], col[inside]]
    return white, inside


def border_corners_tag_m(size_m: float) -> np.ndarray:
    """(4, 3) corners of the black border in the tag frame, in the detector's corner order.

    The order is the AprilTag library's (and pupil_apriltags' ``corners``): (-h, +h), (+h, +h),
    (+h, -h), (-h, -h) with ``h = size_m / 2`` — counter-clockwise in the image, starting at
    the bottom-left corner as a viewer reads the tag.
    """
    h = size_m / 2
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def quad_tag_m(size_m: float) -> tuple[np.ndarray, np.ndarray]:
    """The printed square (with margin) as two triangles in the tag frame.

    Returns:
        ``(vertices, triangles)``: (4, 3) float64 and (2, 3) int32, wound so that the face
        normal is -z (towards a viewer of the pattern).
    """
    h = size_m * TOTAL_CELLS / BORDER_CELLS / 2
    vertices = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
    # (v1 - v0) × (v2 - v0) = (+x) × (+x+y) = +z; reversed winding gives -z.
    triangles = np.array([[0, 2, 1], [0, 3, 2]], dtype=np.int32)
    return vertices, triangles


from smallcrop_pipelines.fruitlets.tags import DETECTOR_PIXEL_OFFSET, make_detector  # noqa: E402,F401  (re-exported)
