"""The season report asset and its daily schedule (CONTRACTS.md §6 ``OUT/report.html``; thesis §5.3).

``season_report`` reads the fruitlet and growth tables from the table store (``fruitlet_sizes``,
``fruitlet_tracks`` and ``caliper_measurements`` where present; the growth tables its upstream
assets write), writes ``OUT/report.html`` with its PNG figures beside it (``OUT`` is the folder
of the table store), and attaches the figures to the materialisation as Markdown metadata with
the PNGs embedded, so they show in the Dagster UI.

:func:`build_report_schedule` makes the daily schedule: it runs at ``SMALLCROP_REPORT_HOUR``
(default 6, in ``SMALLCROP_REPORT_TIMEZONE``, default UTC) on the days inside the thinning window
``SMALLCROP_THINNING_WINDOW=MM-DD:MM-DD`` (default ``05-01:06-30``, both ends included; a window
may wrap over the new year, ``12-01:01-31``), and skips, saying why, on the other days.
"""

import base64
import datetime as dt
import os
import zoneinfo
from collections.abc import Mapping
from dataclasses import dataclass

import dagster as dg

from smallcrop_pipelines.assets.growth import fruitlet_growth, growth_summary
from smallcrop_pipelines.assets.metadata import markdown_table
from smallcrop_pipelines.report.data import read_report_data
from smallcrop_pipelines.report.figures import ReportFigure
from smallcrop_pipelines.report.html import write_report
from smallcrop_pipelines.resources.stores import TableStoreResource

GROUP = "report"
REPORT_JOB_NAME = "report"
SCHEDULE_NAME = "season_report_daily"
THINNING_WINDOW_ENV = "SMALLCROP_THINNING_WINDOW"
REPORT_HOUR_ENV = "SMALLCROP_REPORT_HOUR"
REPORT_TIMEZONE_ENV = "SMALLCROP_REPORT_TIMEZONE"
DEFAULT_THINNING_WINDOW = "05-01:06-30"
DEFAULT_REPORT_HOUR = 6
DEFAULT_REPORT_TIMEZONE = "UTC"
#: At most this many growth histograms are embedded in the metadata (all are in the page).
MAX_METADATA_GROWTH_FIGURES = 6


def _figure_markdown(figure: ReportFigure) -> dg.MetadataValue:
    b64 = base64.b64encode(figure.png).decode("ascii")
    text = f"![{figure.title}](data:image/png;base64,{b64})"
    if figure.note:
        text += f"\n\n{figure.note}"
    return dg.MetadataValue.md(text)


@dg.asset(group_name=GROUP, code_version="1", deps=[fruitlet_growth, growth_summary], kinds={"html"})
def season_report(context: dg.AssetExecutionContext, tables: TableStoreResource) -> dg.MaterializeResult:
    """The season report ``OUT/report.html`` with PNG figures beside it (thesis Figs. 5.12–5.16).

    Size distributions per day, measured (vision) vs reference (caliper) sizes per cluster and
    day with the least-squares line, growth-rate histograms per day pair with the MFG and 50 %
    lines, vision vs caliper abscise percentages, and a per-cluster table. A missing or empty
    table gives a "no data" note in the page, not a failure.
    """
    store = tables.store
    data = read_report_data(store)
    out = store.path.parent
    generated = dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    result = write_report(out, data, generated=generated)
    context.log.info(
        f"wrote {result.html}: {len(result.files)} figure(s), {len(result.notes)} 'no data' note(s); "
        f"tables with rows: {', '.join(data.present) or 'none'}"
    )
    metadata: dict[str, object] = {
        "path": dg.MetadataValue.path(result.html),
        "figures": len(result.files),
        "figure_files": dg.MetadataValue.json([os.path.basename(f) for f in result.files]),
        "days": dg.MetadataValue.json(result.summary["days"]),
        "clusters": int(result.summary["clusters"]),
        "sources": dg.MetadataValue.json(result.summary["sources"]),
        "no_data": dg.MetadataValue.json(result.notes),
    }
    growth_shown = 0
    for figure in result.figures:
        if figure.png is None:
            continue
        if figure.name.startswith("growth_"):
            growth_shown += 1
            if growth_shown > MAX_METADATA_GROWTH_FIGURES:
                continue
        metadata[f"figure_{figure.name}"] = _figure_markdown(figure)
    fit = result.tables.get("fit")
    if fit is not None and len(fit):
        row = fit.iloc[0]
        metadata.update(
            fit_slope=float(row["slope"]),
            fit_intercept_mm=float(row["intercept"]),
            fit_r2=float(row["r2"]),
            fit_cluster_days=int(row["n"]),
        )
    abscise = result.tables.get("abscise")
    if abscise is not None and len(abscise):
        metadata["abscise"] = markdown_table(abscise, digits=2)
    return dg.MaterializeResult(metadata=metadata)


REPORT_ASSETS = [season_report]
"""The report's assets, for ``definitions.py``."""
REPORT_JOB_ASSETS = [fruitlet_growth, growth_summary, season_report]
"""What the ``report`` job materialises: the growth model over the stored measurements, then the
report (``caliper_measurements`` is left out: it needs a CSV; its table is read as stored)."""


# ----------------------------------------------------------------------------- the schedule


@dataclass(frozen=True)
class ThinningWindow:
    """A yearly window of month-days, both ends included (``start > end`` wraps over the new year)."""

    start: tuple[int, int]
    end: tuple[int, int]

    def contains(self, day: dt.date) -> bool:
        md = (day.month, day.day)
        if self.start <= self.end:
            return self.start <= md <= self.end
        return md >= self.start or md <= self.end

    def __str__(self) -> str:
        return f"{self.start[0]:02d}-{self.start[1]:02d}:{self.end[0]:02d}-{self.end[1]:02d}"


def _month_day(text: str, name: str, whole: str) -> tuple[int, int]:
    parts = text.strip().split("-")
    if len(parts) != 2 or not all(p.isdigit() and len(p) == 2 for p in parts):
        raise ValueError(
            f"{name}: must be MM-DD:MM-DD, e.g. {DEFAULT_THINNING_WINDOW} (got {whole!r}; {text!r} is not MM-DD)"
        )
    month, day = int(parts[0]), int(parts[1])
    try:
        dt.date(2000, month, day)  # a leap year, so that 02-29 is a month-day
    except ValueError:
        raise ValueError(f"{name}: {text!r} is not a day of the year (got {whole!r})") from None
    return month, day


def parse_thinning_window(text: str, *, name: str = THINNING_WINDOW_ENV) -> ThinningWindow:
    """``MM-DD:MM-DD`` → :class:`ThinningWindow`.

    Raises:
        ValueError: naming ``name``, the expected form and what it got.
    """
    if not isinstance(text, str) or text.count(":") != 1:
        raise ValueError(f"{name}: must be MM-DD:MM-DD, e.g. {DEFAULT_THINNING_WINDOW} (got {text!r})")
    start, end = text.split(":")
    return ThinningWindow(_month_day(start, name, text), _month_day(end, name, text))


def parse_report_hour(text: str, *, name: str = REPORT_HOUR_ENV) -> int:
    """An hour of the day, ``0``–``23``.

    Raises:
        ValueError: naming ``name`` and what it got.
    """
    value = str(text).strip()
    if not value.isdigit() or not 0 <= int(value) <= 23:
        raise ValueError(f"{name}: must be an hour of the day, 0 to 23 (got {text!r})")
    return int(value)


def parse_timezone(text: str, *, name: str = REPORT_TIMEZONE_ENV) -> str:
    """An IANA time zone name (``UTC``, ``America/New_York``).

    Raises:
        ValueError: naming ``name`` and what it got.
    """
    try:
        zoneinfo.ZoneInfo(str(text).strip())
    except (zoneinfo.ZoneInfoNotFoundError, ValueError):
        raise ValueError(
            f"{name}: must be an IANA time zone such as UTC or Europe/Berlin (got {text!r})"
        ) from None
    return str(text).strip()


@dataclass(frozen=True)
class ReportScheduleSettings:
    window: ThinningWindow
    hour: int
    timezone: str


def report_schedule_settings(environ: Mapping[str, str] | None = None) -> ReportScheduleSettings:
    """The schedule's settings from the environment (defaults where a variable is unset or empty).

    Raises:
        ValueError: a variable with a bad value (the message names it).
    """
    env = os.environ if environ is None else environ
    return ReportScheduleSettings(
        window=parse_thinning_window(env.get(THINNING_WINDOW_ENV) or DEFAULT_THINNING_WINDOW),
        hour=parse_report_hour(env.get(REPORT_HOUR_ENV) or str(DEFAULT_REPORT_HOUR)),
        timezone=parse_timezone(env.get(REPORT_TIMEZONE_ENV) or DEFAULT_REPORT_TIMEZONE),
    )


def build_report_schedule(
    job,
    *,
    window: str | None = None,
    hour: int | str | None = None,
    timezone: str | None = None,
    environ: Mapping[str, str] | None = None,
    name: str = SCHEDULE_NAME,
) -> dg.ScheduleDefinition:
    """A daily schedule of ``job`` (the ``report`` job) inside the thinning window.

    Args:
        job: the job to run (a job definition or ``dg.define_asset_job(...)``).
        window, hour, timezone: override ``SMALLCROP_THINNING_WINDOW`` (``MM-DD:MM-DD``),
            ``SMALLCROP_REPORT_HOUR`` (0–23) and ``SMALLCROP_REPORT_TIMEZONE`` (IANA name).
        environ: where the variables are read (``os.environ`` by default).
        name: the schedule's name.

    Returns:
        A schedule that, each day at ``hour:00`` in ``timezone``, requests one run (run key
        ``season_report-<date>``) when the day is inside the window, and otherwise skips with a
        reason naming the day and the window.

    Raises:
        ValueError: a bad setting (the message names the variable and the value).
    """
    settings = report_schedule_settings(environ)
    thinning = parse_thinning_window(window) if window is not None else settings.window
    at_hour = parse_report_hour(str(hour), name="hour") if hour is not None else settings.hour
    zone = parse_timezone(timezone, name="timezone") if timezone is not None else settings.timezone
    tz = zoneinfo.ZoneInfo(zone)

    @dg.schedule(
        name=name,
        cron_schedule=f"0 {at_hour} * * *",
        job=job,
        execution_timezone=zone,
        description=(
            f"Refresh the season report daily at {at_hour:02d}:00 {zone} during the thinning window "
            f"{thinning} ({THINNING_WINDOW_ENV}); other days are skipped."
        ),
    )
    def _report_schedule(context: dg.ScheduleEvaluationContext):
        when = context.scheduled_execution_time or dt.datetime.now(tz)
        local = when.astimezone(tz) if when.tzinfo else when.replace(tzinfo=tz)
        day = local.date()
        if not thinning.contains(day):
            return dg.SkipReason(
                f"{day.isoformat()} is outside the thinning window {thinning} ({THINNING_WINDOW_ENV}): no report"
            )
        return dg.RunRequest(
            run_key=f"season_report-{day.isoformat()}", tags={"smallcrop/report_day": day.isoformat()}
        )

    return _report_schedule
