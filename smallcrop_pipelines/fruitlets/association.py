"""Cross-day fruitlet association (thesis §5.2.4): observations, the track builder, the Hungarian baseline.

A :class:`CaptureObservation` is everything an associator may use about one capture: its
detections, their centres in the cluster tag's frame, and (for learned associators) the image,
the disparity and the rig. :func:`build_tracks` turns a pairwise matcher into tracks per tag:
captures are taken in (day, capture) order; each is matched against the latest earlier capture,
then — for fruitlets still unmatched — against older ones (up to ``lookback``) for tracks not
seen since; unmatched fruitlets start new tracks. A track takes at most one detection per
capture, so a fruitlet is never in two tracks of one capture.

:func:`hungarian_match` is the baseline matcher: minimum total distance between tag-relative
3-D centres, with a distance gate.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from smallcrop_pipelines.capture.rig import StereoRig
from smallcrop_pipelines.fruitlets.detections import FruitletDetection
from smallcrop_pipelines.fruitlets.tags import TagDetection

#: Default gate of the Hungarian baseline: centres farther apart than this (in the tag frame)
#: are never matched. Fruitlets of one cluster hang ~1–2 cm apart and move a few mm per day.
DEFAULT_GATE_M = 0.008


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
            float32 px and the rig, for associators that look at pixels; may be None.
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

    def __post_init__(self) -> None:
        if np.shape(self.centres_tag_m) != (len(self.detections), 3):
            raise ValueError(
                f"centres_tag_m must be ({len(self.detections)}, 3) (got {np.shape(self.centres_tag_m)})"
            )


#: A pairwise matcher: (earlier, later) -> pairs (detection id in earlier, detection id in later).
Matcher = Callable[[CaptureObservation, CaptureObservation], list[tuple[int, int]]]


def hungarian_match(
    previous: CaptureObservation,
    current: CaptureObservation,
    *,
    gate_m: float = DEFAULT_GATE_M,
    in_cluster_only: bool = False,
) -> list[tuple[int, int]]:
    """Minimum-distance one-to-one matching of tag-frame centres, pairs farther than ``gate_m`` dropped.

    Args:
        in_cluster_only: match only detections classified as in the tagged cluster (the growth
            model uses only those).
    """

    def usable(obs: CaptureObservation) -> np.ndarray:
        ok = np.all(np.isfinite(obs.centres_tag_m), axis=1)
        if in_cluster_only:
            ok &= np.array([d.in_cluster for d in obs.detections], dtype=bool).reshape(-1)
        return np.nonzero(ok)[0]

    ia, ib = usable(previous), usable(current)
    if ia.size == 0 or ib.size == 0:
        return []
    a, b = previous.centres_tag_m[ia], current.centres_tag_m[ib]
    cost = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    big = 1e6
    rows, cols = linear_sum_assignment(np.where(cost <= gate_m, cost, big))
    return [(int(ia[r]), int(ib[c])) for r, c in zip(rows, cols, strict=True) if cost[r, c] <= gate_m]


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
