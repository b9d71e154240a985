"""Growth: the Fruitlet Growth Model (Greene et al.) on tracked fruitlet diameters. Pure code, no Dagster.

- :mod:`~smallcrop_pipelines.growth.model`: :func:`fruitlet_growth` (rows of table
  ``fruitlet_growth``: every fruitlet over every pair of capture days) and :func:`growth_summary`
  (rows of ``growth_summary``: counts, MFG, abscise percent), CONTRACTS.md §6.
- :mod:`~smallcrop_pipelines.growth.calipers`: :func:`read_caliper_csv`, the hand-caliper CSV of
  ``smallcrop run calipers`` (CONTRACTS.md §7) as measurements for the model.

Vision and caliper measurements go through the same model; only ``source`` differs
(``"vision"`` / ``"caliper"``).
"""

from __future__ import annotations

from smallcrop_pipelines.growth.calipers import (
    CALIPER_COLUMNS,
    CALIPER_SOURCE,
    MAX_DIAMETER_MM,
    read_caliper_csv,
)
from smallcrop_pipelines.growth.model import (
    ABSCISE_FRACTION,
    GROWTH_COLUMNS,
    MEASUREMENT_COLUMNS,
    MIN_GROWTHS_FOR_OUTLIERS,
    SUMMARY_COLUMNS,
    TOP_PERCENT,
    Z_THRESHOLD,
    abscise_interval,
    fruitlet_growth,
    growth_summary,
    growth_tables,
    median_fastest_growth,
    outlier_mask,
    pair_statistics,
    top_count,
)

#: The ``source`` value of growth rows made from computer-vision tracks (CONTRACTS.md §7).
VISION_SOURCE = "vision"
#: Every source of the growth tables, in the order the report shows them (vision first, as CVSP
#: in the thesis).
SOURCES: tuple[str, ...] = (VISION_SOURCE, CALIPER_SOURCE)

__all__ = [
    "ABSCISE_FRACTION",
    "CALIPER_COLUMNS",
    "CALIPER_SOURCE",
    "GROWTH_COLUMNS",
    "MAX_DIAMETER_MM",
    "MEASUREMENT_COLUMNS",
    "MIN_GROWTHS_FOR_OUTLIERS",
    "SOURCES",
    "SUMMARY_COLUMNS",
    "TOP_PERCENT",
    "VISION_SOURCE",
    "Z_THRESHOLD",
    "abscise_interval",
    "fruitlet_growth",
    "growth_summary",
    "growth_tables",
    "median_fastest_growth",
    "outlier_mask",
    "pair_statistics",
    "read_caliper_csv",
    "top_count",
]
