"""The season report's figures as PNG bytes (matplotlib, Agg; pure, no Dagster).

Figures are drawn on :class:`matplotlib.figure.Figure` objects directly (no ``pyplot``, so no
global figure state and no GUI backend) under a fixed style, and saved without the ``Software``
entry matplotlib writes by default; PNG files carry no time stamp, so the same tables give the
same bytes.

Each builder returns a :class:`ReportFigure`: the PNG, or ``png=None`` and a short ``note`` saying
which data is missing (the page shows the note instead of an image). Nothing here raises on
missing or empty tables.

* :func:`size_distribution_figure` — thesis Fig. 5.12: per day, boxes of vision (in-cluster
  ``fruitlet_sizes``) and caliper diameters side by side; ``x`` marks the mean, the line the median;
* :func:`measured_vs_reference_figure` — thesis Fig. 5.13: per cluster and day, the vision mean
  diameter against the caliper mean, with the least-squares line, its equation and R²;
* :func:`growth_figures` — thesis Figs. 5.14/5.16: per day pair, a histogram of each source's
  kept growths, a green line at the MFG and an orange one at 50 % of it;
* :func:`abscise_figure` — per day pair, vision and caliper abscise percent as bars side by side.
"""

from __future__ import annotations

import io
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from smallcrop_pipelines.growth import SOURCES
from smallcrop_pipelines.growth.model import ABSCISE_FRACTION, median_fastest_growth
from smallcrop_pipelines.report.data import ReportData, kept_growths
from smallcrop_pipelines.report.tables import abscise_table, cluster_day_means, day_pairs, line_fit

if TYPE_CHECKING:
    from matplotlib.figure import Figure

# matplotlib is imported where a figure is drawn, not with this module: it costs ~1.2 s, and
# every process that imports the Dagster definitions (each batch worker) imports this module

DPI = 100
COLOURS = {"vision": "#1f77b4", "caliper": "#9467bd"}  # orange and green mark the MFG lines
LABELS = {"vision": "vision (CVSP)", "caliper": "caliper (CM)"}
MFG_COLOUR, HALF_MFG_COLOUR = "#2ca02c", "#ff7f0e"
FILE_PREFIX = "report_"
STYLE = {
    "font.family": "DejaVu Sans",
    "font.size": 9,
    "axes.titlesize": 10,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "svg.hashsalt": "smallcrop",
    "path.simplify": True,
}


@dataclass(frozen=True)
class ReportFigure:
    """One figure of the report.

    Attributes:
        name: stable key (``sizes``, ``fit``, ``growth_<start>_<end>``, ``abscise``).
        title: the heading shown above it.
        caption: what it shows (shown under it).
        png: the PNG bytes, or ``None`` when there is no data to draw.
        note: why there is no figure (or a remark on partial data); ``""`` when none.
        stats: numbers drawn in the figure that the page and the metadata repeat.
    """

    name: str
    title: str
    caption: str
    png: bytes | None = None
    note: str = ""
    stats: Mapping[str, object] = field(default_factory=dict)

    @property
    def filename(self) -> str:
        """The PNG's file name beside ``report.html``."""
        return f"{FILE_PREFIX}{self.name}.png"


def render_png(figure: Figure) -> bytes:
    """The figure as PNG bytes, without metadata entries (deterministic)."""
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=DPI, metadata={"Software": None})
    return buffer.getvalue()


def _new_figure(width: float, height: float) -> Figure:
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), dpi=DPI, layout="constrained")


def _styled():
    """``matplotlib.rc_context`` with the report's :data:`STYLE`."""
    from matplotlib import rc_context

    return rc_context(STYLE)


def _day_label(day) -> str:
    return day.strftime("%m-%d")


# ----------------------------------------------------------------------------- sizes (Fig. 5.12)


def size_distribution_figure(data: ReportData) -> ReportFigure:
    """Box plots of diameters per day and source (thesis Fig. 5.12)."""
    title = "Fruitlet size distribution per day"
    caption = (
        "Diameters of in-cluster fruitlets sized by the vision pipeline (fruitlet_sizes) and of the "
        "caliper readings (caliper_measurements), per day. Box: quartiles; line: median; x: mean; "
        "whiskers: 1.5 × IQR."
    )
    frames = {"vision": data.vision_sizes, "caliper": data.caliper_sizes}
    present = [s for s in SOURCES if len(frames[s])]
    if not present:
        return ReportFigure(
            "sizes", title, caption, note="No data: no in-cluster fruitlet sizes and no caliper readings."
        )
    from matplotlib.patches import Patch

    days = data.days
    width = 0.8 / len(present)
    with _styled():
        fig = _new_figure(max(5.0, 1.1 * len(days) + 2.0), 3.6)
        ax = fig.add_subplot()
        for k, source in enumerate(present):
            by_day = frames[source].groupby("day")["diameter_mm"]
            values, positions = [], []
            for i, day in enumerate(days):
                if day in by_day.groups:
                    values.append(by_day.get_group(day).to_numpy(dtype=float))
                    positions.append(i + (k - (len(present) - 1) / 2) * width)
            box = ax.boxplot(
                values,
                positions=positions,
                widths=width * 0.85,
                patch_artist=True,
                showmeans=True,
                meanprops={"marker": "x", "markeredgecolor": "black", "markersize": 6},
                medianprops={"color": "black"},
                flierprops={"marker": ".", "markersize": 3},
                manage_ticks=False,
            )
            for patch in box["boxes"]:
                patch.set_facecolor(COLOURS[source])
                patch.set_alpha(0.7)
        ax.set_xticks(range(len(days)), [_day_label(d) for d in days])
        ax.set_xlim(-0.6, len(days) - 0.4)
        ax.set_xlabel("day")
        ax.set_ylabel("diameter (mm)")
        ax.set_title(title)
        ax.legend(
            handles=[Patch(color=COLOURS[s], alpha=0.7, label=LABELS[s]) for s in present], loc="upper left"
        )
        png = render_png(fig)
    missing = [s for s in SOURCES if s not in present]
    note = f"No {missing[0]} sizes: only {present[0]} is shown." if missing else ""
    return ReportFigure("sizes", title, caption, png=png, note=note, stats={"days": len(days)})


# ----------------------------------------------------------------------------- fit (Fig. 5.13)


def measured_vs_reference_figure(data: ReportData) -> ReportFigure:
    """Vision vs caliper mean diameter per cluster and day, with the least-squares line (Fig. 5.13)."""
    title = "Measured (vision) vs reference (caliper) sizes"
    caption = (
        "A per-cluster-mean comparison: each point is one cluster (AprilTag) on one day, the mean "
        "diameter of its in-cluster fruitlets by the vision pipeline against the mean of its caliper "
        "readings. The caliper's fruit labels do not name vision tracks, so fruit are not paired one "
        "to one. Solid: least-squares line; dashed: y = x."
    )
    pairs = cluster_day_means(data)
    if pairs.empty:
        missing = [
            name
            for name, frame in (
                ("in-cluster vision sizes", data.vision_sizes),
                ("caliper readings", data.caliper_sizes),
            )
            if frame.empty
        ]
        reason = (
            f"no {' and no '.join(missing)}" if missing else "no cluster and day measured by both sources"
        )
        return ReportFigure("fit", title, caption, note=f"No data: {reason}.")
    fit = line_fit(pairs["caliper_mm"], pairs["vision_mm"])
    days = sorted(set(pairs["day"]))
    with _styled():
        fig = _new_figure(5.0, 4.4)
        ax = fig.add_subplot()
        cmap = [f"C{i % 10}" for i in range(len(days))]
        for colour, day in zip(cmap, days, strict=True):
            subset = pairs[pairs["day"] == day]
            ax.scatter(subset["caliper_mm"], subset["vision_mm"], s=22, color=colour, label=_day_label(day))
        lo = float(min(pairs["caliper_mm"].min(), pairs["vision_mm"].min()))
        hi = float(max(pairs["caliper_mm"].max(), pairs["vision_mm"].max()))
        pad = max(0.5, 0.05 * (hi - lo))
        line = np.array([lo - pad, hi + pad])
        ax.plot(line, line, linestyle="--", color="grey", linewidth=1)
        if fit is not None:
            ax.plot(line, fit.slope * line + fit.intercept, color="black", linewidth=1.5)
            text = f"{fit.equation()}\nR² = {fit.r2_text()}  (n = {fit.n} cluster-days)"
        else:
            text = f"no line: {len(pairs)} cluster-day(s), all at one caliper size"
        ax.text(0.03, 0.97, text, transform=ax.transAxes, va="top", ha="left",
                bbox={"facecolor": "white", "alpha": 0.85, "edgecolor": "lightgrey"})  # fmt: skip
        ax.set_xlim(line[0], line[1])
        ax.set_ylim(line[0], line[1])
        ax.set_aspect("equal")
        ax.set_xlabel("caliper mean diameter per cluster (mm)")
        ax.set_ylabel("vision mean diameter per cluster (mm)")
        ax.set_title(title)
        ax.legend(title="day", loc="lower right", fontsize=8)
        png = render_png(fig)
    stats: dict[str, object] = {"cluster_days": int(len(pairs))}
    note = ""
    if fit is not None:
        stats.update(slope=fit.slope, intercept=fit.intercept, r2=fit.r2, n=fit.n)
    else:
        note = "No line fit: fewer than two cluster-days with different caliper sizes."
    return ReportFigure("fit", title, caption, png=png, note=note, stats=stats)


# ----------------------------------------------------------------------------- growth (Figs. 5.14/5.16)


def _mfg(summary: pd.DataFrame, source: str, start, end, kept: np.ndarray) -> float | None:
    """The MFG of ``growth_summary`` for that source and pair, else recomputed from the growths."""
    if len(summary):
        match = summary[
            (summary["source"] == source) & (summary["start_day"] == start) & (summary["end_day"] == end)
        ]
        if len(match) and not pd.isna(match.iloc[0]["mfg_mm"]):
            return float(match.iloc[0]["mfg_mm"])
    return median_fastest_growth(kept) if len(kept) else None


def growth_figures(data: ReportData) -> list[ReportFigure]:
    """One histogram figure per day pair (a panel per source with growths), or one "no data" figure."""
    caption_base = (
        "Growth (end − start diameter) of every fruitlet measured on both days and kept by the model "
        f"(Z-score outliers left out). Green: MFG, the median growth of the fastest-growing 15 %; orange: "
        f"{ABSCISE_FRACTION:.0%} of the MFG — fruitlets growing less are predicted to abscise."
    )
    from matplotlib.ticker import MaxNLocator

    growth, summary = data.fruitlet_growth, data.growth_summary
    kept_all = kept_growths(growth)
    figures: list[ReportFigure] = []
    for start, end in day_pairs(data):
        title = f"Growth rates {start.isoformat()} → {end.isoformat()}"
        name = f"growth_{start.isoformat()}_{end.isoformat()}"
        in_pair = (
            kept_all[(kept_all["start_day"] == start) & (kept_all["end_day"] == end)]
            if len(kept_all)
            else kept_all
        )
        panels = {
            s: in_pair.loc[in_pair["source"] == s, "growth_mm"].to_numpy(dtype=float)
            if len(in_pair)
            else np.array([])
            for s in SOURCES
        }
        present = [s for s in SOURCES if len(panels[s])]
        if not present:
            continue
        values = np.concatenate([panels[s] for s in present])
        lo, hi = float(values.min()), float(values.max())
        if hi - lo < 1e-9:
            lo, hi = lo - 0.5, hi + 0.5
        bins = np.linspace(lo, hi, min(20, max(5, int(math.sqrt(len(values))) + 3)) + 1)
        stats: dict[str, object] = {}
        with _styled():
            fig = _new_figure(4.0 * len(present) + 0.5, 3.2)
            axes = fig.subplots(1, len(present), sharex=True, squeeze=False)[0]
            for ax, source in zip(axes, present, strict=True):
                kept = panels[source]
                ax.hist(kept, bins=bins, color=COLOURS[source], alpha=0.75, edgecolor="white")
                mfg = _mfg(summary, source, start, end, kept)
                if mfg is not None:
                    ax.axvline(mfg, color=MFG_COLOUR, linewidth=2, label=f"MFG {mfg:.2f} mm")
                    ax.axvline(ABSCISE_FRACTION * mfg, color=HALF_MFG_COLOUR, linewidth=2,
                               linestyle="--", label=f"50 % MFG {ABSCISE_FRACTION * mfg:.2f} mm")  # fmt: skip
                    ax.legend(loc="upper left", fontsize=8)
                ax.set_title(f"{LABELS[source]} (n = {len(kept)})")
                ax.set_xlabel("growth (mm)")
                ax.set_ylabel("fruitlets")
                ax.yaxis.set_major_locator(MaxNLocator(integer=True))
                stats[f"{source}_n"] = int(len(kept))
                stats[f"{source}_mfg_mm"] = mfg
            fig.suptitle(title)
            png = render_png(fig)
        missing = [s for s in SOURCES if s not in present]
        note = f"No {missing[0]} growths for this day pair." if missing else ""
        figures.append(ReportFigure(name, title, caption_base, png=png, note=note, stats=stats))
    if not figures:
        return [
            ReportFigure(
                "growth",
                "Growth rates",
                caption_base,
                note="No data: no kept growths in fruitlet_growth (no fruitlet measured on two days).",
            )
        ]
    return figures


# ----------------------------------------------------------------------------- abscise


def abscise_figure(data: ReportData) -> ReportFigure:
    """Bars of the predicted abscise percent per day pair, vision and caliper side by side."""
    title = "Predicted to abscise: vision vs caliper"
    caption = (
        "Share of kept fruitlets growing less than 50 % of the MFG, per day pair and source "
        "(growth_summary.abscise_percent; the table below gives the same values); the whiskers span "
        "its 90 % sampling interval (abscise_percent_low .. abscise_percent_high: where another sample "
        "of as many fruitlets could put it; not measurement noise)."
    )
    table = abscise_table(data.growth_summary)
    present = [s for s in SOURCES if len(table) and table[f"{s}_percent"].notna().any()]
    if not present:
        return ReportFigure("abscise", title, caption, note="No data: no abscise percent in growth_summary.")
    labels = [
        f"{_day_label(a)}→{_day_label(b)}" for a, b in zip(table["start_day"], table["end_day"], strict=True)
    ]
    x = np.arange(len(table))
    width = 0.8 / len(SOURCES)
    with _styled():
        fig = _new_figure(max(5.0, 0.9 * len(table) + 2.0), 3.6)
        ax = fig.add_subplot()
        for k, source in enumerate(SOURCES):
            values = table[f"{source}_percent"].to_numpy(dtype=float)
            offset = (k - (len(SOURCES) - 1) / 2) * width
            heights = np.nan_to_num(values, nan=0.0)
            bars = ax.bar(x + offset, heights, width * 0.95, color=COLOURS[source], label=LABELS[source])
            low = table[f"{source}_percent_low"].to_numpy(dtype=float)
            high = table[f"{source}_percent_high"].to_numpy(dtype=float)
            has = np.isfinite(low) & np.isfinite(high) & np.isfinite(values)
            if has.any():  # the 90 % sampling interval (growth_summary.abscise_percent_low/high)
                below = np.clip(values[has] - low[has], 0, None)
                above = np.clip(high[has] - values[has], 0, None)
                ax.errorbar(x[has] + offset, values[has], yerr=[below, above], fmt="none",
                            ecolor="0.25", elinewidth=0.8, capsize=2)  # fmt: skip
            for bar, value in zip(bars, values, strict=True):
                text = "—" if np.isnan(value) else f"{value:.1f}"
                ax.annotate(text, (bar.get_x() + bar.get_width() / 2, bar.get_height()),
                            xytext=(0, 2), textcoords="offset points", ha="center", va="bottom", fontsize=7)  # fmt: skip
        ax.set_xticks(x, labels, rotation=30 if len(table) > 6 else 0)
        ax.set_ylim(0, 120)
        ax.set_ylabel("predicted to abscise (%)")
        ax.set_xlabel("day pair")
        ax.set_title(title)
        ax.legend(loc="upper center", ncols=len(SOURCES))
        png = render_png(fig)
    missing = [s for s in SOURCES if s not in present]
    note = f"No {missing[0]} abscise percent: its bars are left empty (—)." if missing else ""
    return ReportFigure("abscise", title, caption, png=png, note=note, stats={"day_pairs": int(len(table))})


def all_figures(data: ReportData) -> list[ReportFigure]:
    """Every figure of the report, in page order."""
    return [
        size_distribution_figure(data),
        measured_vs_reference_figure(data),
        *growth_figures(data),
        abscise_figure(data),
    ]
