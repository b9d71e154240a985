"""The season report page: ``report.html`` with its PNG figures beside it (pure; no Dagster).

:func:`render_html` builds the page (one self-contained HTML file: inline CSS, no scripts, tables
as HTML, figures as ``<img src="report_*.png">`` relative to the page). :func:`write_report`
draws the figures, writes them and the page into a folder, and returns what it wrote.

Writing is atomic per file: every file is written under a temporary name in the same folder and
moved into place with :func:`os.replace`, the figures first and ``report.html`` last, so a reader
never sees a half-written page, and a page always finds its figures. Figures of an earlier
report that the new one no longer has (a day pair that disappeared) are removed afterwards. On
an fsspec URL (``s3://...``) each file is one PUT, atomic by itself; the page goes last there too.
"""

from __future__ import annotations

import html
import math
import os
import tempfile
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from smallcrop_pipelines.growth import SOURCES
from smallcrop_pipelines.report.data import REPORT_TABLES, ReportData
from smallcrop_pipelines.report.figures import FILE_PREFIX, ReportFigure, all_figures
from smallcrop_pipelines.report.tables import (
    abscise_table,
    cluster_day_errors,
    cluster_day_means,
    cluster_table,
    growth_noise_note,
    line_fit,
    size_statistics,
)

REPORT_NAME = "report.html"
NO_DATA_CLASS = "nodata"

_TABLE_LABELS = {
    "fruitlet_sizes": "vision sizes (fruitlet_sizes)",
    "fruitlet_tracks": "vision tracks (fruitlet_tracks)",
    "caliper_measurements": "caliper readings (caliper_measurements)",
    "fruitlet_growth": "growth per fruitlet (fruitlet_growth)",
    "growth_summary": "growth summary (growth_summary)",
}

_CSS = """
body { font-family: DejaVu Sans, Helvetica, Arial, sans-serif; margin: 2em auto; max-width: 70em;
       color: #222; line-height: 1.4; padding: 0 1em; }
h1 { margin-bottom: 0.2em; } h2 { margin-top: 1.8em; border-bottom: 1px solid #ddd; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: right; }
th { background: #f3f3f3; } td.text, th.text { text-align: left; }
figure { margin: 1em 0; } figure img { max-width: 100%; border: 1px solid #eee; }
figcaption { font-size: 0.9em; color: #555; max-width: 55em; }
p.nodata { color: #8a5a00; background: #fff7e0; border-left: 4px solid #e0a800; padding: 0.4em 0.8em; }
dl.summary dt { font-weight: bold; float: left; clear: left; width: 11em; }
dl.summary dd { margin-left: 12em; }
.scroll { overflow-x: auto; }
"""


@dataclass
class ReportResult:
    """What :func:`write_report` wrote.

    Attributes:
        html: the page's path (or URL).
        figures: every figure, with or without PNG, in page order.
        files: the PNG files written (paths or URLs), in page order.
        tables: the page's tables by name (``sizes``, ``fit_pairs``, ``fit_errors``, ``abscise``,
            ``clusters``).
        notes: the "no data" notes shown on the page.
        summary: the header's numbers (days, clusters, fruitlets, sources).
    """

    html: str
    figures: list[ReportFigure]
    files: list[str] = field(default_factory=list)
    tables: dict[str, pd.DataFrame] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    summary: dict[str, object] = field(default_factory=dict)


# ----------------------------------------------------------------------------- formatting


def format_cell(column: str, value: object) -> str:
    """One table cell's text: NULL as ``—``, percentages with 1 decimal, other floats with 2."""
    if value is None or value is pd.NA or value is pd.NaT:
        return "—"
    if isinstance(value, float) and math.isnan(value):
        return "—"
    if hasattr(value, "isoformat") and not isinstance(value, str):
        return value.isoformat()
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        if "percent" in column or column.endswith("points"):
            return f"{value:.1f}"
        if column in ("slope", "intercept", "r2"):
            return f"{value:.3f}"
        return f"{value:.2f}"
    return str(value)


def html_table(frame: pd.DataFrame, *, headers: Mapping[str, str] | None = None, table_id: str = "") -> str:
    """A frame as an HTML ``<table>`` (escaped; text columns left-aligned)."""
    headers = headers or {}
    columns = list(frame.columns)
    text_columns = {c for c in columns if c in ("source", "abscise_pair")}
    ident = f' id="{html.escape(table_id)}"' if table_id else ""

    def klass(column: str) -> str:
        return ' class="text"' if column in text_columns else ""

    head = "".join(f"<th{klass(c)}>{html.escape(headers.get(c, c))}</th>" for c in columns)
    body = []
    for row in frame.itertuples(index=False):
        cells = "".join(
            f"<td{klass(c)}>{html.escape(format_cell(c, v))}</td>" for c, v in zip(columns, row, strict=True)
        )
        body.append(f"<tr>{cells}</tr>")
    return f'<div class="scroll"><table{ident}><thead><tr>{head}</tr></thead><tbody>{"".join(body)}</tbody></table></div>'


def no_data(text: str) -> str:
    return f'<p class="{NO_DATA_CLASS}">{html.escape(text)}</p>'


def _figure_html(figure: ReportFigure) -> str:
    parts = [f"<h3>{html.escape(figure.title)}</h3>"]
    if figure.png is not None:
        parts.append(
            f'<figure><img src="{html.escape(figure.filename)}" alt="{html.escape(figure.title)}">'
            f"<figcaption>{html.escape(figure.caption)}</figcaption></figure>"
        )
    if figure.note:
        parts.append(no_data(figure.note))
    return "\n".join(parts)


# ----------------------------------------------------------------------------- the page


def season_summary(data: ReportData) -> dict[str, object]:
    """The header's numbers: season days, clusters, fruitlets per source, tables present with rows."""
    tags: set[int] = set()
    for frame in (data.vision_sizes, data.caliper_sizes):
        if len(frame):
            tags.update(int(t) for t in frame["tag_id"].dropna())
    fruitlets: dict[str, str] = {}
    vision = data.vision_sizes
    if len(vision):
        tracks = data.fruitlet_tracks
        joined = (
            vision.merge(
                tracks[["day", "capture", "detection_id", "track_id"]], on=["day", "capture", "detection_id"]
            )
            if len(tracks)
            else tracks
        )
        if len(joined):
            fruitlets["vision"] = f"{joined['track_id'].nunique()} tracked"
        else:
            fruitlets["vision"] = f"{len(vision)} in-cluster detections (no tracks)"
    if len(data.caliper_sizes):
        fruitlets["caliper"] = f"{data.caliper_sizes['track_id'].nunique()} measured"
    return {
        "days": [d.isoformat() for d in data.days],
        "clusters": len(tags),
        "fruitlets": fruitlets,
        "sources": {name: int(len(data.table(name))) for name in data.present},
    }


def render_html(
    data: ReportData,
    figures: Sequence[ReportFigure] | None = None,
    *,
    generated: str | None = None,
    tables: dict[str, pd.DataFrame] | None = None,
) -> str:
    """The page for ``data`` (figures drawn by :func:`all_figures` unless given).

    Args:
        generated: optional text for the header (e.g. a UTC time); left out when ``None`` so that
            the same data gives the same page.
        tables: filled with the page's tables by name when given (see :class:`ReportResult`).
    """
    figures = list(all_figures(data) if figures is None else figures)
    by_name = {f.name: f for f in figures}
    summary = season_summary(data)
    tables = {} if tables is None else tables
    out: list[str] = [
        "<!DOCTYPE html>",
        '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        "<title>smallcrop season report</title>",
        f"<style>{_CSS}</style></head><body>",
        "<h1>smallcrop season report</h1>",
    ]
    if generated:
        out.append(f"<p>Generated {html.escape(generated)}.</p>")

    # --- header
    days = summary["days"]
    days_text = f"{len(days)} day(s): {', '.join(days)}" if days else "no measurement days"
    fruitlets = summary["fruitlets"]
    fruitlets_text = "; ".join(f"{s}: {fruitlets[s]}" for s in SOURCES if s in fruitlets) or "none"
    sources = summary["sources"]
    present_text = ", ".join(f"{_TABLE_LABELS[n]} — {c} rows" for n, c in sources.items()) or "none"
    absent = [_TABLE_LABELS[n] for n in REPORT_TABLES if n not in sources]
    out += [
        '<dl class="summary">',
        f"<dt>Season</dt><dd>{html.escape(days_text)}</dd>",
        f"<dt>Clusters</dt><dd>{summary['clusters']}</dd>",
        f"<dt>Fruitlets</dt><dd>{html.escape(fruitlets_text)}</dd>",
        f"<dt>Data sources</dt><dd>{html.escape(present_text)}</dd>",
    ]
    if absent:
        out.append(f"<dt>Absent or empty</dt><dd>{html.escape(', '.join(absent))}</dd>")
    out.append("</dl>")
    if not sources:
        out.append(no_data("No data: none of the report's tables has rows yet."))

    # --- sizes (Fig. 5.12, Table 5.1)
    out.append("<h2>Fruitlet sizes</h2>")
    out.append(_figure_html(by_name["sizes"]))
    stats = size_statistics(data)
    tables["sizes"] = stats
    if len(stats):
        out.append("<p>Diameters per day and source (mean, median, sample standard deviation):</p>")
        out.append(
            html_table(
                stats,
                headers={"mean_mm": "mean (mm)", "median_mm": "median (mm)", "std_mm": "std (mm)"},
                table_id="size-statistics",
            )  # fmt: skip
        )

    # --- fit (Fig. 5.13, Table 5.2)
    out.append("<h2>Measured vs reference sizes</h2>")
    out.append(
        "<p>This is a <strong>per-cluster-mean comparison</strong>: the caliper's fruit labels do not name "
        "vision tracks, so each point pairs one cluster (AprilTag) on one day — the mean vision diameter of "
        "its in-cluster fruitlets against the mean of its caliper readings.</p>"
    )
    out.append(_figure_html(by_name["fit"]))
    pairs = cluster_day_means(data)
    tables["fit_pairs"] = pairs
    fit = line_fit(pairs["caliper_mm"], pairs["vision_mm"]) if len(pairs) else None
    if fit is not None:
        out.append(
            f'<p id="line-fit">Least-squares line: <strong>{html.escape(fit.equation())}</strong>; '
            f"slope {fit.slope:.3f}, intercept {fit.intercept:.3f} mm, "
            f"R² = {html.escape(fit.r2_text())}, over n = {fit.n} cluster-days.</p>"
        )
        tables["fit"] = pd.DataFrame(
            [{"slope": fit.slope, "intercept": fit.intercept, "r2": fit.r2, "n": fit.n}]
        )
    errors = cluster_day_errors(pairs)
    tables["fit_errors"] = errors
    if len(errors):
        out.append("<p>Per day, vision cluster means against caliper cluster means:</p>")
        out.append(
            html_table(
                errors,
                headers={
                    "caliper_mean_mm": "caliper mean (mm)",
                    "vision_mean_mm": "vision mean (mm)",
                    "mae_mm": "MAE (mm)",
                    "mape_percent": "MAPE (%)",
                },
                table_id="size-errors",
            )  # fmt: skip
        )

    # --- growth (Figs. 5.14/5.16)
    out.append("<h2>Growth rates</h2>")
    for figure in figures:
        if figure.name.startswith("growth"):
            out.append(_figure_html(figure))

    # --- abscise (Table 5.3)
    out.append("<h2>Predicted abscission: vision vs caliper</h2>")
    out.append(_figure_html(by_name["abscise"]))
    abscise = abscise_table(data.growth_summary)
    tables["abscise"] = abscise
    if len(abscise):
        out.append(
            html_table(
                abscise,
                headers={
                    "vision_percent": "vision AP (%)",
                    "caliper_percent": "caliper AP (%)",
                    "difference_points": "vision − caliper (points)",
                    "vision_percent_low": "vision AP, 90 % sampling interval: low (%)",
                    "vision_percent_high": "vision AP, 90 % sampling interval: high (%)",
                    "caliper_percent_low": "caliper AP, 90 % sampling interval: low (%)",
                    "caliper_percent_high": "caliper AP, 90 % sampling interval: high (%)",
                    "vision_percent_corrected": "vision AP, noise-corrected (%)",
                    "caliper_percent_corrected": "caliper AP, noise-corrected (%)",
                    "vision_mfg_mm": "vision MFG (mm)",
                    "caliper_mfg_mm": "caliper MFG (mm)",
                    "vision_n": "vision n",
                    "caliper_n": "caliper n",
                },
                table_id="abscise",
            )  # fmt: skip
        )
        out.append(f"<p>{html.escape(growth_noise_note(data.growth_summary))}</p>")

    # --- per cluster
    out.append("<h2>Per cluster</h2>")
    clusters = cluster_table(data)
    tables["clusters"] = clusters
    if len(clusters):
        out.append(
            "<p>Per source and cluster: the days it was measured, its fruitlets (vision: distinct tracks, or "
            "in-cluster detections in one capture without tracks; caliper: fruit measured) and their mean "
            "diameter per day, and how many of its fruitlets with a kept growth over the source's widest day "
            "pair are predicted to abscise.</p>"
        )
        out.append(html_table(clusters, table_id="clusters"))
    else:
        out.append(no_data("No data: no cluster has vision sizes or caliper readings."))
    out.append("</body></html>")
    return "\n".join(out) + "\n"


# ----------------------------------------------------------------------------- writing


def _is_local(out: object) -> bool:
    protocol = getattr(out, "protocol", "")
    return protocol in ("", "file", "local")


def _write_local(folder: Path, name: str, payload: bytes) -> Path:
    """Write ``payload`` to ``folder/name`` under a temporary name, then move it into place."""
    fd, tmp = tempfile.mkstemp(prefix=f".{name}.", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(payload)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, folder / name)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return folder / name


def write_report(
    out: str | os.PathLike[str],
    data: ReportData,
    *,
    generated: str | None = None,
    progress: Callable[[str], None] | None = None,
) -> ReportResult:
    """Draw the figures and write ``out/report.html`` with ``out/report_*.png`` beside it.

    Args:
        out: the folder (created if missing): a local path, or an fsspec URL / ``UPath``.
        data: the tables.
        generated: optional header text (see :func:`render_html`).
        progress: called with one line per file written.

    Returns:
        What was written (see :class:`ReportResult`).
    """
    figures = all_figures(data)
    tables: dict[str, pd.DataFrame] = {}
    page = render_html(data, figures, generated=generated, tables=tables).encode("utf-8")
    drawn = [f for f in figures if f.png is not None]
    wanted = {f.filename for f in drawn}
    files: list[str] = []
    if _is_local(out):
        folder = Path(getattr(out, "path", out)).absolute()
        folder.mkdir(parents=True, exist_ok=True)
        for figure in drawn:
            files.append(str(_write_local(folder, figure.filename, figure.png)))
        target = str(_write_local(folder, REPORT_NAME, page))
        for stale in folder.glob(f"{FILE_PREFIX}*.png"):
            if stale.name not in wanted:
                stale.unlink(missing_ok=True)
    else:
        from upath import UPath

        folder = out if isinstance(out, UPath) else UPath(os.fspath(out))
        folder.mkdir(parents=True, exist_ok=True)
        for figure in drawn:
            (folder / figure.filename).write_bytes(figure.png)
            files.append(str(folder / figure.filename))
        (folder / REPORT_NAME).write_bytes(page)
        target = str(folder / REPORT_NAME)
        for stale in folder.glob(f"{FILE_PREFIX}*.png"):
            if stale.name not in wanted:
                stale.unlink()
    if progress:
        for path in [*files, target]:
            progress(f"wrote {path}")
    notes = [f.note for f in figures if f.png is None and f.note]
    if not len(tables.get("clusters", [])):
        notes.append("No data: no cluster has vision sizes or caliper readings.")
    return ReportResult(
        html=target, figures=figures, files=files, tables=tables, notes=notes, summary=season_summary(data)
    )
