"""The growth assets through Dagster: caliper import and the vision join, side by side."""

import datetime as dt

import dagster as dg
import pandas as pd
import pytest

from smallcrop_pipelines.assets.growth import fruitlet_growth, growth_summary
from smallcrop_pipelines.cli import main
from smallcrop_pipelines.resources.growth import GrowthSettings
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
        [fruitlet_growth, growth_summary],
        resources={**stores_for_out(out), "growth": GrowthSettings()},
        instance=open_instance(out),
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


def two_day_calipers(path, n=30):
    """30 fruit measured on two days: 25 growing 0.8–1.3 mm, 5 slow ones 0.1–0.3 mm."""
    lines = ["day,tag_id,fruit,diameter_mm"]
    for i in range(n):
        growth = 0.1 + 0.05 * (i % 5) if i < 5 else 0.8 + 0.02 * i
        lines += [f"{D1},7,f{i},5.0", f"{D2},7,f{i},{5.0 + growth:.2f}"]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_a_presets_growth_noise_fills_the_corrected_percent_of_a_two_day_season(tmp_path, monkeypatch):
    """The ``growth`` resource of a preset (``resources/<env>.yaml``) gives the caliper source a
    noise; the ``calipers`` job and the ``report`` job (which recomputes the growth tables) both use
    it; a setting that is no noise fails the run with its name and loses nothing stored, and one
    that is not a number is refused before any run."""
    from smallcrop_pipelines import definitions

    presets = tmp_path / "presets"
    presets.mkdir()
    (presets / "twoday.yaml").write_text(
        "growth:\n  kind: greene\n  config:\n    growth_noise_mm: {caliper: 0.15}\n"
    )
    (presets / "typo.yaml").write_text(
        "growth:\n  kind: greene\n  config:\n    growth_noise_mm: {calipers: 0.15}\n"
    )
    (presets / "text.yaml").write_text(
        "growth:\n  kind: greene\n  config:\n    growth_noise_mm: {vision: abc}\n"
    )
    monkeypatch.setattr(definitions, "PRESETS_DIR", presets)
    csv = two_day_calipers(tmp_path / "calipers.csv")
    out = tmp_path / "out"
    assert main(["run", "calipers", "--csv", str(csv), "--out", str(out)]) == 0  # the local preset: none
    tables = TableStore(out / "smallcrop.duckdb")
    row = tables.read("growth_summary", where={"source": "caliper"}).iloc[0]
    assert pd.isna(row["growth_noise_mm"]) and pd.isna(row["abscise_percent_corrected"])
    assert row["abscise_percent"] == pytest.approx(100 * 5 / 30)

    from smallcrop_pipelines.runner import run_calipers, run_report

    assert run_calipers(csv, out, env="twoday").success
    row = TableStore(out / "smallcrop.duckdb").read("growth_summary", where={"source": "caliper"}).iloc[0]
    assert row["growth_noise_mm"] == pytest.approx(0.15) and row["growth_noise_from"] == "configured"
    assert row["abscise_percent_corrected"] == pytest.approx(row["abscise_percent"], abs=0.01)  # well apart
    assert run_report(out, env="twoday").success  # recomputes the growth tables with the same setting
    assert "caliper 0.150 mm (configured in the resource preset)" in (out / "report.html").read_text(
        encoding="utf-8"
    )
    again = TableStore(out / "smallcrop.duckdb").read("growth_summary", where={"source": "caliper"}).iloc[0]
    assert again["abscise_percent_corrected"] == pytest.approx(row["abscise_percent_corrected"])
    assert len(TableStore(out / "smallcrop.duckdb").read("growth_summary")) == 1  # replaced, not added

    with pytest.raises(
        ValueError, match=r"resource preset: growth.config \(greene\) is not valid(.|\n)*growth_noise_mm"
    ):
        run_calipers(csv, out, env="text")  # refused when the definitions are built, before any run
    result = run_calipers(csv, out, env="typo")
    assert not result.success
    failure = next(e for e in result.all_events if e.is_step_failure)
    assert "growth.config.growth_noise_mm.calipers" in str(failure.step_failure_data.error)
    kept = TableStore(out / "smallcrop.duckdb").read("growth_summary", where={"source": "caliper"}).iloc[0]
    assert kept["abscise_percent_corrected"] == pytest.approx(
        row["abscise_percent_corrected"]
    )  # nothing lost


@pytest.mark.parametrize(
    ("setting", "message"),
    [
        ({"vison": 0.2}, "unknown source 'vison'"),
        ({"vision": -0.1}, "is not a growth noise"),
        ({"vision": 5.0}, "is not a growth noise"),
        ({"vision": float("nan")}, "finite number"),
    ],
)
def test_growth_settings_refuse_what_is_no_growth_noise(setting, message):
    with pytest.raises(ValueError, match=message) as caught:
        GrowthSettings(growth_noise_mm=setting).fallback_noise()
    assert "growth.config.growth_noise_mm." in str(caught.value)
    assert GrowthSettings(growth_noise_mm={"vision": 0.2, "caliper": 0}).fallback_noise() == {
        "vision": 0.2,
        "caliper": 0.0,
    }
