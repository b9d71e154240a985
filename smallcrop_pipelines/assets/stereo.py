"""The stereo stage, shared by every pipeline: frames -> rectified pair -> disparity -> points.

All assets are partitioned by capture (opaque keys of the ``captures`` dynamic partitions).
Arrays live in the Zarr store (one group per asset and partition, written atomically); the
per-capture summary row lives in the DuckDB table ``stereo_frames``. Assets pass nothing through
Dagster's IO managers: each reads what it needs from the stores, so nothing big is pickled.
"""

import dagster as dg
import numpy as np
import pandas as pd

from smallcrop_pipelines.assets.batch import CaptureOutput, materialize_captures
from smallcrop_pipelines.assets.captures import capture_asset
from smallcrop_pipelines.assets.metadata import preview, timed
from smallcrop_pipelines.capture.layout import capture_versions
from smallcrop_pipelines.capture.rig import StereoRig, UnrectifiedRig, rig_from_dict
from smallcrop_pipelines.resources.cameras import ReplayStereoCamera
from smallcrop_pipelines.resources.disparity import DisparityBackend
from smallcrop_pipelines.resources.stores import ArrayStoreResource, TableStoreResource
from smallcrop_pipelines.stereo.disparity import (
    FRUITLET_DEPTH_TOLERANCE,
    FRUITLET_WORKING_DISTANCE_M,
    SearchBand,
    auto_downscale,
    depth_range_m,
    search_band,
)
from smallcrop_pipelines.stereo.rectify import rectification_for, rectify_pair
from smallcrop_pipelines.stereo.reproject import points_from_disparity

GROUP = "stereo"


class StereoConfig(dg.Config):
    """Working distance and depth band per layout section, from which the disparity search range follows.

    A hand-held fruitlet capture is taken at about 0.2–0.35 m from the cluster, whose fruit hang
    up to a few centimetres in front of and behind its tag: 0.265 m ± 40 % covers 0.16–0.37 m.
    A panicle scan is taken at about 0.3 m (± the backend's default band, 1/3). The disparity
    backend derives its search range from the rig and these. A capture whose subject lies
    outside its section's band (held nearer or farther than expected) is searched over the band
    widened to take in the subject's depth, found by sparse matches (``follow_scene``;
    :func:`~smallcrop_pipelines.stereo.disparity.search_band`).
    """

    fruitlets_working_distance_m: float = FRUITLET_WORKING_DISTANCE_M
    fruitlets_depth_tolerance: float = FRUITLET_DEPTH_TOLERANCE
    sorghum_working_distance_m: float = 0.3
    #: ``None``: the disparity backend's own band.
    sorghum_depth_tolerance: float | None = None
    #: Re-centre the band on the capture's subject when it lies outside the section's band
    #: (``search_band``); false: always the section's band.
    follow_scene: bool = True

    def working_distance_m(self, section: str) -> float:
        return {"fruitlets": self.fruitlets_working_distance_m, "sorghum": self.sorghum_working_distance_m}[
            section
        ]

    def depth_tolerance(self, section: str) -> float | None:
        return {"fruitlets": self.fruitlets_depth_tolerance, "sorghum": self.sorghum_depth_tolerance}[section]


def _rig_of(arrays: ArrayStoreResource, key: str) -> tuple[StereoRig, dict]:
    attrs = arrays.attrs("rectified_frames", key)
    rig = rig_from_dict(attrs["rig"], path=f"rectified_frames/{key}")
    assert isinstance(rig, StereoRig)
    return rig, attrs


@capture_asset(
    group_name=GROUP,
    code_version="1",
    kinds={"zarr"},
)
def rectified_frames(
    context: dg.AssetExecutionContext, camera: ReplayStereoCamera, arrays: ArrayStoreResource
):
    """The capture's stereo pair, validated against its rig and rectified.

    Zarr group ``rectified_frames/<key>``: ``left``, ``right`` (H, W, 3) uint8 RGB; attrs ``rig``
    (the rectified rig, CONTRACTS.md §1 mapping), ``relpath``, ``section``, ``day``. Raw pairs of
    an unrectified rig are undistorted and rectified with OpenCV. The data version is the content
    hash of the images and rig file, so an unchanged capture is recognised as such.
    """
    yield from materialize_captures(context, lambda key: _rectify(camera, arrays, key))


def _rectify(camera: ReplayStereoCamera, arrays: ArrayStoreResource, key: str) -> CaptureOutput:
    root = camera.root
    ref = camera.locate(key)
    timings: dict[str, float] = {}
    with timed(timings, "read_s"):
        frame = camera.read(ref.relpath)
    with timed(timings, "rectify_s"):
        if isinstance(frame.rig, UnrectifiedRig):
            rect = rectification_for(frame.rig)
            left, right = rectify_pair(frame.left, frame.right, rect)
            rig = rect.rig
        else:
            left, right, rig = frame.left, frame.right, frame.rig
    version = capture_versions(root, ref).images
    attrs = {
        "version": version,
        "rig": rig.to_dict(),
        "relpath": ref.relpath,
        "section": ref.section,
        "day": ref.day.isoformat() if ref.day else None,
        "group": ref.group,
        "rectified_by_pipeline": isinstance(frame.rig, UnrectifiedRig),
    }
    with timed(timings, "write_s"):
        path = arrays.write("rectified_frames", key, {"left": left, "right": right}, attrs=attrs)
    return CaptureOutput(
        data_version=version,
        metadata={
            "capture": ref.relpath,
            "shape": str(left.shape),
            "rig": dg.MetadataValue.json(rig.to_dict()),
            "rectified_by_pipeline": attrs["rectified_by_pipeline"],
            "zarr_group": path,
            **timings,
            "left": preview(left, title="left"),
        },
    )


@capture_asset(
    group_name=GROUP,
    code_version="1",
    deps=[rectified_frames],
    kinds={"zarr", "opencv"},
)
def disparities(
    context: dg.AssetExecutionContext,
    config: StereoConfig,
    disparity: DisparityBackend,
    arrays: ArrayStoreResource,
):
    """Left-image disparity of the rectified pair, in px (float32 (H, W), NaN where invalid).

    Computed by the configured disparity backend (OpenCV SGBM by default) over the search
    range that the rig and the section's working distance imply. Zarr group
    ``disparities/<key>``: ``disparity_px``; attrs: backend description and range.
    """
    yield from materialize_captures(context, lambda key: _disparity(context, config, disparity, arrays, key))


def _disparity(
    context: dg.AssetExecutionContext,
    config: StereoConfig,
    disparity: DisparityBackend,
    arrays: ArrayStoreResource,
    key: str,
) -> CaptureOutput:
    rig, frame_attrs = _rig_of(arrays, key)
    pair = arrays.read("rectified_frames", key)
    section = frame_attrs["section"]
    configured_m = config.working_distance_m(section)
    tolerance = disparity.depth_tolerance_for(config.depth_tolerance(section))
    timings: dict[str, float] = {}
    with timed(timings, "band_s"):
        if config.follow_scene:
            band = search_band(pair["left"], pair["right"], rig, configured_m, tolerance, auto_downscale(rig))
        else:
            band = SearchBand.configured(configured_m, tolerance)
    working_distance_m = band.working_distance_m
    if band.source == "scene":
        near, far = depth_range_m(configured_m, tolerance)
        lo, hi = depth_range_m(band.working_distance_m, band.depth_tolerance)
        context.log.info(
            f"{frame_attrs['relpath']}: the subject is at {band.subject_depth_m:.2f} m, not well inside "
            f"the {section} band {near:.2f}–{far:.2f} m: disparities searched over {lo:.2f}–{hi:.2f} m"
        )
    with timed(timings, "disparity_s"):
        disp = disparity.compute(
            pair["left"],
            pair["right"],
            rig,
            working_distance_m=working_distance_m,
            depth_tolerance=band.depth_tolerance,
        )
    values = disp[np.isfinite(disp)]
    front = values[values + rig.doffs_px > 0]  # in front of the camera
    # depth falls monotonically with disparity: the median depth is the depth of the median disparity
    stats = {
        "valid_fraction": float(values.size / disp.size),
        "min_disparity_px": float(values.min()) if values.size else float("nan"),
        "max_disparity_px": float(values.max()) if values.size else float("nan"),
        "median_depth_m": float(rig.depth_m(float(np.median(front)))) if front.size else float("nan"),
        "working_distance_m": working_distance_m,
        "depth_tolerance": band.depth_tolerance,
    }
    backend = disparity.describe_for(rig)
    # a capture without a valid disparity (an empty scene) has NaN statistics: stored as null
    attrs = {
        "backend": backend,
        **_json_floats(stats),
        "search_band": _json_floats(band.to_dict()),
        **timings,
    }
    path = arrays.write("disparities", key, {"disparity_px": disp.astype(np.float32)}, attrs=attrs)
    # flash captures leave the dark background invalid, so a low share is normal; almost none
    # means the working distance (search range) or the rig is wrong
    if stats["valid_fraction"] < 0.05:
        context.log.warning(
            f"{frame_attrs['relpath']}: only {stats['valid_fraction']:.0%} of pixels have a valid disparity"
        )
    return CaptureOutput(
        metadata={
            "capture": frame_attrs["relpath"],
            "backend": dg.MetadataValue.json(backend),
            **{k: dg.MetadataValue.float(v) for k, v in stats.items()},
            "band_source": band.source,
            **timings,
            "zarr_group": path,
            "disparity": preview(disp, title="disparity"),
        }
    )


def _json_floats(values: dict) -> dict:
    """``values`` with NaN and infinite floats as ``None`` (JSON has no NaN)."""
    return {k: None if isinstance(v, float) and not np.isfinite(v) else v for k, v in values.items()}


@capture_asset(
    group_name=GROUP,
    code_version="1",
    deps=[disparities],
    pool="duckdb_writer",
    kinds={"duckdb"},
)
def stereo_frames(context: dg.AssetExecutionContext, arrays: ArrayStoreResource, tables: TableStoreResource):
    """One row per capture in the DuckDB table ``stereo_frames`` (and ``captures``).

    Summarises the stereo stage: image size, backend, disparity range found, valid share,
    median depth and timing. Re-materialising replaces the capture's rows (a batch of captures
    writes its rows in one transaction).
    """
    yield from materialize_captures(context, lambda key: _stereo_rows(arrays, key), tables)


def _stereo_rows(arrays: ArrayStoreResource, key: str) -> CaptureOutput:
    rig, frame_attrs = _rig_of(arrays, key)
    disp_attrs = arrays.attrs("disparities", key)
    day = pd.to_datetime(frame_attrs["day"]).date() if frame_attrs["day"] else None
    capture_row = pd.DataFrame(
        [
            {
                "capture_key": key,
                "section": frame_attrs["section"],
                "relpath": frame_attrs["relpath"],
                "day": day,
                "group_name": frame_attrs["group"],
                "fingerprint": frame_attrs["version"],
                "registered_at": pd.Timestamp.now(tz="UTC").tz_localize(None),
                "status": "ok",
                "error": None,
            }
        ]
    )
    stereo_row = pd.DataFrame(
        [
            {
                "capture_key": key,
                "width": rig.width,
                "height": rig.height,
                "backend": str(disp_attrs["backend"].get("name", "")),
                "min_disparity_px": disp_attrs["min_disparity_px"],
                "max_disparity_px": disp_attrs["max_disparity_px"],
                "valid_fraction": disp_attrs["valid_fraction"],
                "median_depth_m": disp_attrs["median_depth_m"],
                "disparity_s": disp_attrs.get("disparity_s"),
            }
        ]
    )
    return CaptureOutput(
        metadata={"rows": len(stereo_row), "capture": frame_attrs["relpath"], "table": "stereo_frames"},
        rows=[
            ("captures", capture_row, {"capture_key": key}),
            ("stereo_frames", stereo_row, {"capture_key": key}),
        ],
    )


@capture_asset(
    group_name=GROUP,
    code_version="1",
    deps=[disparities],
    kinds={"zarr"},
)
def point_clouds(context: dg.AssetExecutionContext, arrays: ArrayStoreResource):
    """Metric points of the valid disparities, in the left camera frame (on demand).

    Zarr group ``point_clouds/<key>``: ``points_m`` (N, 3) float32, ``pixels`` (N, 2) int32
    (row, column) and ``rgb`` (N, 3) uint8. Only stages that need clouds materialise it.
    """
    yield from materialize_captures(context, lambda key: _points(arrays, key))


def _points(arrays: ArrayStoreResource, key: str) -> CaptureOutput:
    rig, frame_attrs = _rig_of(arrays, key)
    disp = arrays.read_array("disparities", key, "disparity_px")
    left = arrays.read_array("rectified_frames", key, "left")
    points = points_from_disparity(disp, rig)
    valid = np.all(np.isfinite(points), axis=-1)
    rows, cols = np.nonzero(valid)
    arrays.write(
        "point_clouds",
        key,
        {
            "points_m": points[valid].astype(np.float32),
            "pixels": np.stack([rows, cols], axis=1).astype(np.int32),
            "rgb": left[valid],
        },
        attrs={"frame": "left camera (OpenCV axes)"},
    )
    return CaptureOutput(metadata={"capture": frame_attrs["relpath"], "points": int(valid.sum())})


@capture_asset(
    group_name=GROUP,
    code_version="1",
    kinds={"zarr"},
)
def frame_poses(context: dg.AssetExecutionContext, camera: ReplayStereoCamera, arrays: ArrayStoreResource):
    """The capture's ``pose.txt`` (``T_world_camera``, 4×4, metres), NaN when it has none.

    Depends only on ``pose.txt``: editing a pose re-runs this asset and what uses poses, never
    the stereo chain. Zarr group ``frame_poses/<key>``: ``T_world_camera`` (4, 4) float64.
    """
    yield from materialize_captures(context, lambda key: _pose(camera, arrays, key))


def _pose(camera: ReplayStereoCamera, arrays: ArrayStoreResource, key: str) -> CaptureOutput:
    from smallcrop_pipelines.capture.frames import POSE_FILENAME, read_pose

    root = camera.root
    ref = camera.locate(key)
    pose_file = ref.folder(root) / POSE_FILENAME
    pose = read_pose(pose_file) if pose_file.is_file() else np.full((4, 4), np.nan)
    arrays.write("frame_poses", key, {"T_world_camera": pose}, attrs={"has_pose": pose_file.is_file()})
    return CaptureOutput(
        data_version=capture_versions(root, ref).pose,
        metadata={"capture": ref.relpath, "has_pose": pose_file.is_file()},
    )


STEREO_ASSETS = [rectified_frames, disparities, stereo_frames, point_clouds, frame_poses]
