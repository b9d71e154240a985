"""The season report through Dagster: the asset on a simulated caliper season plus vision rows,
the daily schedule inside the thinning window, and `smallcrop report`."""

from __future__ import annotations

import datetime as dt

import dagster as dg
import pandas as pd
import pytest

from smallcrop_pipelines.assets.growth import GROWTH_ASSETS, fruitlet_growth, growth_summary
from smallcrop_pipelines.assets.report import (
    REPORT_ASSETS,
    REPORT_JOB_ASSETS,
    build_report_schedule,
    parse_thinning_window,
    report_schedule_settings,
    season_report,
)
from smallcrop_pipelines.cli import main
from smallcrop_pipelines.resources.growth import GrowthSettings
from smallcrop_pipelines.resources.stores import stores_for_out
from smallcrop_pipelines.runner import open_instance, run_calipers
from smallcrop_pipelines.sim.calipers import simulate_caliper_season
from smallcrop_pipelines.storage.tables import TableStore
from tests.report.conftest import INTERCEPT, SLOPE, vision_rows

UTC = dt.UTC


@pytest.fixture(scope="module")
def season_out(tmp_path_factory):
    """OUT with a simulated caliper season run through Dagster, and vision sizes and tracks that
    mirror it (vision = SLOPE · caliper + INTERCEPT per fruit) written with the TableStore."""
    root = tmp_path_factory.mktemp("season")
    out = root / "out"
    csv = root / "calipers.csv"
    simulate_caliper_season(csv, seed=3, n_tags=4)
    assert run_calipers(csv, out).success
    tables = TableStore(out / "smallcrop.duckdb")
    calipers = tables.read("caliper_measurements")
    calipers["day"] = pd.to_datetime(calipers["day"]).dt.date
    sizes, tracks = vision_rows(calipers)
    for capture, rows in sizes.groupby("capture"):
        key = {"day": rows["day"].iloc[0], "capture": capture}
        tables.replace_partition("fruitlet_sizes", rows, key=key)
        tables.replace_partition("fruitlet_tracks", tracks[tracks.capture == capture], key=key)
    return out


def test_season_report_asset_writes_the_page_and_metadata(season_out):
    out = season_out
    result = dg.materialize(
        [fruitlet_growth, growth_summary, season_report],
        resources={**stores_for_out(out), "growth": GrowthSettings()},
        instance=open_instance(out),
    )
    assert result.success
    page = (out / "report.html").read_text(encoding="utf-8")
    metadata = result.asset_materializations_for_node("season_report")[0].metadata
    files = metadata["figure_files"].value
    assert (
        files[0] == "report_sizes.png" and files[1] == "report_fit.png" and files[-1] == "report_abscise.png"
    )
    assert len(files) == metadata["figures"].value == 2 + 3 + 1  # 3 day pairs
    for name in files:
        assert f'src="{name}"' in page and (out / name).is_file()
    assert metadata["path"].value == str(out / "report.html")
    assert metadata["figure_sizes"].value.startswith(
        "![Fruitlet size distribution per day](data:image/png;base64,"
    )
    assert metadata["fit_slope"].value == pytest.approx(SLOPE)
    assert metadata["fit_intercept_mm"].value == pytest.approx(INTERCEPT)
    assert metadata["fit_r2"].value == pytest.approx(1.0)
    assert metadata["clusters"].value == 4
    assert metadata["no_data"].value == []
    assert set(metadata["sources"].value) == {
        "fruitlet_sizes", "fruitlet_tracks", "caliper_measurements", "fruitlet_growth", "growth_summary",
    }  # fmt: skip
    # vision and caliper side by side, equal here (vision growths are SLOPE x the caliper ones)
    summary = TableStore(out / "smallcrop.duckdb").read("growth_summary")
    pivot = summary.pivot_table(index=["start_day", "end_day"], columns="source", values="abscise_percent")
    assert list(pivot["vision"].round(6)) == list(pivot["caliper"].round(6))
    assert "| vision_percent | caliper_percent |" in metadata["abscise"].value


def test_smallcrop_report_command(season_out, tmp_path, capsys):
    assert main(["report", "--out", str(season_out)]) == 0
    printed = capsys.readouterr().out
    assert f"wrote {season_out / 'report.html'}" in printed and "6 figure(s)" in printed
    # no tables at all: a one-line reason, nothing created
    empty = tmp_path / "empty"
    assert main(["report", "--out", str(empty)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no result tables" in err
    assert not empty.exists()


def test_report_job_and_schedule_load_in_definitions(tmp_path):
    job = dg.define_asset_job("report", selection=dg.AssetSelection.assets(*REPORT_JOB_ASSETS))
    schedule = build_report_schedule(job, environ={})
    defs = dg.Definitions(
        assets=[*GROWTH_ASSETS, *REPORT_ASSETS],
        jobs=[job],
        schedules=[schedule],
        resources={**stores_for_out(tmp_path), "growth": GrowthSettings()},
    )
    dg.Definitions.validate_loadable(defs)
    loaded = defs.resolve_schedule_def("season_report_daily")
    assert loaded.cron_schedule == "0 6 * * *" and loaded.execution_timezone == "UTC"


def _tick(schedule: dg.ScheduleDefinition, when: dt.datetime):
    return schedule.evaluate_tick(dg.build_schedule_context(scheduled_execution_time=when))


def test_schedule_runs_inside_the_window_and_skips_outside():
    job = dg.define_asset_job("report", selection=dg.AssetSelection.assets(*REPORT_JOB_ASSETS))
    schedule = build_report_schedule(
        job, environ={"SMALLCROP_THINNING_WINDOW": "05-01:06-30", "SMALLCROP_REPORT_HOUR": "7"}
    )
    assert schedule.cron_schedule == "0 7 * * *"
    inside = _tick(schedule, dt.datetime(2024, 5, 10, 7, tzinfo=UTC))
    assert [r.run_key for r in inside.run_requests] == ["season_report-2024-05-10"]
    for edge in (dt.datetime(2024, 5, 1, 7, tzinfo=UTC), dt.datetime(2024, 6, 30, 7, tzinfo=UTC)):
        assert len(_tick(schedule, edge).run_requests) == 1
    outside = _tick(schedule, dt.datetime(2024, 7, 1, 7, tzinfo=UTC))
    assert not outside.run_requests
    assert "2024-07-01 is outside the thinning window 05-01:06-30" in outside.skip_message


def test_schedule_window_wraps_and_uses_its_timezone():
    job = dg.define_asset_job("report", selection=dg.AssetSelection.assets(*REPORT_JOB_ASSETS))
    schedule = build_report_schedule(
        job, window="12-01:01-15", hour=5, timezone="Pacific/Auckland", environ={}
    )
    assert schedule.execution_timezone == "Pacific/Auckland"
    # 2024-11-30 20:00 UTC is 2024-12-01 09:00 in Auckland: inside
    assert len(_tick(schedule, dt.datetime(2024, 11, 30, 20, tzinfo=UTC)).run_requests) == 1
    assert len(_tick(schedule, dt.datetime(2025, 1, 10, 0, tzinfo=UTC)).run_requests) == 1
    assert not _tick(schedule, dt.datetime(2025, 2, 1, 0, tzinfo=UTC)).run_requests


@pytest.mark.parametrize(
    ("environ", "message"),
    [
        ({"SMALLCROP_THINNING_WINDOW": "5-1:6-30"}, "SMALLCROP_THINNING_WINDOW: must be MM-DD:MM-DD"),
        ({"SMALLCROP_THINNING_WINDOW": "05-01-06-30"}, "SMALLCROP_THINNING_WINDOW: must be MM-DD:MM-DD"),
        ({"SMALLCROP_THINNING_WINDOW": "13-01:06-30"}, "'13-01' is not a day of the year"),
        ({"SMALLCROP_THINNING_WINDOW": "05-01:02-30"}, "'02-30' is not a day of the year"),
        (
            {"SMALLCROP_REPORT_HOUR": "24"},
            "SMALLCROP_REPORT_HOUR: must be an hour of the day, 0 to 23 (got '24')",
        ),
        ({"SMALLCROP_REPORT_HOUR": "six"}, "SMALLCROP_REPORT_HOUR: must be an hour"),
        (
            {"SMALLCROP_REPORT_TIMEZONE": "Mars/Olympus"},
            "SMALLCROP_REPORT_TIMEZONE: must be an IANA time zone",
        ),
    ],
)
def test_bad_schedule_settings_are_clear_errors(environ, message):
    with pytest.raises(ValueError) as err:
        report_schedule_settings(environ)
    assert message in str(err.value)


def test_default_settings_and_leap_day():
    settings = report_schedule_settings({})
    assert (str(settings.window), settings.hour, settings.timezone) == ("05-01:06-30", 6, "UTC")
    assert parse_thinning_window("02-29:03-01").contains(dt.date(2024, 2, 29))


def test_run_report_uses_the_wired_report_job_when_there_is_one(tmp_path, monkeypatch):
    import smallcrop_pipelines.definitions as definitions
    from smallcrop_pipelines.runner import report_definitions

    job = dg.define_asset_job("report", selection=dg.AssetSelection.assets(*REPORT_JOB_ASSETS))
    wired = dg.Definitions(
        assets=[*GROWTH_ASSETS, *REPORT_ASSETS], jobs=[job], resources=stores_for_out(tmp_path)
    )
    monkeypatch.setattr(definitions, "build_definitions", lambda *args, **kwargs: wired)
    assert report_definitions(tmp_path) == (wired, "report")
