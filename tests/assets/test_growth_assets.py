"""The growth assets through Dagster: caliper import and the vision join, side by side."""

import datetime as dt

import dagster as dg
import pandas as pd
import pytest

from smallcrop_pipelines.assets.growth import fruitlet_growth, growth_summary
from smallcrop_pipelines.cli import main
from smallcrop_pipelines.resources.stores import stores_for_out
from smallcrop_pipelines.runner import open_instance
from smallcrop_pipelines.storage.tables import TableStore

D1, D2, D3 = dt.date(2024, 5, 1), dt.date(2024, 5, 4), dt.date(2024, 5, 8)


def caliper_csv(path, drop_on_d3=("a",)):
    lines = ["day,tag_id,fruit,diameter_mm"]
    for i, fruit in enumerate("abcdefghij"):
        lines.append(f"{D1},7,{fruit},5.0")
        lines.append(f"{D2},7,{fruit},{5.0 + 0.1 * (i + 1):.1f}")  # growths 0.1 .. 1.0 mm
        if fruit not in drop_on_d3:
            lines.append(f"{D3},7,{fruit},{6.0 + 0.1 * (i + 1):.1f}")
    path.write_text("\n".join(lines) + "\n")
    return path


def test_run_calipers_fills_the_growth_tables(tmp_path, capsys):
    out = tmp_path / "out"
    csv = caliper_csv(tmp_path / "calipers.csv")
    assert main(["run", "calipers", "--csv", str(csv), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "MFG 0.95 mm" in printed and "40.0 %" in printed
    tables = TableStore(out / "smallcrop.duckdb")
    summary = tables.read("growth_summary").sort_values(["start_day", "end_day"]).reset_index(drop=True)
    pairs = zip(summary.start_day.dt.date, summary.end_day.dt.date, strict=True)  # DATE reads as datetime64
    assert list(pairs) == [(D1, D2), (D1, D3), (D2, D3)]
    first = summary.iloc[0]
    # top max(1, ceil(0.15 * 10)) = 2 growths: 0.9, 1.0 -> MFG 0.95; below 0.475: 0.1 .. 0.4 -> 40 %
    assert first.source == "caliper" and first.n_fruitlets == 10 and first.n_missing == 0
    assert first.mfg_mm == pytest.approx(0.95) and first.abscise_percent == pytest.approx(40.0)
    assert summary.iloc[2].n_missing == 1 and summary.iloc[2].n_fruitlets == 9
    growth = tables.read("fruitlet_growth")
    assert set(growth.track_id) == {f"7/{f}" for f in "abcdefghij"}
    lost = growth[(growth.track_id == "7/a") & (growth.end_day.dt.date == D3)]
    assert len(lost) == 2 and lost.growth_mm.isna().all() and lost.end_mm.isna().all()

    # a second import replaces the first: no duplicates
    assert main(["run", "calipers", "--csv", str(csv), "--out", str(out)]) == 0
    assert len(tables.read("fruitlet_growth")) == len(growth)
    assert len(tables.read("caliper_measurements")) == 29


def test_bad_caliper_csv_fails_with_row_and_column(tmp_path, capsys):
    csv = caliper_csv(tmp_path / "calipers.csv")
    csv.write_text(csv.read_text().replace(f"{D2},7,c,5.3", f"{D2},7,c,-5.3"))
    out = tmp_path / "out"
    assert main(["run", "calipers", "--csv", str(csv), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "calipers.csv" in err and "diameter_mm" in err
    assert len(TableStore(out / "smallcrop.duckdb").read("fruitlet_growth")) == 0


def test_vision_growth_from_sizes_and_tracks(tmp_path):
    out = tmp_path / "out"
    tables = TableStore(out / "smallcrop.duckdb")
    for day, capture, sizes in ((D1, "c1", [6.0, 7.0, 8.0, 9.0]), (D2, "c1", [6.5, 8.0, 8.1, 11.0])):
        n = len(sizes)
        rows = pd.DataFrame(
            {
                "day": [day] * n,
                "capture": [capture] * n,
                "tag_id": [3] * n,
                "detection_id": list(range(n)),
                "in_cluster": [True, True, True, False],  # the last is a neighbour's fruitlet
                "score": [0.9] * n,
                "u_px": [100.0] * n,
                "v_px": [100.0] * n,
                "major_px": [50.0] * n,
                "minor_px": [40.0] * n,
                "disparity_px": [400.0] * n,
                "diameter_mm": sizes,
            }
        )
        tables.replace_partition("fruitlet_sizes", rows, key={"day": day, "capture": capture})
        tracks = rows[["day", "capture", "detection_id", "tag_id"]].assign(
            track_id=[f"3/{i}" for i in range(n)]
        )
        tables.replace_partition("fruitlet_tracks", tracks, key={"day": day, "capture": capture})
    result = dg.materialize(
        [fruitlet_growth, growth_summary], resources=stores_for_out(out), instance=open_instance(out)
    )
    assert result.success
    growth = tables.read("fruitlet_growth", where={"source": "vision"}).sort_values("track_id")
    assert list(growth.track_id) == ["3/0", "3/1", "3/2"]  # in-cluster only
    assert list(growth.growth_mm.round(6)) == [0.5, 1.0, 0.1]
    summary = tables.read("growth_summary", where={"source": "vision"})
    # n = 3 -> top 1 growth: MFG 1.0; below 0.5: only 0.1 -> 1 of 3
    assert summary.loc[0, "mfg_mm"] == pytest.approx(1.0)
    assert summary.loc[0, "abscise_percent"] == pytest.approx(100 / 3)
    assert len(tables.read("growth_summary", where={"source": "caliper"})) == 0
