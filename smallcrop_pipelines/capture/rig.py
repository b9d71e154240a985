"""Stereo rig calibration: the ``rig.yaml`` of CONTRACTS.md §1.

Two value objects:

* :class:`StereoRig` — a rectified pair (pinhole, shared ``fx, fy, cy``, horizontal epipolar
  lines). Depth of a left pixel with disparity ``d`` is ``Z = fx * baseline_m / (d + cx_right - cx)``.
* :class:`UnrectifiedRig` — raw intrinsics, distortion and the right camera's pose w.r.t. the
  left (OpenCV ``stereoCalibrate`` convention). :mod:`smallcrop_pipelines.stereo.rectify` turns it
  into a :class:`StereoRig` plus remap tables.

Loading validates every field and raises :class:`~smallcrop_pipelines.errors.InputError`
naming the file and the field (``rig.yaml: baseline_m: must be > 0 (got 0.0)``).

Both carry the images' ``encoding`` (optional field, default ``srgb``): how the 8-bit values
relate to the light that reached the sensor. Cameras write sRGB-encoded images (values roughly
the light's 1/2.2 power); ``linear`` says the values are proportional to the light (the
project's simulator writes such images); a number γ says the values are the light's 1/γ power.
Stages whose cues assume light proportional to the values (the classical fruitlet segmenter's
shading-invariant colour, its limb darkening; the association network, trained on the
simulator's linear images) see :func:`linear_rgb` of the image; the others (stereo matching,
tags, the Mask R-CNN backend) see the image as stored.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from smallcrop_pipelines.errors import InputError
from smallcrop_pipelines.validation import is_rotation, load_yaml_mapping, matrix, number

RIG_FILENAME = "rig.yaml"
#: The named ``encoding`` values (a number γ, 1 ≤ γ ≤ 3, is a pure power law).
ENCODINGS = ("srgb", "linear")
DEFAULT_ENCODING = "srgb"


@dataclass(frozen=True)
class StereoRig:
    """A rectified stereo pair (CONTRACTS.md §1, rectified form).

    Attributes:
        width, height: image size in px.
        fx, fy: rectified focal lengths in px.
        cx, cy: left principal point in px.
        cx_right: right principal point (x) in px; ``cx_right - cx`` is Middlebury's ``doffs``.
        baseline_m: distance between the optical centres in metres.
        encoding: the images' encoding (module docstring): ``"srgb"``, ``"linear"`` or a γ.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    cx_right: float
    baseline_m: float
    encoding: str | float = DEFAULT_ENCODING

    @property
    def doffs_px(self) -> float:
        """``cx_right - cx`` in px: the disparity offset of a point at infinity."""
        return self.cx_right - self.cx

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the usual name of the matrix
        """(3, 3) float64 intrinsic matrix of the rectified left camera."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64)

    def depth_m(self, disparity_px: float) -> float:
        """Depth in metres of a disparity in px (``inf`` when the shifted disparity is <= 0)."""
        shifted = disparity_px + self.doffs_px
        return self.fx * self.baseline_m / shifted if shifted > 0 else math.inf

    def disparity_px(self, depth_m: float) -> float:
        """Disparity in px of a point at ``depth_m`` metres (inverse of :meth:`depth_m`)."""
        return self.fx * self.baseline_m / depth_m - self.doffs_px

    def to_dict(self) -> dict[str, Any]:
        """The ``rig.yaml`` mapping of this rig."""
        return {
            "width": int(self.width),
            "height": int(self.height),
            "fx": float(self.fx),
            "fy": float(self.fy),
            "cx": float(self.cx),
            "cy": float(self.cy),
            "cx_right": float(self.cx_right),
            "baseline_m": float(self.baseline_m),
            "encoding": self.encoding,
        }


@dataclass(frozen=True)
class UnrectifiedRig:
    """A raw stereo pair (CONTRACTS.md §1, ``rectified: false``).

    Attributes:
        width, height: image size in px.
        K_left, K_right: (3, 3) float64 intrinsic matrices.
        dist_left, dist_right: (5,) float64 distortion ``k1, k2, p1, p2, k3``.
        R: (3, 3) rotation of the right camera w.r.t. the left (OpenCV ``stereoCalibrate``).
        T: (3,) translation in metres, same convention (``x_right = R @ x_left + T``).
        encoding: the images' encoding (module docstring).
    """

    width: int
    height: int
    K_left: np.ndarray
    dist_left: np.ndarray
    K_right: np.ndarray
    dist_right: np.ndarray
    R: np.ndarray
    T: np.ndarray
    encoding: str | float = DEFAULT_ENCODING

    @property
    def baseline_m(self) -> float:
        """Distance between the optical centres in metres."""
        return float(np.linalg.norm(self.T))

    def to_dict(self) -> dict[str, Any]:
        """The ``rig.yaml`` mapping of this rig."""
        return {
            "rectified": False,
            "width": int(self.width),
            "height": int(self.height),
            "left": {"K": self.K_left.tolist(), "dist": self.dist_left.tolist()},
            "right": {"K": self.K_right.tolist(), "dist": self.dist_right.tolist()},
            "R": self.R.tolist(),
            "T": self.T.tolist(),
            "encoding": self.encoding,
        }

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, UnrectifiedRig):
            return NotImplemented
        return (self.width, self.height, self.encoding) == (
            other.width,
            other.height,
            other.encoding,
        ) and all(
            np.array_equal(a, b)
            for a, b in zip(
                (self.K_left, self.dist_left, self.K_right, self.dist_right, self.R, self.T),
                (other.K_left, other.dist_left, other.K_right, other.dist_right, other.R, other.T),
                strict=True,
            )
        )

    __hash__ = None  # type: ignore[assignment]  # arrays are mutable


Rig = StereoRig | UnrectifiedRig


# --------------------------------------------------------------------------- parsing


def _size(path: Path, data: dict[str, Any], field: str) -> int:
    if field not in data:
        raise InputError(path, field, "missing")
    value = data[field]
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise InputError(path, field, f"must be a positive integer in px (got {value!r})")
    return int(value)


def _intrinsics(path: Path, side: str, value: Any) -> tuple[np.ndarray, np.ndarray]:
    if not isinstance(value, dict):
        raise InputError(path, side, "must be a mapping with K and dist")
    if "K" not in value:
        raise InputError(path, f"{side}.K", "missing")
    K = matrix(path, f"{side}.K", value["K"], (3, 3))  # noqa: N806
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise InputError(path, f"{side}.K", f"focal lengths must be > 0 (got {K[0, 0]}, {K[1, 1]})")
    if not (K[1, 0] == K[2, 0] == K[2, 1] == 0 and K[2, 2] == 1):
        raise InputError(path, f"{side}.K", "must be upper triangular with K[2][2] = 1")
    dist = np.asarray(value.get("dist", [0.0] * 5), dtype=np.float64).ravel()
    if dist.size not in (4, 5, 8, 12, 14) or not np.all(np.isfinite(dist)):
        raise InputError(path, f"{side}.dist", f"must be 5 finite numbers (got {dist.tolist()})")
    return K, dist


def rig_from_dict(data: Any, path: str | Path = RIG_FILENAME) -> Rig:
    """Validate a parsed ``rig.yaml`` mapping and return the rig it describes.

    Args:
        data: the parsed YAML document.
        path: the file it came from, used in error messages.

    Raises:
        InputError: naming ``path`` and the offending field.
    """
    path = Path(path)
    if not isinstance(data, dict):
        raise InputError(path, None, f"must be a YAML mapping (got {type(data).__name__})")
    width, height = _size(path, data, "width"), _size(path, data, "height")
    rectified = data.get("rectified", True)
    if not isinstance(rectified, bool):
        raise InputError(path, "rectified", f"must be true or false (got {rectified!r})")
    encoding = _encoding(path, data.get("encoding", DEFAULT_ENCODING))
    if rectified:
        for field in ("fx", "fy", "cx", "cy", "baseline_m"):
            if field not in data:
                raise InputError(path, field, "missing")
        fx = number(path, "fx", data["fx"], positive=True)
        fy = number(path, "fy", data["fy"], positive=True)
        cx = number(path, "cx", data["cx"])
        cy = number(path, "cy", data["cy"])
        cx_right = number(path, "cx_right", data.get("cx_right", cx))
        baseline = number(path, "baseline_m", data["baseline_m"], positive=True)
        if baseline > 10:
            raise InputError(path, "baseline_m", f"must be in metres (got {baseline}; mm?)")
        return StereoRig(width, height, fx, fy, cx, cy, cx_right, baseline, encoding)
    for field in ("left", "right", "R", "T"):
        if field not in data:
            raise InputError(path, field, "missing")
    K_left, dist_left = _intrinsics(path, "left", data["left"])  # noqa: N806
    K_right, dist_right = _intrinsics(path, "right", data["right"])  # noqa: N806
    R = matrix(path, "R", data["R"], (3, 3))  # noqa: N806
    if not is_rotation(R):
        raise InputError(path, "R", "must be a rotation matrix (orthonormal, det = +1)")
    T = matrix(path, "T", np.asarray(data["T"], dtype=object).ravel().tolist(), (3,))  # noqa: N806
    if not 0 < np.linalg.norm(T) <= 10:
        raise InputError(path, "T", f"baseline |T| must be > 0 and in metres (got {np.linalg.norm(T)})")
    return UnrectifiedRig(width, height, K_left, dist_left, K_right, dist_right, R, T, encoding)


def normalise_encoding(value: Any) -> str | float:
    """A valid ``encoding``: one of :data:`ENCODINGS` (any case) or a γ in [1, 3], a number or
    its text (1 is ``"linear"``). Raises ValueError otherwise."""
    if isinstance(value, str) and value.strip().lower() in ENCODINGS:
        return value.strip().lower()
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            pass
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        gamma = float(value)
        if math.isfinite(gamma) and 1.0 <= gamma <= 3.0:
            return "linear" if gamma == 1.0 else gamma
    raise ValueError(f"must be one of {', '.join(ENCODINGS)} or a gamma in [1, 3] (got {value!r})")


def _encoding(path: Path, value: Any) -> str | float:
    try:
        return normalise_encoding(value)
    except ValueError as exc:
        raise InputError(path, "encoding", str(exc)) from None


@functools.lru_cache(maxsize=16)
def _lut(encoding: str | float, decode: bool) -> np.ndarray:
    """256-entry uint8 table from encoded values to light (``decode``) or back."""
    v = np.arange(256, dtype=np.float64) / 255.0
    if encoding == "srgb":
        if decode:
            out = np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)
        else:
            out = np.where(v <= 0.0031308, 12.92 * v, 1.055 * v ** (1 / 2.4) - 0.055)
    else:
        out = v ** (float(encoding) if decode else 1.0 / float(encoding))
    return np.clip(np.rint(out * 255.0), 0, 255).astype(np.uint8)


def _through(image: np.ndarray, encoding: str | float, decode: bool) -> np.ndarray:
    encoding = normalise_encoding(encoding)
    if encoding == "linear":
        return image
    if image.dtype != np.uint8:
        raise ValueError(f"needs a uint8 image (got {image.dtype})")
    return _lut(encoding, decode)[image]


def linear_rgb(image: np.ndarray, encoding: str | float) -> np.ndarray:
    """``image`` (uint8) with values proportional to the light (0–255), by its ``encoding``
    (module docstring); the image itself when it is ``linear``. 8-bit, as the stages that read it
    expect: the darkest sRGB values (below ~13) all become 0–1, which those stages treat as black
    anyway."""
    return _through(image, encoding, decode=True)


def encoded_rgb(image: np.ndarray, encoding: str | float) -> np.ndarray:
    """The inverse of :func:`linear_rgb`: a uint8 image of values proportional to the light, as a
    camera writing ``encoding`` would store it (the simulator's ``encoding`` option)."""
    return _through(image, encoding, decode=False)


def load_rig(path: str | Path) -> Rig:
    """Read and validate one ``rig.yaml``.

    Raises:
        InputError: the file is missing, not YAML, or a field is missing or absurd.
    """
    return rig_from_dict(load_yaml_mapping(path, "rig"), path)


def save_rig(rig: Rig, path: str | Path) -> Path:
    """Write ``rig`` as a ``rig.yaml`` (the inverse of :func:`load_rig`)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(rig.to_dict(), sort_keys=False), encoding="utf-8")
    return path


def find_rig_file(folder: str | Path, root: str | Path) -> Path:
    """The nearest ``rig.yaml`` in ``folder`` or a parent folder, up to and including ``root``.

    Raises:
        InputError: no ``rig.yaml`` between ``folder`` and ``root``.
    """
    folder, root = Path(folder).resolve(), Path(root).resolve()
    current = folder
    while True:
        candidate = current / RIG_FILENAME
        if candidate.is_file():
            return candidate
        if current == root or current.parent == current:
            break
        current = current.parent
    raise InputError(
        folder / RIG_FILENAME, None, f"no {RIG_FILENAME} in this folder or above it up to {root}"
    )
