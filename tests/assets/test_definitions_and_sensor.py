"""The code location loads with the intended asset graph; the sensor registers captures once."""

from __future__ import annotations

import dagster as dg

from smallcrop_pipelines.assets.captures import CAPTURES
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


def test_sensor_registers_each_new_capture_exactly_once(capture_root, tmp_path):
    instance = open_instance(tmp_path / "out")
    d = build_definitions(capture_root, tmp_path / "out")
    sensor = d.resolve_sensor_def("capture_sensor")
    (capture_root / "stray.txt").write_text("not a capture")

    first, added = evaluate(sensor, instance, capture_root)
    assert len(added) == 3
    assert {r.partition_key for r in first.run_requests} == set(added)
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
    assert len(third.run_requests) == 4


def test_sensor_skips_when_everything_is_done(capture_root, tmp_path):
    from smallcrop_pipelines.assets.captures import SECTION_ASSETS
    from smallcrop_pipelines.runner import run_captures

    out = tmp_path / "out"
    # the stereo stage alone leaves the fruitlet assets of fruitlet captures to do
    run_captures(capture_root, out, progress=lambda m: None)
    instance = open_instance(out)
    sensor = build_definitions(capture_root, out).resolve_sensor_def("capture_sensor")
    result, added = evaluate(sensor, instance, capture_root)
    assert added == [] and len(result.run_requests) == 2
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
