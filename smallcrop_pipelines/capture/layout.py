"""The capture root layout (CONTRACTS.md §3): discovery, opaque partition keys, content versions.

``discover_captures(root)`` walks a capture root and returns one :class:`CaptureRef` per stereo
frame folder (``fruitlets/<YYYY-MM-DD>/<capture>/`` and ``sorghum/<panicle>/<frame>/``) plus the
2-D seed-scan images, and a list of :class:`LayoutProblem` for everything that does not fit the
layout (reported once each, never fatal).

Partition keys are opaque: ``<day>__<hash>`` for fruitlet captures, ``sorghum__<hash>`` for
panicle frames, where ``<hash>`` is 12 hex digits of the SHA-1 of the relative path. They never
contain a path and stay the same when the root moves. A key is resolved back to its folder by
discovering the root again (cheap: directory listings only), so no registry has to be shared.

``capture_versions(root, ref)`` hashes file *contents* into the data versions Dagster records:
``images`` (left, right and the rig file that applies) and ``pose`` (``pose.txt``). An unchanged
capture has unchanged versions, so nothing re-runs; a changed ``pose.txt`` changes only ``pose``.
"""

from __future__ import annotations

import datetime as dt
import functools
import hashlib
import re
from dataclasses import dataclass
from pathlib import Path

from smallcrop_pipelines.capture.frames import IMAGE_SUFFIXES, POSE_FILENAME, image_path
from smallcrop_pipelines.capture.rig import RIG_FILENAME, find_rig_file
from smallcrop_pipelines.errors import InputError

SECTIONS = ("fruitlets", "sorghum", "seed_scans")
NAME_RE = re.compile(r"^[A-Za-z0-9._-]+$")
KEY_HASH_HEX = 12  # 48 bits: a collision among 100 000 captures has odds of ~2e-5 (and is detected)
_IGNORED = {RIG_FILENAME, ".DS_Store", "Thumbs.db", "README.md", "README.txt"}


@dataclass(frozen=True)
class CaptureRef:
    """One unit of work found under a capture root.

    Attributes:
        key: the opaque Dagster partition key.
        section: ``"fruitlets"``, ``"sorghum"`` or ``"seed_scans"``.
        relpath: path relative to the root, POSIX style (a frame folder, or an image for seed scans).
        day: the capture day for fruitlet captures (the only date the growth model uses), else None.
        group: the day folder name (fruitlets), the panicle (sorghum) or ``""`` (seed scans).
        name: the capture, frame or image name.
    """

    key: str
    section: str
    relpath: str
    day: dt.date | None
    group: str
    name: str

    def folder(self, root: str | Path) -> Path:
        """The absolute frame folder (or image file) of this capture under ``root``."""
        return Path(root) / self.relpath


@dataclass(frozen=True)
class LayoutProblem:
    """A path under the root that does not match the layout, and why (reported, then skipped)."""

    path: str
    reason: str

    def __str__(self) -> str:
        return f"{self.path}: {self.reason}"


@dataclass(frozen=True)
class CaptureVersions:
    """Content hashes of a capture's inputs, used as Dagster data versions.

    Attributes:
        images: hash of the left and right image bytes and of the applicable rig file.
        pose: hash of ``pose.txt``, or ``"none"`` when the frame has none.
    """

    images: str
    pose: str


def partition_key(section: str, relpath: str, day: dt.date | None = None) -> str:
    """The opaque partition key of a capture (stable across machines and root moves)."""
    digest = hashlib.sha1(relpath.encode("utf-8")).hexdigest()[:KEY_HASH_HEX]
    prefix = day.isoformat() if section == "fruitlets" and day is not None else section
    return f"{prefix}__{digest}"


def _children(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.name not in _IGNORED and not p.name.startswith("."))


def _is_frame_folder(folder: Path) -> bool:
    return any((folder / f"left{s}").is_file() for s in IMAGE_SUFFIXES)


def discover_captures(root: str | Path) -> tuple[list[CaptureRef], list[LayoutProblem]]:
    """Walk a capture root.

    Args:
        root: the capture root folder.

    Returns:
        ``(captures, problems)``: captures sorted by section then relative path (so panicle
        frames are in capture order); problems for every path that does not fit the layout.

    Raises:
        InputError: ``root`` is not a folder, or two captures hash to one key (astronomically
            unlikely; reported rather than silently merged).
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError(root, None, "capture root is not a folder")
    refs: list[CaptureRef] = []
    problems: list[LayoutProblem] = []

    def rel(p: Path) -> str:
        return p.relative_to(root).as_posix()

    def bad_name(p: Path) -> bool:
        if NAME_RE.match(p.name):
            return False
        problems.append(LayoutProblem(rel(p), "name must use only letters, digits, '-', '_' and '.'"))
        return True

    for entry in _children(root):
        if entry.name not in SECTIONS:
            problems.append(LayoutProblem(rel(entry), f"not a section of the layout ({', '.join(SECTIONS)})"))
            continue
        if not entry.is_dir():
            problems.append(LayoutProblem(rel(entry), "a section must be a folder"))
            continue
        if entry.name == "seed_scans":
            for image in _children(entry):
                if bad_name(image):
                    continue
                if not image.is_file() or image.suffix.lower() not in IMAGE_SUFFIXES:
                    problems.append(LayoutProblem(rel(image), "seed scans must be .png or .jpg images"))
                    continue
                r = rel(image)
                refs.append(CaptureRef(partition_key("seed_scans", r), "seed_scans", r, None, "", image.name))
            continue
        for group in _children(entry):
            if bad_name(group):
                continue
            if not group.is_dir():
                problems.append(LayoutProblem(rel(group), "expected a folder"))
                continue
            day = None
            if entry.name == "fruitlets":
                try:
                    day = dt.date.fromisoformat(group.name)
                    if len(group.name) != 10:
                        raise ValueError
                except ValueError:
                    problems.append(
                        LayoutProblem(rel(group), "fruitlet day folders must be named YYYY-MM-DD")
                    )
                    continue
            for frame in _children(group):
                if bad_name(frame):
                    continue
                if not frame.is_dir():
                    problems.append(LayoutProblem(rel(frame), "expected a frame folder"))
                    continue
                if not _is_frame_folder(frame):
                    problems.append(LayoutProblem(rel(frame), "frame folder without left.png / left.jpg"))
                    continue
                r = rel(frame)
                refs.append(
                    CaptureRef(partition_key(entry.name, r, day), entry.name, r, day, group.name, frame.name)
                )
    seen: dict[str, str] = {}
    for ref in refs:
        if ref.key in seen:
            raise InputError(
                root / ref.relpath, None, f"partition key {ref.key} collides with {seen[ref.key]}"
            )
        seen[ref.key] = ref.relpath
    return refs, problems


def find_capture(root: str | Path, key: str) -> CaptureRef:
    """Resolve an opaque partition key to its capture under ``root``.

    Raises:
        KeyError: no capture under ``root`` has that key (moved or deleted since registration).
    """
    refs, _ = discover_captures(root)
    for ref in refs:
        if ref.key == key:
            return ref
    raise KeyError(f"partition {key!r}: no capture with this key under {root} (moved or deleted?)")


@functools.lru_cache(maxsize=65536)
def _hash_file(path: str, size: int, mtime_ns: int) -> bytes:
    """SHA-256 of a file's bytes, memoised on (path, size, mtime) so a sensor that re-plans a
    large season every minute reads only the files that changed."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.digest()


def _hash_files(paths: list[Path]) -> str:
    digest = hashlib.sha256()
    for path in paths:
        stat = path.stat()
        digest.update(path.name.encode())
        digest.update(_hash_file(str(path.resolve()), stat.st_size, stat.st_mtime_ns))
    return digest.hexdigest()[:24]


def capture_versions(root: str | Path, ref: CaptureRef) -> CaptureVersions:
    """Content versions of a stereo capture's inputs (see the module docstring).

    A capture whose files are missing or unreadable gets the version ``"invalid:<reason>"`` so
    that it is still scheduled (and then fails with a clear error naming the file).
    """
    folder = ref.folder(root)
    try:
        files = [image_path(folder, "left"), image_path(folder, "right"), find_rig_file(folder, root)]
        images = _hash_files(files)
    except (InputError, OSError) as err:
        images = "invalid:" + hashlib.sha1(str(err).encode()).hexdigest()[:12]
    pose_file = folder / POSE_FILENAME
    try:
        pose = _hash_files([pose_file]) if pose_file.is_file() else "none"
    except OSError as err:
        pose = "invalid:" + hashlib.sha1(str(err).encode()).hexdigest()[:12]
    return CaptureVersions(images=images, pose=pose)
