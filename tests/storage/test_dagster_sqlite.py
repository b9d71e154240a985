"""The instance storage (Dagster's SQLite files, pooled connections) and how the runner configures it."""

import threading
import time

import dagster as dg
import yaml

from smallcrop_pipelines.runner import instance_home, open_instance
from smallcrop_pipelines.storage import dagster_sqlite
from smallcrop_pipelines.storage.dagster_sqlite import PooledSqliteEventLogStorage

KEYS = dg.StaticPartitionsDefinition([f"c{i}" for i in range(5)])


@dg.asset(partitions_def=KEYS)
def numbered(context: dg.AssetExecutionContext) -> dg.MaterializeResult:
    return dg.MaterializeResult(metadata={"key": context.partition_key})


def test_runner_instance_uses_pooled_storage_and_events_are_visible_to_a_fresh_instance(tmp_path):
    out = tmp_path / "out"
    instance = open_instance(out)
    assert isinstance(instance.event_log_storage, PooledSqliteEventLogStorage)
    for key in KEYS.get_partition_keys():
        assert dg.materialize([numbered], instance=instance, partition_key=key).success
    # another instance (as the webserver or a second command would open) sees every event, with
    # the first one's connections still open
    other = dg.DagsterInstance.from_config(str(instance_home(out)))
    status = other.get_status_by_partition(dg.AssetKey("numbered"), KEYS.get_partition_keys(), KEYS)
    assert status is not None and set(status.values()) == {dg.AssetPartitionStatus.MATERIALIZED}
    records = other.fetch_materializations(dg.AssetKey("numbered"), limit=10).records
    assert sorted(r.partition_key for r in records) == KEYS.get_partition_keys()
    assert {r.asset_materialization.metadata["key"].value for r in records} == set(KEYS.get_partition_keys())
    assert len(other.get_runs()) == 5
    instance.dispose()
    other.dispose()


def test_open_engines_are_bounded(tmp_path, monkeypatch):
    monkeypatch.setattr(dagster_sqlite, "OPEN_SHARDS", 2)
    instance = open_instance(tmp_path / "out")
    for key in KEYS.get_partition_keys():
        dg.materialize([numbered], instance=instance, partition_key=key)
    engines = instance.event_log_storage._engines
    assert "index" in engines and len(engines) <= 3
    instance.dispose()
    assert not engines


def test_instance_yaml_names_the_current_folder_and_keeps_the_users_storage(tmp_path):
    first = instance_home(tmp_path / "a")
    config = yaml.safe_load((first / "dagster.yaml").read_text())
    assert config["storage"]["custom"]["config"]["base_dir"] == str(first)
    assert config["telemetry"] == {"enabled": False}
    # OUT moved: the entry follows it, and the other settings stay as they were
    moved = tmp_path / "b"
    (tmp_path / "a").rename(moved)
    config["concurrency"]["pools"]["default_limit"] = 3
    (moved / ".dagster" / "dagster.yaml").write_text(yaml.safe_dump(config))
    home = instance_home(moved)
    again = yaml.safe_load((home / "dagster.yaml").read_text())
    assert again["storage"]["custom"]["config"]["base_dir"] == str(home)
    assert again["concurrency"]["pools"]["default_limit"] == 3
    # a storage of the user's own is left alone
    own = {"storage": {"sqlite": {"base_dir": str(home)}}}
    (home / "dagster.yaml").write_text(yaml.safe_dump(own))
    instance_home(moved)
    assert yaml.safe_load((home / "dagster.yaml").read_text()) == own
    instance = open_instance(moved)
    assert not isinstance(instance.event_log_storage, PooledSqliteEventLogStorage)
    instance.dispose()


def test_run_log_watchers_see_events_written_through_open_connections(tmp_path):
    # the UI's live run log: a watcher of one run is called back for events another instance
    # (the run's process) stores while keeping its connection open (writes go to the WAL)
    out = tmp_path / "out"
    writer = open_instance(out)
    run_id = dg.materialize([numbered], instance=writer, partition_key="c0").run_id
    watcher = dg.DagsterInstance.from_config(str(instance_home(out)))
    seen: list[str] = []
    got = threading.Event()

    def callback(entry, cursor):
        message = entry.dagster_event.message if entry.dagster_event else entry.user_message
        seen.append(message or "")
        if "hello" in (message or ""):
            got.set()

    watcher.event_log_storage.watch(run_id, None, callback)
    try:
        writer.report_engine_event("hello from the run", writer.get_run_by_id(run_id))
        deadline = time.monotonic() + 20
        while not got.is_set() and time.monotonic() < deadline:
            got.wait(0.5)
        assert got.is_set(), f"no callback for the new event (saw {seen})"
    finally:
        watcher.event_log_storage.end_watch(run_id, callback)
        watcher.dispose()
        writer.dispose()


def test_an_instance_made_with_dagsters_own_storage_keeps_its_history(tmp_path):
    # an OUT written before this storage existed (dagster.yaml without a storage entry): the
    # runner adds the entry, and the runs and materialisations already there stay readable
    from smallcrop_pipelines.runner import INSTANCE_DIR, INSTANCE_YAML

    home = tmp_path / "out" / INSTANCE_DIR
    home.mkdir(parents=True)
    (home / "dagster.yaml").write_text(yaml.safe_dump(INSTANCE_YAML))
    old = dg.DagsterInstance.from_config(str(home))
    assert not isinstance(old.event_log_storage, PooledSqliteEventLogStorage)
    dg.materialize([numbered], instance=old, partition_key="c1")
    old.dispose()
    new = open_instance(tmp_path / "out")
    assert isinstance(new.event_log_storage, PooledSqliteEventLogStorage)
    assert len(new.get_runs()) == 1
    records = new.fetch_materializations(dg.AssetKey("numbered"), limit=10).records
    assert [r.partition_key for r in records] == ["c1"]
    dg.materialize([numbered], instance=new, partition_key="c2")
    assert len(new.fetch_materializations(dg.AssetKey("numbered"), limit=10).records) == 2
    new.dispose()
