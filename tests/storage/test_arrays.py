"""ArrayStore: exact round trips, atomic and idempotent writes, leftovers, key validation."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import threading
import time
import uuid
from pathlib import Path

import fsspec
import numpy as np
import pytest
import zarr

from smallcrop_pipelines.storage import arrays as arrays_module
from smallcrop_pipelines.storage import zarr_local
from smallcrop_pipelines.storage.arrays import ArrayStore, PartitionNotFoundError, check_name, chunk_shape

ASSET = "disparity"
PART = "2021-05-18__a1b2"


class Killed(BaseException):
    """Stands in for SIGKILL: no `except Exception` and no cleanup of ours may catch it."""


@pytest.fixture(params=["local", "memory"])
def store(request, tmp_path):
    if request.param == "local":
        yield ArrayStore(tmp_path / "smallcrop.zarr")
        return
    root = f"memory://test-{uuid.uuid4().hex}/smallcrop.zarr"
    yield ArrayStore(root)
    forget_memory(root)


def forget_memory(url: str) -> None:
    """Drop a memory:// test root (the memory filesystem is process-global)."""
    fs = fsspec.filesystem("memory")
    top = url.removeprefix("memory:/").rsplit("/", 1)[0]
    if fs.exists(top):
        fs.rm(top, recursive=True)


def listing(store: ArrayStore, asset: str = ASSET) -> list[str]:
    """What is physically under the asset folder (leftovers included)."""
    b = store._backend
    return sorted(n for n in b.names(b.join(asset)) if n != "zarr.json")


def sample_arrays(seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    disparity = rng.uniform(1, 80, (600, 700)).astype(np.float32)  # 2×2 chunks of 512²
    disparity[rng.random(disparity.shape) < 0.3] = np.nan
    disparity[0, :4] = [-0.0, np.inf, -np.inf, 0.0]
    disparity[1:, 520:] = np.nan  # a whole chunk of NaN is still stored exactly
    return {
        "left": rng.integers(0, 256, (37, 53, 3), dtype=np.uint8),
        "disparity_px": disparity,
        "labels": rng.integers(-1, 40, (37, 53), dtype=np.int32),
        "points_m": rng.normal(size=(1000, 3)).astype(np.float32),
        "no_points": np.zeros((0, 3), np.float32),
        "scale": np.array(0.25),
        "valid": rng.random((5, 7)) > 0.5,
        "ids": np.arange(5, dtype=np.int64),
        "counts": np.arange(6, dtype=np.uint16).reshape(2, 3),
        "spectrum": (rng.normal(size=4) + 1j).astype(np.complex64),
        "big_endian": np.arange(4, dtype=">f8") / 3,
        "transposed": np.arange(12, dtype=np.float64).reshape(3, 4).T,  # a non-contiguous view
        "fortran": np.asfortranarray(np.arange(6, dtype=np.int16).reshape(2, 3)),
    }


def assert_same(back: dict[str, np.ndarray], expected: dict[str, np.ndarray]) -> None:
    assert sorted(back) == sorted(expected)
    for name, want in expected.items():
        got = back[name]
        assert isinstance(got, np.ndarray), name
        assert got.dtype.str == want.dtype.str, (name, got.dtype.str, want.dtype.str)
        assert got.shape == want.shape, name
        # bit-for-bit: NaN positions, -0.0, inf all preserved
        assert np.ascontiguousarray(got).tobytes() == np.ascontiguousarray(want).tobytes(), name


# ----------------------------------------------------------------------------- round trips


def test_round_trip_every_dtype_and_shape(store):
    expected = sample_arrays()
    location = store.write(ASSET, PART, expected, attrs={"rig": {"fx": 1750.0}, "n": [1, 2]})
    assert location == f"{store.url}/{ASSET}/{PART}"
    assert_same(store.read(ASSET, PART), expected)
    assert_same({"labels": store.read_array(ASSET, PART, "labels")}, {"labels": expected["labels"]})
    assert store.attrs(ASSET, PART) == {"rig": {"fx": 1750.0}, "n": [1, 2]}
    assert store.exists(ASSET, PART)
    assert store.partitions(ASSET) == [PART]


def test_partitions_lists_every_written_key_and_nothing_else(store):
    for key in ["b", "a.1", "2021-05-18__x"]:
        store.write(ASSET, key, {"x": np.zeros(2)})
    store.write("other", "z", {"x": np.zeros(2)})
    assert store.partitions(ASSET) == ["2021-05-18__x", "a.1", "b"]
    assert store.partitions("never_written") == []
    assert not store.exists(ASSET, "z")
    assert list(store.groups()) == [(ASSET, "2021-05-18__x"), (ASSET, "a.1"), (ASSET, "b"), ("other", "z")]


def test_empty_group_holds_attrs_only(store):
    store.write(ASSET, PART, {}, attrs={"valid_fraction": 0.0})
    assert store.read(ASSET, PART) == {}
    assert store.attrs(ASSET, PART) == {"valid_fraction": 0.0}


def test_stored_with_blosc_zstd_and_image_chunking(tmp_path):
    store = ArrayStore(tmp_path / "s.zarr")
    store.write(ASSET, PART, {"left": np.zeros((1080, 1440, 3), np.uint8)})
    meta = json.loads((tmp_path / "s.zarr" / ASSET / PART / "left" / "zarr.json").read_text())
    assert meta["zarr_format"] == 3
    assert meta["chunk_grid"]["configuration"]["chunk_shape"] == [512, 512, 3]
    codecs = [c["name"] for c in meta["codecs"]]
    assert codecs == ["bytes", "blosc"]
    assert meta["codecs"][1]["configuration"]["cname"] == "zstd"
    # the group is an ordinary Zarr v3 group that zarr itself can open
    group = zarr.open_group(str(tmp_path / "s.zarr"), path=f"{ASSET}/{PART}", mode="r")
    assert group["left"].shape == (1080, 1440, 3)


def test_cold_reads_are_exact_and_zarr_reads_what_the_store_wrote(tmp_path, monkeypatch):
    """A local store writes its files itself (``zarr_local``): read back by another process
    (nothing cached) every dtype, shape, NaN payload and byte order is exact, and zarr reads the
    same values from the same files."""
    expected = sample_arrays(3)
    ArrayStore(tmp_path / "s.zarr").write(ASSET, PART, expected, attrs={"v": 1})
    monkeypatch.setattr(arrays_module, "_CACHE", arrays_module._ArrayCache(0))
    fresh = ArrayStore(tmp_path / "s.zarr")
    assert_same(fresh.read(ASSET, PART), expected)
    assert fresh.attrs(ASSET, PART) == {"v": 1}
    group = zarr.open_group(str(tmp_path / "s.zarr"), path=f"{ASSET}/{PART}", mode="r")
    assert group.attrs["v"] == 1
    for name, want in expected.items():
        got = np.asarray(group[name][...])
        assert got.shape == want.shape and got.dtype == want.dtype, name  # == ignores byte order
        assert np.array_equal(got, want, equal_nan=want.dtype.kind in "fc"), name


def test_the_store_reads_groups_zarr_wrote_and_other_layouts_through_zarr(tmp_path, monkeypatch):
    """Stores written by zarr itself (the store's writes before ``zarr_local``) read exactly; an
    array in a layout ``zarr_local`` does not read (another codec, a sharded array, a chunk left
    out) is read by zarr instead."""
    root = tmp_path / "s.zarr"
    expected = sample_arrays(4)
    group = zarr.open_group(str(root), path=f"{ASSET}/{PART}", mode="w", attributes={"v": 2})
    for name, array in expected.items():
        group.create_array(
            name,
            data=array,
            chunks=chunk_shape(array.shape, array.dtype.itemsize),
            compressors=[arrays_module._compressor(array.dtype)],
            config={"write_empty_chunks": True},
        )
    group.create_array("gzipped", data=np.arange(10.0), chunks=(4,), compressors=[zarr.codecs.GzipCodec()])
    group.create_array("sharded", data=np.arange(64).reshape(8, 8), chunks=(2, 2), shards=(4, 4))
    sparse = np.zeros(8)
    sparse[:2] = 1.0
    group.create_array(  # the all-zero chunk is not stored: zarr fills it
        "sparse", data=sparse, chunks=(4,), compressors=[arrays_module._compressor(sparse.dtype)]
    )
    assert not (root / ASSET / PART / "sparse" / "c" / "1").exists()
    monkeypatch.setattr(arrays_module, "_CACHE", arrays_module._ArrayCache(0))
    back = ArrayStore(root).read(ASSET, PART)
    assert np.array_equal(back.pop("gzipped"), np.arange(10.0))
    assert np.array_equal(back.pop("sharded"), np.arange(64).reshape(8, 8))
    assert np.array_equal(back.pop("sparse"), sparse)
    # zarr wrote the big-endian array as little-endian bytes: its values come back, native order
    assert back["big_endian"].dtype.str == "<f8" and np.array_equal(
        back.pop("big_endian"), expected.pop("big_endian")
    )
    assert_same(back, expected)
    assert ArrayStore(root).attrs(ASSET, PART) == {"v": 2}
    window = ArrayStore(root).read_window(ASSET, PART, "disparity_px", ((500, 600), (510, 530)))
    assert window.tobytes() == expected["disparity_px"][500:600, 510:530].tobytes()
    layout = zarr_local._layout(json.loads((root / ASSET / PART / "gzipped" / "zarr.json").read_text()))
    assert layout is None  # gzip: not the direct path's


@pytest.mark.parametrize(
    ("shape", "itemsize", "chunks"),
    [
        ((1080, 1440, 3), 1, (512, 512, 3)),  # RGB image
        ((1080, 1440), 4, (512, 512)),  # float32 disparity / int32 mask
        ((100_000, 3), 4, (65536, 3)),  # point cloud
        ((10, 3), 4, (10, 3)),  # small: one chunk
        ((0, 3), 4, (1, 3)),  # empty: chunks stay >= 1
        ((), 8, ()),  # 0-d
        ((5_000_000,), 1, (1 << 20,)),
    ],
)
def test_chunk_shape(shape, itemsize, chunks):
    assert chunk_shape(shape, itemsize) == chunks


# ----------------------------------------------------------------------------- idempotence


def test_rewrite_replaces_without_leftovers(store):
    store.write(ASSET, PART, {"a": np.zeros(3), "gone": np.ones(2)}, attrs={"v": 1})
    newest = {"a": np.arange(3.0)}
    store.write(ASSET, PART, newest, attrs={"v": 2})
    assert_same(store.read(ASSET, PART), newest)  # the array only the first version had is gone
    assert store.attrs(ASSET, PART) == {"v": 2}
    assert listing(store) == [PART]
    assert store.partitions(ASSET) == [PART]


# ----------------------------------------------------------------------------- atomicity


def test_failed_write_leaves_previous_version_whole(store, monkeypatch):
    old = sample_arrays(1)
    store.write(ASSET, PART, old, attrs={"v": "old"})
    # the third array fails (a local store writes its files itself, other stores through zarr)
    real_create, real_local = zarr.Group.create_array, arrays_module._write_array_local
    calls = []

    def fail_third(name):
        calls.append(name)
        if len(calls) == 3:
            raise OSError("disk full")

    def failing(self, name, **kwargs):
        fail_third(name)
        return real_create(self, name, **kwargs)

    def failing_local(folder, array):
        fail_third(folder)
        return real_local(folder, array)

    monkeypatch.setattr(zarr.Group, "create_array", failing)
    monkeypatch.setattr(arrays_module, "_write_array_local", failing_local)
    with pytest.raises(OSError, match="disk full"):
        store.write(ASSET, PART, sample_arrays(2), attrs={"v": "new"})
    monkeypatch.undo()
    assert_same(store.read(ASSET, PART), old)
    assert store.attrs(ASSET, PART) == {"v": "old"}
    assert listing(store) == [PART]  # the half-written temp group was removed


def test_killed_after_temp_group_written(store, monkeypatch):
    """Killed before anything is moved: the temp group is ignored, then cleaned by the next write."""
    old = {"x": np.arange(4.0)}
    store.write(ASSET, PART, old)

    def kill(*args, **kwargs):
        raise Killed

    monkeypatch.setattr(ArrayStore, "_install", kill)
    with pytest.raises(Killed):
        store.write(ASSET, PART, {"x": np.zeros(4)})
    monkeypatch.undo()
    assert [n.split("~")[1] for n in listing(store) if "~" in n] == ["tmp"]  # the leftover is there
    assert store.partitions(ASSET) == [PART]
    assert_same(store.read(ASSET, PART), old)

    newest = {"x": np.full(4, 7.0)}
    store.write(ASSET, PART, newest)
    assert_same(store.read(ASSET, PART), newest)
    assert listing(store) == [PART]


def test_temp_group_of_never_completed_partition_is_invisible(store, monkeypatch):
    monkeypatch.setattr(ArrayStore, "_install", lambda *a, **k: (_ for _ in ()).throw(Killed()))
    with pytest.raises(Killed):
        store.write(ASSET, "fresh", {"x": np.zeros(4)})
    monkeypatch.undo()
    assert len(listing(store)) == 1  # only the temp group
    assert not store.exists(ASSET, "fresh")
    assert store.partitions(ASSET) == []
    with pytest.raises(PartitionNotFoundError, match="fresh"):
        store.read(ASSET, "fresh")


def test_killed_between_the_two_moves_falls_back_to_previous(store, monkeypatch):
    """Old version moved aside, new one not yet in: readers still get the old one, whole."""
    old = sample_arrays(3)
    store.write(ASSET, PART, old, attrs={"v": "old"})
    real_move = arrays_module._Backend.move
    moves = []

    def move(self, src, dst):
        moves.append(dst)
        if len(moves) == 2:  # the move of the new version into place
            raise Killed
        real_move(self, src, dst)

    monkeypatch.setattr(arrays_module._Backend, "move", move)
    with pytest.raises(Killed):
        store.write(ASSET, PART, sample_arrays(4), attrs={"v": "new"})
    monkeypatch.undo()
    assert PART not in listing(store)  # the real name is empty right now
    assert store.exists(ASSET, PART)
    assert store.partitions(ASSET) == [PART]
    assert_same(store.read(ASSET, PART), old)
    assert store.attrs(ASSET, PART) == {"v": "old"}

    newest = sample_arrays(5)
    store.write(ASSET, PART, newest)
    assert_same(store.read(ASSET, PART), newest)
    assert listing(store) == [PART]


def test_object_store_half_copied_group_is_not_whole(monkeypatch):
    """memory:// moves are copies: killed mid-copy, the real name holds objects but no zarr.json."""
    root = f"memory://test-{uuid.uuid4().hex}/s.zarr"
    store = ArrayStore(root)
    assert not store.is_local
    # "zz" sorts after the group's zarr.json: the marker must still be copied last
    old = {"x": np.arange(10.0), "zz": np.ones((3, 3), np.int32)}
    store.write(ASSET, PART, old)
    fs = store._backend.fs
    real_copy = type(fs).copy
    copies = []

    def copy(self, sources, targets, **kwargs):
        copies.append(sources)
        if len(copies) == 2:  # new version into place: copy all but the marker, then die
            real_copy(self, sources[:-1], targets[:-1], **kwargs)
            raise Killed
        return real_copy(self, sources, targets, **kwargs)

    monkeypatch.setattr(type(fs), "copy", copy)
    with pytest.raises(Killed):
        store.write(ASSET, PART, {"x": np.zeros(10), "zz": np.zeros((3, 3), np.int32)})
    monkeypatch.undo()
    assert "~tmp~" in copies[1][-1] and copies[1][-1].endswith("/zarr.json")  # the marker goes last
    assert fs.exists(f"{store._backend.join(ASSET, PART)}/x/zarr.json")  # half there...
    assert not fs.exists(f"{store._backend.join(ASSET, PART)}/zarr.json")  # ...but not whole
    assert_same(store.read(ASSET, PART), old)  # readers take the whole ~old~ version
    newest = {"x": np.full(10, 2.0)}
    store.write(ASSET, PART, newest)
    assert_same(store.read(ASSET, PART), newest)
    assert listing(store) == [PART]
    forget_memory(root)


def test_install_error_after_moving_old_aside_keeps_the_old_version(store, monkeypatch):
    """An ordinary error (not a kill) between the two moves: the old version must not be tidied away."""
    old = {"x": np.arange(3.0)}
    store.write(ASSET, PART, old)
    real_move = arrays_module._Backend.move
    moves = []

    def move(self, src, dst):
        moves.append(dst)
        if len(moves) == 2:
            raise OSError("network gone")
        real_move(self, src, dst)

    monkeypatch.setattr(arrays_module._Backend, "move", move)
    with pytest.raises(OSError, match="network gone"):
        store.write(ASSET, PART, {"x": np.zeros(3)})
    monkeypatch.undo()
    assert_same(store.read(ASSET, PART), old)


def test_temp_group_that_lost_its_marker_is_not_installed(store, monkeypatch):
    """If the temp group stopped being whole (someone removed it), it must not replace the real one."""
    old = {"x": np.arange(3.0)}
    store.write(ASSET, PART, old)

    def vandalise(self, path):  # runs where the temp group would be flushed, just before install
        if self.local:
            os.remove(f"{path}/zarr.json")
        else:
            self.fs.rm_file(f"{path}/zarr.json")

    monkeypatch.setattr(arrays_module._Backend, "sync", vandalise)
    with pytest.raises(RuntimeError, match="temp group is not whole"):
        store.write(ASSET, PART, {"x": np.zeros(3)})
    monkeypatch.undo()
    assert_same(store.read(ASSET, PART), old)


KILL_SCRIPT = textwrap.dedent(
    """
    import os, sys
    import numpy as np
    from smallcrop_pipelines.storage.arrays import ArrayStore
    real_rename = os.rename
    count = [0]
    def rename(src, dst):
        count[0] += 1
        if count[0] == int(sys.argv[2]):
            os._exit(9)  # a real kill: no exception handler, no finally, no atexit
        real_rename(src, dst)
    os.rename = rename
    ArrayStore(sys.argv[1]).write("disparity", "p", {"x": np.full((300, 300), 2.0, np.float32)})
    """
)


@pytest.mark.parametrize("kill_at_rename", [1, 2])
def test_process_killed_mid_write_never_exposes_half_a_group(tmp_path, kill_at_rename):
    root = tmp_path / "s.zarr"
    old = {"x": np.full((300, 300), 1.0, np.float32)}
    ArrayStore(root).write(ASSET, "p", old)
    result = subprocess.run(
        [sys.executable, "-c", KILL_SCRIPT, str(root), str(kill_at_rename)],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])},
    )
    assert result.returncode == 9, result.stderr
    store = ArrayStore(root)
    assert any("~" in n for n in os.listdir(root / ASSET))  # it did die mid-write
    assert store.partitions(ASSET) == ["p"]
    assert_same(store.read(ASSET, "p"), old)
    store.write(ASSET, "p", {"x": np.full((300, 300), 3.0, np.float32)})
    assert float(store.read_array(ASSET, "p", "x")[0, 0]) == 3.0
    assert sorted(os.listdir(root / ASSET)) == ["p", "zarr.json"]


def test_read_retries_when_partition_is_replaced_while_reading(store, monkeypatch):
    first = {"x": np.zeros(5)}
    second = {"x": np.ones(5)}
    store.write(ASSET, PART, first)
    real_load = arrays_module._load
    calls = []

    def load_then_replace(group, name, index=()):
        data = real_load(group, name, index)
        if not calls:
            store.write(ASSET, PART, second)  # a writer replaces the partition mid-read
        calls.append(1)
        return data

    monkeypatch.setattr(arrays_module, "_load", load_then_replace)
    monkeypatch.setattr(arrays_module, "_CACHE", arrays_module._ArrayCache(0))  # read from the files
    assert_same(store.read(ASSET, PART), second)  # never the stale snapshot
    assert len(calls) == 2


def test_a_partition_missed_mid_replacement_on_several_looks_is_still_found(store, monkeypatch):
    """Each look (the real name, then the ``~old~`` versions) can fall between another writer's
    moves; a few such looks in a row (CI caught two, under four writers) still find the version."""
    store.write(ASSET, PART, {"x": np.arange(3.0)})
    backend = store._backend
    real_is_whole = backend.is_whole
    missed = []

    def caught_between_moves(path):
        if len(missed) < 3:  # three looks in a row see neither the real name nor an old version
            missed.append(path)
            return False
        return real_is_whole(path)

    monkeypatch.setattr(backend, "is_whole", caught_between_moves)
    assert_same(store.read(ASSET, PART), {"x": np.arange(3.0)})
    assert len(missed) == 3
    with pytest.raises(PartitionNotFoundError):  # one that is not there is still not found
        store.read(ASSET, "2021-05-18__none")


# ----------------------------------------------------------------------------- delete


def test_delete_removes_partition_and_its_leftovers(store, monkeypatch):
    store.write(ASSET, PART, {"x": np.zeros(2)})
    store.write(ASSET, "keep", {"x": np.ones(2)})
    real_move = arrays_module._Backend.move
    moves = []

    def move(self, src, dst):
        moves.append(dst)
        if len(moves) == 2:
            raise Killed
        real_move(self, src, dst)

    monkeypatch.setattr(arrays_module._Backend, "move", move)
    with pytest.raises(Killed):
        store.write(ASSET, PART, {"x": np.full(2, 5.0)})  # leaves PART~old~ and PART~tmp~
    monkeypatch.undo()
    store.delete(ASSET, PART)
    assert not store.exists(ASSET, PART)  # the ~old~ version is not resurrected
    assert listing(store) == ["keep"]
    store.delete(ASSET, PART)  # deleting again is a no-op
    assert_same(store.read(ASSET, "keep"), {"x": np.ones(2)})


def test_missing_partition_and_array(store):
    with pytest.raises(PartitionNotFoundError, match=PART):
        store.read(ASSET, PART)
    with pytest.raises(PartitionNotFoundError):
        store.attrs(ASSET, PART)
    store.write(ASSET, PART, {"x": np.zeros(2)})
    with pytest.raises(KeyError, match=r"no array 'y' \(has \['x'\]\)"):
        store.read_array(ASSET, PART, "y")


# ----------------------------------------------------------------------------- validation


@pytest.mark.parametrize("bad", ["", "a/b", ".", "..", "a~b", "a b", "__x", "zarr.json", "ü", 3, None])
@pytest.mark.parametrize("argument", ["asset", "partition"])
def test_keys_are_validated(store, bad, argument):
    kwargs = {"asset": ASSET, "partition": PART, argument: bad}
    with pytest.raises(ValueError, match=f"^{argument} must be"):
        store.write(kwargs["asset"], kwargs["partition"], {"x": np.zeros(1)})
    with pytest.raises(ValueError, match=f"^{argument} must be"):
        store.read(kwargs["asset"], kwargs["partition"])
    with pytest.raises(ValueError, match=f"^{argument} must be"):
        store.exists(kwargs["asset"], kwargs["partition"])
    with pytest.raises(ValueError, match=f"^{argument} must be"):
        store.delete(kwargs["asset"], kwargs["partition"])
    assert listing(store) == []


@pytest.mark.parametrize("good", ["2021-05-18__a1b2", "a", "A.b-c_d", ".hidden", "0"])
def test_good_keys_pass(good):
    assert check_name(good, "partition") == good


@pytest.mark.parametrize(
    ("arrays", "match"),
    [
        ({"x": np.array(["a", "b"])}, r"arrays\['x'\] has dtype <U1"),
        ({"x": np.array([{"a": 1}], dtype=object)}, r"arrays\['x'\] has dtype object"),
        ({"x": np.array(["2021-05-18"], dtype="datetime64[D]")}, r"arrays\['x'\] has dtype datetime64"),
        ({"x": [1, 2, 3]}, r"arrays\['x'\] must be a numpy ndarray"),
        ({"a/b": np.zeros(1)}, r"arrays key must be"),
        ([np.zeros(1)], r"arrays must be a dict"),
    ],
)
def test_bad_arrays_are_refused_before_anything_is_written(store, arrays, match):
    with pytest.raises(ValueError, match=match):
        store.write(ASSET, PART, arrays)
    assert listing(store) == []


@pytest.mark.parametrize(
    ("attrs", "match"),
    [
        ({"median_depth_m": float("nan")}, "JSON-serialisable without NaN"),
        ({"n": np.int64(3)}, "JSON-serialisable"),
        ({"_smallcrop": 1}, "reserved"),
    ],
)
def test_bad_attrs_are_refused(store, attrs, match):
    with pytest.raises(ValueError, match=match):
        store.write(ASSET, PART, {"x": np.zeros(1)}, attrs=attrs)
    assert not store.exists(ASSET, PART)


def test_urls(tmp_path):
    assert ArrayStore(f"file://{tmp_path}/a.zarr").url == str(tmp_path / "a.zarr")
    assert ArrayStore(f"file://{tmp_path}/a.zarr").is_local
    assert ArrayStore(tmp_path / "a.zarr").url == str(tmp_path / "a.zarr")
    with pytest.raises(ValueError, match="url must be"):
        ArrayStore("")


# ----------------------------------------------------------------------------- concurrent writers


def test_leftover_of_a_live_writer_is_kept_until_stale(tmp_path, monkeypatch):
    """Another live process's temp group is not cleaned away (it may still be writing)."""
    live = f"{time.time_ns():016x}.{os.getppid()}.abcdef12.{arrays_module._host()}"
    monkeypatch.setattr(arrays_module, "_token", lambda: live)
    monkeypatch.setattr(ArrayStore, "_install", lambda *a, **k: (_ for _ in ()).throw(Killed()))
    store = ArrayStore(tmp_path / "s.zarr")
    with pytest.raises(Killed):
        store.write(ASSET, PART, {"x": np.zeros(2)})
    monkeypatch.undo()
    store.write(ASSET, PART, {"x": np.ones(2)})
    assert listing(store) == [PART, f"{PART}~tmp~{live}"]  # the parent process is alive: kept
    ArrayStore(tmp_path / "s.zarr", stale_after_s=0).write(ASSET, PART, {"x": np.ones(2)})
    assert listing(store) == [PART]  # too old now: cleaned


def test_is_stale():
    host = arrays_module._host()
    now = f"{time.time_ns():016x}"
    finished = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True
    )
    dead_pid = int(finished.stdout)
    assert arrays_module.is_stale(f"{now}.{dead_pid}.00000000.{host}", stale_after_s=3600)
    assert not arrays_module.is_stale(f"{now}.{os.getppid()}.00000000.{host}", stale_after_s=3600)
    assert arrays_module.is_stale(f"{now}.{os.getppid()}.00000000.{host}", stale_after_s=0)
    assert not arrays_module.is_stale(f"{now}.{dead_pid}.00000000.other-host", stale_after_s=3600)
    assert arrays_module.is_stale("not-a-token", stale_after_s=3600)
    token = arrays_module._token()
    assert arrays_module.is_stale(token, stale_after_s=3600)  # this process, no write in flight
    with arrays_module._in_flight(token):
        assert not arrays_module.is_stale(token, stale_after_s=3600)


def test_concurrent_writers_of_one_partition_never_expose_a_mix(tmp_path):
    """Four threads rewrite one partition while a reader reads: every read is one whole version.

    A smoke test of the invariants under contention (it is not sure to hit every interleaving);
    the deterministic tests above pin each mechanism (fallback, retry, leftovers) one by one.
    """
    store = ArrayStore(tmp_path / "s.zarr")
    store.write(ASSET, PART, {"a": np.zeros(64, np.float32), "b": np.zeros((8, 8), np.int32)})
    stop = threading.Event()
    failures: list[BaseException] = []
    reader_errors: list[BaseException] = []
    seen: set[int] = set()

    def writer(value: int) -> None:
        for _ in range(4):
            try:
                store.write(ASSET, PART, {"a": np.full((64, 64), value, np.float32), "b": np.full(8, value)})
            except (OSError, RuntimeError) as err:  # lost a race with another writer: allowed
                failures.append(err)

    def reader() -> None:
        while not stop.is_set():
            try:
                got = store.read(ASSET, PART)
            except RuntimeError as err:  # replaced too often while reading: allowed under this load
                assert "while being read" in str(err)
                continue
            except BaseException as err:  # anything else fails the test (threads don't)
                reader_errors.append(err)
                return
            values = {float(v) for v in np.unique(got["a"])} | {float(v) for v in np.unique(got["b"])}
            if len(values) != 1:  # one version, never a mix of two
                reader_errors.append(AssertionError(f"mixed versions {values}"))
            seen.add(int(values.pop()))

    threads = [threading.Thread(target=writer, args=(v,)) for v in (1, 2, 3, 4)]
    watcher = threading.Thread(target=reader)
    watcher.start()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    stop.set()
    watcher.join()
    assert not reader_errors, reader_errors
    assert len(failures) < 16  # most writes succeed
    final = store.read(ASSET, PART)
    assert len({float(v) for v in np.unique(final["a"])}) == 1
    store.write(ASSET, PART, {"a": np.zeros(1, np.float32)})  # no writer in flight any more
    assert listing(store) == [PART]


def test_the_process_cache_returns_copies_of_the_version_read(tmp_path, monkeypatch):
    store = ArrayStore(tmp_path / "s.zarr")
    image = np.arange(24, dtype=np.uint8).reshape(2, 4, 3)
    store.write("frames", "k", {"left": image})
    loads = []
    real_load = arrays_module._load
    monkeypatch.setattr(arrays_module, "_load", lambda *a: loads.append(1) or real_load(*a))
    got = store.read_array("frames", "k", "left")
    assert loads == [] and np.array_equal(got, image)  # written by this process: no chunk read
    got[:] = 0  # the caller's copy
    assert np.array_equal(store.read("frames", "k")["left"], image)
    # a new version has another token: its own arrays come back, never the old entry
    store.write("frames", "k", {"left": image + 1})
    assert np.array_equal(ArrayStore(tmp_path / "s.zarr").read_array("frames", "k", "left"), image + 1)
    small = arrays_module._ArrayCache(100)
    small.put(("u", "a", "t1", "x"), np.zeros(80, np.uint8))
    small.put(("u", "a", "t2", "x"), np.zeros(80, np.uint8))  # over budget: the oldest goes
    assert small.get(("u", "a", "t1", "x")) is None and small.get(("u", "a", "t2", "x")) is not None


def test_read_window_returns_the_part_from_chunks_or_cache(tmp_path, monkeypatch):
    path = tmp_path / "s.zarr"
    image = np.random.default_rng(0).integers(0, 255, size=(700, 900, 3), dtype=np.uint8)
    disparity = np.random.default_rng(1).normal(size=(700, 900)).astype(np.float32)
    disparity[5, 600] = np.nan
    ArrayStore(path).write("frames", "k", {"left": image, "d": disparity})
    fresh = ArrayStore(path)  # another process: nothing cached for this version
    monkeypatch.setattr(arrays_module, "_CACHE", arrays_module._ArrayCache(0))
    part = fresh.read_window("frames", "k", "left", ((10, 530), (590, 901)))  # end clipped
    assert part.shape == (520, 310, 3) and np.array_equal(part, image[10:530, 590:900])
    d = fresh.read_window("frames", "k", "d", ((0, 20), (595, 605)))
    assert np.array_equal(d, disparity[0:20, 595:605], equal_nan=True) and d.dtype == np.float32
    with pytest.raises(ValueError, match="read_window frames/k/d: 3 axes for a 2-d array"):
        fresh.read_window("frames", "k", "d", ((0, 1),) * 3)  # from the files
    url = f"memory://test-{uuid.uuid4().hex}/s.zarr"
    ArrayStore(url).write("frames", "k", {"d": disparity})
    try:
        with pytest.raises(ValueError, match="read_window frames/k/d: 3 axes for a 2-d array"):
            ArrayStore(url).read_window("frames", "k", "d", ((0, 1),) * 3)  # through zarr
    finally:
        forget_memory(url)
    # from the cache: cut from the whole array, a copy the caller may write into
    monkeypatch.setattr(arrays_module, "_CACHE", arrays_module._ArrayCache(1 << 24))
    store = ArrayStore(path)
    store.write("frames", "k", {"left": image})
    cut = store.read_window("frames", "k", "left", ((1, 3), (2, 4)))
    cut[:] = 0
    assert np.array_equal(store.read_window("frames", "k", "left", ((1, 3), (2, 4))), image[1:3, 2:4])
    with pytest.raises(ValueError, match="bad range"):
        store.read_window("frames", "k", "left", ((5, 2),))
    with pytest.raises(ValueError, match="read_window frames/k/left: 4 axes for a 3-d array"):
        store.read_window("frames", "k", "left", ((0, 1),) * 4)  # from the cache
    with pytest.raises(KeyError, match="no array 'right'"):
        store.read_window("frames", "k", "right", ((0, 1),))


def test_a_group_created_by_another_process_between_check_and_create_is_fine(tmp_path, monkeypatch):
    """Two batch workers writing their first captures into a new store both create the root and
    asset groups. Through zarr (object stores) ``mode="a"`` checks then creates, and the loser of
    that race got ``ContainsGroupError`` (seen in CI: a capture failed with "A group exists in
    store ... at path ''"): the writer now takes an existing group as it is. A local store writes
    the group's metadata to a temp name and renames it: the loser replaces it with the same file."""
    real = zarr.open_group
    raced: list[str] = []

    def racing_open_group(store, *args, path="", mode="a", **kw):
        if mode == "a" and path not in raced:
            raced.append(path)
            real(store, *args, path=path, mode=mode, **kw)  # "the other process" creates it...
            raise zarr.errors.ContainsGroupError(f"A group exists in store at path {path!r}.")
        return real(store, *args, path=path, mode=mode, **kw)

    monkeypatch.setattr(arrays_module.zarr, "open_group", racing_open_group)
    url = f"memory://test-{uuid.uuid4().hex}/race.zarr"
    store = ArrayStore(url)
    store.write("disparities", "a" * 8, {"disparity_px": np.ones((4, 4), np.float32)})
    assert raced == ["", "disparities"]
    monkeypatch.setattr(arrays_module.zarr, "open_group", real)
    assert np.array_equal(store.read_array("disparities", "a" * 8, "disparity_px"), np.ones((4, 4)))
    forget_memory(url)

    # local: the other process's group appears after the check; the rename replaces it, no error
    real_isfile = os.path.isfile
    checked: list[str] = []

    def isfile_then_created(path):
        there = real_isfile(path)
        if path.endswith("zarr.json") and path not in checked:
            checked.append(path)
            arrays_module.zarr_local.write_group_metadata(os.path.dirname(path), {})  # "the other process"
            return there
        return there

    monkeypatch.setattr(arrays_module.os.path, "isfile", isfile_then_created)
    local = ArrayStore(tmp_path / "race.zarr")
    local.write("disparities", "a" * 8, {"disparity_px": np.ones((4, 4), np.float32)})
    monkeypatch.setattr(arrays_module.os.path, "isfile", real_isfile)
    assert len(checked) >= 2
    assert np.array_equal(local.read_array("disparities", "a" * 8, "disparity_px"), np.ones((4, 4)))
    assert zarr.open_group(str(tmp_path / "race.zarr"), path="disparities", mode="r").attrs.asdict() == {}
