"""The stereo stage, shared by every pipeline: frames -> rectified pair -> disparity -> points.

All assets are partitioned by capture (opaque keys of the ``captures`` dynamic partitions).
Arrays live in the Zarr store (one group per asset and partition, written atomically); the
per-capture summary row lives in the DuckDB table ``stereo_frames``. Assets pass nothing through
Dagster's IO managers: each reads what it needs from the stores, so nothing big is pickled.
"""

import dagster as dg
import numpy as np
import pandas as pd

from smallcrop_pipelines.assets.captures import CAPTURES
from smallcrop_pipelines.assets.metadata import preview, timed
from smallcrop_pipelines.capture.layout import capture_versions
from smallcrop_pipelines.capture.rig import StereoRig, UnrectifiedRig, rig_from_dict
from smallcrop_pipelines.resources.cameras import ReplayStereoCamera
from smallcrop_pipelines.resources.disparity import DisparityBackend
from smallcrop_pipelines.resources.stores import ArrayStoreResource, TableStoreResource
from smallcrop_pipelines.stereo.rectify import rectification_for, rectify_pair
from smallcrop_pipelines.stereo.reproject import depth_from_disparity, points_from_disparity

GROUP = "stereo"


class StereoConfig(dg.Config):
    """Working distances per layout section, from which the disparity search range follows.

    A hand-held fruitlet capture is taken at about 0.2–0.35 m (0.27 m ± 1/3 covers 0.18–0.36 m),
    a panicle scan at about 0.3 m;
    the disparity backend derives its search range from the rig and this distance.
    """

    fruitlets_working_distance_m: float = 0.27
    sorghum_working_distance_m: float = 0.3

    def working_distance_m(self, section: str) -> float:
        return {"fruitlets": self.fruitlets_working_distance_m, "sorghum": self.sorghum_working_distance_m}[
            section
        ]


def _rig_of(arrays: ArrayStoreResource, key: str) -> tuple[StereoRig, dict]:
    attrs = arrays.attrs("rectified_frames", key)
    rig = rig_from_dict(attrs["rig"], path=f"rectified_frames/{key}")
    assert isinstance(rig, StereoRig)
    return rig, attrs


@dg.asset(
    partitions_def=CAPTURES,
    group_name=GROUP,
    code_version="1",
    kinds={"zarr"},
)
def rectified_frames(
    context: dg.AssetExecutionContext, camera: ReplayStereoCamera, arrays: ArrayStoreResource
) -> dg.MaterializeResult:
    """The capture's stereo pair, validated against its rig and rectified.

    Zarr group ``rectified_frames/<key>``: ``left``, ``right`` (H, W, 3) uint8 RGB; attrs ``rig``
    (the rectified rig, CONTRACTS.md §1 mapping), ``relpath``, ``section``, ``day``. Raw pairs of
    an unrectified rig are undistorted and rectified with OpenCV. The data version is the content
    hash of the images and rig file, so an unchanged capture is recognised as such.
    """
    key = context.partition_key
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
    context.log.info(f"{ref.relpath}: {rig.width}×{rig.height} pair stored at {path}")
    return dg.MaterializeResult(
        data_version=dg.DataVersion(version),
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


@dg.asset(
    partitions_def=CAPTURES,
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
) -> dg.MaterializeResult:
    """Left-image disparity of the rectified pair, in px (float32 (H, W), NaN where invalid).

    Computed by the configured disparity backend (OpenCV SGBM by default) over the search
    range that the rig and the section's working distance imply. Zarr group
    ``disparities/<key>``: ``disparity_px``; attrs: backend description and range.
    """
    key = context.partition_key
    rig, frame_attrs = _rig_of(arrays, key)
    pair = arrays.read("rectified_frames", key)
    working_distance_m = config.working_distance_m(frame_attrs["section"])
    timings: dict[str, float] = {}
    with timed(timings, "disparity_s"):
        disp = disparity.compute(pair["left"], pair["right"], rig, working_distance_m=working_distance_m)
    valid = np.isfinite(disp)
    depth = depth_from_disparity(disp, rig)
    finite_depth = depth[np.isfinite(depth)]
    stats = {
        "valid_fraction": float(valid.mean()),
        "min_disparity_px": float(np.nanmin(disp)) if valid.any() else float("nan"),
        "max_disparity_px": float(np.nanmax(disp)) if valid.any() else float("nan"),
        "median_depth_m": float(np.median(finite_depth)) if finite_depth.size else float("nan"),
        "working_distance_m": working_distance_m,
    }
    attrs = {"backend": disparity.describe(), **stats, **timings}
    path = arrays.write("disparities", key, {"disparity_px": disp.astype(np.float32)}, attrs=attrs)
    # flash captures leave the dark background invalid, so a low share is normal; almost none
    # means the working distance (search range) or the rig is wrong
    if stats["valid_fraction"] < 0.05:
        context.log.warning(
            f"{frame_attrs['relpath']}: only {stats['valid_fraction']:.0%} of pixels have a valid disparity"
        )
    return dg.MaterializeResult(
        metadata={
            "capture": frame_attrs["relpath"],
            "backend": dg.MetadataValue.json(disparity.describe()),
            **{k: dg.MetadataValue.float(v) for k, v in stats.items()},
            **timings,
            "zarr_group": path,
            "disparity": preview(disp, title="disparity"),
        }
    )


@dg.asset(
    partitions_def=CAPTURES,
    group_name=GROUP,
    code_version="1",
    deps=[disparities],
    pool="duckdb_writer",
    kinds={"duckdb"},
)
def stereo_frames(
    context: dg.AssetExecutionContext, arrays: ArrayStoreResource, tables: TableStoreResource
) -> dg.MaterializeResult:
    """One row per capture in the DuckDB table ``stereo_frames`` (and ``captures``).

    Summarises the stereo stage: image size, backend, disparity range found, valid share,
    median depth and timing. Re-materialising replaces the capture's rows.
    """
    key = context.partition_key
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
    tables.replace_partition("captures", capture_row, key={"capture_key": key})
    n = tables.replace_partition("stereo_frames", stereo_row, key={"capture_key": key})
    return dg.MaterializeResult(
        metadata={"rows": n, "capture": frame_attrs["relpath"], "table": "stereo_frames"}
    )


@dg.asset(
    partitions_def=CAPTURES,
    group_name=GROUP,
    code_version="1",
    deps=[disparities],
    kinds={"zarr"},
)
def point_clouds(context: dg.AssetExecutionContext, arrays: ArrayStoreResource) -> dg.MaterializeResult:
    """Metric points of the valid disparities, in the left camera frame (on demand).

    Zarr group ``point_clouds/<key>``: ``points_m`` (N, 3) float32, ``pixels`` (N, 2) int32
    (row, column) and ``rgb`` (N, 3) uint8. Only stages that need clouds materialise it.
    """
    key = context.partition_key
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
    return dg.MaterializeResult(metadata={"capture": frame_attrs["relpath"], "points": int(valid.sum())})


@dg.asset(
    partitions_def=CAPTURES,
    group_name=GROUP,
    code_version="1",
    kinds={"zarr"},
)
def frame_poses(
    context: dg.AssetExecutionContext, camera: ReplayStereoCamera, arrays: ArrayStoreResource
) -> dg.MaterializeResult:
    """The capture's ``pose.txt`` (``T_world_camera``, 4×4, metres), NaN when it has none.

    Depends only on ``pose.txt``: editing a pose re-runs this asset and what uses poses, never
    the stereo chain. Zarr group ``frame_poses/<key>``: ``T_world_camera`` (4, 4) float64.
    """
    from smallcrop_pipelines.capture.frames import POSE_FILENAME, read_pose

    key = context.partition_key
    root = camera.root
    ref = camera.locate(key)
    pose_file = ref.folder(root) / POSE_FILENAME
    pose = read_pose(pose_file) if pose_file.is_file() else np.full((4, 4), np.nan)
    arrays.write("frame_poses", key, {"T_world_camera": pose}, attrs={"has_pose": pose_file.is_file()})
    return dg.MaterializeResult(
        data_version=dg.DataVersion(capture_versions(root, ref).pose),
        metadata={"capture": ref.relpath, "has_pose": pose_file.is_file()},
    )


STEREO_ASSETS = [rectified_frames, disparities, stereo_frames, point_clouds, frame_poses]
