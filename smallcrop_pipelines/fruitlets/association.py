"""Cross-day fruitlet association (thesis §5.2.4): observations, the track builder, the Hungarian baseline.

A :class:`CaptureObservation` is everything an associator may use about one capture: its
detections, their centres in the cluster tag's frame, and (for learned associators) the image,
the disparity and the rig. :func:`build_tracks` turns a pairwise matcher into tracks per tag:
captures are taken in (day, capture) order; each is matched against the latest earlier capture,
then — for fruitlets still unmatched — against older ones (up to ``lookback``) for tracks not
seen since; unmatched fruitlets start new tracks. A track takes at most one detection per
capture, so a fruitlet is never in two tracks of one capture.

:func:`hungarian_match` is the baseline matcher: minimum total distance between tag-relative
3-D centres, with a distance gate; then (:func:`reprojection_match`) the fruit still unmatched are
paired where one's centre, seen from the other capture, falls on the other's silhouette (within two
radii of its centre) — for fruit whose stereo depth failed in one of the two captures — and
(:func:`ray_match`) fruit whose depth failed in both where their viewing rays from the two
captures pass within a radius of each other (the two days' camera poses triangulate the fruit).
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from smallcrop_pipelines.capture.rig import StereoRig
from smallcrop_pipelines.fruitlets.detections import FruitletDetection
from smallcrop_pipelines.fruitlets.tags import TagDetection

#: Default gate of the Hungarian baseline: centres farther apart than this (in the tag frame)
#: are never matched. Fruitlets of one cluster hang ~1–2 cm apart and move a few mm per day.
DEFAULT_GATE_M = 0.008
#: Second stage of the Hungarian baseline (:func:`reprojection_match`): a fruit's centre from one
#: capture, projected into the other, must land within this many radii of the other detection's
#: mask centroid — the fruit's radius as its mask shows it
#: (:attr:`~smallcrop_pipelines.fruitlets.detections.FruitletDetection.radius_px`, the larger of
#: ``sqrt(area / pi)`` and half the box's longer side; the equivalent radius ``sqrt(area / pi)``
#: alone until 2026-12-22, which for a fruit mostly hidden is a fraction of its radius while its
#: centroid lies about a radius off its centre: on the development seasons 300–305 and 302–307,
#: truth masks, the baseline 98.7 → 99.2 % at the default levels and 85.4 → 86.1 % at the hard
#: ones, baseline+gnn 99.0 → 99.3 % and 95.3 → 95.8 %, with the rest of that day's changes).
#: Two radii: a neighbour of the
#: same size touching the fruit has its centre two radii from the fruit's, so inside that a
#: projected centre is nearer to this fruit than to any neighbour it does not hide; and the
#: budget of one fruit between two days fills about that much — its mask centroid leaves the
#: centre's projection when part of it is hidden (up to ~0.4 r for half a disc), the stored centre
#: was, when this was chosen, the visible surface's (~0.7 r in front of the centre, so from another
#: viewpoint it shifts sideways by up to that; it is the fruit's centre since 2026-12-18,
#: :mod:`~smallcrop_pipelines.fruitlets.centres`), and growth, sway and the tag pose add ~1–3 mm
#: (``ANCHOR_GATE_M``), 0.3–1 r for a 3–5 mm radius. On the development seeds (truth detector
#: with its faults; 304–309 and 310–313 default, 304–309 and 302–303 hard — the last two sets
#: with the SGBM band before 2026-12-18; a scratch re-implementation of both stages) the target
#: fruit right went 96.6 /
#: 93.7 / 77.1 / 77.9 % with 1.0 radii (the first version: "inside the silhouette"), 98.2 / 94.9 /
#: 79.6 / 78.5 % with 2.0, 98.6 / 95.9 / 80.4 / 82.9 % with 3.0 but with more pairs of a fruit that
#: was gone (5 against 2 on 302–303); the true pairs the first version missed were mostly 1.1–2.0
#: radii off. The association benchmark's development sets (300–303, this code): 96.9 / 86.3 /
#: 100.0 % → 98.7 / 86.4 / 100.0 % (default / hard / classical detections).
#:
#: Why a second stage: the gate of the first is in 3-D, and the depth of a fruit is its weak
#: coordinate. On the development seeds (300–301, default setting) 24 of 227 true pairs failed
#: the 8 mm gate with the measured centres but none with the true ones: in 4 % of detections SGBM
#: put the whole smooth fruit 14–70 mm off in depth (an occluder's disparity carried over, or a
#: fruit nearer than the search range), or found no valid disparity on it at all. The image
#: position of such a fruit is still right, and so is the tag pose (0.3° median error).
REPROJECTION_TOLERANCE = 2.0
#: A detection's depth is trusted when at least this share of its mask pixels has a valid
#: disparity (:func:`~smallcrop_pipelines.fruitlets.centres.depth_support`); the reprojection
#: stage re-pairs only detections with less (or no centre). Half: on the development seeds 90 % of
#: the centres within 6 mm of the truth had at least 0.69 of their mask valid (5 %: 0.42), while
#: the grossly wrong ones mostly had under 0.4 — SGBM's texture test leaves a smooth fruit mostly
#: invalid, and the few values left on it are often an occluder's carried over. Letting every
#: leftover pair in instead cost precision in the hard setting (a fruit hidden behind one that
#: fell, seen the day after, lies inside the fallen one's silhouette). Keeping weak-depth
#: detections out of the 3-D stage (so that they meet only in this one) was worse on the
#: development seeds (233 → 231 of 244 target fruit right at the default setting, 223 → 217 of 262
#: in the hard one): their centres are often right, and in 3-D they match fruit that moved along
#: the line of sight, which the silhouette test cannot. They come second there instead: the 3-D
#: stage pairs two trusted depths first (:func:`hungarian_match`; on the development seasons
#: 300–305, truth masks, this alone: the baseline 98.2 → 98.4 %, baseline+gnn 98.5 → 98.7 % at
#: the default levels; 302–307 at the hard ones unchanged, 85.4 and 95.3 %; scratch, 2026-12-22:
#: a weak centre 2.5 mm from a trusted one had taken it from its partner 2.7 mm away).
MIN_DEPTH_SUPPORT = 0.5
#: Last stage of the Hungarian baseline (:func:`ray_match`), for pairs whose depth is weak in both
#: captures: the two viewing rays (camera centre through the mask centroid, in the tag frame) must
#: pass within this many radii of each other, each detection's radius taken at the depth of its
#: ray's closest point. One radius: the miss of a true pair is what the fruit moved across the
#: rays plus its centroid's shift when part of it is hidden — the anchors' 3.1 mm budget
#: (:data:`~smallcrop_pipelines.association.ANCHOR_GATE_M`, 0.6–1 r at a 3–5 mm radius) and up to
#: ~0.4 r — while a touching neighbour's centre is two radii away, and only the part of that
#: across the rays counts, so the tolerance stays at half of it. No depth is used, so nothing
#: tells a fruit from one behind it on the same ray from both days: it pairs only what the other
#: stages left. On the development seeds (truth detector with its faults, 300–309 default and
#: 302–309 hard; centres as :mod:`~smallcrop_pipelines.fruitlets.centres` makes them since
#: 2026-12-18): in the default setting, true both-weak pairs passed within 1.1 mm (median; 90 %:
#: 2.1 mm, all within 3.7 mm) with rays 13° apart (median), and 10 % of the wrong both-weak pairs
#: within 4 mm. Target fruit right: the baseline 98.4 → 98.9 % (default) and 85.6 → 85.8 %
#: (hard); baseline+gnn (the weights shipped then) 98.3 → 98.6 % and 95.2 → 95.2 %.
RAY_TOLERANCE = 1.0


@dataclass(frozen=True, eq=False)
class CaptureObservation:
    """One capture as an associator sees it.

    Attributes:
        day: the capture day.
        capture: the capture's name (unique within a day).
        tag_id: the cluster tag id.
        detections: the capture's detections; the detection id is the index.
        centres_tag_m: (N, 3) fruit centres in the tag frame in metres (NaN where the disparity
            gave none).
        tag: the tag detection (image corners).
        T_camera_tag: (4, 4) tag pose in the camera, or None when the stereo gave none.
        image, disparity, rig: the rectified left image (H, W, 3) uint8, its disparity (H, W)
            float32 px and the rig, for associators that look at pixels; may be None. The image
            and disparity may be a crop of the capture (see ``pixel_offset``).
        pixel_offset: (x, y) capture pixel of ``image[0, 0]`` and ``disparity[0, 0]`` when they
            are a crop ((0, 0): from the capture's corner). Detections and the tag stay in the
            capture's pixels; :meth:`pixel_detections` and :meth:`pixel_tag` are in the crop's.
        depth_support: (N,) share of each detection's mask with a valid disparity
            (:func:`~smallcrop_pipelines.fruitlets.centres.depth_support`; NaN: unknown), or None
            (then measured on ``disparity`` when there is one).
    """

    day: dt.date
    capture: str
    tag_id: int
    detections: Sequence[FruitletDetection]
    centres_tag_m: np.ndarray
    tag: TagDetection | None = None
    T_camera_tag: np.ndarray | None = None
    image: np.ndarray | None = field(default=None, repr=False)
    disparity: np.ndarray | None = field(default=None, repr=False)
    rig: StereoRig | None = None
    depth_support: np.ndarray | None = None
    pixel_offset: tuple[int, int] = (0, 0)

    def __post_init__(self) -> None:
        if np.shape(self.centres_tag_m) != (len(self.detections), 3):
            raise ValueError(
                f"centres_tag_m must be ({len(self.detections)}, 3) (got {np.shape(self.centres_tag_m)})"
            )
        if self.depth_support is not None and np.shape(self.depth_support) != (len(self.detections),):
            raise ValueError(
                f"depth_support must be ({len(self.detections)},) (got {np.shape(self.depth_support)})"
            )

    def pixel_detections(self) -> Sequence[FruitletDetection]:
        """The detections in the pixels of ``image`` and ``disparity`` (see ``pixel_offset``)."""
        dx, dy = self.pixel_offset
        return self.detections if dx == dy == 0 else [d.shifted(-dx, -dy) for d in self.detections]

    def pixel_tag(self) -> TagDetection | None:
        """The tag in the pixels of ``image`` and ``disparity`` (see ``pixel_offset``)."""
        dx, dy = self.pixel_offset
        return self.tag if self.tag is None or dx == dy == 0 else self.tag.shifted(-dx, -dy)

    def weak_depth(self) -> np.ndarray:
        """(N,) bool: the detection's centre is missing, or its depth rests on less than
        :data:`MIN_DEPTH_SUPPORT` of its mask (unknown support counts as enough)."""
        weak = ~np.all(np.isfinite(self.centres_tag_m), axis=1)
        support = self.depth_support
        if support is None and self.disparity is not None and self.rig is not None:
            from smallcrop_pipelines.fruitlets.centres import depth_supports

            support = depth_supports(self.pixel_detections(), self.disparity, self.rig)
        if support is not None:
            weak |= np.asarray(support, dtype=np.float64) < MIN_DEPTH_SUPPORT  # NaN: False
        return weak


#: A pairwise matcher: (earlier, later) -> pairs (detection id in earlier, detection id in later).
Matcher = Callable[[CaptureObservation, CaptureObservation], list[tuple[int, int]]]


def hungarian_match(
    previous: CaptureObservation,
    current: CaptureObservation,
    *,
    gate_m: float = DEFAULT_GATE_M,
    in_cluster_only: bool = False,
    reprojection_tolerance: float | None = REPROJECTION_TOLERANCE,
    rays: bool = True,
) -> list[tuple[int, int]]:
    """Minimum-distance one-to-one matching of tag-frame centres, pairs farther than ``gate_m`` dropped,
    then :func:`reprojection_match` and :func:`ray_match` among the detections left
    (``reprojection_tolerance=None``: the first stage alone).

    The first stage matches the pairs whose two depths are trusted (neither
    :meth:`CaptureObservation.weak_depth`) first, then any pair among the detections those left: a
    weak centre's depth may be far off along its viewing ray, so its distance to a fruit says less
    than a trusted pair's, and it must not take a trusted centre from that one's partner.

    Args:
        in_cluster_only: match only detections classified as in the tagged cluster (the growth
            model uses only those).
        reprojection_tolerance: of the second stage (:data:`REPROJECTION_TOLERANCE`).
        rays: run the last stage (:func:`ray_match`) after the second; the gnn associator's
            anchors leave it to run after the network.
    """
    ia = _candidates(previous, in_cluster_only, need_centre=True)
    ib = _candidates(current, in_cluster_only, need_centre=True)
    pairs: list[tuple[int, int]] = []
    if ia.size and ib.size:
        a, b = previous.centres_tag_m[ia], current.centres_tag_m[ib]
        cost = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
        # pairs of two trusted depths first, then the rest among the detections they left
        trusted = ~previous.weak_depth()[ia][:, None] & ~current.weak_depth()[ib][None, :]
        pairs = _assign(np.where(trusted, cost, np.inf), gate_m, ia, ib)
        used_a, used_b = {p for p, _ in pairs}, {c for _, c in pairs}
        ra = np.array([k for k, i in enumerate(ia) if i not in used_a], dtype=np.int64)
        rb = np.array([k for k, j in enumerate(ib) if j not in used_b], dtype=np.int64)
        if ra.size and rb.size:
            pairs += _assign(cost[np.ix_(ra, rb)], gate_m, ia[ra], ib[rb])
    if reprojection_tolerance is not None:
        pairs += reprojection_match(
            previous, current, pairs, tolerance=reprojection_tolerance, in_cluster_only=in_cluster_only
        )
        if rays:
            pairs += ray_match(previous, current, pairs, in_cluster_only=in_cluster_only)
    return pairs


def reprojection_match(
    previous: CaptureObservation,
    current: CaptureObservation,
    taken: Sequence[tuple[int, int]] = (),
    *,
    tolerance: float = REPROJECTION_TOLERANCE,
    in_cluster_only: bool = False,
) -> list[tuple[int, int]]:
    """One-to-one pairs among the detections not in ``taken``, by where each one's centre is seen
    from the other capture.

    For detections ``a`` (of ``previous``) and ``b`` where ``a``'s depth is weak
    (:meth:`CaptureObservation.weak_depth`), the cost is ``b``'s tag-frame centre projected into
    ``previous``'s image: its distance to ``a``'s mask centroid over ``a``'s radius
    (:attr:`~FruitletDetection.radius_px`); the same with the roles swapped where ``b``'s is weak;
    the smaller of the two. Each needs only the *other* detection's centre, so a fruit whose depth is wrong or
    missing in one capture is still paired when it is right in the other. Pairs costing more than
    ``tolerance`` are dropped (:data:`REPROJECTION_TOLERANCE`).

    Returns no pairs when either capture lacks its tag pose or its rig.
    """
    ia, ib = _leftovers(previous, current, taken, in_cluster_only)
    if ia.size == 0 or ib.size == 0:
        return []
    weak_a, weak_b = previous.weak_depth()[ia], current.weak_depth()[ib]
    if not (weak_a.any() or weak_b.any()):
        return []
    seen_a = _silhouette_distance(previous, ia, current.centres_tag_m[ib])  # (len(ia), len(ib))
    seen_b = _silhouette_distance(current, ib, previous.centres_tag_m[ia]).T
    seen_a[~weak_a, :] = np.nan
    seen_b[:, ~weak_b] = np.nan
    cost = np.fmin(seen_a, seen_b)  # NaN: neither side weak with the other's centre known
    return _assign(np.where(np.isfinite(cost), cost, np.inf), tolerance, ia, ib)


def ray_match(
    previous: CaptureObservation,
    current: CaptureObservation,
    taken: Sequence[tuple[int, int]] = (),
    *,
    tolerance: float = RAY_TOLERANCE,
    in_cluster_only: bool = False,
) -> list[tuple[int, int]]:
    """One-to-one pairs among the detections not in ``taken`` whose depth is weak in both captures
    (:meth:`CaptureObservation.weak_depth`), by how close their viewing rays pass.

    Each detection's ray runs from its camera's centre through its mask centroid, in the tag frame
    (the capture's tag pose). The cost of a pair is the rays' closest distance in each detection's
    radii (:attr:`~FruitletDetection.radius_px`, taken at the depth of its ray's closest point), the
    larger of the two; pairs whose closest points are not in front of both cameras, or whose rays
    are parallel, get none. Pairs costing more than ``tolerance`` (:data:`RAY_TOLERANCE`) are dropped.

    Returns no pairs when either capture lacks its tag pose or its rig.
    """
    ia, ib = _leftovers(previous, current, taken, in_cluster_only)
    if ia.size == 0 or ib.size == 0:
        return []
    ia, ib = ia[previous.weak_depth()[ia]], ib[current.weak_depth()[ib]]
    if ia.size == 0 or ib.size == 0:
        return []
    oa, da, ra = _viewing_rays(previous, ia)
    ob, db, rb = _viewing_rays(current, ib)
    normal = np.cross(da[:, None, :], db[None, :, :])  # (len(ia), len(ib), 3)
    nn = np.einsum("ijk,ijk->ij", normal, normal)
    w = ob - oa
    with np.errstate(invalid="ignore", divide="ignore"):
        miss = np.abs(normal @ w) / np.sqrt(nn)
        ta = np.einsum("ijk,ijk->ij", np.cross(w, db)[None, :, :], normal) / nn  # along a's ray
        tb = np.einsum("ijk,ijk->ij", np.cross(w, da)[:, None, :], normal) / nn  # along b's ray
        cost = np.fmax(miss / (ra[:, None] * ta), miss / (rb[None, :] * tb))
    ok = (nn > 1e-12) & (ta > 0) & (tb > 0)
    return _assign(np.where(ok & np.isfinite(cost), cost, np.inf), tolerance, ia, ib)


def _viewing_rays(obs: CaptureObservation, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The camera centre (3,) in the tag frame, the unit ray (len(rows), 3) through each detection's
    mask centroid and each one's angular radius (rad; ``radius_px / fx``; NaN for an empty
    mask)."""
    T, rig = obs.T_camera_tag, obs.rig
    R, t = T[:3, :3], T[:3, 3]
    dirs = np.full((rows.size, 3), np.nan)
    radius = np.full(rows.size, np.nan)
    for k, i in enumerate(rows):
        seen = _centroid_radius(obs.detections[int(i)])
        if seen is None:
            continue
        (u, v), radius_px = seen
        ray = R.T @ np.array([(u - rig.cx) / rig.fx, (v - rig.cy) / rig.fy, 1.0])
        dirs[k] = ray / np.linalg.norm(ray)
        radius[k] = radius_px / rig.fx
    return -R.T @ t, dirs, radius


def _leftovers(
    previous: CaptureObservation,
    current: CaptureObservation,
    taken: Sequence[tuple[int, int]],
    in_cluster_only: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """The candidate detections of each capture not in ``taken`` (none when either capture lacks
    its tag pose or its rig: the later stages need both)."""
    empty = np.zeros(0, dtype=np.int64)
    if any(o.T_camera_tag is None or o.rig is None for o in (previous, current)):
        return empty, empty
    used_a, used_b = {p for p, _ in taken}, {c for _, c in taken}
    ia = np.array([i for i in _candidates(previous, in_cluster_only) if i not in used_a], dtype=np.int64)
    ib = np.array([j for j in _candidates(current, in_cluster_only) if j not in used_b], dtype=np.int64)
    return ia, ib


def _centroid_radius(det: FruitletDetection) -> tuple[np.ndarray, float] | None:
    """A detection's mask centroid (capture px) and radius (:attr:`~FruitletDetection.radius_px`,
    px, at least 0.5); None for an empty mask."""
    ys, xs = np.nonzero(det.mask)
    if xs.size == 0:
        return None
    centroid = np.array([xs.mean() + det.origin[0], ys.mean() + det.origin[1]])
    return centroid, max(det.radius_px, 0.5)


def _candidates(obs: CaptureObservation, in_cluster_only: bool, need_centre: bool = False) -> np.ndarray:
    ok = np.ones(len(obs.detections), dtype=bool)
    if need_centre:
        ok &= np.all(np.isfinite(obs.centres_tag_m), axis=1)
    if in_cluster_only:
        ok &= np.array([d.in_cluster for d in obs.detections], dtype=bool).reshape(-1)
    return np.nonzero(ok)[0]


def _assign(cost: np.ndarray, gate: float, ia: np.ndarray, ib: np.ndarray) -> list[tuple[int, int]]:
    """Minimum-cost one-to-one pairs of ``cost`` (rows ``ia``, columns ``ib``) within ``gate``."""
    from scipy.optimize import linear_sum_assignment  # imported here: ~0.6 s, only the season needs it

    big = 1e6
    rows, cols = linear_sum_assignment(np.where(cost <= gate, cost, big))
    return [(int(ia[r]), int(ib[c])) for r, c in zip(rows, cols, strict=True) if cost[r, c] <= gate]


def _silhouette_distance(obs: CaptureObservation, rows: np.ndarray, points_tag: np.ndarray) -> np.ndarray:
    """(len(rows), len(points)) distance of each tag-frame point, projected into ``obs``'s left
    image, from each detection's mask centroid, in the detection's radii (NaN: the
    point is unknown or not in front of the camera)."""
    T, rig = obs.T_camera_tag, obs.rig
    cam = np.asarray(points_tag, dtype=np.float64).reshape(-1, 3) @ T[:3, :3].T + T[:3, 3]
    with np.errstate(invalid="ignore", divide="ignore"):
        z = np.where(cam[:, 2] > 0, cam[:, 2], np.nan)
        uv = np.stack([rig.fx * cam[:, 0] / z + rig.cx, rig.fy * cam[:, 1] / z + rig.cy], axis=1)
    out = np.empty((rows.size, uv.shape[0]))
    for k, i in enumerate(rows):
        seen = _centroid_radius(obs.detections[int(i)])
        if seen is None:
            out[k] = np.nan
            continue
        centroid, radius = seen
        out[k] = np.linalg.norm(uv - centroid, axis=1) / radius
    return out


def track_id_for(obs: CaptureObservation, detection_id: int) -> str:
    """The id of a track started by a detection: ``<tag>/<day>/<capture>/<detection>`` (stable on re-runs)."""
    return f"{obs.tag_id}/{obs.day.isoformat()}/{obs.capture}/{detection_id}"


def build_tracks(
    observations: Sequence[CaptureObservation], matcher: Matcher, *, lookback: int = 2
) -> dict[tuple[dt.date, str, int], str]:
    """Track ids of every detection of one tag's captures.

    Args:
        observations: captures of one tag (any order; sorted by (day, capture) here).
        matcher: pairwise matcher (see :data:`Matcher`); its pairs must be one-to-one.
        lookback: how many earlier captures a still-unmatched detection is compared with.

    Returns:
        ``(day, capture, detection_id) -> track_id`` for every detection.

    Raises:
        ValueError: observations of more than one tag, or a matcher that returned a detection twice.
    """
    obs = sorted(observations, key=lambda o: (o.day, o.capture))
    if len({o.tag_id for o in obs}) > 1:
        raise ValueError(
            f"build_tracks takes one tag's captures (got tags {sorted({o.tag_id for o in obs})})"
        )
    tracks: dict[tuple[dt.date, str, int], str] = {}
    last_seen: dict[str, int] = {}  # track -> index of the latest observation holding it
    for i, cur in enumerate(obs):
        taken: set[str] = set()
        assigned: dict[int, str] = {}
        for j in range(i - 1, max(-1, i - 1 - lookback), -1):
            prev = obs[j]
            pairs = matcher(prev, cur)
            if len({p for p, _ in pairs}) != len(pairs) or len({c for _, c in pairs}) != len(pairs):
                raise ValueError(f"matcher returned a detection twice for {prev.capture} -> {cur.capture}")
            for p, c in pairs:
                if c in assigned:
                    continue
                track = tracks.get((prev.day, prev.capture, p))
                if track is None or track in taken or last_seen.get(track) != j:
                    continue
                assigned[c] = track
                taken.add(track)
            if len(assigned) == len(cur.detections):
                break
        for k in range(len(cur.detections)):
            track = assigned.get(k) or track_id_for(cur, k)
            tracks[(cur.day, cur.capture, k)] = track
            last_seen[track] = i
    return tracks
