"""The stereo assets through Dagster: materialise, re-materialise, incremental runs, bad input."""

from __future__ import annotations

import shutil

import dagster as dg
import numpy as np
import pandas as pd
import pytest
import yaml

from smallcrop_pipelines.assets.captures import CAPTURES, DATA_VERSION_TAG
from smallcrop_pipelines.assets.stereo import (
    disparities,
    frame_poses,
    point_clouds,
    rectified_frames,
    stereo_frames,
)
from smallcrop_pipelines.capture.frames import write_image, write_pose
from smallcrop_pipelines.capture.layout import discover_captures
from smallcrop_pipelines.definitions import build_resources
from smallcrop_pipelines.runner import open_instance, run_captures
from smallcrop_pipelines.storage.arrays import ArrayStore
from smallcrop_pipelines.storage.tables import TableStore
from tests.conftest import TINY_RIG, write_plane_capture

CHAIN = [rectified_frames, disparities, stereo_frames, frame_poses, point_clouds]
QUIET = {"loggers": {"console": {"config": {"log_level": "ERROR"}}}}


def stores(out):
    return ArrayStore(out / "smallcrop.zarr"), TableStore(out / "smallcrop.duckdb")


def materialize_capture(root, out, key, instance):
    return dg.materialize(
        CHAIN,
        resources=build_resources(root, out),
        instance=instance,
        partition_key=key,
        run_config=QUIET,
    )


def test_materialize_recovers_plane_depth_and_is_idempotent(capture_root, tmp_path):
    out = tmp_path / "out"
    instance = open_instance(out)
    refs = {r.relpath: r for r in discover_captures(capture_root)[0]}
    ref = refs["fruitlets/2024-05-01/c1"]
    instance.add_dynamic_partitions(CAPTURES.name, [ref.key])

    assert materialize_capture(capture_root, out, ref.key, instance).success
    arrays, tables = stores(out)
    disp = arrays.read_array("disparities", ref.key, "disparity_px")
    assert disp.shape == (TINY_RIG["height"], TINY_RIG["width"]) and disp.dtype == np.float32
    true_d = TINY_RIG["fx"] * TINY_RIG["baseline_m"] / 0.25
    valid = np.isfinite(disp)
    assert valid.mean() > 0.5
    assert np.median(disp[valid]) == pytest.approx(true_d, rel=0.005)
    points = arrays.read(("point_clouds"), ref.key)
    assert np.median(points["points_m"][:, 2]) == pytest.approx(0.25, rel=0.005)
    rows = tables.read("stereo_frames")
    assert len(rows) == 1 and rows.loc[0, "capture_key"] == ref.key
    assert rows.loc[0, "median_depth_m"] == pytest.approx(0.25, rel=0.005)
    first_rows = tables.read("captures")
    first_disp = disp.copy()

    assert materialize_capture(capture_root, out, ref.key, instance).success
    again = tables.read("stereo_frames")
    assert len(again) == 1
    assert len(tables.read("captures")) == 1
    assert again.drop(columns=["disparity_s"]).equals(rows.drop(columns=["disparity_s"]))
    assert (
        tables.read("captures")
        .drop(columns=["registered_at"])
        .equals(first_rows.drop(columns=["registered_at"]))
    )
    np.testing.assert_array_equal(arrays.read_array("disparities", ref.key, "disparity_px"), first_disp)
    assert arrays.partitions("disparities") == [ref.key]


def test_data_version_is_the_capture_content(capture_root, tmp_path):
    out = tmp_path / "out"
    instance = open_instance(out)
    ref = discover_captures(capture_root)[0][0]
    instance.add_dynamic_partitions(CAPTURES.name, [ref.key])
    materialize_capture(capture_root, out, ref.key, instance)
    record = instance.get_latest_data_version_record(dg.AssetKey("rectified_frames"), partition_key=ref.key)
    from smallcrop_pipelines.capture.layout import capture_versions

    assert record.asset_materialization.tags[DATA_VERSION_TAG] == capture_versions(capture_root, ref).images


def test_incremental_runs_only_new_or_changed(capture_root, tmp_path):
    out = tmp_path / "out"
    messages: list[str] = []
    first = run_captures(capture_root, out, progress=messages.append)
    assert sorted(first.succeeded) == [
        "fruitlets/2024-05-01/c1",
        "fruitlets/2024-05-01/c2",
        "sorghum/p01/f000",
    ]
    assert first.failed == []
    arrays, tables = stores(out)
    assert len(tables.read("stereo_frames")) == 3

    unchanged = run_captures(capture_root, out, progress=messages.append)
    assert unchanged.succeeded == [] and len(unchanged.unchanged) == 3

    write_plane_capture(capture_root / "fruitlets" / "2024-05-02" / "c1", 0.27, seed=9)
    second = run_captures(capture_root, out, progress=messages.append)
    assert second.succeeded == ["fruitlets/2024-05-02/c1"]
    assert len(tables.read("stereo_frames")) == 4
    instance = open_instance(out)
    assert len(instance.get_dynamic_partitions(CAPTURES.name)) == 4

    # a changed pose re-runs frame_poses only, never the stereo chain
    key = next(r.key for r in discover_captures(capture_root)[0] if r.relpath == "sorghum/p01/f000")
    before = arrays.attrs("disparities", key)
    n_disp = len(instance.fetch_materializations(dg.AssetKey("disparities"), limit=100).records)
    pose = np.eye(4)
    pose[2, 3] = 0.5
    write_pose(capture_root / "sorghum" / "p01" / "f000" / "pose.txt", pose)
    pose_only = run_captures(capture_root, out, progress=messages.append)
    assert pose_only.succeeded == ["sorghum/p01/f000"]
    assert any("frame_poses" in m and "disparities" not in m for m in messages if "sorghum/p01/f000" in m)
    np.testing.assert_array_equal(arrays.read_array("frame_poses", key, "T_world_camera"), pose)
    assert arrays.attrs("disparities", key) == before
    assert len(instance.fetch_materializations(dg.AssetKey("disparities"), limit=100).records) == n_disp


def corrupt(root, relpath, how):
    folder = root / relpath
    if how == "corrupt_png":
        (folder / "left.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really a png")
    elif how == "sizes_differ":
        write_image(folder / "right.png", np.zeros((TINY_RIG["height"] - 8, TINY_RIG["width"], 3), np.uint8))
    elif how == "not_the_rig":
        write_image(folder / "left.png", np.zeros((100, 100, 3), np.uint8))
        write_image(folder / "right.png", np.zeros((100, 100, 3), np.uint8))
    elif how == "baseline_zero":
        (folder / "rig.yaml").write_text(yaml.safe_dump({**TINY_RIG, "baseline_m": 0}))
    else:  # pragma: no cover
        raise AssertionError(how)


@pytest.mark.parametrize(
    ("how", "expect"),
    [
        ("corrupt_png", ["left.png", "cannot decode image"]),
        ("sizes_differ", ["right.png", "size"]),
        ("not_the_rig", ["left.png", "size", "does not match the rig"]),
        ("baseline_zero", ["rig.yaml", "baseline_m", "must be > 0"]),
    ],
)
def test_bad_input_fails_alone_and_keeps_earlier_results(capture_root, tmp_path, how, expect):
    out = tmp_path / "out"
    assert run_captures(capture_root, out, progress=lambda m: None).failed == []
    arrays, tables = stores(out)
    victim = "fruitlets/2024-05-01/c2"
    key = next(r.key for r in discover_captures(capture_root)[0] if r.relpath == victim)
    stored = arrays.read_array("rectified_frames", key, "left").copy()
    rows = tables.read("stereo_frames").sort_values("capture_key").reset_index(drop=True)

    corrupt(capture_root, victim, how)
    write_plane_capture(
        capture_root / "fruitlets" / "2024-05-04" / "c9", 0.24, seed=4
    )  # a good one beside it
    summary = run_captures(capture_root, out, progress=lambda m: None)
    assert summary.succeeded == ["fruitlets/2024-05-04/c9"]
    assert [f[0] for f in summary.failed] == [victim]
    reason = summary.failed[0][1]
    for word in expect:
        assert word in reason, reason
    np.testing.assert_array_equal(arrays.read_array("rectified_frames", key, "left"), stored)
    after = tables.read("stereo_frames")
    kept = after[after.capture_key.isin(rows.capture_key)].sort_values("capture_key").reset_index(drop=True)
    assert kept.equals(rows)
    assert len(after) == 4


def test_missing_rig_names_the_file(capture_root, tmp_path):
    (capture_root / "rig.yaml").unlink()
    fruit_rig = capture_root / "fruitlets" / "rig.yaml"
    fruit_rig.write_text(yaml.safe_dump(TINY_RIG))
    summary = run_captures(capture_root, tmp_path / "out", progress=lambda m: None)
    assert sorted(summary.succeeded) == ["fruitlets/2024-05-01/c1", "fruitlets/2024-05-01/c2"]
    assert [f[0] for f in summary.failed] == ["sorghum/p01/f000"]
    assert "rig.yaml" in summary.failed[0][1] and "no rig.yaml" in summary.failed[0][1]


def test_unrectified_rig_is_rectified_by_the_pipeline(capture_root, tmp_path):
    # an unrectified rig with identity geometry and no distortion: rectification keeps the plane
    K = [[TINY_RIG["fx"], 0, TINY_RIG["cx"]], [0, TINY_RIG["fy"], TINY_RIG["cy"]], [0, 0, 1]]
    raw = {
        "rectified": False,
        "width": TINY_RIG["width"],
        "height": TINY_RIG["height"],
        "left": {"K": K, "dist": [0, 0, 0, 0, 0]},
        "right": {"K": K, "dist": [0, 0, 0, 0, 0]},
        "R": np.eye(3).tolist(),
        "T": [-TINY_RIG["baseline_m"], 0.0, 0.0],
    }
    root = tmp_path / "raw"
    shutil.copytree(capture_root / "sorghum", root / "sorghum")
    (root / "rig.yaml").write_text(yaml.safe_dump(raw))
    out = tmp_path / "out"
    assert run_captures(root, out, progress=lambda m: None).failed == []
    arrays, tables = stores(out)
    key = discover_captures(root)[0][0].key
    assert arrays.attrs("rectified_frames", key)["rectified_by_pipeline"] is True
    assert tables.read("stereo_frames").loc[0, "median_depth_m"] == pytest.approx(0.30, rel=0.01)


@pytest.mark.parametrize("follow_scene", [True, False])
def test_a_capture_held_farther_than_its_section_band_is_searched_where_it_is(tmp_path, follow_scene):
    # a fruitlet capture at 0.55 m, beyond the fruitlet band (0.16–0.37 m): the probe finds the
    # subject and the band is widened to take it in; with follow_scene off the band stands
    # and the plane has no valid disparity (what a capture held that far got before)
    root = tmp_path / "captures"
    root.mkdir()
    (root / "rig.yaml").write_text(yaml.safe_dump(TINY_RIG), encoding="utf-8")
    write_plane_capture(root / "fruitlets" / "2024-05-01" / "far", 0.55, seed=4)
    out = tmp_path / "out"
    instance = open_instance(out)
    ref = discover_captures(root)[0][0]
    instance.add_dynamic_partitions(CAPTURES.name, [ref.key])
    config = {"ops": {"disparities": {"config": {"follow_scene": follow_scene}}}, **QUIET}
    result = dg.materialize(
        [rectified_frames, disparities, stereo_frames],
        resources=build_resources(root, out),
        instance=instance,
        partition_key=ref.key,
        run_config=config,
    )
    assert result.success
    arrays, tables = stores(out)
    disp = arrays.read_array("disparities", ref.key, "disparity_px")
    attrs = arrays.attrs("disparities", ref.key)
    row = tables.read("stereo_frames").iloc[0]
    band = attrs["search_band"]
    if follow_scene:
        assert band["source"] == "scene" and band["subject_depth_m"] == pytest.approx(0.55, rel=0.03)
        assert attrs["working_distance_m"] == band["working_distance_m"]
        assert np.isfinite(disp).mean() > 0.5
        assert attrs["median_depth_m"] == pytest.approx(0.55, rel=0.01)
    else:
        assert band["source"] == "configured" and attrs["working_distance_m"] == 0.265
        # no valid disparity at all: its statistics are stored as null (JSON has no NaN)
        assert not np.isfinite(disp).any()
        assert attrs["median_depth_m"] is None and attrs["min_disparity_px"] is None
        assert pd.isna(row["median_depth_m"]) and row["valid_fraction"] == 0
    if follow_scene:
        assert row["median_depth_m"] == pytest.approx(0.55, rel=0.01)
