"""Simulated hand-caliper spreadsheets (CONTRACTS.md §7 ``run calipers`` input), for the demo and tests.

A deliberately simple season: each tagged cluster holds a few fruitlets of 4–7 mm on the first
day; each fruit grows at its own constant rate (mm/day), drawn from a mix of normal growers and
slow growers (the fruit that will drop); slow growers vanish (abscise) after the second day with
some probability; each reading carries caliper noise. The fruitlet season simulator of the
fruitlet pipeline (issue 3) replaces this with rendered captures; this module only feeds the
growth model with plausible numbers whose truth is known (``truth`` rows returned beside them).
"""

from __future__ import annotations

import csv
import datetime as dt
from pathlib import Path

import numpy as np

# Growth rates of apple fruitlets over the thinning window are of the order of 0.2–0.5 mm/day
# for persisting fruit and near zero for fruit that will drop (thesis §5.1, Fig. 5.14).
NORMAL_RATE_MM_PER_DAY = (0.35, 0.08)  # mean, std
SLOW_RATE_MM_PER_DAY = (0.06, 0.03)
CALIPER_NOISE_MM = 0.1


def simulate_caliper_season(
    path: str | Path,
    *,
    seed: int,
    n_tags: int = 6,
    fruit_per_tag: tuple[int, int] = (3, 6),
    days: tuple[dt.date, ...] = (dt.date(2024, 5, 6), dt.date(2024, 5, 9), dt.date(2024, 5, 13)),
    slow_share: float = 0.3,
    drop_probability: float = 0.6,
) -> list[dict[str, object]]:
    """Write a caliper CSV (``day, tag_id, fruit, diameter_mm``) and return the truth per fruit.

    Returns:
        One dict per fruit: ``tag_id, fruit, rate_mm_per_day, slow, dropped_after`` (the last
        day it was measured).
    """
    rng = np.random.default_rng(seed)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    truth: list[dict[str, object]] = []
    with path.open("w", newline="", encoding="utf-8") as fh:
        writer = csv.writer(fh)
        writer.writerow(["day", "tag_id", "fruit", "diameter_mm"])
        for tag_id in rng.choice(587, size=n_tags, replace=False).tolist():  # tag36h11 has 587 ids
            for k in range(int(rng.integers(fruit_per_tag[0], fruit_per_tag[1] + 1))):
                slow = bool(rng.random() < slow_share)
                mean, std = SLOW_RATE_MM_PER_DAY if slow else NORMAL_RATE_MM_PER_DAY
                rate = max(0.0, float(rng.normal(mean, std)))
                start_mm = float(rng.uniform(4.0, 7.0))
                last = len(days) - 1
                if slow and len(days) > 2 and rng.random() < drop_probability:
                    last = 1
                for day in days[: last + 1]:
                    true_mm = start_mm + rate * (day - days[0]).days
                    reading = true_mm + float(rng.normal(0.0, CALIPER_NOISE_MM))
                    writer.writerow([day.isoformat(), tag_id, f"f{k}", f"{reading:.2f}"])
                truth.append(
                    {"tag_id": tag_id, "fruit": f"f{k}", "rate_mm_per_day": rate, "slow": slow,
                     "dropped_after": days[last].isoformat()}
                )  # fmt: skip
    return truth
