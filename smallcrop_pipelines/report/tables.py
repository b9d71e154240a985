"""The season report's tables, computed from :class:`~smallcrop_pipelines.report.data.ReportData`.

Pure pandas/numpy. Every function returns an empty frame (with its columns) when its inputs are
empty, never raises on missing data.

* :func:`size_statistics` — per day and source: n, mean, median, std (thesis Table 5.1);
* :func:`cluster_day_means` — vision vs caliper mean diameter per cluster and day: the pairs of
  the measured-vs-reference fit. The caliper's ``fruit`` labels are the grower's own and do not
  name vision tracks, so fruit cannot be paired one to one; a cluster (AprilTag) and a day can;
* :func:`line_fit` — ordinary least squares ``y = slope·x + intercept`` and its R²;
* :func:`cluster_day_errors` — per day, MAE and MAPE of the vision cluster means against the
  caliper cluster means (thesis Table 5.2, on cluster means);
* :func:`abscise_table` — per day pair, vision and caliper abscise percent and MFG side by side
  (thesis Table 5.3), the values of ``growth_summary`` unchanged;
* :func:`cluster_table` — per source and cluster: days seen, fruitlets and mean size per day,
  and the fruitlets predicted to abscise over the season's widest day pair.
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

from smallcrop_pipelines.growth import SOURCES
from smallcrop_pipelines.report.data import ReportData, kept_growths


@dataclass(frozen=True)
class LineFit:
    """An ordinary-least-squares line ``y = slope·x + intercept`` over ``n`` points.

    ``r2`` is the coefficient of determination ``1 − SS_res/SS_tot`` (NaN when every ``y`` is
    equal, where it is undefined).
    """

    slope: float
    intercept: float
    r2: float
    n: int

    def equation(self, y: str = "vision", x: str = "caliper") -> str:
        sign = "−" if self.intercept < 0 else "+"
        return f"{y} = {self.slope:.3f} · {x} {sign} {abs(self.intercept):.3f} mm"

    def r2_text(self) -> str:
        return "undefined" if math.isnan(self.r2) else f"{self.r2:.3f}"


def line_fit(x, y) -> LineFit | None:
    """Fit ``y = slope·x + intercept`` by least squares.

    Returns:
        The fit, or ``None`` with fewer than 2 finite points or when every ``x`` is equal (no
        line is determined then).
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    finite = np.isfinite(x) & np.isfinite(y)
    x, y = x[finite], y[finite]
    if len(x) < 2:
        return None
    dx = x - x.mean()
    sxx = float(np.dot(dx, dx))
    if sxx <= 1e-12 * max(1.0, float(np.dot(x, x))):
        return None
    slope = float(np.dot(dx, y - y.mean()) / sxx)
    intercept = float(y.mean() - slope * x.mean())
    residual = y - (slope * x + intercept)
    ss_res = float(np.dot(residual, residual))
    ss_tot = float(np.dot(y - y.mean(), y - y.mean()))
    r2 = float("nan") if ss_tot <= 0 else 1.0 - ss_res / ss_tot
    return LineFit(slope=slope, intercept=intercept, r2=r2, n=int(len(x)))


SIZE_STAT_COLUMNS = ("day", "source", "n", "mean_mm", "median_mm", "std_mm")


def size_statistics(data: ReportData) -> pd.DataFrame:
    """Per day and source (vision: in-cluster ``fruitlet_sizes``; caliper: readings): ``n``,
    mean, median and sample standard deviation (NaN for a single value) of the diameters."""
    parts = []
    for source, frame in (("vision", data.vision_sizes), ("caliper", data.caliper_sizes)):
        if frame.empty:
            continue
        grouped = frame.groupby("day")["diameter_mm"]
        stats = grouped.agg(n="count", mean_mm="mean", median_mm="median", std_mm="std").reset_index()
        parts.append(stats.assign(source=source))
    if not parts:
        return pd.DataFrame({c: pd.Series(dtype=object) for c in SIZE_STAT_COLUMNS})
    out = pd.concat(parts, ignore_index=True)
    out["order"] = out["source"].map({s: i for i, s in enumerate(SOURCES)})
    out = out.sort_values(["day", "order"]).drop(columns="order").reset_index(drop=True)
    out["n"] = out["n"].astype(int)
    return out[list(SIZE_STAT_COLUMNS)]


CLUSTER_DAY_COLUMNS = ("tag_id", "day", "caliper_mm", "vision_mm", "n_caliper", "n_vision")


def cluster_day_means(data: ReportData) -> pd.DataFrame:
    """Mean diameter per (``tag_id``, ``day``) from both sources, for the clusters and days both
    measured: ``tag_id, day, caliper_mm, vision_mm, n_caliper, n_vision`` (sorted by day, tag)."""
    vision, caliper = data.vision_sizes, data.caliper_sizes
    if vision.empty or caliper.empty:
        return pd.DataFrame({c: pd.Series(dtype=object) for c in CLUSTER_DAY_COLUMNS})

    def means(frame: pd.DataFrame, name: str) -> pd.DataFrame:
        frame = frame.assign(tag_id=frame["tag_id"].astype(int))
        return (
            frame.groupby(["tag_id", "day"])["diameter_mm"]
            .agg(**{f"{name}_mm": "mean", f"n_{name}": "count"})
            .reset_index()
        )

    joined = means(caliper, "caliper").merge(means(vision, "vision"), on=["tag_id", "day"], how="inner")
    joined = joined.sort_values(["day", "tag_id"]).reset_index(drop=True)
    return joined[list(CLUSTER_DAY_COLUMNS)]


ERROR_COLUMNS = ("day", "clusters", "caliper_mean_mm", "vision_mean_mm", "mae_mm", "mape_percent")


def cluster_day_errors(pairs: pd.DataFrame) -> pd.DataFrame:
    """Per day of :func:`cluster_day_means`: the number of clusters, the mean of the caliper and
    of the vision cluster means, and the MAE (mm) and MAPE (%) of vision against caliper."""
    if pairs.empty:
        return pd.DataFrame({c: pd.Series(dtype=object) for c in ERROR_COLUMNS})
    rows = []
    for day, group in pairs.groupby("day", sort=True):
        error = (group["vision_mm"] - group["caliper_mm"]).abs()
        rows.append(
            {
                "day": day,
                "clusters": int(len(group)),
                "caliper_mean_mm": float(group["caliper_mm"].mean()),
                "vision_mean_mm": float(group["vision_mm"].mean()),
                "mae_mm": float(error.mean()),
                "mape_percent": float((100 * error / group["caliper_mm"]).mean()),
            }
        )
    return pd.DataFrame(rows, columns=list(ERROR_COLUMNS))


ABSCISE_COLUMNS = (
    "start_day",
    "end_day",
    "vision_percent",
    "caliper_percent",
    "difference_points",
    "vision_percent_low",
    "vision_percent_high",
    "caliper_percent_low",
    "caliper_percent_high",
    "vision_percent_corrected",
    "caliper_percent_corrected",
    "vision_mfg_mm",
    "caliper_mfg_mm",
    "vision_n",
    "caliper_n",
)


def abscise_table(summary: pd.DataFrame) -> pd.DataFrame:
    """One row per day pair of ``growth_summary``: each source's ``abscise_percent``, ``mfg_mm``
    and ``n_fruitlets`` side by side (NaN where a source has no row or NULL),
    ``difference_points`` = vision − caliper (percentage points), and each source's
    noise-corrected percent (``abscise_percent_corrected``) and the 90 % sampling interval of its
    ``abscise_percent`` (``abscise_percent_low`` .. ``abscise_percent_high``; NaN where it has none)."""
    if summary.empty:
        return pd.DataFrame({c: pd.Series(dtype=object) for c in ABSCISE_COLUMNS})
    pairs = sorted(set(zip(summary["start_day"], summary["end_day"], strict=True)))
    rows = []
    for start, end in pairs:
        row: dict[str, object] = {"start_day": start, "end_day": end}
        for source in SOURCES:
            match = summary[
                (summary["source"] == source) & (summary["start_day"] == start) & (summary["end_day"] == end)
            ]
            first = match.iloc[0] if len(match) else None
            row[f"{source}_percent"] = _float(first, "abscise_percent")
            row[f"{source}_percent_corrected"] = _float(first, "abscise_percent_corrected")
            row[f"{source}_percent_low"] = _float(first, "abscise_percent_low")
            row[f"{source}_percent_high"] = _float(first, "abscise_percent_high")
            row[f"{source}_mfg_mm"] = _float(first, "mfg_mm")
            row[f"{source}_n"] = (
                None if first is None or pd.isna(first["n_fruitlets"]) else int(first["n_fruitlets"])
            )
        row["difference_points"] = row["vision_percent"] - row["caliper_percent"]
        rows.append(row)
    table = pd.DataFrame(rows)
    for source in SOURCES:
        table[f"{source}_n"] = table[f"{source}_n"].astype("Int64")
    return table[list(ABSCISE_COLUMNS)]


def growth_noise_note(summary: pd.DataFrame) -> str:
    """One sentence on the growth noise behind each source's noise-corrected percentages: its
    value (``growth_noise_mm``) and where it came from (``growth_noise_from``), or that it has none."""
    origins = {"season": "the season's own tracks", "configured": "configured in the resource preset"}
    parts = []
    for source in SOURCES:
        rows = summary[summary["source"] == source]
        if not len(rows):
            continue
        noise = rows.get("growth_noise_mm", pd.Series(dtype=float)).dropna()
        origin = rows.get("growth_noise_from", pd.Series(dtype=object)).dropna()
        if not len(noise):
            parts.append(
                f"{source}: none (fewer than three capture days or too few tracks, and none configured)"
            )
        else:
            where = origins.get(str(origin.iloc[0]) if len(origin) else "", "origin not recorded")
            parts.append(f"{source} {float(noise.iloc[0]):.3f} mm ({where})")
    return "Growth noise (std of a growth) behind the noise-corrected percentages: " + "; ".join(parts) + "."


def _float(row: pd.Series | None, column: str) -> float:
    if row is None or column not in row.index or pd.isna(row[column]):
        return float("nan")
    return float(row[column])


def day_pairs(data: ReportData) -> list[tuple[dt.date, dt.date]]:
    """Every (start_day, end_day) of ``growth_summary`` or ``fruitlet_growth``, sorted."""
    pairs: set[tuple[dt.date, dt.date]] = set()
    for frame in (data.growth_summary, data.fruitlet_growth):
        if len(frame):
            pairs.update(zip(frame["start_day"], frame["end_day"], strict=True))
    return sorted(p for p in pairs if p[0] is not None and p[1] is not None)


def widest_pair(growth: pd.DataFrame) -> tuple[dt.date, dt.date] | None:
    """The day pair from the earliest start day to the latest end day of ``growth`` that has
    rows (the season's span); ``None`` without rows."""
    if growth.empty:
        return None
    pairs = set(zip(growth["start_day"], growth["end_day"], strict=True))
    return min(pairs, key=lambda p: (p[0], -p[1].toordinal()))


def _per_day_counts(data: ReportData) -> dict[str, pd.DataFrame]:
    """``{source: tag_id, day, n, mean_mm}``: fruitlets and their mean diameter per cluster and day.

    Vision: the distinct tracks of the day's in-cluster detections where ``fruitlet_tracks``
    has them, else the most in-cluster detections in one capture of the cluster that day (a
    cluster photographed twice is not counted twice). Caliper: the distinct fruit measured.
    """
    result: dict[str, pd.DataFrame] = {}
    vision = data.vision_sizes
    if len(vision):
        vision = vision.assign(tag_id=vision["tag_id"].astype(int))
        means = vision.groupby(["tag_id", "day"])["diameter_mm"].mean().rename("mean_mm")
        per_capture = vision.groupby(["tag_id", "day", "capture"]).size().groupby(["tag_id", "day"]).max()
        counts = per_capture.rename("n")
        tracks = data.fruitlet_tracks
        if len(tracks):
            joined = vision.merge(
                tracks[["day", "capture", "detection_id", "track_id"]],
                on=["day", "capture", "detection_id"],
                how="inner",
            )
            if len(joined):
                tracked = joined.groupby(["tag_id", "day"])["track_id"].nunique().rename("n")
                counts = tracked.combine_first(counts).rename("n")
        result["vision"] = pd.concat([counts, means], axis=1).reset_index()
    caliper = data.caliper_sizes
    if len(caliper):
        caliper = caliper.assign(tag_id=caliper["tag_id"].astype(int))
        grouped = caliper.groupby(["tag_id", "day"])
        result["caliper"] = pd.concat(
            [grouped["track_id"].nunique().rename("n"), grouped["diameter_mm"].mean().rename("mean_mm")],
            axis=1,
        ).reset_index()
    return result


def cluster_table(data: ReportData) -> pd.DataFrame:
    """One row per source and cluster (``tag_id``), sorted by source then tag.

    Columns: ``source, tag_id, days_seen``; for every season day ``n <day>`` (fruitlets, see
    :func:`_per_day_counts`) and ``mean mm <day>`` (NaN/NA where the cluster was not seen that
    day); ``abscise_pair`` (the source's widest day pair, ``start→end``), ``predicted_abscise``
    (fruitlets of the cluster predicted to abscise over that pair) and ``kept`` (its fruitlets
    with a kept growth over that pair; NA without growth rows).
    """
    per_day = _per_day_counts(data)
    days = data.days
    rows = []
    for source in SOURCES:
        frame = per_day.get(source)
        if frame is None or frame.empty:
            continue
        growth = data.fruitlet_growth
        growth = growth[growth["source"] == source] if len(growth) else growth
        pair = widest_pair(growth)
        kept = (
            kept_growths(growth[(growth["start_day"] == pair[0]) & (growth["end_day"] == pair[1])])
            if pair
            else None
        )
        for tag_id, group in frame.groupby("tag_id", sort=True):
            row: dict[str, object] = {"source": source, "tag_id": int(tag_id), "days_seen": int(len(group))}
            by_day = group.set_index("day")
            for day in days:
                row[f"n {day.isoformat()}"] = int(by_day.at[day, "n"]) if day in by_day.index else None
            for day in days:
                row[f"mean mm {day.isoformat()}"] = (
                    float(by_day.at[day, "mean_mm"]) if day in by_day.index else None
                )
            if pair is None:
                row.update(abscise_pair=None, predicted_abscise=None, kept=None)
            else:
                mine = kept[kept["tag_id"].astype(int) == int(tag_id)]
                row["abscise_pair"] = f"{pair[0].isoformat()}→{pair[1].isoformat()}"
                row["predicted_abscise"] = int(mine["predicted_abscise"].fillna(False).astype(bool).sum())
                row["kept"] = int(len(mine))
            rows.append(row)
    columns = [
        "source",
        "tag_id",
        "days_seen",
        *[f"n {d.isoformat()}" for d in days],
        *[f"mean mm {d.isoformat()}" for d in days],
        "abscise_pair",
        "predicted_abscise",
        "kept",
    ]
    if not rows:
        return pd.DataFrame({c: pd.Series(dtype=object) for c in columns})
    table = pd.DataFrame(rows, columns=columns)
    for column in columns:
        if column.startswith("n ") or column in ("predicted_abscise", "kept"):
            table[column] = table[column].astype("Int64")
        elif column.startswith("mean mm "):
            table[column] = table[column].astype(float)
    return table
