"""Frames: one stereo pair in a folder (CONTRACTS.md §2).

A frame folder holds ``left.png`` / ``right.png`` (or ``.jpg`` / ``.jpeg``), optional ``pose.txt``
(4×4 ``T_world_camera``, row-major, metres) and optional ``meta.yaml``. Everything here is plain
numpy + OpenCV; errors are :class:`~smallcrop_pipelines.errors.InputError` naming file and field.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml

from smallcrop_pipelines.capture.rig import Rig, find_rig_file, load_rig
from smallcrop_pipelines.errors import InputError
from smallcrop_pipelines.validation import rigid_transform

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
POSE_FILENAME = "pose.txt"
META_FILENAME = "meta.yaml"


@dataclass(frozen=True)
class Frame:
    """One stereo pair as read from disk (not yet rectified).

    Attributes:
        folder: the frame folder.
        left, right: (H, W, 3) uint8 RGB images (grey inputs are expanded to 3 channels).
        rig: the rig of the nearest ``rig.yaml``.
        rig_path: where that rig came from.
        T_world_camera: (4, 4) float64 pose of the left camera, or ``None`` without ``pose.txt``.
        meta: the parsed ``meta.yaml`` (empty without one).
    """

    folder: Path
    left: np.ndarray
    right: np.ndarray
    rig: Rig
    rig_path: Path
    T_world_camera: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)


def image_path(folder: str | Path, side: str) -> Path:
    """The ``left`` or ``right`` image file of a frame folder (PNG or JPEG).

    Raises:
        InputError: no such image, or more than one (``left.png`` and ``left.jpg``).
    """
    folder = Path(folder)
    found = [folder / f"{side}{s}" for s in IMAGE_SUFFIXES if (folder / f"{side}{s}").is_file()]
    if not found:
        raise InputError(folder / f"{side}.png", None, f"missing {side} image ({side}.png or {side}.jpg)")
    if len(found) > 1:
        raise InputError(folder, f"{side} image", f"ambiguous: {', '.join(p.name for p in found)}")
    return found[0]


def read_image(path: str | Path) -> np.ndarray:
    """Read an 8-bit image as (H, W, 3) uint8 RGB.

    Raises:
        InputError: unreadable or corrupt file, or not 8-bit.
    """
    path = Path(path)
    data = np.fromfile(path, dtype=np.uint8) if path.is_file() else None
    if data is None:
        raise InputError(path, None, "image file not found")
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
    if image is None:
        raise InputError(path, None, "cannot decode image (corrupt or not PNG/JPEG)")
    if image.dtype != np.uint8:
        raise InputError(path, "dtype", f"must be 8-bit (got {image.dtype})")
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def write_image(path: str | Path, rgb: np.ndarray) -> Path:
    """Write an (H, W, 3) uint8 RGB (or (H, W) grey) image; format from the suffix."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    bgr = rgb if rgb.ndim == 2 else cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(path.suffix, bgr)
    if not ok:
        raise ValueError(f"cannot encode image as {path.suffix}: {path}")
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(buf.tobytes())
    tmp.replace(path)
    return path


def read_pose(path: str | Path) -> np.ndarray:
    """Read ``pose.txt``: a 4×4 rigid transform ``T_world_camera``, row-major, metres.

    Raises:
        InputError: not 16 finite numbers, last row not ``0 0 0 1``, or rotation not orthonormal.
    """
    path = Path(path)
    try:
        values = [float(v) for v in path.read_text(encoding="utf-8").split()]
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(path, None, f"cannot read pose ({err})") from None
    except ValueError:
        raise InputError(path, None, "must hold 16 whitespace-separated numbers") from None
    if len(values) != 16:
        raise InputError(path, None, f"must hold 16 numbers (a 4×4 matrix), got {len(values)}")
    T = rigid_transform(path, None, np.array(values, dtype=np.float64).reshape(4, 4))
    return T


def write_pose(path: str | Path, T_world_camera: np.ndarray) -> Path:
    """Write a 4×4 pose as ``pose.txt`` (inverse of :func:`read_pose`)."""
    path = Path(path)
    np.savetxt(path, np.asarray(T_world_camera, dtype=np.float64).reshape(4, 4), fmt="%.9f")
    return path


def read_meta(path: str | Path) -> dict[str, Any]:
    """Read ``meta.yaml`` (free-form; a non-mapping is an error)."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as err:
        raise InputError(path, None, f"cannot read meta ({err})") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise InputError(path, None, "must be a YAML mapping")
    return data


def check_pair(left: np.ndarray, right: np.ndarray, rig: Rig, left_path: Path, right_path: Path) -> None:
    """Check that a pair matches its rig.

    Raises:
        InputError: left/right of different sizes, or not ``width × height`` of the rig.
    """
    if left.shape[:2] != right.shape[:2]:
        raise InputError(
            right_path,
            "size",
            f"{right.shape[1]}×{right.shape[0]} differs from {left_path.name} {left.shape[1]}×{left.shape[0]}",
        )
    if left.shape[:2] != (rig.height, rig.width):
        raise InputError(
            left_path,
            "size",
            f"{left.shape[1]}×{left.shape[0]} does not match the rig's width × height "
            f"{rig.width}×{rig.height}",
        )


def load_frame(folder: str | Path, root: str | Path) -> Frame:
    """Read and validate one frame folder under a capture root.

    Args:
        folder: the frame folder.
        root: the capture root; the nearest ``rig.yaml`` between ``folder`` and ``root`` applies.

    Raises:
        InputError: naming the file and field at fault (missing/corrupt image, size mismatch,
            missing or absurd rig, malformed pose).
    """
    folder = Path(folder)
    rig_path = find_rig_file(folder, root)
    rig = load_rig(rig_path)
    left_path, right_path = image_path(folder, "left"), image_path(folder, "right")
    left, right = read_image(left_path), read_image(right_path)
    check_pair(left, right, rig, left_path, right_path)
    pose = read_pose(folder / POSE_FILENAME) if (folder / POSE_FILENAME).is_file() else None
    meta = read_meta(folder / META_FILENAME) if (folder / META_FILENAME).is_file() else {}
    return Frame(folder, left, right, rig, rig_path, pose, meta)
