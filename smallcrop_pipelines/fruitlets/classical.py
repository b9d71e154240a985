"""Classical fruitlet detector + segmenter: blobs at physical scales, star-shaped boundaries, 3-D grouping.

No learning, so it works on any image whose fruitlets are roundish and lit (the project's
simulator, flash captures). Steps, with every scale derived from the rig and the disparity:

1. **Scales.** The fruit's depth range is taken from the disparities around the tag (the tag
   hangs beside the cluster); diameters ``min_diameter_mm``..``max_diameter_mm`` at those depths
   give the blob radii ``r`` (px) to search.
2. **Candidates.** The scale-normalised determinant of the Hessian (``σ⁴·det H`` of the
   luminance, ``σ = r/√2``) responds to round blobs, not to stems or leaf edges (ridges have one
   flat direction, so ``det H ≈ 0``); local maxima in space and scale above ``min_blob`` are
   candidates (large scales are computed on a downsampled image).
3. **Boundary.** From each candidate centre, ``n_rays`` rays sample shading-invariant colour
   features (chromaticity and log brightness, :func:`_shading_invariant`); the boundary on a
   ray is the sub-pixel middle of the largest outward step of the distance to the fruit's own
   colour (median of its inner disc). A boundary point is **occluded** when the
   disparity just outside it is nearer than the fruit (something in front), or the ray leaves
   the image; occluded points bound the visible mask but are not used for the size.
4. **Fit and checks.** ``cv2.fitEllipse`` on the unoccluded boundary points, refitted without
   points that fall well inside the ellipse (an occluder of the fruit's own depth); the candidate
   is kept when its diameter is physical, the ellipse is round enough and its boundary is sharp
   and consistent (these make the score).
5. **Cluster class.** Detections are grouped in 3-D by single linkage (``cluster_link_m``); the
   group holding the detection nearest the tag is the tagged cluster (``in_cluster``).

The visible mask is the polygon through all boundary points; the sizing stage fits its
ellipse on the unoccluded part only (:attr:`ClassicalFruit.fit_points`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.cluster.hierarchy import fcluster, linkage

from smallcrop_pipelines.capture.rig import StereoRig
from smallcrop_pipelines.fruitlets.detections import FruitletDetection
from smallcrop_pipelines.fruitlets.tags import TagDetection, tag_mask


@dataclass(frozen=True)
class ClassicalParams:
    """Settings of :func:`segment_fruitlets` (all physical or relative; none tuned to one scene)."""

    min_diameter_mm: float = 3.0
    max_diameter_mm: float = 40.0
    #: Depth band searched around the tag, metres (the cluster hangs within a few cm of it).
    depth_band_m: float = 0.08
    #: Ratio between consecutive blob scales.
    scale_step: float = 1.2
    #: Minimum scale-normalised DoH response, in units of the luminance's robust contrast².
    min_blob: float = 0.02
    n_rays: int = 72
    #: Candidates within this share of a traced candidate's radius (at a similar scale) are skipped.
    revisit_fraction: float = 0.25
    #: Where between the inside and outside feature levels the boundary is put: the middle of the
    #: step (the features do not follow the fruit's darkening towards its limb, so the step is
    #: a blurred step edge whose middle is the silhouette).
    edge_level: float = 0.5
    #: A ray's boundary needs a step of at least this (feature units of :func:`_shading_invariant`).
    min_edge_step: float = 3.0
    #: Minimum share of rays with an unoccluded boundary point to size a fruit.
    min_unoccluded: float = 0.35
    #: Minimum minor/major axis ratio of a fruit's ellipse.
    min_axis_ratio: float = 0.6
    #: A boundary point is occluded when the disparity just outside it exceeds the fruit's
    #: maximum disparity by more than this (px).
    occluder_margin_px: float = 1.5
    #: Boundary roughness (RMS distance of the unoccluded boundary to its ellipse, relative to the
    #: ellipse's radius) at which the score falls by 1/e: fruit outlines are smooth ellipses.
    rms_scale: float = 0.07
    #: Detections with a lower score are dropped.
    min_score: float = 0.35
    #: Fruit centres closer than this (metres) belong to one cluster (single linkage).
    cluster_link_m: float = 0.025


@dataclass(frozen=True, eq=False)
class ClassicalFruit:
    """Internal result of :func:`segment_fruitlets` for one fruit (the detection and its fit)."""

    detection: FruitletDetection
    centre_px: np.ndarray  # (2,) x, y
    boundary_px: np.ndarray  # (n_rays, 2) x, y
    occluded: np.ndarray  # (n_rays,) bool
    ellipse: tuple  # cv2.fitEllipse result on the unoccluded points
    disparity_px: float

    @property
    def fit_points(self) -> np.ndarray:
        return self.boundary_px[~self.occluded]


#: Feature units per e-fold of brightness (see :func:`_shading_invariant`).
BRIGHTNESS_WEIGHT = 4.0


def _shading_invariant(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) float32 features whose step at an outline does not depend on shading.

    A matte fruit lit by a flash beside the lens darkens steadily towards its limb, so a
    brightness edge lies well inside the silhouette. Its chromaticity (r, g of normalised RGB)
    stays the fruit's own up to the limb; brightness enters only through its logarithm, which
    still separates a fruit from a black background. Units: 100 per unit of chromaticity,
    25 per e-fold of brightness (1 unit ≈ a few noise std on a mid-grey pixel).
    """
    rgb = cv2.GaussianBlur(image.astype(np.float32), (0, 0), 1.0)
    total = rgb.sum(axis=2) + 30.0  # + 30 DN: chromaticity of near-black pixels is noise
    out = np.empty(rgb.shape, dtype=np.float32)
    out[..., 0] = 100.0 * rgb[..., 0] / total
    out[..., 1] = 100.0 * rgb[..., 1] / total
    out[..., 2] = BRIGHTNESS_WEIGHT * np.log(total / 30.0)
    return out


def _lab(image: np.ndarray) -> np.ndarray:
    lab = cv2.cvtColor(image, cv2.COLOR_RGB2LAB).astype(np.float32)
    lab[..., 0] *= 100.0 / 255.0
    lab[..., 1:] -= 128.0
    return cv2.GaussianBlur(lab, (0, 0), 1.0)


def _doh(grey: np.ndarray, sigma: float) -> np.ndarray:
    g = cv2.GaussianBlur(grey, (0, 0), sigma)
    gxx = cv2.Sobel(g, cv2.CV_32F, 2, 0, ksize=3)
    gyy = cv2.Sobel(g, cv2.CV_32F, 0, 2, ksize=3)
    gxy = cv2.Sobel(g, cv2.CV_32F, 1, 1, ksize=3) * 0.25  # Sobel 1,1 (ksize 3) is 4× the mixed derivative
    return (sigma**4) * (gxx * gyy - gxy * gxy)


def _candidates(grey: np.ndarray, radii_px: np.ndarray, min_blob: float, exclude: np.ndarray) -> list:
    """(x, y, r, response) of spatial DoH maxima at every scale, strongest first.

    (Keeping only maxima across scale too lost about 7 % of the fruit found: the scale whose
    DoH peaks is not always one the boundary search can start from; near-duplicates are
    skipped in :func:`segment_fruitlets` instead.)
    """
    contrast = float(np.percentile(grey, 99) - np.percentile(grey, 1)) or 1.0
    h, w = grey.shape
    maps = []
    for r in radii_px:
        sigma = r / math.sqrt(2.0)
        f = max(1, int(sigma // 3))  # keep sigma >= 3 px on the working image
        small = grey if f == 1 else cv2.resize(grey, (w // f, h // f), interpolation=cv2.INTER_AREA)
        resp = _doh(small, sigma / f) / (contrast * contrast)
        maps.append((f, resp))
    out = []
    for s_idx, (f, resp) in enumerate(maps):
        sigma = radii_px[s_idx] / math.sqrt(2.0)
        win = max(3, int(2 * (sigma / f)) | 1)
        peaks = (resp == cv2.dilate(resp, np.ones((win, win), np.uint8))) & (resp > min_blob)
        ys, xs = np.nonzero(peaks)
        for y, x in zip(ys.tolist(), xs.tolist(), strict=True):
            X, Y = (x + 0.5) * f - 0.5, (y + 0.5) * f - 0.5
            xi, yi = int(round(X)), int(round(Y))
            if not (0 <= xi < w and 0 <= yi < h) or exclude[yi, xi]:
                continue
            out.append((X, Y, float(radii_px[s_idx]), float(resp[y, x])))
    out.sort(key=lambda c: -c[3])
    return out


def _sample(img: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    return cv2.remap(img, xs.astype(np.float32), ys.astype(np.float32), cv2.INTER_LINEAR, borderValue=np.nan)


def _fit_ellipse(points: np.ndarray) -> tuple | None:
    if len(points) < 6:
        return None
    e = cv2.fitEllipse(points.astype(np.float32).reshape(-1, 1, 2))
    (cx, cy), (a, b), _ = e
    if not (np.isfinite([cx, cy, a, b]).all() and min(a, b) > 1.0):
        return None
    return e


def _ellipse_radial_residual(e: tuple, points: np.ndarray) -> np.ndarray:
    """Signed distance-like residual (px) of points to an ellipse: >0 outside, <0 inside."""
    (cx, cy), (a, b), ang = e
    t = np.deg2rad(ang)
    c, s = math.cos(t), math.sin(t)
    dx, dy = points[:, 0] - cx, points[:, 1] - cy
    u, v = c * dx + s * dy, -s * dx + c * dy
    rho = np.sqrt((u / (a / 2)) ** 2 + (v / (b / 2)) ** 2)
    return (rho - 1.0) * 0.25 * (a + b)


def _trace(lab, disparity, x, y, r, params, shape):
    """Boundary of one candidate; returns None or (boundary, occluded, step_de, fruit_disp).

    On each ray the colour distance to the fruit's colour (median of its inner disc) is sampled
    every 0.5 px; the boundary is where the step ``mean(outside 3 px) - mean(inside 3 px)`` is
    largest over ``0.5 r .. 1.9 r``, refined to the sub-pixel crossing of the half level between
    the two means (unbiased for a blurred step edge).
    """
    h, w = shape
    n = params.n_rays
    step = 0.5
    theta = np.arange(n) * (2 * np.pi / n)
    t = np.arange(0.2 * r, 1.9 * r + 4.0, step)
    cos, sin = np.cos(theta)[:, None], np.sin(theta)[:, None]
    colours = _sample(lab, x + cos * t[None, :], y + sin * t[None, :])  # (n, T, 3)
    inner = t <= 0.45 * r
    core = colours[:, inner].reshape(-1, 3)
    core = core[np.isfinite(core).all(axis=1)]
    if len(core) < 8:
        return None
    ref = np.median(core, axis=0)
    dist = np.linalg.norm(colours - ref, axis=2)  # (n, T) feature distance to the fruit colour
    dist = np.where(np.isfinite(dist), dist, 100.0)  # outside the image: far from any colour
    k = int(round(3.0 / step))
    csum = np.concatenate([np.zeros((n, 1)), np.cumsum(dist, axis=1)], axis=1)
    idx = np.arange(k, len(t) - k)  # boundary between samples i-1 and i
    inside = (csum[:, idx] - csum[:, idx - k]) / k
    outside = (csum[:, idx + k] - csum[:, idx]) / k
    contrast = outside - inside
    allowed = (t[idx] >= 0.5 * r) & (t[idx] <= 1.9 * r)
    contrast = np.where(allowed[None, :], contrast, -np.inf)
    best = np.argmax(contrast, axis=1)
    rows = np.arange(n)
    step_de = contrast[rows, best]
    i = idx[best]
    lo_level, hi_level = inside[rows, best], outside[rows, best]
    half = lo_level + params.edge_level * (hi_level - lo_level)
    # sub-pixel crossing of the level within i-k .. i+k: the first sample at or above it
    window = np.arange(-k, k)[None, :] + i[:, None]  # (n, 2k)
    seg = dist[rows[:, None], window]
    above = seg >= half[:, None]
    a = np.where(above.any(axis=1), np.argmax(above, axis=1), 0)
    f0 = seg[rows, np.maximum(a - 1, 0)]
    f1 = seg[rows, a]
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.where(f1 > f0, (half - f0) / (f1 - f0), 0.5)
    tb = np.where(a > 0, t[window[rows, np.maximum(a - 1, 0)]] + frac * step, t[i] - 0.5 * step)
    bx, by = x + np.cos(theta) * tb, y + np.sin(theta) * tb
    boundary = np.column_stack([bx, by])
    # disparity of the fruit (max over its inner disc) and just outside each boundary point
    din = t <= 0.6 * r
    inner_d = _sample(disparity, x + cos * t[None, din], y + sin * t[None, din])
    fruit_d = float(np.nanmax(inner_d)) if np.isfinite(inner_d).any() else float("nan")
    out_t = tb[:, None] + np.array([2.0, 3.5, 5.0])[None, :]
    od = _sample(disparity, x + cos * out_t, y + sin * out_t)
    near = np.max(np.where(np.isfinite(od), od, -np.inf), axis=1)
    occluded = np.isfinite(fruit_d) & (near > fruit_d + params.occluder_margin_px)
    occluded |= (bx < 1) | (by < 1) | (bx > w - 2) | (by > h - 2)
    occluded |= step_de < params.min_edge_step  # no edge on this ray
    return boundary, occluded, step_de, fruit_d


def segment_fruitlets(
    image: np.ndarray,
    disparity: np.ndarray,
    rig: StereoRig,
    tag: TagDetection,
    params: ClassicalParams | None = None,
) -> list[ClassicalFruit]:
    """Detect and segment the fruitlets of one capture (see the module docstring).

    Args:
        image: (H, W, 3) uint8 RGB rectified left image.
        disparity: (H, W) float32 px, NaN invalid.
        rig: the rectified rig.
        tag: the capture's cluster tag.

    Returns:
        Fruits best score first; their masks do not overlap.
    """
    p = params or ClassicalParams()
    h, w = disparity.shape
    lab = _lab(image)
    grey = lab[..., 0].copy()
    features = _shading_invariant(image)
    tmask = tag_mask(tag, (h, w), margin=0.3)
    tag_disp = disparity[tag_mask(tag, (h, w), margin=-0.05) & np.isfinite(disparity)]
    if tag_disp.size:
        z_tag = rig.depth_m(float(np.median(tag_disp)))
    else:
        z_tag = rig.fx * 0.03 / max(tag.side_px, 1.0)  # a ~3 cm tag, as a last resort
    z_near, z_far = max(0.05, z_tag - p.depth_band_m), z_tag + p.depth_band_m
    r_min = 0.5 * p.min_diameter_mm / 1000 * rig.fx / z_far
    r_max = 0.5 * p.max_diameter_mm / 1000 * rig.fx / z_near
    n_scales = int(math.ceil(math.log(r_max / r_min) / math.log(p.scale_step))) + 1
    radii = r_min * p.scale_step ** np.arange(n_scales)
    cands = _candidates(grey, radii, p.min_blob, tmask)

    taken = np.zeros((h, w), dtype=bool)
    fruits: list[tuple[float, ClassicalFruit]] = []
    d_near, d_far = rig.disparity_px(z_near), rig.disparity_px(z_far)
    # a candidate close to one already traced at a similar scale adds nothing: the boundary
    # search spans 0.5 r .. 1.9 r around a centre that is re-estimated by the ellipse
    traced_xyr = np.zeros((0, 3))
    for x, y, r, _resp in cands:
        xi, yi = int(round(x)), int(round(y))
        if taken[yi, xi]:
            continue
        if len(traced_xyr):
            near = (
                np.hypot(traced_xyr[:, 0] - x, traced_xyr[:, 1] - y) < p.revisit_fraction * traced_xyr[:, 2]
            )
            similar = np.abs(np.log(traced_xyr[:, 2] / r)) < math.log(p.scale_step) * 1.5
            if np.any(near & similar):
                continue
        traced_xyr = np.vstack([traced_xyr, [x, y, r]])
        half = max(1, int(0.35 * r))
        centre_d = disparity[max(0, yi - half) : yi + half + 1, max(0, xi - half) : xi + half + 1]
        centre_d = centre_d[np.isfinite(centre_d)]
        if centre_d.size and not (d_far <= centre_d.max() <= d_near * 1.05):
            continue  # not at the cluster's depth (NaN-only centres are traced: no depth to judge)
        traced = _trace(features, disparity, x, y, r, p, (h, w))
        if traced is None:
            continue
        boundary, occluded, strength, fruit_d = traced
        if np.isfinite(fruit_d) and not (d_far <= fruit_d <= d_near * 1.05):
            continue  # not at the cluster's depth (background, or in front of the camera's band)
        free = ~occluded
        if free.mean() < p.min_unoccluded:
            continue
        e = _fit_ellipse(boundary[free])
        if e is None:
            continue
        res = _ellipse_radial_residual(e, boundary)
        inside = free & (res < -max(1.5, 0.08 * r))
        if inside.any() and (free & ~inside).sum() >= max(6, p.min_unoccluded * p.n_rays):
            free = free & ~inside
            e = _fit_ellipse(boundary[free]) or e
            res = _ellipse_radial_residual(e, boundary)
        (ecx, ecy), (ea, eb), _ = e
        major, minor = max(ea, eb), min(ea, eb)
        if minor / major < p.min_axis_ratio:
            continue
        z = rig.depth_m(fruit_d) if np.isfinite(fruit_d) else z_tag
        d_mm = minor * z / rig.fx * 1000.0
        if not (p.min_diameter_mm <= d_mm <= p.max_diameter_mm):
            continue
        if math.hypot(ecx - x, ecy - y) > 0.5 * minor:
            continue
        rms = float(np.sqrt(np.mean(res[free] ** 2))) / (0.5 * minor)
        score = float(
            math.sqrt(free.mean())
            * math.exp(-((rms / p.rms_scale) ** 2))
            * (1 - math.exp(-float(np.median(strength[free])) / (2 * p.min_edge_step)))
        )
        if score < p.min_score:
            continue
        mask_img = np.zeros((h, w), dtype=np.uint8)
        cv2.fillPoly(mask_img, [np.round(boundary * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
        mask = mask_img.astype(bool) & ~taken & ~tmask
        if np.isfinite(fruit_d):  # nothing nearer than the fruit's nearest point is the fruit
            with np.errstate(invalid="ignore"):
                mask &= ~(disparity > fruit_d + p.occluder_margin_px)
        if mask.sum() < 0.3 * math.pi * (0.5 * minor) ** 2:
            continue
        taken |= mask
        crop = FruitletDetection.from_full_mask(mask, score=score, in_cluster=False)
        det = FruitletDetection(crop.mask, crop.origin, crop.score, False, fit_points=boundary[free].copy())
        fruits.append(
            (
                score,
                ClassicalFruit(det, np.array([ecx, ecy]), boundary, ~free, e, fruit_d),
            )
        )
    fruits.sort(key=lambda s: -s[0])
    return _classify_clusters([f for _, f in fruits], disparity, rig, tag, p)


def _classify_clusters(
    fruits: list[ClassicalFruit], disparity: np.ndarray, rig: StereoRig, tag: TagDetection, p: ClassicalParams
) -> list[ClassicalFruit]:
    if not fruits:
        return fruits
    tag_disp = disparity[tag_mask(tag, disparity.shape, margin=-0.05) & np.isfinite(disparity)]
    d_tag = (
        float(np.median(tag_disp)) if tag_disp.size else float(np.nanmedian([f.disparity_px for f in fruits]))
    )

    def point(u: float, v: float, d: float) -> np.ndarray:
        z = rig.depth_m(d)
        return np.array([(u - rig.cx) * z / rig.fx, (v - rig.cy) * z / rig.fy, z])

    pts = np.array(
        [point(*f.centre_px, f.disparity_px if np.isfinite(f.disparity_px) else d_tag) for f in fruits]
    )
    tag_pt = point(*tag.center_px, d_tag)
    if len(fruits) > 1:
        groups = fcluster(linkage(pts, method="single"), t=p.cluster_link_m, criterion="distance")
    else:
        groups = np.ones(1, dtype=int)
    nearest = int(np.argmin(np.linalg.norm(pts - tag_pt, axis=1)))
    out = []
    for f, g in zip(fruits, groups, strict=True):
        det = f.detection
        in_cluster = bool(g == groups[nearest])
        out.append(
            ClassicalFruit(
                FruitletDetection(det.mask, det.origin, det.score, in_cluster, det.fit_points),
                f.centre_px,
                f.boundary_px,
                f.occluded,
                f.ellipse,
                f.disparity_px,
            )
        )
    return out
