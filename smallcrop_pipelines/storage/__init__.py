"""Storage: where results live under the output root (CONTRACTS.md §6). Pure code, no Dagster.

- :mod:`~smallcrop_pipelines.storage.arrays`: :class:`ArrayStore`, Zarr v3 groups per
  (asset, partition), written atomically (``OUT/smallcrop.zarr``).
- :mod:`~smallcrop_pipelines.storage.tables`: :class:`TableStore`, the result tables in DuckDB,
  a partition's rows replaced in one transaction (``OUT/smallcrop.duckdb``).
- :mod:`~smallcrop_pipelines.storage.schema`: :data:`TABLES`, the registry of those tables and
  their column types, and :func:`validate_rows`.

The submodules are imported explicitly (``from smallcrop_pipelines.storage.arrays import
ArrayStore``) so that importing this package stays cheap.
"""
