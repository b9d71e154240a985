"""The growth model's noise estimate and the noise-corrected abscise percent, on synthetic seasons
whose true growths and noise are known (seeded; no simulator)."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pandas as pd
import pytest

from smallcrop_pipelines.growth import growth_tables
from smallcrop_pipelines.growth.model import ABSCISE_FRACTION, TOP_PERCENT, pair_statistics
from smallcrop_pipelines.growth.noise import (
    MIN_GROWTHS_FOR_CORRECTION,
    corrected_abscise_percent,
    growth_noise,
    size_noise,
    true_growth_distribution,
)

DAYS = [dt.date(2021, 5, 18), dt.date(2021, 5, 21), dt.date(2021, 5, 23), dt.date(2021, 5, 25)]


def season(
    rng: np.random.Generator, n: int, sigma_mm: float, days=DAYS, slow_share: float = 0.15, bend: float = 0.0
):
    """``n`` fruitlets of one tag: a ``slow_share`` growing at 0.02–0.08 mm a day, the rest at
    0.3–0.6, each rate falling by the share ``bend`` of itself per week (0: linear growth); each
    with an error shared by all its days (std 0.3 mm, a fruit's own shape) and one of std
    ``sigma_mm`` per day. Returns (measurements, initial rates in mm a day)."""
    slow = rng.random(n) < slow_share
    rate = np.where(slow, rng.uniform(0.02, 0.08, n), rng.uniform(0.3, 0.6, n))
    start = rng.uniform(5.0, 7.0, n)
    shared = rng.normal(0.0, 0.3, n)
    rows = []
    for i in range(n):
        for day in days:
            t = (day - days[0]).days
            size = start[i] + rate[i] * (t - bend * t * t / 14.0) + shared[i] + rng.normal(0.0, sigma_mm)
            rows.append((f"3/{i}", 3, day, size))
    return pd.DataFrame(rows, columns=["track_id", "tag_id", "day", "diameter_mm"]), rate


def greene_percent(growths: np.ndarray) -> float:
    outlier, _, abscise = pair_statistics(growths)
    return 100.0 * float(abscise[~outlier].mean())


def test_size_noise_recovers_the_independent_error_not_the_shared_one():
    rng = np.random.default_rng(11)
    measurements, _ = season(rng, 300, 0.12)
    noise = size_noise(measurements)
    assert noise is not None and noise.dof == 300 * (len(DAYS) - 3)  # a parabola per track of 4 days
    assert noise.sigma_mm == pytest.approx(0.12, rel=0.1)  # the 0.3 mm shared error is not in it
    assert growth_noise(noise) == pytest.approx(np.sqrt(2) * noise.sigma_mm)


@pytest.mark.parametrize("bend", [0.3, 0.6])
def test_growth_that_slows_is_not_taken_for_noise(bend):
    """Rates falling by 30 % or 60 % over the week: a parabola through four days absorbs the bend
    (a straight line would read it as noise: +15 % and +55 % on these seasons)."""
    rng = np.random.default_rng(21)
    measurements, _ = season(rng, 300, 0.12, bend=bend)
    noise = size_noise(measurements)
    assert noise is not None and noise.dof == 300 * (len(DAYS) - 3)
    assert noise.sigma_mm == pytest.approx(0.12, rel=0.1)


def test_no_noise_estimate_from_two_days_or_too_few_tracks():
    rng = np.random.default_rng(12)
    two_days, _ = season(rng, 100, 0.1, days=DAYS[:2])
    assert size_noise(two_days) is None
    few, _ = season(rng, 5, 0.1, days=DAYS[:3])  # 5 degrees of freedom
    assert size_noise(few) is None
    assert size_noise(few, min_dof=5) is not None
    assert growth_noise(None) is None


def test_correction_takes_the_noise_out_of_short_intervals():
    """Two days apart a 0.2 mm growth noise pushes normal growers under half the MFG; the
    corrected percent is much nearer the true one over many seasons, and not biased upward."""
    errors_greene, errors_corrected = [], []
    for seed in range(12):
        rng = np.random.default_rng(100 + seed)
        measurements, rate = season(rng, 120, 0.14)
        _, summary = growth_tables(measurements, "vision")
        row = summary[(summary["start_day"] == DAYS[1]) & (summary["end_day"] == DAYS[2])].iloc[0]
        truth = greene_percent(rate * 2.0)
        errors_greene.append(float(row["abscise_percent"]) - truth)
        errors_corrected.append(float(row["abscise_percent_corrected"]) - truth)
        assert row["growth_noise_mm"] == pytest.approx(np.sqrt(2) * 0.14, rel=0.2)  # 120 dof: ±6.5 % s.e.
    greene, corrected = np.array(errors_greene), np.array(errors_corrected)
    assert greene.mean() > 5.0  # the bias being corrected is real in this setting
    assert np.abs(corrected).mean() < 0.5 * np.abs(greene).mean()
    assert abs(corrected.mean()) < 3.0


def test_negligible_noise_leaves_greenes_percent():
    rng = np.random.default_rng(13)
    growths = np.concatenate([rng.uniform(0.0, 0.3, 15), rng.uniform(1.0, 2.0, 85)])
    percent = corrected_abscise_percent(growths, 1e-6, TOP_PERCENT, ABSCISE_FRACTION)
    assert percent == pytest.approx(greene_percent(growths), abs=1.0)


def test_distribution_is_a_probability_over_the_growths_range():
    g = np.array([0.1, 0.2, 1.0, 1.1, 1.2, 1.3])
    grid, w = true_growth_distribution(g, 0.1)
    assert np.all(np.diff(grid) > 0) and w.sum() == pytest.approx(1.0) and np.all(w >= 0)
    assert grid[0] <= g.min() - 0.29 and grid[-1] >= g.max() + 0.29
    # the mass sits near the growths, not in the margins
    assert w[(grid > 0.0) & (grid < 1.4)].sum() > 0.99


def test_no_correction_without_noise_or_with_few_growths():
    g = np.linspace(0.5, 2.0, MIN_GROWTHS_FOR_CORRECTION)
    assert corrected_abscise_percent(g, None, TOP_PERCENT, ABSCISE_FRACTION) is None
    assert corrected_abscise_percent(g[:-1], 0.1, TOP_PERCENT, ABSCISE_FRACTION) is None
    assert corrected_abscise_percent(g, 0.1, TOP_PERCENT, ABSCISE_FRACTION) is not None


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="finite"):
        true_growth_distribution(np.array([]), 0.1)
    with pytest.raises(ValueError, match="finite"):
        true_growth_distribution(np.array([1.0, np.nan]), 0.1)
    with pytest.raises(ValueError, match=">= 0"):
        true_growth_distribution(np.array([1.0, 2.0]), -0.1)


def test_summary_columns_null_on_a_two_day_season_and_per_source():
    rng = np.random.default_rng(14)
    two, _ = season(rng, 60, 0.1, days=DAYS[:2])
    _, summary = growth_tables(two, "caliper")
    assert summary["growth_noise_mm"].isna().all() and summary["abscise_percent_corrected"].isna().all()
    four, _ = season(rng, 60, 0.1)
    _, summary = growth_tables(four, "vision")
    assert summary["growth_noise_mm"].notna().all() and summary["abscise_percent_corrected"].notna().all()
    assert summary["growth_noise_mm"].nunique() == 1  # one estimate per source and season


def test_a_large_season_is_recovered_within_a_point_or_so():
    """4000 growths (a grower's block), 15 % slow growers, a 0.2 mm growth noise: Greene's rule on
    the measured growths is ~13 points high, the corrected percent within 1.5 of the true one."""
    for seed in range(3):
        rng = np.random.default_rng(seed)
        slow = rng.random(4000) < 0.15
        true = np.where(slow, rng.uniform(0.04, 0.16, 4000), rng.uniform(0.6, 1.2, 4000))
        measured = true + rng.normal(0.0, 0.2, 4000)
        outlier, _, _ = pair_statistics(measured)
        corrected = corrected_abscise_percent(measured[~outlier], 0.2, TOP_PERCENT, ABSCISE_FRACTION)
        assert greene_percent(measured) - greene_percent(true) > 10.0
        assert corrected == pytest.approx(greene_percent(true), abs=1.5)


def test_exact_sizes_give_greenes_percent_as_the_corrected_one():
    """Sizes exactly on a line per fruit (made-up or rounded-off data): a noise of (nearly) zero,
    and the corrected percent is the rule's own — also for a noise of exactly zero."""
    rows = []
    for i in range(30):  # growth i/10 mm a day: rates 0.0 .. 2.9
        rows += [(f"2/{i}", 2, day, 10.0 + 0.1 * i * (day - DAYS[0]).days) for day in DAYS]
    measurements = pd.DataFrame(rows, columns=["track_id", "tag_id", "day", "diameter_mm"])
    _, summary = growth_tables(measurements, "caliper")
    assert summary["growth_noise_mm"].tolist() == pytest.approx([0.0] * len(summary), abs=1e-9)
    assert summary["abscise_percent_corrected"].tolist() == pytest.approx(
        summary["abscise_percent"].tolist(), abs=100 / 30
    )
    growths = 0.1 * np.arange(30) * 3.0
    assert corrected_abscise_percent(growths, 0.0, TOP_PERCENT, ABSCISE_FRACTION) == pytest.approx(
        greene_percent(growths), abs=100 / 30
    )
    assert corrected_abscise_percent(np.full(12, 0.8), 0.0, TOP_PERCENT, ABSCISE_FRACTION) == 0.0


def test_a_configured_noise_stands_in_only_where_the_season_gives_none():
    """``growth_summary(fallback_noise=...)``: a two-day season takes the configured noise (and
    says so); a four-day season keeps its own estimate; another source's setting changes nothing."""
    from smallcrop_pipelines.growth import fruitlet_growth, growth_summary
    from smallcrop_pipelines.growth.model import NOISE_FROM_CONFIGURED, NOISE_FROM_SEASON

    rng = np.random.default_rng(21)
    two, _ = season(rng, 80, 0.14, days=DAYS[:2])
    growth = fruitlet_growth(two, "vision")
    plain = growth_summary(growth)
    assert plain["growth_noise_from"].isna().all() and plain["abscise_percent_corrected"].isna().all()
    configured = growth_summary(growth, {"vision": 0.2})
    row = configured.iloc[0]
    assert row["growth_noise_mm"] == 0.2 and row["growth_noise_from"] == NOISE_FROM_CONFIGURED
    present = growth["growth_mm"].dropna().to_numpy(float)
    outlier, _, _ = pair_statistics(present)
    assert row["abscise_percent_corrected"] == pytest.approx(
        corrected_abscise_percent(present[~outlier], 0.2, TOP_PERCENT, ABSCISE_FRACTION)
    )
    assert row["abscise_percent_corrected"] < row["abscise_percent"]  # noise took normal growers under
    for column in ("abscise_percent", "mfg_mm", "abscise_percent_low", "abscise_percent_high"):
        assert configured[column].equals(plain[column])  # nothing else moves
    assert growth_summary(growth, {"caliper": 0.2})["growth_noise_from"].isna().all()

    four = fruitlet_growth(season(rng, 80, 0.14)[0], "vision")
    own = growth_summary(four)
    with_setting = growth_summary(four, {"vision": 0.9})
    assert (with_setting["growth_noise_from"] == NOISE_FROM_SEASON).all()
    assert with_setting["growth_noise_mm"].equals(own["growth_noise_mm"])
    for bad in (-0.1, float("nan"), float("inf"), "0.2", True):
        with pytest.raises(ValueError, match="fallback_noise"):
            growth_summary(growth, {"vision": bad})
