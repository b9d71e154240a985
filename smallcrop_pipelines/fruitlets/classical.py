"""Classical fruitlet detector + segmenter: blobs at physical scales, star-shaped boundaries, 3-D grouping.

No learning, so it works on any image whose fruitlets are roundish and lit (the project's
simulator, flash captures). Steps, with every scale derived from the rig and the disparity:

0. **Working scale.** The settings in pixels that describe the fruit's image (the features'
   blur, the rays' step windows) hold for fruit imaged at ``min_px_per_mm`` or finer — the
   thesis camera's 5–9 px per mm at 0.2–0.35 m. A rig that images the cluster coarser (a smaller
   sensor, a wider lens, a farther camera) is segmented on its images upsampled by the smallest
   integer that reaches it (:func:`working_upsample`), the settings that describe the camera
   instead (the edge noise ``stray_px``, the matcher's ``occluder_margin_px``,
   ``bump_noise_px``, ``depth_edge_px``) grown with it, and the detections are mapped back.

1. **Scales.** The fruit's depth range is taken from the disparities around the tag (the tag
   hangs beside the cluster); diameters ``min_diameter_mm``..``max_diameter_mm`` at those depths
   give the blob radii ``r`` (px) to search.
2. **Candidates.** The scale-normalised determinant of the Hessian (``σ⁴·det H`` of the
   luminance, ``σ = r/√2``) responds to round blobs, not to stems or leaf edges (ridges have one
   flat direction, so ``det H ≈ 0``); local maxima in space above ``min_blob`` are candidates.
   Scales run on a 2^k pyramid, each level blurred incrementally. Not traced: near-duplicates
   of an earlier candidate at a similar scale, candidates whose centre's largest disparity is
   off the cluster's depth, and candidates without a single disparity at the cluster's depth in
   their whole search square (they could be neither placed nor sized).
3. **Boundary.** All candidates of one scale are traced at once (one ``cv2.remap``). From each
   centre, ``n_rays`` rays sample shading-invariant colour features (chromaticity and log
   brightness, :func:`_shading_invariant`); the boundary on a ray is the sub-pixel middle of
   the largest outward step of the distance to the fruit's own colour (median of its inner
   disc), and not beyond where the disparity along the ray falls behind the fruit's rim
   (``depth_edge_px``: a colour edge farther out is the surface behind the fruit's). A first
   pass on every third ray drops candidates with an edge on fewer than
   ``coarse_unoccluded`` of them (most texture blobs); where the full pass samples at the same
   step, its rays are reused. The fruit's disparity is the largest of its inner disc's that is
   its own surface's (:func:`_fruit_disparity`: a touching fruit or a leaf nearer than the disc's
   median by more than a sphere's span is not the fruit). A boundary point is **occluded** when
   the disparity just outside it is nearer than the fruit (something in front), or the ray
   leaves the image, or it has no edge; occluded points bound the visible mask (which keeps
   nothing nearer than the fruit) but are not used for the size.
4. **Fit and checks.** ``cv2.fitEllipse`` on the unoccluded boundary points, refitted without
   the points off it by more than edge noise and a fruitlet's out-of-roundness
   (``stray_px``/``stray_fraction``: inside, an occluder of the fruit's own depth; outside,
   something of its colour beyond it, a touching fruit or a stem). An ellipse that is not round
   enough gets a second chance (``consensus_trials``; :func:`_consensus_arcs`): the largest
   part of the outline that one circle explains — an occluder of the fruit's colour or depth
   that the disparity cannot flag cuts the outline with its own edge — refitted, when what runs
   on beyond that circle is short (``max_beyond_arc``) and the candidate is shaded as a sphere
   under the flash (its limb darker than its centre: ``max_limb_ratio``, :func:`_limb_ratio`);
   such detections come after all others. The candidate is kept when
   its diameter is physical, the ellipse is round enough (``min_axis_ratio``), its boundary is
   sharp and consistent (these make the score: at least ``min_score``, or ``min_score_sphere``
   for an outline whose depth bump below is a sphere's, ``sphere_bump_min``..``sphere_bump_max``;
   such weak detections come after all others and cannot pick the cluster), SGBM matched at
   least ``min_valid_disparity`` of its inner mask (a lit fruit's skin is matched; the shadow
   between fruit is not) — or, when it did not, the candidate is lit at least
   ``min_relative_brightness`` as brightly as the capture's matched fruit (a fruit that a stem or
   a neighbour in front hides from the right camera; such candidates are admitted after all
   others) — and its **depth bump** is a sphere's: the disparity of its centre
   over its rim (:func:`_depth_bump`) is ``min_bump_ratio``..``max_bump_ratio`` of what a
   sphere of its diameter at its depth gives (leaves and texture blobs are flat). A detection
   whose sphere's centre lies inside a better one's sphere, or holds its centre, is dropped
   (:func:`_drop_nested`: a blush patch of a fruit, a blob over two fruit).
5. **Cluster class.** Detections are grouped in 3-D by single linkage (``cluster_link_m``); the
   group holding the detection nearest the tag, among those with a disparity of their own, is
   the tagged cluster (``in_cluster``; a detection without one was only put at the tag's depth,
   so it neither picks the cluster nor is in it). Its members over ``max_cluster_size_ratio``
   times the group's median diameter are dropped (one cluster is one growth stage).

Measured with ``benchmarks/detection.py --compare`` on the development seasons (seeds 101, 202,
303, 404; 6 clusters × days 1 and 8; 48 captures, 179 target fruit) against the committed
version in the same run: target recall 94.4 % (92.7 %), in-cluster precision 89.9 % (89.7 %),
precision 82.5 % (83.7 %), class accuracy 85.2 % (85.0 %), size MAE 0.37 mm (0.36), size-error
std 0.41 mm (0.40), 0.31 s per capture (0.32 s) on a loaded 2-core machine. On seeds 505, 606:
target recall 98.7 % (97.5 %), in-cluster precision 86.4 % (86.2 %); 707, 808: unchanged (94.1 %,
95.1 %).

The visible mask is the polygon through all boundary points; the sizing stage fits its
ellipse on the unoccluded part only (:attr:`ClassicalFruit.fit_points`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import lru_cache, partial

import cv2
import numpy as np
from scipy.cluster.hierarchy import fcluster, linkage

from smallcrop_pipelines.capture.rig import StereoRig
from smallcrop_pipelines.fruitlets.detections import FruitletDetection
from smallcrop_pipelines.fruitlets.tags import TagDetection, tag_depth_m, tag_disparity, tag_mask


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
    #: Candidates with an unoccluded edge on fewer than this share of every third ray are not
    #: traced further (below :attr:`min_unoccluded` by the sampling error of 24 rays, ±0.1 at
    #: 0.35; 0.2 and 0.3 give the same detections on the development seasons, 0.3 is faster).
    coarse_unoccluded: float = 0.3
    #: Minimum minor/major axis ratio of a fruit's ellipse: a fruitlet's silhouette has at least
    #: 0.8 (:data:`~smallcrop_pipelines.fruitlets.sizing.MIN_AXIS_RATIO`), less the scatter of an
    #: ellipse fitted to a partial (35–60 %) outline.
    min_axis_ratio: float = 0.7
    #: Minimum share of a fruit's inner mask (``ρ < 0.7``) with a valid disparity (when it has
    #: any): SGBM matches the lit, textured skin of a fruit (development seasons: 90 % of the
    #: target fruit have ≥ 0.8 of their mask matched), not the shadows between fruit or a
    #: texture-less backdrop. (0.5 and 0.7 lost target fruit partly hidden by leaves.)
    min_valid_disparity: float = 0.3
    #: ... unless the candidate is lit at least this share as brightly (the median over its mask
    #: of R + G + B + 30 DN, the features' brightness) as the median of the capture's fruit admitted
    #: with a valid disparity. SGBM also leaves unmatched a fruit's skin that a stem or a neighbour
    #: in front hides from the right camera; such a fruit is lit like the others, while the shadows
    #: between fruit and the unlit backdrop are much darker under the flash (development seasons
    #: 1101–1303, candidates dropped for too little valid disparity away from the image's left
    #: border, L* over the inner disc against the matched fruit's: 0.001–0.49 for all but 5 of the
    #: 54 that were no fruit, 0.64–1.47 for all but one of the 13 on a fruit). Target recall
    #: 96.6 → 97.4 % on 1101–1303, 95.0 → 95.2 % on 4404/5505, 92.8 → 93.5 % on 7101/7202,
    #: precision within 0.4 points (BENCHMARKS.md, *Classical detector alone*); 0.4–0.6 give the
    #: same detections, 0.3 more false ones. ``inf`` restores the plain rule.
    min_relative_brightness: float = 0.5
    #: Boundary points farther than this (px), or :attr:`stray_fraction` of the radius, from the
    #: first ellipse are refitted without (edge noise ~1 px; a fruitlet is round to a few %).
    stray_px: float = 1.5
    stray_fraction: float = 0.08
    #: A fruit whose ellipse is not round enough is given a second chance on the largest part of
    #: its free outline that one circle explains (within the stray tolerance), of this many
    #: circles through three of its points (0: no second chance). The arc has at least
    #: ``min_unoccluded`` of the rays, so at least a third of the free points: 64 triples miss
    #: one all on it with a chance of at most 1 in 20 (an arc of half of them: 1 in 5000).
    consensus_trials: int = 64
    #: ... whose free outline beyond that circle (rays whose edge lies outside it) is at most this
    #: share of the rays: an occluder of the fruit's colour at its depth cuts the outline inside
    #: the fruit, a touching stem's base or neighbour's edge runs on over a few rays; a long stretch
    #: beyond means the circle is a rounded part of something larger (a leaf's tip, the gap
    #: between fruit). (Development seasons 5505, 7202: of the rescued target fruit three in four
    #: have 0–4 such rays of 72, median 2; the rescued non-fruit median 15.)
    max_beyond_arc: float = 1 / 12
    #: ... and such a fruit must be shaded as a sphere lit from the camera: the median brightness
    #: of its limb ring (``0.75 < ρ < 0.92``) at most this share of its centre disc's
    #: (``ρ < 0.4``; :func:`_limb_ratio`). A Lambertian sphere under the flash gives 0.56 (the
    #: mean of ``√(1 − ρ²)`` over each part), 0.77 after an sRGB tone curve; ambient light ``A``
    #: times the flash's raises it to ``(A + 0.54) / (A + 0.96)``; a surface lit flat (a leaf, the
    #: backdrop) gives 1. At 0.85 a linear camera's fruit may have ambient light up to 1.8× the
    #: flash's, an sRGB camera's up to 0.4× (the simulator's: 0.03–0.2×). (Development seasons
    #: 5505, 7202, every detection: fruit median 0.60, 95 % below 0.84; false ones median 1.0.)
    max_limb_ratio: float = 0.85
    #: A boundary point is occluded when the disparity just outside it exceeds the fruit's
    #: maximum disparity by more than this (px).
    occluder_margin_px: float = 1.5
    #: A ray's boundary lies at most this far (px) beyond the first point where the disparity
    #: along it falls behind the fruit's rim (:func:`_trace`): the surface behind the fruit starts
    #: there, and a colour edge farther out (a leaf's edge, the far side of a touching fruit
    #: behind it) is not the fruit's. Stereo matching spreads a near object's disparity outward
    #: over its background, rarely the background's inward by more than one matched pixel — 2 px
    #: at the default half-resolution SGBM. ``inf`` ignores the disparity. (Development seasons
    #: 1101–1303 / 101–808 against ``inf``: target recall 96.6 / 95.4 % both, precision 75.8 →
    #: 77.1 / 81.4 → 83.5 %, size-error std 0.282 → 0.274 / 0.301 → 0.295 mm, target fruit sized
    #: 207 → 232 / 191 → 200; 1 px: 227 / 199 sized, 3 px: 234 sized on 1101–1303.)
    depth_edge_px: float = 2.0
    #: Boundary roughness (RMS distance of the unoccluded boundary to its ellipse, relative to the
    #: ellipse's radius) at which the score falls by 1/e: fruit outlines are smooth ellipses.
    rms_scale: float = 0.07
    #: Detections with a lower score are dropped (but see :attr:`min_score_sphere`).
    min_score: float = 0.35
    #: Detections scoring ``min_score_sphere``..:attr:`min_score` (a fully visible fruit on a leaf
    #: of nearly its colour: an edge step of ~4 units on half its rays scores ~0.33) are kept when
    #: their depth bump is a sphere's, :attr:`sphere_bump_min`..:attr:`sphere_bump_max` of the
    #: expected one (the middle half of the detected fruit's ratios, 0.88–1.25, on seeds 101–606;
    #: leaves and texture blobs rarely land there). They are placed after every other detection
    #: and cannot pick the tagged cluster. (Seeds 101–606: 0.2 adds false positives, 0.3 loses
    #: a fruit; 0.75..1.33 gives the same fruit and one false positive more.)
    min_score_sphere: float = 0.25
    sphere_bump_min: float = 0.8
    sphere_bump_max: float = 1.25
    #: A fruit's centre must stand out of its rim in disparity by at least this share of what a
    #: sphere of its size at its depth gives (:func:`_depth_bump`), less :attr:`bump_noise_px`:
    #: leaves and texture blobs are flat. (Measured on development seasons: fruit 0.5–1.5 of the
    #: sphere's bump, median 1.0.)
    min_bump_ratio: float = 0.3
    #: ... and by at most this share plus ``8 bump_noise_px`` (more: something in front of it).
    max_bump_ratio: float = 4.0
    #: Noise of the difference of two disparity medians (px; SGBM at half resolution).
    bump_noise_px: float = 0.25
    #: In-cluster detections more than this times the median diameter of their cluster's
    #: detections (with at least 3 of them) are dropped: the fruitlets of one cluster are of one
    #: growth stage (their diameters differ by well under 2×).
    max_cluster_size_ratio: float = 2.0
    #: Fruit centres closer than this (metres) belong to one cluster (single linkage).
    cluster_link_m: float = 0.025
    #: The coarsest imaging (px per mm at the tag's depth) segmented at its own scale; coarser
    #: captures are segmented upsampled by the smallest integer that reaches it
    #: (:func:`working_upsample`; 0: never upsample; module docstring, step 0). The px settings
    #: were set and measured on the thesis camera (fx 1750 px) at 0.2–0.35 m, 5–8.75 px/mm; 4.5
    #: leaves its captures up to 0.39 m as they are.
    #: Development season 1101 (10 clusters × 4 days) rendered at 1440×1080 / 960×720 / 720×540
    #: (6.6 / 4.4 / 3.3 px/mm at 0.265 m): precision 71 / 58 / 41 % at their own scale, the latter
    #: two upsampled ×2: 66 / 69 %; over seeds 1101, 2202, 3303 at 720×540 precision 44 → 70 %,
    #: size MAE 0.47 → 0.34 mm, target recall 89 → 87 % (with SGBM at full resolution there, its
    #: default now: precision 69 %, MAE 0.33 mm, recall 91 %; BENCHMARKS.md, *Other rigs*).
    min_px_per_mm: float = 4.5


@dataclass(frozen=True, eq=False)
class ClassicalFruit:
    """Internal result of :func:`segment_fruitlets` for one fruit (the detection and its fit)."""

    detection: FruitletDetection
    centre_px: np.ndarray  # (2,) x, y
    boundary_px: np.ndarray  # (n_rays, 2) x, y
    occluded: np.ndarray  # (n_rays,) bool
    ellipse: tuple  # cv2.fitEllipse result on the unoccluded points
    disparity_px: float
    #: Disparity of the fruit's centre over its rim (px) as measured, and as a sphere of the
    #: fruit's size at its depth would give it (:func:`_depth_bump`); NaN when not measurable.
    bump_px: float = float("nan")
    bump_expected_px: float = float("nan")

    @property
    def fit_points(self) -> np.ndarray:
        return self.boundary_px[~self.occluded]


#: Feature units per e-fold of brightness (see :func:`_shading_invariant`).
BRIGHTNESS_WEIGHT = 4.0


def _shading_invariant(image: np.ndarray, disparity: np.ndarray) -> np.ndarray:
    """(H, W, 4) float32: three features whose step at an outline does not depend on shading, and
    the disparity (channel 3: the boundary search samples both at the same points, and one
    ``cv2.remap`` of four channels costs ~0.6 of a three- and a one-channel one; bilinear
    interpolation treats every channel alone, so the samples are the same).

    A matte fruit lit by a flash beside the lens darkens steadily towards its limb, so a
    brightness edge lies well inside the silhouette. Its chromaticity (r, g of normalised RGB)
    stays the fruit's own up to the limb; brightness enters only through its logarithm, which
    still separates a fruit from a black background. Units: 100 per unit of chromaticity,
    :data:`BRIGHTNESS_WEIGHT` per e-fold of brightness (1 unit ≈ a few noise std on a mid-grey
    pixel).
    """
    rgb = cv2.GaussianBlur(image.astype(np.float32), (0, 0), 1.0)
    # r, g and r + g + b + 30 DN in one pass (+ 30 DN: chromaticity of near-black pixels is noise)
    # (a three-row matrix: OpenCV computes a four-row one differently, to the last bit)
    m = np.array([[1, 0, 0, 0], [0, 1, 0, 0], [1, 1, 1, 30]], np.float32)
    rgt = cv2.transform(rgb, m)
    total = rgt[..., 2]
    inv = np.float32(100.0) / total
    out = np.empty((*total.shape, 4), np.float32)
    np.multiply(rgt[..., 0], inv, out=out[..., 0])
    np.multiply(rgt[..., 1], inv, out=out[..., 1])
    out[..., 2] = cv2.log(total * np.float32(1.0 / 30.0)).reshape(total.shape) * np.float32(BRIGHTNESS_WEIGHT)
    out[..., 3] = disparity
    return out


def _luminance(image: np.ndarray) -> np.ndarray:
    """(H, W) float32 CIE L* (0..100), lightly blurred: the image the blob detector runs on."""
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2LAB)[..., 0].astype(np.float32) * np.float32(100.0 / 255.0)
    return cv2.GaussianBlur(grey, (0, 0), 1.0)


#: Smallest DoH scale (px of its pyramid level): 3×3 derivatives of a Gaussian this wide are
#: still within a few % of the continuous ones.
MIN_LEVEL_SIGMA = 3.0


def _doh(g: np.ndarray, sigma: float) -> np.ndarray:
    """Scale-normalised determinant of the Hessian of ``g`` (already blurred by ``sigma``)."""
    gxx = cv2.Sobel(g, cv2.CV_32F, 2, 0, ksize=3)
    gyy = cv2.Sobel(g, cv2.CV_32F, 0, 2, ksize=3)
    gxy = cv2.Sobel(g, cv2.CV_32F, 1, 1, ksize=3) * 0.25  # Sobel 1,1 (ksize 3) is 4× the mixed derivative
    return np.float32(sigma**4) * (gxx * gyy - gxy * gxy)


def _candidates(grey: np.ndarray, radii_px: np.ndarray, min_blob: float, exclude: np.ndarray) -> np.ndarray:
    """(K, 4) rows ``x, y, r, response`` of spatial DoH maxima at every scale, strongest first.

    (Keeping only maxima across scale too lost about 7 % of the fruit found: the scale whose
    DoH peaks is not always one the boundary search can start from; near-duplicates are
    skipped in :func:`segment_fruitlets` instead.) Scales run on a pyramid (factors 2^k, the
    largest that keeps ``sigma >=`` :data:`MIN_LEVEL_SIGMA` px on its level), each level blurred
    incrementally from the previous scale's blur.
    """
    contrast = float(np.percentile(grey[::4, ::4], 99) - np.percentile(grey[::4, ::4], 1)) or 1.0
    h, w = grey.shape
    raw = {1: grey}  # factor -> grey area-downsampled by it
    levels: dict[int, list] = {}  # factor -> [image blurred so far, its sigma (level px)]
    out = []
    for r in radii_px:
        sigma = r / math.sqrt(2.0)
        f = 1
        while 2 * f <= sigma / MIN_LEVEL_SIGMA and min(h, w) // (2 * f) >= 16:
            f *= 2
        while f not in raw:
            top = max(raw)
            src = raw[top]
            raw[2 * top] = cv2.resize(
                src, (src.shape[1] // 2, src.shape[0] // 2), interpolation=cv2.INTER_AREA
            )
        if f not in levels:
            levels[f] = [raw[f], 0.0]
        img, have = levels[f]
        s = sigma / f
        if s > have:
            img = cv2.GaussianBlur(img, (0, 0), math.sqrt(s * s - have * have))
            levels[f] = [img, s]
        resp = _doh(img, s) / np.float32(contrast * contrast)
        win = max(3, int(2 * s) | 1)
        peaks = (resp == cv2.dilate(resp, np.ones((win, win), np.uint8))) & (resp > min_blob)
        ys, xs = np.nonzero(peaks)
        X, Y = _up(xs, f), _up(ys, f)  # the level's pixel centres in the image
        xi, yi = np.round(X).astype(int), np.round(Y).astype(int)
        ok = (xi >= 0) & (xi < w) & (yi >= 0) & (yi < h)
        ok[ok] = ~exclude[yi[ok], xi[ok]]
        out.append(np.column_stack([X[ok], Y[ok], np.full(ok.sum(), float(r)), resp[ys[ok], xs[ok]]]))
    cands = np.concatenate(out) if out else np.zeros((0, 4))
    return cands[np.argsort(-cands[:, 3], kind="stable")]


#: Width of the maps handed to ``cv2.remap`` (it takes at most 32767 rows or columns).
_REMAP_WIDTH = 4096


def _sample(img: np.ndarray, xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``img`` at any-shaped ``xs, ys`` (NaN outside the image, in every channel)."""
    shape = xs.shape
    n = xs.size
    rows = max(1, -(-n // _REMAP_WIDTH))
    width = min(n, _REMAP_WIDTH) if n else 1
    mx = np.zeros(rows * width, np.float32)
    my = np.zeros(rows * width, np.float32)
    mx[:n], my[:n] = xs.ravel(), ys.ravel()
    out = cv2.remap(
        img, mx.reshape(rows, width), my.reshape(rows, width), cv2.INTER_LINEAR, borderValue=(np.nan,) * 4
    )
    channels = () if img.ndim == 2 else (img.shape[2],)
    return out.reshape(rows * width, *channels)[:n].reshape(*shape, *channels)


def _fit_ellipse(points: np.ndarray) -> tuple | None:
    if len(points) < 6:
        return None
    e = cv2.fitEllipse(points.astype(np.float32).reshape(-1, 1, 2))
    (cx, cy), (a, b), _ = e
    if not (math.isfinite(cx + cy + a + b) and min(a, b) > 1.0):
        return None
    return e


#: Outlines per batch of :func:`_consensus_arcs`.
_ARC_BATCH = 64


@lru_cache(maxsize=8)
def _unit_triples(trials: int) -> np.ndarray:
    """(trials, 3) sorted uniform numbers in [0, 1): a fixed draw (the same outline gives the
    same arc), scaled to each outline's number of free points by :func:`_consensus_arcs`."""
    return np.sort(np.random.default_rng(0).random((trials, 3)), axis=1)


def _consensus_arcs(boundary: np.ndarray, free: np.ndarray, r: np.ndarray, tol: np.ndarray, trials: int):
    """Per outline, the ``free`` boundary points within ``tol`` px of the circle that explains
    most of them, of ``trials`` circles through three of its free points (radius 0.5..1.9 ``r``,
    the trace's search range); all outlines at once.

    Args:
        boundary: (N, n, 2) boundary points, x, y.
        free: (N, n) bool, the points that may be fitted.
        r, tol: (N,) candidate radius and inlier tolerance, px.

    Returns:
        (N, n) bool: each outline's arc (no point where no circle was found).
    """
    if not len(free):
        return np.zeros(free.shape, dtype=bool)
    if len(free) > _ARC_BATCH:  # bounded memory: (batch, trials, n) arrays
        parts = [slice(i, i + _ARC_BATCH) for i in range(0, len(free), _ARC_BATCH)]
        return np.concatenate([_consensus_arcs(boundary[q], free[q], r[q], tol[q], trials) for q in parts])
    N, n = free.shape
    m = free.sum(axis=1)
    order = np.argsort(~free, axis=1, kind="stable")  # free points first, in ray order
    k = np.floor(_unit_triples(trials)[None] * m[:, None, None]).astype(np.intp)  # (N, trials, 3)
    distinct = (k[..., 0] < k[..., 1]) & (k[..., 1] < k[..., 2])
    rays = np.take_along_axis(order, k.reshape(N, -1), axis=1).reshape(N, trials, 3)
    pts = np.take_along_axis(boundary, rays.reshape(N, -1)[..., None], axis=1).reshape(N, trials, 3, 2)
    (ax, ay), (bx, by), (cx, cy) = (pts[..., i, :].transpose(2, 0, 1) for i in range(3))
    d = 2 * (ax * (by - cy) + bx * (cy - ay) + cx * (ay - by))
    ok = distinct & (np.abs(d) > 1e-6)
    d = np.where(ok, d, 1.0)
    sa, sb, sc = ax**2 + ay**2, bx**2 + by**2, cx**2 + cy**2
    ux = (sa * (by - cy) + sb * (cy - ay) + sc * (ay - by)) / d
    uy = (sa * (cx - bx) + sb * (ax - cx) + sc * (bx - ax)) / d
    rad = np.hypot(ax - ux, ay - uy)
    ok &= (rad >= 0.5 * r[:, None]) & (rad <= 1.9 * r[:, None])
    # inliers: | |point - centre| - rad | <= tol, i.e. the squared distance within the squared bounds
    lo = (np.maximum(rad - tol[:, None], 0.0) ** 2).astype(np.float32)[..., None]
    hi = ((rad + tol[:, None]) ** 2).astype(np.float32)[..., None]
    pts = boundary.astype(np.float32)
    dx = pts[:, None, :, 0] - ux.astype(np.float32)[..., None]  # (N, trials, n)
    dy = pts[:, None, :, 1] - uy.astype(np.float32)[..., None]
    d2 = dx * dx
    d2 += dy * dy
    inliers = (d2 >= lo) & (d2 <= hi) & free[:, None, :] & ok[..., None]
    best = np.argmax(inliers.sum(axis=2), axis=1)
    return inliers[np.arange(N), best]


def _ellipse_rho(e: tuple, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Normalised radius ``ρ`` (1 on the ellipse ``e``) of the points ``(x, y)``, any shape, and
    their offsets ``(dx, dy)`` from its centre."""
    (cx, cy), (a, b), ang = e
    t = math.radians(ang)
    c, s = math.cos(t), math.sin(t)
    dx, dy = x - cx, y - cy
    u, v = c * dx + s * dy, -s * dx + c * dy
    return np.sqrt((u / (a / 2)) ** 2 + (v / (b / 2)) ** 2), dx, dy


def _onto_ellipse(e: tuple, points: np.ndarray) -> np.ndarray:
    """``points`` (n, 2) moved along the line from the ellipse's centre onto the ellipse."""
    rho, dx, dy = _ellipse_rho(e, points[:, 0], points[:, 1])
    rho = np.maximum(rho, 1e-9)
    return np.stack([e[0][0] + dx / rho, e[0][1] + dy / rho], axis=1)


def _ellipse_radial_residual(e: tuple, points: np.ndarray) -> np.ndarray:
    """Signed distance-like residual (px) of points to an ellipse: >0 outside, <0 inside."""
    rho, _, _ = _ellipse_rho(e, points[:, 0], points[:, 1])
    return (rho - 1.0) * 0.25 * (e[1][0] + e[1][1])


@dataclass
class _Traced:
    """Boundaries of N candidates of one radius (arrays over candidates first)."""

    boundary: np.ndarray  # (N, n, 2) x, y
    occluded: np.ndarray  # (N, n) bool
    step: np.ndarray  # (N, n) feature step at the boundary
    fruit_d: np.ndarray  # (N,) the fruit's largest disparity over the inner disc (NaN: none)
    ok: np.ndarray  # (N,) False where the inner disc had too few samples


def _ray_step(r: float) -> float:
    """Sampling step along a ray of a candidate of radius ``r`` px (finer for small fruit)."""
    return float(np.clip(r / 20.0, 0.5, 1.0))


def _merge_rays(a: _Traced, keep: np.ndarray, rays_a: np.ndarray, b: _Traced, rays_b: np.ndarray, n: int):
    """One :class:`_Traced` over all ``n`` rays from the rows ``keep`` of ``a`` (rays ``rays_a``)
    and ``b`` (rays ``rays_b``, the same candidates). The fruit disparity is the larger of the
    two parts' (:func:`_fruit_disparity` over each part's rays: the same surface, sampled on
    interleaved rays); the occlusion flags of each part were set against its own, at most the
    merged one: a boundary point is then flagged a little more readily, never less."""
    N = len(b.fruit_d)
    boundary = np.empty((N, n, 2))
    occluded = np.empty((N, n), dtype=bool)
    step = np.empty((N, n), dtype=a.step.dtype)
    for src, rows, rays in ((a, keep, rays_a), (b, slice(None), rays_b)):
        boundary[:, rays] = src.boundary[rows]
        occluded[:, rays] = src.occluded[rows]
        step[:, rays] = src.step[rows]
    fruit_d = np.fmax(a.fruit_d[keep], b.fruit_d)
    return _Traced(boundary, occluded, step, fruit_d, a.ok[keep] & b.ok)


def _fruit_disparity(inner_d: np.ndarray, r: float, fx: float, margin_px: float) -> np.ndarray:
    """The fruit's largest disparity (its nearest point) from ``inner_d`` (N, M), the disparities
    sampled over each candidate's inner disc (``ρ ≤ 0.6``, NaN invalid); NaN where none is valid.

    The largest value over the disc would be an occluder's wherever something nearer covers part
    of it — a touching fruit in front, a leaf's edge — and would then make the occluder part of the
    fruit (its mask keeps what is not nearer than ``fruit_d``, and its rays call an edge occluded
    only against something nearer). The disc's median is the surface covering most of it, the
    fruit's for a candidate on a fruit at least half visible there; a sphere's surface over the
    disc spans ``ΔZ = R (1 − √(1 − 0.6²)) = 0.2 R``, i.e. ``Δd = d ΔZ / Z = 0.2 d r / fx`` px, so
    values more than that and ``margin_px`` above the median are something in front of it.
    Development seasons against the disc's largest value (``benchmarks/detection.py --compare``):
    seeds 1101, 1202, 1303 (10 clusters × 4 days, 387 target fruit) target recall 95.6 → 96.6 %,
    in-cluster precision 84.9 → 86.1 %; seeds 101–808 (6 × 2, 326) recall 95.4 % both,
    in-cluster precision 89.9 → 90.7 %; sizes and speed unchanged.
    """
    finite = np.isfinite(inner_d)
    k = finite.sum(axis=1)
    srt = np.sort(np.where(finite, inner_d, -np.inf), axis=1)  # invalid first (faster than nanmedian)
    m = inner_d.shape[1]
    rows = np.arange(len(inner_d))
    lo, hi = np.minimum(m - k + (k - 1) // 2, m - 1), np.minimum(m - k + k // 2, m - 1)
    med = 0.5 * (srt[rows, lo] + srt[rows, hi])
    limit = med * (1.0 + 0.2 * r / fx) + margin_px
    below = np.where(srt <= limit[:, None], srt, -np.inf).max(axis=1)
    return np.where(k > 0, below, np.nan)


def _median_of_finite(values: np.ndarray, finite: np.ndarray) -> np.ndarray:
    """Per row and channel, the median over axis 1 of ``values`` (N, M, C) where ``finite`` (N, M)
    holds (NaN for a row without any): the values of ``np.nanmedian`` of the masked values (the
    middle one, or the float mean of the middle two; only a zero's sign may differ), by one sort
    with the others put last."""
    k = finite.sum(axis=1)  # (N,)
    srt = np.sort(np.where(finite[..., None], values, np.inf), axis=1)
    rows = np.arange(len(values))[:, None]
    channels = np.arange(values.shape[2])[None, :]
    lo = np.maximum(k - 1, 0) // 2
    hi = k // 2
    a = srt[rows, lo[:, None], channels]
    b = srt[rows, hi[:, None], channels]
    mid = np.where((k % 2 == 1)[:, None], a, (a + b) / values.dtype.type(2))
    return np.where((k > 0)[:, None], mid, np.nan).astype(values.dtype)


def _trace(
    features, disparity, xs, ys, r, params, shape, fx, rays=None, ref=None, step=None
) -> tuple[_Traced, np.ndarray]:
    """Boundaries of candidates ``(xs[i], ys[i])`` of radius ``r``, all at once.

    On each ray the feature distance to the fruit's colour (median of its inner disc) is
    sampled every ``step`` px (default :func:`_ray_step`); the boundary is where the step
    ``mean(outside 3 px) - mean(inside 3 px)`` is largest over ``0.5 r .. 1.9 r`` — and not more
    than ``params.depth_edge_px`` beyond where the disparity along the ray first falls behind the
    fruit's rim — refined to the sub-pixel crossing of the half level between the two means
    (unbiased for a blurred step edge). ``features`` is :func:`_shading_invariant`'s (H, W, 4)
    (features and disparity), ``disparity`` the (H, W) disparity alone. ``rays`` picks ray indices
    out of ``n_rays`` (default all); ``ref`` (N, 3) gives the fruit colours (default: measured);
    ``fx`` is the rig's focal length (px: a fruit's disparity span, :func:`_fruit_disparity`, and
    its rim). Returns the boundaries and the fruit colours.
    """
    h, w = shape
    theta = (np.arange(params.n_rays) if rays is None else np.asarray(rays)) * (2 * np.pi / params.n_rays)
    n = len(theta)
    N = len(xs)
    step = _ray_step(r) if step is None else step
    t = np.arange(0.2 * r, 1.9 * r + 4.0, step, dtype=np.float32)
    T = len(t)
    cos, sin = np.cos(theta).astype(np.float32), np.sin(theta).astype(np.float32)
    X = xs.astype(np.float32)[:, None, None] + cos[None, :, None] * t[None, None, :]
    Y = ys.astype(np.float32)[:, None, None] + sin[None, :, None] * t[None, None, :]
    samples = _sample(features, X, Y)  # (N, n, T, 4)
    colours, ray_d = samples[..., :3], samples[..., 3]  # (N, n, T, 3), (N, n, T)
    if ref is None:
        inner = t <= 0.45 * r
        core = colours[:, :, inner].reshape(N, -1, 3)
        finite = np.isfinite(core).all(axis=2)
        ok = finite.sum(axis=1) >= 8
        ref = np.median(core, axis=1) if finite.all() else _median_of_finite(core, finite)
        ref = np.where(np.isfinite(ref), ref, 0.0).astype(np.float32)
    else:
        ok = np.ones(N, dtype=bool)
    # (N, n, T) distance to the fruit colour, a channel at a time (~4× faster than an einsum over
    # the strided channels; the same float32 sums, in channel order: detections identical on the
    # development captures)
    dist = np.zeros(colours.shape[:3], np.float32)
    for c in range(3):
        d = colours[..., c] - ref[:, None, None, c]
        d *= d
        dist += d
    dist = np.sqrt(dist, out=dist)
    dist = np.where(np.isfinite(dist), dist, np.float32(100.0))  # outside the image: far from any colour
    k = int(round(3.0 / step))
    csum = np.empty((N, n, T + 1), np.float32)
    csum[:, :, 0] = 0.0
    np.cumsum(dist, axis=2, out=csum[:, :, 1:])
    idx = np.arange(k, T - k)  # boundary between samples i-1 and i
    inside = (csum[:, :, idx] - csum[:, :, idx - k]) / k
    outside = (csum[:, :, idx + k] - csum[:, :, idx]) / k
    contrast = outside - inside
    allowed = ((t[idx] >= 0.5 * r) & (t[idx] <= 1.9 * r))[None, None, :]
    # disparity along the rays: the fruit's (its nearest point over its inner disc), and where
    # the surface behind it starts
    fruit_d = _fruit_disparity(ray_d[:, :, t <= 0.6 * r].reshape(N, -1), r, fx, params.occluder_margin_px)
    if math.isfinite(params.depth_edge_px):
        # the fruit's rim (its silhouette, at its centre's depth) is r/fx of its nearest point's
        # disparity behind it; two samples in a row behind that (less the margin) are the surface
        # behind the fruit, and the boundary is not farther out than where it starts
        with np.errstate(invalid="ignore"):
            rim = fruit_d * (1.0 - r / fx) - params.occluder_margin_px
            behind = (ray_d < rim[:, None, None]) & (t >= 0.5 * r)[None, None, :]
        behind = behind[..., :-1] & behind[..., 1:]
        t_behind = np.where(behind.any(axis=2), t[np.argmax(behind, axis=2)], np.inf)  # (N, n)
        allowed = allowed & (t[idx][None, None, :] <= t_behind[..., None] + params.depth_edge_px)
    contrast = np.where(allowed, contrast, -np.inf)
    best = np.argmax(contrast, axis=2)  # (N, n)
    take = best[..., None]
    step_de = np.take_along_axis(contrast, take, 2)[..., 0]
    i = idx[best]
    lo_level = np.take_along_axis(inside, take, 2)[..., 0]
    hi_level = np.take_along_axis(outside, take, 2)[..., 0]
    half = lo_level + params.edge_level * (hi_level - lo_level)
    # sub-pixel crossing of the level within i-k .. i+k: the first sample at or above it
    window = np.arange(-k, k)[None, None, :] + i[..., None]  # (N, n, 2k)
    seg = np.take_along_axis(dist, window, 2)
    above = seg >= half[..., None]
    a = np.where(above.any(axis=2), np.argmax(above, axis=2), 0)
    am = np.maximum(a - 1, 0)
    f0 = np.take_along_axis(seg, am[..., None], 2)[..., 0]
    f1 = np.take_along_axis(seg, a[..., None], 2)[..., 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        frac = np.where(f1 > f0, (half - f0) / (f1 - f0), 0.5)
    t_lo = t[np.take_along_axis(window, am[..., None], 2)[..., 0]]
    tb = np.where(a > 0, t_lo + frac * step, t[i] - 0.5 * step)
    bx = xs[:, None] + cos[None, :] * tb
    by = ys[:, None] + sin[None, :] * tb
    boundary = np.stack([bx, by], axis=2).astype(np.float64)
    # disparity just outside each boundary point
    out_t = tb[..., None] + np.array([2.0, 3.5, 5.0], np.float32)[None, None, :]
    od = _sample(
        disparity,
        xs.astype(np.float32)[:, None, None] + cos[None, :, None] * out_t,
        ys.astype(np.float32)[:, None, None] + sin[None, :, None] * out_t,
    )
    near = np.max(np.where(np.isfinite(od), od, -np.inf), axis=2)
    with np.errstate(invalid="ignore"):
        occluded = np.isfinite(fruit_d)[:, None] & (near > fruit_d[:, None] + params.occluder_margin_px)
    occluded |= (bx < 1) | (by < 1) | (bx > w - 2) | (by > h - 2)
    occluded |= step_de < params.min_edge_step  # no edge on this ray
    return _Traced(boundary, occluded, step_de, fruit_d, ok), ref


def _box_counts(integral: np.ndarray, xs: np.ndarray, ys: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Sums of the image behind ``integral`` (``cv2.integral``) over the squares ``±half`` px around
    the rounded points."""
    h, w = integral.shape[0] - 1, integral.shape[1] - 1
    xi, yi = np.round(xs).astype(int), np.round(ys).astype(int)
    x0, x1 = np.clip(xi - half, 0, w), np.clip(xi + half + 1, 0, w)
    y0, y1 = np.clip(yi - half, 0, h), np.clip(yi + half + 1, 0, h)
    return integral[y1, x1] - integral[y0, x1] - integral[y1, x0] + integral[y0, x0]


def _median_of_mask(values: np.ndarray, mask: np.ndarray) -> float:
    return float(np.median(values[mask]))


def _crop_rho(shape: tuple[int, int], origin: tuple[int, int], e: tuple) -> np.ndarray:
    """(h, w) normalised radius ``ρ`` of the ellipse ``e`` at the pixels of an (h, w) crop whose
    top-left pixel is ``origin`` (x, y) in the image."""
    ys, xs = np.mgrid[: shape[0], : shape[1]]
    return _ellipse_rho(e, xs + origin[0], ys + origin[1])[0]


def _limb_ratio(image: np.ndarray, mask: np.ndarray, origin: tuple[int, int], e: tuple) -> float:
    """Median brightness (R + G + B) of a fruit's limb ring (``0.75 < ρ < 0.92`` of its ellipse)
    over its centre disc's (``ρ < 0.4``), over its mask ``mask`` (a crop at ``origin``); NaN when
    either part has fewer than 6 pixels (see :attr:`ClassicalParams.max_limb_ratio`)."""
    h, w = mask.shape
    rho = _crop_rho(mask.shape, origin, e)
    grey = image[origin[1] : origin[1] + h, origin[0] : origin[0] + w].sum(axis=2, dtype=np.float32)
    ring, core = grey[mask & (rho > 0.75) & (rho < 0.92)], grey[mask & (rho < 0.4)]
    if ring.size < 6 or core.size < 6:
        return float("nan")
    return float(np.median(ring) / max(float(np.median(core)), 1.0))


def _depth_bump(
    disparity: np.ndarray, mask: np.ndarray, origin: tuple[int, int], e: tuple, fruit_d: float, rig: StereoRig
) -> tuple[float, float, float]:
    """``(measured, expected)`` disparity of a fruit's centre over its rim, px, and the share of
    its mask inside ``ρ < 0.7`` with a valid disparity.

    A fruit is a sphere: its centre (``ρ < 0.35`` of the ellipse) is nearer than its rim
    (``0.6 < ρ < 0.9``) by ``ΔZ = R (√(1-ρ_c²) - √(1-ρ_r²))`` (``R`` the fruit's radius), i.e. by
    ``Δd ≈ d ΔZ / Z`` px of disparity. A leaf or a texture blob on a flat surface has none (the
    medians of the centre disc and of the symmetric rim ring of a tilted plane agree). Only the
    fruit's own mask pixels count. NaN, NaN when either part has too few valid disparities.
    """
    _, (a, b), _ = e
    h, w = mask.shape
    rho = _crop_rho(mask.shape, origin, e)
    d = disparity[origin[1] : origin[1] + h, origin[0] : origin[0] + w]
    ok = mask & np.isfinite(d)
    centre, rim = d[ok & (rho < 0.35)], d[ok & (rho > 0.6) & (rho < 0.9)]
    inner = mask & (rho < 0.7)
    valid = float(ok[inner].mean()) if inner.any() else 0.0
    if centre.size < 5 or rim.size < 10 or not math.isfinite(fruit_d):
        return float("nan"), float("nan"), valid
    z = rig.depth_m(fruit_d)
    radius_m = 0.5 * min(a, b) * z / rig.fx
    # mean √(1-ρ²) over the centre disc (ρ < 0.35) and the rim ring (0.6 < ρ < 0.9), area-weighted
    dz = radius_m * (0.9687 - 0.6358)
    return float(np.median(centre) - np.median(rim)), float(fruit_d * dz / (z + dz)), valid


def _select(
    cands: np.ndarray,
    disparity: np.ndarray,
    d_far: float,
    d_near: float,
    p: ClassicalParams,
    explain: list | None = None,
):
    """Indices of the candidates worth tracing, in candidate order (``explain``: see
    :func:`segment_fruitlets`).

    A candidate close to an earlier one at a similar scale adds nothing (the boundary search
    spans 0.5 r .. 1.9 r around a centre the ellipse re-estimates). One whose centre square
    (±0.35 r) has valid disparities whose largest is not at the cluster's depth is not a
    cluster fruit; one without a single disparity at the cluster's depth in its whole search
    square (±1.9 r) cannot be placed or sized (every fruit of the development seasons has one
    within ±1 r; NaN-only centres are still traced).
    """
    cell = 16.0
    grid: dict[tuple[int, int], list[int]] = {}
    keep: list[int] = []
    log_step = math.log(p.scale_step) * 1.5
    xs, ys, rs = cands[:, 0], cands[:, 1], cands[:, 2]
    for j, (x, y, r) in enumerate(zip(xs.tolist(), ys.tolist(), rs.tolist(), strict=True)):
        reach = p.revisit_fraction * r * p.scale_step**1.5  # the largest similar scale's radius
        dup = False
        for gx in range(int((x - reach) // cell), int((x + reach) // cell) + 1):
            for gy in range(int((y - reach) // cell), int((y + reach) // cell) + 1):
                for k in grid.get((gx, gy), ()):
                    if (
                        math.hypot(xs[k] - x, ys[k] - y) < p.revisit_fraction * rs[k]
                        and abs(math.log(rs[k] / r)) < log_step
                    ):
                        dup = True
                        break
                if dup:
                    break
            if dup:
                break
        if not dup:
            grid.setdefault((int(x // cell), int(y // cell)), []).append(j)
            keep.append(j)
        elif explain is not None:
            _why(explain, "duplicate", x, y, r)
    keep = np.array(keep, dtype=int)
    if not len(keep):
        return keep
    valid = np.isfinite(disparity)
    with np.errstate(invalid="ignore"):
        above = valid & (disparity > d_near * 1.05)
        band = valid & (disparity >= d_far) & ~above
    kx, ky, kr = xs[keep], ys[keep], rs[keep]
    centre = np.maximum(1, (0.35 * kr).astype(int))
    n_valid = _box_counts(cv2.integral(valid.astype(np.uint8)), kx, ky, centre)
    n_above = _box_counts(cv2.integral(above.astype(np.uint8)), kx, ky, centre)
    band_i = cv2.integral(band.astype(np.uint8))
    n_band = _box_counts(band_i, kx, ky, centre)
    # the centre's largest disparity lies in the band <=> some in the band, none above it
    centre_ok = (n_valid == 0) | ((n_band > 0) & (n_above == 0))
    wide_ok = _box_counts(band_i, kx, ky, np.ceil(1.9 * kr).astype(int)) > 0
    if explain is not None:
        for x, y, r, c_ok, w_ok in zip(kx, ky, kr, centre_ok, wide_ok, strict=True):
            if not c_ok:
                _why(explain, "centre off the cluster's depth", x, y, r)
            elif not w_ok:
                _why(explain, "no disparity at the cluster's depth", x, y, r)
    return keep[centre_ok & wide_ok]


#: The stages of :func:`segment_fruitlets` at which a blob candidate can be dropped, in pipeline
#: order (an ``explain`` record names one of them; "kept" for a detection in the result).
EXPLAIN_STAGES = (
    "duplicate",
    "centre off the cluster's depth",
    "no disparity at the cluster's depth",
    "inner disc outside the image",
    "too few edges (coarse pass)",
    "fruit off the cluster's depth",
    "too few unoccluded edges",
    "no ellipse",
    "not round (axis ratio)",
    "diameter out of range",
    "ellipse off the candidate",
    "low score",
    "centre already taken",
    "mask too small",
    "too little valid disparity",
    "depth bump not a sphere's",
    "weak outline without a sphere's bump",
    "arc without a sphere's shading",
    "nested in a better fruit",
    "too large for its cluster",
    "kept",
)


def _no_why(stage: str, **values: float) -> None:
    """The ``explain`` recorder when nobody asked (:func:`segment_fruitlets`)."""


def _why(explain: list, stage: str, x: float, y: float, r: float, **values: float) -> None:
    """Append one ``explain`` record (see :func:`segment_fruitlets`)."""
    explain.append({"stage": stage, "x": float(x), "y": float(y), "r": float(r), **values})


#: Upsampling stops here (16× the pixels); coarser captures are segmented at 4×.
MAX_UPSAMPLE = 4
#: ... and where the upsampled image would pass this many pixels (four 1440×1080 images: the
#: segmenter's memory stays under ~1 GB).
MAX_UPSAMPLED_PIXELS = 4 * 1440 * 1080


def working_upsample(
    rig: StereoRig, depth_m: float, min_px_per_mm: float = ClassicalParams.min_px_per_mm
) -> int:
    """The integer factor (1 .. :data:`MAX_UPSAMPLE`) that images a fruit at ``depth_m`` with at
    least ``min_px_per_mm`` px per mm on ``rig`` (1: the capture is fine enough as it is), within
    :data:`MAX_UPSAMPLED_PIXELS`."""
    px_per_mm = rig.fx / (max(depth_m, 1e-3) * 1000.0)
    k = max(1, math.ceil(min_px_per_mm / px_per_mm - 1e-6))
    room = max(1, math.isqrt(MAX_UPSAMPLED_PIXELS // max(rig.width * rig.height, 1)))
    return int(min(k, MAX_UPSAMPLE, room))


def _up(x, k: int):
    """Pixel coordinates (centres at integers) of an image upsampled ``k`` times (``cv2.resize``)."""
    return (np.asarray(x, dtype=np.float64) + 0.5) * k - 0.5


def _down(x, k: int):
    return (np.asarray(x, dtype=np.float64) + 0.5) / k - 0.5


def _upsampled(image, disparity, rig: StereoRig, tag: TagDetection, k: int):
    h, w = disparity.shape
    size = (w * k, h * k)
    image = cv2.resize(image, size, interpolation=cv2.INTER_LINEAR)
    disparity = cv2.resize(disparity, size, interpolation=cv2.INTER_NEAREST) * np.float32(k)
    rig = replace(
        rig,
        width=w * k,
        height=h * k,
        fx=rig.fx * k,
        fy=rig.fy * k,
        cx=float(_up(rig.cx, k)),
        cy=float(_up(rig.cy, k)),
        cx_right=float(_up(rig.cx_right, k)),
    )
    tag = replace(tag, corners_px=_up(tag.corners_px, k), center_px=_up(tag.center_px, k))
    return image, disparity, rig, tag


def _downsampled(f: ClassicalFruit, k: int) -> ClassicalFruit | None:
    """``f`` (found on an image upsampled ``k`` times) in the original image's pixels: its mask
    is the original pixels more than half covered (so masks that did not overlap still do not)."""
    det = f.detection
    x0, y0 = det.origin
    ox, oy = x0 // k, y0 // k
    h, w = det.mask.shape
    px, py = x0 - ox * k, y0 - oy * k
    H, W = -(-(h + py) // k) * k, -(-(w + px) // k) * k
    padded = np.zeros((H, W), dtype=np.float32)
    padded[py : py + h, px : px + w] = det.mask
    cover = padded.reshape(H // k, k, W // k, k).mean(axis=(1, 3))
    mask = cover > 0.5
    if not mask.any():
        return None
    ys, xs = np.nonzero(mask)
    crop = np.ascontiguousarray(mask[ys.min() : ys.max() + 1, xs.min() : xs.max() + 1])
    fit = None if det.fit_points is None else _down(det.fit_points, k)
    small = FruitletDetection(
        crop, (int(ox + xs.min()), int(oy + ys.min())), det.score, det.in_cluster, fit, det.outline_seen
    )
    (ecx, ecy), (ea, eb), angle = f.ellipse
    return ClassicalFruit(
        small,
        _down(f.centre_px, k),
        _down(f.boundary_px, k),
        f.occluded,
        ((float(_down(ecx, k)), float(_down(ecy, k))), (ea / k, eb / k), angle),
        f.disparity_px / k,
        f.bump_px / k,
        f.bump_expected_px / k,
    )


def segment_fruitlets(
    image: np.ndarray,
    disparity: np.ndarray,
    rig: StereoRig,
    tag: TagDetection,
    params: ClassicalParams | None = None,
    explain: list | None = None,
) -> list[ClassicalFruit]:
    """Detect and segment the fruitlets of one capture (see the module docstring).

    Args:
        image: (H, W, 3) uint8 RGB rectified left image.
        disparity: (H, W) float32 px, NaN invalid.
        rig: the rectified rig.
        tag: the capture's cluster tag.
        params: settings (default :class:`ClassicalParams`).
        explain: when a list, one record per blob candidate is appended to it, ``{"stage", "x",
            "y", "r", ...}``: the :data:`EXPLAIN_STAGES` entry at which it was dropped (or "kept"),
            its centre and radius (px) and the values checked at that stage. For answering "why
            was this fruit not found?" (``benchmarks/detection.py --explain``); the detections
            are the same with or without it. On a capture segmented upsampled (step 0 of the
            module docstring) the centre and radius are the original image's, the other values in
            px the upsampled one's.

    Returns:
        Fruits best score first; their masks do not overlap.
    """
    disparity = np.ascontiguousarray(disparity, dtype=np.float32)
    p = params or ClassicalParams()
    z_tag = tag_depth_m(tag, disparity, rig)
    k = working_upsample(rig, z_tag, p.min_px_per_mm)
    if k == 1:
        return _segment(image, disparity, rig, tag, z_tag, p, explain)
    record = None if explain is None else []
    # the disparity's noise and spread are the matcher's, at the capture's own scale: its margins
    # in px grow with the image
    p_up = replace(
        p,
        occluder_margin_px=p.occluder_margin_px * k,
        bump_noise_px=p.bump_noise_px * k,
        depth_edge_px=p.depth_edge_px * k,
        stray_px=p.stray_px * k,
    )
    image, disparity, rig, tag = _upsampled(image, disparity, rig, tag, k)
    # the tag's depth again, on the upsampled disparity (its median over the tag's pixels there)
    found = _segment(image, disparity, rig, tag, tag_depth_m(tag, disparity, rig), p_up, record)
    if explain is not None:
        for e in record:
            explain.append({**e, "x": float(_down(e["x"], k)), "y": float(_down(e["y"], k)), "r": e["r"] / k})
    return [g for g in (_downsampled(f, k) for f in found) if g is not None]


def _segment(
    image, disparity, rig: StereoRig, tag: TagDetection, z_tag: float, p: ClassicalParams, explain
) -> list:
    """:func:`segment_fruitlets` at the capture's own scale (``disparity``: contiguous float32;
    ``z_tag``: the tag's depth, m, as :func:`~smallcrop_pipelines.fruitlets.tags.tag_depth_m`)."""
    h, w = disparity.shape
    grey = _luminance(image)
    features = _shading_invariant(image, disparity)
    tmask = tag_mask(tag, (h, w), margin=0.3)
    z_near, z_far = max(0.05, z_tag - p.depth_band_m), z_tag + p.depth_band_m
    r_min = 0.5 * p.min_diameter_mm / 1000 * rig.fx / z_far
    r_max = 0.5 * p.max_diameter_mm / 1000 * rig.fx / z_near
    n_scales = int(math.ceil(math.log(r_max / r_min) / math.log(p.scale_step))) + 1
    radii = r_min * p.scale_step ** np.arange(n_scales)
    cands = _candidates(grey, radii, p.min_blob, tmask)
    d_near, d_far = rig.disparity_px(z_near), rig.disparity_px(z_far)
    sel = _select(cands, disparity, d_far, d_near, p, explain)

    # trace all selected candidates, one batch per scale
    # (a coarse pass on every third ray first: most blobs of leaf or backdrop texture have an
    # edge on too few rays to be a fruit, and are dropped before the full trace)
    traced: dict[int, tuple[_Traced, int]] = {}
    coarse_rays = np.arange(0, p.n_rays, 3)
    for r in np.unique(cands[sel, 2]) if len(sel) else []:
        js = sel[cands[sel, 2] == r]
        xs, ys = cands[js, 0], cands[js, 1]
        tr, ref = _trace(features, disparity, xs, ys, float(r), p, (h, w), rig.fx, rays=coarse_rays, step=1.0)
        go = tr.ok & ((~tr.occluded).mean(axis=1) >= p.coarse_unoccluded)
        if explain is not None:
            for x, y, ok, g in zip(xs, ys, tr.ok, go, strict=True):
                if not g:
                    stage = "too few edges (coarse pass)" if ok else "inner disc outside the image"
                    _why(explain, stage, x, y, r)
        if not go.any():
            continue
        js, xs, ys = js[go], xs[go], ys[go]
        if _ray_step(float(r)) == 1.0:  # the coarse rays were traced as the full pass would: reuse them
            rest = np.setdiff1d(np.arange(p.n_rays), coarse_rays)
            more, _ = _trace(features, disparity, xs, ys, float(r), p, (h, w), rig.fx, rays=rest, ref=ref[go])
            tr = _merge_rays(tr, go, coarse_rays, more, rest, p.n_rays)
        else:
            tr, _ = _trace(features, disparity, xs, ys, float(r), p, (h, w), rig.fx, ref=ref[go])
        for row, j in enumerate(js.tolist()):
            traced[j] = (tr, row)

    taken = np.zeros((h, w), dtype=bool)
    fruits: list[tuple[float, ClassicalFruit]] = []
    scored = []
    pending = []  # not round: (j, boundary, free, strength, fruit_d, axis ratio)

    def finish(j, boundary, free, strength, fruit_d, e, res, rescued: bool) -> None:
        """Size, position and score checks of one candidate's ellipse ``e``; into ``scored``."""
        x, y, r, _ = cands[j]
        why = _no_why if explain is None else partial(_why, explain, x=x, y=y, r=r)
        (ecx, ecy), (ea, eb), _ = e
        major, minor = max(ea, eb), min(ea, eb)
        if minor / major < p.min_axis_ratio:
            why("not round (axis ratio)", axis_ratio=minor / major)
            return
        z = rig.depth_m(fruit_d) if np.isfinite(fruit_d) else z_tag
        d_mm = minor * z / rig.fx * 1000.0
        if not (p.min_diameter_mm <= d_mm <= p.max_diameter_mm):
            why("diameter out of range", diameter_mm=d_mm)
            return
        if math.hypot(ecx - x, ecy - y) > 0.5 * minor:
            why("ellipse off the candidate", shift_px=math.hypot(ecx - x, ecy - y))
            return
        rms = float(np.sqrt(np.mean(res[free] ** 2))) / (0.5 * minor)
        score = float(
            math.sqrt(free.mean())
            * math.exp(-((rms / p.rms_scale) ** 2))
            * (1 - math.exp(-float(np.median(strength[free])) / (2 * p.min_edge_step)))
        )
        if score < min(p.min_score, p.min_score_sphere):
            why("low score", score=score, rms=rms, unoccluded=float(free.mean()))
            return
        scored.append((score, j, boundary, free, e, minor, fruit_d, rescued))

    for j in sel.tolist():
        x, y, r, _ = cands[j]
        if j not in traced:
            continue
        tr, row = traced[j]
        boundary, occluded, strength, fruit_d = (
            tr.boundary[row],
            tr.occluded[row],
            tr.step[row],
            tr.fruit_d[row],
        )
        fruit_d = float(fruit_d)
        why = _no_why if explain is None else partial(_why, explain, x=x, y=y, r=r)
        if np.isfinite(fruit_d) and not (d_far <= fruit_d <= d_near * 1.05):
            why("fruit off the cluster's depth", disparity_px=fruit_d)
            continue  # not at the cluster's depth (background, or in front of the camera's band)
        free = ~occluded
        if free.mean() < p.min_unoccluded:
            why("too few unoccluded edges", unoccluded=float(free.mean()))
            continue
        e = _fit_ellipse(boundary[free])
        if e is None:
            why("no ellipse")
            continue
        res = _ellipse_radial_residual(e, boundary)
        # off the ellipse by more than edge noise and a fruitlet's out-of-roundness: an occluder
        # of the fruit's own depth (inside), or something of its colour beyond it (a touching
        # fruit, a stem: outside)
        stray = free & (np.abs(res) > max(p.stray_px, p.stray_fraction * r))
        if stray.any() and (free & ~stray).sum() >= max(6, p.min_unoccluded * p.n_rays):
            free = free & ~stray
            e = _fit_ellipse(boundary[free]) or e
            res = _ellipse_radial_residual(e, boundary)
        ratio = min(e[1]) / max(e[1])
        if ratio < p.min_axis_ratio and p.consensus_trials > 0:
            pending.append((j, boundary, free, strength, fruit_d, ratio))
            continue  # not round: a second chance below, on the round part of its outline
        finish(j, boundary, free, strength, fruit_d, e, res, False)

    # the outline mixes the fruit's edge with something of its colour at its depth (an occluder's
    # edge, a neighbour's far side): keep the largest part that one circle explains, all at once
    rs = cands[[q[0] for q in pending], 2]
    tols = np.maximum(p.stray_px, p.stray_fraction * rs)
    boundaries = np.array([q[1] for q in pending], dtype=np.float64).reshape(-1, p.n_rays, 2)
    frees = np.array([q[2] for q in pending], dtype=bool).reshape(-1, p.n_rays)
    arcs = _consensus_arcs(boundaries, frees, rs, tols, p.consensus_trials)
    least = max(6, p.min_unoccluded * p.n_rays)
    for (j, boundary, free, strength, fruit_d, ratio), arc, tol in zip(pending, arcs, tols, strict=True):
        e = _fit_ellipse(boundary[arc]) if arc.sum() >= least else None
        if e is not None:  # the ellipse takes back the free points it explains
            arc = free & (np.abs(_ellipse_radial_residual(e, boundary)) <= tol)
            e = _fit_ellipse(boundary[arc]) if arc.sum() >= least else None
        if e is not None:
            res = _ellipse_radial_residual(e, boundary)
            beyond = (free & ~arc & (res > 0)).sum()  # long: the circle is part of something larger
            e = None if beyond > p.max_beyond_arc * p.n_rays else e
        if e is None:
            if explain is not None:
                _why(explain, "not round (axis ratio)", *cands[j, :3], axis_ratio=ratio)
            continue
        # the mask ends at the ellipse where the outline ran on beyond it
        boundary = np.where((res > tol)[:, None], _onto_ellipse(e, boundary), boundary)
        finish(j, boundary, arc, strength, fruit_d, e, res, True)

    # masks, strongest blob first (ordering by score instead takes the tighter outline inside a
    # fruit's darkened limb more often: sizes 0.1 mm smaller on average, same recall); the weak
    # ones (below min_score, kept on a sphere's bump only) and those found on the round part of an
    # outline that was not round after all others, so they take nothing (candidates are in blob order)
    scored.sort(key=lambda s: (s[0] < p.min_score or s[7], s[1]))
    # the brightness (feature channel 2, log units) of the fruit admitted with a disparity, for the
    # candidates held back on too little valid disparity: admitted after all others when lit like them
    lit: list[float] = []
    dim: list[tuple] = []

    def admit(entry: tuple, lit_ref: float | None) -> None:
        """Mask, depth checks and admission of one scored candidate (``lit_ref``: the second pass)."""
        score, j, boundary, free, e, minor, fruit_d, rescued = entry
        x, y, r = cands[j, 0], cands[j, 1], cands[j, 2]
        why = _no_why if explain is None else partial(_why, explain, x=x, y=y, r=r, score=score)
        if taken[int(round(y)), int(round(x))]:
            why("centre already taken")
            return
        (ecx, ecy), _, _ = e
        # the mask, drawn in a box around the fruit only
        bx0, by0 = np.floor(boundary.min(axis=0)).astype(int) - 1
        bx1, by1 = np.ceil(boundary.max(axis=0)).astype(int) + 2
        bx0, by0, bx1, by1 = max(bx0, 0), max(by0, 0), min(bx1, w), min(by1, h)
        if bx1 <= bx0 or by1 <= by0:
            return
        local = np.zeros((by1 - by0, bx1 - bx0), dtype=np.uint8)
        poly = np.round((boundary - [bx0, by0]) * 16).astype(np.int32)
        cv2.fillPoly(local, [poly], 1, lineType=cv2.LINE_8, shift=4)
        box = (slice(by0, by1), slice(bx0, bx1))
        mask = local.astype(bool) & ~taken[box] & ~tmask[box]
        if np.isfinite(fruit_d):  # nothing nearer than the fruit's nearest point is the fruit
            with np.errstate(invalid="ignore"):
                mask &= ~(disparity[box] > fruit_d + p.occluder_margin_px)
        if mask.sum() < 0.3 * math.pi * (0.5 * minor) ** 2:
            why("mask too small", area_ratio=float(mask.sum() / (math.pi * (0.5 * minor) ** 2)))
            return
        ys_, xs_ = np.nonzero(mask)
        y0, x0 = ys_.min(), xs_.min()
        crop = np.ascontiguousarray(mask[y0 : ys_.max() + 1, x0 : xs_.max() + 1])
        origin = (int(x0 + bx0), int(y0 + by0))
        bump, bump_exp, valid = _depth_bump(disparity, crop, origin, e, fruit_d, rig)
        brightness = partial(_median_of_mask, features[box][..., 2], mask)
        if np.isfinite(fruit_d) and valid < p.min_valid_disparity:
            if lit_ref is None:
                dim.append(entry)
                return
            relative = brightness() - lit_ref
            if relative < 0:
                why("too little valid disparity", valid=valid, brightness=relative)
                return  # mostly unmatched and dark: a shadow between fruit or a texture-less backdrop
        if np.isfinite(bump) and not (
            p.min_bump_ratio * bump_exp - p.bump_noise_px
            <= bump
            <= p.max_bump_ratio * bump_exp + 8 * p.bump_noise_px
        ):
            why("depth bump not a sphere's", bump_px=bump, bump_expected_px=bump_exp)
            return  # flat (leaf, texture) or something in front of its centre: not a fruit
        if score < p.min_score and not (
            np.isfinite(bump) and p.sphere_bump_min * bump_exp <= bump <= p.sphere_bump_max * bump_exp
        ):
            why("weak outline without a sphere's bump", bump_px=bump, bump_expected_px=bump_exp)
            return  # a weak outline needs a sphere's depth bump
        if rescued:
            limb = _limb_ratio(image, crop, origin, e)
            if not limb <= p.max_limb_ratio:
                why("arc without a sphere's shading", limb_ratio=limb)
                return  # a round arc of something lit flat (a leaf, the backdrop): not a fruit
        taken[box] |= mask
        if lit_ref is None and np.isfinite(fruit_d):
            lit.append(brightness())
        det = FruitletDetection(
            crop, origin, score, False, fit_points=boundary[free].copy(), outline_seen=float(free.mean())
        )
        fruits.append(
            (score, ClassicalFruit(det, np.array([ecx, ecy]), boundary, ~free, e, fruit_d, bump, bump_exp))
        )

    for entry in scored:
        admit(entry, None)
    # held back on too little valid disparity: a fruit whose matches a stem or a neighbour in front
    # hides from the right camera is as lit as the others; a shadow or the unlit backdrop is not
    if not lit:
        lit_ref = math.inf  # no matched fruit to compare with
    elif p.min_relative_brightness <= 0:
        lit_ref = -math.inf
    else:
        lit_ref = float(np.median(lit)) + BRIGHTNESS_WEIGHT * math.log(p.min_relative_brightness)
    for entry in dim:
        admit(entry, lit_ref)
    fruits.sort(key=lambda s: -s[0])
    found = [f for _, f in fruits]
    unnested = _drop_nested(found, rig)
    out = _classify_clusters(unnested, disparity, rig, tag, p)
    if explain is not None:
        kept = {(float(f.centre_px[0]), float(f.centre_px[1])) for f in out}
        unnested_ids = {id(f) for f in unnested}
        for f in found:
            if (float(f.centre_px[0]), float(f.centre_px[1])) in kept:
                stage = "kept"
            else:
                stage = "too large for its cluster" if id(f) in unnested_ids else "nested in a better fruit"
            _why(explain, stage, *f.centre_px, 0.25 * sum(f.ellipse[1]), score=f.detection.score)
    return out


def _sphere(f: ClassicalFruit, rig: StereoRig) -> tuple[np.ndarray, float] | None:
    """3-D centre and radius (m) of the sphere behind a fruit's outline (None: no disparity).

    Its nearest point (the fruit's largest disparity) is one radius in front of the centre."""
    if not math.isfinite(f.disparity_px):
        return None
    z = rig.depth_m(f.disparity_px)
    radius = 0.5 * min(f.ellipse[1]) * z / rig.fx
    u, v = f.centre_px
    zc = z + radius
    return np.array([(u - rig.cx) * zc / rig.fx, (v - rig.cy) * zc / rig.fy, zc]), radius


def _drop_nested(fruits: list[ClassicalFruit], rig: StereoRig) -> list[ClassicalFruit]:
    """Fruits (best first) less those whose sphere's centre lies inside a better one's sphere, or
    holds its centre: two fruitlets cannot interpenetrate that far (touching ones are
    ``R_a + R_b`` apart; the margin of ``min(R_a, R_b)`` covers the depth noise). What is
    dropped is a patch of a fruit (a blush, a highlight) or a blob spanning two fruit."""
    kept: list[tuple[ClassicalFruit, tuple | None]] = []
    for f in fruits:
        sph = _sphere(f, rig)
        if sph is not None and any(
            s is not None and np.linalg.norm(s[0] - sph[0]) < max(s[1], sph[1]) for _, s in kept
        ):
            continue
        kept.append((f, sph))
    return [f for f, _ in kept]


def _classify_clusters(
    fruits: list[ClassicalFruit], disparity: np.ndarray, rig: StereoRig, tag: TagDetection, p: ClassicalParams
) -> list[ClassicalFruit]:
    if not fruits:
        return fruits
    d_tag = tag_disparity(tag, disparity)
    if not math.isfinite(d_tag):
        d_tag = float(np.nanmedian([f.disparity_px for f in fruits]))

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
    # a detection without a disparity of its own was put at the tag's depth: it cannot say which
    # group is the tag's (nor be in it)
    placed = np.array([math.isfinite(f.disparity_px) for f in fruits])
    dist = np.linalg.norm(pts - tag_pt, axis=1)
    # nor can a weak detection (kept on its depth bump only, below min_score)
    pick = placed & (np.array([f.detection.score for f in fruits]) >= p.min_score)
    if pick.any():
        dist = np.where(pick, dist, np.inf)
    elif placed.any():
        dist = np.where(placed, dist, np.inf)
    nearest = int(np.argmin(dist))
    member = (groups == groups[nearest]) & (placed | ~placed.any())
    diam = np.array([min(f.ellipse[1]) for f in fruits]) * pts[:, 2] / rig.fx
    drop = np.zeros(len(fruits), dtype=bool)
    if member.sum() >= 3:
        drop = member & (diam > p.max_cluster_size_ratio * np.median(diam[member]))
    out = []
    for f, g, dropped in zip(fruits, groups, drop, strict=True):
        if dropped:
            continue
        det = f.detection
        in_cluster = bool(g == groups[nearest]) and (math.isfinite(f.disparity_px) or not placed.any())
        out.append(
            ClassicalFruit(
                FruitletDetection(
                    det.mask, det.origin, det.score, in_cluster, det.fit_points, det.outline_seen
                ),
                f.centre_px,
                f.boundary_px,
                f.occluded,
                f.ellipse,
                f.disparity_px,
                f.bump_px,
                f.bump_expected_px,
            )
        )
    return out
