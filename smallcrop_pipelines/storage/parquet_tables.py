"""Parquet backend of :class:`~smallcrop_pipelines.storage.tables.TableStore`: one file per partition.

Used for every non-local URL (``s3://``, ``gs://``, ``memory://``... through fsspec/UPath): the
backend for many machines writing to one shared store. DuckDB writes the files and queries them;
no other dependency (no pyarrow). Construct it through ``TableStore(url)``, not directly.

Layout under the store root (``OUT/smallcrop.tables`` as chosen by
:func:`~smallcrop_pipelines.resources.stores.stores_for_out`)::

    <root>/<table>/<partition-id>.parquet                 one partition: all of its rows
    <root>/<table>/<partition-id>.parquet~tmp~<token>     a write in progress (or killed): ignored

``partition-id`` is 32 hex digits (128 bits) of the SHA-256 of the partition key, canonicalised:
column names lower-cased and sorted, each value cast to its column's type (so ``"2021-05-18"``
and ``datetime.date(2021, 5, 18)`` are the same ``DATE`` key) and written in a fixed text form
(``None`` for NULL). It is a pure function of the key, so rewriting a partition always lands on
the same name: replace, never duplicate. The key itself, the write token and the write time are
in the file's Parquet key-value metadata (``"smallcrop"``: JSON), in the same object as the rows,
so they can never disagree with it.

Every file holds every column its table had when it was written (registered columns in registry
order, then the extra columns in the order they were added; NULL where the rows lack them), with
the table's types. A table is the union of its files (``read_parquet(..., union_by_name =
true)``, files in write order), so a column added by one partition reads as NULL in the others,
as in the DuckDB file.

Write protocol (:meth:`ParquetTables.replace`): read the table's current columns, types and keys
from its files; check and cast the rows exactly as the DuckDB backend does (the same
code, on an in-memory DuckDB table); write the Parquet file locally with DuckDB (``COPY ... TO``);
upload it as ``~tmp~<token>``; move it over ``<partition-id>.parquet``. Then remove the
partition's leftover temp files that belong to no live write (the rules of
:func:`~smallcrop_pipelines.storage.arrays.is_stale`, whose tokens this module shares). Any
error before the move leaves the old file, and removes the temp file when it still can; a
process killed meanwhile leaves a temp file that readers never look at and the next write of that
partition cleans.

What "atomic" means here: a move of one object. On S3 and GCS that is a server-side copy, which
makes the new object appear whole or not at all, followed by a delete of the temp object; on
``memory://`` a dictionary update. Readers never see a half-written file: a file only appears
under its real name by that move. And DuckDB never reads the store directly: it reads through
:class:`WholeFiles`, which fetches each file whole, in one request, the first time an operation
touches it, so one read sees each partition as one version even while it is being replaced
(ranged reads could otherwise pair the footer of one version with the pages of the next). A
read that fails because a file vanished between listing and fetching (a concurrent delete) is
started again, up to :data:`READ_ATTEMPTS` times; a failure on files that did not change (a
corrupt file) is raised. Listings must be strongly consistent (S3, GCS and Azure are). All of
this is exercised on ``memory://`` (and an in-memory stand-in for ``s3://``), not against a real
object store.

Concurrency: no lock and no Dagster pool. Different partitions may be written at the same time
by any number of processes and machines: each writes its own file. Two writers of the *same*
partition race: both files are whole, and the last move wins (never a mix). Writers of one table
that bring a *new* column at the same time may give it different types in their files; the
union then takes DuckDB's common type (or a read fails with a type error) — register columns in
:data:`~smallcrop_pipelines.storage.schema.TABLES` to fix their types.

Differences from the DuckDB file, all following from "a partition is a file":

- A key names one file, so every write and delete of one table must name the same key columns
  (``ValueError`` otherwise; two writers starting a table at once with different key columns are
  not caught).
- Deleting a table's last partition removes the table: it no longer lists in
  :meth:`~smallcrop_pipelines.storage.tables.TableStore.tables`, and its extra columns go with
  it.
- Cost: every write fetches the files of its table (for their columns, types and keys), and
  every read those of the tables it exposes (``read(table)``: that table; ``query``: the tables
  the SQL names, or all when DuckDB's parser cannot tell) — one GET per file, held in memory for
  the operation. Fine for hundreds to a few thousand small partitions per table; beyond that,
  compact (not built).
"""

from __future__ import annotations

import datetime as dt
import decimal
import hashlib
import io
import json
import os
import re
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager, suppress
from dataclasses import dataclass, field
from typing import Any, TypeVar

import duckdb
import pandas as pd
from fsspec import AbstractFileSystem
from upath import UPath

from smallcrop_pipelines.storage import tables as _tables
from smallcrop_pipelines.storage.arrays import STALE_AFTER_S, _in_flight, _token, is_stale
from smallcrop_pipelines.storage.schema import TABLES

_T = TypeVar("_T")

SUFFIX = ".parquet"
TMP_SEP = "~tmp~"
META_KEY = "smallcrop"
"""Parquet key-value metadata key of a partition file: JSON ``{"format", "table", "key",
"token", "written_at_ns", "rows"}``."""
FORMAT = 1
READ_ATTEMPTS = 5
"""How often a read or a write's schema look-up starts again when files changed under it."""

_FILE = re.compile(r"[0-9a-f]{32}\.parquet\Z")
_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")
_ID_SALT = "smallcrop-partition-v1\n"
# What a file that vanished or changed between listing and reading raises through DuckDB.
_VANISHED = (duckdb.IOException, duckdb.InvalidInputException, FileNotFoundError)


def canonical_value(value: object) -> str | None:
    """The fixed text form of one key value as DuckDB returned it, cast to its column's type.

    ``None`` for NULL; ``true``/``false``; integers in decimal; floats as Python's shortest
    ``repr``; dates and timestamps in ISO 8601; text as is. Independent of the DuckDB version.
    """
    if value is None:
        return None
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, decimal.Decimal):
        return str(value.normalize())
    if isinstance(value, dt.datetime | dt.date | dt.time):
        return value.isoformat()
    return str(value)


def partition_id(key: Mapping[str, str | None]) -> str:
    """The file stem of a partition: 32 hex digits of SHA-256 over the canonical key.

    Args:
        key: ``{column: canonical value}`` (:func:`canonical_value`); names compare
            case-insensitively, so they are lower-cased, and sorted.
    """
    items = sorted((name.lower(), value) for name, value in key.items())
    text = _ID_SALT + json.dumps(items, ensure_ascii=False, separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:32]


def _sql_text(value: str) -> str:
    """A SQL string literal."""
    return "'" + value.replace("'", "''") + "'"


def _file_list(urls: list[str]) -> str:
    return "[" + ", ".join(_sql_text(u) for u in urls) + "]"


def _upload(fs: Any, local: str, remote: str) -> None:
    """Send the local file to ``remote`` (the temp name). A function of its own so that tests can
    make it fail half-way."""
    fs.put_file(local, remote)


def _move(fs: Any, src: str, dst: str) -> None:
    """Move one object over another (copy + delete on object stores; see the module docstring)."""
    fs.mv(src, dst)


class WholeFiles(AbstractFileSystem):
    """The store's filesystem as DuckDB sees it during one operation: read-only, and every file
    fetched whole, in one request, the first time DuckDB touches it, then served from memory.

    So one operation sees each file as one version — never the footer of one version and the
    pages of the next, which ranged reads of an object replaced meanwhile could give — and a
    small file costs one GET instead of a HEAD and several ranged GETs. The price: the files an
    operation uses are held in memory while it runs (a table's files are small: one partition
    each). A file that is gone reads as "No files found" (an ``IOException``).
    """

    cachable = False  # one instance per connection, never shared through fsspec's instance cache

    def __init__(self, fs: Any) -> None:
        super().__init__()
        self.fs = fs
        self.protocol = fs.protocol
        self._files: dict[str, bytes] = {}
        self._lock = threading.Lock()

    def fetch(self, path: str) -> bytes:
        """The whole file (fetched on first use; the same bytes for the rest of the operation)."""
        key = self.fs._strip_protocol(path)
        with self._lock:
            data = self._files.get(key)
        if data is None:
            fetched = self.fs.cat_file(key)
            with self._lock:
                data = self._files.setdefault(key, bytes(fetched))
        return data

    def unstrip_protocol(self, name: str) -> str:
        return self.fs.unstrip_protocol(name)

    def glob(self, path: str, **kwargs: Any) -> list[str]:
        """DuckDB globs every path it is given; ours are plain file names, never patterns."""
        try:
            self.fetch(path)
        except FileNotFoundError:
            return []
        return [path]

    def exists(self, path: str, **kwargs: Any) -> bool:
        return bool(self.glob(path))

    def info(self, path: str, **kwargs: Any) -> dict[str, Any]:
        return {"name": self.fs._strip_protocol(path), "size": len(self.fetch(path)), "type": "file"}

    def size(self, path: str) -> int:
        return len(self.fetch(path))

    def modified(self, path: str) -> dt.datetime:
        return dt.datetime(1970, 1, 1, tzinfo=dt.UTC)  # the bytes never change within an operation

    def open(self, path: str, mode: str = "rb", **kwargs: Any) -> io.BytesIO:
        if mode != "rb":
            raise PermissionError(f"{path}: the table store's files are read-only to DuckDB (mode {mode!r})")
        return io.BytesIO(self.fetch(path))

    def ls(self, path: str, detail: bool = True, **kwargs: Any) -> list[Any]:
        return self.fs.ls(path, detail=detail, **kwargs)


@dataclass
class _Snapshot:
    """What one listing of a table folder found."""

    files: list[str] = field(default_factory=list)  # partition file names, in write order
    temps: list[str] = field(default_factory=list)  # temp file names
    metas: dict[str, dict[str, Any]] = field(default_factory=dict)  # file name -> its metadata


class ParquetTables:
    """The Parquet backend; arguments are checked by ``TableStore`` before they get here."""

    def __init__(self, upath: UPath) -> None:
        self.upath = upath
        self.url = str(upath).rstrip("/")
        self.root = upath.path.rstrip("/")
        self._fs: Any = None

    @property
    def fs(self) -> Any:
        """The fsspec filesystem (created on first use, so that building a store opens nothing)."""
        if self._fs is None:
            self._fs = self.upath.fs
        return self._fs

    # ----------------------------------------------------------------------------- paths

    def _folder(self, table: str) -> str:
        return f"{self.root}/{table}"

    def _duck(self, path: str) -> str:
        """A path of the filesystem as a URL DuckDB hands back to it (protocol included)."""
        return self.fs.unstrip_protocol(path)

    def _names(self, folder: str) -> list[str]:
        """Names directly under ``folder`` ([] when it does not exist); never a cached listing."""
        self.fs.invalidate_cache(folder)
        try:
            entries = self.fs.ls(folder, detail=False)
        except (FileNotFoundError, NotADirectoryError):
            return []
        return [str(p).rstrip("/").rsplit("/", 1)[-1] for p in entries]

    def _partition_files(self, table: str) -> tuple[list[str], list[str]]:
        """(partition file names sorted, temp file names) in a table's folder."""
        names = self._names(self._folder(table))
        return sorted(n for n in names if _FILE.match(n)), [n for n in names if TMP_SEP in n]

    def _table_names(self) -> list[str]:
        return sorted(n for n in self._names(self.root) if _IDENTIFIER.match(n))

    @contextmanager
    def _connection(self) -> Iterator[duckdb.DuckDBPyConnection]:
        """An in-memory DuckDB connection that reads this store's filesystem (:class:`WholeFiles`)."""
        con = duckdb.connect(":memory:")
        try:
            _tables._run(con, "SET TimeZone = 'UTC'")
            con.register_filesystem(WholeFiles(self.fs))
            yield con
        finally:
            con.close()

    # ----------------------------------------------------------------------------- snapshots

    def _snapshot(self, con: duckdb.DuckDBPyConnection, table: str, seen: dict[str, list[str]]) -> _Snapshot:
        """List a table's folder (noting the files in ``seen[table]``) and read its files'
        metadata; the snapshot's files are in write order."""
        files, temps = self._partition_files(table)
        seen[table] = files
        snap = _Snapshot(temps=temps)
        if not files:
            return snap
        folder = self._folder(table)
        urls = {self._duck(f"{folder}/{name}"): name for name in files}
        rows = _tables._run(
            con,
            f"SELECT file_name, value FROM parquet_kv_metadata({_file_list(list(urls))}) WHERE key = ?",
            [META_KEY.encode()],
        )
        for url, value in rows:
            with suppress(ValueError, TypeError, KeyError):
                snap.metas[urls[url]] = json.loads(bytes(value).decode("utf-8"))
        snap.files = sorted(files, key=lambda n: (int(snap.metas.get(n, {}).get("written_at_ns", 0)), n))
        return snap

    def _urls(self, table: str, snap: _Snapshot) -> str:
        folder = self._folder(table)
        return _file_list([self._duck(f"{folder}/{name}") for name in snap.files])

    def _changed(self, seen: dict[str, list[str]]) -> bool:
        """Whether the partition files of the tables in ``seen`` are not those seen any more."""
        return any(self._partition_files(name)[0] != files for name, files in seen.items())

    def _with_table(self, table: str, work: Callable[[duckdb.DuckDBPyConnection, _Snapshot], _T]) -> _T:
        """``work(con, snapshot)`` on a connection holding ``table`` as an empty table with the
        columns and types its files have (absent when it has no files). Starts again when reading
        the footers fails while the files changed."""
        for attempt in range(READ_ATTEMPTS):
            seen: dict[str, list[str]] = {}
            with self._connection() as con:
                try:
                    snap = self._snapshot(con, table, seen)
                    if snap.files:
                        _tables._run(
                            con,
                            f"CREATE TABLE {_tables._q(table)} AS SELECT * FROM read_parquet("
                            f"{self._urls(table, snap)}, union_by_name = true) LIMIT 0",
                        )
                except _VANISHED:
                    if attempt + 1 < READ_ATTEMPTS and self._changed(seen):
                        continue
                    raise
                return work(con, snap)
        raise AssertionError("unreachable")  # pragma: no cover

    # ----------------------------------------------------------------------------- writing

    def replace(self, table: str, rows: pd.DataFrame, key: dict[str, object]) -> int:
        token = _token()
        with _in_flight(token):

            def write(con: duckdb.DuckDBPyConnection, snap: _Snapshot) -> tuple[int, str, _Snapshot]:
                self._check_key_columns(table, snap, key)
                inserted = _tables._replace(con, table, rows, key)  # the DuckDB backend's checks
                columns = _tables._table_columns(con, table) or {}
                canonical = _canonical_key(con, table, key, columns)
                pid = partition_id(canonical)
                meta = {
                    "format": FORMAT,
                    "table": table,
                    "key": canonical,
                    "token": token,
                    "written_at_ns": time.time_ns(),
                    "rows": inserted,
                }
                with tempfile.TemporaryDirectory(prefix="smallcrop-table-") as folder:
                    local = os.path.join(folder, f"{pid}{SUFFIX}")
                    _tables._run(
                        con,
                        f"COPY {_tables._q(table)} TO {_sql_text(local)} (FORMAT parquet, "
                        f"COMPRESSION zstd, KV_METADATA {{{META_KEY}: {_sql_text(json.dumps(meta))}}})",
                    )
                    self._install(local, table, pid, token)
                return inserted, pid, snap

            inserted, pid, snap = self._with_table(table, write)
        self._clean(table, pid, snap.temps)
        return inserted

    def _install(self, local: str, table: str, pid: str, token: str) -> None:
        """Upload ``local`` under the temp name and move it over the partition's file."""
        final = f"{self._folder(table)}/{pid}{SUFFIX}"
        tmp = f"{final}{TMP_SEP}{token}"
        try:
            _upload(self.fs, local, tmp)
            _move(self.fs, tmp, final)
        except BaseException:
            with suppress(Exception):
                if self.fs.exists(tmp):
                    self.fs.rm_file(tmp)
            raise
        finally:
            self.fs.invalidate_cache(self._folder(table))

    def _clean(self, table: str, pid: str, temps: list[str]) -> None:
        """Remove this partition's temp files (seen before the write) that no live write owns."""
        prefix = f"{pid}{SUFFIX}{TMP_SEP}"
        for name in temps:
            if name.startswith(prefix) and is_stale(name[len(prefix) :], stale_after_s=STALE_AFTER_S):
                with suppress(FileNotFoundError):
                    self.fs.rm_file(f"{self._folder(table)}/{name}")
        self.fs.invalidate_cache(self._folder(table))

    def _check_key_columns(self, table: str, snap: _Snapshot, key: Mapping[str, object]) -> None:
        """Refuse a key whose columns differ from those the table's partitions are keyed by."""
        wanted = sorted(name.lower() for name in key)
        for name in snap.files:
            stored = snap.metas.get(name, {}).get("key")
            if not isinstance(stored, dict):
                continue
            have = sorted(column.lower() for column in stored)
            if have != wanted:
                raise ValueError(
                    f"table {table!r} at {self.url}: its partitions are keyed by {have}, not {wanted}; "
                    "on a Parquet table store a partition is one file, so every write and delete of "
                    "a table must name the same key columns"
                )

    def delete(self, table: str, key: dict[str, object]) -> int:
        def find(con: duckdb.DuckDBPyConnection, snap: _Snapshot) -> tuple[str, int | None, list[str]] | None:
            if not snap.files:
                return None
            columns = _tables._table_columns(con, table) or {}
            _tables._key_clause(table, key, columns)  # a column the table lacks: ValueError, as in DuckDB
            self._check_key_columns(table, snap, key)
            pid = partition_id(_canonical_key(con, table, key, columns))
            name = f"{pid}{SUFFIX}"
            if name not in snap.files:
                return pid, None, snap.temps
            url = self._duck(f"{self._folder(table)}/{name}")
            n = _tables._run(con, f"SELECT num_rows FROM parquet_file_metadata({_sql_text(url)})")[0][0]
            return pid, int(n), snap.temps

        found = self._with_table(table, find)
        if found is None:
            return 0
        pid, n, temps = found
        if n is not None:
            try:
                self.fs.rm_file(f"{self._folder(table)}/{pid}{SUFFIX}")
            except FileNotFoundError:  # deleted by someone else meanwhile
                n = None
        self._clean(table, pid, temps)
        return n or 0

    # ----------------------------------------------------------------------------- reading

    def reading(
        self,
        run: Callable[[duckdb.DuckDBPyConnection], _T],
        *,
        table: str | None = None,
        sql: str | None = None,
    ) -> _T:
        """``run(con)`` on an in-memory connection where stored tables are views over their files,
        and registered tables without files are empty temporary tables with their registered
        columns. Which stored tables: ``table``; else those ``sql`` names, when DuckDB's parser
        can tell and they are all stored tables (else every one). Starts again (up to
        :data:`READ_ATTEMPTS` times) when it fails while the files changed under it."""
        names: list[str] | None = [table] if table is not None else None
        for attempt in range(READ_ATTEMPTS):
            seen: dict[str, list[str]] = {}
            with self._connection() as con:
                if names is None:
                    names = _referenced(con, sql, self._table_names())
                try:
                    for name in names:
                        snap = self._snapshot(con, name, seen)
                        if snap.files:
                            _tables._run(
                                con,
                                f"CREATE VIEW {_tables._q(name)} AS SELECT * FROM read_parquet("
                                f"{self._urls(name, snap)}, union_by_name = true)",
                            )
                    wanted = TABLES if table is None else {table: TABLES[table]} if table in TABLES else {}
                    _tables._create_empty(con, {n: c for n, c in wanted.items() if not seen.get(n)})
                    return run(con)
                except _VANISHED:
                    if attempt + 1 < READ_ATTEMPTS and self._changed(seen):
                        continue
                    raise
        raise AssertionError("unreachable")  # pragma: no cover

    def tables(self) -> list[str]:
        return [name for name in self._table_names() if self._partition_files(name)[0]]

    def row_counts(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for name in self.tables():

            def count(con: duckdb.DuckDBPyConnection, snap: _Snapshot, name: str = name) -> int:
                if not snap.files:
                    return 0
                files = self._urls(name, snap)
                sql = f"SELECT coalesce(sum(num_rows), 0) FROM parquet_file_metadata({files})"
                return int(_tables._run(con, sql)[0][0])

            n = self._with_table(name, count)
            if n:
                counts[name] = n
        return counts


def _referenced(con: duckdb.DuckDBPyConnection, sql: str | None, stored: list[str]) -> list[str]:
    """The stored tables a query reads, by DuckDB's parser; all of them when it cannot tell
    (a parse or bind error, no table, or a name that is neither a stored nor a registered
    table, such as a system view, which may show any table)."""
    if sql is None:
        return stored
    try:
        names = {name.rsplit(".", 1)[-1].lower() for name in con.get_table_names(sql)}
    except duckdb.Error:
        return stored
    by_lower = {name.lower(): name for name in stored}
    registered = {name.lower() for name in TABLES}
    if not names or not names <= set(by_lower) | registered:
        return stored
    return [by_lower[name] for name in sorted(names) if name in by_lower]


def _canonical_key(
    con: duckdb.DuckDBPyConnection, table: str, key: Mapping[str, object], columns: Mapping[str, str]
) -> dict[str, str | None]:
    """``{stored column name: canonical value}``: each key value cast by DuckDB to its column's
    type, then :func:`canonical_value` (so a key means the same partition whatever Python type
    it was given in)."""
    canonical: dict[str, str | None] = {}
    for name, value in key.items():
        column = _tables._lookup(columns, name)
        if column is None:
            raise ValueError(f"table {table!r} has no column {name!r} (named in key)")
        cast = _tables._run(con, f"SELECT CAST(? AS {columns[column]})", [value])[0][0]
        canonical[column] = canonical_value(cast)
    return canonical
