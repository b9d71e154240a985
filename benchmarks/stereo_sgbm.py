"""Benchmark: OpenCV SGBM on a 1440 × 1080 synthetic pair at the fruitlet and panicle ranges.

Run ``python benchmarks/stereo_sgbm.py`` (prints a table) or call :func:`run` (a list of dicts, one
per case). The scene is a slanted textured plane spanning ±15 % of the working distance, rendered
exactly (the right image samples the texture where each right pixel's ray meets the plane), with
the production rig ``fx = 1750 px``, ``baseline = 0.06 m``. Cases:

* the default configuration (``SgbmDisparity``: ``downscale=2``, ``full_width=True``) at the
  fruitlet range (working distance 0.2 m) and the panicle range (0.3 m) — the budget is
  <= 0.6 s at the fruitlet range;
* full resolution at the fruitlet range, with and without ``full_width``, for comparison;
* the default configuration at the fruitlet range without the texture filter
  (``min_texture_snr=None``), to time the filter.

``python benchmarks/stereo_sgbm.py --sim N`` instead renders N simulated flash captures
(:mod:`smallcrop_pipelines.sim`, seeds 0..N-1, 1440 × 1080) and measures the texture filter
(:func:`simulated_captures`): share of the background (no surface) pixels given a disparity,
and of the surface pixels whose true match is in the search range and in the right image that
are valid / within 1 px of the truth, with and without the filter.

Timing: median wall time of ``repeats`` (>= 5) calls after one warm-up call, with OpenCV's
default thread count. Peak memory: the process's peak resident set (``VmHWM``) during the calls
minus the resident set before them (after returning freed heap pages to the OS with glibc's
``malloc_trim``), with the peak reset through ``/proc/self/clear_refs``
(tracemalloc cannot see OpenCV's allocations); where that reset is not allowed the number is the
growth of ``ru_maxrss`` and may read 0 when an earlier case already set a higher peak.
"""

from __future__ import annotations

import ctypes
import gc
import os
import resource
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from smallcrop_pipelines.capture.rig import StereoRig  # noqa: E402
from smallcrop_pipelines.stereo.disparity import (  # noqa: E402
    MIN_TEXTURE_SNR,
    estimate_noise_dn,
    sgbm_disparity,
    working_range_px,
)

WIDTH, HEIGHT = 1440, 1080
RIG = StereoRig(WIDTH, HEIGHT, 1750.0, 1750.0, 719.5, 539.5, 719.5, 0.06)
CASES = [
    # name, working distance (m), downscale, full_width, min_texture_snr
    ("fruitlet (default)", 0.2, 2, True, MIN_TEXTURE_SNR),
    ("fruitlet, no texture filter", 0.2, 2, True, None),
    ("panicle (default)", 0.3, 2, True, MIN_TEXTURE_SNR),
    ("fruitlet, full res", 0.2, 1, False, MIN_TEXTURE_SNR),
    ("fruitlet, full res + full_width", 0.2, 1, True, MIN_TEXTURE_SNR),
]
#: Working distance of the simulated fruitlet captures (the stereo assets' fruitlet default).
SIM_WORKING_DISTANCE_M = 0.27


def synthetic_pair(
    rig: StereoRig, working_distance_m: float, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A textured slanted plane: depth ``W (0.85 .. 1.15)`` from left to right of the image.

    Returns:
        ``(left, right, disparity_px)``: (H, W, 3) uint8 RGB images and the true (H, W) float64
        left-image disparity.
    """
    rng = np.random.default_rng(seed)
    h, w = rig.height, rig.width
    u = np.arange(w, dtype=np.float64)
    inv_z = (1 / (0.85 * working_distance_m)) + (u / (w - 1)) * (
        1 / (1.15 * working_distance_m) - 1 / (0.85 * working_distance_m)
    )
    # 1/Z is affine in u for a plane, so d(u) = a u + c exactly.
    d = rig.fx * rig.baseline_m * inv_z - rig.doffs_px
    a, c = (d[-1] - d[0]) / (w - 1), d[0]
    margin = int(np.ceil(d.max())) + 8
    coarse = rng.integers(0, 256, (h // 2 + 2, (w + margin) // 2 + 2, 3), dtype=np.uint8)
    texture = cv2.resize(coarse, None, fx=2, fy=2, interpolation=cv2.INTER_CUBIC).astype(np.float32)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    left = texture[:h, :w]
    # right pixel x_r sees the left pixel u with u - (a u + c) = x_r  =>  u = (x_r + c) / (1 - a)
    right = cv2.remap(texture, ((xs + c) / (1 - a)).astype(np.float32), ys, cv2.INTER_CUBIC)
    to8 = lambda im: np.clip(np.rint(im), 0, 255).astype(np.uint8)  # noqa: E731
    return to8(left), to8(right), np.broadcast_to(d, (h, w)).copy()


def _rss_kb(field: str) -> int | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def _release_free_heap() -> None:
    """Return freed heap pages to the OS (glibc), so that the resident set before a call is honest."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def _peak_during(fn: Callable[[], Any]) -> tuple[Any, float, str]:
    gc.collect()
    _release_free_heap()
    before = _rss_kb("VmRSS")
    try:
        Path("/proc/self/clear_refs").write_text("5")
        method = "VmHWM"
    except OSError:
        method = "ru_maxrss"
    start_max = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    out = fn()
    if method == "VmHWM" and before is not None:
        peak_kb = (_rss_kb("VmHWM") or 0) - before
    else:
        peak_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - start_max
    return out, max(0, peak_kb) / 1024.0, method


def run(repeats: int = 5) -> list[dict[str, Any]]:
    """Run every case; one dict per case with timing, throughput, memory and accuracy.

    Keys: ``case, working_distance_m, min_disparity_px, num_disparities, downscale, full_width,
    min_texture_snr, width, height, median_s, min_s, megapixels_per_s, peak_mem_mb, mem_method, valid_fraction
    (share of the pixels whose true match is inside the right image that got a disparity),
    unmatchable_valid_fraction (share of the others that got one anyway: false matches),
    median_abs_err_px, threads, opencv``.
    """
    repeats = max(5, int(repeats))
    rows = []
    pairs: dict[float, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    for name, distance, downscale, full_width, snr in CASES:
        if distance not in pairs:
            pairs[distance] = synthetic_pair(RIG, distance)
        left, right, truth = pairs[distance]
        min_d, num_d = working_range_px(RIG, distance)

        def call(
            left=left,
            right=right,
            min_d=min_d,
            num_d=num_d,
            downscale=downscale,
            full_width=full_width,
            snr=snr,
        ):
            return sgbm_disparity(
                left,
                right,
                min_disparity_px=min_d,
                num_disparities=num_d,
                downscale=downscale,
                full_width=full_width,
                min_texture_snr=snr,
            )

        disp, peak_mb, method = _peak_during(call)  # first call doubles as warm-up
        times = []
        for _ in range(repeats):
            start = time.perf_counter()
            call()
            times.append(time.perf_counter() - start)
        valid = np.isfinite(disp)
        # pixels whose true match lies inside the right image
        matchable = (np.arange(WIDTH)[None, :] - truth) >= 0
        median_s = statistics.median(times)
        rows.append(
            {
                "case": name,
                "working_distance_m": distance,
                "min_disparity_px": min_d,
                "num_disparities": num_d,
                "downscale": downscale,
                "full_width": full_width,
                "min_texture_snr": snr,
                "width": WIDTH,
                "height": HEIGHT,
                "median_s": median_s,
                "min_s": min(times),
                "megapixels_per_s": WIDTH * HEIGHT / median_s / 1e6,
                "peak_mem_mb": peak_mb,
                "mem_method": method,
                "valid_fraction": float(valid[matchable].mean()),
                "unmatchable_valid_fraction": float(valid[~matchable].mean()) if (~matchable).any() else 0.0,
                "median_abs_err_px": float(np.median(np.abs(disp[valid] - truth[valid]))),
                "threads": cv2.getNumThreads(),
                "opencv": cv2.__version__,
            }
        )
    return rows


def format_table(rows: list[dict[str, Any]]) -> str:
    """A plain-text (Markdown) table of :func:`run`'s rows."""
    head = (
        "| case | W (m) | disparities | downscale | texture snr | median s | min s | Mpx/s | peak MB "
        "| valid | false valid | median abs err px |\n|---|---|---|---|---|---|---|---|---|---|---|---|"
    )
    lines = [head]
    for r in rows:
        lines.append(
            f"| {r['case']} | {r['working_distance_m']:.2f} | {r['min_disparity_px']}+{r['num_disparities']} "
            f"| {r['downscale']} | {r['min_texture_snr']} | {r['median_s']:.3f} | {r['min_s']:.3f} "
            f"| {r['megapixels_per_s']:.1f} | {r['peak_mem_mb']:.0f} | {r['valid_fraction']:.1%} "
            f"| {r['unmatchable_valid_fraction']:.1%} | {r['median_abs_err_px']:.3f} |"
        )
    first = rows[0] if rows else {}
    lines.append(
        f"\n{first.get('width')}×{first.get('height')} RGB, OpenCV {first.get('opencv')}, "
        f"{first.get('threads')} thread(s), {os.cpu_count()} CPU(s); memory by {first.get('mem_method')}; "
        "valid = share of the pixels whose match is inside the right image; "
        "false valid = share of the others (no true match) that got a disparity."
    )
    return "\n".join(lines)


def simulated_captures(
    seeds: Any = range(8), working_distance_m: float = SIM_WORKING_DISTANCE_M, **render: Any
) -> list[dict[str, Any]]:
    """The texture filter on simulated flash captures, one dict per seed.

    Each seed draws ``random_plant_scene(np.random.default_rng([seed, 0]))`` and renders it from
    its ``camera_start`` with ``np.random.default_rng([seed, 1])`` (``render``: keyword arguments
    of :class:`~smallcrop_pipelines.sim.render.Renderer`, e.g. ``image_noise_dn=2.5``). SGBM runs
    with the default configuration over the range of ``working_distance_m``, with and without
    the texture filter.

    Keys: ``seed, noise_dn`` (:func:`estimate_noise_dn` of the left image), ``background_px``
    (pixels where no surface is hit), ``surface_px`` (hit pixels whose true disparity is in the
    searched range and whose match is inside the right image), and for ``<v>`` in ``before``
    (``min_texture_snr=None``) and ``after`` (default): ``<v>_background_valid`` (share of the
    background given a disparity), ``<v>_surface_valid``, ``<v>_surface_within_1px``,
    ``<v>_image_valid`` (share of all pixels).
    """
    from smallcrop_pipelines.sim.generate import default_camera, random_plant_scene
    from smallcrop_pipelines.sim.render import Renderer

    rig = default_camera().rig
    min_d, num_d = working_range_px(rig, working_distance_m)
    rows = []
    for seed in seeds:
        scene = random_plant_scene(np.random.default_rng([seed, 0]), camera=default_camera())
        view = Renderer(scene, **render).render(scene.camera_start, np.random.default_rng([seed, 1]))
        hit = np.isfinite(view.depth_m)
        truth = np.full(hit.shape, np.nan)
        truth[hit] = rig.fx * rig.baseline_m / view.depth_m[hit] - rig.doffs_px
        cols = np.arange(rig.width)[None, :]
        with np.errstate(invalid="ignore"):
            surface = hit & (truth >= min_d) & (truth <= min_d + num_d - 1) & (cols - truth >= 0)
        row: dict[str, Any] = {
            "seed": seed,
            "noise_dn": estimate_noise_dn(view.left),
            "background_px": int((~hit).sum()),
            "surface_px": int(surface.sum()),
        }
        for label, snr in (("before", None), ("after", MIN_TEXTURE_SNR)):
            disp = sgbm_disparity(
                view.left, view.right, min_disparity_px=min_d, num_disparities=num_d, min_texture_snr=snr
            )
            valid = np.isfinite(disp)
            with np.errstate(invalid="ignore"):
                close = np.abs(disp - truth) <= 1.0
            row[f"{label}_background_valid"] = float(valid[~hit].mean()) if (~hit).any() else float("nan")
            row[f"{label}_surface_valid"] = float(valid[surface].mean())
            row[f"{label}_surface_within_1px"] = float(close[surface].mean())
            row[f"{label}_image_valid"] = float(valid.mean())
        rows.append(row)
    return rows


def format_sim_table(rows: list[dict[str, Any]]) -> str:
    """A Markdown table of :func:`simulated_captures`' rows, with pixel-weighted totals."""
    lines = [
        "| seed | noise DN | background px | background valid | surface valid | surface within 1 px "
        "| image valid |",
        "|---|---|---|---|---|---|---|",
    ]

    def pair(row: dict[str, Any], key: str) -> str:
        before, after = row["before_" + key], row["after_" + key]
        return "–" if np.isnan(before) else f"{before:.1%} → {after:.1%}"

    for r in rows:
        lines.append(
            f"| {r['seed']} | {r['noise_dn']:.2f} | {r['background_px']} | {pair(r, 'background_valid')} | "
            f"{pair(r, 'surface_valid')} | {pair(r, 'surface_within_1px')} | {pair(r, 'image_valid')} |"
        )
    total: dict[str, Any] = {}
    for key, weight in (
        ("background_valid", "background_px"),
        ("surface_valid", "surface_px"),
        ("surface_within_1px", "surface_px"),
    ):
        for label in ("before", "after"):
            w = np.array([r[weight] for r in rows], dtype=np.float64)
            v = np.nan_to_num(np.array([r[f"{label}_{key}"] for r in rows]))
            total[f"{label}_{key}"] = float((w * v).sum() / max(w.sum(), 1.0))
    lines.append(
        f"| all | | {sum(r['background_px'] for r in rows)} | {pair(total, 'background_valid')} | "
        f"{pair(total, 'surface_valid')} | {pair(total, 'surface_within_1px')} | |"
    )
    return "\n".join(lines)


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--sim":
        print(format_sim_table(simulated_captures(range(int(sys.argv[2])))))
    else:
        print(format_table(run()))
