"""Field validation for the project's input files (rig.yaml, scene.yaml, pose.txt, ...).

One place for the checks every reader needs, each raising
:class:`~smallcrop_pipelines.errors.InputError` that names the file and the field.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from smallcrop_pipelines.errors import InputError

# Tolerance for "is a rotation": poses written with 6 decimals (and arm kinematics) are
# orthonormal to ~1e-6; 1e-4 still rejects anything that is not a rotation.
RIGID_ATOL = 1e-4


def load_yaml_mapping(path: str | Path, what: str) -> dict[str, Any]:
    """Read a YAML file whose document must be a mapping.

    Args:
        path: the file.
        what: what it is, for messages (``"rig"``, ``"scene"``).

    Raises:
        InputError: missing, unreadable, not YAML, or not a mapping.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(path, None, f"{what} file not found") from None
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(path, None, f"cannot read {what} file ({err})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise InputError(path, None, f"not valid YAML ({err})") from None
    if not isinstance(data, dict):
        raise InputError(path, None, f"must be a YAML mapping (got {type(data).__name__})")
    return data


def mapping(path: Path, field: str, value: Any, allowed: tuple[str, ...]) -> dict[str, Any]:
    """A nested mapping whose keys are all in ``allowed`` (unknown keys are typos)."""
    if not isinstance(value, dict):
        raise InputError(path, field, f"must be a mapping (got {type(value).__name__})")
    for key in value:
        if key not in allowed:
            raise InputError(path, f"{field}.{key}", f"unknown field (expected one of {', '.join(allowed)})")
    return value


def number(path: Path, field: str, value: Any, *, positive: bool = False, nonneg: bool = False) -> float:
    """A finite real number (booleans are not numbers), optionally > 0 or >= 0."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InputError(path, field, f"must be a number (got {value!r})")
    out = float(value)
    if not math.isfinite(out):
        raise InputError(path, field, f"must be finite (got {value!r})")
    if positive and out <= 0:
        raise InputError(path, field, f"must be > 0 (got {value!r})")
    if nonneg and out < 0:
        raise InputError(path, field, f"must be >= 0 (got {value!r})")
    return out


def integer(path: Path, field: str, value: Any, *, minimum: int | None = None) -> int:
    """An integer (booleans and floats are not), optionally >= ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise InputError(path, field, f"must be an integer (got {value!r})")
    if minimum is not None and value < minimum:
        raise InputError(path, field, f"must be >= {minimum} (got {value!r})")
    return int(value)


def matrix(path: Path, field: str | None, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    """A finite float64 array of exactly ``shape``."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(path, field, f"must be a numeric array of shape {shape}") from None
    if arr.shape != shape:
        raise InputError(path, field, f"must have shape {shape} (got {arr.shape})")
    if not np.all(np.isfinite(arr)):
        raise InputError(path, field, "must be finite (has NaN or inf)")
    return arr


def is_rotation(R: np.ndarray, atol: float = RIGID_ATOL) -> bool:
    """Whether a (3, 3) matrix is orthonormal with determinant +1."""
    return bool(np.allclose(R @ R.T, np.eye(3), atol=atol) and np.linalg.det(R) > 0)


def rigid_transform(path: Path, field: str | None, value: Any) -> np.ndarray:
    """A (4, 4) rigid transform: finite, last row ``0 0 0 1``, rotation block orthonormal, det +1."""
    T = matrix(path, field, value, (4, 4))
    if not np.allclose(T[3], [0, 0, 0, 1], atol=1e-9):
        raise InputError(path, field, f"last row must be [0, 0, 0, 1] (got {T[3].tolist()})")
    if not is_rotation(T[:3, :3]):
        raise InputError(
            path, field, "must be rigid: the upper-left 3×3 must be a rotation (orthonormal, det +1)"
        )
    return T
