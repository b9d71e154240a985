"""The code location loads with the intended asset graph; the sensor registers captures once."""

from __future__ import annotations

import dagster as dg

from smallcrop_pipelines.assets.captures import CAPTURES
from smallcrop_pipelines.capture.layout import discover_captures
from smallcrop_pipelines.definitions import build_definitions, defs
from smallcrop_pipelines.resources.cameras import ReplayStereoCamera
from smallcrop_pipelines.runner import open_instance
from tests.conftest import write_plane_capture

PER_CAPTURE = {
    "rectified_frames": set(),
    "disparities": {"rectified_frames"},
    "stereo_frames": {"disparities"},
    "point_clouds": {"disparities"},
    "frame_poses": set(),
    "cluster_tags": {"rectified_frames"},
    "fruitlet_masks": {"cluster_tags", "disparities"},
    "fruitlet_sizes": {"fruitlet_masks"},
}
SEASON = {  # season-wide assets that write DuckDB tables
    "fruitlet_tracks": {"fruitlet_sizes"},
    "caliper_measurements": set(),
    "fruitlet_growth": {"caliper_measurements", "fruitlet_tracks"},
    "growth_summary": {"fruitlet_growth"},
}
OTHER = {  # season-wide assets that write files
    "season_report": {"fruitlet_growth", "growth_summary"},
    "segmentation_model": set(),
    "association_model": set(),
}
EXPECTED_GRAPH = {**PER_CAPTURE, **SEASON, **OTHER}


def test_module_definitions_load_and_validate():
    assert isinstance(defs, dg.Definitions)
    dg.Definitions.validate_loadable(defs)


def test_asset_graph_snapshot(tmp_path):
    d = build_definitions(tmp_path / "captures", tmp_path / "out")
    graph = d.resolve_asset_graph()
    keys = {k.to_user_string() for k in graph.get_all_asset_keys()}
    assert keys == set(EXPECTED_GRAPH)
    for key, parents in EXPECTED_GRAPH.items():
        node = graph.get(dg.AssetKey(key))
        assert {p.to_user_string() for p in node.parent_keys} == parents, key
        assert node.partitions_def == (CAPTURES if key in PER_CAPTURE else None)
        assert node.code_version is not None
    writers = {"stereo_frames", "fruitlet_sizes", *SEASON}  # every asset that writes DuckDB tables
    for key in EXPECTED_GRAPH:
        assert graph.get(dg.AssetKey(key)).pools == ({"duckdb_writer"} if key in writers else set()), key
    assert d.resolve_job_def("stereo") is not None
    assert d.resolve_job_def("growth") is not None
    for job in ("captures", "season", "report"):
        assert d.resolve_job_def(job) is not None
    assert d.resolve_schedule_def("season_report_daily") is not None
    assert d.resolve_sensor_def("capture_sensor") is not None
    assert set(d.resources) >= {"camera", "disparity", "segmentation", "association", "arrays", "tables"}


def evaluate(sensor, instance, root, cursor=None):
    context = dg.build_sensor_context(
        instance=instance, cursor=cursor, resources={"camera": ReplayStereoCamera(root=str(root))}
    )
    result = sensor(context)
    added = [k for req in result.dynamic_partitions_requests for k in req.partition_keys]
    # the daemon applies the partition requests; do the same
    if added:
        instance.add_dynamic_partitions(CAPTURES.name, added)
    return result, added


def covered(request, instance) -> list[str]:
    """The captures a run request materialises: its partition, or its range of partitions."""
    if request.partition_key is not None:
        return [request.partition_key]
    order = instance.get_dynamic_partitions(CAPTURES.name)
    start = order.index(request.tags["dagster/asset_partition_range_start"])
    return order[start : order.index(request.tags["dagster/asset_partition_range_end"]) + 1]


def test_sensor_registers_each_new_capture_exactly_once(capture_root, tmp_path):
    instance = open_instance(tmp_path / "out")
    d = build_definitions(capture_root, tmp_path / "out")
    sensor = d.resolve_sensor_def("capture_sensor")
    (capture_root / "stray.txt").write_text("not a capture")

    first, added = evaluate(sensor, instance, capture_root)
    assert len(added) == 3
    # the two fruitlet captures share a run (a partition range); the sorghum capture needs other assets
    assert len(first.run_requests) == 2
    runs = [covered(r, instance) for r in first.run_requests]
    assert sorted(k for keys in runs for k in keys) == sorted(added)
    assert sorted(len(keys) for keys in runs) == [1, 2]
    assert all(dg.AssetKey("disparities") in r.asset_selection for r in first.run_requests)

    second, added_again = evaluate(sensor, instance, capture_root, first.cursor)
    assert added_again == []
    # same files -> the same run keys, which the daemon de-duplicates: no capture runs twice
    assert {r.run_key for r in second.run_requests} == {r.run_key for r in first.run_requests}
    assert "stray.txt" in first.cursor and second.cursor == first.cursor

    write_plane_capture(capture_root / "fruitlets" / "2024-05-09" / "new", 0.26, seed=11)
    third, added_new = evaluate(sensor, instance, capture_root, second.cursor)
    assert len(added_new) == 1 and added_new[0].startswith("2024-05-09__")
    assert len(instance.get_dynamic_partitions(CAPTURES.name)) == 4
    # the new capture was registered after the sorghum one, so it is not in the fruitlet range
    assert sorted(k for r in third.run_requests for k in covered(r, instance)) == sorted(
        instance.get_dynamic_partitions(CAPTURES.name)
    )
    assert len(third.run_requests) == 3


def test_sensor_skips_when_everything_is_done(capture_root, tmp_path):
    from smallcrop_pipelines.assets.captures import SECTION_ASSETS
    from smallcrop_pipelines.runner import run_captures

    out = tmp_path / "out"
    # the stereo stage alone leaves the fruitlet assets of fruitlet captures to do
    run_captures(capture_root, out, progress=lambda m: None)
    instance = open_instance(out)
    sensor = build_definitions(capture_root, out).resolve_sensor_def("capture_sensor")
    result, added = evaluate(sensor, instance, capture_root)
    assert added == [] and len(result.run_requests) == 1
    assert len(covered(result.run_requests[0], instance)) == 2
    assert {k.path[-1] for k in result.run_requests[0].asset_selection} == {
        "cluster_tags",
        "fruitlet_masks",
        "fruitlet_sizes",
    }
    # once every section's assets are done, the sensor has nothing to do
    run_captures(capture_root, out, section_assets=SECTION_ASSETS, progress=lambda m: None)
    result, added = evaluate(sensor, instance, capture_root)
    assert added == [] and result.run_requests == []
    assert "no new or changed captures" in result.skip_reason.skip_message


def test_failure_sensor_records_a_failed_capture_run(capture_root, tmp_path):
    from smallcrop_pipelines.storage.tables import TableStore

    out = tmp_path / "out"
    instance = open_instance(out)
    d = build_definitions(capture_root, out)
    ref = next(r for r in discover_captures(capture_root)[0] if r.relpath == "fruitlets/2024-05-01/c2")
    (capture_root / ref.relpath / "left.png").write_bytes(b"not a png")
    instance.add_dynamic_partitions(CAPTURES.name, [ref.key])
    result = d.resolve_job_def("captures").execute_in_process(
        instance=instance, partition_key=ref.key, raise_on_error=False
    )
    assert not result.success
    failure = next(e for e in result.all_events if e.event_type == dg.DagsterEventType.RUN_FAILURE)
    context = dg.build_run_status_sensor_context(
        sensor_name="capture_failure_sensor",
        dagster_event=failure,
        dagster_instance=instance,
        dagster_run=instance.get_run_by_id(result.run_id),
        resources={"camera": ReplayStereoCamera(root=str(capture_root)), "tables": d.resources["tables"]},
    ).for_run_failure()
    d.resolve_sensor_def("capture_failure_sensor")(context)
    row = TableStore(out / "smallcrop.duckdb").read("captures", {"capture_key": ref.key})
    assert list(row["status"]) == ["failed"]
    assert row["error"].iloc[0].startswith("rectified_frames: ") and "left.png" in row["error"].iloc[0]
