"""The registry of result tables: contract tables (CONTRACTS.md §6) and project tables.

One place for every table the pipelines write: :data:`TABLES` maps a table name to its
required columns and their DuckDB types, in contract order. More columns are allowed in a
table (they are added, nullable, when a writer first brings them); these may only grow.

:func:`validate_rows` checks a :class:`pandas.DataFrame` against a registered table before it
is written. Pure pandas; no DuckDB or Dagster import.

Type conventions (DuckDB): ``TEXT`` (= ``VARCHAR``), ``INTEGER``, ``DOUBLE``, ``BOOLEAN``,
``DATE`` (a calendar day, no time), ``TIMESTAMP`` (UTC wall time, no zone). ``T_world_camera``
in ``nbv_views`` is the 4×4 pose as JSON text (row-major list of lists, metres).
"""

from __future__ import annotations

import datetime as dt
import math
import re
from collections.abc import Mapping

import numpy as np
import pandas as pd

TABLES: dict[str, dict[str, str]] = {
    # --- contract tables (CONTRACTS.md §6) ---
    "fruitlet_sizes": {
        "day": "DATE",
        "capture": "TEXT",
        "tag_id": "INTEGER",
        "detection_id": "INTEGER",
        "in_cluster": "BOOLEAN",
        "score": "DOUBLE",
        "u_px": "DOUBLE",
        "v_px": "DOUBLE",
        "major_px": "DOUBLE",
        "minor_px": "DOUBLE",
        "disparity_px": "DOUBLE",
        "diameter_mm": "DOUBLE",
    },
    "fruitlet_tracks": {
        "day": "DATE",
        "capture": "TEXT",
        "detection_id": "INTEGER",
        "tag_id": "INTEGER",
        "track_id": "TEXT",
    },
    "fruitlet_growth": {
        "source": "TEXT",
        "track_id": "TEXT",
        "tag_id": "INTEGER",
        "start_day": "DATE",
        "end_day": "DATE",
        "start_mm": "DOUBLE",
        "end_mm": "DOUBLE",
        "growth_mm": "DOUBLE",
        "predicted_abscise": "BOOLEAN",
    },
    "growth_summary": {
        "source": "TEXT",
        "start_day": "DATE",
        "end_day": "DATE",
        "n_fruitlets": "INTEGER",
        "n_missing": "INTEGER",
        "n_outliers": "INTEGER",
        "mfg_mm": "DOUBLE",
        "abscise_percent": "DOUBLE",
    },
    "panicle_counts": {
        "panicle": "TEXT",
        "n_frames": "INTEGER",
        "seed_count": "INTEGER",
        "seed_count_2d": "DOUBLE",
        "ab_mse": "DOUBLE",
        "ab_ssim": "DOUBLE",
    },
    "seed_sites": {
        "panicle": "TEXT",
        "x": "DOUBLE",
        "y": "DOUBLE",
        "z": "DOUBLE",
    },
    "seed_scan_counts": {
        "image": "TEXT",
        "seed_count": "INTEGER",
    },
    "nbv_views": {
        "run": "TEXT",
        "planner": "TEXT",
        "step": "INTEGER",
        "T_world_camera": "TEXT",
        "info_gain": "DOUBLE",
        "utility": "DOUBLE",
        "plan_s": "DOUBLE",
        "move_s": "DOUBLE",
    },
    "nbv_fruitlet_sizes": {
        "run": "TEXT",
        "planner": "TEXT",
        "fruitlet": "INTEGER",
        "x": "DOUBLE",
        "y": "DOUBLE",
        "z": "DOUBLE",
        "diameter_mm": "DOUBLE",
        "n_views": "INTEGER",
        "occlusion_ratio": "DOUBLE",
    },
    # --- project tables (internal; not part of the contract) ---
    "captures": {
        "capture_key": "TEXT",
        "section": "TEXT",
        "relpath": "TEXT",
        "day": "DATE",
        "group_name": "TEXT",
        "fingerprint": "TEXT",
        "registered_at": "TIMESTAMP",
        "status": "TEXT",
        "error": "TEXT",
    },
    "stereo_frames": {
        "capture_key": "TEXT",
        "width": "INTEGER",
        "height": "INTEGER",
        "backend": "TEXT",
        "min_disparity_px": "DOUBLE",
        "max_disparity_px": "DOUBLE",
        "valid_fraction": "DOUBLE",
        "median_depth_m": "DOUBLE",
        "disparity_s": "DOUBLE",
    },
    "fruitlet_captures": {
        "capture_key": "TEXT",
        "day": "DATE",
        "capture": "TEXT",
        "relpath": "TEXT",
        "tag_id": "INTEGER",
        "status": "TEXT",
        "error": "TEXT",
        "n_detections": "INTEGER",
        "n_in_cluster": "INTEGER",
        "n_sized": "INTEGER",
    },
    "caliper_measurements": {
        "source": "TEXT",
        "track_id": "TEXT",
        "tag_id": "INTEGER",
        "fruit": "TEXT",
        "day": "DATE",
        "diameter_mm": "DOUBLE",
    },
}

CONTRACT_TABLES: tuple[str, ...] = (
    "fruitlet_sizes",
    "fruitlet_tracks",
    "fruitlet_growth",
    "growth_summary",
    "panicle_counts",
    "seed_sites",
    "seed_scan_counts",
    "nbv_views",
    "nbv_fruitlet_sizes",
)
"""The tables of CONTRACTS.md §6 (the rest of :data:`TABLES` is internal)."""

_IDENTIFIER = re.compile(r"[A-Za-z_][A-Za-z0-9_]*\Z")

# DuckDB type name -> family used for checking values. Aliases as DuckDB spells them.
_FAMILY: dict[str, str] = {
    **dict.fromkeys(("TEXT", "VARCHAR", "STRING", "CHAR", "BPCHAR", "UUID", "JSON"), "text"),
    **dict.fromkeys(
        (
            "TINYINT",
            "SMALLINT",
            "INTEGER",
            "INT",
            "INT4",
            "BIGINT",
            "INT8",
            "HUGEINT",
            "UTINYINT",
            "USMALLINT",
            "UINTEGER",
            "UBIGINT",
        ),
        "integer",
    ),
    **dict.fromkeys(("DOUBLE", "FLOAT", "REAL", "FLOAT4", "FLOAT8", "DECIMAL", "NUMERIC"), "float"),
    **dict.fromkeys(("BOOLEAN", "BOOL"), "boolean"),
    "DATE": "date",
    **dict.fromkeys(("TIMESTAMP", "DATETIME", "TIMESTAMP WITH TIME ZONE", "TIMESTAMPTZ"), "timestamp"),
}

# pandas.api.types.infer_dtype(skipna=True) results accepted per family.
_ACCEPTED: dict[str, frozenset[str]] = {
    "text": frozenset({"string", "empty"}),
    "integer": frozenset({"integer", "empty"}),  # floats too, when every value is integral
    "float": frozenset({"integer", "floating", "mixed-integer-float", "decimal", "empty"}),
    "boolean": frozenset({"boolean", "empty"}),
    "date": frozenset({"date", "datetime", "datetime64", "empty"}),
    "timestamp": frozenset({"date", "datetime", "datetime64", "empty"}),
}


def check_identifier(value: object, argument: str) -> str:
    """Check a SQL table or column name (``[A-Za-z_][A-Za-z0-9_]*``) and return it.

    Raises:
        ValueError: naming ``argument`` and the value it got.
    """
    if not isinstance(value, str) or not _IDENTIFIER.match(value):
        raise ValueError(f"{argument} must match [A-Za-z_][A-Za-z0-9_]* (got {value!r})")
    return value


def type_family(duckdb_type: str) -> str | None:
    """The value family (``"text"``, ``"integer"``, ``"float"``, ``"boolean"``, ``"date"``,
    ``"timestamp"``) of a DuckDB type name, or ``None`` for types not checked here."""
    name = duckdb_type.strip().upper()
    if name.startswith(("DECIMAL(", "NUMERIC(")):
        return "float"
    if name.startswith("VARCHAR("):
        return "text"
    return _FAMILY.get(name)


def column_problem(duckdb_type: str, values: pd.Series) -> str | None:
    """Why ``values`` cannot be stored losslessly in a column of ``duckdb_type``; ``None`` if they can.

    A column whose values are all missing (None/NaN/NaT) fits any type. Integer columns accept
    floats only when every value is integral (pandas turns ints with gaps into floats).
    """
    family = type_family(duckdb_type)
    if family is None or values.isna().all():
        return None
    kind = pd.api.types.infer_dtype(values, skipna=True)
    if family == "integer" and kind in ("floating", "mixed-integer-float"):
        present = values.dropna().astype(float)
        if np.all(np.isfinite(present)) and np.all(present == np.round(present)):
            return None
        bad = next(v for v in present if not (math.isfinite(v) and v == round(v)))
        return f"must be {duckdb_type} (got non-integral value {bad!r})"
    if kind in _ACCEPTED[family]:
        return None
    sample = next(iter(values.dropna()), None)
    return f"must be {duckdb_type} (got {kind} values of dtype {values.dtype}, e.g. {sample!r})"


def validate_rows(table: str, rows: pd.DataFrame) -> None:
    """Check that ``rows`` has every required column of ``table`` with values of the right type.

    Args:
        table: a name in :data:`TABLES`.
        rows: one row per record; more columns than the registry names are allowed.

    Raises:
        ValueError: unknown table; ``rows`` not a DataFrame; a required column missing; or a
            column whose values do not fit its DuckDB type. The message names the table and
            the column, e.g. ``"table 'fruitlet_sizes': column 'tag_id' must be INTEGER (...)"``.
    """
    columns = schema_of(table)
    if not isinstance(rows, pd.DataFrame):
        raise ValueError(f"table {table!r}: rows must be a pandas DataFrame (got {type(rows).__name__})")
    missing = [c for c in columns if c not in rows.columns]
    if missing:
        raise ValueError(
            f"table {table!r}: missing required column {missing[0]!r}"
            + (f" (and {len(missing) - 1} more: {missing[1:]})" if len(missing) > 1 else "")
        )
    for name, duckdb_type in columns.items():
        problem = column_problem(duckdb_type, rows[name])
        if problem:
            raise ValueError(f"table {table!r}: column {name!r} {problem}")


def schema_of(table: str) -> dict[str, str]:
    """The required columns of a registered table, ``{column: DuckDB type}``.

    Raises:
        ValueError: ``table`` is not in :data:`TABLES` (the message lists the known ones).
    """
    try:
        return TABLES[table]
    except (KeyError, TypeError):
        raise ValueError(f"table must be one of {sorted(TABLES)} (got {table!r})") from None


def is_missing(value: object) -> bool:
    """Whether a key value means SQL NULL: ``None``, NaN, ``pd.NA`` or ``NaT``."""
    if value is None or value is pd.NA or value is pd.NaT:
        return True
    if isinstance(value, float | np.floating):
        return bool(np.isnan(value))
    if isinstance(value, np.datetime64):
        return bool(np.isnat(value))
    return False


def as_sql_value(value: object) -> object:
    """A key value as a DuckDB parameter: NULL for missing, Python scalars for numpy ones."""
    if is_missing(value):
        return None
    if isinstance(value, pd.Timestamp):
        return value.to_pydatetime()
    if isinstance(value, np.datetime64):
        return pd.Timestamp(value).to_pydatetime()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Mapping | list | tuple | set):
        raise ValueError(f"key values must be scalars (got {type(value).__name__})")
    if isinstance(value, dt.date | str | int | float | bool):
        return value
    raise ValueError(
        f"key values must be str, int, float, bool, date or datetime (got {type(value).__name__})"
    )
