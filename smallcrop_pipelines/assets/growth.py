"""Season-level growth assets (thesis §5.3.2, CONTRACTS.md §6–7): the Greene fruitlet growth model.

Measurements come from two sources that end in the same tables, side by side:

* ``vision`` — the fruitlet pipeline's ``fruitlet_sizes`` joined with ``fruitlet_tracks``
  (in-cluster fruitlets only; empty until those tables have rows);
* ``caliper`` — hand-caliper readings imported by ``smallcrop run calipers --csv FILE``
  into the table ``caliper_measurements``.

``fruitlet_growth`` and ``growth_summary`` replace each source's rows as a whole (one DuckDB
partition per source), so re-running never duplicates and one source never touches the other.
"""

import dagster as dg
import pandas as pd

from smallcrop_pipelines.assets.metadata import markdown_table
from smallcrop_pipelines.growth import SOURCES
from smallcrop_pipelines.growth.calipers import read_caliper_csv
from smallcrop_pipelines.growth.model import fruitlet_growth as growth_model
from smallcrop_pipelines.growth.model import growth_summary as summary_model
from smallcrop_pipelines.resources.growth import GrowthSettings
from smallcrop_pipelines.resources.stores import TableStoreResource

GROUP = "growth"


class CaliperConfig(dg.Config):
    """Where the caliper spreadsheet is (CSV: ``day, tag_id, fruit, diameter_mm``)."""

    csv: str


@dg.asset(group_name=GROUP, code_version="1", pool="duckdb_writer", kinds={"duckdb"})
def caliper_measurements(
    context: dg.AssetExecutionContext, config: CaliperConfig, tables: TableStoreResource
) -> dg.MaterializeResult:
    """Hand-caliper readings, one row per fruit and day (table ``caliper_measurements``).

    Columns: ``track_id`` (``<tag_id>/<fruit>``), ``tag_id``, ``fruit``, ``day``, ``diameter_mm``.
    Importing a spreadsheet replaces the previous import.
    """
    rows = read_caliper_csv(config.csv)
    rows = rows.assign(source="caliper")
    n = tables.replace_partition("caliper_measurements", rows, key={"source": "caliper"})
    context.log.info(f"{config.csv}: {n} caliper readings, {rows['track_id'].nunique()} fruit")
    return dg.MaterializeResult(
        metadata={
            "csv": config.csv,
            "readings": n,
            "fruit": int(rows["track_id"].nunique()),
            "days": dg.MetadataValue.json(sorted(str(d) for d in rows["day"].unique())),
        }
    )


def vision_measurements(tables: TableStoreResource) -> pd.DataFrame:
    """In-cluster fruitlet sizes with their track ids: ``track_id, tag_id, day, diameter_mm``.

    Cluster membership is the track's (``fruitlet_tracks.in_cluster``: the majority of its
    detections) when the tracks carry it, so that a fruitlet classified out of its cluster on
    one day keeps that day's size; else each detection's own class.
    """
    in_cluster = "t.in_cluster" if "in_cluster" in tables.columns("fruitlet_tracks") else "s.in_cluster"
    return tables.query(
        f"""
        SELECT t.track_id, t.tag_id, s.day, s.diameter_mm
        FROM fruitlet_tracks t
        JOIN fruitlet_sizes s USING (day, capture, detection_id)
        WHERE {in_cluster} AND s.diameter_mm IS NOT NULL
        """
    )


def measurements_by_source(tables: TableStoreResource) -> dict[str, pd.DataFrame]:
    """Each source's measurements (``track_id, tag_id, day, diameter_mm``)."""
    caliper = tables.read("caliper_measurements", where={"source": "caliper"})
    return {
        "vision": vision_measurements(tables),
        "caliper": caliper[["track_id", "tag_id", "day", "diameter_mm"]] if len(caliper) else caliper,
    }


@dg.asset(
    group_name=GROUP,
    code_version="1",
    deps=[caliper_measurements, dg.AssetKey("fruitlet_tracks")],
    pool="duckdb_writer",
    kinds={"duckdb"},
)
def fruitlet_growth(context: dg.AssetExecutionContext, tables: TableStoreResource) -> dg.MaterializeResult:
    """Growth of every tracked fruitlet over every pair of capture days, per source.

    Greene's model (thesis §5.3.2): a fruitlet whose growth is below 50 % of the median growth of
    the fastest-growing 15 % (MFG) is predicted to abscise; growths with a Z-score magnitude over
    3 are left out of the MFG. A fruitlet seen on the start day but not on the end day keeps its
    row with NULL end size, growth and prediction.
    """
    counts: dict[str, int] = {}
    for source, measured in measurements_by_source(tables).items():
        growth = growth_model(measured, source)
        counts[source] = tables.replace_partition("fruitlet_growth", growth, key={"source": source})
        context.log.info(f"{source}: {len(measured)} measurements -> {counts[source]} growth rows")
    return dg.MaterializeResult(metadata={f"rows_{s}": n for s, n in counts.items()})


@dg.asset(
    group_name=GROUP,
    code_version="4",
    deps=[fruitlet_growth],
    pool="duckdb_writer",
    kinds={"duckdb"},
)
def growth_summary(
    context: dg.AssetExecutionContext, tables: TableStoreResource, growth: GrowthSettings
) -> dg.MaterializeResult:
    """Per source and pair of days: fruitlets kept, missing, outliers, MFG and abscise percent;
    beside them the growth noise the source's own tracks imply and the abscise percent with that
    noise taken out (:mod:`~smallcrop_pipelines.growth.noise`; NULL with fewer than three days),
    and the abscise percent's 90 % sampling interval (``abscise_percent_low`` / ``_high``;
    :func:`~smallcrop_pipelines.growth.model.abscise_interval`). A source whose season gives no
    noise estimate takes the ``growth`` resource's configured one, if any
    (:class:`~smallcrop_pipelines.resources.growth.GrowthSettings`)."""
    metadata: dict[str, object] = {}
    fallback = growth.fallback_noise()
    for source in SOURCES:
        rows = tables.read("fruitlet_growth", where={"source": source})
        summary = summary_model(rows, fallback)
        tables.replace_partition("growth_summary", summary, key={"source": source})
        if len(summary):
            metadata[f"summary_{source}"] = markdown_table(summary)
        noise = summary["growth_noise_mm"].dropna()
        origin = summary["growth_noise_from"].dropna()
        context.log.info(
            f"{source}: {len(summary)} day pairs"
            + (
                f"; growth noise {float(noise.iloc[0]):.3f} mm (std; {origin.iloc[0]})"
                if len(noise)
                else "; no noise estimate (fewer than three capture days, or too few tracks; "
                "the growth resource can give one: docs/growth.md)"
            )
        )
    return dg.MaterializeResult(metadata=metadata)


GROWTH_ASSETS = [caliper_measurements, fruitlet_growth, growth_summary]
