"""Benchmark: OpenCV SGBM on a 1440 × 1080 synthetic pair at the fruitlet and panicle ranges.

Run ``python benchmarks/stereo_sgbm.py`` (prints a table) or call :func:`run` (a list of dicts, one
per case). The scene is a slanted textured plane spanning ±15 % of the working distance, rendered
exactly (the right image samples the texture where each right pixel's ray meets the plane), with
the production rig ``fx = 1750 px``, ``baseline = 0.06 m``. Cases:

* the default configuration (``SgbmDisparity``: ``downscale=2``, ``full_width=True``) at the
  fruitlet range (working distance 0.2 m) and the panicle range (0.3 m) — the budget is
  <= 0.6 s at the fruitlet range;
* full resolution at the fruitlet range, with and without ``full_width``, for comparison.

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
from smallcrop_pipelines.stereo.disparity import sgbm_disparity, working_range_px  # noqa: E402

WIDTH, HEIGHT = 1440, 1080
RIG = StereoRig(WIDTH, HEIGHT, 1750.0, 1750.0, 719.5, 539.5, 719.5, 0.06)
CASES = [
    # name, working distance (m), downscale, full_width
    ("fruitlet (default)", 0.2, 2, True),
    ("panicle (default)", 0.3, 2, True),
    ("fruitlet, full res", 0.2, 1, False),
    ("fruitlet, full res + full_width", 0.2, 1, True),
]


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
    width, height, median_s, min_s, megapixels_per_s, peak_mem_mb, mem_method, valid_fraction
    (share of the pixels whose true match is inside the right image that got a disparity),
    unmatchable_valid_fraction (share of the others that got one anyway: false matches),
    median_abs_err_px, threads, opencv``.
    """
    repeats = max(5, int(repeats))
    rows = []
    pairs: dict[float, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
    for name, distance, downscale, full_width in CASES:
        if distance not in pairs:
            pairs[distance] = synthetic_pair(RIG, distance)
        left, right, truth = pairs[distance]
        min_d, num_d = working_range_px(RIG, distance)

        def call(
            left=left, right=right, min_d=min_d, num_d=num_d, downscale=downscale, full_width=full_width
        ):
            return sgbm_disparity(
                left,
                right,
                min_disparity_px=min_d,
                num_disparities=num_d,
                downscale=downscale,
                full_width=full_width,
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
        "| case | W (m) | disparities | downscale | median s | min s | Mpx/s | peak MB | valid | "
        "false valid | median abs err px |\n|---|---|---|---|---|---|---|---|---|---|---|"
    )
    lines = [head]
    for r in rows:
        lines.append(
            f"| {r['case']} | {r['working_distance_m']:.2f} | {r['min_disparity_px']}+{r['num_disparities']} "
            f"| {r['downscale']} | {r['median_s']:.3f} | {r['min_s']:.3f} | {r['megapixels_per_s']:.1f} | "
            f"{r['peak_mem_mb']:.0f} | {r['valid_fraction']:.1%} | {r['unmatchable_valid_fraction']:.1%} | "
            f"{r['median_abs_err_px']:.3f} |"
        )
    first = rows[0] if rows else {}
    lines.append(
        f"\n{first.get('width')}×{first.get('height')} RGB, OpenCV {first.get('opencv')}, "
        f"{first.get('threads')} thread(s), {os.cpu_count()} CPU(s); memory by {first.get('mem_method')}; "
        "valid = share of the pixels whose match is inside the right image; "
        "false valid = share of the others (no true match) that got a disparity."
    )
    return "\n".join(lines)


if __name__ == "__main__":
    print(format_table(run()))
