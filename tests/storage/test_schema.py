"""The table registry and validate_rows."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pandas as pd
import pytest

from smallcrop_pipelines.storage.schema import (
    CONTRACT_TABLES,
    TABLES,
    check_identifier,
    type_family,
    validate_rows,
)


def test_registry_holds_the_contract_and_project_tables():
    assert set(CONTRACT_TABLES) <= set(TABLES)
    assert sorted(set(TABLES) - set(CONTRACT_TABLES)) == [
        "caliper_measurements",
        "captures",
        "fruitlet_captures",
        "stereo_frames",
    ]
    for table, columns in TABLES.items():
        check_identifier(table, "table")
        assert columns, table
        for column, duckdb_type in columns.items():
            check_identifier(column, "column")
            assert type_family(duckdb_type) is not None, (table, column, duckdb_type)


@pytest.mark.parametrize(
    ("table", "column", "duckdb_type"),
    [
        ("fruitlet_sizes", "day", "DATE"),
        ("fruitlet_sizes", "in_cluster", "BOOLEAN"),
        ("fruitlet_sizes", "detection_id", "INTEGER"),
        ("fruitlet_tracks", "track_id", "TEXT"),
        ("fruitlet_growth", "predicted_abscise", "BOOLEAN"),
        ("growth_summary", "abscise_percent", "DOUBLE"),
        ("panicle_counts", "seed_count_2d", "DOUBLE"),
        ("seed_sites", "z", "DOUBLE"),
        ("seed_scan_counts", "seed_count", "INTEGER"),
        ("nbv_views", "T_world_camera", "TEXT"),
        ("nbv_fruitlet_sizes", "occlusion_ratio", "DOUBLE"),
        ("captures", "registered_at", "TIMESTAMP"),
        ("stereo_frames", "disparity_s", "DOUBLE"),
    ],
)
def test_spot_checks_against_contracts(table, column, duckdb_type):
    assert TABLES[table][column] == duckdb_type


def test_contract_column_order_of_growth_summary():
    assert list(TABLES["growth_summary"]) == [
        "source",
        "start_day",
        "end_day",
        "n_fruitlets",
        "n_missing",
        "n_outliers",
        "mfg_mm",
        "abscise_percent",
    ]


def seed_sites(**overrides) -> pd.DataFrame:
    frame = pd.DataFrame({"panicle": ["p1", "p1"], "x": [0.1, 0.2], "y": [0.0, 0.0], "z": [0.5, 0.5]})
    return frame.assign(**overrides)


def test_valid_rows_pass_and_extra_columns_are_welcome():
    # acceptance: validate_rows returns None and raises nothing for these
    assert validate_rows("seed_sites", seed_sites(radius_mm=[1.0, 2.0])) is None
    assert validate_rows("seed_sites", seed_sites(x=[1, 2])) is None  # ints fit DOUBLE


def test_missing_column_names_table_and_column():
    with pytest.raises(ValueError, match=r"^table 'seed_sites': missing required column 'z'$"):
        validate_rows("seed_sites", seed_sites().drop(columns="z"))
    with pytest.raises(ValueError, match=r"missing required column 'x' \(and 1 more: \['z'\]\)"):
        validate_rows("seed_sites", seed_sites().drop(columns=["x", "z"]))


@pytest.mark.parametrize(
    ("table", "rows", "column"),
    [
        ("seed_sites", seed_sites(panicle=[1, 2]), "panicle"),  # TEXT got ints
        ("seed_sites", seed_sites(x=["a", "b"]), "x"),  # DOUBLE got text
        ("seed_scan_counts", pd.DataFrame({"image": ["a"], "seed_count": [2.5]}), "seed_count"),
        ("seed_scan_counts", pd.DataFrame({"image": ["a"], "seed_count": [True]}), "seed_count"),
        (
            "fruitlet_tracks",
            pd.DataFrame(
                {
                    "day": ["2021-05-18"],
                    "capture": ["c"],
                    "detection_id": [0],
                    "tag_id": [1],
                    "track_id": ["t"],
                }
            ),
            "day",  # DATE got text: give dates
        ),
        (
            "fruitlet_growth",
            pd.DataFrame(
                {
                    "source": ["vision"],
                    "track_id": ["1/a"],
                    "tag_id": [1],
                    "start_day": [dt.date(2021, 5, 18)],
                    "end_day": [dt.date(2021, 5, 20)],
                    "start_mm": [8.0],
                    "end_mm": [9.0],
                    "growth_mm": [1.0],
                    "predicted_abscise": ["no"],
                }
            ),
            "predicted_abscise",  # BOOLEAN got text
        ),
    ],
)
def test_wrong_type_names_table_and_column(table, rows, column):
    with pytest.raises(ValueError, match=rf"^table '{table}': column '{column}' must be "):
        validate_rows(table, rows)


def test_nullable_and_integral_values_are_accepted():
    assert (
        validate_rows("seed_scan_counts", pd.DataFrame({"image": ["a", "b"], "seed_count": [3.0, np.nan]}))
        is None
    )
    nullable_int = pd.DataFrame({"image": ["a"], "seed_count": pd.array([3], dtype="Int64")})
    assert validate_rows("seed_scan_counts", nullable_int) is None
    growth = pd.DataFrame(
        {
            "source": ["vision"],
            "track_id": ["1/a"],
            "tag_id": [1],
            "start_day": pd.to_datetime(["2021-05-18"]),
            "end_day": [dt.date(2021, 5, 20)],
            "start_mm": [8.0],
            "end_mm": [None],  # not found on end_day: NULL
            "growth_mm": [np.nan],
            "predicted_abscise": [None],
        }
    )
    assert validate_rows("fruitlet_growth", growth) is None


def test_unknown_table_and_non_frame():
    with pytest.raises(ValueError, match="table must be one of"):
        validate_rows("nope", pd.DataFrame())
    with pytest.raises(ValueError, match="rows must be a pandas DataFrame"):
        validate_rows("seed_sites", {"panicle": ["p"]})
