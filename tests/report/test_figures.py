"""The report's figures and computed tables, on small analytic seasons."""

from __future__ import annotations

import dataclasses
import struct
import zlib

import numpy as np
import pandas as pd
import pytest

from smallcrop_pipelines.growth.model import fruitlet_growth, growth_summary
from smallcrop_pipelines.report.data import report_data
from smallcrop_pipelines.report.figures import (
    abscise_figure,
    all_figures,
    growth_figures,
    measured_vs_reference_figure,
    size_distribution_figure,
)
from smallcrop_pipelines.report.tables import (
    abscise_table,
    cluster_day_errors,
    cluster_day_means,
    cluster_table,
    line_fit,
    size_statistics,
)
from tests.report.conftest import D1, D2, D3, INTERCEPT, READINGS, SLOPE, caliper_rows, vision_rows


def season(*, vision: bool = True, calipers: bool = True, growth: bool = True):
    cal = caliper_rows(READINGS)
    sizes, tracks = vision_rows(cal)
    frames: dict[str, pd.DataFrame] = {}
    parts = []
    if calipers:
        frames["caliper_measurements"] = cal
        parts.append(fruitlet_growth(cal[["track_id", "tag_id", "day", "diameter_mm"]], "caliper"))
    if vision:
        frames["fruitlet_sizes"], frames["fruitlet_tracks"] = sizes, tracks
        measured = tracks.merge(sizes, on=["day", "capture", "detection_id", "tag_id"])
        measured = measured[measured.in_cluster][["track_id", "tag_id", "day", "diameter_mm"]]
        parts.append(fruitlet_growth(measured, "vision"))
    if growth and parts:
        frames["fruitlet_growth"] = pd.concat(parts, ignore_index=True)
        frames["growth_summary"] = pd.concat([growth_summary(p) for p in parts], ignore_index=True)
    return report_data(**frames)


def png_chunks(png: bytes) -> list[tuple[bytes, bytes]]:
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    chunks, at = [], 8
    while at < len(png):
        (length,) = struct.unpack(">I", png[at : at + 4])
        kind, body = png[at + 4 : at + 8], png[at + 8 : at + 8 + length]
        (crc,) = struct.unpack(">I", png[at + 8 + length : at + 12 + length])
        assert zlib.crc32(kind + body) == crc
        chunks.append((kind, body))
        at += 12 + length
    return chunks


def png_size(png: bytes) -> tuple[int, int]:
    kind, body = png_chunks(png)[0]
    assert kind == b"IHDR"
    return struct.unpack(">II", body[:8])


# ----------------------------------------------------------------------------- the line fit


def test_line_fit_exact_line():
    x = np.array([4.0, 5.0, 6.5, 9.0])
    fit = line_fit(x, 2.0 * x + 1.0)
    assert fit.slope == pytest.approx(2.0) and fit.intercept == pytest.approx(1.0)
    assert fit.r2 == pytest.approx(1.0) and fit.n == 4


def test_line_fit_analytic_residuals():
    # mean x 1.5, mean y 2.5, Sxy = 4, Sxx = 5, Syy = 5: slope 0.8, intercept 1.3, R² = 16/25
    fit = line_fit([0, 1, 2, 3], [1, 3, 2, 4])
    assert fit.slope == pytest.approx(0.8)
    assert fit.intercept == pytest.approx(1.3)
    assert fit.r2 == pytest.approx(0.64)


def test_line_fit_undetermined():
    assert line_fit([5.0], [6.0]) is None
    assert line_fit([5.0, 5.0, 5.0], [6.0, 7.0, 8.0]) is None
    assert line_fit([1.0, np.nan, 3.0], [1.0, 2.0, np.nan]) is None
    flat = line_fit([1.0, 2.0, 3.0], [4.0, 4.0, 4.0])
    assert flat.slope == pytest.approx(0.0) and np.isnan(flat.r2)


# ----------------------------------------------------------------------------- tables


def test_cluster_day_means_pair_clusters_not_fruit():
    data = season()
    pairs = cluster_day_means(data)
    # 2 tags x 3 days, tag 7 has 2 fruit on the last day; neighbours (50 mm) never count
    assert len(pairs) == 6
    assert (pairs.vision_mm < 20).all()
    np.testing.assert_allclose(pairs.vision_mm, SLOPE * pairs.caliper_mm + INTERCEPT)
    last7 = pairs[(pairs.tag_id == 7) & (pairs.day == D3)].iloc[0]
    assert last7.caliper_mm == pytest.approx(7.75) and last7.n_vision == 2
    errors = cluster_day_errors(pairs)
    assert list(errors.day) == [D1, D2, D3]
    day1 = pairs[pairs.day == D1]
    mae = np.mean(np.abs(day1.vision_mm - day1.caliper_mm))
    assert errors.loc[0, "mae_mm"] == pytest.approx(mae)


def test_size_statistics_per_day_and_source():
    stats = size_statistics(season())
    caliper_d1 = stats[(stats.day == D1) & (stats.source == "caliper")].iloc[0]
    values = [5.0, 5.5, 4.8, 6.0, 6.2, 5.9]
    assert caliper_d1.n == 6
    assert caliper_d1.mean_mm == pytest.approx(np.mean(values))
    assert caliper_d1.median_mm == pytest.approx(np.median(values))
    assert caliper_d1.std_mm == pytest.approx(np.std(values, ddof=1))
    assert list(stats[stats.day == D1].source) == ["vision", "caliper"]


def test_abscise_table_is_the_summary_side_by_side():
    data = season()
    table = abscise_table(data.growth_summary)
    assert len(table) == 3  # every pair of 3 days
    for row in table.itertuples():
        for source in ("vision", "caliper"):
            summary = data.growth_summary
            match = summary[
                (summary.source == source)
                & (summary.start_day == row.start_day)
                & (summary.end_day == row.end_day)
            ].iloc[0]
            assert getattr(row, f"{source}_percent") == pytest.approx(match.abscise_percent)
            assert getattr(row, f"{source}_mfg_mm") == pytest.approx(match.mfg_mm)
            corrected = getattr(row, f"{source}_percent_corrected")
            if pd.isna(match.abscise_percent_corrected):  # this small season: too few tracks
                assert np.isnan(corrected)
            else:
                assert corrected == pytest.approx(match.abscise_percent_corrected)
            for end in ("low", "high"):
                value, stored = getattr(row, f"{source}_percent_{end}"), match[f"abscise_percent_{end}"]
                assert np.isnan(value) if pd.isna(stored) else value == pytest.approx(stored)
        # vision growths are SLOPE x the caliper ones: the same fruit fall below 50 % of the MFG
        assert row.vision_percent == pytest.approx(row.caliper_percent)
        assert row.difference_points == pytest.approx(0.0)


def test_cluster_table_counts_and_abscise():
    table = cluster_table(season())
    assert list(zip(table.source, table.tag_id, strict=True)) == [
        ("vision", 7),
        ("vision", 9),
        ("caliper", 7),
        ("caliper", 9),
    ]
    caliper7 = table[(table.source == "caliper") & (table.tag_id == 7)].iloc[0]
    assert caliper7.days_seen == 3
    assert caliper7[f"n {D1}"] == 3 and caliper7[f"n {D3}"] == 2
    assert caliper7[f"mean mm {D3}"] == pytest.approx(7.75)
    assert caliper7.abscise_pair == f"{D1}→{D3}"
    # over D1→D3: growths 2.5 (a), 2.5 (b), 2.9 (x), 2.4 (y), 0.2 (z); MFG = 2.9; z abscises
    caliper9 = table[(table.source == "caliper") & (table.tag_id == 9)].iloc[0]
    assert (caliper7.predicted_abscise, caliper7.kept) == (0, 2)
    assert (caliper9.predicted_abscise, caliper9.kept) == (1, 3)
    vision7 = table[(table.source == "vision") & (table.tag_id == 7)].iloc[0]
    assert vision7[f"n {D1}"] == 3  # tracks, not the neighbour


def test_cluster_table_without_tracks_counts_detections_per_capture():
    cal = caliper_rows(READINGS)
    sizes, _ = vision_rows(cal)
    twice = pd.concat([sizes, sizes.assign(capture=sizes.capture + "b")])  # each cluster photographed twice
    table = cluster_table(report_data(fruitlet_sizes=twice))
    assert table[f"n {D1}"].tolist() == [3, 3]
    assert table["predicted_abscise"].isna().all()


# ----------------------------------------------------------------------------- figures


def test_figures_are_valid_deterministic_pngs():
    data = season()
    figures = all_figures(data)
    names = [f.name for f in figures]
    assert names == ["sizes", "fit", f"growth_{D1}_{D2}", f"growth_{D1}_{D3}", f"growth_{D2}_{D3}", "abscise"]
    for figure in figures:
        assert figure.png is not None, figure.name
        width, height = png_size(figure.png)
        assert 300 <= width <= 2000 and 200 <= height <= 1200, (figure.name, width, height)
        assert 5_000 < len(figure.png) < 500_000
        kinds = {kind for kind, _ in png_chunks(figure.png)}
        assert not kinds & {b"tEXt", b"iTXt", b"zTXt", b"tIME"}, figure.name
        assert figure.filename == f"report_{figure.name}.png"
    again = all_figures(season())
    assert [f.png for f in again] == [f.png for f in figures]


def test_fit_figure_reports_the_line():
    figure = measured_vs_reference_figure(season())
    assert figure.stats["slope"] == pytest.approx(SLOPE)
    assert figure.stats["intercept"] == pytest.approx(INTERCEPT)
    assert figure.stats["r2"] == pytest.approx(1.0)
    assert figure.stats["n"] == 6
    assert "per-cluster-mean" in figure.caption


def test_growth_figures_use_the_summary_mfg():
    data = season()
    figures = {f.name: f for f in growth_figures(data)}
    summary = data.growth_summary
    row = summary[(summary.source == "caliper") & (summary.start_day == D1) & (summary.end_day == D3)].iloc[0]
    stats = figures[f"growth_{D1}_{D3}"].stats
    assert stats["caliper_mfg_mm"] == pytest.approx(row.mfg_mm)
    assert stats["caliper_n"] == row.n_fruitlets


@pytest.mark.parametrize(
    "kwargs",
    [{"vision": False, "calipers": False}, {"growth": False}, {"vision": False}, {"calipers": False}],
)
def test_missing_data_gives_notes_not_errors(kwargs):
    data = season(**kwargs)
    figures = all_figures(data)
    for figure in figures:
        assert figure.png is not None or figure.note.startswith("No data"), figure.name
    by_name = {f.name: f for f in figures}
    if not kwargs.get("growth", True) or (
        not kwargs.get("vision", True) and not kwargs.get("calipers", True)
    ):
        assert by_name["growth"].png is None and by_name["abscise"].png is None
    if kwargs == {"vision": False}:
        assert by_name["fit"].png is None and "no in-cluster vision sizes" in by_name["fit"].note
        assert by_name["sizes"].png is not None and "No vision sizes" in by_name["sizes"].note
        assert abscise_figure(data).note.startswith("No vision abscise percent")


def test_empty_everything():
    data = report_data()
    assert size_distribution_figure(data).png is None
    assert cluster_table(data).empty and abscise_table(data.growth_summary).empty
    assert size_statistics(data).empty and cluster_day_means(data).empty


def test_abscise_figure_draws_the_sampling_interval():
    data = season()
    assert data.growth_summary["abscise_percent_low"].isna().all()  # 6 fruit: too few for one
    summary = data.growth_summary.copy()
    summary["abscise_percent_low"] = (summary["abscise_percent"] - 10).clip(lower=0)
    summary["abscise_percent_high"] = summary["abscise_percent"] + 15
    with_interval = dataclasses.replace(data, growth_summary=summary)
    plain, whiskers = abscise_figure(data), abscise_figure(with_interval)
    assert plain.png is not None and whiskers.png is not None and plain.png != whiskers.png
    assert "sampling interval" in whiskers.caption
