"""Triangle-mesh primitives for the scene generator (numpy only).

Every function returns ``(vertices, triangles)``: (V, 3) float64 metres in the shape's local
frame and (F, 3) int32 indices wound counter-clockwise seen from outside (outward normals).
"""

from __future__ import annotations

import numpy as np


def ellipsoid(
    radii_m: tuple[float, float, float], *, n_lat: int = 20, n_lon: int = 40
) -> tuple[np.ndarray, np.ndarray]:
    """A closed UV ellipsoid centred at the origin, polar axis = local z.

    Args:
        radii_m: semi-axes along local x, y, z in metres.
        n_lat: rings from pole to pole (>= 3).
        n_lon: vertices per ring (>= 3).
    """
    if n_lat < 3 or n_lon < 3:
        raise ValueError(f"n_lat and n_lon must be >= 3 (got {n_lat}, {n_lon})")
    theta = np.linspace(0, np.pi, n_lat + 1)[1:-1]  # polar angle of the inner rings
    phi = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    ring = np.stack([st * np.cos(phi), st * np.sin(phi), np.broadcast_to(ct, (len(theta), n_lon))], axis=-1)
    unit = np.concatenate([[[0.0, 0.0, 1.0]], ring.reshape(-1, 3), [[0.0, 0.0, -1.0]]])
    vertices = unit * np.asarray(radii_m, dtype=np.float64)
    top, bottom = 0, len(unit) - 1
    tris = []
    j = np.arange(n_lon)
    jn = (j + 1) % n_lon
    first = 1
    tris.append(np.stack([np.full(n_lon, top), first + j, first + jn], axis=1))
    for r in range(len(theta) - 1):
        a, b = first + r * n_lon, first + (r + 1) * n_lon
        tris.append(np.stack([a + j, b + j, b + jn], axis=1))
        tris.append(np.stack([a + j, b + jn, a + jn], axis=1))
    last = first + (len(theta) - 1) * n_lon
    tris.append(np.stack([np.full(n_lon, bottom), last + jn, last + j], axis=1))
    return vertices, np.concatenate(tris).astype(np.int32)


def cylinder(
    radius_m: float, length_m: float, *, n_around: int = 16, n_along: int = 1, caps: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """A cylinder along local z from z = 0 to z = ``length_m``, optionally capped (closed)."""
    phi = np.linspace(0, 2 * np.pi, n_around, endpoint=False)
    z = np.linspace(0.0, length_m, n_along + 1)
    circle = np.stack([radius_m * np.cos(phi), radius_m * np.sin(phi)], axis=1)
    vertices = np.concatenate([np.column_stack([circle, np.full(n_around, zz)]) for zz in z])
    j = np.arange(n_around)
    jn = (j + 1) % n_around
    tris = []
    for r in range(n_along):
        a, b = r * n_around, (r + 1) * n_around
        tris.append(np.stack([a + j, a + jn, b + jn], axis=1))
        tris.append(np.stack([a + j, b + jn, b + j], axis=1))
    if caps:
        c0, c1 = len(vertices), len(vertices) + 1
        vertices = np.concatenate([vertices, [[0.0, 0.0, 0.0], [0.0, 0.0, length_m]]])
        last = n_along * n_around
        tris.append(np.stack([np.full(n_around, c0), jn, j], axis=1))
        tris.append(np.stack([np.full(n_around, c1), last + j, last + jn], axis=1))
    return vertices, np.concatenate(tris).astype(np.int32)


def leaf(
    length_m: float,
    width_m: float,
    *,
    fold_m: float = 0.0,
    curl_m: float = 0.0,
    n_along: int = 12,
    n_across: int = 6,
) -> tuple[np.ndarray, np.ndarray]:
    """A thin, open leaf blade in the local xy plane: midrib along +x from the base at the origin.

    The outline is a pointed ellipse (width ``width_m`` at the middle); ``fold_m`` lifts the
    edges (V fold along the midrib) and ``curl_m`` bends the tip along local z. Normal: +z.
    """
    s = np.linspace(0.0, 1.0, n_along + 1)  # along the midrib
    half = 0.5 * width_m * np.sin(np.pi * s) ** 0.8
    t = np.linspace(-1.0, 1.0, 2 * n_across + 1)  # across
    ss, tt = np.meshgrid(s, t, indexing="ij")
    x = ss * length_m
    y = tt * half[:, None]
    zz = fold_m * np.abs(tt) * np.sin(np.pi * ss) + curl_m * ss**2
    vertices = np.stack([x, y, zz], axis=-1).reshape(-1, 3)
    cols = 2 * n_across + 1
    tris = []
    for i in range(n_along):
        for k in range(cols - 1):
            a, b = i * cols + k, (i + 1) * cols + k
            tris.append([a, b, b + 1])
            tris.append([a, b + 1, a + 1])
    return vertices, np.asarray(tris, dtype=np.int32)


def plane(width_m: float, height_m: float, *, n: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """A flat ``width × height`` rectangle in the local xy plane, centred, normal +z, n × n cells."""
    x = np.linspace(-width_m / 2, width_m / 2, n + 1)
    y = np.linspace(-height_m / 2, height_m / 2, n + 1)
    xx, yy = np.meshgrid(x, y, indexing="ij")
    vertices = np.stack([xx, yy, np.zeros_like(xx)], axis=-1).reshape(-1, 3)
    tris = []
    for i in range(n):
        for k in range(n):
            a, b = i * (n + 1) + k, (i + 1) * (n + 1) + k
            tris.append([a, b, b + 1])
            tris.append([a, b + 1, a + 1])
    return vertices, np.asarray(tris, dtype=np.int32)
