"""Procedural surface texture: a deterministic function of the 3-D surface point.

Stereo matching needs texture on every surface, and the texture must stick to the surface (the
same point looks the same from the left and the right camera, and from every view of a
next-best-view run). So the texture is a pure function of the point in the object's own (rest)
frame: multi-octave *value noise* on a 3-D lattice whose values come from a fixed integer hash
(no random generator, so it is identical on every machine and numpy version).

Physical scale: the coarsest octave has cells of ``scale_m`` (3 mm by default), the finer ones
``OCTAVE_RATIO`` times smaller each (1.35 mm, 0.6 mm). At 0.2–0.35 m with ``fx`` = 1750 px a
millimetre spans 5–9 px, so the pattern is resolved by the usual 5–11 px matching windows.

Speed: the trilinear lattice lookup is done with :func:`cv2.remap` on a 2-D strip of the
lattice's z-slices (two bilinear lookups and one lerp per octave). Each octave is rotated and
shifted by a fixed amount, so the 64-cell period of the lattice never shows up as a repeating
pattern.
"""

from __future__ import annotations

import cv2
import numpy as np

#: Lattice period in cells (per axis).
PERIOD = 64
_TILE = PERIOD + 1  # one duplicated row/column so that bilinear lookups wrap inside a slice
#: Ratio between the cell sizes of consecutive octaves.
OCTAVE_RATIO = 0.45
#: Weights of the octaves, coarse to fine.
OCTAVE_WEIGHTS = (0.5, 0.33, 0.17)
#: Default cell size of the coarsest octave, metres.
DEFAULT_SCALE_M = 0.003


def _hash32(x: np.ndarray) -> np.ndarray:
    """A fixed 32-bit integer mixing function (lowbias32 by C. Wellons)."""
    x = x.astype(np.uint32)
    x ^= x >> np.uint32(16)
    x *= np.uint32(0x7FEB352D)
    x ^= x >> np.uint32(15)
    x *= np.uint32(0x846CA68B)
    x ^= x >> np.uint32(16)
    return x


def _lattice() -> np.ndarray:
    """(PERIOD, PERIOD, PERIOD) float32 lattice values in [0, 1], indexed [k, j, i] (z, y, x)."""
    k, j, i = np.meshgrid(*(np.arange(PERIOD, dtype=np.uint32),) * 3, indexing="ij")
    with np.errstate(over="ignore"):
        h = _hash32(i * np.uint32(73856093) ^ j * np.uint32(19349663) ^ k * np.uint32(83492791))
    return (h.astype(np.float64) / 2.0**32).astype(np.float32)


def _atlas(lattice: np.ndarray) -> np.ndarray:
    """The z-slices of ``lattice`` stacked as a strip of (PERIOD+1)² tiles.

    Each slice is wrapped by one texel (row and column), and slice 0 is repeated after the last,
    so that slice ``k + 1`` always follows slice ``k`` and no modulo is needed for the lookup.
    Shape ((PERIOD + 1) * (PERIOD + 1), PERIOD + 1) float32; rows = y, cols = x.
    """
    slices = np.concatenate([lattice, lattice[:1]], axis=0)  # (PERIOD + 1, PERIOD, PERIOD)
    tiles = np.pad(slices, ((0, 0), (0, 1), (0, 1)), mode="wrap")
    return np.ascontiguousarray(tiles.reshape(-1, _TILE))


_ATLAS = _atlas(_lattice())


def _octave_transforms() -> list[tuple[np.ndarray, np.ndarray]]:
    """Fixed (rotation, offset in cells) per octave, so octaves share no lattice axes or period."""
    out = []
    for o, (ax, ay, az) in enumerate(((0.3, 1.1, 0.7), (1.9, 0.4, 2.6), (0.8, 2.3, 1.4))):
        rot, _ = cv2.Rodrigues(np.array([ax, ay, az], dtype=np.float64))
        offset = np.array([17.3, 41.9, 5.7]) * (o + 1)
        out.append((rot.astype(np.float32), offset.astype(np.float32)))
    return out


_OCTAVES = _octave_transforms()


_COLS = 1024  # cv2.remap maps are (rows, _COLS); rows must stay below 32767
_CHUNK = _COLS * 16384


def _lookup(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Trilinear value noise at lattice coordinates -> float32 in [0, 1].

    ``x``, ``y`` and ``z`` are (N,) float32 scratch arrays (modified in place) with N a
    multiple of ``_COLS``.
    """
    n = x.shape[0]
    w = np.empty_like(x)
    # wrap into [0, PERIOD]: v -= PERIOD * floor(v / PERIOD). Rounding may give exactly PERIOD,
    # which the wrap texel / repeated slice of the atlas maps to the value at 0.
    for v in (x, y, z):
        np.multiply(v, np.float32(1.0 / PERIOD), out=w)
        np.floor(w, out=w)
        w *= np.float32(PERIOD)
        v -= w
    np.floor(z, out=w)
    z -= w  # fraction along the lattice's z axis
    w *= np.float32(_TILE)
    y += w  # row in the atlas of slice floor(z); slice floor(z) + 1 starts _TILE rows below
    out = np.empty(n, dtype=np.float32)
    for s in range(0, n, _CHUNK):
        e = min(n, s + _CHUNK)
        shape = ((e - s) // _COLS, _COLS)
        mx, my = x[s:e].reshape(shape), y[s:e].reshape(shape)
        v0 = cv2.remap(_ATLAS, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        my += np.float32(_TILE)
        v1 = cv2.remap(_ATLAS, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        v1 -= v0
        v1 *= z[s:e].reshape(shape)
        v1 += v0
        out[s:e] = v1.reshape(-1)
    return out


def seed_offset_m(seed: int) -> np.ndarray:
    """(3,) float64 shift in metres that gives object ``seed`` its own part of the texture field."""
    h = _hash32(np.array([seed * 3 + 1, seed * 3 + 2, seed * 3 + 3], dtype=np.uint64) & 0xFFFFFFFF)
    return (h.astype(np.float64) / 2.0**32) * 10.0 - 5.0


def noise(points_m: np.ndarray, *, scale_m: float = DEFAULT_SCALE_M, octaves: int = 3) -> np.ndarray:
    """Multi-octave value noise at 3-D points.

    Args:
        points_m: (N, 3) points in metres (any float dtype).
        scale_m: cell size of the coarsest octave, metres (> 0).
        octaves: number of octaves, 1 to 3.

    Returns:
        (N,) float32 in [0, 1], mean ≈ 0.5; a deterministic function of each point alone.
    """
    points = np.asarray(points_m)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points_m must have shape (N, 3) (got {points.shape})")
    if not scale_m > 0:
        raise ValueError(f"scale_m must be > 0 (got {scale_m})")
    if not 1 <= octaves <= len(_OCTAVES):
        raise ValueError(f"octaves must be 1..{len(_OCTAVES)} (got {octaves})")
    if points.shape[0] == 0:
        return np.zeros(0, dtype=np.float32)
    weights = np.asarray(OCTAVE_WEIGHTS[:octaves], dtype=np.float32)
    weights /= weights.sum()
    n = points.shape[0]
    padded = -(-n // _COLS) * _COLS
    p = np.zeros((padded, 1, 3), dtype=np.float32)
    p[:n, 0] = points
    out = np.zeros(padded, dtype=np.float32)
    cell = scale_m
    for o in range(octaves):
        rot, offset = _OCTAVES[o]
        affine = np.hstack([rot / np.float32(cell), offset[:, None]]).astype(np.float64)
        # one output row at a time: cv2.transform is a fast, multi-threaded affine map
        x, y, z = (cv2.transform(p, affine[k : k + 1]).reshape(-1) for k in range(3))
        v = _lookup(x, y, z)
        v *= weights[o]
        out += v
        cell *= OCTAVE_RATIO
    return out[:n]


#: Stretch of the value noise (std ≈ 0.1) before ``contrast`` applies.
GAIN = 2.5


def brightness(
    points_m: np.ndarray, *, scale_m: float = DEFAULT_SCALE_M, contrast: float = 0.4
) -> np.ndarray:
    """The texture's brightness factor at 3-D points.

    ``1 + contrast * 2 * GAIN * (noise - 0.5)``, clipped to [0.2, 1.8]: with the default
    contrast a ±1σ noise value changes the brightness by about ±20 %.

    Args:
        points_m: (N, 3) points in metres, in the frame the texture sticks to.
        scale_m: cell size of the coarsest octave, metres.
        contrast: 0 gives 1 everywhere.

    Returns:
        (N,) float32.
    """
    factor = noise(points_m, scale_m=scale_m)
    factor -= np.float32(0.5)
    factor *= np.float32(contrast * 2.0 * GAIN)
    factor += np.float32(1.0)
    np.clip(factor, 0.2, 1.8, out=factor)
    return factor


def texture_colors(
    points_m: np.ndarray,
    base_rgb: np.ndarray,
    *,
    scale_m: float = DEFAULT_SCALE_M,
    contrast: float = 0.4,
) -> np.ndarray:
    """Modulate base colours by the texture at their points (see :func:`brightness`).

    Args:
        points_m: (N, 3) points in metres, in the frame the texture sticks to.
        base_rgb: (N, 3) or (3,) base colours (albedo) in [0, 1].
        scale_m: cell size of the coarsest octave, metres.
        contrast: 0 gives the base colour.

    Returns:
        (N, 3) float32 colours (not clipped to 1: the renderer's exposure clips).
    """
    factor = brightness(points_m, scale_m=scale_m, contrast=contrast)
    base = np.broadcast_to(np.asarray(base_rgb, dtype=np.float32), (factor.shape[0], 3))
    return base * factor[:, None]
