"""Array store: one Zarr v3 group per (asset, partition), written atomically.

Layout under the store root (internal; CONTRACTS.md §6 names only the root,
``OUT/smallcrop.zarr``)::

    <root>/zarr.json                       root group
    <root>/<asset>/zarr.json               one group per asset
    <root>/<asset>/<partition>/            one group per partition: its arrays + attributes
    <root>/<asset>/<partition>~tmp~<token> a write in progress (or killed): ignored by readers
    <root>/<asset>/<partition>~old~<token> the previous version while it is being replaced
    <root>/<asset>/<partition>~del~<token> a partition being deleted

Asset names, partition keys and array names are opaque strings of ``[A-Za-z0-9._-]`` (not
``.``/``..``, not starting with ``__``, which Zarr reserves, and not ``zarr.json``), so ``~``
can never occur in a real name and a leftover cannot be mistaken for a partition.

A partition is *whole* when its group metadata ``<partition>/zarr.json`` exists: it is the
last object to arrive when a group is moved in and the first to go when one is removed.

Write protocol (:meth:`ArrayStore.write`): write the whole group under ``~tmp~<token>``; move
the current version (if any) aside to ``~old~<token>``; move the new one in; delete the old one;
then delete the partition's other leftovers that belong to no live write: temp groups and old
versions of killed writes. A token names its writer (``<time>.<pid>.<random>.<host>``): a
leftover of a process that is gone (same host) is cleaned by the next write of that partition;
one written on another host (another pod) only once it is older than ``stale_after_s`` (1 h),
since that process cannot be asked. Readers never look at ``~tmp~`` groups.

- Local filesystem (a path or ``file://``): every move is one ``os.rename`` of a directory in
  the same folder, which POSIX makes atomic, and the temp group's files are fsync'ed before it
  is renamed. A process killed at any point leaves the real name either absent, or holding a
  whole version (old or new), never a mix; between the two renames the previous version is
  still whole under ``~old~`` and readers fall back to it.
- Object stores (``s3://``, ``gs://``, … through fsspec/UPath): there is no rename; a move is
  a copy of every object followed by a delete. The copy sends ``zarr.json`` last and the delete
  removes it first, so a group is never *whole* before all its objects are there. The previous
  version is copied aside before the real name is emptied, so readers always find one whole
  version (real or ``~old~``). What does not hold there: a move costs a copy of the data; and
  without a rename, "atomic" rests on readers honouring the marker — a tool that lists objects
  directly can see a half-moved group. Listings must be strongly consistent (S3, GCS and Azure
  are). Exercised in the tests with ``memory://`` only, not against a real object store.

Reads are snapshot-consistent: a reader notes the write token of the version it opens and
checks it again after reading; if the version was replaced or removed meanwhile it reads again.
A process keeps the arrays it recently wrote or read, by write token (``SMALLCROP_ARRAY_CACHE_MB``,
default 512): reading a version it has seen costs the group's metadata, not its chunks.

Concurrency: different partitions may be written by any number of processes at once. On a
local filesystem two writes of the *same* partition may race too: neither removes the other's
temp group, each install is a rename, and the one that loses the race raises (``OSError`` or
``RuntimeError``) leaving the winner's whole version in place. On an object store concurrent
writes of the same partition are not safe (two copies into one name can interleave): run one
materialisation of a partition at a time there.

Arrays are stored with Zarr's Blosc/zstd codec, never pickle. Dtypes allowed: bool, signed
and unsigned integers, floats, complex; shape and dtype (byte order included) come back exactly,
NaN included. A local store reads and writes its groups' files directly
(:mod:`~smallcrop_pipelines.storage.zarr_local`: the same Zarr v3 files, without zarr-python's
event loop, which cost ~2 ms per array); object stores go through zarr.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import socket
import threading
import time
import uuid
from collections.abc import Iterator, Mapping
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import Any

import numpy as np
import zarr
from upath import UPath
from zarr.codecs import BloscCodec, BloscShuffle

from smallcrop_pipelines.storage import zarr_local

_NAME = re.compile(r"[A-Za-z0-9._-]+\Z")
_SEP = "~"
_TMP, _OLD, _DEL = "tmp", "old", "del"
_MARKER = "zarr.json"
_META_KEY = "_smallcrop"  # internal group attribute: {"token", "arrays", "written_at_s"}
_LOCAL_PROTOCOLS = ("", "file", "local")

TARGET_CHUNK_BYTES = 1 << 20
"""Uncompressed bytes per chunk the chunking aims at (1 MiB: one 512×512 float32 tile)."""

STALE_AFTER_S = 3600.0
"""A leftover older than this is cleaned even if its writer's process cannot be checked."""

_READ_ATTEMPTS = 5

ARRAY_CACHE_BYTES = int(float(os.environ.get("SMALLCROP_ARRAY_CACHE_MB", "512")) * (1 << 20))
"""Bytes of recently written or read arrays this process keeps (``SMALLCROP_ARRAY_CACHE_MB``; 0: none)."""


class _ArrayCache:
    """Arrays of this process's recent writes and reads, by (store, asset, write token, array name).

    A write token names one version of a group for ever, and every read still opens the group and
    compares its token, so a cached array is only ever returned for the very version it was
    written or read as: nothing can go stale. Callers get copies (they may write into them).
    A batch of captures writes an asset for every capture and the next asset reads them back,
    so keeping them here saves decompressing them again (least recently used go first).
    """

    def __init__(self, max_bytes: int) -> None:
        from collections import OrderedDict

        self.max_bytes = max_bytes
        self._items: OrderedDict[tuple[str, str, str, str], np.ndarray] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()

    def get(self, key: tuple[str, str, str, str], index: tuple[slice, ...] = ()) -> np.ndarray | None:
        """A copy of the cached array (or of its part ``array[index]``), or None.

        Raises:
            zarr_local.TooManyAxesError: ``index`` has more axes than the array.
        """
        with self._lock:
            array = self._items.get(key)
            if array is None:
                return None
            self._items.move_to_end(key)
        if len(index) > array.ndim:
            raise zarr_local.TooManyAxesError(f"{len(index)} axes for a {array.ndim}-d array")
        return (array[index] if index else array).copy()

    def put(self, key: tuple[str, str, str, str], array: np.ndarray) -> None:
        if array.nbytes > self.max_bytes:
            return
        kept = array.copy()
        with self._lock:
            old = self._items.pop(key, None)
            self._bytes -= old.nbytes if old is not None else 0
            self._items[key] = kept
            self._bytes += kept.nbytes
            while self._bytes > self.max_bytes:
                _key, dropped = self._items.popitem(last=False)
                self._bytes -= dropped.nbytes


_CACHE = _ArrayCache(ARRAY_CACHE_BYTES)


class PartitionNotFoundError(LookupError):
    """No whole version of this (asset, partition) in the store."""


def _is_name(value: object) -> bool:
    return (
        isinstance(value, str)
        and _NAME.match(value) is not None
        and value not in (".", "..", _MARKER)
        and not value.startswith("__")
    )


def check_name(value: object, argument: str) -> str:
    """Check an asset name, partition key or array name and return it.

    Raises:
        ValueError: naming ``argument`` and what it got, unless ``value`` is a non-empty string of
            ``[A-Za-z0-9._-]`` other than ``.``, ``..`` and ``zarr.json`` not starting with ``__``.
    """
    if not _is_name(value):
        raise ValueError(
            f"{argument} must be a non-empty string of [A-Za-z0-9._-] (not '.', '..', 'zarr.json', "
            f"nor starting with '__'); got {value!r}"
        )
    return value


def chunk_shape(shape: tuple[int, ...], itemsize: int) -> tuple[int, ...]:
    """Chunk shape for an array: about :data:`TARGET_CHUNK_BYTES` per chunk.

    - (H, W[, C...]) images, disparities, masks, maps: square power-of-two tiles over the first
      two axes, trailing axes (channels) whole. 1440×1080×3 uint8 -> 512×512×3.
    - (N,) and (N, k) with k ≤ 16 (point clouds, tables of vectors): runs of rows, power of two,
      columns whole. (N, 3) float32 -> 65536×3.
    - 0-d: ``()``.
    """
    if not shape:
        return ()
    spatial = 2 if len(shape) >= 2 and not (len(shape) == 2 and shape[1] <= 16) else 1
    inner_bytes = itemsize * math.prod(max(1, s) for s in shape[spatial:])
    budget = max(1, TARGET_CHUNK_BYTES // inner_bytes)
    side = budget if spatial == 1 else max(1, math.isqrt(budget))
    side = 1 << (side.bit_length() - 1)  # round down to a power of two
    head = tuple(min(side, max(1, s)) for s in shape[:spatial])
    return head + tuple(max(1, s) for s in shape[spatial:])


def _compressor(dtype: np.dtype) -> BloscCodec:
    """Blosc + zstd level 1: byte-shuffle for multi-byte numbers (floats with NaN, int32 labels),
    bit-shuffle for booleans, none for single bytes (images).

    Level 1, not 5: on a 1440×1080 stereo pair level 5 takes 0.34 s for 4.9 MB on the 2-core
    machine, level 1 0.10 s for 6.1 MB (lz4: 0.07 s, 9.1 MB) — the write was most of the
    ``rectified_frames`` step."""
    if dtype == np.bool_:
        shuffle = BloscShuffle.bitshuffle
    elif dtype.itemsize > 1:
        shuffle = BloscShuffle.shuffle
    else:
        shuffle = BloscShuffle.noshuffle
    return BloscCodec(cname="zstd", clevel=1, shuffle=shuffle, typesize=dtype.itemsize)


def _write_array_local(folder: str, array: np.ndarray) -> None:
    """One array written directly (:mod:`~smallcrop_pipelines.storage.zarr_local`) with the
    codec of :func:`_compressor` and the chunks of :func:`chunk_shape`."""
    codec = _compressor(array.dtype)
    zarr_local.write_array(
        folder,
        array,
        chunk_shape(array.shape, array.dtype.itemsize),
        cname=codec.cname.name,
        clevel=codec.clevel,
        shuffle=codec.shuffle.name,
        pool=_sync_pool(),
    )


def _host() -> str:
    return re.sub(r"[^A-Za-z0-9-]", "-", socket.gethostname())[:63] or "host"


def _token() -> str:
    """A write token ``<ns since epoch, hex>.<pid>.<random>.<host>``: unique, sorts by time, and
    says which process wrote it (so that a live writer's temp group is never cleaned away)."""
    return f"{time.time_ns():016x}.{os.getpid()}.{uuid.uuid4().hex[:8]}.{_host()}"


# Tokens of the writes in progress in this process (so that a leftover of an earlier, failed
# write of this same process can be told from a concurrent one in another thread).
_IN_FLIGHT: set[str] = set()
_IN_FLIGHT_LOCK = threading.Lock()


@contextmanager
def _in_flight(token: str) -> Iterator[None]:
    with _IN_FLIGHT_LOCK:
        _IN_FLIGHT.add(token)
    try:
        yield
    finally:
        with _IN_FLIGHT_LOCK:
            _IN_FLIGHT.discard(token)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, belongs to someone else
        return True
    return True


def is_stale(token: str, *, stale_after_s: float) -> bool:
    """Whether the leftover written under ``token`` belongs to no live write any more.

    Stale: older than ``stale_after_s``; or written on this host by a process that is gone, or
    by this process outside any write in progress; or an unreadable token. A leftover of another
    host is only stale by age (its process cannot be asked).
    """
    try:
        stamp, pid_text, _random, host = token.split(".", 3)
        age_s = (time.time_ns() - int(stamp, 16)) / 1e9
        pid = int(pid_text)
    except ValueError:
        return True
    if age_s > stale_after_s:
        return True
    if host != _host():
        return False
    if pid == os.getpid():
        with _IN_FLIGHT_LOCK:
            return token not in _IN_FLIGHT
    return not _pid_alive(pid)


def _split(name: str) -> tuple[str, str | None, str | None]:
    """``'p~old~tok'`` -> ``('p', 'old', 'tok')``; ``'p'`` -> ``('p', None, None)``."""
    parts = name.split(_SEP)
    if len(parts) == 3:
        return parts[0], parts[1], parts[2]
    return name, None, None


class _Backend:
    """File operations on the store root, for a local folder or an fsspec filesystem."""

    def __init__(self, upath: UPath, storage_options: Mapping[str, Any]) -> None:
        self.local = upath.protocol in _LOCAL_PROTOCOLS
        if self.local:
            self.root = str(Path(upath.path).absolute())
            self.url = self.root
            self.fs = None
            self.zarr_store: Any = zarr.storage.LocalStore(self.root)
        else:
            self.fs = upath.fs
            self.root = upath.path.rstrip("/")
            self.url = str(upath).rstrip("/")
            self.zarr_store = zarr.storage.FsspecStore.from_url(
                self.url, storage_options=dict(storage_options)
            )

    def join(self, *parts: str) -> str:
        return "/".join((self.root, *parts))

    def is_whole(self, path: str) -> bool:
        marker = f"{path}/{_MARKER}"
        return os.path.isfile(marker) if self.local else bool(self.fs.isfile(marker))

    def exists(self, path: str) -> bool:
        return os.path.lexists(path) if self.local else bool(self.fs.exists(path))

    def names(self, path: str) -> list[str]:
        """Names of the entries directly under ``path`` ([] when it does not exist)."""
        if self.local:
            try:
                return os.listdir(path)
            except (FileNotFoundError, NotADirectoryError):
                return []
        self.fs.invalidate_cache(path)
        try:
            return [p.rstrip("/").rsplit("/", 1)[-1] for p in self.fs.ls(path, detail=False)]
        except FileNotFoundError:
            return []

    def move(self, src: str, dst: str) -> None:
        """Move the group ``src`` to ``dst`` (which must not exist)."""
        if self.local:
            os.rename(src, dst)
            _fsync(os.path.dirname(dst))
            return
        files = sorted(self.fs.find(src))
        marker = f"{src}/{_MARKER}"
        ordered = [f for f in files if f != marker] + ([marker] if marker in files else [])
        if ordered:
            self.fs.copy(ordered, [dst + f[len(src) :] for f in ordered])
        self.remove(src)

    def remove(self, path: str) -> None:
        """Delete a group and everything under it; no error if it is not there."""
        if self.local:
            with suppress(FileNotFoundError):
                if os.path.isdir(path) and not os.path.islink(path):
                    # rename first, so the group vanishes from its name at once: rmtree deletes in
                    # no particular order, and a reader that already opened the group could
                    # otherwise find one array's chunks gone (read as fill values) and another's
                    # still there, with the group's zarr.json (its token) not yet removed
                    head, name = os.path.split(path)
                    doomed = os.path.join(head, f"{_split(name)[0]}{_SEP}{_DEL}{_SEP}{_token()}")
                    os.rename(path, doomed)
                    shutil.rmtree(doomed)
                else:
                    os.remove(path)
            return
        marker = f"{path}/{_MARKER}"
        with suppress(FileNotFoundError):
            if self.fs.isfile(marker):
                self.fs.rm_file(marker)  # the group stops being whole before anything else goes
        with suppress(FileNotFoundError):
            if self.fs.exists(path):
                self.fs.rm(path, recursive=True)
        self.fs.invalidate_cache(path)

    def sync(self, path: str) -> None:
        """Flush a freshly written group to stable storage (local only; object stores are durable
        once a put returns).

        Every file, then every folder, is fsync'ed; the calls run side by side on a small thread
        pool, so that the file system commits them together (one journal commit instead of one
        per file: ~50 → ~5 ms for a stereo pair's ~20 files on the development machine)."""
        if not self.local:
            return
        files, folders = [], []
        for folder, _dirs, names in os.walk(path):
            files.extend(os.path.join(folder, name) for name in names)
            folders.append(folder)
        pool = _sync_pool()
        for batch in (files, folders):
            for _ in pool.map(_fsync, batch):
                pass


_SYNC_POOL: ThreadPoolExecutor | None = None
_SYNC_POOL_LOCK = threading.Lock()


def _sync_pool() -> ThreadPoolExecutor:
    global _SYNC_POOL
    with _SYNC_POOL_LOCK:
        if _SYNC_POOL is None:
            _SYNC_POOL = ThreadPoolExecutor(max_workers=8, thread_name_prefix="smallcrop-fsync")
        return _SYNC_POOL


def _fsync(path: str) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _ensure_group(store: Any, path: str) -> None:
    """Open the group at ``path``, creating its metadata when missing. ``mode="a"`` checks and then
    creates; another process (a batch worker writing its own capture) may create the same group in
    between, and zarr then raises ``ContainsGroupError``: the group exists, which is all we need."""
    try:
        zarr.open_group(store, path=path, mode="a")
    except zarr.errors.ContainsGroupError:
        zarr.open_group(store, path=path, mode="r")  # made by another process in between: there


def _ensure_local_group(folder: str) -> None:
    """``folder/zarr.json`` of an empty group, when missing (written to a temp name and renamed,
    so a second writer, another batch worker, at worst replaces it with the same file)."""
    if not os.path.isfile(os.path.join(folder, _MARKER)):
        zarr_local.write_group_metadata(folder, {}, temp_suffix=f"{_SEP}{_token()}")


class ArrayStore:
    """A Zarr v3 store of numpy arrays, one group per (asset, partition).

    Args:
        url: the store root: a local folder (``"out/smallcrop.zarr"``, a :class:`~pathlib.Path`,
            ``"file:///..."``), ``"memory://name"`` (tests), or any fsspec URL (``"s3://bucket/x"``;
            the filesystem's package must be installed).
        storage_options: passed to fsspec for non-local URLs (credentials, endpoint...).
        stale_after_s: age after which a leftover temp group is cleaned even when its writer
            cannot be checked (another host); a leftover of a dead process on this host is
            cleaned by the next write of its partition whatever its age.

    Nothing is created until the first write. See the module docstring for the layout and what
    "atomic" means locally and on object stores.
    """

    def __init__(
        self,
        url: str | os.PathLike[str],
        *,
        storage_options: Mapping[str, Any] | None = None,
        stale_after_s: float = STALE_AFTER_S,
    ) -> None:
        if not isinstance(url, str | os.PathLike) or not str(url):
            raise ValueError(f"url must be a non-empty path or URL (got {url!r})")
        if not stale_after_s >= 0:
            raise ValueError(f"stale_after_s must be >= 0 (got {stale_after_s})")
        self.stale_after_s = float(stale_after_s)
        options = dict(storage_options or {})
        self._backend = _Backend(UPath(os.fspath(url), **options), options)

    @property
    def url(self) -> str:
        """The normalised store root: an absolute local path, or the URL."""
        return self._backend.url

    @property
    def is_local(self) -> bool:
        """Whether the store is a local folder (moves are ``os.rename``)."""
        return self._backend.local

    def __repr__(self) -> str:
        return f"ArrayStore({self.url!r})"

    # ----------------------------------------------------------------------------- writing

    def write(
        self,
        asset: str,
        partition: str,
        arrays: Mapping[str, np.ndarray],
        attrs: Mapping[str, Any] | None = None,
    ) -> str:
        """Write (or replace) the group of one asset partition, atomically.

        Args:
            asset: asset name, ``[A-Za-z0-9._-]``.
            partition: partition key, ``[A-Za-z0-9._-]``.
            arrays: ``{name: ndarray}``; names as for keys. E.g. ``{"left": (H, W, 3) uint8,
                "disparity_px": (H, W) float32 (NaN where invalid), "labels": (H, W) int32,
                "points_m": (N, 3) float32}``. May be empty (a group holding only attrs).
            attrs: JSON-serialisable attributes of the group (no NaN/inf; tuples come back as
                lists). The key ``"_smallcrop"`` is reserved.

        Returns:
            The location of the group: ``<store url>/<asset>/<partition>``.

        Raises:
            ValueError: a bad name, a non-ndarray, an unsupported dtype (object, string, datetime...)
                or attributes that are not JSON; nothing is written then.
        """
        check_name(asset, "asset")
        check_name(partition, "partition")
        arrays = _check_arrays(arrays)
        attributes = _check_attrs(attrs)
        token = _token()
        b = self._backend
        real = b.join(asset, partition)
        tmp = b.join(asset, f"{partition}{_SEP}{_TMP}{_SEP}{token}")
        old = b.join(asset, f"{partition}{_SEP}{_OLD}{_SEP}{token}")
        with _in_flight(token):
            try:
                self._write_group(asset, f"{partition}{_SEP}{_TMP}{_SEP}{token}", arrays, attributes, token)
                b.sync(tmp)
            except BaseException:
                with suppress(Exception):
                    b.remove(tmp)
                raise
            try:
                self._install(asset, partition, token)
            except Exception:
                # e.g. a concurrent write of the same partition won the race. Tidy up only what
                # is surely not needed: keep ~old~ unless a whole version is in place.
                with suppress(Exception):
                    if b.is_whole(real):
                        b.remove(tmp)
                        b.remove(old)
                raise
        self._clean(asset, partition)
        for array_name, array in arrays.items():
            _CACHE.put((self.url, asset, token, array_name), array)
        return f"{self.url}/{asset}/{partition}"

    def _write_group(
        self,
        asset: str,
        name: str,
        arrays: dict[str, np.ndarray],
        attributes: dict[str, Any],
        token: str,
    ) -> None:
        """Write a complete group ``<asset>/<name>`` (temp name) with its arrays (local stores:
        directly, :mod:`~smallcrop_pipelines.storage.zarr_local`; the group's ``zarr.json`` last)."""
        b = self._backend
        meta = {_META_KEY: {"token": token, "arrays": sorted(arrays), "written_at_s": time.time()}}
        if b.local:
            _ensure_local_group(b.root)  # root group metadata, if missing
            _ensure_local_group(b.join(asset))  # asset group metadata, if missing
            folder = b.join(asset, name)
            if os.path.lexists(folder):
                raise FileExistsError(f"{folder}: a temp group of this token exists already")
            os.makedirs(folder)
            for array_name, array in arrays.items():
                _write_array_local(os.path.join(folder, array_name), array)
            zarr_local.write_group_metadata(folder, {**attributes, **meta})
            return
        store = b.zarr_store
        _ensure_group(store, "")  # root group metadata, if missing
        _ensure_group(store, asset)  # asset group metadata, if missing
        group = zarr.open_group(store, path=f"{asset}/{name}", mode="w-", attributes={**attributes, **meta})
        for array_name, array in arrays.items():
            group.create_array(
                array_name,
                data=array,
                chunks=chunk_shape(array.shape, array.dtype.itemsize),
                compressors=[_compressor(array.dtype)],
                config={"write_empty_chunks": True},  # every chunk on disk: exact (-0.0, NaN payloads)
            )

    def _install(self, asset: str, partition: str, token: str) -> None:
        """Move ``~tmp~<token>`` into place, the previous version aside and then away."""
        b = self._backend
        real = b.join(asset, partition)
        tmp = b.join(asset, f"{partition}{_SEP}{_TMP}{_SEP}{token}")
        old = b.join(asset, f"{partition}{_SEP}{_OLD}{_SEP}{token}")
        if not b.is_whole(tmp):
            raise RuntimeError(f"{tmp}: temp group is not whole (removed by someone else?); not installed")
        if b.exists(real):
            if b.is_whole(real):
                b.move(real, old)  # readers fall back to ~old~ until the new one is in
            else:
                b.remove(real)  # a half-moved group (object stores only)
        b.move(tmp, real)
        b.remove(old)

    def _clean(self, asset: str, partition: str, *, old_too: bool = False) -> None:
        """Remove the leftovers (``<partition>~...``) of one partition that belong to no live write
        (see :func:`is_stale`); with ``old_too``, every ``~old~`` version as well."""
        b = self._backend
        prefix = f"{partition}{_SEP}"
        for name in sorted(b.names(b.join(asset))):
            if not name.startswith(prefix):
                continue
            _base, kind, token = _split(name)
            if (old_too and kind == _OLD) or is_stale(token or "", stale_after_s=self.stale_after_s):
                b.remove(b.join(asset, name))

    def delete(self, asset: str, partition: str) -> None:
        """Delete one partition's group and its leftovers. No error if there is none."""
        check_name(asset, "asset")
        check_name(partition, "partition")
        b = self._backend
        self._clean(asset, partition, old_too=True)  # first: no ~old~ version may be fallen back on
        real = b.join(asset, partition)
        if not b.exists(real):
            return
        if b.local:
            doomed = b.join(asset, f"{partition}{_SEP}{_DEL}{_SEP}{_token()}")
            os.rename(real, doomed)
            b.remove(doomed)
        else:
            b.remove(real)

    # ----------------------------------------------------------------------------- reading

    def exists(self, asset: str, partition: str) -> bool:
        """Whether a whole version of this partition is there."""
        check_name(asset, "asset")
        check_name(partition, "partition")
        return self._resolve(asset, partition) is not None

    def partitions(self, asset: str) -> list[str]:
        """The partition keys of ``asset`` that have a whole version, sorted."""
        check_name(asset, "asset")
        b = self._backend
        found: set[str] = set()
        for name in b.names(b.join(asset)):
            base, kind, _tok = _split(name)
            if kind not in (None, _OLD) or base in found or not _is_name(base):
                continue
            if b.is_whole(b.join(asset, name)):  # the real name, or a version caught mid-replace
                found.add(base)
        return sorted(found)

    def attrs(self, asset: str, partition: str) -> dict[str, Any]:
        """The attributes the partition was written with (a fresh dict).

        Raises:
            PartitionNotFoundError: no whole version of the partition.
        """
        attributes, _nothing = self._open(asset, partition, lambda group, names, token: None)
        return attributes

    def read(self, asset: str, partition: str) -> dict[str, np.ndarray]:
        """All arrays of one partition, ``{name: ndarray}``, exactly as written.

        Raises:
            PartitionNotFoundError: no whole version of the partition.
        """

        def load(group: _Group, names: list[str], token: str | None) -> dict[str, np.ndarray]:
            return {name: self._load_cached(group, asset, token, name) for name in names}

        _attrs, arrays = self._open(asset, partition, load)
        return arrays

    def read_array(self, asset: str, partition: str, name: str) -> np.ndarray:
        """One array of one partition, exactly as written.

        Raises:
            PartitionNotFoundError: no whole version of the partition.
            KeyError: the partition has no array ``name`` (the message lists those it has).
        """
        check_name(name, "name")

        def load(group: _Group, names: list[str], token: str | None) -> np.ndarray:
            if name not in names:
                raise KeyError(f"{self.url}/{asset}/{partition}: no array {name!r} (has {names})")
            return self._load_cached(group, asset, token, name)

        _attrs, array = self._open(asset, partition, load)
        return array

    def read_window(
        self, asset: str, partition: str, name: str, window: tuple[tuple[int, int], ...]
    ) -> np.ndarray:
        """Part of one array: ``array[a0:a1, b0:b1, ...]`` for ``window = ((a0, a1), (b0, b1), ...)``
        over its leading axes (ends clipped to the shape, as slicing does). Only the chunks that
        overlap the window are read and decompressed (or it is cut from this process's cache when
        the whole array is there).

        Raises:
            PartitionNotFoundError: no whole version of the partition.
            KeyError: the partition has no array ``name``.
            ValueError: a window with more axes than the array, or a start above its end.
        """
        check_name(name, "name")
        index = []
        for lo, hi in window:
            if not 0 <= int(lo) <= int(hi):
                raise ValueError(
                    f"read_window {asset}/{partition}/{name}: bad range ({lo}, {hi}) in {window}"
                )
            index.append(slice(int(lo), int(hi)))

        def load(group: _Group, names: list[str], token: str | None) -> np.ndarray:
            if name not in names:
                raise KeyError(f"{self.url}/{asset}/{partition}: no array {name!r} (has {names})")
            try:  # the axes are checked by whichever reads the window (no metadata read twice)
                key = (self.url, asset, token, name)
                cached = _CACHE.get(key, tuple(index)) if token is not None else None
                return cached if cached is not None else _load(group, name, tuple(index))
            except zarr_local.TooManyAxesError as e:
                raise ValueError(f"read_window {asset}/{partition}/{name}: {e}") from None

        _attrs, part = self._open(asset, partition, load)
        return part

    def _resolve(self, asset: str, partition: str) -> str | None:
        """The group name holding the current whole version: the real name, else the newest whole
        ``~old~`` version (a replacement caught between its two moves), else ``None``."""
        b = self._backend
        # again, in case a replacement finished while we looked (its new version installed and
        # its old one removed between our look at the real name and our listing): several
        # writers of one partition can do that look after look
        for _attempt in range(_READ_ATTEMPTS):
            if b.is_whole(b.join(asset, partition)):
                return partition
            prefix = f"{partition}{_SEP}{_OLD}{_SEP}"
            olds = sorted((n for n in b.names(b.join(asset)) if n.startswith(prefix)), reverse=True)
            for name in olds:
                if b.is_whole(b.join(asset, name)):
                    return name
        return None

    def _open(self, asset: str, partition: str, load: Any) -> tuple[dict[str, Any], Any]:
        """Open the current version, run ``load(group, array_names)``, and check the version did not change
        meanwhile (same write token, still whole); read again otherwise.

        An error while reading (a file or key that vanished) is retried only when the version did
        change under us; on a version that is still in place it is a real error and raised.
        """
        check_name(asset, "asset")
        check_name(partition, "partition")
        for _attempt in range(_READ_ATTEMPTS):
            name = self._resolve(asset, partition)
            if name is None:
                raise PartitionNotFoundError(f"{self.url}: no partition {partition!r} of asset {asset!r}")
            token = None
            try:
                group = _Group(self._backend, asset, name)
                attributes = dict(group.attrs)
                meta = attributes.pop(_META_KEY, {})
                token = meta.get("token")
                # the writer's list, not a listing: no race with a removal, no LIST on object stores
                names = meta["arrays"] if "arrays" in meta else group.array_keys()
                result = load(group, names, token)
            except (KeyError, FileNotFoundError, zarr.errors.BaseZarrError):
                if token is not None and self._token_of(asset, name) == token:
                    raise  # the version we read is still there: a real error
                continue  # removed or replaced while we read it: read the current version
            if self._token_of(asset, name) == token:
                return json.loads(json.dumps(attributes)), result
        raise RuntimeError(
            f"{self.url}/{asset}/{partition}: replaced {_READ_ATTEMPTS} times while being read; try again"
        )

    def _load_cached(self, group: _Group, asset: str, token: str | None, name: str) -> np.ndarray:
        """``group[name]`` as numpy, from the process cache when this version was seen before."""
        if token is None:
            return _load(group, name)
        key = (self.url, asset, token, name)
        array = _CACHE.get(key)
        if array is None:
            array = _load(group, name)
            _CACHE.put(key, array)
        return array

    def _token_of(self, asset: str, name: str) -> str | None:
        """The write token of group ``<asset>/<name>`` now, or ``None`` if it is gone."""
        try:
            attributes = _Group(self._backend, asset, name).attrs
        except (FileNotFoundError, ValueError, zarr.errors.BaseZarrError):
            return None
        return attributes.get(_META_KEY, {}).get("token")

    def groups(self) -> Iterator[tuple[str, str]]:
        """Every (asset, partition) with a whole version, sorted."""
        b = self._backend
        for asset in sorted(b.names(b.root)):
            if _is_name(asset):
                for partition in self.partitions(asset):
                    yield asset, partition


def _load(group: _Group, name: str, index: tuple[slice, ...] = ()) -> np.ndarray:
    """Array ``name`` of ``group`` (``[index]`` of it) read from the store, not the cache."""
    return group.read(name, index)


class _Group:
    """One version of a partition as it is read: its attributes and arrays. Local stores read
    the files directly (:mod:`~smallcrop_pipelines.storage.zarr_local`; zarr only for an array in
    another layout); other stores through zarr.

    Raises (on creation): FileNotFoundError (or zarr's error) when the group is not there.
    """

    def __init__(self, backend: _Backend, asset: str, name: str) -> None:
        self._backend = backend
        self._path = f"{asset}/{name}"
        self._folder = backend.join(asset, name) if backend.local else None
        self._zarr: zarr.Group | None = None
        if self._folder is not None:
            self.attrs = zarr_local.read_group_attributes(self._folder)
        else:
            self.attrs = dict(self._zarr_group().attrs)

    def _zarr_group(self) -> zarr.Group:
        if self._zarr is None:
            self._zarr = zarr.open_group(self._backend.zarr_store, path=self._path, mode="r")
        return self._zarr

    def array_keys(self) -> list[str]:
        if self._folder is None:
            return sorted(self._zarr_group().array_keys())
        return sorted(
            n for n in os.listdir(self._folder) if os.path.isfile(os.path.join(self._folder, n, _MARKER))
        )

    def read(self, name: str, index: tuple[slice, ...] = ()) -> np.ndarray:
        """``array[index]`` (the whole array by default) as numpy; dtype and byte order kept.

        Raises:
            zarr_local.TooManyAxesError: ``index`` has more axes than the array.
        """
        if self._folder is not None:
            got = zarr_local.read_array(os.path.join(self._folder, name), index, pool=_sync_pool())
            if got is not None:
                return got
        array = self._zarr_group()[name]
        if len(index) > array.ndim:
            raise zarr_local.TooManyAxesError(f"{len(index)} axes for a {array.ndim}-d array")
        return np.asarray(array[index] if index else array[...])


def _check_arrays(arrays: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    if not isinstance(arrays, Mapping):
        raise ValueError(f"arrays must be a dict of name -> numpy array (got {type(arrays).__name__})")
    checked: dict[str, np.ndarray] = {}
    for name, array in arrays.items():
        check_name(name, "arrays key")
        if not isinstance(array, np.ndarray):
            raise ValueError(f"arrays[{name!r}] must be a numpy ndarray (got {type(array).__name__})")
        if array.dtype.kind not in "biufc" or array.dtype.fields is not None:
            raise ValueError(
                f"arrays[{name!r}] has dtype {array.dtype}; only bool, integer, float and complex "
                "arrays are stored (no object/string/datetime dtypes: nothing is pickled)"
            )
        checked[name] = array
    return checked


def _check_attrs(attrs: Mapping[str, Any] | None) -> dict[str, Any]:
    if attrs is None:
        return {}
    if not isinstance(attrs, Mapping):
        raise ValueError(f"attrs must be a dict (got {type(attrs).__name__})")
    if _META_KEY in attrs:
        raise ValueError(f"attrs key {_META_KEY!r} is reserved")
    try:
        return json.loads(json.dumps(dict(attrs), allow_nan=False))
    except (TypeError, ValueError) as err:
        raise ValueError(
            f"attrs must be JSON-serialisable without NaN/inf (use None; convert numpy scalars with "
            f".item()): {err}"
        ) from None
