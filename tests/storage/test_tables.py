"""TableStore: partition replacement in one transaction, schema evolution, read-only reads.

The behavioural tests run on both backends (``store``: a local DuckDB file, and Parquet files on
``memory://``); those about the DuckDB file itself (locks, an older file) use ``duck``. Tests of
the Parquet layout, its failure modes and concurrency are in ``test_parquet_tables.py``.
"""

from __future__ import annotations

import datetime as dt
import subprocess
import sys
import threading
import uuid

import duckdb
import fsspec
import numpy as np
import pandas as pd
import pytest

from smallcrop_pipelines.storage import tables as tables_module
from smallcrop_pipelines.storage.schema import TABLES
from smallcrop_pipelines.storage.tables import StoreLockedError, TableStore

DAY = dt.date(2021, 5, 18)


def sizes(capture: str, n: int, *, day: dt.date = DAY, diameter_mm: float = 10.0) -> pd.DataFrame:
    """``n`` fruitlet_sizes rows of one capture (all contract columns)."""
    return pd.DataFrame(
        {
            "day": [day] * n,
            "capture": [capture] * n,
            "tag_id": [3] * n,
            "detection_id": list(range(n)),
            "in_cluster": [i % 2 == 0 for i in range(n)],
            "score": np.linspace(0.5, 0.9, n),
            "u_px": np.arange(n, dtype=float),
            "v_px": np.arange(n, dtype=float) + 0.5,
            "major_px": [30.0] * n,
            "minor_px": [25.0] * n,
            "disparity_px": [70.0] * n,
            "diameter_mm": [diameter_mm] * n,
        }
    )


def sorted_rows(frame: pd.DataFrame) -> pd.DataFrame:
    return frame.sort_values(["capture", "detection_id"]).reset_index(drop=True)


def forget_memory(url: str) -> None:
    """Drop a memory:// test root (the memory filesystem is process-global)."""
    fs = fsspec.filesystem("memory")
    top = "/" + url.removeprefix("memory://").split("/", 1)[0]
    if fs.exists(top):
        fs.rm(top, recursive=True)


@pytest.fixture
def duck(tmp_path):
    """A local DuckDB file store."""
    return TableStore(tmp_path / "out" / "smallcrop.duckdb", lock_timeout_s=0.2)


@pytest.fixture
def parquet():
    """A Parquet store on memory://, removed afterwards."""
    url = f"memory://test-{uuid.uuid4().hex}/smallcrop.tables"
    yield TableStore(url)
    forget_memory(url)


@pytest.fixture(params=["duckdb", "parquet"])
def store(request):
    """Each backend in turn."""
    return request.getfixturevalue("duck" if request.param == "duckdb" else "parquet")


# ----------------------------------------------------------------------------- replace


def test_replace_partitions_replaces_and_deletes_many_at_once(store):
    store.replace_partition("fruitlet_sizes", sizes("c1", 3), {"capture": "c1"})
    store.replace_partition("fruitlet_sizes", sizes("c3", 1), {"capture": "c3"})
    inserted = store.replace_partitions(
        [
            ("fruitlet_sizes", sizes("c1", 2), {"capture": "c1"}),
            ("fruitlet_sizes", sizes("c2", 4), {"capture": "c2"}),
            ("fruitlet_sizes", sizes("c3", 0), {"capture": "c3"}),  # no rows: deleted
        ]
    )
    assert inserted == [2, 4, 0]
    assert store.read("fruitlet_sizes")["capture"].value_counts().to_dict() == {"c1": 2, "c2": 4}
    assert store.replace_partitions([]) == []


def test_a_batch_of_partitions_gives_what_one_replacement_after_the_other_gives(tmp_path):
    """A batch's parts (two tables interleaved, as a batch of captures writes them) are staged per
    table together; the tables end up as with one ``replace_partition`` after the other — a
    repeated key and a deletion among them included, which keep their order."""
    at_once = TableStore(tmp_path / "a" / "smallcrop.duckdb")
    one_by_one = TableStore(tmp_path / "b" / "smallcrop.duckdb")

    def captures_row(capture: str, ok: bool) -> pd.DataFrame:
        return pd.DataFrame({"capture": [capture], "ok": [ok], "note": [None if ok else "no tag"]})

    for store in (at_once, one_by_one):
        store.replace_partition("fruitlet_sizes", sizes("c0", 2), {"capture": "c0"})
        store.replace_partition("fruitlet_sizes", sizes("c1", 5), {"capture": "c1"})
        store.replace_partition("fruitlet_sizes", sizes("c20", 2), {"capture": "c20"})
    batches = [
        [  # every part with rows, no key twice: one step per table
            part
            for i in range(1, 9)
            for part in (
                ("fruitlet_sizes", sizes(f"c{i}", 1 + i % 4, diameter_mm=5.0 + i), {"capture": f"c{i}"}),
                ("capture_notes", captures_row(f"c{i}", i % 3 != 0), {"capture": f"c{i}"}),
            )
        ][: 2 * 8 - 1]
        + [
            ("fruitlet_sizes", sizes("c0", 1, day=DAY + dt.timedelta(days=3)), {"capture": "c0"}),
            ("fruitlet_sizes", sizes("c20", 0), {"capture": "c20"}),  # no rows: deleted, in the same step
        ],
        [  # c2 twice (the later wins) and a deletion of c3: applied in order
            ("fruitlet_sizes", sizes("c2", 3, diameter_mm=1.0), {"capture": "c2"}),
            ("fruitlet_sizes", sizes("c3", 0), {"capture": "c3"}),
            ("fruitlet_sizes", sizes("c2", 1, diameter_mm=2.0), {"capture": "c2"}),
        ],
    ]
    sizes_in = [p for p in batches[0] if p[0] == "fruitlet_sizes" and len(p[1])]
    assert len(sizes_in) > 1 and len(tables_module._groups(batches[0])) == 2  # one step per table
    assert [len(i) for _, i in tables_module._groups(batches[1])] == [1, 1, 1]
    other_dtype = sizes("c5", 1).astype({"tag_id": "float64"})  # another dtype: staged alone
    assert [
        len(i)
        for _, i in tables_module._groups(
            [*batches[0][:2], ("fruitlet_sizes", other_dtype, {"capture": "c5"})]
        )
    ] == [1, 1, 1]
    for batch in batches:
        inserted = at_once.replace_partitions(batch)
        assert inserted == [len(rows) for _, rows, _ in batch]
        for table, rows, key in batch:
            if len(rows):
                one_by_one.replace_partition(table, rows, key)
            else:
                one_by_one.delete_partition(table, key)
    for table in ("fruitlet_sizes", "capture_notes"):
        a, b = (
            s.read(table).sort_values(list(s.read(table).columns)).reset_index(drop=True)
            for s in (at_once, one_by_one)
        )
        pd.testing.assert_frame_equal(a, b)
    assert at_once.read("fruitlet_sizes", {"capture": "c2"})["diameter_mm"].tolist() == [2.0]
    assert len(at_once.read("fruitlet_sizes", {"capture": "c20"})) == 0
    assert len(at_once.read("fruitlet_sizes", {"capture": "c3"})) == 0


def test_parts_with_nullable_extension_columns_are_staged_together(store):
    """Pandas' nullable dtypes (``Float64``, ``Int64``, ``boolean``: what a writer uses for a
    column that may be NULL in every row of a part) group like numpy ones, and read back as one
    replacement after the other would give them."""

    def part(capture: str, values: list) -> tuple:
        rows = sizes(capture, len(values))
        rows["right_mm"] = pd.array(values, dtype="Float64")
        rows["n_views"] = pd.array([None if v is None else 2 for v in values], dtype="Int64")
        return ("fruitlet_sizes", rows, {"capture": capture})

    batch = [part("c1", [None, 6.5]), part("c2", [7.0]), part("c3", [None])]
    assert [len(i) for _, i in tables_module._groups(batch[:2])] == [2]
    assert store.replace_partitions(batch) == [2, 1, 1]
    got = store.read("fruitlet_sizes").sort_values(["capture", "detection_id"])
    assert got["right_mm"].isna().tolist() == [True, False, False, True]
    assert got["right_mm"].dropna().tolist() == [6.5, 7.0] and got["n_views"].dropna().tolist() == [2, 2]


def test_a_batched_part_whose_rows_lack_its_key_names_it_and_writes_nothing(duck):
    duck.replace_partition("fruitlet_sizes", sizes("c1", 3), {"capture": "c1"})
    with pytest.raises(ValueError, match=r"1 of 2 rows do not match key column 'capture' = 'c3'"):
        duck.replace_partitions(
            [
                ("fruitlet_sizes", sizes("c2", 2), {"capture": "c2"}),
                ("fruitlet_sizes", pd.concat([sizes("c3", 1), sizes("c9", 1)]), {"capture": "c3"}),
            ]
        )
    assert duck.read("fruitlet_sizes")["capture"].tolist() == ["c1"] * 3


def test_replace_partitions_checks_every_part_before_writing_any(store):
    store.replace_partition("fruitlet_sizes", sizes("c1", 3), {"capture": "c1"})
    with pytest.raises(ValueError, match="key column"):
        store.replace_partitions(
            [
                ("fruitlet_sizes", sizes("c1", 1), {"capture": "c1"}),
                ("fruitlet_sizes", sizes("c2", 1), {"other": "c2"}),
            ]
        )
    assert len(store.read("fruitlet_sizes")) == 3


def test_replace_twice_never_duplicates(store):
    assert store.replace_partition("fruitlet_sizes", sizes("c1", 3), {"capture": "c1"}) == 3
    assert store.replace_partition("fruitlet_sizes", sizes("c1", 2, diameter_mm=11.0), {"capture": "c1"}) == 2
    rows = store.read("fruitlet_sizes")
    assert len(rows) == 2
    assert rows["diameter_mm"].tolist() == [11.0, 11.0]


def test_replacing_one_partition_leaves_the_others_untouched(store):
    store.replace_partition("fruitlet_sizes", sizes("c1", 3), {"capture": "c1"})
    store.replace_partition("fruitlet_sizes", sizes("c2", 4), {"capture": "c2"})
    before = sorted_rows(store.read("fruitlet_sizes", {"capture": "c2"}))
    store.replace_partition("fruitlet_sizes", sizes("c1", 1, diameter_mm=9.0), {"capture": "c1"})
    pd.testing.assert_frame_equal(sorted_rows(store.read("fruitlet_sizes", {"capture": "c2"})), before)
    assert store.read("fruitlet_sizes", {"capture": "c1"})["diameter_mm"].tolist() == [9.0]
    counts = store.query(
        "SELECT capture, count(*) AS n FROM fruitlet_sizes GROUP BY capture ORDER BY capture"
    )
    assert counts.to_dict("list") == {"capture": ["c1", "c2"], "n": [1, 4]}


def test_multi_column_key(store):
    store.replace_partition("fruitlet_sizes", sizes("c1", 2), {"capture": "c1", "day": DAY})
    other_day = dt.date(2021, 5, 20)
    store.replace_partition(
        "fruitlet_sizes", sizes("c1", 3, day=other_day), {"capture": "c1", "day": other_day}
    )
    store.replace_partition("fruitlet_sizes", sizes("c1", 1), {"capture": "c1", "day": "2021-05-18"})
    rows = store.read("fruitlet_sizes")
    assert sorted(rows.groupby(rows["day"].dt.date).size().items()) == [(DAY, 1), (other_day, 3)]


def test_null_safe_key(store):
    rows = pd.DataFrame({"group_key": [None, None], "value": [1.0, 2.0]})
    store.replace_partition("misc", rows, {"group_key": None})
    store.replace_partition("misc", pd.DataFrame({"group_key": ["a"], "value": [5.0]}), {"group_key": "a"})
    store.replace_partition("misc", rows.iloc[:1], {"group_key": None})  # NULL matches NULL
    result = store.query("SELECT group_key, value FROM misc ORDER BY value")
    assert result["value"].tolist() == [1.0, 5.0]


def test_empty_rows_delete_the_partition(store):
    store.replace_partition("fruitlet_sizes", sizes("c1", 3), {"capture": "c1"})
    store.replace_partition("fruitlet_sizes", sizes("c2", 1), {"capture": "c2"})
    assert store.replace_partition("fruitlet_sizes", pd.DataFrame(), {"capture": "c1"}) == 0
    assert store.read("fruitlet_sizes")["capture"].tolist() == ["c2"]
    assert store.delete_partition("fruitlet_sizes", {"capture": "c2"}) == 1
    assert len(store.read("fruitlet_sizes")) == 0


def test_contract_types_are_stored(store):
    store.replace_partition("fruitlet_sizes", sizes("c1", 2), {"capture": "c1"})
    assert store.columns("fruitlet_sizes") == {
        "day": "DATE",
        "capture": "VARCHAR",
        "tag_id": "INTEGER",
        "detection_id": "INTEGER",
        "in_cluster": "BOOLEAN",
        "score": "DOUBLE",
        "u_px": "DOUBLE",
        "v_px": "DOUBLE",
        "major_px": "DOUBLE",
        "minor_px": "DOUBLE",
        "disparity_px": "DOUBLE",
        "diameter_mm": "DOUBLE",
    }
    rows = store.read("fruitlet_sizes")
    assert rows["in_cluster"].tolist() == [True, False]
    assert rows["day"].dt.date.tolist() == [DAY, DAY]


def test_timestamps_are_stored_as_utc(store):
    row = {
        "capture_key": "2021-05-18__a1b2",
        "section": "fruitlets",
        "relpath": "fruitlets/2021-05-18/c1",
        "day": DAY,
        "group_name": "fruitlets",
        "fingerprint": "abc",
        "registered_at": pd.Timestamp("2021-05-18 12:00", tz="Europe/Berlin"),  # = 10:00 UTC
        "status": "ok",
        "error": None,
    }
    store.replace_partition("captures", pd.DataFrame([row]), {"capture_key": row["capture_key"]})
    assert store.columns("captures")["registered_at"] == "TIMESTAMP"
    got = store.read("captures", {"capture_key": row["capture_key"]})
    assert got["registered_at"].tolist() == [pd.Timestamp("2021-05-18 10:00")]
    assert got["error"].isna().all()


# ----------------------------------------------------------------------------- rollback


def test_row_violating_the_key_is_refused_and_old_rows_stay(store):
    store.replace_partition("fruitlet_sizes", sizes("c1", 3), {"capture": "c1"})
    before = sorted_rows(store.read("fruitlet_sizes"))
    bad = pd.concat([sizes("c1", 2), sizes("c9", 1)], ignore_index=True)
    with pytest.raises(
        ValueError, match=r"1 of 3 rows do not match key column 'capture' = 'c1' \(e.g. 'c9'\)"
    ):
        store.replace_partition("fruitlet_sizes", bad, {"capture": "c1"})
    pd.testing.assert_frame_equal(sorted_rows(store.read("fruitlet_sizes")), before)


def test_type_error_is_refused_and_old_rows_stay(store):
    store.replace_partition("fruitlet_sizes", sizes("c1", 3), {"capture": "c1"})
    before = sorted_rows(store.read("fruitlet_sizes"))
    with pytest.raises(ValueError, match=r"table 'fruitlet_sizes': column 'tag_id' must be INTEGER"):
        store.replace_partition("fruitlet_sizes", sizes("c1", 2).assign(tag_id="three"), {"capture": "c1"})
    store.replace_partition("misc", pd.DataFrame({"k": ["a"], "n": [1]}), {"k": "a"})
    with pytest.raises(ValueError, match=r"column 'n' must be BIGINT \(got non-integral value 1.5\)"):
        store.replace_partition("misc", pd.DataFrame({"k": ["a"], "n": [1.5]}), {"k": "a"})
    pd.testing.assert_frame_equal(sorted_rows(store.read("fruitlet_sizes")), before)
    assert store.read("misc")["n"].tolist() == [1]


def test_failure_after_delete_rolls_back_everything(store, monkeypatch):
    store.replace_partition("fruitlet_sizes", sizes("c1", 3), {"capture": "c1"})
    before = sorted_rows(store.read("fruitlet_sizes"))

    def failing_insert(con, table, columns):
        deleted = con.execute("SELECT count(*) FROM fruitlet_sizes").fetchall()[0][0]
        assert deleted == 0  # the DELETE has run inside the transaction
        raise duckdb.ConstraintException("simulated failure while inserting")

    monkeypatch.setattr(tables_module, "_insert", failing_insert)
    with pytest.raises(duckdb.ConstraintException, match="simulated"):
        store.replace_partition("fruitlet_sizes", sizes("c1", 5).assign(new_col=1.0), {"capture": "c1"})
    monkeypatch.undo()
    pd.testing.assert_frame_equal(sorted_rows(store.read("fruitlet_sizes")), before)
    assert "new_col" not in store.columns("fruitlet_sizes")  # the ALTER TABLE was rolled back too


# ----------------------------------------------------------------------------- evolution


def test_schema_evolution_adds_nullable_columns(store):
    store.replace_partition("fruitlet_sizes", sizes("c1", 2), {"capture": "c1"})
    store.replace_partition(
        "fruitlet_sizes", sizes("c2", 2).assign(method=["ellipse", "ellipse"]), {"capture": "c2"}
    )
    assert store.columns("fruitlet_sizes")["method"] == "VARCHAR"
    rows = sorted_rows(store.read("fruitlet_sizes"))
    assert rows["method"].isna().tolist() == [True, True, False, False]
    # and a later write without the new column still works (it is nullable)
    store.replace_partition("fruitlet_sizes", sizes("c2", 1), {"capture": "c2"})
    assert store.read("fruitlet_sizes", {"capture": "c2"})["method"].isna().all()


def test_registered_columns_missing_from_an_older_table_are_added(duck):
    store = duck
    store.path.parent.mkdir(parents=True)
    with duckdb.connect(str(store.path)) as con:  # a table written by an older version
        con.execute("CREATE TABLE seed_scan_counts (image TEXT)")
        con.execute("INSERT INTO seed_scan_counts VALUES ('old.png')")
    store.replace_partition(
        "seed_scan_counts", pd.DataFrame({"image": ["a.png"], "seed_count": [12]}), {"image": "a.png"}
    )
    assert store.columns("seed_scan_counts") == {"image": "VARCHAR", "seed_count": "INTEGER"}
    assert len(store.read("seed_scan_counts")) == 2


def test_unregistered_table_takes_inferred_types(store):
    rows = pd.DataFrame(
        {"k": ["a", "a"], "n": [1, 2], "x": [0.5, np.nan], "flag": [True, False], "none": [None, None]}
    )
    store.replace_partition("misc", rows, {"k": "a"})
    assert store.columns("misc") == {
        "k": "VARCHAR",
        "n": "BIGINT",
        "x": "DOUBLE",
        "flag": "BOOLEAN",
        "none": "VARCHAR",
    }


# ----------------------------------------------------------------------------- reading


def test_read_missing_db_or_table_gives_contract_columns(store):
    assert not store.path.exists()
    for table in ("fruitlet_sizes", "growth_summary", "stereo_frames"):
        empty = store.read(table)
        assert empty.empty and list(empty.columns) == list(TABLES[table]), table
    assert list(store.query("SELECT * FROM nbv_views").columns) == list(TABLES["nbv_views"])
    assert store.read("never_heard_of").empty
    assert store.tables() == []
    assert not store.path.exists()  # reading creates nothing
    store.replace_partition(
        "seed_scan_counts", pd.DataFrame({"image": ["a.png"], "seed_count": [3]}), {"image": "a.png"}
    )
    assert list(store.read("fruitlet_tracks").columns) == list(TABLES["fruitlet_tracks"])
    joined = store.query(
        "SELECT s.image, t.track_id FROM seed_scan_counts s "
        "LEFT JOIN fruitlet_tracks t ON s.image = t.capture"
    )
    assert joined["image"].tolist() == ["a.png"]
    assert store.tables() == ["seed_scan_counts"]  # the empty stand-ins are not tables of the file


def test_read_where_and_query_params(store):
    store.replace_partition("fruitlet_sizes", sizes("c1", 3), {"capture": "c1"})
    assert len(store.read("fruitlet_sizes", {"capture": "c1", "in_cluster": True})) == 2
    assert len(store.query("SELECT * FROM fruitlet_sizes WHERE detection_id >= ?", [1])) == 2
    with pytest.raises(ValueError, match="table 'fruitlet_sizes' has no column 'nope'"):
        store.read("fruitlet_sizes", {"nope": 1})


def test_reads_are_read_only(store):
    for sql in ("DELETE FROM fruitlet_sizes", "CREATE TABLE misc AS SELECT 1 AS k"):
        with pytest.raises(duckdb.Error, match="read-only"):  # no file yet: an in-memory connection
            store.query(sql)
    assert not store.path.exists()
    store.replace_partition("fruitlet_sizes", sizes("c1", 1), {"capture": "c1"})
    for sql in ("DELETE FROM fruitlet_sizes", "INSERT INTO fruitlet_sizes (capture) VALUES ('x')"):
        with pytest.raises(duckdb.Error, match="read-only"):
            store.query(sql)
    assert len(store.read("fruitlet_sizes")) == 1
    assert store.tables() == ["fruitlet_sizes"]
    assert store.query("EXPLAIN SELECT * FROM fruitlet_sizes").shape[0] >= 1


HOLDER = (
    "import sys, duckdb\n"
    "con = duckdb.connect(sys.argv[1], read_only=sys.argv[2] == 'ro')\n"
    "print('held', flush=True)\n"
    "sys.stdin.readline()\n"
)


def hold(path, mode: str) -> subprocess.Popen:
    """Another process holding the DuckDB file (``'ro'`` reader or ``'rw'`` writer) until told."""
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(path), mode],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout.readline().strip() == "held"
    return proc


def release(proc: subprocess.Popen) -> None:
    proc.stdin.write("\n")
    proc.stdin.flush()
    proc.wait(timeout=10)


def test_read_opens_read_only_beside_another_reader_and_writer_waits(duck):
    store = duck
    store.replace_partition("fruitlet_sizes", sizes("c1", 2), {"capture": "c1"})
    reader = hold(store.path, "ro")
    try:
        assert len(store.read("fruitlet_sizes")) == 2  # would fail to lock if it opened read-write
        with pytest.raises(StoreLockedError, match="duckdb_writer"):
            store.replace_partition("fruitlet_sizes", sizes("c1", 1), {"capture": "c1"})
    finally:
        release(reader)
    assert len(store.read("fruitlet_sizes")) == 2  # the refused write changed nothing


def test_locked_file_is_retried_until_released(duck):
    store = duck
    store.replace_partition("fruitlet_sizes", sizes("c1", 2), {"capture": "c1"})
    writer = hold(store.path, "rw")
    try:
        with pytest.raises(StoreLockedError, match="locked by another process"):
            store.read("fruitlet_sizes")
        patient = TableStore(store.path, lock_timeout_s=30)
        timer = threading.Timer(0.3, release, [writer])
        timer.start()
        assert patient.replace_partition("fruitlet_sizes", sizes("c1", 1), {"capture": "c1"}) == 1
        timer.join()
    finally:
        if writer.poll() is None:
            release(writer)
    assert len(store.read("fruitlet_sizes")) == 1


# ----------------------------------------------------------------------------- arguments


@pytest.mark.parametrize(
    ("path", "backend"),
    [
        ("s3://bucket/OUT/smallcrop.tables", "parquet"),  # nothing is opened: s3fs need not be installed
        ("gs://bucket/OUT/smallcrop.tables", "parquet"),
        ("memory://x/smallcrop.tables", "parquet"),
        ("OUT/smallcrop.duckdb", "duckdb"),
    ],
)
def test_the_address_chooses_the_backend(path, backend):
    store = TableStore(path)
    assert store.backend == backend and store.is_local == (backend == "duckdb")
    if backend == "parquet":
        assert store.url == path and repr(store) == f"TableStore({path!r})"


@pytest.mark.parametrize(
    ("path", "kwargs", "match"),
    [
        (":memory:", {}, "memory://name"),
        ("", {}, "local DuckDB file path or a URL"),
        ("t.duckdb", {"storage_options": {"anon": True}}, "storage_options are for URLs"),
        ("t.duckdb", {"lock_timeout_s": -1}, "lock_timeout_s must be >= 0"),
    ],
)
def test_bad_store_arguments(path, kwargs, match):
    with pytest.raises(ValueError, match=match):
        TableStore(path, **kwargs)


def test_file_url_is_local(tmp_path):
    store = TableStore(f"file://{tmp_path}/t.duckdb")
    assert store.path == tmp_path / "t.duckdb" and store.url == str(tmp_path / "t.duckdb")
    assert store.backend == "duckdb"


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda s: s.replace_partition("bad-name", sizes("c1", 1), {"capture": "c1"}), "^table must match"),
        (lambda s: s.replace_partition("fruitlet_sizes", sizes("c1", 1), {}), "^key must name at least one"),
        (
            lambda s: s.replace_partition("fruitlet_sizes", sizes("c1", 1), {"cap ture": "c1"}),
            "^key column must",
        ),
        (
            lambda s: s.replace_partition("fruitlet_sizes", sizes("c1", 1), {"run": "r"}),
            "lack the key column 'run'",
        ),
        (lambda s: s.replace_partition("fruitlet_sizes", [1, 2], {"capture": "c1"}), "rows must be a pandas"),
        (
            lambda s: s.replace_partition(
                "fruitlet_sizes", sizes("c1", 1).drop(columns="score"), {"capture": "c1"}
            ),
            "table 'fruitlet_sizes': missing required column 'score'",
        ),
        (lambda s: s.read("fruitlet_sizes; DROP TABLE x"), "^table must match"),
    ],
)
def test_bad_arguments(store, call, match):
    with pytest.raises(ValueError, match=match):
        call(store)
    assert not store.path.exists()


def test_the_staging_column_name_is_reserved(store):
    rows = sizes("c1", 2).assign(_smallcrop_part=[0, 1])
    with pytest.raises(ValueError, match="'_smallcrop_part' is reserved"):
        store.replace_partition("fruitlet_sizes", rows, {"capture": "c1"})
    assert "fruitlet_sizes" not in store.tables() or len(store.read("fruitlet_sizes")) == 0
