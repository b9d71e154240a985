"""Dagster's SQLite instance storage with pooled connections and WAL-friendly commits.

Dagster's own :class:`~dagster._core.storage.sqlite_storage.DagsterSqliteStorage` opens a new
SQLAlchemy engine, and with it a new SQLite connection, for every event it stores, and closes it
again. Its databases are in WAL mode, so the close of the last connection checkpoints the WAL
into the database, and every commit is fsynced (SQLite's default ``synchronous=FULL``). A batch
of captures stores ~26 events per capture, and on the 2-core development machine each cost
~20 ms, most of it disk syncs (``benchmarks/batching.py`` measures it side by side).

:class:`SmallcropSqliteStorage` is the same storage — the same files in the same layout
(``history/runs.db``, ``history/runs/*.db``, ``schedules/``), readable by stock Dagster and the
other way round — with one difference in its event log (:class:`PooledSqliteEventLogStorage`):
it keeps one engine per database open (so the WAL stays open between commits) and sets
``synchronous=NORMAL``, SQLite's recommended setting in WAL mode: a commit is not fsynced, the
WAL is synced at checkpoints. A crash of the process loses nothing; a power cut or kernel crash
may lose the last events, never the database's consistency. The captures' own results are not
in these files (they live in DuckDB and Zarr, with their own commits), so at worst the UI misses
the last few events of a run cut off by a power cut.

It is the default ``storage`` of the instance the runner creates (``runner.instance_home``);
put ``storage: sqlite: ...`` (or Postgres) in ``OUT/.dagster/dagster.yaml`` to use Dagster's own.
WAL needs a local file system: on a network file system (NFS) use Dagster's Postgres storage.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from dagster._core.storage.event_log.sqlite.sqlite_event_log import (
    INDEX_SHARD_NAME,
    SQLITE_BUSY_TIMEOUT_SECONDS,
    SqliteEventLogStorage,
    SqliteEventLogStorageWatchdog,
)
from dagster._core.storage.runs.sqlite.sqlite_run_storage import SqliteRunStorage
from dagster._core.storage.schedules.sqlite.sqlite_schedule_storage import SqliteScheduleStorage
from dagster._core.storage.sqlite_storage import (
    DagsterSqliteStorage,
    _event_logs_directory,
    _runs_directory,
    _schedule_directory,
)
from dagster._serdes import ConfigurableClassData
from dagster._utils import mkdir_p
from sqlalchemy import create_engine, event
from sqlalchemy.engine import Engine
from sqlalchemy.pool import QueuePool
from watchdog.events import FileSystemEvent, PatternMatchingEventHandler
from watchdog.observers import Observer

#: Run shards whose engine stays open (the index shard always does); older ones are disposed.
OPEN_SHARDS = 8


def _pragmas(dbapi_connection: Any, _record: Any) -> None:
    cursor = dbapi_connection.cursor()
    try:
        cursor.execute("PRAGMA synchronous=NORMAL")
    finally:
        cursor.close()


class _WalWatchdog(SqliteEventLogStorageWatchdog):
    """Dagster's run-log watcher, woken by writes to the shard's WAL too.

    With connections kept open, a commit goes to ``<run>.db-wal`` and reaches ``<run>.db`` only
    at a checkpoint; the stock watcher (the UI's live run log) watches ``<run>.db`` alone.
    """

    def __init__(self, storage: SqliteEventLogStorage, run_id: str, callback: Any, cursor: str | None):
        super().__init__(storage, run_id, callback, cursor)
        PatternMatchingEventHandler.__init__(self, patterns=[self._log_path, self._log_path + "-wal"])

    def on_modified(self, event: FileSystemEvent) -> None:
        self._process_log()


class PooledSqliteEventLogStorage(SqliteEventLogStorage):
    """:class:`SqliteEventLogStorage` that keeps its engines (and SQLite connections) open.

    One engine per shard (the index and the most recent :data:`OPEN_SHARDS` run shards), each
    with a small connection pool and ``synchronous=NORMAL``. Dagster's own lock serialises the
    connections of one process, as in the parent class; other processes (webserver, daemon, other
    runs) share the files through SQLite's locking, as before.
    """

    def __init__(self, base_dir: str, inst_data: ConfigurableClassData | None = None) -> None:
        self._engines: OrderedDict[str, Engine] = OrderedDict()  # guarded by the parent's _db_lock
        super().__init__(base_dir, inst_data=inst_data)

    @classmethod
    def from_config_value(cls, inst_data: ConfigurableClassData | None, config_value: Any):
        return cls(inst_data=inst_data, **config_value)  # the parent's names its own class

    def _engine(self, shard: str) -> Engine:
        """The open engine of ``shard`` (created on first use); the caller holds ``_db_lock``."""
        engine = self._engines.get(shard)
        if engine is not None:
            self._engines.move_to_end(shard)
            return engine
        engine = create_engine(
            self.conn_string_for_shard(shard),
            poolclass=QueuePool,
            pool_size=1,
            max_overflow=4,
            connect_args={"timeout": SQLITE_BUSY_TIMEOUT_SECONDS, "check_same_thread": False},
        )
        event.listen(engine, "connect", _pragmas)
        self._engines[shard] = engine
        runs = [s for s in self._engines if s != INDEX_SHARD_NAME]
        for old in runs[: max(0, len(runs) - OPEN_SHARDS)]:
            self._engines.pop(old).dispose()
        return engine

    @contextmanager
    def _connect(self, shard: str) -> Iterator[Any]:
        with self._db_lock:
            engine = self._engine(shard)
            if shard not in self._initialized_dbs:
                self._initdb(engine)
                self._initialized_dbs.add(shard)
            with engine.connect() as conn:
                with conn.begin():
                    yield conn

    def watch(self, run_id: str, cursor: str | None, callback: Any) -> None:
        if not self._obs:
            self._obs = Observer()
            self._obs.start()
        watcher = _WalWatchdog(self, run_id, callback, cursor)
        self._watchers[run_id][callback] = (
            watcher,
            self._obs.schedule(watcher, self._base_dir, recursive=True),
        )

    def _dispose_engines(self, keep_index: bool) -> None:
        with self._db_lock:
            for shard in list(self._engines):
                if keep_index and shard == INDEX_SHARD_NAME:
                    continue
                self._engines.pop(shard).dispose()

    def wipe(self) -> None:
        # the run shards' files are deleted: close their connections first
        self._dispose_engines(keep_index=True)
        super().wipe()

    def upgrade(self) -> None:
        super().upgrade()
        self._dispose_engines(keep_index=False)

    def dispose(self) -> None:
        self._dispose_engines(keep_index=False)
        super().dispose()


class SmallcropSqliteStorage(DagsterSqliteStorage):
    """Dagster's SQLite storage (same files, same layout) with :class:`PooledSqliteEventLogStorage`.

    ``dagster.yaml``::

        storage:
          custom:
            module: smallcrop_pipelines.storage.dagster_sqlite
            class: SmallcropSqliteStorage
            config:
              base_dir: /path/to/OUT/.dagster
    """

    def __init__(self, base_dir: str, inst_data: ConfigurableClassData | None = None) -> None:
        # the parent's __init__ would open the stock event log storage first; build the parts here
        self.base_dir = base_dir
        mkdir_p(base_dir)
        self._run_storage = SqliteRunStorage.from_local(_runs_directory(base_dir))
        self._event_log_storage = PooledSqliteEventLogStorage(_event_logs_directory(base_dir))
        self._schedule_storage = SqliteScheduleStorage.from_local(_schedule_directory(base_dir))
        self._inst_data = inst_data
        super(DagsterSqliteStorage, self).__init__()

    @classmethod
    def from_config_value(cls, inst_data: ConfigurableClassData | None, config_value: Any):
        return cls(inst_data=inst_data, **config_value)  # the parent's names its own class


def storage_config(home: str) -> dict[str, Any]:
    """The ``storage`` entry of an instance's ``dagster.yaml`` for this storage at ``home``."""
    return {
        "custom": {
            "module": __name__,
            "class": SmallcropSqliteStorage.__name__,
            "config": {"base_dir": str(home)},
        }
    }
