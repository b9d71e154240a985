"""Dagster resources for the two stores under an output root (CONTRACTS.md §6).

- :class:`ArrayStoreResource` -> :class:`~smallcrop_pipelines.storage.arrays.ArrayStore`
  (``OUT/smallcrop.zarr``, Zarr v3; a local folder or any fsspec URL).
- :class:`TableStoreResource` -> :class:`~smallcrop_pipelines.storage.tables.TableStore`
  (``OUT/smallcrop.duckdb``, one DuckDB file, for a local ``OUT``; ``OUT/smallcrop.tables``, one
  Parquet file per table partition, for an ``OUT`` on an object store — same interface).

The resources hold configuration only and open nothing at start-up: every call opens what it
needs and closes it again, so they are safe under the multiprocess executor. Assets that write
tables should run in the concurrency pool ``duckdb_writer`` (DuckDB allows one writing process);
that pool is declared where the assets are, not here. The Parquet backend (an ``OUT`` on an
object store) needs no pool — different partitions are different files — so there the pool only
limits how many writers run at once; it can be given a large limit.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import dagster as dg
import numpy as np
import pandas as pd
from pydantic import Field
from upath import UPath

from smallcrop_pipelines.storage.arrays import ArrayStore
from smallcrop_pipelines.storage.tables import TableStore

ARRAYS_NAME = "smallcrop.zarr"
TABLES_NAME = "smallcrop.duckdb"
"""The tables of a local ``OUT`` (CONTRACTS.md §6): one DuckDB file."""
TABLES_URL_NAME = "smallcrop.tables"
"""The tables of an ``OUT`` given as a URL (s3://, gs://, memory://...): a folder of Parquet files,
one per table partition, that DuckDB queries (DuckDB cannot write its file on an object store)."""
DUCKDB_WRITER_POOL = "duckdb_writer"
"""Name of the Dagster concurrency pool that serialises DuckDB writers."""


class ArrayStoreResource(dg.ConfigurableResource):
    """Arrays of every asset partition, one Zarr v3 group each, written atomically.

    Delegates to :class:`~smallcrop_pipelines.storage.arrays.ArrayStore`; see there for shapes,
    dtypes and the atomicity guarantees.
    """

    url: str = Field(
        description="Store root: local folder, file:// URL, or fsspec URL (s3://, memory://...)."
    )

    @property
    def store(self) -> ArrayStore:
        """A fresh :class:`ArrayStore` on :attr:`url` (cheap: nothing is opened)."""
        return ArrayStore(self.url)

    def write(
        self,
        asset: str,
        partition: str,
        arrays: dict[str, np.ndarray],
        attrs: dict[str, Any] | None = None,
    ) -> str:
        """Write (replace) one partition's arrays; returns the group's location."""
        return self.store.write(asset, partition, arrays, attrs)

    def read(self, asset: str, partition: str) -> dict[str, np.ndarray]:
        """All arrays of one partition."""
        return self.store.read(asset, partition)

    def read_array(self, asset: str, partition: str, name: str) -> np.ndarray:
        """One array of one partition."""
        return self.store.read_array(asset, partition, name)

    def read_window(
        self, asset: str, partition: str, name: str, window: tuple[tuple[int, int], ...]
    ) -> np.ndarray:
        """Part of one array (``((start, stop), ...)`` over its leading axes); only its chunks are read."""
        return self.store.read_window(asset, partition, name, window)

    def attrs(self, asset: str, partition: str) -> dict[str, Any]:
        """The attributes one partition was written with."""
        return self.store.attrs(asset, partition)

    def exists(self, asset: str, partition: str) -> bool:
        """Whether a whole version of the partition is there."""
        return self.store.exists(asset, partition)

    def partitions(self, asset: str) -> list[str]:
        """Partition keys of ``asset`` with a whole version, sorted."""
        return self.store.partitions(asset)

    def delete(self, asset: str, partition: str) -> None:
        """Delete one partition (no error if absent)."""
        self.store.delete(asset, partition)


class TableStoreResource(dg.ConfigurableResource):
    """The result tables: one local DuckDB file, or Parquet files per partition on an object store.

    Delegates to :class:`~smallcrop_pipelines.storage.tables.TableStore`, which picks the backend
    from :attr:`path` (a local path: DuckDB file; any other fsspec URL: Parquet). Run writing
    assets in the concurrency pool ``duckdb_writer`` (needed for the DuckDB file only).
    """

    path: str = Field(
        description=(
            "Local DuckDB file (OUT/smallcrop.duckdb), or an fsspec URL of a Parquet table store "
            "(s3://bucket/OUT/smallcrop.tables, memory://name/smallcrop.tables)."
        )
    )
    lock_timeout_s: float = Field(
        default=10.0, description="DuckDB file only: seconds to retry while another process holds the file."
    )

    @property
    def store(self) -> TableStore:
        """A fresh :class:`TableStore` on :attr:`path` (cheap: nothing is opened)."""
        return TableStore(self.path, lock_timeout_s=self.lock_timeout_s)

    def replace_partition(self, table: str, rows: pd.DataFrame, key: dict[str, object]) -> int:
        """Replace one partition's rows in one transaction; returns the rows inserted."""
        return self.store.replace_partition(table, rows, key)

    def replace_partitions(self, parts: list[tuple[str, pd.DataFrame, dict[str, object]]]) -> list[int]:
        """Replace several ``(table, rows, key)`` partitions (DuckDB: in one transaction)."""
        return self.store.replace_partitions(parts)

    def delete_partition(self, table: str, key: dict[str, object]) -> int:
        """Delete one partition's rows; returns the rows deleted."""
        return self.store.delete_partition(table, key)

    def read(self, table: str, where: dict[str, object] | None = None) -> pd.DataFrame:
        """Rows of a table (read-only)."""
        return self.store.read(table, where)

    def query(self, sql: str, params: list[object] | dict[str, object] | None = None) -> pd.DataFrame:
        """One read-only SQL query."""
        return self.store.query(sql, params)

    def tables(self) -> list[str]:
        """Tables in the store."""
        return self.store.tables()

    def columns(self, table: str) -> dict[str, str]:
        """``{column: DuckDB type}`` of a table as stored (see :meth:`TableStore.columns`)."""
        return self.store.columns(table)


def stores_for_out(out: str | os.PathLike[str]) -> dict[str, dg.ConfigurableResource]:
    """The two store resources of an output root, keyed as the assets expect them.

    Args:
        out: the output root ``OUT``: a local folder (a path or ``file://``), or an fsspec URL
            (``s3://bucket/out``, ``memory://out``).

    Returns:
        For a local ``OUT`` (absolute paths): ``{"arrays": ArrayStoreResource(url=OUT/smallcrop.zarr),
        "tables": TableStoreResource(path=OUT/smallcrop.duckdb)}`` — the files of CONTRACTS.md §6.
        For a URL: ``OUT/smallcrop.zarr`` and ``OUT/smallcrop.tables``, the Parquet table store
        (DuckDB cannot write a database file on an object store; see
        :mod:`~smallcrop_pipelines.storage.parquet_tables`).
    """
    text = os.fspath(out)
    if not text:
        raise ValueError("out must be a non-empty path or URL")
    root = UPath(text)
    if root.protocol in ("", "file", "local"):
        local = Path(root.path).absolute()
        arrays_url, tables_path = str(local / ARRAYS_NAME), str(local / TABLES_NAME)
    else:
        arrays_url = str(root / ARRAYS_NAME)
        tables_path = str(root / TABLES_URL_NAME)
    return {
        "arrays": ArrayStoreResource(url=arrays_url),
        "tables": TableStoreResource(path=tables_path),
    }
