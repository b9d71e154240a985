"""Readers for public stereo benchmark files (evaluation and tests only, never the pipelines).

* PFM (Portable Float Map), the format of Middlebury's and SceneFlow's ground-truth disparities.
* Middlebury 2014 ``calib.txt`` → :class:`~smallcrop_pipelines.capture.rig.StereoRig`.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from smallcrop_pipelines.capture.rig import StereoRig
from smallcrop_pipelines.errors import InputError


def read_pfm(path: str | Path) -> np.ndarray:
    """Read a PFM file.

    PFM stores rows bottom-to-top; the array returned is top-to-bottom like an image. Middlebury
    marks unknown disparities with ``inf``, which is kept.

    Args:
        path: a ``.pfm`` file (``Pf`` grey or ``PF`` three-channel, either byte order).

    Returns:
        (H, W) or (H, W, 3) float32 array.

    Raises:
        InputError: missing file, bad header, or fewer bytes than the header promises.
    """
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError(path, None, "PFM file not found") from None
    match = re.match(rb"(P[Ff])\s+(\d+)\s+(\d+)\s+([-+0-9.eE]+)\s", data)
    if match is None:
        raise InputError(path, "header", "not a PFM file (expected 'Pf'/'PF', width, height, scale)")
    channels = 3 if match.group(1) == b"PF" else 1
    width, height, scale = int(match.group(2)), int(match.group(3)), float(match.group(4))
    dtype = np.dtype("<f4") if scale < 0 else np.dtype(">f4")
    count = width * height * channels
    body = data[match.end() :]
    if len(body) < count * 4:
        raise InputError(path, "data", f"{len(body)} bytes, the header needs {count * 4}")
    values = np.frombuffer(body, dtype=dtype, count=count).astype(np.float32)
    shape = (height, width, 3) if channels == 3 else (height, width)
    return np.ascontiguousarray(values.reshape(shape)[::-1])


def write_pfm(path: str | Path, array: np.ndarray) -> Path:
    """Write an (H, W) or (H, W, 3) float array as little-endian PFM (inverse of :func:`read_pfm`)."""
    path = Path(path)
    arr = np.asarray(array, dtype="<f4")
    if not (arr.ndim == 2 or (arr.ndim == 3 and arr.shape[2] == 3)):
        raise ValueError(f"array must be (H, W) or (H, W, 3) (got shape {arr.shape})")
    kind = b"PF" if arr.ndim == 3 else b"Pf"
    header = kind + b"\n%d %d\n-1.0\n" % (arr.shape[1], arr.shape[0])
    path.write_bytes(header + np.ascontiguousarray(arr[::-1]).tobytes())
    return path


def read_middlebury_calib(path: str | Path) -> StereoRig:
    """The rectified rig of a Middlebury 2014 ``calib.txt``.

    ``cam0``/``cam1`` are the left/right intrinsics (px), ``baseline`` is in millimetres and
    ``doffs = cx1 - cx0``, so the rig has ``cx_right = cx + doffs`` and depth
    ``Z = baseline * f / (d + doffs)`` (CONTRACTS.md §1).

    Raises:
        InputError: missing file or missing/unparseable field, naming it.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(path, None, "calib file not found") from None
    fields = dict(line.split("=", 1) for line in text.splitlines() if "=" in line)

    def number(name: str) -> float:
        if name not in fields:
            raise InputError(path, name, "missing")
        try:
            return float(fields[name])
        except ValueError:
            raise InputError(path, name, f"not a number ({fields[name]!r})") from None

    def matrix(name: str) -> np.ndarray:
        if name not in fields:
            raise InputError(path, name, "missing")
        try:
            values = [float(v) for v in fields[name].strip().strip("[]").replace(";", " ").split()]
        except ValueError:
            raise InputError(path, name, f"not a 3×3 matrix ({fields[name]!r})") from None
        if len(values) != 9:
            raise InputError(path, name, f"not a 3×3 matrix ({fields[name]!r})")
        return np.array(values).reshape(3, 3)

    cam0, cam1 = matrix("cam0"), matrix("cam1")
    doffs = number("doffs")
    if abs(cam1[0, 2] - cam0[0, 2] - doffs) > 1e-3:
        raise InputError(
            path, "doffs", f"{doffs} differs from cam1 cx - cam0 cx = {cam1[0, 2] - cam0[0, 2]:.3f}"
        )
    return StereoRig(
        width=int(number("width")),
        height=int(number("height")),
        fx=float(cam0[0, 0]),
        fy=float(cam0[1, 1]),
        cx=float(cam0[0, 2]),
        cy=float(cam0[1, 2]),
        cx_right=float(cam0[0, 2] + doffs),
        baseline_m=number("baseline") / 1000.0,
    )
