"""Zarr v3 files of a local store, read and written directly (no event loop).

zarr-python 3 runs every operation on a background asyncio loop, and every file and every codec
call on a thread beside it: on the 2-core development machine opening an array's metadata costs
~2 ms and reading a 3-element array ~2.3 ms, almost all of it threads handing work to each
other. A capture's fruitlet masks (9 small arrays) took 37 ms to read and ~90 ms to write that
way; the season's tracks step spent 7 of its 9 s opening groups.

This module reads and writes the one subset of Zarr v3 that :class:`~smallcrop_pipelines.
storage.arrays.ArrayStore` writes — a regular chunk grid, the default chunk keys (``c/i/j``),
codecs ``bytes`` then ``blosc`` — as plain files, with numcodecs' Blosc (what zarr itself calls)
on a small thread pool. The files are ordinary Zarr v3: zarr reads what this writes and this
reads what zarr wrote (both directions are tested). Anything else it finds (another codec, a
sharded or differently keyed array, a missing chunk) makes :func:`read_array` return ``None``,
and the caller reads it with zarr instead.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable
from concurrent.futures import Executor
from functools import lru_cache
from itertools import product
from typing import Any

import numpy as np
from numcodecs.blosc import Blosc

_METADATA = "zarr.json"


class TooManyAxesError(ValueError):
    """An index with more axes than the array has (the message says how many of each)."""


#: numpy dtype kinds and sizes -> Zarr v3 data type names (the dtypes the store accepts).
_DATA_TYPES = {
    ("b", 1): "bool",
    **{("i", n): f"int{8 * n}" for n in (1, 2, 4, 8)},
    **{("u", n): f"uint{8 * n}" for n in (1, 2, 4, 8)},
    **{("f", n): f"float{8 * n}" for n in (2, 4, 8)},
    **{("c", n): f"complex{8 * n}" for n in (8, 16)},
}
_NUMPY_TYPES = {name: np.dtype(name) for name in _DATA_TYPES.values()}
_SHUFFLES = {"noshuffle": Blosc.NOSHUFFLE, "shuffle": Blosc.SHUFFLE, "bitshuffle": Blosc.BITSHUFFLE}


@lru_cache(maxsize=64)
def _codec(cname: str, clevel: int, shuffle: str, typesize: int, blocksize: int = 0) -> Blosc:
    return Blosc.from_config(
        {
            "cname": cname,
            "clevel": clevel,
            "shuffle": _SHUFFLES[shuffle],
            "blocksize": blocksize,
            "typesize": typesize,
        }
    )


def _endian(dtype: np.dtype) -> str | None:
    if dtype.itemsize == 1:
        return None
    big = dtype.byteorder == ">" or (dtype.byteorder == "=" and np.little_endian is False)
    return "big" if big else "little"


def _fill_value(dtype: np.dtype) -> Any:
    if dtype.kind == "b":
        return False
    if dtype.kind in "iu":
        return 0
    if dtype.kind == "c":
        return [0.0, 0.0]
    return 0.0


def _write_file(path: str, data: bytes | memoryview) -> None:
    with open(path, "wb") as f:
        f.write(data)


def _chunk_path(folder: str, coords: tuple[int, ...]) -> str:
    return os.path.join(folder, "c", *map(str, coords))


def write_group_metadata(folder: str, attributes: dict[str, Any], *, temp_suffix: str | None = None) -> None:
    """``folder/zarr.json`` of a Zarr v3 group with ``attributes`` (the folder is created). With
    ``temp_suffix`` the file is written as ``zarr.json<temp_suffix>`` and renamed into place (a
    reader never sees part of it)."""
    os.makedirs(folder, exist_ok=True)
    meta = {"attributes": attributes, "zarr_format": 3, "node_type": "group"}
    data = json.dumps(meta, indent=2, allow_nan=False).encode()
    path = os.path.join(folder, _METADATA)
    if temp_suffix is None:
        _write_file(path, data)
        return
    _write_file(path + temp_suffix, data)
    os.replace(path + temp_suffix, path)


def read_group_attributes(folder: str) -> dict[str, Any]:
    """The attributes in ``folder/zarr.json`` (a group's).

    Raises:
        FileNotFoundError: no such group.
        ValueError: the file is not a Zarr v3 group's metadata.
    """
    with open(os.path.join(folder, _METADATA), "rb") as f:
        meta = json.loads(f.read())
    if meta.get("zarr_format") != 3 or meta.get("node_type") != "group":
        raise ValueError(f"{folder}: not a Zarr v3 group")
    return dict(meta.get("attributes") or {})


def write_array(
    folder: str,
    array: np.ndarray,
    chunks: tuple[int, ...],
    *,
    cname: str,
    clevel: int,
    shuffle: str,
    pool: Executor | None = None,
) -> None:
    """Write ``array`` as the Zarr v3 array ``folder`` (``bytes`` + ``blosc`` codecs, every chunk
    stored: edge chunks padded with the fill value, as zarr does). ``pool`` compresses and writes
    the chunks side by side (numcodecs' Blosc releases the GIL)."""
    dtype = array.dtype
    name = _DATA_TYPES[(dtype.kind, dtype.itemsize)]
    endian = _endian(dtype)
    bytes_codec: dict[str, Any] = {"name": "bytes"}
    if endian is not None:
        bytes_codec["configuration"] = {"endian": endian}
    meta = {
        "shape": list(array.shape),
        "data_type": name,
        "chunk_grid": {"name": "regular", "configuration": {"chunk_shape": list(chunks)}},
        "chunk_key_encoding": {"name": "default", "configuration": {"separator": "/"}},
        "fill_value": _fill_value(dtype),
        "codecs": [
            bytes_codec,
            {
                "name": "blosc",
                "configuration": {
                    "typesize": dtype.itemsize,
                    "cname": cname,
                    "clevel": clevel,
                    "shuffle": shuffle,
                    "blocksize": 0,
                },
            },
        ],
        "attributes": {},
        "zarr_format": 3,
        "node_type": "array",
        "storage_transformers": [],
    }
    os.makedirs(folder, exist_ok=True)
    _write_file(os.path.join(folder, _METADATA), json.dumps(meta, indent=2).encode())
    codec = _codec(cname, clevel, shuffle, dtype.itemsize)
    grid = [math.ceil(s / c) for s, c in zip(array.shape, chunks, strict=True)]
    stored = dtype.newbyteorder(">" if endian == "big" else "<") if endian else dtype

    def one(coords: tuple[int, ...]) -> None:
        part = array[tuple(slice(i * c, (i + 1) * c) for i, c in zip(coords, chunks, strict=True))]
        if part.shape != tuple(chunks):
            padded = np.zeros(chunks, dtype=stored)
            padded[tuple(slice(0, s) for s in part.shape)] = part
            part = padded
        data = np.ascontiguousarray(part, dtype=stored)
        path = _chunk_path(folder, coords)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        _write_file(path, codec.encode(data.reshape(-1).view(np.uint8)))

    _run(one, list(product(*(range(n) for n in grid))), pool)


def _run(fn: Callable[[tuple[int, ...]], Any], keys: list[tuple[int, ...]], pool: Executor | None) -> list:
    if pool is None or len(keys) < 2:
        return [fn(k) for k in keys]
    return list(pool.map(fn, keys))


def _layout(meta: dict[str, Any]) -> tuple[np.dtype, tuple[int, ...], tuple[int, ...], Blosc] | None:
    """dtype, shape, chunk shape and codec of an array's metadata, or ``None`` when it is not the
    subset this module reads."""
    try:
        if meta.get("zarr_format") != 3 or meta.get("node_type") != "array":
            return None
        if meta.get("storage_transformers") or meta["chunk_grid"]["name"] != "regular":
            return None
        keys = meta["chunk_key_encoding"]
        if keys["name"] != "default" or keys.get("configuration", {}).get("separator", "/") != "/":
            return None
        dtype = _NUMPY_TYPES.get(meta["data_type"])
        codecs = meta["codecs"]
        if dtype is None or len(codecs) != 2 or codecs[0]["name"] != "bytes" or codecs[1]["name"] != "blosc":
            return None
        endian = (codecs[0].get("configuration") or {}).get("endian")
        if dtype.itemsize > 1:
            if endian not in ("little", "big"):
                return None
            dtype = dtype.newbyteorder(">" if endian == "big" else "<")
        c = codecs[1]["configuration"]
        codec = _codec(
            c["cname"], int(c["clevel"]), c["shuffle"], int(c.get("typesize", 1)), int(c["blocksize"])
        )
        shape = tuple(int(s) for s in meta["shape"])
        chunks = tuple(int(s) for s in meta["chunk_grid"]["configuration"]["chunk_shape"])
    except (KeyError, TypeError, ValueError):
        return None
    if len(chunks) != len(shape) or any(c < 1 for c in chunks):
        return None
    return dtype, shape, chunks, codec


def read_array(
    folder: str, index: tuple[slice, ...] = (), *, pool: Executor | None = None
) -> np.ndarray | None:
    """``array[index]`` of the Zarr v3 array ``folder`` (``index``: slices with step 1 over the
    leading axes, as :meth:`ArrayStore.read_window` makes them), only the chunks it overlaps read;
    ``None`` when the array is not in the layout :func:`write_array` writes or a chunk is missing
    (the caller then asks zarr).

    Raises:
        FileNotFoundError: no array metadata at ``folder``.
        TooManyAxesError: ``index`` has more axes than the array.
    """
    with open(os.path.join(folder, _METADATA), "rb") as f:
        layout = _layout(json.loads(f.read()))
    if layout is None:
        return None
    dtype, shape, chunks, codec = layout
    if len(index) > len(shape):
        raise TooManyAxesError(f"{len(index)} axes for a {len(shape)}-d array")
    bounds = []
    for axis, size in enumerate(shape):
        s = index[axis] if axis < len(index) else slice(None)
        lo, hi, _step = s.indices(size)
        bounds.append((lo, max(lo, hi)))
    out = np.empty(tuple(hi - lo for lo, hi in bounds), dtype=dtype)
    if out.size == 0:
        return out
    ranges = [range(lo // c, -(-hi // c)) for (lo, hi), c in zip(bounds, chunks, strict=True)]
    keys = list(product(*ranges))

    def one(coords: tuple[int, ...]) -> bool:
        try:
            with open(_chunk_path(folder, coords), "rb") as f:
                raw = f.read()
        except FileNotFoundError:
            return False  # a chunk zarr left out (fill value): zarr fills it
        data = np.frombuffer(codec.decode(raw), dtype=dtype)
        if data.size != math.prod(chunks):
            return False
        data = data.reshape(chunks)
        src, dst = [], []
        for i, c, (lo, hi) in zip(coords, chunks, bounds, strict=True):
            a, b = max(lo, i * c), min(hi, (i + 1) * c)
            src.append(slice(a - i * c, b - i * c))
            dst.append(slice(a - lo, b - lo))
        out[tuple(dst)] = data[tuple(src)]
        return True

    if not all(_run(one, keys, pool)):
        return None
    return out
