"""Table store: the result tables (CONTRACTS.md §6), addressed by a path or a URL.

One interface, :class:`TableStore`, two backends chosen by the address:

- **A local path** (``OUT/smallcrop.duckdb``, a :class:`~pathlib.Path`, ``file://``): one DuckDB
  file. A partition's rows are replaced in one transaction (create/extend the table, delete the
  rows matching the partition key, insert the new rows): re-materialising replaces, never
  duplicates, and a failure anywhere rolls everything back and leaves the old rows.
- **Any other fsspec URL** (``s3://bucket/out/smallcrop.tables``, ``gs://...``, ``memory://...``
  in tests; the filesystem's package must be installed): one Parquet file per (table, partition
  key) on that store, ``<url>/<table>/<partition-id>.parquet``, written under a temporary name and
  moved into place, and queried by DuckDB over the files. See
  :mod:`~smallcrop_pipelines.storage.parquet_tables` for the layout and its guarantees. This is
  the backend for many machines writing to one shared store.

Both backends validate rows with the same code (the same ``ValueError`` messages), store the same
column types, and read through DuckDB, so :meth:`TableStore.read` and :meth:`TableStore.query`
give the same frames for the same sequence of writes (tests pin this). Where they differ:

- Concurrency. DuckDB file: DuckDB lets one process open a file for writing, or any number of
  processes open it read-only, but not both at once. So every call here opens its own connection
  and closes it before returning; writers are serialised by the Dagster concurrency pool
  ``duckdb_writer``, not by locks in this module. A connection that finds the file locked by
  another process (a writer, or a reader while we want to write) is retried for up to
  ``lock_timeout_s`` and then fails with :class:`StoreLockedError`, which says so.
  Parquet: no lock and no pool needed; different partitions may be written at the same time by
  any number of processes and machines, and readers never block writers. Two writers of the
  *same* partition race: the last move wins, whole (never a mix of the two).
- Partition keys. DuckDB file: a key is a row predicate (delete the rows whose key columns equal
  the key). Parquet: a key names one file, so every write and delete of a table must name the
  same key columns (a ``ValueError`` says so otherwise).
- A table whose partitions were all deleted still exists in a DuckDB file (with every column it
  ever had); on Parquet it is gone (a registered table then reads as its registered columns).

Types: registered tables (:data:`~smallcrop_pipelines.storage.schema.TABLES`) are created with
their registered types; other tables and extra columns take the type DuckDB infers from the
first rows that bring them. ``TIMESTAMP`` holds UTC (every connection runs with
``TimeZone = 'UTC'``; time-zone-aware pandas timestamps are converted to UTC). On read (DuckDB
2.0 with pandas 3), ``DATE`` and ``TIMESTAMP`` come back as ``datetime64[us]``, ``INTEGER`` as
``int32`` and ``BOOLEAN`` as ``bool`` (the nullable ``Int32`` / ``boolean`` dtypes when the
result holds NULLs), ``TEXT`` as ``str`` (``object`` in an empty result).

Values are checked before anything is written (:func:`~smallcrop_pipelines.storage.schema.
column_problem`): text into a number column, non-integral floats into an integer column, strings
into a ``DATE`` and the like are refused with a ``ValueError`` naming table and column, instead
of being cast (DuckDB would round 1.5 to 2).

Queries are read-only: the DuckDB file is opened read-only; where a query runs on an in-memory
connection (the Parquet backend, or a DuckDB path whose file does not exist yet) only ``SELECT``,
``EXPLAIN``, ``PRAGMA`` and ``CALL`` statements are accepted.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

import duckdb
import numpy as np
import pandas as pd
from upath import UPath

from smallcrop_pipelines.storage.schema import (
    TABLES,
    as_sql_value,
    check_identifier,
    column_problem,
    validate_rows,
)

_ROWS_VIEW = "_smallcrop_rows"
_STAGE = "_smallcrop_stage"
#: The staged rows' part index when several partitions of a table are replaced at once.
_PART = "_smallcrop_part"
_LOCAL_PROTOCOLS = ("", "file", "local")
_QUERY_STATEMENTS = frozenset(
    {
        duckdb.StatementType.SELECT,
        duckdb.StatementType.EXPLAIN,
        duckdb.StatementType.PRAGMA,
        duckdb.StatementType.CALL,
    }
)

_T = TypeVar("_T")


class StoreLockedError(RuntimeError):
    """The DuckDB file stayed locked by another process for longer than ``lock_timeout_s``."""


def _q(name: str) -> str:
    """Quote an identifier (already checked to be ``[A-Za-z_][A-Za-z0-9_]*``)."""
    return f'"{name}"'


class TableStore:
    """Result tables in one local DuckDB file, or as Parquet files on an fsspec store.

    Args:
        path: where the tables live. A local path (``"OUT/smallcrop.duckdb"``, a
            :class:`~pathlib.Path` or a ``file://`` URL): a DuckDB file, created with its folder on
            the first write. Any other fsspec URL (``"s3://bucket/OUT/smallcrop.tables"``,
            ``"memory://name/smallcrop.tables"``): a folder of Parquet files, one per partition
            (see :mod:`~smallcrop_pipelines.storage.parquet_tables`); nothing is created before
            the first write, and nothing is opened before the first call.
        lock_timeout_s: DuckDB file only: how long to keep retrying while another process holds
            the file (the Parquet backend takes no lock).
        storage_options: Parquet backend only: passed to fsspec (endpoint, credentials...).

    Raises:
        ValueError: an empty path, ``":memory:"`` (use ``memory://name`` for a throw-away store),
            a negative ``lock_timeout_s``, or ``storage_options`` for a local path.

    Attributes:
        path: the DuckDB file (an absolute :class:`~pathlib.Path`), or the Parquet store's root
            (a :class:`~upath.UPath`).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        lock_timeout_s: float = 10.0,
        storage_options: Mapping[str, Any] | None = None,
    ) -> None:
        if not isinstance(path, str | os.PathLike) or not str(path):
            raise ValueError(f"path must be a local DuckDB file path or a URL (got {path!r})")
        text = os.fspath(path)
        if text == ":memory:":
            raise ValueError(
                "path ':memory:' is not a table store: give a local DuckDB file such as "
                "OUT/smallcrop.duckdb, or a URL such as memory://name/smallcrop.tables"
            )
        if lock_timeout_s < 0:
            raise ValueError(f"lock_timeout_s must be >= 0 (got {lock_timeout_s})")
        self.lock_timeout_s = float(lock_timeout_s)
        options = dict(storage_options or {})
        upath = UPath(text)
        if upath.protocol in _LOCAL_PROTOCOLS:
            if options:
                raise ValueError(f"storage_options are for URLs, not for the local file {text!r}")
            self.path: Path | UPath = Path(upath.path).absolute()
            self._backend: Any = _DuckDBFile(self.path, self.lock_timeout_s)
        else:
            from smallcrop_pipelines.storage.parquet_tables import ParquetTables

            self.path = UPath(text, **options) if options else upath
            self._backend = ParquetTables(self.path)

    @property
    def url(self) -> str:
        """The normalised address: the DuckDB file's absolute path, or the Parquet store's URL."""
        return str(self.path) if self.is_local else self._backend.url

    @property
    def is_local(self) -> bool:
        """Whether the tables are a local DuckDB file (else Parquet files on an fsspec store)."""
        return isinstance(self._backend, _DuckDBFile)

    @property
    def backend(self) -> str:
        """``"duckdb"`` (one local file) or ``"parquet"`` (one file per partition on a store)."""
        return "duckdb" if self.is_local else "parquet"

    def __repr__(self) -> str:
        return f"TableStore({self.url!r})"

    # ----------------------------------------------------------------------------- writing

    def replace_partition(self, table: str, rows: pd.DataFrame, key: Mapping[str, object]) -> int:
        """Replace the rows of one partition of ``table`` by ``rows``, all or nothing.

        DuckDB file, in one transaction: create the table if missing (registered types, else
        inferred from ``rows``); add, as nullable columns, the registered columns an older table
        lacks and the columns of ``rows`` the table lacks; delete the rows whose ``key`` columns
        equal ``key`` (NULL-safe: a ``None`` key value matches NULL); insert ``rows``. Any error
        rolls it all back. Parquet: the same checks and types against the table as its files
        have it, then the partition's file is written under a temporary name and moved over the
        old one; any error leaves the old file.

        Args:
            table: table name, ``[A-Za-z_][A-Za-z0-9_]*``.
            rows: the partition's rows; column names are identifiers. For a registered table every
                required column must be there (see :func:`~smallcrop_pipelines.storage.schema.
                validate_rows`) — unless ``rows`` has no rows, which deletes the partition.
            key: ``{column: value}``, at least one column; every row must carry exactly these
                values (e.g. ``{"capture": "2021-05-18__a1b2"}``). Parquet: always the same
                columns for one table.

        Returns:
            The number of rows inserted.

        Raises:
            ValueError: a bad name; a row that does not match ``key`` (naming the column); a
                missing required column or a value that does not fit its column's type (naming
                the table and column); Parquet: key columns other than the table's partitions
                use. The table is unchanged then.
            StoreLockedError: another process kept the DuckDB file locked.
        """
        key = _check_part(table, rows, key)
        if len(rows) == 0:
            self._backend.delete(table, key)
            return 0
        return self._backend.replace(table, rows, key)

    def replace_partitions(
        self, parts: Sequence[tuple[str, pd.DataFrame, Mapping[str, object]]]
    ) -> list[int]:
        """Replace several partitions, possibly of several tables, each as :meth:`replace_partition`.

        DuckDB file: one connection and one transaction for all of them (a batch of captures
        writes its rows at once), so either every partition is replaced or none is. Parquet:
        one atomic file replacement per partition, in order (a failure leaves the earlier ones
        replaced and the later ones as they were).

        Args:
            parts: ``(table, rows, key)`` triples; empty ``rows`` delete the partition.

        Returns:
            The number of rows inserted per part.
        """
        checked = [(table, rows, _check_part(table, rows, key)) for table, rows, key in parts]
        if not checked:
            return []
        if isinstance(self._backend, _DuckDBFile):
            return self._backend.replace_many(checked)
        inserted = []
        for table, rows, key in checked:
            if len(rows):
                inserted.append(self._backend.replace(table, rows, key))
            else:
                self._backend.delete(table, key)
                inserted.append(0)
        return inserted

    def delete_partition(self, table: str, key: Mapping[str, object]) -> int:
        """Delete the rows of one partition (``key`` as in :meth:`replace_partition`).

        Returns:
            The number of rows deleted (0 when the table, the partition or the store does not
            exist).
        """
        check_identifier(table, "table")
        return self._backend.delete(table, _check_key(key))

    # ----------------------------------------------------------------------------- reading

    def read(self, table: str, where: Mapping[str, object] | None = None) -> pd.DataFrame:
        """Rows of ``table`` (all, or those whose ``where`` columns equal the given values, NULL-safe).

        Opens the DuckDB file read-only (Parquet: reads the table's files). A registered table
        that does not exist yet (or no store at all) reads as an empty frame with the registered
        columns; an unknown table as an empty frame without columns. Row order is not defined.

        Raises:
            ValueError: a bad name, or a ``where`` column the table does not have.
            StoreLockedError: a writer kept the DuckDB file locked.
        """
        check_identifier(table, "table")
        conditions = _check_key(where, argument="where", allow_empty=True)

        def run(con: duckdb.DuckDBPyConnection) -> pd.DataFrame:
            columns = _table_columns(con, table, schema="any")
            if columns is None:
                return pd.DataFrame()
            sql = f"SELECT * FROM {_q(table)}"
            params: list[object] = []
            if conditions:
                clause, params = _key_clause(table, conditions, columns, argument="where")
                sql += f" WHERE {clause}"
            return con.execute(sql, params).df()

        return self._backend.reading(run, table=table)

    def query(self, sql: str, params: Sequence[object] | Mapping[str, object] | None = None) -> pd.DataFrame:
        """Run one read-only SQL query (``?`` or ``$name`` parameters) and return its result.

        Every table of the store is there under its name (Parquet: a view over its files), and
        registered tables not written yet are there, empty, with their registered columns, so a
        query over them returns an empty frame with the right columns. Writes fail (read-only).

        Raises:
            duckdb.Error: the query is invalid, names an unknown table, or would write.
            StoreLockedError: a writer kept the DuckDB file locked.
        """
        if not isinstance(sql, str) or not sql.strip():
            raise ValueError(f"sql must be a non-empty string (got {sql!r})")

        def run(con: duckdb.DuckDBPyConnection) -> pd.DataFrame:
            if _in_memory(con):
                _refuse_writes(con, sql)
            return con.execute(sql, params if params is not None else []).df()

        return self._backend.reading(run, sql=sql)

    def tables(self) -> list[str]:
        """Names of the tables stored, sorted ([] when nothing was written yet). Parquet: the
        tables with at least one partition file."""
        return self._backend.tables()

    def row_counts(self) -> dict[str, int]:
        """``{table: number of rows}`` for every stored table (for materialisation metadata)."""
        return self._backend.row_counts()

    def columns(self, table: str) -> dict[str, str]:
        """``{column: DuckDB type}`` of a table as stored (registered columns when not written yet;
        ``{}`` for an unknown table). Parquet: the union of the columns of its files."""
        check_identifier(table, "table")
        return self._backend.reading(lambda con: _table_columns(con, table, schema="any") or {}, table=table)


class _DuckDBFile:
    """The DuckDB-file backend of :class:`TableStore` (arguments already checked there)."""

    def __init__(self, path: Path, lock_timeout_s: float) -> None:
        self.path = path
        self.lock_timeout_s = lock_timeout_s

    # ----------------------------------------------------------------------------- connections

    @contextmanager
    def _connect(self, *, read_only: bool) -> Iterator[duckdb.DuckDBPyConnection]:
        """One connection for one operation, closed afterwards; retried while the file is locked."""
        if not read_only:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        deadline = time.monotonic() + self.lock_timeout_s
        delay_s = 0.02
        while True:
            try:
                con = duckdb.connect(str(self.path), read_only=read_only)
                break
            except duckdb.IOException as err:
                if "lock" not in str(err).lower():
                    raise
                remaining_s = deadline - time.monotonic()
                if remaining_s <= 0:
                    raise StoreLockedError(
                        f"{self.path}: DuckDB file is locked by another process for more than "
                        f"{self.lock_timeout_s:g} s ({err}). Only one process may write at a time: run "
                        "writers in the Dagster concurrency pool 'duckdb_writer', and close other "
                        "connections (e.g. a DuckDB shell) to this file."
                    ) from err
                time.sleep(min(delay_s, remaining_s))
                delay_s = min(2 * delay_s, 0.5)
        try:
            _run(con, "SET TimeZone = 'UTC'")
            yield con
        finally:
            con.close()

    def reading(
        self,
        run: Callable[[duckdb.DuckDBPyConnection], _T],
        *,
        table: str | None = None,
        sql: str | None = None,
    ) -> _T:
        """``run(con)`` on a read-only connection in which every registered table exists: those not
        written yet are empty temporary tables with the registered columns (in memory when there
        is no file). ``table`` and ``sql`` are hints the Parquet backend uses to read only the
        tables needed; here every table is there anyway."""
        if self.path.exists():
            context = self._connect(read_only=True)
        else:
            context = _memory_connection()
        with context as con:
            existing = set(_main_tables(con))
            _create_empty(con, {name: columns for name, columns in TABLES.items() if name not in existing})
            return run(con)

    # ----------------------------------------------------------------------------- writing

    def replace(self, table: str, rows: pd.DataFrame, key: dict[str, object]) -> int:
        with self._connect(read_only=False) as con:
            _run(con, "BEGIN TRANSACTION")
            try:
                inserted = _replace(con, table, rows, key)
                _run(con, "COMMIT")
            except BaseException:
                _run(con, "ROLLBACK")
                raise
        return inserted

    def replace_many(self, parts: list[tuple[str, pd.DataFrame, dict[str, object]]]) -> list[int]:
        with self._connect(read_only=False) as con:
            _run(con, "BEGIN TRANSACTION")
            try:
                inserted = [0] * len(parts)
                for table, indices in _groups(parts):
                    if len(indices) == 1 and not len(parts[indices[0]][1]):
                        _delete(con, table, parts[indices[0]][2])
                        continue
                    counts = _replace_parts(con, table, [(parts[i][1], parts[i][2]) for i in indices])
                    for i, n in zip(indices, counts, strict=True):
                        inserted[i] = n
                _run(con, "COMMIT")
            except BaseException:
                _run(con, "ROLLBACK")
                raise
        return inserted

    def delete(self, table: str, key: dict[str, object]) -> int:
        if not self.path.exists():
            return 0
        with self._connect(read_only=False) as con:
            _run(con, "BEGIN TRANSACTION")
            try:
                deleted = _delete(con, table, key)
                _run(con, "COMMIT")
            except BaseException:
                _run(con, "ROLLBACK")
                raise
        return deleted

    # ----------------------------------------------------------------------------- listing

    def tables(self) -> list[str]:
        if not self.path.exists():
            return []
        with self._connect(read_only=True) as con:
            return sorted(_main_tables(con))

    def row_counts(self) -> dict[str, int]:
        if not self.path.exists():
            return {}
        with self._connect(read_only=True) as con:
            return {
                name: int(_run(con, f"SELECT count(*) FROM {_q(name)}")[0][0])
                for name in sorted(_main_tables(con))
            }


# --------------------------------------------------------------------------------- helpers


def _run(con: duckdb.DuckDBPyConnection, sql: str, params: Sequence[object] | None = None) -> list[tuple]:
    """Execute one statement and fetch its whole result (DuckDB >= 2 refuses other work on a
    connection while a result is unfinished)."""
    return con.execute(sql, params if params is not None else []).fetchall()


@contextmanager
def _memory_connection() -> Iterator[duckdb.DuckDBPyConnection]:
    con = duckdb.connect(":memory:")
    try:
        _run(con, "SET TimeZone = 'UTC'")
        yield con
    finally:
        con.close()


def _create_empty(con: duckdb.DuckDBPyConnection, tables: Mapping[str, Mapping[str, str]]) -> None:
    """Empty temporary tables, ``{table: {column: DuckDB type}}`` (columns in order), in one call."""
    statements = [
        f"CREATE TEMP TABLE {_q(name)} ({', '.join(f'{_q(c)} {t}' for c, t in columns.items())})"
        for name, columns in tables.items()
    ]
    if statements:
        con.execute("; ".join(statements))


def _in_memory(con: duckdb.DuckDBPyConnection) -> bool:
    """Whether the connection's database is in memory (so not protected by ``read_only``)."""
    found = _run(con, "SELECT path FROM duckdb_databases() WHERE database_name = current_database()")
    return not found or found[0][0] is None


def _refuse_writes(con: duckdb.DuckDBPyConnection, sql: str) -> None:
    """Refuse ``sql`` unless every statement only reads (for queries on in-memory connections,
    which ``read_only`` cannot protect).

    Raises:
        duckdb.InvalidInputException: naming the statement type, and saying the store is read-only.
    """
    for statement in con.extract_statements(sql):
        if statement.type not in _QUERY_STATEMENTS:
            name = str(statement.type).rsplit(".", 1)[-1]
            raise duckdb.InvalidInputException(
                f'Cannot execute statement of type "{name}": queries on the table store are '
                "read-only (SELECT, EXPLAIN, PRAGMA, CALL); write with replace_partition"
            )


def _main_tables(con: duckdb.DuckDBPyConnection) -> list[str]:
    rows = _run(
        con,
        "SELECT table_name FROM duckdb_tables() WHERE database_name = current_database() "
        "AND schema_name = 'main' AND NOT temporary",
    )
    return [r[0] for r in rows]


def _table_columns(
    con: duckdb.DuckDBPyConnection, table: str, *, schema: str = "main"
) -> dict[str, str] | None:
    """``{column: type}`` in column order, or ``None`` when the table does not exist.

    ``schema="main"``: the persistent table only; ``"any"``: else the empty temporary stand-in.
    """
    rows = _run(
        con,
        "SELECT column_name, data_type, database_name = 'temp' AS temporary FROM duckdb_columns() "
        "WHERE table_name = ? AND ((database_name = current_database() AND schema_name = 'main') "
        "OR database_name = 'temp') ORDER BY temporary, column_index",
        [table],
    )
    rows = [r for r in rows if r[2] == rows[0][2]] if rows else []
    if not rows or (rows[0][2] and schema == "main"):
        return None
    return {name: dtype for name, dtype, _temporary in rows}


def _check_columns(rows: pd.DataFrame) -> None:
    seen: set[str] = set()
    for column in rows.columns:
        check_identifier(column, "rows column")
        if column.lower() == _PART:
            raise ValueError(f"rows column {column!r} is reserved (the store stages rows with it)")
        if column.lower() in seen:
            raise ValueError(f"rows column {column!r} appears twice (names are case-insensitive)")
        seen.add(column.lower())


def _check_key(
    key: Mapping[str, object] | None, *, argument: str = "key", allow_empty: bool = False
) -> dict[str, object]:
    if key is None and allow_empty:
        return {}
    if not isinstance(key, Mapping):
        raise ValueError(f"{argument} must be a dict of column -> value (got {type(key).__name__})")
    if not key and not allow_empty:
        raise ValueError(f"{argument} must name at least one column (an empty key would match every row)")
    checked: dict[str, object] = {}
    for column, value in key.items():
        check_identifier(column, f"{argument} column")
        try:
            checked[column] = as_sql_value(value)
        except ValueError as err:
            raise ValueError(f"{argument}[{column!r}]: {err}") from None
    return checked


def _lookup(columns: Mapping[str, str], name: str) -> str | None:
    """The stored column matching ``name`` (DuckDB names are case-insensitive)."""
    for column in columns:
        if column.lower() == name.lower():
            return column
    return None


def _key_clause(
    table: str, key: Mapping[str, object], columns: Mapping[str, str], *, argument: str = "key"
) -> tuple[str, list[object]]:
    """``"a" IS NOT DISTINCT FROM CAST(? AS T) AND ...`` and its parameters."""
    parts: list[str] = []
    params: list[object] = []
    for name, value in key.items():
        column = _lookup(columns, name)
        if column is None:
            raise ValueError(f"table {table!r} has no column {name!r} (named in {argument})")
        parts.append(f"{_q(column)} IS NOT DISTINCT FROM CAST(? AS {columns[column]})")
        params.append(value)
    return " AND ".join(parts), params


def _inferred_types(con: duckdb.DuckDBPyConnection) -> dict[str, str]:
    """DuckDB's types for the registered rows (an all-NULL column becomes TEXT)."""
    described = _run(con, f"DESCRIBE SELECT * FROM {_ROWS_VIEW}")
    return {name: ("VARCHAR" if dtype.strip('"') == "NULL" else dtype) for name, dtype, *_ in described}


def _replace(con: duckdb.DuckDBPyConnection, table: str, rows: pd.DataFrame, key: dict[str, object]) -> int:
    """The body of :meth:`TableStore.replace_partition`, inside an open transaction."""
    return _replace_parts(con, table, [(rows, key)])[0]


def _replace_parts(
    con: duckdb.DuckDBPyConnection, table: str, parts: list[tuple[pd.DataFrame, dict[str, object]]]
) -> list[int]:
    """Replace several partitions of one table at once, inside an open transaction: the rows of
    every part staged together (column :data:`_PART` says whose), checked against their own part's
    key, the partitions deleted and the rows inserted in one statement each (a batch of captures
    writes its rows with a handful of statements, not a handful per capture: each costs ~1–3 ms).
    The parts' keys must name the same columns and differ from each other; a part without rows
    only deletes its partition (at least one part has rows, and the columns of those are each of
    one kind in all of them: :func:`_groups`). Returns the rows inserted per part."""
    staged = [i for i, (r, _) in enumerate(parts) if len(r)]
    if not staged:
        raise ValueError(f"table {table!r}: no rows to stage (delete the partitions instead)")
    frames = [parts[i][0] for i in staged]
    rows = frames[0] if len(frames) == 1 else pd.concat(frames, ignore_index=True)
    con.register(_ROWS_VIEW, rows.assign(**{_PART: np.repeat(staged, [len(f) for f in frames])}))
    try:
        inferred = _inferred_types(con)
        registered = TABLES.get(table, {})
        columns = _table_columns(con, table)
        if columns is None:
            columns = dict(registered)
            for name in rows.columns:
                if _lookup(columns, name) is None:
                    columns[name] = inferred[name]
            ddl = ", ".join(f"{_q(c)} {t}" for c, t in columns.items())
            _run(con, f"CREATE TABLE {_q(table)} ({ddl})")
        else:
            wanted = {**registered, **{n: inferred[n] for n in rows.columns if n not in registered}}
            for name, dtype in wanted.items():
                if _lookup(columns, name) is None:
                    _run(con, f"ALTER TABLE {_q(table)} ADD COLUMN {_q(name)} {dtype}")
                    columns[name] = dtype
        targets = {name: _lookup(columns, name) for name in rows.columns}
        for name, column in targets.items():
            problem = column_problem(columns[column], rows[name])
            if problem:
                raise ValueError(f"table {table!r}: column {name!r} {problem}")
        select = ", ".join(f"CAST({_q(n)} AS {columns[c]}) AS {_q(c)}" for n, c in targets.items())
        _run(con, f"CREATE TEMP TABLE {_STAGE} AS SELECT {select}, {_q(_PART)} FROM {_ROWS_VIEW}")
        keys = [_key_clause(table, key, columns) for _, key in parts]
        # every row carries its own part's key: one query for all parts, the detail on a mismatch
        own = " OR ".join(f"({_q(_PART)} = {i} AND {keys[i][0]})" for i in staged)
        if _run(
            con, f"SELECT count(*) FROM {_STAGE} WHERE NOT ({own})", [v for i in staged for v in keys[i][1]]
        )[0][0]:
            _raise_key_mismatch(con, table, [(i, parts[i]) for i in staged], columns)
        _run(
            con,
            f"DELETE FROM {_q(table)} WHERE {' OR '.join(f'({clause})' for clause, _ in keys)}",
            [v for _, values in keys for v in values],
        )
        inserted = _insert(con, table, list(targets.values()))
        _run(con, f"DROP TABLE {_STAGE}")
        if inserted != len(rows):  # pragma: no cover - INSERT ... SELECT inserts every staged row
            raise RuntimeError(f"table {table!r}: {inserted} of {len(rows)} staged rows inserted")
        return [len(r) for r, _ in parts]
    finally:
        con.unregister(_ROWS_VIEW)


def _raise_key_mismatch(
    con: duckdb.DuckDBPyConnection,
    table: str,
    staged: list[tuple[int, tuple[pd.DataFrame, dict[str, object]]]],
    columns: Mapping[str, str],
) -> None:
    """Raise the error naming the first part and key column whose staged rows do not carry the key."""
    for i, (rows, key) in staged:
        for name, value in key.items():
            clause, values = _key_clause(table, {name: value}, columns)
            sample = f"any_value(CAST({_q(_lookup(columns, name))} AS VARCHAR))"
            bad = _run(
                con,
                f"SELECT count(*), {sample} FROM {_STAGE} WHERE {_q(_PART)} = {i} AND NOT ({clause})",
                values,
            )[0]
            if bad[0]:
                raise ValueError(
                    f"table {table!r}: {bad[0]} of {len(rows)} rows do not match key column {name!r} = "
                    f"{value!r} (e.g. {bad[1]!r}); every row of a partition must carry its key"
                )
    raise AssertionError("a staged row matches no key, yet every key column matches")  # pragma: no cover


def _groups(parts: list[tuple[str, pd.DataFrame, dict[str, object]]]) -> list[tuple[str, list[int]]]:
    """The parts of :meth:`_DuckDBFile.replace_many` as steps, ``(table, part indices)``: all the
    parts of a table in one step (:func:`_replace_parts`) when their keys name the same columns,
    no key repeats, and those with rows (one at least) have the same columns, each of one dtype in
    all of them (:func:`_stage_class`: text of any string dtype is one; a column wholly missing in
    a part fits any), so that staging them together types them as each alone; otherwise that
    table's parts one by one, in order. Tables are independent, so only the order within a table
    matters (and it is kept)."""
    by_table: dict[str, list[int]] = {}
    for i, (table, _rows, _key) in enumerate(parts):
        by_table.setdefault(table, []).append(i)
    steps: list[tuple[str, list[int]]] = []
    for table, indices in by_table.items():
        keys = [parts[i][2] for i in indices]
        idents = {tuple(sorted((c.lower(), repr(v)) for c, v in key.items())) for key in keys}
        filled = [parts[i][1] for i in indices if len(parts[i][1])]
        together = (
            len(indices) > 1
            and len(filled) > 0
            and len({tuple(sorted(c.lower() for c in key)) for key in keys}) == 1
            and len(idents) == len(indices)
            and len({tuple(f.columns) for f in filled}) == 1
            and all(len({_stage_class(f[c]) for f in filled} - {"missing"}) <= 1 for c in filled[0].columns)
        )
        steps += [(table, indices)] if together else [(table, [i]) for i in indices]
    return steps


def _stage_class(values: pd.Series) -> str:
    """What a column of one part is, for :func:`_groups`: ``"missing"`` (every value), ``"text"``
    (object or string dtype), else its dtype (a numpy dtype's code, a pandas extension dtype's
    name, e.g. ``Float64``: nullable columns)."""
    if values.isna().all():
        return "missing"
    if values.dtype == object or pd.api.types.is_string_dtype(values.dtype):
        return "text"
    return getattr(values.dtype, "str", None) or str(values.dtype)


def _check_part(table: str, rows: pd.DataFrame, key: Mapping[str, object]) -> dict[str, object]:
    """The checks of :meth:`TableStore.replace_partition` (empty ``rows``: only name and key); the key."""
    check_identifier(table, "table")
    if not isinstance(rows, pd.DataFrame):
        raise ValueError(f"rows must be a pandas DataFrame (got {type(rows).__name__})")
    checked = _check_key(key)
    if len(rows):
        _check_columns(rows)
        for column in checked:
            if column not in rows.columns:
                raise ValueError(f"table {table!r}: rows lack the key column {column!r}")
        if table in TABLES:
            validate_rows(table, rows)
    return checked


def _delete(con: duckdb.DuckDBPyConnection, table: str, key: dict[str, object]) -> int:
    """Delete one partition's rows inside an open transaction (0 when the table does not exist)."""
    columns = _table_columns(con, table)
    if columns is None:
        return 0
    where, params = _key_clause(table, key, columns)
    return int(_run(con, f"DELETE FROM {_q(table)} WHERE {where}", params)[0][0])


def _insert(con: duckdb.DuckDBPyConnection, table: str, columns: list[str]) -> int:
    """Insert the staged rows (a separate function so that tests can make it fail after DELETE)."""
    names = ", ".join(_q(c) for c in columns)
    result = _run(con, f"INSERT INTO {_q(table)} ({names}) SELECT {names} FROM {_STAGE}")[0]
    return int(result[0])
