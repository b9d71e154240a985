"""The abscise percent's sampling interval (``growth.model.abscise_interval``; growth_summary's
``abscise_percent_low`` / ``abscise_percent_high``)."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pandas as pd
import pytest

from smallcrop_pipelines.growth import SUMMARY_COLUMNS, abscise_interval, growth_tables, pair_statistics
from smallcrop_pipelines.growth.model import MIN_GROWTHS_FOR_INTERVAL

D1, D2 = dt.date(2021, 5, 18), dt.date(2021, 5, 21)


def block(rng: np.random.Generator, n: int) -> np.ndarray:
    """Growths (mm) of ``n`` fruitlets of one block: 80 % normal growers, 20 % slow ones."""
    slow = rng.random(n) < 0.2
    return np.where(slow, rng.normal(0.5, 0.3, n), rng.normal(2.0, 0.4, n))


def percent(growths: np.ndarray) -> float:
    outlier, _, abscise = pair_statistics(growths)
    return 100.0 * abscise.sum() / (~outlier).sum()


def test_interval_covers_the_blocks_percent_about_as_often_as_it_says():
    rng = np.random.default_rng(3)
    population = percent(block(rng, 200_000))  # the block's own percent (~20 %)
    assert 15.0 < population < 25.0
    hits, widths = 0, []
    trials = 100
    for _ in range(trials):
        low, high = abscise_interval(block(rng, 80), resamples=400, seed=int(rng.integers(1 << 30)))
        hits += low <= population <= high
        widths.append(high - low)
    # 90 % nominal; 100 trials: binomial std 3 points; the bootstrap of a quantile-based rule runs
    # a little under or over
    assert 0.8 <= hits / trials <= 0.98
    # as wide as sampling 80 fruitlets makes it: the binomial 90 % interval alone is ±7.7 points (p 23 %)
    assert 12.0 < float(np.mean(widths)) < 30.0


def test_more_fruitlets_narrower_interval():
    rng = np.random.default_rng(5)
    few = abscise_interval(block(rng, 50))
    many = abscise_interval(block(rng, 800))
    assert (many[1] - many[0]) < 0.5 * (few[1] - few[0])  # √16 = 4 times narrower expected


def test_deterministic_and_independent_of_row_order():
    g = block(np.random.default_rng(7), 60)
    first = abscise_interval(g)
    assert abscise_interval(g) == first
    assert abscise_interval(np.random.default_rng(1).permutation(g)) == first
    assert abscise_interval(list(g)) == first
    assert first[0] <= percent(g) <= first[1]


def test_too_few_growths_and_bad_arguments():
    assert abscise_interval(np.arange(MIN_GROWTHS_FOR_INTERVAL - 1, dtype=float)) is None
    assert abscise_interval(np.arange(MIN_GROWTHS_FOR_INTERVAL, dtype=float)) is not None
    with pytest.raises(ValueError, match="level"):
        abscise_interval(np.ones(20), level=1.0)
    with pytest.raises(ValueError, match="resamples"):
        abscise_interval(np.ones(20), resamples=0)


def test_growth_summary_carries_the_interval():
    rng = np.random.default_rng(11)

    def season(n: int) -> pd.DataFrame:
        rows = []
        for i, g in enumerate(block(rng, n)):
            rows += [(f"1/{i}", 1, D1, 8.0), (f"1/{i}", 1, D2, 8.0 + g)]
        return pd.DataFrame(rows, columns=["track_id", "tag_id", "day", "diameter_mm"])

    growth, summary = growth_tables(season(70), "vision")
    assert list(summary.columns) == list(SUMMARY_COLUMNS)
    row = summary.iloc[0]
    present = growth["growth_mm"].dropna().to_numpy(dtype=float)
    assert (row["abscise_percent_low"], row["abscise_percent_high"]) == abscise_interval(present)
    assert row["abscise_percent_low"] <= row["abscise_percent"] <= row["abscise_percent_high"]
    small = growth_tables(season(MIN_GROWTHS_FOR_INTERVAL - 1), "vision")[1].iloc[0]
    assert pd.isna(small["abscise_percent_low"]) and pd.isna(small["abscise_percent_high"])
    assert pd.notna(small["abscise_percent"])
