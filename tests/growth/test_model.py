"""The Fruitlet Growth Model on tiny hand-computed seasons (CONTRACTS.md §6, thesis §5.3).

Diameters are chosen so that every growth is exact in binary floating point (integers and
halves), so the expected values below are exact, computed by hand in the comments.
"""

from __future__ import annotations

import datetime as dt
import math

import numpy as np
import pandas as pd
import pytest

from smallcrop_pipelines.growth import (
    GROWTH_COLUMNS,
    MEASUREMENT_COLUMNS,
    SUMMARY_COLUMNS,
    fruitlet_growth,
    growth_summary,
    growth_tables,
    median_fastest_growth,
    outlier_mask,
    top_count,
)
from smallcrop_pipelines.storage.schema import validate_rows

D1, D2, D3 = dt.date(2021, 5, 18), dt.date(2021, 5, 21), dt.date(2021, 5, 25)


def frame(rows: list[tuple]) -> pd.DataFrame:
    """Measurements from ``(track_id, tag_id, day, diameter_mm)`` tuples."""
    return pd.DataFrame(rows, columns=list(MEASUREMENT_COLUMNS))


def one_pair(growths: list[float], start_mm: float = 10.0) -> pd.DataFrame:
    """Two days, fruit ``t/i`` growing by ``growths[i]`` from ``start_mm``."""
    rows = []
    for i, g in enumerate(growths):
        rows += [(f"7/{i}", 7, D1, start_mm), (f"7/{i}", 7, D2, start_mm + g)]
    return frame(rows)


def summary_of(growths: list[float]) -> pd.Series:
    growth, summary = growth_tables(one_pair(growths), "vision")
    assert len(summary) == 1
    return summary.iloc[0]


def pair(growth: pd.DataFrame, start: dt.date, end: dt.date) -> pd.DataFrame:
    sub = growth[(growth["start_day"] == start) & (growth["end_day"] == end)]
    return sub.set_index("track_id")


def flags(sub: pd.DataFrame) -> dict[str, object]:
    return {k: (None if v is pd.NA else bool(v)) for k, v in sub["predicted_abscise"].items()}


# --------------------------------------------------------------------------------------------
# The 3-day, 10-fruit season


def three_day_season() -> pd.DataFrame:
    """Fruit i = 1..10 of tag 1: 10 mm on D1, 10 + i on D2, 12 + i on D3.

    D1->D2: growths 1..10. n=10, top ceil(1.5)=2 growths 9, 10 -> MFG 9.5; abscise when
            growth < 4.75: fruits 1, 2, 3, 4 -> 40 %.
    D1->D3: growths 3..12. Top 2: 11, 12 -> MFG 11.5; < 5.75: growths 3, 4, 5 (fruits 1..3) -> 30 %.
    D2->D3: growths all 2 (std 0: no outliers). MFG 2; < 1: none -> 0 %.
    """
    rows = []
    for i in range(1, 11):
        rows += [(f"1/{i}", 1, D1, 10.0), (f"1/{i}", 1, D2, 10.0 + i), (f"1/{i}", 1, D3, 12.0 + i)]
    return frame(rows)


def test_three_day_ten_fruit_season_by_hand():
    growth, summary = growth_tables(three_day_season(), "caliper")
    assert list(growth.columns) == list(GROWTH_COLUMNS)
    assert list(summary.columns) == list(SUMMARY_COLUMNS)
    # every pair of days, 10 fruit each
    assert list(zip(summary["start_day"], summary["end_day"], strict=True)) == [(D1, D2), (D1, D3), (D2, D3)]
    assert len(growth) == 30
    assert summary["n_fruitlets"].tolist() == [10, 10, 10]
    assert summary["n_missing"].tolist() == [0, 0, 0]
    assert summary["n_outliers"].tolist() == [0, 0, 0]
    assert summary["mfg_mm"].tolist() == [9.5, 11.5, 2.0]
    assert summary["abscise_percent"].tolist() == [40.0, 30.0, 0.0]
    assert set(summary["source"]) == {"caliper"} and set(growth["source"]) == {"caliper"}

    p12 = pair(growth, D1, D2)
    assert p12.loc["1/4", ["start_mm", "end_mm", "growth_mm"]].tolist() == [10.0, 14.0, 4.0]
    assert flags(p12) == {f"1/{i}": i <= 4 for i in range(1, 11)}
    assert flags(pair(growth, D1, D3)) == {f"1/{i}": i <= 3 for i in range(1, 11)}
    assert flags(pair(growth, D2, D3)) == {f"1/{i}": False for i in range(1, 11)}
    assert not growth["outlier"].any()
    assert (growth["tag_id"] == 1).all()


def test_every_pair_of_days_not_only_consecutive():
    # 4 days -> 6 pairs; a fruit seen only on D2 appears in D2->D3 and D2->D4 only
    d4 = dt.date(2021, 5, 27)
    rows = [("1/a", 1, d, 8.0 + k) for k, d in enumerate((D1, D2, D3, d4))] + [("1/b", 1, D2, 9.0)]
    growth, summary = growth_tables(frame(rows), "vision")
    assert len(summary) == 6
    assert list(zip(summary["start_day"], summary["end_day"], strict=True)) == [
        (D1, D2),
        (D1, D3),
        (D1, d4),
        (D2, D3),
        (D2, d4),
        (D3, d4),
    ]
    b = growth[growth["track_id"] == "1/b"]
    assert list(zip(b["start_day"], b["end_day"], strict=True)) == [(D2, D3), (D2, d4)]
    assert pair(growth, D1, d4).loc["1/a", "growth_mm"] == 3.0
    assert summary.set_index(["start_day", "end_day"]).loc[(D2, D3), "n_missing"] == 1


# --------------------------------------------------------------------------------------------
# MFG: max(1, ceil(0.15 n))


@pytest.mark.parametrize(("n", "k"), [(0, 0), (1, 1), (6, 1), (7, 2), (20, 3), (21, 4), (40, 6), (100, 15)])
def test_top_count(n, k):
    # 0.15*6 = 0.9 -> 1; 0.15*7 = 1.05 -> 2; 0.15*20 = 3 exactly -> 3 (not 4); 0.15*21 = 3.15 -> 4
    assert top_count(n) == k


@pytest.mark.parametrize("bad", [-1, 1.5, True, "3"])
def test_top_count_rejects(bad):
    with pytest.raises(ValueError, match="non-negative integer"):
        top_count(bad)


@pytest.mark.parametrize(
    ("growths", "mfg", "percent"),
    [
        # n=1: top 1 = the growth itself; 4 < 2 is false -> 0 %
        ([4.0], 4.0, 0.0),
        # n=6: 1..6, top 1 -> 6 (top 2 would give 5.5); < 3: 1, 2 -> 2/6
        ([1.0, 2.0, 3.0, 4.0, 5.0, 6.0], 6.0, 100 * 2 / 6),
        # n=7: 1..7, top 2 -> (6+7)/2 = 6.5 (top 1 would give 7); < 3.25: 1, 2, 3 -> 3/7
        ([float(g) for g in range(1, 8)], 6.5, 100 * 3 / 7),
        # n=20: 1..20, top 3 -> 18, 19, 20 -> 19 (top 4 would give 18.5); < 9.5: 1..9 -> 45 %
        ([float(g) for g in range(1, 21)], 19.0, 45.0),
    ],
)
def test_mfg_rule_at_n(growths, mfg, percent):
    row = summary_of(growths)
    assert row["n_fruitlets"] == len(growths)
    assert row["mfg_mm"] == mfg
    assert row["abscise_percent"] == pytest.approx(percent, abs=1e-12)
    assert median_fastest_growth(growths) == mfg


def test_mfg_is_the_median_not_the_mean_of_the_top():
    # n=20: growths 1..17, 18, 19, 25 (z of 25 is 2.2, kept). Top 3 = 18, 19, 25 -> median 19
    # (their mean would be 20.67); < 9.5: 1..9 -> 45 %
    row = summary_of([float(g) for g in range(1, 18)] + [18.0, 19.0, 25.0])
    assert (row["n_outliers"], row["mfg_mm"], row["abscise_percent"]) == (0, 19.0, 45.0)


def test_mfg_of_unsorted_growths():
    # top ceil(0.15*7)=2 of {5,1,7,3,6,2,4} are 7 and 6
    assert median_fastest_growth([5.0, 1.0, 7.0, 3.0, 6.0, 2.0, 4.0]) == 6.5
    assert median_fastest_growth([]) is None


def test_negative_growth_counts_and_abscises_and_threshold_is_strict():
    # growths -1, 2, 4, 4: n=4, top 1 -> MFG 4, threshold 2: -1 abscises, 2 does not (2 < 2 false)
    growth, summary = growth_tables(one_pair([-1.0, 2.0, 4.0, 4.0]), "vision")
    row = summary.iloc[0]
    assert (row["n_fruitlets"], row["mfg_mm"], row["abscise_percent"]) == (4, 4.0, 25.0)
    assert flags(pair(growth, D1, D2)) == {"7/0": True, "7/1": False, "7/2": False, "7/3": False}
    assert pair(growth, D1, D2).loc["7/0", "growth_mm"] == -1.0


# --------------------------------------------------------------------------------------------
# Z-score outliers


def test_planted_outlier_is_left_out():
    # growths 2 (x10) and 20: n=11, mean = 40/11, deviations -18/11 (x10) and 180/11,
    # population variance = (10*18^2 + 180^2)/11^3 = 35640/1331, so z(20) = (180/11)/sqrt(35640/1331)
    # = sqrt(10) = 3.16 > 3 (one value against n-1 equal ones always has z = sqrt(n-1)).
    # Kept: ten 2s -> MFG 2, none below 1 -> 0 %. Without the rule: top 2 = 20, 2 -> MFG 11 -> 10/11.
    growth, summary = growth_tables(one_pair([2.0] * 10 + [20.0]), "vision")
    row = summary.iloc[0]
    assert (row["n_fruitlets"], row["n_outliers"], row["n_missing"]) == (10, 1, 0)
    assert (row["mfg_mm"], row["abscise_percent"]) == (2.0, 0.0)
    p = pair(growth, D1, D2)
    assert p.loc["7/10", "outlier"] == True  # noqa: E712 (pd.BooleanDtype scalar)
    assert p.loc["7/10", "predicted_abscise"] is pd.NA  # outliers get no prediction
    assert p.loc["7/10", "growth_mm"] == 20.0  # the row keeps its growth
    assert (p.drop(index="7/10")["outlier"] == False).all()  # noqa: E712
    assert flags(p.drop(index="7/10")) == {f"7/{i}": False for i in range(10)}


def test_population_not_sample_std():
    # growths 0, 1 (x9), 5: n=11, mean 14/11, sum of squares (14^2 + 9*3^2 + 41^2)/11^2 = 1958/121.
    # z(5)^2 = (41/11)^2 / var: population var 1958/1331 -> 18491/1958 = 9.44 > 9: outlier;
    # sample var 1958/1210 -> 16810/1958 = 8.59 < 9: kept. So:
    # population (the contract): kept 0, 1 x9 (n=10), top 2 = 1, 1 -> MFG 1, < 0.5: the 0 -> 10 %.
    # sample std would keep all 11: top 2 = 5, 1 -> MFG 3, < 1.5: ten of 11 -> 90.9 %.
    growths = [0.0] + [1.0] * 9 + [5.0]
    assert outlier_mask(growths).tolist() == [False] * 10 + [True]
    row = summary_of(growths)
    assert (row["n_fruitlets"], row["n_outliers"], row["mfg_mm"], row["abscise_percent"]) == (
        10,
        1,
        1.0,
        10.0,
    )


def test_no_outliers_below_three_growths_or_zero_std():
    assert outlier_mask([1.0, 100.0]).tolist() == [False, False]
    assert outlier_mask([5.0] * 12).tolist() == [False] * 12
    row = summary_of([1.0, 100.0])
    # n=2: top 1 -> MFG 100; 1 < 50 -> 50 %
    assert (row["n_fruitlets"], row["n_outliers"], row["mfg_mm"], row["abscise_percent"]) == (
        2,
        0,
        100.0,
        50.0,
    )


def test_ten_equal_and_one_other_is_exactly_three_not_an_outlier():
    # n=10: one value against 9 equal ones has z = sqrt(9) = 3, not > 3
    assert not outlier_mask([2.0] * 9 + [20.0]).any()


# --------------------------------------------------------------------------------------------
# Missing fruit, pairs without growths, averaging


def test_missing_fruit_keeps_row_with_nulls():
    # fruit 10 of the 3-day season not found on D3
    m = three_day_season()
    m = m[~((m["track_id"] == "1/10") & (m["day"] == D3))]
    growth, summary = growth_tables(m, "caliper")
    row = pair(growth, D1, D3).loc["1/10"]
    assert row["start_mm"] == 10.0
    assert row["end_mm"] is pd.NA and row["growth_mm"] is pd.NA
    assert row["predicted_abscise"] is pd.NA and row["outlier"] is pd.NA
    s = summary.set_index(["start_day", "end_day"])
    # D1->D3: growths 3..11, n=9, top ceil(1.35)=2: 10, 11 -> 10.5; < 5.25: 3, 4, 5 -> 3/9
    assert s.loc[(D1, D3), ["n_fruitlets", "n_missing"]].tolist() == [9, 1]
    assert s.loc[(D1, D3), "mfg_mm"] == 10.5
    assert s.loc[(D1, D3), "abscise_percent"] == pytest.approx(100 / 3, abs=1e-12)
    assert s.loc[(D2, D3), ["n_fruitlets", "n_missing"]].tolist() == [9, 1]
    assert s.loc[(D1, D2), ["n_fruitlets", "n_missing", "mfg_mm"]].tolist() == [10, 0, 9.5]
    # no row for a fruit on a start day it was not measured: fruit 10 has no D3 start rows anyway
    assert len(growth) == 30


def test_pair_without_any_fruit_on_both_days():
    growth, summary = growth_tables(frame([("1/a", 1, D1, 8.0), ("1/b", 1, D2, 9.0)]), "vision")
    assert len(growth) == 1 and growth.iloc[0]["track_id"] == "1/a"
    row = summary.iloc[0]
    assert (row["start_day"], row["end_day"]) == (D1, D2)
    assert (row["n_fruitlets"], row["n_missing"], row["n_outliers"]) == (0, 1, 0)
    assert row["mfg_mm"] is pd.NA and row["abscise_percent"] is pd.NA
    validate_rows("growth_summary", summary)


def test_several_measurements_per_day_are_averaged():
    rows = [
        ("2/a", 2, D1, 9.0),
        ("2/a", 2, D1, 11.0),
        ("2/a", 2, D2, 12.0),
        ("2/a", 2, D2, 14.0),  # 10 -> 13
        ("2/b", 2, D1, 10.0),
        ("2/b", 2, D2, 11.0),
        ("2/b", 2, D2, float("nan")),  # a NaN diameter is "not measured", not averaged in
    ]
    growth, summary = growth_tables(frame(rows), "vision")
    p = pair(growth, D1, D2)
    assert p.loc["2/a", ["start_mm", "end_mm", "growth_mm"]].tolist() == [10.0, 13.0, 3.0]
    assert p.loc["2/b", "growth_mm"] == 1.0
    # one row and one growth per fruit, not per measurement: n=2, top 1 -> 3; 1 < 1.5 -> 50 %
    assert len(growth) == 2
    assert summary.iloc[0][["n_fruitlets", "mfg_mm", "abscise_percent"]].tolist() == [2, 3.0, 50.0]


def test_empty_input():
    growth, summary = growth_tables(frame([]), "caliper")
    assert list(growth.columns) == list(GROWTH_COLUMNS) and len(growth) == 0
    assert list(summary.columns) == list(SUMMARY_COLUMNS) and len(summary) == 0
    validate_rows("fruitlet_growth", growth)
    validate_rows("growth_summary", summary)


def test_sources_are_summarised_apart():
    vision = fruitlet_growth(one_pair([1.0, 2.0]), "vision")
    caliper = fruitlet_growth(one_pair([4.0, 4.0, 4.0]), "caliper")
    summary = growth_summary(pd.concat([vision, caliper], ignore_index=True))
    assert summary["source"].tolist() == ["caliper", "vision"]
    assert summary["n_fruitlets"].tolist() == [3, 2]
    assert summary["mfg_mm"].tolist() == [4.0, 2.0]


# --------------------------------------------------------------------------------------------
# Types and input checks


def test_types_fit_the_contract_tables():
    growth, summary = growth_tables(three_day_season(), "caliper")
    validate_rows("fruitlet_growth", growth)
    validate_rows("growth_summary", summary)
    assert all(type(d) is dt.date for d in growth["start_day"]) and all(
        type(d) is dt.date for d in summary["end_day"]
    )
    assert growth["tag_id"].dtype == np.int64 and summary["n_fruitlets"].dtype == np.int64
    assert str(growth["predicted_abscise"].dtype) == "boolean"


def test_datetime_days_are_taken_as_dates():
    m = three_day_season()
    m["day"] = pd.to_datetime(m["day"])  # as the table store returns DATE columns
    growth, summary = growth_tables(m, "vision")
    assert summary["start_day"].tolist() == [D1, D1, D2]
    assert summary["mfg_mm"].tolist() == [9.5, 11.5, 2.0]


def test_summary_of_rows_read_back_from_duckdb(tmp_path):
    from smallcrop_pipelines.storage.tables import TableStore

    m = three_day_season()
    m = m[~((m["track_id"] == "1/10") & (m["day"] == D3))]
    growth, summary = growth_tables(m, "caliper")
    store = TableStore(tmp_path / "smallcrop.duckdb")
    store.replace_partition("fruitlet_growth", growth, {"source": "caliper"})
    store.replace_partition("growth_summary", summary, {"source": "caliper"})
    counts = store.query(
        "SELECT count(*) AS n, count(growth_mm) AS g, count(predicted_abscise) AS p, "
        "count(*) FILTER (WHERE isnan(growth_mm)) AS nan FROM fruitlet_growth"
    ).iloc[0]
    assert counts.tolist() == [30, 28, 28, 0]  # two NULL growths (1/10 on D1->D3, D2->D3), no NaN
    back = growth_summary(store.read("fruitlet_growth"))
    assert back["mfg_mm"].tolist() == [9.5, 10.5, 2.0]
    assert back[["n_fruitlets", "n_missing", "n_outliers"]].to_numpy().tolist() == (
        summary[["n_fruitlets", "n_missing", "n_outliers"]].to_numpy().tolist()
    )
    stored = store.read("growth_summary")
    assert stored["abscise_percent"].tolist() == pytest.approx([40.0, 100 / 3, 0.0])


@pytest.mark.parametrize(
    ("rows", "message"),
    [
        ([("1/a", 1, D1, 8.0), ("1/a", 2, D2, 9.0)], "several tag_id"),
        ([("1/a", 1.5, D1, 8.0)], "must hold integers"),
        ([("1/a", 1, "2021-05-18", 8.0)], "must hold dates"),
        ([("1/a", 1, None, 8.0)], "missing day"),
        ([("1/a", 1, D1, -2.0)], "must be > 0"),
        ([("1/a", 1, D1, "eight")], "must hold numbers"),
        ([(None, 1, D1, 8.0)], "track_id"),
    ],
)
def test_bad_measurements(rows, message):
    with pytest.raises(ValueError, match=message):
        fruitlet_growth(frame(rows), "vision")


def test_bad_source_and_missing_columns():
    with pytest.raises(ValueError, match="source"):
        fruitlet_growth(three_day_season(), "")
    with pytest.raises(ValueError, match="diameter_mm"):
        fruitlet_growth(three_day_season().drop(columns="diameter_mm"), "vision")
    with pytest.raises(ValueError, match="growth_mm"):
        growth_summary(pd.DataFrame({"source": [], "start_day": [], "end_day": []}))
    with pytest.raises(ValueError, match="finite"):
        growth_summary(
            pd.DataFrame({"source": ["vision"], "start_day": [D1], "end_day": [D2], "growth_mm": [math.inf]})
        )
