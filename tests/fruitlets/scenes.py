"""Analytic fruitlet scenes for the segmenter tests: a matte sphere lit from the camera."""

import numpy as np

#: The sphere's lit colour (RGB at full shading) and the floor added to it.
FRUIT_RGB = np.array([120.0, 190.0, 80.0])


def draw_sphere(
    image: np.ndarray, depth: np.ndarray, u: float, v: float, radius_m: float, z_m: float, fx: float
) -> None:
    """Draw, in place, a matte green sphere of ``radius_m`` whose silhouette is centred at pixel
    ``(u, v)`` at depth ``z_m`` (its silhouette radius ``radius_m · fx / z_m``), shaded as lit
    from the camera (brightness ∝ the surface's cosine to the view), and its depth (the sphere's
    surface, nearest ``z_m − radius_m``)."""
    h, w = depth.shape
    ys, xs = np.mgrid[:h, :w].astype(np.float64)
    r_px = radius_m * fx / z_m
    rho2 = ((xs - u) ** 2 + (ys - v) ** 2) / r_px**2
    inside = rho2 < 1
    shade = np.sqrt(np.clip(1 - rho2, 0, 1))
    image[inside] = FRUIT_RGB * shade[inside, None] + 15
    depth[inside] = z_m - radius_m * shade[inside]
