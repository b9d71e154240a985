"""The tables a season report reads, gathered into one :class:`ReportData` (pure; no Dagster).

Every frame is normalised once here so that the figures and tables need not care where the rows
came from (a DuckDB file, Parquet files or a test): day columns hold :class:`datetime.date`,
``tag_id`` is an integer, diameters and growths are floats (NaN for NULL), booleans are plain
``bool`` with NULL as ``pd.NA`` kept only where it means something (``predicted_abscise``).

A table that is not in the store at all and one that is there without rows both read as an empty
frame with the registered columns; :attr:`ReportData.present` says which were there with rows,
which is what the page's "data sources" line lists.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from smallcrop_pipelines.storage.schema import TABLES

#: The tables a report reads, in the order the page lists them.
REPORT_TABLES: tuple[str, ...] = (
    "fruitlet_sizes",
    "fruitlet_tracks",
    "caliper_measurements",
    "fruitlet_growth",
    "growth_summary",
)

_DAY_COLUMNS = ("day", "start_day", "end_day")
_FLOAT_COLUMNS = (
    *("diameter_mm", "start_mm", "end_mm", "growth_mm", "mfg_mm", "abscise_percent", "score"),
    *("abscise_percent_corrected", "growth_noise_mm", "abscise_percent_low", "abscise_percent_high"),
)
_INT_COLUMNS = ("tag_id", "detection_id", "n_fruitlets", "n_missing", "n_outliers")


@dataclass
class ReportData:
    """The report's input tables (each a :class:`pandas.DataFrame`, possibly empty).

    Build it with :func:`report_data` (from frames) or :func:`read_report_data` (from a
    :class:`~smallcrop_pipelines.storage.tables.TableStore`).
    """

    fruitlet_sizes: pd.DataFrame
    fruitlet_tracks: pd.DataFrame
    caliper_measurements: pd.DataFrame
    fruitlet_growth: pd.DataFrame
    growth_summary: pd.DataFrame
    present: tuple[str, ...] = field(default=())
    """The tables of :data:`REPORT_TABLES` that hold at least one row."""

    def table(self, name: str) -> pd.DataFrame:
        return getattr(self, name)

    @property
    def vision_sizes(self) -> pd.DataFrame:
        """In-cluster fruitlets of ``fruitlet_sizes`` with a diameter (``day, capture, tag_id,
        detection_id, diameter_mm``)."""
        sizes = self.fruitlet_sizes
        if sizes.empty:
            return sizes.iloc[0:0]
        keep = sizes["in_cluster"].fillna(False).astype(bool) & sizes["diameter_mm"].notna()
        return sizes.loc[keep]

    @property
    def caliper_sizes(self) -> pd.DataFrame:
        """Caliper readings with a diameter (``track_id, tag_id, fruit, day, diameter_mm``)."""
        calipers = self.caliper_measurements
        if calipers.empty:
            return calipers
        return calipers.loc[calipers["diameter_mm"].notna()]

    @property
    def days(self) -> list[dt.date]:
        """Every day with a vision size or a caliper reading, sorted."""
        days: set[dt.date] = set()
        for frame in (self.vision_sizes, self.caliper_sizes):
            if len(frame):
                days.update(frame["day"].tolist())
        return sorted(days)


def _as_dates(values: pd.Series) -> pd.Series:
    if values.empty:
        return values.astype(object)
    converted = pd.to_datetime(values, errors="coerce")
    return pd.Series([None if pd.isna(v) else v.date() for v in converted], index=values.index, dtype=object)


def normalise(name: str, frame: pd.DataFrame | None) -> pd.DataFrame:
    """A copy of ``frame`` (or an empty frame) with the registered columns of table ``name``
    and the types this package expects (see the module docstring)."""
    columns = list(TABLES[name])
    if frame is None or len(frame) == 0:
        extra = [c for c in (frame.columns if frame is not None else []) if c not in columns]
        return pd.DataFrame({c: pd.Series(dtype=object) for c in [*columns, *extra]})
    frame = frame.copy()
    for column in columns:
        if column not in frame.columns:
            frame[column] = None
    for column in frame.columns:
        if column in _DAY_COLUMNS:
            frame[column] = _as_dates(frame[column])
        elif column in _FLOAT_COLUMNS:
            frame[column] = pd.to_numeric(frame[column], errors="coerce").astype(float)
        elif column in _INT_COLUMNS:
            frame[column] = pd.to_numeric(frame[column], errors="coerce").astype("Int64")
        elif column in ("predicted_abscise", "outlier", "in_cluster"):
            frame[column] = frame[column].astype("boolean")
        elif column in ("source", "track_id", "capture", "fruit"):
            frame[column] = frame[column].astype(object).where(frame[column].notna(), None)
    return frame.reset_index(drop=True)


def report_data(**frames: pd.DataFrame | None) -> ReportData:
    """A :class:`ReportData` from frames keyed by table name (missing names read as empty).

    Raises:
        ValueError: a key that is not one of :data:`REPORT_TABLES`.
    """
    unknown = sorted(set(frames) - set(REPORT_TABLES))
    if unknown:
        raise ValueError(f"report_data: unknown table(s) {unknown} (expected some of {list(REPORT_TABLES)})")
    normalised = {name: normalise(name, frames.get(name)) for name in REPORT_TABLES}
    present = tuple(name for name in REPORT_TABLES if len(normalised[name]))
    return ReportData(**normalised, present=present)


def read_report_data(store) -> ReportData:
    """Read the report's tables from a :class:`~smallcrop_pipelines.storage.tables.TableStore`
    (or anything with its ``tables()`` and ``read(name)``); tables not stored read as empty."""
    stored = set(store.tables())
    return report_data(**{name: store.read(name) if name in stored else None for name in REPORT_TABLES})


def kept_growths(growth: pd.DataFrame) -> pd.DataFrame:
    """Rows of ``fruitlet_growth`` the model kept: a growth that is not an outlier.

    Uses the ``outlier`` column where the table has it; else a growth whose ``predicted_abscise``
    is not NULL (the model sets it NULL for outliers).
    """
    if growth.empty:
        return growth
    has_growth = growth["growth_mm"].notna()
    if "outlier" in growth.columns and growth["outlier"].notna().any():
        keep = has_growth & ~growth["outlier"].fillna(False).astype(bool)
    else:
        keep = has_growth & growth["predicted_abscise"].notna()
    return growth.loc[keep]


def day_text(day: dt.date | None) -> str:
    """``YYYY-MM-DD`` (``"—"`` for a missing day)."""
    return "—" if day is None or (isinstance(day, float) and np.isnan(day)) else day.isoformat()
