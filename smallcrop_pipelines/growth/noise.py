"""Measurement noise in the growth model, and an abscise percent corrected for it.

Greene's rule (:mod:`~smallcrop_pipelines.growth.model`) is applied to *measured* growths. A
measured growth is the true growth plus the difference of two size errors, so noise spreads the
growths out: normal growers near the abscise line (half the MFG) are pushed under it far more
often than the few slow growers are pushed over, and the abscise percent comes out high — the
more so the shorter the interval (growth ~1 mm against noise ~0.17 mm over two days). On nine
simulated development seasons (seeds 1101, 2202, 3303, 4404, 5505, 6606, 7101, 7202, 8808; 40
clusters × 4 days; classical detector, perfect association) that noise alone moved the abscise
percent by +3.9 points on average, +8 to +10 on the 2-day pairs. This module estimates the noise
from the season itself and takes it out:

1. :func:`size_noise` — the std of one size measurement's day-to-day error, from every track
   measured on at least three days: a smooth curve through each such track's diameters against
   the day — a straight line for three days, a parabola for four or more — and the pooled
   residual variance ``Σ RSS / Σ (k − p)`` (``k`` days of a track, ``p`` the curve's parameters;
   the unbiased estimate for independent errors). A growth's noise is then ``√2`` times it
   (:func:`growth_noise`). Assumptions, said plainly: within the window each fruitlet's diameter
   follows such a curve (growth that slows or speeds up steadily is one; on synthetic seasons
   whose growth rates fall by 30 % or 60 % over a week the parabola still found the noise to
   within 1 %, a straight line over-estimated it by 15 % and 55 %, ``tests/growth/test_noise.py``),
   and a size error's day-to-day part is independent between days (the part shared by all of a
   fruit's days — its shape, seen alike — the curve absorbs and a growth cancels). A track of three
   days whose growth bends adds its bend to the estimate, so the noise errs towards too large and
   the correction towards too strong. Two capture days give no residual: no estimate, and the
   corrected column is NULL.
2. :func:`true_growth_distribution` — the distribution of true growths that best explains the
   measured ones given Gaussian noise of that std: the nonparametric maximum-likelihood estimate
   (Kiefer–Wolfowitz) on a grid, by EM.
3. :func:`corrected_abscise_percent` — Greene's rule on that distribution: the MFG (median of the
   fastest 15 %) is its 92.5th percentile, and the percent is its share below half the MFG.

Measured on the nine development seasons above (perfect association; the detection benchmark's
``--growth --dump`` of 2026-12-25 through :func:`~smallcrop_pipelines.growth.model.growth_tables`,
scratch script; abscise percent − Greene's rule on every in-cluster fruit's true sizes, points,
mean absolute over the nine seasons):

=================================  ==================  =========
day pairs (9 seasons each)         measured growths    corrected
=================================  ==================  =========
all 54                             5.12                3.72
2 days apart (Day 4–6, Day 6–8)    8.83, 7.91          4.87, 4.04
3 days (Day 1–4)                   4.81                4.10
4 days (Day 4–8, the thesis's)     3.78                3.87
5 and 7 days                       3.19, 2.17          3.24, 2.17
=================================  ==================  =========

So it takes out most of what noise does to the short intervals and leaves the long ones as they
were (there noise moves few fruit across the line). The rest is the sample — which fruit are
sized at all — which no correction of sizes removes: against Greene's rule on the *same* fruit's
true sizes (what calipers on them would give) the mean absolute difference is 3.08 measured and
1.41 corrected, 54 % and 76 % of the pairs within 2 points. The estimated noise was 0.93–1.24
times the measured growth-error std per season (0.131–0.206 mm). Variants (with the straight
line for every track, the first version: 3.77; its noise scaled by 0.85 or 1.3: 3.64, 3.40; an
empirical rather than Gaussian noise shape: 3.51; EM stopped after 100 iterations: 3.52; a
grid whose step is exactly σ/10 instead of the range cut into whole tenths of σ: 3.55) all
landed at 3.4–3.8 over the 54 pairs, while single pairs moved by a point or two (a distribution
estimated from ~60 growths is coarse, and its 92.5th percentile decides the MFG). With more,
noisier sizes (the sizing rule's ``min_outline_seen`` at 0.7 or 0.6 instead of 0.8) the measured
growths' error grows to 5.71 and 6.32 and the corrected one falls to 3.25 and 2.93 (Day 4–8:
2.16, 1.72): the correction makes a larger sample usable, but the contract's ``abscise_percent``
(the benchmark's target) is Greene's rule on the measured growths and gets worse with it, so the
rule stays at 0.8. This estimate is the extra column ``abscise_percent_corrected`` beside it
(with ``growth_noise_mm``); the held-out benchmark season's numbers are in BENCHMARKS.md.

Pure numpy/pandas.
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass

import numpy as np
import pandas as pd

#: Fewest residual degrees of freedom (``Σ (k − p)`` over tracks measured on ``k >= 3`` days) for
#: a noise estimate: below it the estimate's own relative error exceeds about 15 %.
MIN_NOISE_DOF = 20
#: Fewest growths a day pair needs for a corrected abscise percent (a distribution of fewer is
#: not worth deconvolving).
MIN_GROWTHS_FOR_CORRECTION = 10
#: Grid of the true-growth distribution: this many points per noise std, at most ``MAX_GRID``,
#: spanning the measured growths and three noise stds beyond them.
GRID_PER_SIGMA = 10
MAX_GRID = 1000
#: EM iterations of the maximum-likelihood estimate at most, and the relative gain in
#: log-likelihood per iteration below which it stops.
EM_ITERATIONS = 2000
EM_TOLERANCE = 1e-9


@dataclass(frozen=True)
class SizeNoise:
    """The std of one size measurement's independent error and how many degrees of freedom it
    rests on (:func:`size_noise`)."""

    sigma_mm: float
    dof: int


def size_noise(sizes: pd.DataFrame, min_dof: int = MIN_NOISE_DOF) -> SizeNoise | None:
    """Std of the day-to-day error of one size measurement, from tracks seen on >= 3 days.

    Args:
        sizes: one row per measured (track, day), columns ``track_id``, ``day`` (dates) and
            ``diameter_mm`` (finite); one source.
        min_dof: fewest residual degrees of freedom for an estimate.

    Returns:
        The pooled residual std of a line (three days) or parabola (four or more) per track
        (module docstring), or ``None`` when the tracks with three or more days give fewer than
        ``min_dof`` degrees of freedom.
    """
    rss, dof = 0.0, 0
    for _, track in sizes.groupby("track_id", sort=False):
        k = len(track)
        days = np.array([_ordinal(d) for d in track["day"]], dtype=float)
        n_days = np.unique(days).size
        if k < 3 or n_days < 2:
            continue
        degree = 1 if n_days < 4 else 2  # a parabola takes up growth that slows or speeds up
        y = track["diameter_mm"].to_numpy(dtype=float)
        t = days - days.mean()
        design = np.column_stack([t**p for p in range(degree + 1)])
        coef, *_ = np.linalg.lstsq(design, y, rcond=None)
        rss += float(np.sum((y - design @ coef) ** 2))
        dof += k - degree - 1
    if dof < max(1, min_dof):
        return None
    return SizeNoise(math.sqrt(rss / dof), dof)


def growth_noise(noise: SizeNoise | None) -> float | None:
    """The std of a growth's noise (the difference of two independent size errors), mm."""
    return None if noise is None else math.sqrt(2.0) * noise.sigma_mm


def true_growth_distribution(growths: np.ndarray, sigma_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """The maximum-likelihood distribution of true growths given ``growths`` = true + N(0, σ²).

    Returns ``(grid, weights)``: grid points (mm, increasing) and their probabilities (sum 1).
    EM from uniform weights (:data:`EM_ITERATIONS`, :data:`EM_TOLERANCE`); the grid has
    :data:`GRID_PER_SIGMA` points per σ over the growths' range widened by 3 σ each side (at most
    :data:`MAX_GRID`; a σ finer than the grid is widened to one step), and the growths are
    counted at their nearest grid point.

    Raises:
        ValueError: no growths, a non-finite growth, or ``sigma_mm`` negative or not finite.
    """
    g = np.asarray(growths, dtype=float)
    if g.size == 0 or not np.isfinite(g).all():
        raise ValueError("true_growth_distribution needs finite growths")
    if not (math.isfinite(sigma_mm) and sigma_mm >= 0):
        raise ValueError(f"sigma_mm must be a number >= 0 (got {sigma_mm!r})")
    lo, hi = float(g.min()) - 3 * sigma_mm, float(g.max()) + 3 * sigma_mm
    if hi == lo:  # one value and no noise
        return np.array([lo]), np.array([1.0])
    per_sigma = (hi - lo) / sigma_mm * GRID_PER_SIGMA if sigma_mm > 0 else math.inf
    n_grid = MAX_GRID if math.isinf(per_sigma) else min(MAX_GRID, int(math.ceil(per_sigma)) + 1)
    grid = np.linspace(lo, hi, n_grid)
    step = float(grid[1] - grid[0])
    # a noise finer than the grid (nearly exact sizes, or none): as wide as one grid step, which
    # keeps every growth's likelihood above zero and leaves the estimate the growths' own
    # distribution
    width = max(sigma_mm, step)
    # the growths counted per grid point (each moved at most half a step, a twentieth of the
    # noise): the work per EM iteration is then bounded by the grid, not by the season's size
    at, counts = np.unique(np.clip(np.round((g - lo) / step), 0, n_grid - 1).astype(int), return_counts=True)
    like = np.exp(-0.5 * ((grid[at][:, None] - grid[None, :]) / width) ** 2)
    counts = counts.astype(float)
    w = np.full(n_grid, 1.0 / n_grid)
    previous = -math.inf
    for _ in range(EM_ITERATIONS):
        mix = like @ w
        loglik = float(counts @ np.log(mix))
        if loglik - previous <= EM_TOLERANCE * abs(loglik):
            break
        previous = loglik
        w = w * (like.T @ (counts / mix)) / g.size
    return grid, w / w.sum()


def corrected_abscise_percent(
    growths: np.ndarray, sigma_mm: float | None, top_percent: float, abscise_fraction: float
) -> float | None:
    """Greene's abscise percent on the true-growth distribution (module docstring), or ``None``
    without a noise estimate or with fewer than :data:`MIN_GROWTHS_FOR_CORRECTION` growths.

    Args:
        growths: the kept (not outlier) growths of one day pair, mm.
        sigma_mm: the std of a growth's noise (:func:`growth_noise`).
        top_percent, abscise_fraction: Greene's rule (the model's ``TOP_PERCENT`` and
            ``ABSCISE_FRACTION``).
    """
    g = np.asarray(growths, dtype=float)
    if sigma_mm is None or g.size < MIN_GROWTHS_FOR_CORRECTION:
        return None
    grid, w = true_growth_distribution(g, sigma_mm)
    cdf = np.cumsum(w)
    mfg = float(grid[min(int(np.searchsorted(cdf, 1.0 - top_percent / 200.0)), grid.size - 1)])
    return 100.0 * float(w[grid < abscise_fraction * mfg].sum())


def _ordinal(day: object) -> int:
    if isinstance(day, dt.datetime):
        return day.date().toordinal()
    if isinstance(day, dt.date):
        return day.toordinal()
    return pd.Timestamp(day).date().toordinal()
