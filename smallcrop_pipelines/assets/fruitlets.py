"""The fruitlet pipeline (thesis ch. 5): per capture tags -> masks -> sizes; across days tracks.

Per capture (``captures`` partitions of the ``fruitlets/`` section)::

    rectified_frames ─> cluster_tags ─┐
    disparities ──────────────────────┴─> fruitlet_masks ─> fruitlet_sizes (DuckDB, pool duckdb_writer)

Across the season (not partitioned)::

    fruitlet_sizes (all captures) ─> fruitlet_tracks (DuckDB) ─> fruitlet_growth ─> growth_summary

Every capture gets one row in the project table ``fruitlet_captures`` saying what happened
(``status`` ``ok`` / ``no_tag`` / ``ambiguous_tag`` / ``no_fruitlets``, with the reason), so no
capture is dropped silently; a capture without a usable tag is not sized (its cluster is
unknown, and nothing is guessed). A detection whose centre has no valid disparity keeps its
row in ``fruitlet_sizes`` with ``diameter_mm`` NULL and the reason in ``outcome``.
"""

import datetime as dt
from collections.abc import Iterator
from pathlib import Path

import cv2
import dagster as dg
import numpy as np
import pandas as pd

from smallcrop_pipelines.assets.batch import CaptureOutput, materialize_captures
from smallcrop_pipelines.assets.captures import capture_asset
from smallcrop_pipelines.assets.metadata import markdown_table, preview, timed
from smallcrop_pipelines.assets.stereo import _rig_of, disparities, rectified_frames
from smallcrop_pipelines.capture.rig import linear_rgb
from smallcrop_pipelines.errors import InputError
from smallcrop_pipelines.fruitlets.association import CaptureObservation, build_tracks
from smallcrop_pipelines.fruitlets.centres import depth_supports, fruit_centres_tag, half_window_of
from smallcrop_pipelines.fruitlets.detections import FruitletDetection, pack, unpack
from smallcrop_pipelines.fruitlets.sizing import size_record
from smallcrop_pipelines.fruitlets.tags import (
    TagDetection,
    cluster_tag,
    detect_tags,
    tag_depth_m,
    tag_pose_from_stereo,
)
from smallcrop_pipelines.fruitlets.views import RIGHT, right_view_disparity, segment_right, size_views
from smallcrop_pipelines.resources.association import FruitletAssociator
from smallcrop_pipelines.resources.segmentation import FruitletSegmenter
from smallcrop_pipelines.resources.stores import ArrayStoreResource, TableStoreResource

GROUP = "fruitlets"


def _tags_from_arrays(arrays: dict[str, np.ndarray]) -> list[TagDetection]:
    return [
        TagDetection(int(i), c.astype(np.float64), c.mean(axis=0), int(h), float(m))
        for i, c, h, m in zip(
            arrays["tag_ids"], arrays["corners_px"], arrays["hamming"], arrays["decision_margin"], strict=True
        )
    ]


@capture_asset(
    group_name=GROUP,
    code_version="1",
    deps=[rectified_frames],
    kinds={"zarr"},
)
def cluster_tags(context: dg.AssetExecutionContext, arrays: ArrayStoreResource):
    """AprilTags (tag36h11) in the left image and the capture's cluster id (CONTRACTS.md §3).

    Zarr group ``cluster_tags/<key>``: ``tag_ids`` (N,), ``corners_px`` (N, 4, 2), ``hamming``,
    ``decision_margin``; attrs ``tag_id`` (None unless exactly one id is seen), ``status``
    (``ok``, ``no_tag``, ``ambiguous_tag``) and ``error``.
    """
    yield from materialize_captures(context, lambda key: _cluster_tags(context, arrays, key))


def _cluster_tags(context: dg.AssetExecutionContext, arrays: ArrayStoreResource, key: str) -> CaptureOutput:
    _, frame_attrs = _rig_of(arrays, key)
    left = arrays.read_array("rectified_frames", key, "left")
    timings: dict[str, float] = {}
    with timed(timings, "detect_s"):
        tags = detect_tags(left)
    image_path = f"{frame_attrs['relpath']}/left.png"
    status, error, tag_id = "ok", None, None
    try:
        tag_id = cluster_tag(tags, image_path).tag_id
    except InputError as err:
        status = "no_tag" if not tags else "ambiguous_tag"
        error = str(err)
        context.log.warning(error)
    arrays.write(
        "cluster_tags",
        key,
        {
            "tag_ids": np.array([t.tag_id for t in tags], dtype=np.int32),
            "corners_px": np.array([t.corners_px for t in tags], dtype=np.float64).reshape(-1, 4, 2),
            "hamming": np.array([t.hamming for t in tags], dtype=np.int32),
            "decision_margin": np.array([t.decision_margin for t in tags], dtype=np.float64),
        },
        attrs={"tag_id": tag_id, "status": status, "error": error, **timings},
    )
    return CaptureOutput(
        metadata={
            "capture": frame_attrs["relpath"],
            "tag_id": dg.MetadataValue.int(tag_id) if tag_id is not None else dg.MetadataValue.text("none"),
            "status": status,
            "tags_seen": len(tags),
            **timings,
        }
    )


def _overlay(image: np.ndarray, detections: list[FruitletDetection], tag: TagDetection | None) -> np.ndarray:
    out = image.copy()
    for det in detections:
        ox, oy = (int(v) for v in det.origin)
        contours, _ = cv2.findContours(
            det.mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE, offset=(ox, oy)
        )
        colour = (255, 220, 0) if det.in_cluster else (0, 200, 255)
        cv2.drawContours(out, contours, -1, colour, 2)
    if tag is not None:
        cv2.polylines(out, [np.round(tag.corners_px).astype(np.int32)], True, (255, 0, 255), 3)
    return out


@capture_asset(
    group_name=GROUP,
    code_version="3",
    deps=[cluster_tags, disparities],
    kinds={"zarr"},
)
def fruitlet_masks(
    context: dg.AssetExecutionContext, segmentation: FruitletSegmenter, arrays: ArrayStoreResource
):
    """Fruitlet detections of the capture: one mask per fruitlet, a score and the cluster class.

    Computed by the configured segmentation backend (classical by default) from the left image,
    the disparity and the cluster tag; nothing runs for a capture without a usable tag. Zarr
    group ``fruitlet_masks/<key>``: the packed detections
    (:func:`~smallcrop_pipelines.fruitlets.detections.pack`) and ``T_camera_tag`` (4, 4; NaN
    when the stereo gave no tag pose); attrs ``tag_id``, ``status``, ``error``, backend.
    """
    yield from materialize_captures(context, lambda key: _masks(context, segmentation, arrays, key))


#: The coarsest imaging of a cluster (px per mm at its tag's depth) any measurement of this
#: project covers: the 720×540 seasons of BENCHMARKS.md (*Other rigs*; 2.5–4.4 px/mm at 0.2–0.35
#: m). A capture coarser than this is segmented and sized as any other, with a warning.
COARSEST_MEASURED_PX_PER_MM = 2.5


def _masks(
    context: dg.AssetExecutionContext, segmentation: FruitletSegmenter, arrays: ArrayStoreResource, key: str
) -> CaptureOutput:
    rig, frame_attrs = _rig_of(arrays, key)
    tag_attrs = arrays.attrs("cluster_tags", key)
    status, error, tag_id = tag_attrs["status"], tag_attrs["error"], tag_attrs["tag_id"]
    detections: list[FruitletDetection] = []
    right_detections: list[FruitletDetection] = []
    right_region = None
    T_camera_tag = np.full((4, 4), np.nan)
    timings: dict[str, float] = {}
    tag = None
    px_per_mm = None
    left = arrays.read_array("rectified_frames", key, "left")
    if status == "ok":
        tags = [t for t in _tags_from_arrays(arrays.read("cluster_tags", key)) if t.tag_id == tag_id]
        tag = tags[0]
        disp = arrays.read_array("disparities", key, "disparity_px")
        px_per_mm = round(rig.fx / (1000.0 * tag_depth_m(tag, disp, rig)), 2)
        if px_per_mm < COARSEST_MEASURED_PX_PER_MM:
            context.log.warning(
                f"{frame_attrs['relpath']}: the cluster is imaged at {px_per_mm:g} px/mm (fx {rig.fx:g} px "
                f"at the tag's depth), coarser than any rig this project measured "
                f"({COARSEST_MEASURED_PX_PER_MM:g} px/mm): its sizes may be less accurate than BENCHMARKS.md's"
            )
        with timed(timings, "segment_s"):
            detections = segmentation.segment(left, disp, rig, tag)
        if segmentation.right_view and detections:
            right = arrays.read_array("rectified_frames", key, "right")
            with timed(timings, "segment_right_s"):
                right_detections, _, right_region = segment_right(
                    segmentation.segment_region, right, disp, rig, tag, detections
                )
        pose = tag_pose_from_stereo(tag, disp, rig)
        if pose is not None:
            T_camera_tag = pose
        if not detections:
            status, error = "no_fruitlets", f"{frame_attrs['relpath']}: no fruitlets detected"
            context.log.warning(error)
    backend = segmentation.describe()
    arrays.write(
        "fruitlet_masks",
        key,
        {**pack(detections), **pack(right_detections, prefix=RIGHT), "T_camera_tag": T_camera_tag},
        attrs={
            "tag_id": tag_id,
            "status": status,
            "error": error,
            "backend": backend,
            "right_region": None if right_region is None else list(right_region),
            **timings,
        },
    )
    n_in = sum(d.in_cluster for d in detections)
    return CaptureOutput(
        metadata={
            "capture": frame_attrs["relpath"],
            "status": status,
            "detections": len(detections),
            "in_cluster": n_in,
            "right_view_detections": len(right_detections),
            **({} if px_per_mm is None else {"cluster_px_per_mm": px_per_mm}),
            "backend": dg.MetadataValue.json(backend),
            **timings,
            "masks": preview(_overlay(left, detections, tag), title="masks"),
        }
    )


def _day_and_name(frame_attrs: dict) -> tuple[dt.date | None, str]:
    day = dt.date.fromisoformat(frame_attrs["day"]) if frame_attrs.get("day") else None
    return day, Path(frame_attrs["relpath"]).name


@capture_asset(
    group_name=GROUP,
    code_version="5",
    deps=[fruitlet_masks],
    pool="duckdb_writer",
    kinds={"duckdb"},
)
def fruitlet_sizes(context: dg.AssetExecutionContext, arrays: ArrayStoreResource, tables: TableStoreResource):
    """Ellipse sizes of the capture's fruitlets -> table ``fruitlet_sizes`` (CONTRACTS.md §6).

    ``diameter_mm = diameter_px · Z / fx`` with ``Z`` the depth of the largest disparity in a square
    window at the fruit centre and ``diameter_px`` the diameter of the circle fitted to the outline
    (:mod:`smallcrop_pipelines.fruitlets.sizing`; ``major_px``, ``minor_px``: its
    ``cv2.fitEllipse`` ellipse). Extra columns:
    ``capture_key``, ``outcome`` (why ``diameter_mm`` is NULL), ``n_fit_points``, ``outline_seen`` (the
    share of the outline seen unoccluded: under 0.8 the fruit is not sized), ``diameter_px``, the fruit
    centre in the cluster tag's frame ``x_tag_m, y_tag_m, z_tag_m`` (for association: the median
    3-D point of the mask, :func:`~smallcrop_pipelines.fruitlets.centres.fruit_centre_camera`) and
    ``depth_support``, the share of the mask with a valid disparity, 0 for a sliver no wider than the
    disparity backend's matching block (under 0.5 the associator trusts the centre's image
    position but not its depth; :func:`~smallcrop_pipelines.fruitlets.centres.depth_support`). The
    capture's row in ``fruitlet_captures`` says what happened to it. A batch of captures writes
    its rows in one transaction.
    """
    yield from materialize_captures(context, lambda key: _sizes(context, arrays, key), tables)


def _sizes(context: dg.AssetExecutionContext, arrays: ArrayStoreResource, key: str) -> CaptureOutput:
    rig, frame_attrs = _rig_of(arrays, key)
    mask_attrs = arrays.attrs("fruitlet_masks", key)
    packed = arrays.read("fruitlet_masks", key)
    detections = unpack(packed)
    disp = arrays.read_array("disparities", key, "disparity_px")
    # the right view's disparity is warped again from the stored one (~15 ms on the region) rather
    # than stored (a full-size float image per capture); stores from before the right view: none
    region = mask_attrs.get("right_region")
    right_disp = None if region is None else right_view_disparity(disp, tuple(int(v) for v in region))
    sizes_of = size_views(detections, unpack(packed, prefix=RIGHT), disp, right_disp, rig)
    day, name = _day_and_name(frame_attrs)
    T = packed["T_camera_tag"]
    centres = fruit_centres_tag(detections, disp, rig, T if np.all(np.isfinite(T)) else None)
    # slivers of a mask no wider than the disparity's matching block have no depth of their own
    backend = arrays.attrs("disparities", key).get("backend")
    support = depth_supports(detections, disp, rig, half_window_px=half_window_of(backend))
    rows = []
    for i, (det, size, tag_xyz) in enumerate(zip(detections, sizes_of, centres, strict=True)):
        rows.append(
            {
                "day": day,
                "capture": name,
                "tag_id": mask_attrs["tag_id"],
                "detection_id": i,
                **size_record(det, size),
                "capture_key": key,
                "x_tag_m": float(tag_xyz[0]),
                "y_tag_m": float(tag_xyz[1]),
                "z_tag_m": float(tag_xyz[2]),
                "depth_support": float(support[i]),
            }
        )
    sizes = pd.DataFrame(rows, columns=list(_SIZE_COLUMNS))
    for column in _NULLABLE_FLOAT_COLUMNS:  # typed even when a capture has no value in them
        sizes[column] = pd.array(sizes[column].tolist(), dtype="Float64")
    sized = int(sizes["diameter_mm"].notna().sum()) if len(sizes) else 0
    capture_row = pd.DataFrame(
        [
            {
                "capture_key": key,
                "day": day,
                "capture": name,
                "relpath": frame_attrs["relpath"],
                "tag_id": mask_attrs["tag_id"],
                "status": mask_attrs["status"],
                "error": mask_attrs["error"],
                "n_detections": len(detections),
                "n_in_cluster": int(sum(d.in_cluster for d in detections)),
                "n_sized": sized,
            }
        ]
    )
    unsized = [r for r in rows if r["outcome"]]
    if unsized:
        context.log.warning(
            f"{frame_attrs['relpath']}: {len(unsized)} detection(s) not sized: "
            + "; ".join(f"{r['detection_id']}: {r['outcome']}" for r in unsized)
        )
    metadata: dict[str, object] = {
        "capture": frame_attrs["relpath"],
        "status": mask_attrs["status"],
        "rows": len(sizes),
        "sized": sized,
        "unsized": len(unsized),
    }
    if len(sizes):
        metadata["sizes"] = markdown_table(
            sizes[
                [
                    "detection_id",
                    "in_cluster",
                    "score",
                    "diameter_px",
                    "disparity_px",
                    "diameter_mm",
                    "sized_from",
                ]
            ]
        )
    return CaptureOutput(
        metadata=metadata,
        rows=[
            ("fruitlet_sizes", sizes, {"capture_key": key}),  # no rows: deletes the capture's
            ("fruitlet_captures", capture_row, {"capture_key": key}),
        ],
    )


_NULLABLE_FLOAT_COLUMNS = (
    "diameter_mm",
    "outline_seen",
    "diameter_px",
    "diameter_left_mm",
    "diameter_right_mm",
)
_SIZE_COLUMNS = (
    "day",
    "capture",
    "tag_id",
    "detection_id",
    "in_cluster",
    "score",
    "u_px",
    "v_px",
    "major_px",
    "minor_px",
    "disparity_px",
    "diameter_mm",
    "capture_key",
    "outcome",
    "n_fit_points",
    "outline_seen",
    "diameter_px",
    "sized_from",
    "diameter_left_mm",
    "diameter_right_mm",
    "x_tag_m",
    "y_tag_m",
    "z_tag_m",
    "depth_support",
)


def _observations_by_tag(
    sizes: pd.DataFrame, arrays: ArrayStoreResource, association: FruitletAssociator
) -> Iterator[tuple[int, list[CaptureObservation]]]:
    """Per cluster tag (ascending), the observations of its captures, with the pixels the
    associator looks at (only the part :meth:`~FruitletAssociator.pixel_window` names). Read one
    tag at a time: a season's images and disparities (~11 MB a capture at 1440×1080) would not
    fit in memory, one cluster's few captures do."""
    for tag_id, tag_rows in sizes.groupby("tag_id", sort=True):
        yield (
            int(tag_id),
            [
                _observation(rows, arrays, association)
                for _, rows in tag_rows.groupby("capture_key", sort=True)
            ],
        )


def _observation(
    rows: pd.DataFrame, arrays: ArrayStoreResource, association: FruitletAssociator
) -> CaptureObservation:
    """One capture's observation from its ``fruitlet_sizes`` rows and stored arrays."""
    capture_key = str(rows["capture_key"].iloc[0])
    rows = rows.sort_values("detection_id")
    tag_id = int(rows["tag_id"].iloc[0])
    packed = arrays.read("fruitlet_masks", capture_key)
    detections = unpack(packed)
    if len(detections) != len(rows):
        raise ValueError(
            f"capture {capture_key}: fruitlet_sizes has {len(rows)} rows, fruitlet_masks "
            f"{len(detections)} detections; re-run the capture"
        )
    # the rig always (the Hungarian baseline projects centres with it; attrs only, cheap)
    rig = _rig_of(arrays, capture_key)[0]
    extra: dict = {"rig": rig}
    if association.needs_pixels:
        tags = _tags_from_arrays(arrays.read("cluster_tags", capture_key))
        tag = next((t for t in tags if t.tag_id == tag_id), None)
        window = association.pixel_window(detections, tag, (rig.height, rig.width))
        x0, y0, x1, y1 = window or (0, 0, rig.width, rig.height)
        part = ((y0, y1), (x0, x1))
        extra |= {
            # decoded to linear light, as the simulator's images the networks were trained on
            "image": linear_rgb(
                arrays.read_window("rectified_frames", capture_key, "left", part), rig.encoding
            ),
            "disparity": arrays.read_window("disparities", capture_key, "disparity_px", part),
            "tag": tag,
            "pixel_offset": (x0, y0),
        }
    T = packed["T_camera_tag"]
    return CaptureObservation(
        day=pd.Timestamp(rows["day"].iloc[0]).date(),
        capture=str(rows["capture"].iloc[0]),
        tag_id=tag_id,
        detections=detections,
        centres_tag_m=rows[["x_tag_m", "y_tag_m", "z_tag_m"]].to_numpy(dtype=np.float64),
        T_camera_tag=T if np.all(np.isfinite(T)) else None,
        # tables or rows written before the column existed: unknown (trusted)
        depth_support=(rows["depth_support"].to_numpy(dtype=np.float64) if "depth_support" in rows else None),
        **extra,
    )


def season_tracks(
    tables: TableStoreResource, arrays: ArrayStoreResource, association: FruitletAssociator
) -> pd.DataFrame:
    """The rows of ``fruitlet_tracks`` for every sized detection with a cluster tag (computed, not
    stored): per tag, :func:`~smallcrop_pipelines.fruitlets.association.build_tracks` with
    ``association``; column ``in_cluster`` is the track's majority class (ties: in the cluster)."""
    sizes = (
        tables.query("SELECT * FROM fruitlet_sizes WHERE tag_id IS NOT NULL")
        if "fruitlet_sizes" in tables.tables()
        else pd.DataFrame()
    )
    rows = []
    if len(sizes):
        for tag_id, observations in _observations_by_tag(sizes, arrays, association):
            tracks = build_tracks(observations, association.match)
            for (day, capture, det), track in tracks.items():
                rows.append(
                    {
                        "day": day,
                        "capture": capture,
                        "detection_id": det,
                        "tag_id": tag_id,
                        "track_id": track,
                        "source": "vision",
                    }
                )
    frame = pd.DataFrame(rows, columns=["day", "capture", "detection_id", "tag_id", "track_id", "source"])
    if len(frame):
        # cluster membership belongs to the fruit: the majority of its detections decides (ties: in)
        cls = sizes[["day", "capture", "detection_id", "in_cluster"]].copy()
        cls["day"] = pd.to_datetime(cls["day"]).dt.date
        frame = frame.merge(cls, on=["day", "capture", "detection_id"], how="left")
        share = frame.groupby("track_id")["in_cluster"].transform(lambda v: v.astype(float).mean())
        frame["in_cluster"] = share >= 0.5
    return frame


@dg.asset(group_name=GROUP, code_version="3", deps=[fruitlet_sizes], pool="duckdb_writer", kinds={"duckdb"})
def fruitlet_tracks(
    context: dg.AssetExecutionContext,
    association: FruitletAssociator,
    arrays: ArrayStoreResource,
    tables: TableStoreResource,
) -> dg.MaterializeResult:
    """Every sized fruitlet detection assigned to a physical fruitlet across days (table ``fruitlet_tracks``).

    Per cluster tag, captures are matched in day order by the configured associator
    (:func:`~smallcrop_pipelines.fruitlets.association.build_tracks`); unmatched fruitlets start
    new tracks. The whole table is replaced (``source = 'vision'``). Extra column ``in_cluster``:
    the track's cluster membership, the majority class of its detections (ties: in the cluster).
    """
    timings: dict[str, float] = {}
    with timed(timings, "associate_s"):
        frame = season_tracks(tables, arrays, association)
    if len(frame):
        tables.replace_partition("fruitlet_tracks", frame, key={"source": "vision"})
    else:
        tables.delete_partition("fruitlet_tracks", key={"source": "vision"})
    n_tracks = frame["track_id"].nunique() if len(frame) else 0
    context.log.info(
        f"{len(frame)} detections in {n_tracks} tracks over {frame['tag_id'].nunique() if len(frame) else 0} tags"
    )
    return dg.MaterializeResult(
        metadata={
            "rows": len(frame),
            "tracks": n_tracks,
            "associator": dg.MetadataValue.json(association.describe()),
            **timings,
        }
    )


#: Per-capture fruitlet assets (run for captures of the ``fruitlets/`` section).
FRUITLET_CAPTURE_ASSETS = [cluster_tags, fruitlet_masks, fruitlet_sizes]
FRUITLET_ASSETS = [*FRUITLET_CAPTURE_ASSETS, fruitlet_tracks]
