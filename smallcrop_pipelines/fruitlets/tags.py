"""AprilTag cluster ids (CONTRACTS.md §3): the id of the tag36h11 tag hung beside a cluster.

:func:`detect_tags` finds tags in a rectified left image with ``pupil-apriltags``;
:func:`cluster_tag` decides the capture's cluster id: exactly one distinct tag id must be seen.
No tag, or two different ids, is an :class:`~smallcrop_pipelines.errors.InputError` (reported per
capture, never guessed).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from smallcrop_pipelines.capture.rig import StereoRig
from smallcrop_pipelines.errors import InputError

#: The AprilTag library puts pixel centres at (0.5, 0.5); OpenCV, this project and the renderer
#: at integers. Subtract this from pupil_apriltags' ``corners`` (or add it to ``cx, cy`` given
#: to the detector) to compare with :func:`~smallcrop_pipelines.sim.render.project_points`.
DETECTOR_PIXEL_OFFSET = 0.5
#: Detections with more corrected bit errors than this are ignored (tag36h11 has a minimum
#: Hamming distance of 11; 0–1 corrected bits is a confident read, 2 happens on texture).
MAX_HAMMING = 1
#: Detections whose decision margin (mean contrast of the data bits, grey levels) is below this
#: are ignored as too faint to trust.
MIN_DECISION_MARGIN = 20.0


@lru_cache(maxsize=1)
def _safe_detector_class() -> type:
    import pupil_apriltags

    class SafeDetector(pupil_apriltags.Detector):
        """pupil_apriltags' detector with a teardown that does not crash.

        ``pupil_apriltags`` 1.0.4's ``Detector.__del__`` frees the tag families before
        ``apriltag_detector_destroy``, which then reads them (use after free: an occasional
        segmentation fault when a detector is garbage collected). Detaching the families first
        makes the later destroy calls safe.
        """

        def __del__(self) -> None:
            if getattr(self, "tag_detector_ptr", None) is not None:
                self.libc.apriltag_detector_clear_families.restype = None
                self.libc.apriltag_detector_clear_families(self.tag_detector_ptr)
            super().__del__()

    return SafeDetector


def make_detector(
    *, families: str = "tag36h11", nthreads: int = 1, quad_decimate: float = 2.0, **kwargs: object
) -> object:
    """A ``pupil_apriltags.Detector`` that can be deleted safely (see ``SafeDetector``).

    Args:
        families, nthreads, quad_decimate, **kwargs: as for ``pupil_apriltags.Detector``
            (``quad_decimate=1.0`` finds small, distant tags that the default 2.0 misses).
    """
    return _safe_detector_class()(families=families, nthreads=nthreads, quad_decimate=quad_decimate, **kwargs)


@dataclass(frozen=True)
class TagDetection:
    """One detected tag in a left image.

    Attributes:
        tag_id: the tag36h11 code.
        corners_px: (4, 2) corners in this project's pixel convention (pixel centres at integers),
            in the detector's order (counter-clockwise around the tag as a viewer reads it).
        center_px: (2,) the tag centre, same convention.
        hamming: corrected bit errors.
        decision_margin: the detector's confidence (grey levels).
    """

    tag_id: int
    corners_px: np.ndarray
    center_px: np.ndarray
    hamming: int
    decision_margin: float

    def shifted(self, dx: float, dy: float) -> TagDetection:
        """The same tag in pixels shifted by (dx, dy) (e.g. into a crop: minus its top-left)."""
        d = np.array([dx, dy], dtype=np.float64)
        return replace(self, corners_px=self.corners_px + d, center_px=self.center_px + d)

    @property
    def side_px(self) -> float:
        """Mean side length of the tag's black square in px."""
        c = self.corners_px
        return float(np.mean(np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1)))


@lru_cache(maxsize=4)
def _detector(quad_decimate: float) -> object:
    return make_detector(quad_decimate=quad_decimate)


def detect_tags(
    image: np.ndarray,
    *,
    quad_decimate: float = 1.0,
    max_hamming: int = MAX_HAMMING,
    min_decision_margin: float = MIN_DECISION_MARGIN,
) -> list[TagDetection]:
    """All confident tag36h11 detections in an image, best first (one per id: the best of duplicates).

    Args:
        image: (H, W, 3) RGB or (H, W) grey uint8.
        quad_decimate: the detector's decimation (1.0 finds small tags; 2.0 is twice as fast).
        max_hamming, min_decision_margin: see :data:`MAX_HAMMING`, :data:`MIN_DECISION_MARGIN`.
    """
    if image.ndim == 3:
        grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    else:
        grey = image
    found = _detector(float(quad_decimate)).detect(np.ascontiguousarray(grey, dtype=np.uint8))
    best: dict[int, TagDetection] = {}
    for d in found:
        if d.hamming > max_hamming or d.decision_margin < min_decision_margin:
            continue
        det = TagDetection(
            tag_id=int(d.tag_id),
            corners_px=np.asarray(d.corners, dtype=np.float64) - DETECTOR_PIXEL_OFFSET,
            center_px=np.asarray(d.center, dtype=np.float64) - DETECTOR_PIXEL_OFFSET,
            hamming=int(d.hamming),
            decision_margin=float(d.decision_margin),
        )
        if det.tag_id not in best or det.decision_margin > best[det.tag_id].decision_margin:
            best[det.tag_id] = det
    return sorted(best.values(), key=lambda t: -t.decision_margin)


def cluster_tag(tags: Sequence[TagDetection], path: str | Path) -> TagDetection:
    """The capture's cluster tag: the single distinct tag id seen.

    Raises:
        InputError: no tag (field ``tag``), or tags of two or more ids (ambiguous: the cluster is
            not guessed), naming the image ``path``.
    """
    if not tags:
        raise InputError(path, "tag", "no tag36h11 AprilTag found: the cluster id is unknown")
    ids = sorted({t.tag_id for t in tags})
    if len(ids) > 1:
        raise InputError(path, "tag", f"tags of {len(ids)} ids {ids} seen: the cluster id is ambiguous")
    return tags[0]


def tag_mask(tag: TagDetection, shape: tuple[int, int], *, margin: float = 0.25) -> np.ndarray:
    """(H, W) bool mask of the tag's printed square (its black border grown by ``margin`` of a
    side, covering the one-cell white margin), for excluding the tag from fruit detection."""
    c = tag.corners_px
    centre = c.mean(axis=0)
    grown = centre + (c - centre) * (1.0 + 2.0 * margin)
    mask = np.zeros(shape, dtype=np.uint8)
    cv2.fillConvexPoly(mask, np.round(grown).astype(np.int32), 1)
    return mask.astype(bool)


def tag_disparity(tag: TagDetection, disparity: np.ndarray) -> float:
    """Median finite disparity (px) over the tag's printed square shrunk by 5 % of a side (so no
    pixel of its surround counts); NaN when none."""
    values = disparity[tag_mask(tag, disparity.shape, margin=-0.05) & np.isfinite(disparity)]
    return float(np.median(values)) if values.size else float("nan")


#: The tag side assumed where the stereo gives no depth on the tag (m): the simulator's tags are
#: 2–4 cm, a printed cluster tag is of that order.
ASSUMED_TAG_SIDE_M = 0.03


def tag_depth_m(tag: TagDetection, disparity: np.ndarray, rig: StereoRig) -> float:
    """The tag's depth (m): from its disparity (:func:`tag_disparity`), else — no valid disparity
    on it — from its side in px as a tag of :data:`ASSUMED_TAG_SIDE_M`, as a last resort."""
    d_tag = tag_disparity(tag, disparity)
    if np.isfinite(d_tag):
        return rig.depth_m(d_tag)
    return rig.fx * ASSUMED_TAG_SIDE_M / max(tag.side_px, 1.0)


#: Least-median-of-squares first fit of the tag plane: hypotheses tried (planes through three
#: sampled points) and at most this many points scored for each (a fixed-seed sample: the pose
#: is deterministic).
POSE_HYPOTHESES = 64
POSE_SCORE_POINTS = 400
#: The plane is fitted to at most this many of the quad's valid pixels (an even spread of them):
#: a large tag has tens of thousands, and more do not make the plane any better.
POSE_MAX_POINTS = 4000


def _plane_of(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares plane (centroid, unit normal) of (N, 3) points."""
    centre = pts.mean(axis=0)
    q = pts - centre
    _, vecs = np.linalg.eigh(q.T @ q)
    return centre, vecs[:, 0]


def _lmeds_plane(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Plane (point, unit normal) with the least median absolute distance over a sample of the
    points, among planes through three sampled points, and that median."""
    rng = np.random.default_rng(0)
    n = len(pts)
    score = pts if n <= POSE_SCORE_POINTS else pts[rng.choice(n, POSE_SCORE_POINTS, replace=False)]
    idx = rng.integers(0, n, size=(POSE_HYPOTHESES, 3))
    p0, p1, p2 = pts[idx[:, 0]], pts[idx[:, 1]], pts[idx[:, 2]]
    normals = np.cross(p1 - p0, p2 - p0)
    norm = np.linalg.norm(normals, axis=1)
    ok = norm > 1e-12
    if not ok.any():
        centre, normal = _plane_of(pts)
        return centre, normal, float(np.median(np.abs((score - centre) @ normal)))
    normals, p0 = normals[ok] / norm[ok, None], p0[ok]
    dist = np.abs(score @ normals.T - np.sum(p0 * normals, axis=1))  # (points, hypotheses)
    med = np.median(dist, axis=0)
    best = int(np.argmin(med))
    return p0[best], normals[best], float(med[best])


def tag_pose_from_stereo(tag: TagDetection, disparity: np.ndarray, rig: StereoRig) -> np.ndarray | None:
    """``T_camera_tag`` (4×4) of a detected tag from the stereo disparity, without knowing its size.

    The valid disparities inside the tag's quad are back-projected (only the quad's pixels) and a
    plane is fitted to them (at most :data:`POSE_MAX_POINTS`, evenly spread) robustly: first the least-median-of-squares plane through three of
    the points (so a leaf or a fruit edge inside the quad cannot tilt it), then least squares
    over the points within 3 robust sigmas of it, twice; the four corner rays are intersected with
    that plane. Origin: the corners' mean; x: from the left to the right edge in the detector's
    corner order; z: the plane normal pointing away from the camera; y = z × x. The frame is the
    same every day for the same physical tag (corner order follows the code), so positions
    expressed in it can be compared across hand-held captures.

    Returns:
        The pose, or ``None`` when fewer than 30 valid disparities lie on the tag.
    """
    h, w = disparity.shape
    c = np.asarray(tag.corners_px, dtype=np.float64)
    x0, y0 = int(max(0, np.floor(c[:, 0].min()) - 1)), int(max(0, np.floor(c[:, 1].min()) - 1))
    x1, y1 = int(min(w, np.ceil(c[:, 0].max()) + 2)), int(min(h, np.ceil(c[:, 1].max()) + 2))
    if x1 <= x0 or y1 <= y0:
        return None
    local = TagDetection(tag.tag_id, c - [x0, y0], np.asarray(tag.center_px) - [x0, y0], 0, 0.0)
    quad = tag_mask(local, (y1 - y0, x1 - x0), margin=-0.05)
    d = disparity[y0:y1, x0:x1].astype(np.float64) + rig.doffs_px
    ys, xs = np.nonzero(quad & np.isfinite(d) & (d > 0))
    if xs.size < 30:
        return None
    if xs.size > POSE_MAX_POINTS:
        pick = np.linspace(0, xs.size - 1, POSE_MAX_POINTS).astype(np.int64)
        ys, xs = ys[pick], xs[pick]
    z = rig.fx * rig.baseline_m / d[ys, xs]
    pts = np.column_stack([(xs + x0 - rig.cx) * z / rig.fx, (ys + y0 - rig.cy) * z / rig.fy, z])
    centre, normal, med = _lmeds_plane(pts)
    sigma = 1.4826 * med + 1e-9
    for _ in range(2):
        keep = np.abs((pts - centre) @ normal) <= 3.0 * sigma + 1e-4
        if keep.sum() < 30:
            return None
        centre, normal = _plane_of(pts[keep])
        dist = (pts[keep] - centre) @ normal
        sigma = 1.4826 * np.median(np.abs(dist - np.median(dist))) + 1e-9
    if normal @ centre < 0:
        normal = -normal
    rays = np.column_stack(
        [(tag.corners_px[:, 0] - rig.cx) / rig.fx, (tag.corners_px[:, 1] - rig.cy) / rig.fy, np.ones(4)]
    )
    t = (centre @ normal) / (rays @ normal)
    corners = rays * t[:, None]
    origin = corners.mean(axis=0)
    x = (corners[1] + corners[2]) - (corners[0] + corners[3])
    x -= (x @ normal) * normal
    x /= np.linalg.norm(x)
    y = np.cross(normal, x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, y, normal])
    T[:3, 3] = origin
    return T
