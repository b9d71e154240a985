"""The report page and its writing: every figure named, tables shown, notes for missing data."""

from __future__ import annotations

import os
import re
from html.parser import HTMLParser

import pytest

from smallcrop_pipelines.report import html as report_html
from smallcrop_pipelines.report.data import report_data
from smallcrop_pipelines.report.html import render_html, write_report
from smallcrop_pipelines.report.tables import abscise_table
from tests.report.conftest import D1, D3, READINGS, caliper_rows
from tests.report.test_figures import season


class Tables(HTMLParser):
    """``{table id: [[cell text, ...], ...]}`` (header row first) and every ``img src``."""

    def __init__(self, text: str):
        super().__init__()
        self.tables: dict[str, list[list[str]]] = {}
        self.images: list[str] = []
        self.nodata: list[str] = []
        self._table = self._row = self._cell = None
        self._p = None
        self.feed(text)

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "table":
            self._table = attrs.get("id", "")
            self.tables[self._table] = []
        elif tag == "tr" and self._table is not None:
            self._row = []
        elif tag in ("td", "th") and self._row is not None:
            self._cell = ""
        elif tag == "img":
            self.images.append(attrs["src"])
        elif tag == "p" and attrs.get("class") == "nodata":
            self._p = ""

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None:
            self._row.append(self._cell)
            self._cell = None
        elif tag == "tr" and self._row is not None:
            self.tables[self._table].append(self._row)
            self._row = None
        elif tag == "table":
            self._table = None
        elif tag == "p" and self._p is not None:
            self.nodata.append(self._p)
            self._p = None

    def handle_data(self, data):
        if self._cell is not None:
            self._cell += data
        if self._p is not None:
            self._p += data


def test_page_names_every_figure_and_writes_it(tmp_path):
    data = season()
    result = write_report(tmp_path / "out", data)
    page = (tmp_path / "out" / "report.html").read_text(encoding="utf-8")
    parsed = Tables(page)
    drawn = [f.filename for f in result.figures if f.png is not None]
    assert parsed.images == drawn and len(drawn) == 6
    for name in drawn:
        assert (tmp_path / "out" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted(
        [*drawn, "report.html"]
    )  # no temp files
    assert result.html == str(tmp_path / "out" / "report.html")
    assert parsed.nodata == [] and result.notes == []
    assert "per-cluster-mean comparison" in page
    assert re.search(r"slope 1\.100, intercept 0\.200 mm, R² = 1\.000, over n = 6 cluster-days", page)
    assert f"{D1.isoformat()}, " in page and "Clusters</dt><dd>2<" in page
    assert "caliper readings (caliper_measurements) — 17 rows" in page


def test_per_cluster_table_in_the_page(tmp_path):
    parsed = Tables(render_html(season()))
    rows = parsed.tables["clusters"]
    header = rows[0]
    assert header[:3] == ["source", "tag_id", "days_seen"]
    assert f"n {D1.isoformat()}" in header and f"mean mm {D3.isoformat()}" in header
    assert header[-3:] == ["abscise_pair", "predicted_abscise", "kept"]
    body = {(r[0], r[1]): dict(zip(header, r, strict=True)) for r in rows[1:]}
    assert set(body) == {("vision", "7"), ("vision", "9"), ("caliper", "7"), ("caliper", "9")}
    assert body[("caliper", "7")][f"mean mm {D3.isoformat()}"] == "7.75"
    assert body[("caliper", "9")]["predicted_abscise"] == "1"


def test_abscise_percentages_shown_equal_the_table(tmp_path):
    data = season()
    table = abscise_table(data.growth_summary)
    rows = Tables(render_html(data)).tables["abscise"]
    header = rows[0]
    assert len(rows) == 1 + len(table)
    for shown, row in zip(rows[1:], table.itertuples(), strict=True):
        cells = dict(zip(header, shown, strict=True))
        assert cells["start_day"] == row.start_day.isoformat()
        assert cells["vision AP (%)"] == f"{row.vision_percent:.1f}"
        assert cells["caliper AP (%)"] == f"{row.caliper_percent:.1f}"
        assert float(cells["caliper AP (%)"]) == pytest.approx(row.caliper_percent, abs=0.05)
        assert cells["caliper MFG (mm)"] == f"{row.caliper_mfg_mm:.2f}"


def test_missing_sources_give_no_data_notes(tmp_path):
    only_calipers = report_data(caliper_measurements=caliper_rows(READINGS))
    write_report(tmp_path / "a", only_calipers)
    parsed = Tables((tmp_path / "a" / "report.html").read_text(encoding="utf-8"))
    assert any("no in-cluster vision sizes" in n for n in parsed.nodata)  # the fit
    assert any("No vision sizes" in n for n in parsed.nodata)  # the size figure, partial
    assert any("no kept growths" in n for n in parsed.nodata)
    assert any("no abscise percent" in n for n in parsed.nodata)
    assert parsed.images == ["report_sizes.png"]

    nothing = Tables(render_html(report_data()))
    assert nothing.images == []
    assert any("none of the report's tables has rows" in n for n in nothing.nodata)
    assert any("no cluster has vision sizes" in n for n in nothing.nodata)


def test_rewrite_is_atomic_and_drops_stale_figures(tmp_path, monkeypatch):
    out = tmp_path / "out"
    write_report(out, season())
    old_page = (out / "report.html").read_bytes()
    # a failure while moving the new page into place leaves the old page whole
    real_replace = os.replace

    def failing(src, dst):
        if str(dst).endswith("report.html"):
            raise OSError("disk full")
        return real_replace(src, dst)

    monkeypatch.setattr(report_html.os, "replace", failing)
    with pytest.raises(OSError, match="disk full"):
        write_report(out, report_data(caliper_measurements=caliper_rows(READINGS)))
    assert (out / "report.html").read_bytes() == old_page
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # the temporary file is gone
    monkeypatch.setattr(report_html.os, "replace", real_replace)
    # a report without growth drops the growth figures of the earlier one
    write_report(out, report_data(caliper_measurements=caliper_rows(READINGS)))
    assert sorted(p.name for p in out.iterdir()) == ["report.html", "report_sizes.png"]


def test_the_page_says_where_each_growth_noise_came_from():
    import dataclasses

    data = season()
    page = render_html(data)  # a small three-day season: too few tracks for an estimate
    assert "vision: none (fewer than three capture days" in page and "caliper: none" in page
    summary = data.growth_summary.copy()
    vision = summary["source"] == "vision"
    summary.loc[vision, "growth_noise_mm"] = 0.18
    summary.loc[vision, "growth_noise_from"] = "configured"
    summary.loc[~vision, "growth_noise_mm"] = 0.052
    summary.loc[~vision, "growth_noise_from"] = "season"
    page = render_html(dataclasses.replace(data, growth_summary=summary))
    assert "vision 0.180 mm (configured in the resource preset)" in page
    assert "caliper 0.052 mm (the season&#x27;s own tracks)" in page
