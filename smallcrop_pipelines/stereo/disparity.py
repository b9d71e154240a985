"""Disparity search ranges and OpenCV semi-global block matching (SGBM).

Disparity here is always ``d = x_left - x_right`` in px of the rectified *left* image, so a point
at depth ``Z`` has ``d = fx * baseline_m / Z - (cx_right - cx)`` (CONTRACTS.md §1). Maps are
float32 ``(H, W)`` with NaN where there is no valid match.

The search range is the one free parameter that matters for close-range crop stereo: at
``fx = 1750 px`` and a 6 cm baseline a fruitlet at 0.2 m has a disparity of 525 px, a panicle at
0.3 m one of 350 px, so a fixed range cannot serve both. :func:`depth_range_m` turns one working
distance into a depth band by a relative rule, and :func:`disparity_range_px` turns a depth band
into OpenCV's ``(min_disparity, num_disparities)``.

Textureless regions: block matching on pure sensor noise still finds "matches" that pass OpenCV's
uniqueness and left-right checks. :func:`sgbm_disparity` therefore invalidates, by default,
pixels whose neighbourhood (four matching blocks) is not textured well above the image's own noise
(``min_texture_snr``; the noise level comes from :func:`estimate_noise_dn`).

No Dagster here: the resource :mod:`smallcrop_pipelines.resources.disparity` wraps these functions.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from smallcrop_pipelines.capture.rig import StereoRig

#: Relative half-width of the depth band around the working distance (see :func:`depth_range_m`).
DEPTH_TOLERANCE = 1.0 / 3.0

#: The fruitlet section's band (the pipeline's ``StereoConfig`` defaults): a hand-held capture is
#: taken at about 0.2–0.35 m from the cluster, whose fruit hang up to a few centimetres in front
#: of and behind its tag: 0.265 m ± 40 % covers 0.16–0.37 m.
FRUITLET_WORKING_DISTANCE_M = 0.265
FRUITLET_DEPTH_TOLERANCE = 0.4

#: Disparity margin (px) added at both ends of a range: SGBM cannot interpolate a sub-pixel
#: disparity at the ends of its range, and a match exactly at an end is usually a clipped one.
RANGE_MARGIN_PX = 1

#: OpenCV's SGBM modes by name.
SGBM_MODES = {
    "3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    "hh4": cv2.STEREO_SGBM_MODE_HH4,
    "sgbm": cv2.STEREO_SGBM_MODE_SGBM,
    "hh": cv2.STEREO_SGBM_MODE_HH,
}

#: Speckle filter: connected regions of one disparity (within ``_SPECKLE_RANGE`` px of the matched
#: image) smaller than this many *full-resolution* px are set invalid (about 20 × 20 px).
_SPECKLE_AREA_PX = 400
_SPECKLE_RANGE = 2

#: Default ``min_texture_snr`` of :func:`sgbm_disparity`: a pixel keeps its disparity only where
#: the grey-level standard deviation of the matched image around it is at least this many times
#: that image's noise std (see :func:`sgbm_disparity` for the measurements behind it).
MIN_TEXTURE_SNR = 2.0

#: Lowest texture threshold in DN, whatever the noise estimate: one 8-bit quantisation step. An
#: image whose noise is clipped away (a black background at 0 DN) or quantised to nothing
#: estimates a noise near 0, and a block varying by less than 1 DN carries no usable texture.
TEXTURE_FLOOR_DN = 1.0

#: Side of the texture window in matching blocks: the grey-level std is taken over
#: ``TEXTURE_WINDOW_BLOCKS * block_size_px`` px of the matched image (made odd), because
#: semi-global matching carries a disparity a few blocks into a textureless region from the
#: texture around it (see :func:`sgbm_disparity`).
TEXTURE_WINDOW_BLOCKS = 4

#: Share of an image's pixels, those of lowest gradient, on which :func:`estimate_noise_dn`
#: measures the noise.
NOISE_SAMPLE_SHARE = 0.10

#: Immerkær's noise kernel, ``2 (L2 - L1)`` of two discrete Laplacians = the outer product of two
#: second differences ``[1, -2, 1]``: blind to any ``f(x) + g(y)`` (planes included); for white
#: noise of std σ its response has std 6σ.
_IMMERKAER_KERNEL = np.array([[1, -2, 1], [-2, 4, -2], [1, -2, 1]], dtype=np.float32)


def depth_range_m(working_distance_m: float, depth_tolerance: float = DEPTH_TOLERANCE) -> tuple[float, float]:
    """The depth band ``(near_m, far_m)`` of a capture taken at one working distance.

    Rule: the scene of interest lies within ``±depth_tolerance`` (relative) of the working distance,
    ``near = W (1 - depth_tolerance)``, ``far = W (1 + depth_tolerance)``. A relative band is the physical
    choice because both the stand-off error of a hand-held or arm-held camera and the depth of
    the target (a fruitlet cluster, a panicle seen from the side) grow with the distance it is
    imaged from. With the default ``1/3``, a fruitlet capture at 0.2 m searches 0.133–0.267 m
    and a panicle scan at 0.3 m searches 0.2–0.4 m; in disparity the band is
    ``0.75 * fx * baseline / W`` px wide (394 px and 263 px for ``fx = 1750``, ``b = 0.06 m``).

    Args:
        working_distance_m: distance from the camera to the target in metres, > 0.
        depth_tolerance: relative half-width of the band, in (0, 1).

    Returns:
        ``(near_m, far_m)`` in metres.

    Raises:
        ValueError: naming the argument that is not positive / not in (0, 1).
    """
    if (
        isinstance(working_distance_m, bool)
        or not isinstance(working_distance_m, int | float)
        or not math.isfinite(working_distance_m)
        or working_distance_m <= 0
    ):
        raise ValueError(f"working_distance_m must be a finite number > 0 m (got {working_distance_m!r})")
    if isinstance(depth_tolerance, bool) or not (
        isinstance(depth_tolerance, int | float) and 0 < depth_tolerance < 1
    ):
        raise ValueError(f"depth_tolerance must be in (0, 1) (got {depth_tolerance!r})")
    near, far = working_distance_m * (1 - depth_tolerance), working_distance_m * (1 + depth_tolerance)
    return float(near), float(far)


def disparity_range_px(rig: StereoRig, near_m: float, far_m: float) -> tuple[int, int]:
    """OpenCV's disparity search range covering every depth between ``near_m`` and ``far_m``.

    Disparities are ``d(Z) = fx * baseline_m / Z - (cx_right - cx)``; the range runs from
    ``floor(d(far)) - 1`` to at least ``ceil(d(near)) + 1`` (one px of margin each side, see
    :data:`RANGE_MARGIN_PX`), rounded up to a multiple of 16 disparities as SGBM requires.

    Args:
        rig: the rectified rig.
        near_m: nearest depth of interest in metres, > 0.
        far_m: farthest depth in metres, > ``near_m`` (``math.inf`` allowed: the range then
            reaches the disparity of a point at infinity, ``-(cx_right - cx)``).

    Returns:
        ``(min_disparity, num_disparities)`` in px: disparities ``min_disparity`` up to
        ``min_disparity + num_disparities - 1`` are searched; ``num_disparities % 16 == 0``.

    Raises:
        ValueError: ``near_m``/``far_m`` not positive or not ordered, or ``near_m`` so close that
            its disparity exceeds the image width (nothing there could be matched).
    """
    if not isinstance(rig, StereoRig):
        raise ValueError(f"rig must be a rectified StereoRig (got {type(rig).__name__})")
    if not (isinstance(near_m, int | float) and math.isfinite(near_m) and near_m > 0):
        raise ValueError(f"near_m must be a finite number > 0 m (got {near_m!r})")
    if not (isinstance(far_m, int | float) and far_m > near_m):
        raise ValueError(f"far_m must be > near_m = {near_m} m (got {far_m!r})")
    d_near = rig.disparity_px(near_m)
    d_far = -rig.doffs_px if math.isinf(far_m) else rig.disparity_px(far_m)
    if d_near >= rig.width:
        raise ValueError(
            f"near_m = {near_m} m gives a disparity of {d_near:.0f} px, not less than the image "
            f"width ({rig.width} px): no point that close is seen by both cameras"
        )
    lo = math.floor(d_far) - RANGE_MARGIN_PX
    hi = math.ceil(d_near) + RANGE_MARGIN_PX
    num = 16 * math.ceil((hi - lo + 1) / 16)
    return int(lo), int(num)


def working_range_px(
    rig: StereoRig, working_distance_m: float, depth_tolerance: float = DEPTH_TOLERANCE
) -> tuple[int, int]:
    """``disparity_range_px(rig, *depth_range_m(working_distance_m, depth_tolerance))``.

    For ``fx = 1750 px``, ``baseline = 0.06 m``, ``cx_right = cx``: 0.2 m → ``(392, 400)``,
    0.3 m → ``(261, 272)``.
    """
    return disparity_range_px(rig, *depth_range_m(working_distance_m, depth_tolerance))


#: The width the default camera's images are matched at (1440 px at half resolution).
MATCHED_WIDTH_PX = 720


def auto_downscale(rig: StereoRig) -> int:
    """The factor to match ``rig``'s pairs at when none is configured: the one that brings the
    image nearest :data:`MATCHED_WIDTH_PX` wide — 2 at 1440 px, 1 below 1080 px, 3 above 1800 px —
    so that a fruit spans about as many matched pixels on a smaller or larger sensor of the same
    field of view. (720×540 fruitlet seasons matched at half resolution, 360 px wide, lost target
    recall: seeds 1101, 2202, 3303 86.7 → 90.7 % at full resolution; BENCHMARKS.md, *Other rigs*.)"""
    return max(1, int(round(rig.width / MATCHED_WIDTH_PX)))


# --------------------------------------------------------------------------- the scene's band

#: ORB features per image of the sparse probe (:func:`scene_depths_m`).
PROBE_FEATURES = 2000
#: A sparse match's rows may differ by this many px of the probed image (the pair is rectified,
#: so a true match lies on one row; ORB's keypoints are located to about a pixel).
PROBE_ROW_TOLERANCE_PX = 1.5
#: Fewer sparse matches than this say nothing about the scene's depth: the configured band stands.
PROBE_MIN_MATCHES = 30
#: The scene's subject is taken at this quantile of the sparse matches' depths: the camera is
#: aimed at it and what lies behind it (a backdrop, the canopy) is farther, so the nearer part of
#: the matches is the subject (a fruitlet capture whose backdrop is 10–25 cm behind the cluster
#: has half or more of its matches on the backdrop; leaves in front of the cluster are few).
SUBJECT_QUANTILE = 0.25
#: Relative depth extent of the subject about its depth: a cluster's fruit and tag lie within
#: ±3 cm of each other at 0.3 m. The configured band stands while it holds the subject's depth
#: ± this much.
SUBJECT_DEPTH_SPREAD = 0.1


def scene_depths_m(left: np.ndarray, right: np.ndarray, rig: StereoRig, downscale: int = 1) -> np.ndarray:
    """Depths (m) of sparse ORB matches between a rectified pair: a cheap look at where the scene is.

    Features of both images (at ``1/downscale``, ``cv2.INTER_AREA``) are matched by Hamming
    distance with a cross check; a match counts when its rows agree within
    :data:`PROBE_ROW_TOLERANCE_PX` and its disparity puts it in front of the camera. About 20 ms
    for a 1440×1080 pair at ``downscale=2``; a textureless pair gives few or none.

    Returns:
        (N,) float64 depths in metres, in no particular order.
    """
    gl, gr = _grey(_check_image("left", left)), _grey(_check_image("right", right))
    k = _check_int("downscale", downscale, minimum=1)
    if k > 1:
        size = (max(1, gl.shape[1] // k), max(1, gl.shape[0] // k))
        gl = cv2.resize(gl, size, interpolation=cv2.INTER_AREA)
        gr = cv2.resize(gr, size, interpolation=cv2.INTER_AREA)
    orb = cv2.ORB_create(PROBE_FEATURES)
    kl, dl = orb.detectAndCompute(gl, None)
    kr, dr = orb.detectAndCompute(gr, None)
    if dl is None or dr is None or not len(kl) or not len(kr):
        return np.zeros(0)
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(dl, dr)
    if not matches:
        return np.zeros(0)
    pl = np.array([kl[m.queryIdx].pt for m in matches], dtype=np.float64)
    pr = np.array([kr[m.trainIdx].pt for m in matches], dtype=np.float64)
    scale = rig.width / gl.shape[1]
    shifted = (pl[:, 0] - pr[:, 0]) * scale + rig.doffs_px  # fx * baseline / Z
    keep = (np.abs(pl[:, 1] - pr[:, 1]) <= PROBE_ROW_TOLERANCE_PX) & (shifted > 0)
    return rig.fx * rig.baseline_m / shifted[keep]


@dataclass(frozen=True)
class SearchBand:
    """The depth band a pair's disparity is searched over, and why (:func:`search_band`)."""

    working_distance_m: float
    depth_tolerance: float
    #: ``"configured"``: the section's band; ``"scene"``: widened to take in the scene's subject.
    source: str
    #: Sparse matches found (:func:`scene_depths_m`).
    matches: int
    #: The subject's depth (:data:`SUBJECT_QUANTILE` of the matches' depths), m; NaN below
    #: :data:`PROBE_MIN_MATCHES` matches.
    subject_depth_m: float

    @classmethod
    def configured(
        cls,
        working_distance_m: float,
        depth_tolerance: float,
        matches: int = 0,
        subject_depth_m: float = math.nan,
    ) -> SearchBand:
        """The section's own band (no look at the scene, or nothing in it to move the band)."""
        return cls(float(working_distance_m), float(depth_tolerance), "configured", matches, subject_depth_m)

    def to_dict(self) -> dict[str, float | int | str]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def search_band(
    left: np.ndarray,
    right: np.ndarray,
    rig: StereoRig,
    working_distance_m: float,
    depth_tolerance: float = DEPTH_TOLERANCE,
    downscale: int = 1,
) -> SearchBand:
    """The configured band, widened to take in the pair's subject where it lies outside or at its edge.

    A section's band (:func:`depth_range_m` of its working distance) is an expectation about how
    far the camera is held; a capture taken from farther or nearer would otherwise get no valid
    disparity on its subject (a fruitlet season at 0.4–0.55 m against the default 0.16–0.37 m:
    target recall 52 %). So the scene is looked at first, by sparse matches
    (:func:`scene_depths_m`), and its subject's depth ``s`` taken at their
    :data:`SUBJECT_QUANTILE`. While the band holds ``s (1 ± SUBJECT_DEPTH_SPREAD)``, or there are
    fewer than :data:`PROBE_MIN_MATCHES` matches to judge by, the band stands (the capture is
    matched exactly as configured). Otherwise the band searched runs from the nearer to the
    farther end of the configured band and of ``s``'s own (the same relative tolerance about
    ``s``): whatever the configured band covered stays covered, so a subject misjudged — a
    distant canopy that holds most of the matches — costs search time, not the cluster. Its near
    end is not nearer than the nearest depth both cameras see inside the image.
    """
    near, far = depth_range_m(working_distance_m, depth_tolerance)
    depths = scene_depths_m(left, right, rig, downscale)
    if depths.size < PROBE_MIN_MATCHES:
        return SearchBand.configured(working_distance_m, depth_tolerance, int(depths.size))
    subject = float(np.quantile(depths, SUBJECT_QUANTILE))
    if near <= subject * (1 - SUBJECT_DEPTH_SPREAD) and subject * (1 + SUBJECT_DEPTH_SPREAD) <= far:
        return SearchBand.configured(working_distance_m, depth_tolerance, int(depths.size), subject)
    s_near, s_far = depth_range_m(subject, depth_tolerance)
    lo = max(min(near, s_near), rig.depth_m(rig.width - 2.0))  # the nearest depth matchable in the image
    hi = max(far, s_far)
    return SearchBand((lo + hi) / 2, (hi - lo) / (hi + lo), "scene", int(depths.size), subject)


# --------------------------------------------------------------------------- matching


def _check_image(name: str, image: object) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise ValueError(f"{name} must be a numpy array (got {type(image).__name__})")
    if image.dtype != np.uint8:
        raise ValueError(f"{name} must be uint8 (got {image.dtype})")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if not (image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)):
        raise ValueError(f"{name} must be (H, W) grey or (H, W, 3) RGB (got shape {image.shape})")
    return image


def _grey(image: np.ndarray) -> np.ndarray:
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


def estimate_noise_dn(image: np.ndarray) -> float:
    """Standard deviation (DN) of the white sensor noise of an image, from the image alone.

    Immerkær's fast estimator (J. Immerkær, "Fast noise variance estimation", CVIU 64, 1996):
    the response ``r`` of the 3 × 3 kernel ``[[1, -2, 1], [-2, 4, -2], [1, -2, 1]]`` has std
    ``6σ`` on white noise and is nearly blind to smooth intensity, so
    ``σ = sqrt(π/2) · mean|r| / 6``. As proposed by Tai & Yang (2008), the mean is taken over the
    most homogeneous pixels only, the :data:`NOISE_SAMPLE_SHARE` (10 %) of lowest Sobel gradient
    ``|Gx| + |Gy|``, so that edges and texture do not count as noise; on Gaussian noise the odd
    Sobel kernels are uncorrelated with the even Immerkær one, so the selection does not bias
    the estimate. The outer one-pixel frame is left out; RGB images are converted to grey first.

    Measured (σ added to 8-bit images, which then also carry ``1/12`` DN² of rounding):
    a flat image recovers ``sqrt(σ² + 1/12)`` within 3 % for σ = 1–3 DN (−5 % at 0.5 DN); smooth
    textures (random values 40–215 DN upsampled 4–16× bicubically) + 1.5 DN: 1.51–1.56 for
    1.53; Middlebury Motorcycle (quarter size; 0.74 DN alone) + 2 DN: 2.24 for 2.13. It over-
    estimates on texture that is rough at the pixel scale everywhere (random values upsampled
    only 2×: 7.6 for 1.5 DN), and where the most homogeneous tenth of the image is clipped (a
    black flash background) it measures the clipped noise there (about 0.55 DN in the
    simulator's 1 DN captures), which is the noise that a block matcher would match there.

    Args:
        image: (H, W) grey or (H, W, 3) RGB uint8 image.

    Returns:
        σ in DN (0.0 for images with fewer than 3 rows or columns).

    Raises:
        ValueError: not a uint8 grey or RGB image.
    """
    grey = _grey(_check_image("image", image))
    if min(grey.shape) < 3:
        return 0.0
    grad = np.abs(cv2.Sobel(grey, cv2.CV_16S, 1, 0))
    grad += np.abs(cv2.Sobel(grey, cv2.CV_16S, 0, 1))  # <= 2 * 4 * 255, fits int16
    grad = grad[1:-1, 1:-1].view(np.uint16)
    hist = cv2.calcHist([grad], [0], None, [2041], [0, 2041]).ravel()
    cum = np.cumsum(hist)
    limit = int(np.searchsorted(cum, NOISE_SAMPLE_SHARE * cum[-1]))
    homogeneous = (grad <= limit).view(np.uint8)
    response = np.abs(cv2.filter2D(grey, cv2.CV_16S, _IMMERKAER_KERNEL)[1:-1, 1:-1])
    mean_abs = cv2.mean(response, mask=homogeneous)[0]
    return float(math.sqrt(math.pi / 2) * mean_abs / 6.0)


def local_std_dn(image: np.ndarray, window_px: int) -> np.ndarray:
    """(H, W) float32 grey-level standard deviation over the ``window_px`` square around each pixel.

    Two box filters (mean and mean square; mirrored border); RGB images are converted to grey.
    """
    grey = _grey(_check_image("image", image))
    window = _check_int("window_px", window_px, minimum=1)
    return np.sqrt(np.maximum(_local_variance(grey, window), 0.0))


def texture_window_px(block_size_px: int) -> int:
    """Side (px of the matched image, odd) of the window over which ``sgbm_disparity`` measures
    texture: :data:`TEXTURE_WINDOW_BLOCKS` matching blocks, ``4 · block_size_px`` rounded up to
    odd (21 px for the default block, i.e. 42 full-resolution px at ``downscale=2``)."""
    return (TEXTURE_WINDOW_BLOCKS * block_size_px) | 1


def matched_noise_dn(noise_dn: float, factor_x: float, factor_y: float) -> float:
    """Noise std (DN) of an image after ``cv2.INTER_AREA`` downscaling by ``factor_x × factor_y``.

    Area averaging of white noise over ``factor_x · factor_y`` px divides its std by
    ``sqrt(factor_x · factor_y)``; rounding the result to 8 bits adds ``1/12`` DN² of variance.
    Factors of 1 return ``noise_dn`` unchanged (no resampling, no rounding).
    """
    if factor_x == 1 and factor_y == 1:
        return float(noise_dn)
    return float(math.sqrt(noise_dn * noise_dn / (factor_x * factor_y) + 1.0 / 12.0))


def _local_variance(grey: np.ndarray, window: int) -> np.ndarray:
    size = (window, window)
    mean = cv2.boxFilter(grey, cv2.CV_32F, size, borderType=cv2.BORDER_REFLECT)
    variance = cv2.sqrBoxFilter(grey, cv2.CV_32F, size, borderType=cv2.BORDER_REFLECT)
    cv2.multiply(mean, mean, dst=mean)
    return cv2.subtract(variance, mean, dst=variance)


def _check_snr(value: object) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"min_texture_snr must be a number > 0 or None (got {value!r})")
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"min_texture_snr must be a finite number > 0 or None (got {value!r})")
    return float(value)


def _check_int(name: str, value: object, *, minimum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValueError(f"{name} must be an integer (got {value!r})")
    if minimum is not None and value < minimum:
        raise ValueError(f"{name} must be >= {minimum} (got {value})")
    return int(value)


def matching_half_window_px(block_size_px: int = 5, downscale: int = 2) -> float:
    """Half the side of SGBM's matching block in full-resolution px (:func:`sgbm_disparity`'s
    ``block_size_px`` matched at ``1 / downscale``; the defaults: 5 px). At a depth edge the
    nearer surface's disparity is carried about this far over the edge onto the farther one
    (every block there straddles the edge and the nearer side's texture wins), so a strip of a
    farther surface no wider than twice this has no disparity of its own."""
    return 0.5 * block_size_px * downscale


def sgbm_disparity(
    left: np.ndarray,
    right: np.ndarray,
    *,
    min_disparity_px: int,
    num_disparities: int,
    block_size_px: int = 5,
    downscale: int = 2,
    mode: str = "3way",
    uniqueness_ratio: int = 10,
    full_width: bool = True,
    min_texture_snr: float | None = MIN_TEXTURE_SNR,
) -> np.ndarray:
    """Left-image disparity of a rectified pair by OpenCV's semi-global block matching.

    The pair is matched at ``1/downscale`` of its resolution (``cv2.INTER_AREA``), the
    disparities are multiplied by the exact width ratio and bilinearly upsampled back to
    ``(H, W)`` (an invalid pixel makes its upsampled neighbours invalid, never a blend).

    Defaults, chosen from measurements on the 2-core development machine (OpenCV 5.1, 2
    threads): ``benchmarks/stereo_sgbm.py`` (1440 × 1080 RGB synthetic slanted plane, fruitlet
    range 0.2 m = 400 disparities) and Middlebury 2014 Motorcycle at quarter size (bad-2.0 on
    non-occluded pixels, invalid counted as bad; ``tests/resources/test_disparity.py``):

    * ``downscale=2``: 0.15–0.18 s for the fruitlet range (0.09–0.13 s at 0.3 m), against
      0.3–0.6 s at full resolution without ``full_width`` and 0.9–1.9 s with it, over the
      0.6 s budget (ranges: repeated runs on a shared machine). Median error on the plane is
      0.18 px (0.08 px at full resolution), under 0.05 % of depth at 525 px: at 1/2 resolution
      OpenCV's 1/16 px sub-pixel step is still 1/8 px of the full image, and a 5 mm fruitlet at
      0.2 m is 22 px across. Use ``downscale=1`` for small images or thin structures (on
      Middlebury quarter size, 741 px wide, bad-2.0 is 6.5 % at 1 and 9.5 % at 2).
    * ``mode="3way"`` (``MODE_SGBM_3WAY``): parallel over ``cv2.getNumThreads()`` threads and
      the fastest (half resolution, grey, fruitlet range, no ``full_width``: 0.04 s vs 0.12 s
      ``"sgbm"`` and 0.18 s ``"hh4"``); on Middlebury all four modes are within 0.5 points of
      bad-2.0 of each other.
      OpenCV's thread count is process-global and is left alone here.
    * ``block_size_px=5``, ``P1 = 8·cn·b²``, ``P2 = 32·cn·b²`` (OpenCV's recommended
      smoothness penalties for ``cn`` channels), ``uniqueness_ratio=10``, left-right check
      ``disp12MaxDiff = 1``, speckle filter removing regions under 400 full-resolution px.
      Block size 3 is 0.2 points better on (richly textured) Middlebury; 5 is kept as the more
      conservative choice for weakly textured fruit skin (not measured here).
    * ``full_width=True``: OpenCV leaves the left ``min_disparity + num_disparities`` columns
      invalid (their whole search range does not fit in the right image), which at close range
      is a third of the image although most of it is seen by both cameras. Both images are
      padded on the left by that many columns with a mirrored border, so those columns are
      matched too; a pixel whose true match lies outside the right image then mostly fails the
      uniqueness and left-right checks (0.4–0.9 % stay valid on the benchmark plane; a
      replicated border would keep most of them, extrapolated). On Middlebury this halves
      bad-2.0 (14.3 % → 6.5 %) at equal accuracy of the valid pixels (3.7 % → 3.6 %), for
      about (W + D) / W the time.
    * ``min_texture_snr=2.0`` (:data:`MIN_TEXTURE_SNR`): a pixel is invalid where the
      grey-level std of the matched (downscaled) left image over a ``w × w`` window,
      ``w =`` :func:`texture_window_px` ``= 4 · block_size_px`` (odd; 21 px of the matched
      image = 42 full-resolution px by default), is below ``max(min_texture_snr · σ_m, 1 DN)``.
      ``σ_m`` is the matched image's noise, :func:`matched_noise_dn` of the full-resolution left
      image's noise from :func:`estimate_noise_dn` (area averaging divides white noise by the
      factor, rounding adds 1/12 DN²); 1 DN is :data:`TEXTURE_FLOOR_DN`. Block matching on
      pure noise finds "matches" that pass the uniqueness and left-right checks: on 12
      simulated flash captures (``smallcrop_pipelines.sim``, 1440 × 1080, working distance
      0.27 m, 10 of them with a black background; ``benchmarks/stereo_sgbm.py --sim 12``)
      39 % of the background pixels got a disparity, 6.5 % with the filter (4.5–8.4 % per
      capture; 95 % of them within 22 px of an object, all within 30 px), while the surface
      pixels whose true match is in range and in the image stay valid (95.5 % → 95.4 %; within
      1 px of the truth: 86.9 % → 86.8 %). Rendered again with 2.5 DN noise (clipped at black)
      and with 2 DN on an 8 DN pedestal: background 31 % → 6.6 % and 26 % → 6.3 %, surfaces
      within 0.2 points.
      The window is four blocks, not one, because SGBM correctly carries disparities a few
      blocks into uniform regions beside texture: on Middlebury Motorcycle (quarter size,
      ``σ`` = 0.74 DN) at full resolution a one-block window leaves 11 % of the non-occluded
      pixels invalid instead of 3 % (bad-2.0 6.5 % → 14.5 %, the removed pixels as accurate as
      the kept ones); four blocks leave 3.5 % (bad-2.0 6.9 %; at ``downscale=2`` bad-2.0 stays
      9.46 %). One block would leave 1.6 % of the simulated background valid instead of 6.5 %:
      the difference is the band beside objects that the wider window keeps. Measuring on the
      matched image rather than at full resolution keeps weak texture that SGBM does match
      (a low-contrast plane under 1.5 DN noise per channel, matched 100 % correctly at
      ``downscale=2``: 96 % kept, none with the same rule at full resolution), at equal numbers
      elsewhere.
      ``min_texture_snr`` from 1.5 to 3 changes the simulated background and surface numbers
      by under 0.5 points (the std of pure noise over ≥ 441 px is ``σ`` within a few %); 2
      tolerates a noise estimate up to half too low (spatially correlated noise) and is the
      largest value that keeps Middlebury's full-resolution bad-2.0 within 0.5 points (2.5:
      8.1 %). Cost: a noise estimate at full resolution and two box filters on the matched
      image, about 8 ms at 1440 × 1080 (the benchmark's fruitlet case: 0.17–0.26 s with or
      without it on the shared 2-core machine). ``None``: no filter, OpenCV's matches exactly
      as before.

    Colour (RGB) and grey inputs are both accepted; colour uses all three channels in the
    matching cost (bad-2.0 6.5 % vs 6.8 % grey on Middlebury, 1.2–1.7× the time); the texture
    filter works on the grey image (``cv2.COLOR_RGB2GRAY``).

    Args:
        left, right: rectified (H, W) grey or (H, W, 3) RGB uint8 images of the same shape.
        min_disparity_px: smallest disparity searched, in full-resolution px (may be < 0).
        num_disparities: number of disparities searched, a positive multiple of 16
            (:func:`disparity_range_px` gives both).
        block_size_px: odd matching block size in px of the matched image, 1–11.
        downscale: integer factor ≥ 1 at which to match (1 = full resolution).
        mode: ``"3way"``, ``"hh4"``, ``"sgbm"`` or ``"hh"`` (see :data:`SGBM_MODES`).
        uniqueness_ratio: percent margin by which the best cost must beat the second best.
        full_width: also match the left band OpenCV leaves out (see above).
        min_texture_snr: invalidate pixels whose texture is below this many times the matched
            image's noise (see above), a finite number > 0; ``None`` disables the filter.

    Returns:
        (H, W) float32 disparity in px of the full-resolution left image, NaN where invalid:
        OpenCV's invalid value, any value outside
        ``[min_disparity_px, min_disparity_px + num_disparities - 1]``, and (unless
        ``min_texture_snr is None``) pixels without texture above the noise.

    Raises:
        ValueError: naming the argument: non-uint8 or non-image arrays, left/right shapes
            differ, ``num_disparities`` not a positive multiple of 16, ``min_disparity_px`` not
            within ± the image width, even or out-of-range ``block_size_px``, ``downscale < 1``,
            unknown ``mode``, ``min_texture_snr`` not a number > 0 or None.
    """
    left = _check_image("left", left)
    right = _check_image("right", right)
    if left.shape != right.shape:
        raise ValueError(f"right has shape {right.shape}, left has {left.shape}: they must match")
    min_d = _check_int("min_disparity_px", min_disparity_px)
    num_d = _check_int("num_disparities", num_disparities, minimum=16)
    if num_d % 16:
        raise ValueError(f"num_disparities must be a positive multiple of 16 (got {num_d})")
    block = _check_int("block_size_px", block_size_px, minimum=1)
    if block % 2 == 0 or block > 11:
        raise ValueError(f"block_size_px must be odd and in 1..11 (got {block})")
    scale = _check_int("downscale", downscale, minimum=1)
    if mode not in SGBM_MODES:
        raise ValueError(f"mode must be one of {sorted(SGBM_MODES)} (got {mode!r})")
    uniqueness = _check_int("uniqueness_ratio", uniqueness_ratio, minimum=0)
    snr = _check_snr(min_texture_snr)

    height, width = left.shape[:2]
    max_d = min_d + num_d - 1
    if not -width < min_d < width:
        raise ValueError(
            f"min_disparity_px must be within ±(image width {width} px) (got {min_d}): no pixel "
            "could be matched"
        )
    if scale > 1:
        size = (max(1, round(width / scale)), max(1, round(height / scale)))
        small_l = cv2.resize(left, size, interpolation=cv2.INTER_AREA)
        small_r = cv2.resize(right, size, interpolation=cv2.INTER_AREA)
    else:
        size = (width, height)
        small_l, small_r = left, right
    sx = width / size[0]  # exact factor between full-resolution and matched disparities
    lo = max(math.floor(min_d / sx), 1 - size[0])  # OpenCV needs minDisparity > -width
    num = 16 * math.ceil((math.ceil(max_d / sx) - lo + 1) / 16)

    weak = None
    if snr is not None:  # texture of the image that is matched (before its padding)
        noise = matched_noise_dn(estimate_noise_dn(left), sx, height / size[1])
        threshold = max(snr * noise, TEXTURE_FLOOR_DN)
        variance = _local_variance(_grey(small_l), texture_window_px(block))
        weak = variance < np.float32(threshold * threshold)

    pad = max(0, lo + num) if full_width else 0
    if pad:
        small_l = cv2.copyMakeBorder(small_l, 0, 0, pad, 0, cv2.BORDER_REFLECT)
        small_r = cv2.copyMakeBorder(small_r, 0, 0, pad, 0, cv2.BORDER_REFLECT)

    channels = 1 if small_l.ndim == 2 else 3
    matcher = cv2.StereoSGBM_create(
        minDisparity=lo,
        numDisparities=num,
        blockSize=block,
        P1=8 * channels * block * block,
        P2=32 * channels * block * block,
        disp12MaxDiff=1,
        preFilterCap=63,
        uniquenessRatio=uniqueness,
        speckleWindowSize=max(1, round(_SPECKLE_AREA_PX / (sx * sx))),
        speckleRange=_SPECKLE_RANGE,
        mode=SGBM_MODES[mode],
    )
    raw = matcher.compute(small_l, small_r)[:, pad:]
    disp = raw.astype(np.float32) * np.float32(1.0 / 16.0)
    disp[raw < lo * 16] = np.nan  # OpenCV marks invalid pixels with (minDisparity - 1) * 16
    if weak is not None:
        disp[weak] = np.nan
    if scale > 1:
        disp = cv2.resize(disp * np.float32(sx), (width, height), interpolation=cv2.INTER_LINEAR)
    with np.errstate(invalid="ignore"):
        disp[(disp < min_d) | (disp > max_d)] = np.nan
    return disp
