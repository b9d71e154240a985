"""TableStore on a URL (Parquet per partition): layout, every registered type, equivalence with
the DuckDB file, failures mid-write, concurrent writers, reads racing writes, s3:// routing.

The behavioural tests shared with the DuckDB file run on both backends in ``test_tables.py``.
"""

from __future__ import annotations

import datetime as dt
import importlib
import threading
import uuid

import duckdb
import numpy as np
import pandas as pd
import pytest
from fsspec.implementations.memory import MemoryFileSystem

from smallcrop_pipelines.storage import parquet_tables as pq
from smallcrop_pipelines.storage.schema import TABLES
from smallcrop_pipelines.storage.tables import TableStore
from tests.storage.test_tables import DAY, forget_memory, sizes, sorted_rows


@pytest.fixture
def parquet():
    url = f"memory://test-{uuid.uuid4().hex}/smallcrop.tables"
    yield TableStore(url)
    forget_memory(url)


@pytest.fixture
def duck(tmp_path):
    return TableStore(tmp_path / "smallcrop.duckdb")


def listing(store: TableStore, table: str) -> list[str]:
    """Everything physically in a table's folder (temp files included)."""
    return sorted(store._backend._names(store._backend._folder(table)))


def file_bytes(store: TableStore, table: str) -> dict[str, bytes]:
    b = store._backend
    return {name: b.fs.cat_file(f"{b._folder(table)}/{name}") for name in listing(store, table)}


def file_meta(store: TableStore, table: str, name: str) -> dict:
    b = store._backend
    with b._connection() as con:
        return b._snapshot(con, table, {}).metas[name]


def one_image(image: str, seed_count: int) -> pd.DataFrame:
    return pd.DataFrame({"image": [image], "seed_count": [seed_count]})


# ----------------------------------------------------------------------------- layout


def test_one_file_per_partition_named_by_a_hash_of_its_key(parquet):
    parquet.replace_partition("fruitlet_sizes", sizes("c1", 3), {"capture": "c1"})
    parquet.replace_partition("fruitlet_sizes", sizes("c2", 2), {"capture": "c2"})
    c1 = f"{pq.partition_id({'capture': 'c1'})}.parquet"
    assert listing(parquet, "fruitlet_sizes") == sorted([c1, f"{pq.partition_id({'capture': 'c2'})}.parquet"])
    for _ in range(2):  # rewriting lands on the same name: replace, never a second file
        parquet.replace_partition("fruitlet_sizes", sizes("c1", 1, diameter_mm=7.0), {"capture": "c1"})
    assert len(listing(parquet, "fruitlet_sizes")) == 2
    meta = file_meta(parquet, "fruitlet_sizes", c1)
    assert meta["key"] == {"capture": "c1"} and meta["table"] == "fruitlet_sizes" and meta["rows"] == 1
    assert sorted_rows(parquet.read("fruitlet_sizes"))["diameter_mm"].tolist() == [7.0, 10.0, 10.0]
    assert parquet.url.startswith("memory://") and str(parquet.path) == parquet.url


def test_partition_id_is_pinned_and_keys_are_canonical(parquet):
    # Pinned: a change here would give existing stores a second file per partition.
    assert pq.partition_id({"capture": "c1"}) == "b4b261f639cefecdf5e53f9983f97d02"
    assert pq.partition_id({"CAPTURE": "c1"}) == pq.partition_id({"capture": "c1"})
    assert pq.partition_id({"a": "1", "b": None}) == pq.partition_id({"b": None, "a": "1"})
    assert pq.partition_id({"a": "1"}) != pq.partition_id({"a": None})
    assert [pq.canonical_value(v) for v in (None, True, 3, 0.1, DAY, dt.datetime(2021, 5, 18, 10), "x")] == [
        None,
        "true",
        "3",
        "0.1",
        "2021-05-18",
        "2021-05-18T10:00:00",
        "x",
    ]
    # A DATE key given as text or as a date is one partition (cast to the column's type first)
    key_day = {"capture": "c1", "day": DAY}
    parquet.replace_partition("fruitlet_sizes", sizes("c1", 2), key_day)
    parquet.replace_partition("fruitlet_sizes", sizes("c1", 3), {"capture": "c1", "day": "2021-05-18"})
    parquet.replace_partition("fruitlet_sizes", sizes("c1", 1), {"capture": "c1", "day": pd.Timestamp(DAY)})
    name = f"{pq.partition_id({'capture': 'c1', 'day': '2021-05-18'})}.parquet"
    assert listing(parquet, "fruitlet_sizes") == [name]
    assert file_meta(parquet, "fruitlet_sizes", name)["key"] == {"capture": "c1", "day": "2021-05-18"}
    assert len(parquet.read("fruitlet_sizes")) == 1


def test_key_values_with_quotes_and_unicode(parquet):
    image = "it's ü 'quoted'.png"
    for n in (1, 2):
        parquet.replace_partition("seed_scan_counts", one_image(image, n), {"image": image})
    assert parquet.read("seed_scan_counts", {"image": image})["seed_count"].tolist() == [2]
    name = listing(parquet, "seed_scan_counts")[0]
    assert name == f"{pq.partition_id({'image': image})}.parquet"
    assert file_meta(parquet, "seed_scan_counts", name)["key"] == {"image": image}
    assert parquet.delete_partition("seed_scan_counts", {"image": image}) == 1


def test_a_table_keeps_one_set_of_key_columns(parquet):
    parquet.replace_partition("fruitlet_sizes", sizes("c1", 2), {"capture": "c1"})
    before = file_bytes(parquet, "fruitlet_sizes")
    with pytest.raises(ValueError, match=r"keyed by \['capture'\], not \['capture', 'day'\]"):
        parquet.replace_partition("fruitlet_sizes", sizes("c1", 2), {"capture": "c1", "day": DAY})
    with pytest.raises(ValueError, match=r"keyed by \['capture'\], not \['tag_id'\]"):
        parquet.delete_partition("fruitlet_sizes", {"tag_id": 3})
    assert file_bytes(parquet, "fruitlet_sizes") == before


def test_delete_removes_the_file_and_the_empty_table_goes(parquet):
    parquet.replace_partition("seed_scan_counts", one_image("a.png", 3), {"image": "a.png"})
    parquet.replace_partition("misc", pd.DataFrame({"k": ["a"], "x": [1.5]}), {"k": "a"})
    assert parquet.delete_partition("seed_scan_counts", {"image": "b.png"}) == 0
    assert parquet.delete_partition("seed_scan_counts", {"image": "a.png"}) == 1
    assert listing(parquet, "seed_scan_counts") == []
    assert parquet.delete_partition("seed_scan_counts", {"image": "a.png"}) == 0
    assert parquet.tables() == ["misc"] and parquet.row_counts() == {"misc": 1}
    # as documented: unlike the DuckDB file, a table without partitions is gone
    assert list(parquet.read("seed_scan_counts").columns) == ["image", "seed_count"]  # registered
    assert parquet.delete_partition("misc", {"k": "a"}) == 1
    assert parquet.read("misc").empty and parquet.columns("misc") == {} and parquet.tables() == []


# ----------------------------------------------------------------------------- types


def rows_for(table: str) -> pd.DataFrame:
    """Three rows of a registered table, every type with a NULL; the first column is the key."""
    values = {
        "DATE": [DAY, dt.date(1999, 12, 31), None],
        "TEXT": ["a", "it's ü", None],
        "INTEGER": [1, -(2**31), None],
        "DOUBLE": [0.1, -1e300, None],
        "BOOLEAN": [True, False, None],
        "TIMESTAMP": [pd.Timestamp("2021-05-18 10:00:00.123456"), pd.Timestamp("1970-01-01"), None],
    }
    frame = pd.DataFrame({name: values[dtype] for name, dtype in TABLES[table].items()})
    first = frame.columns[0]
    frame[first] = [frame[first].iloc[0]] * 3
    return frame


@pytest.mark.parametrize("table", sorted(TABLES))
def test_every_registered_table_round_trips_like_the_duckdb_file(table, parquet, duck):
    frame = rows_for(table)
    first = frame.columns[0]
    key = {first: frame[first].iloc[0]}
    got = {}
    for store in (parquet, duck):
        assert store.replace_partition(table, frame, key) == 3
        got[store.backend] = store.read(table).sort_values(list(frame.columns[1:2])).reset_index(drop=True)
        expected_types = {c: ("VARCHAR" if t == "TEXT" else t) for c, t in TABLES[table].items()}
        assert store.columns(table) == expected_types, store.backend
    pd.testing.assert_frame_equal(got["parquet"], got["duckdb"])
    rows = got["parquet"]
    for name, dtype in TABLES[table].items():  # the types came back, not text or floats
        column = rows[name]
        if name == first:
            continue
        assert column.isna().tolist() == [False, False, True], name
        present = column.iloc[:2].tolist()
        expected = frame[name].iloc[:2].tolist()
        if dtype == "DATE":
            assert (
                sorted(v.date() for v in present) == sorted(expected)
                and str(column.dtype) == "datetime64[us]"
            )
        elif dtype == "TIMESTAMP":
            assert sorted(present) == sorted(expected) and str(column.dtype) == "datetime64[us]"
        elif dtype == "INTEGER":
            assert str(column.dtype) == "Int32" and sorted(present) == sorted(expected)
        elif dtype == "BOOLEAN":
            assert str(column.dtype) == "boolean" and sorted(present) == sorted(expected)
        else:
            assert sorted(present, key=str) == sorted(expected, key=str), name


# ----------------------------------------------------------------------------- equivalence


def scenario(store: TableStore) -> list[object]:
    """A sequence of writes touching every path of replace/delete; returns what each returned."""
    captures = {
        "capture_key": ["k1"],
        "section": ["fruitlets"],
        "relpath": ["fruitlets/2021-05-18/c1"],
        "day": [DAY],
        "group_name": ["fruitlets"],
        "fingerprint": ["abc"],
        "registered_at": [pd.Timestamp("2021-05-18 12:00", tz="Europe/Berlin")],
        "status": ["ok"],
        "error": [None],
    }
    ops = [
        lambda: store.replace_partition("fruitlet_sizes", sizes("c1", 3), {"capture": "c1"}),
        lambda: store.replace_partition("fruitlet_sizes", sizes("c2", 4), {"capture": "c2"}),
        lambda: store.replace_partition(
            "fruitlet_sizes", sizes("c1", 2, diameter_mm=12.0), {"capture": "c1"}
        ),
        lambda: store.replace_partition(
            "fruitlet_sizes", sizes("c3", 2).assign(method="ellipse", n_views=[1, 2]), {"capture": "c3"}
        ),
        lambda: store.replace_partition(
            "fruitlet_sizes", sizes("c4", 1).assign(flag=True), {"capture": "c4"}
        ),
        lambda: store.replace_partition("fruitlet_sizes", pd.DataFrame(), {"capture": "c2"}),
        lambda: store.delete_partition("fruitlet_sizes", {"capture": "nope"}),
        lambda: store.replace_partition("captures", pd.DataFrame(captures), {"capture_key": "k1"}),
        lambda: store.replace_partition("seed_scan_counts", one_image("a.png", 3), {"image": "a.png"}),
        lambda: store.replace_partition("seed_scan_counts", one_image("b.png", 5), {"image": "b.png"}),
        lambda: store.delete_partition("seed_scan_counts", {"image": "a.png"}),
        lambda: store.replace_partition(
            "misc", pd.DataFrame({"g": [None, None], "v": [1.0, 2.0]}), {"g": None}
        ),
        lambda: store.replace_partition("misc", pd.DataFrame({"g": ["a"], "v": [5.0], "n": [7]}), {"g": "a"}),
        lambda: store.replace_partition("misc", pd.DataFrame({"g": [None], "v": [3.0]}), {"g": None}),
    ]
    return [op() for op in ops]


QUERIES = [
    "SELECT capture, count(*) AS n, sum(diameter_mm) AS d FROM fruitlet_sizes "
    "WHERE detection_id >= 1 OR method IS NOT NULL GROUP BY capture ORDER BY capture",
    "SELECT s.image, s.seed_count, t.track_id FROM seed_scan_counts s "
    "LEFT JOIN fruitlet_tracks t ON s.image = t.capture",
    "SELECT g, v, n FROM misc ORDER BY v",
    "SELECT * FROM captures",
    "SELECT * FROM growth_summary",
    "SELECT table_name FROM information_schema.tables ORDER BY table_name",  # every table is there
    "WITH f AS (SELECT capture FROM fruitlet_sizes) "
    "SELECT count(*) AS n FROM f JOIN captures c ON c.day IS NOT NULL",
]


def test_the_same_operations_give_the_same_frames_on_both_backends(parquet, duck):
    assert scenario(parquet) == scenario(duck) == [3, 4, 2, 2, 1, 0, 0, 1, 1, 1, 1, 2, 1, 1]
    for table in ("fruitlet_sizes", "captures", "seed_scan_counts", "misc", "growth_summary", "unknown"):
        a = parquet.read(table)
        b = duck.read(table)
        if len(a):
            a, b = (f.sort_values(list(f.columns)).reset_index(drop=True) for f in (a, b))
        pd.testing.assert_frame_equal(a, b, obj=table)
        assert parquet.columns(table) == duck.columns(table), table
    for sql in QUERIES:
        pd.testing.assert_frame_equal(parquet.query(sql), duck.query(sql), obj=sql)
    where = {"capture": "c3", "method": "ellipse"}
    pd.testing.assert_frame_equal(parquet.read("fruitlet_sizes", where), duck.read("fruitlet_sizes", where))
    assert parquet.tables() == duck.tables() == ["captures", "fruitlet_sizes", "misc", "seed_scan_counts"]
    assert (
        parquet.row_counts()
        == duck.row_counts()
        == {
            "captures": 1,
            "fruitlet_sizes": 5,
            "misc": 2,
            "seed_scan_counts": 1,
        }
    )
    assert list(parquet.read("fruitlet_sizes").columns)[-3:] == ["method", "n_views", "flag"]  # order added


# ----------------------------------------------------------------------------- failures


class Killed(BaseException):
    """Stands in for SIGKILL between two steps."""


def half_upload(fs, local: str, remote: str) -> None:
    with open(local, "rb") as f:
        data = f.read()
    fs.pipe_file(remote, data[: len(data) // 2])  # half of the temp file has arrived
    raise OSError("simulated: connection lost mid-upload")


def failing_move(fs, src: str, dst: str) -> None:
    assert fs.exists(src) and fs.exists(dst)  # the whole temp file is there, beside the old one
    raise OSError("simulated: copy refused by the object store")


@pytest.mark.parametrize("broken", ["_upload", "_move"])
def test_a_failure_mid_write_leaves_the_old_partition(parquet, monkeypatch, broken):
    parquet.replace_partition("fruitlet_sizes", sizes("c1", 3), {"capture": "c1"})
    parquet.replace_partition("fruitlet_sizes", sizes("c2", 1), {"capture": "c2"})
    before_rows = sorted_rows(parquet.read("fruitlet_sizes"))
    before_files = file_bytes(parquet, "fruitlet_sizes")
    monkeypatch.setattr(pq, broken, half_upload if broken == "_upload" else failing_move)
    with pytest.raises(OSError, match="simulated"):
        parquet.replace_partition("fruitlet_sizes", sizes("c1", 5, diameter_mm=99.0), {"capture": "c1"})
    monkeypatch.undo()
    assert file_bytes(parquet, "fruitlet_sizes") == before_files  # the temp file was removed too
    pd.testing.assert_frame_equal(sorted_rows(parquet.read("fruitlet_sizes")), before_rows)
    assert parquet.replace_partition("fruitlet_sizes", sizes("c1", 5), {"capture": "c1"}) == 5  # recovers


def test_a_killed_write_leaves_a_temp_file_that_readers_ignore_and_the_next_write_cleans(
    parquet, monkeypatch
):
    parquet.replace_partition("fruitlet_sizes", sizes("c1", 3), {"capture": "c1"})
    before = sorted_rows(parquet.read("fruitlet_sizes"))

    def killed_move(fs, src, dst):
        raise Killed

    monkeypatch.setattr(pq, "_move", killed_move)
    monkeypatch.setattr(pq.ParquetTables, "_install", _install_without_cleanup)
    with pytest.raises(Killed):
        parquet.replace_partition("fruitlet_sizes", sizes("c1", 1, diameter_mm=1.0), {"capture": "c1"})
    monkeypatch.undo()
    b = parquet._backend
    name = f"{pq.partition_id({'capture': 'c1'})}.parquet"
    # beside it: a half-written temp of a dead writer (old), and a live one of another host
    dead = f"{name}{pq.TMP_SEP}{0:016x}.1.deadbeef.otherhost"
    live = f"{name}{pq.TMP_SEP}{pq._token().rsplit('.', 1)[0]}.otherhost"
    b.fs.pipe_file(f"{b._folder('fruitlet_sizes')}/{dead}", b"PAR1 half")
    b.fs.pipe_file(f"{b._folder('fruitlet_sizes')}/{live}", b"PAR1 half")
    assert len(listing(parquet, "fruitlet_sizes")) == 4
    pd.testing.assert_frame_equal(sorted_rows(parquet.read("fruitlet_sizes")), before)
    assert parquet.query("SELECT count(*) AS n FROM fruitlet_sizes")["n"].tolist() == [3]
    assert parquet.row_counts() == {"fruitlet_sizes": 3} and parquet.tables() == ["fruitlet_sizes"]
    parquet.replace_partition("fruitlet_sizes", sizes("c1", 2), {"capture": "c1"})
    assert listing(parquet, "fruitlet_sizes") == sorted(
        [name, live]
    )  # the killed one's and the dead one's went


def _install_without_cleanup(self, local, table, pid, token):
    """``_install`` as a SIGKILL would leave it: the temp file uploaded, nothing tidied."""
    final = f"{self._folder(table)}/{pid}{pq.SUFFIX}"
    tmp = f"{final}{pq.TMP_SEP}{token}"
    pq._upload(self.fs, local, tmp)
    pq._move(self.fs, tmp, final)


def test_a_corrupt_partition_file_is_an_error_not_a_retry_loop(parquet):
    parquet.replace_partition("seed_scan_counts", one_image("a.png", 3), {"image": "a.png"})
    parquet.replace_partition("misc", pd.DataFrame({"k": ["a"]}), {"k": "a"})
    b = parquet._backend
    b.fs.pipe_file(f"{b._folder('seed_scan_counts')}/{'0' * 32}.parquet", b"not parquet at all")
    with pytest.raises(duckdb.Error, match="0{32}"):
        parquet.read("seed_scan_counts")
    with pytest.raises(duckdb.Error, match="0{32}"):
        parquet.query("SELECT * FROM seed_scan_counts")
    # a query reads only the tables it names (so the broken one does not matter here)
    assert parquet.query("SELECT k FROM misc")["k"].tolist() == ["a"]
    assert parquet.read("misc")["k"].tolist() == ["a"]


# ----------------------------------------------------------------------------- races


def test_a_read_that_races_a_delete_starts_again(parquet, monkeypatch):
    for image, n in (("a.png", 1), ("b.png", 2), ("c.png", 3)):
        parquet.replace_partition("seed_scan_counts", one_image(image, n), {"image": image})
    original = pq.ParquetTables._partition_files
    removed: list[str] = []

    def racing(self, table):
        files, temps = original(self, table)
        if not removed and files:  # another machine deletes a partition right after we listed
            removed.append(files[0])
            self.fs.rm_file(f"{self._folder(table)}/{files[0]}")
        return files, temps

    monkeypatch.setattr(pq.ParquetTables, "_partition_files", racing)
    got = parquet.read("seed_scan_counts")
    assert removed and len(got) == 2
    gone = {f"{pq.partition_id({'image': i})}.parquet": i for i in ("a.png", "b.png", "c.png")}[removed[0]]
    assert sorted(got["image"]) == sorted({"a.png", "b.png", "c.png"} - {gone})
    removed.clear()
    assert parquet.replace_partition("seed_scan_counts", one_image("d.png", 4), {"image": "d.png"}) == 1
    assert removed  # the write's schema look-up raced a delete too, and started again
    monkeypatch.undo()
    assert len(parquet.read("seed_scan_counts")) == 2


def test_writers_of_different_partitions_need_no_lock(parquet):
    """Six threads write their own partitions at once (no pool, no lock), a reader queries meanwhile."""
    errors: list[BaseException] = []
    stop = threading.Event()
    bad_reads: list[object] = []

    def writer(i: int) -> None:
        try:
            for n in range(3):
                parquet.replace_partition("seed_scan_counts", one_image(f"img{i}", n), {"image": f"img{i}"})
        except BaseException as err:
            errors.append(err)

    def reader() -> None:
        while not stop.is_set():
            try:
                counts = parquet.query("SELECT image, count(*) AS n FROM seed_scan_counts GROUP BY image")
            except BaseException as err:
                errors.append(err)
                return
            if (counts["n"] != 1).any():  # a duplicate would be a partition seen twice
                bad_reads.append(counts)

    watcher = threading.Thread(target=reader)
    watcher.start()
    threads = [threading.Thread(target=writer, args=(i,)) for i in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    stop.set()
    watcher.join()
    assert errors == [] and bad_reads == []
    got = parquet.read("seed_scan_counts").sort_values("image")
    assert got["image"].tolist() == [f"img{i}" for i in range(6)] and set(got["seed_count"]) == {2}


def test_writers_of_one_partition_race_and_the_last_wins_whole(parquet):
    """Four threads rewrite one partition, each with its own marker and row count: every read,
    during and after, is exactly one writer's rows."""
    errors: list[BaseException] = []
    mixed: list[object] = []
    stop = threading.Event()

    def writer(marker: int) -> None:
        try:
            for _ in range(3):
                rows = sizes("c1", marker, diameter_mm=float(marker))
                parquet.replace_partition("fruitlet_sizes", rows, {"capture": "c1"})
        except BaseException as err:
            errors.append(err)

    def check(rows: pd.DataFrame) -> None:
        markers = set(rows["diameter_mm"])
        if len(markers) != 1 or len(rows) != int(markers.pop()):
            mixed.append(rows[["detection_id", "diameter_mm"]].to_dict("list"))

    def reader() -> None:
        while not stop.is_set():
            try:
                rows = parquet.read("fruitlet_sizes")
            except BaseException as err:
                errors.append(err)
                return
            if len(rows):
                check(rows)

    watcher = threading.Thread(target=reader)
    watcher.start()
    threads = [threading.Thread(target=writer, args=(m,)) for m in (1, 2, 3, 4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    stop.set()
    watcher.join()
    assert errors == [] and mixed == []
    final = parquet.read("fruitlet_sizes")
    check(final)
    assert mixed == [] and len(listing(parquet, "fruitlet_sizes")) == 1


# ----------------------------------------------------------------------------- other protocols


FSSPEC_REGISTRY = importlib.import_module("fsspec.registry")._registry  # protocol -> class


class FakeS3(MemoryFileSystem):
    """An in-memory stand-in for s3fs (protocol ``s3``, keys without a leading slash)."""

    protocol = ("s3", "s3a")
    store: dict = {}
    pseudo_dirs = [""]

    @classmethod
    def _strip_protocol(cls, path):
        for prefix in ("s3://", "s3a://"):
            path = path.removeprefix(prefix)
        return path.strip("/")


def test_an_s3_url_goes_through_the_registered_filesystem(monkeypatch):
    """DuckDB reads ``s3://`` through the fsspec filesystem (not its own httpfs, which would need a
    download and credentials); run here against an in-memory stand-in for s3fs."""
    monkeypatch.setitem(FSSPEC_REGISTRY, "s3", FakeS3)
    monkeypatch.setattr(FakeS3, "store", {})
    store = TableStore("s3://bucket/OUT/smallcrop.tables")
    assert store.backend == "parquet"
    store.replace_partition("seed_scan_counts", one_image("a.png", 3), {"image": "a.png"})
    store.replace_partition("seed_scan_counts", one_image("a.png", 4), {"image": "a.png"})
    assert list(FakeS3.store) == [
        f"bucket/OUT/smallcrop.tables/seed_scan_counts/{pq.partition_id({'image': 'a.png'})}.parquet"
    ]
    assert store.read("seed_scan_counts").to_dict("list") == {"image": ["a.png"], "seed_count": [4]}
    assert store.query("SELECT sum(seed_count) AS n FROM seed_scan_counts")["n"].tolist() == [4]


def test_storage_options_reach_the_filesystem(monkeypatch):
    seen: list[dict] = []

    class OptionsS3(FakeS3):
        def __init__(self, *args, **kwargs):
            seen.append(kwargs)
            super().__init__()

    monkeypatch.setitem(FSSPEC_REGISTRY, "s3", OptionsS3)
    monkeypatch.setattr(FakeS3, "store", {})
    store = TableStore("s3://bucket/t", storage_options={"endpoint_url": "http://minio:9000"})
    assert store.tables() == []
    assert any(kwargs.get("endpoint_url") == "http://minio:9000" for kwargs in seen)


def test_nothing_is_opened_before_the_first_call():
    store = TableStore("s3://bucket/never/smallcrop.tables")
    assert store.backend == "parquet" and store._backend._fs is None
    try:
        import s3fs  # noqa: F401
    except ImportError:  # as in this project's environment: the failure comes at first use only
        with pytest.raises(ImportError, match="s3fs"):
            store.tables()


def test_many_partitions_read_in_one_query(parquet):
    """A table of 24 partitions is one view; WHERE and aggregates see every file."""
    for i in range(24):
        parquet.replace_partition("seed_scan_counts", one_image(f"img{i:02d}", i), {"image": f"img{i:02d}"})
    got = parquet.query(
        "SELECT count(*) AS n, sum(seed_count) AS s FROM seed_scan_counts WHERE seed_count >= ?", [12]
    )
    assert got.to_dict("list") == {"n": [12], "s": [int(np.arange(12, 24).sum())]}
    assert parquet.row_counts() == {"seed_scan_counts": 24}
