"""Caliper CSV (CONTRACTS.md §7): round trip into the growth model, and one error per bad row."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import pandas as pd
import pytest

from smallcrop_pipelines.errors import InputError
from smallcrop_pipelines.growth import CALIPER_SOURCE, growth_tables, read_caliper_csv

HEADER = "day,tag_id,fruit,diameter_mm\n"


def write(tmp_path: Path, text: str, name: str = "calipers.csv", encoding: str = "utf-8") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding=encoding)
    return path


def test_round_trip_into_growth_tables(tmp_path):
    path = write(
        tmp_path,
        HEADER
        + "2021-05-21,12,a,7.5\n"
        + "2021-05-21,12,b,8\n"
        + "2021-05-21,3,a,6.25\n"
        + "2021-05-25,12,a,11.5\n"
        + "2021-05-25,3,a,7.25\n",  # 12/b not found on the 25th
    )
    m = read_caliper_csv(path)
    assert m.columns.tolist() == ["track_id", "tag_id", "day", "diameter_mm", "fruit"]
    assert m["track_id"].tolist() == ["12/a", "12/b", "3/a", "12/a", "3/a"]
    assert m["tag_id"].tolist() == [12, 12, 3, 12, 3] and str(m["tag_id"].dtype) == "int64"
    assert m["day"].tolist() == [dt.date(2021, 5, 21)] * 3 + [dt.date(2021, 5, 25)] * 2
    assert all(type(d) is dt.date for d in m["day"])
    assert m["diameter_mm"].tolist() == [7.5, 8.0, 6.25, 11.5, 7.25]
    assert m["fruit"].tolist() == ["a", "b", "a", "a", "a"]

    growth, summary = growth_tables(m, CALIPER_SOURCE)
    assert set(growth["source"]) == {"caliper"}
    g = growth.set_index("track_id")
    assert g.loc["12/a", "growth_mm"] == 4.0 and g.loc["3/a", "growth_mm"] == 1.0
    assert g.loc["12/b", "start_mm"] == 8.0
    assert g.loc["12/b", "end_mm"] is pd.NA and g.loc["12/b", "growth_mm"] is pd.NA
    assert g.loc["12/b", "predicted_abscise"] is pd.NA
    row = summary.iloc[0]
    # growths 4, 1: n=2, top 1 -> MFG 4; 1 < 2 -> 50 %; 12/b missing
    assert (row["n_fruitlets"], row["n_missing"], row["mfg_mm"], row["abscise_percent"]) == (2, 1, 4.0, 50.0)
    assert g.loc["3/a", "tag_id"] == 3


def test_header_variants_bom_spaces_case_extra_columns_and_blank_lines(tmp_path):
    path = write(
        tmp_path,
        " Fruit , DAY,tag_id , diameter_mm,notes\n"
        "a,2021-05-21,12, 7.5 ,first\n"
        "\n"
        "  b  ,2021-05-21,12,150,max allowed\n",
        encoding="utf-8-sig",
    )
    m = read_caliper_csv(path)
    assert m["track_id"].tolist() == ["12/a", "12/b"]
    assert m["diameter_mm"].tolist() == [7.5, 150.0]


def test_header_only_is_empty(tmp_path):
    m = read_caliper_csv(write(tmp_path, HEADER))
    assert len(m) == 0 and m.columns.tolist() == ["track_id", "tag_id", "day", "diameter_mm", "fruit"]


@pytest.mark.parametrize(
    ("row", "column", "message"),
    [
        ("2021/05/21,12,a,7.5", "day", "expected YYYY-MM-DD"),
        ("21-05-2021,12,a,7.5", "day", "expected YYYY-MM-DD"),
        ("20210521,12,a,7.5", "day", "expected YYYY-MM-DD"),
        ("2021-02-30,12,a,7.5", "day", "bad date '2021-02-30'"),
        (",12,a,7.5", "day", "empty day"),
        ("2021-05-21,12.5,a,7.5", "tag_id", "whole number"),
        ("2021-05-21,twelve,a,7.5", "tag_id", "whole number"),
        ("2021-05-21,-3,a,7.5", "tag_id", "whole number >= 0"),
        ("2021-05-21,99999999999,a,7.5", "tag_id", "at most 2147483647"),
        ("2021-05-21,,a,7.5", "tag_id", "empty tag_id"),
        ("2021-05-21,12,,7.5", "fruit", "empty fruit label"),
        ("2021-05-21,12,   ,7.5", "fruit", "empty fruit label"),
        ("2021-05-21,12,a,nan", "diameter_mm", "finite"),
        ("2021-05-21,12,a,inf", "diameter_mm", "finite"),
        ("2021-05-21,12,a,1e999", "diameter_mm", "finite"),
        ("2021-05-21,12,a,0", "diameter_mm", "must be > 0"),
        ("2021-05-21,12,a,-1.5", "diameter_mm", "must be > 0"),
        ("2021-05-21,12,a,150.5", "diameter_mm", "not a fruitlet diameter"),
        ("2021-05-21,12,a,big", "diameter_mm", "must be a number"),
        ('2021-05-21,12,a,"7,5"', "diameter_mm", "decimal point"),
        ("2021-05-21,12,a,", "diameter_mm", "empty diameter_mm"),
        ("2021-05-21,12,a", "diameter_mm", "empty diameter_mm"),  # short row: missing cell
    ],
)
def test_bad_row_names_file_row_and_column(tmp_path, row, column, message):
    # the bad row is data row 2 (file line 3)
    path = write(tmp_path, HEADER + "2021-05-21,12,z,7.0\n" + row + "\n")
    with pytest.raises(InputError) as info:
        read_caliper_csv(path)
    err = info.value
    assert err.path == str(path)
    assert err.field == f"row 2.{column}"
    assert message in err.reason
    assert "file line 3" in err.reason
    assert str(err).startswith(f"{path}: row 2.{column}: ")


def test_duplicate_reading_is_rejected_naming_both_rows(tmp_path):
    path = write(tmp_path, HEADER + "2021-05-21,12,a,7.5\n2021-05-21,12,b,7.0\n2021-05-21,12,a,7.6\n")
    with pytest.raises(InputError) as info:
        read_caliper_csv(path)
    assert info.value.field == "row 3.fruit"
    assert "duplicate reading: row 1 already has day 2021-05-21, tag_id 12, fruit 'a'" in info.value.reason
    # the same label on another day or tag is fine
    ok = write(tmp_path, HEADER + "2021-05-21,12,a,7.5\n2021-05-25,12,a,9\n2021-05-21,13,a,7\n", "ok.csv")
    assert read_caliper_csv(ok)["track_id"].tolist() == ["12/a", "12/a", "13/a"]


def test_blank_lines_count_as_rows(tmp_path):
    path = write(tmp_path, HEADER + "2021-05-21,12,a,7.5\n\n2021-05-21,12,b,oops\n")
    with pytest.raises(InputError) as info:
        read_caliper_csv(path)
    assert info.value.field == "row 3.diameter_mm"
    assert "file line 4" in info.value.reason


def test_too_many_cells(tmp_path):
    path = write(tmp_path, HEADER + "2021-05-21,12,a,7.5,extra\n")
    with pytest.raises(InputError) as info:
        read_caliper_csv(path)
    assert info.value.field == "row 1"
    assert "5 cells but the header has 4 columns" in info.value.reason


@pytest.mark.parametrize(
    ("text", "field", "message"),
    [
        ("day,tag_id,fruit\n2021-05-21,12,a\n", "header", "missing column(s) 'diameter_mm'"),
        ("date,tag,fruit,diameter_mm\n", "header", "missing column(s) 'day', 'tag_id'"),
        ("day;tag_id;fruit;diameter_mm\n", "header", "comma-separated"),
        ("day,tag_id,fruit,diameter_mm,day\n", "header", "'day' appears 2 times"),
        ("", None, "empty file"),
        ("\n\n", None, "empty file"),
    ],
)
def test_bad_header_or_empty_file(tmp_path, text, field, message):
    path = write(tmp_path, text)
    with pytest.raises(InputError) as info:
        read_caliper_csv(path)
    assert info.value.path == str(path)
    assert info.value.field == field
    assert message in info.value.reason


def test_unreadable_files(tmp_path):
    with pytest.raises(InputError, match="caliper file not found"):
        read_caliper_csv(tmp_path / "nope.csv")
    bad = tmp_path / "latin1.csv"
    bad.write_bytes(HEADER.encode() + "2021-05-21,12,\xe9,7.5\n".encode("latin-1"))
    with pytest.raises(InputError, match="not UTF-8"):
        read_caliper_csv(bad)
