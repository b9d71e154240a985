"""The Fruitlet Growth Model (Greene et al.; thesis §5.1, §5.3.2, §5.3.4; CONTRACTS.md §6).

Two steps, each a pure function of a :class:`pandas.DataFrame`:

1. :func:`fruitlet_growth` — from diameters per tracked fruitlet and day to one row per
   fruitlet and pair of capture days ``start_day < end_day`` (every pair of the season, not
   only consecutive days), with the growth ``end_mm - start_mm`` and whether the fruitlet is
   predicted to abscise. Rows of table ``fruitlet_growth``.
2. :func:`growth_summary` — from those rows to one row per (source, start_day, end_day): the
   counts, ``mfg_mm`` and ``abscise_percent``. Rows of table ``growth_summary``.

The rules, per day pair (and per source), on the growths of the fruitlets measured on both days:

- **Missing.** A fruitlet measured on ``start_day`` but not on ``end_day`` (not found, or
  abscised) keeps its row with ``end_mm``, ``growth_mm`` and ``predicted_abscise`` NULL and is
  counted in ``n_missing`` only. A fruitlet not measured on ``start_day`` has no row.
- **Outliers** (thesis §5.3.2 and §5.3.4: "outliers are removed ... using a Z-score threshold of
  3"; CONTRACTS.md §6 pins the details): when there are at least 3 growths, those with
  ``|g - mean| / std > 3`` (mean and *population* standard deviation, ``ddof=0``, of all that
  pair's growths; one pass, not iterated) are outliers. With fewer than 3 growths, or a standard
  deviation of 0, there are none. Outliers are left out of ``mfg_mm``, ``abscise_percent`` and
  ``n_fruitlets`` and counted in ``n_outliers``. (With the population standard deviation no
  value of ``n`` growths can have ``|z| > sqrt(n - 1)``, so a day pair needs at least 11 growths
  for any outlier; the "at least 3" guard never changes a result and is kept as the contract
  states it.)
- **MFG** (thesis Table 5.3: "the median of the growth rates of the top 15% fastest growing
  fruitlets"): the median of the largest ``max(1, ceil(0.15 n))`` kept growths, ``n`` the number
  kept (:func:`top_count`; computed in integers, ``ceil(15 n / 100)``, so that the 15 % boundary
  is exact for every ``n``: 20 gives 3, 7 gives 2, 6 gives 1).
- **Abscise** (thesis §5.1: "fruitlets with growth rates less than 50% of the fastest growing
  fruits are predicted to abscise"): a kept fruitlet whose growth is *strictly* below
  ``0.5 * mfg_mm``. A fruitlet that shrank (negative growth) is kept like any other and, with a
  positive MFG, predicted to abscise. The rule is applied literally when ``mfg_mm <= 0`` too
  (a season in which the fastest fruitlets shrank; no special case). ``abscise_percent`` is
  ``100 * (kept fruitlets predicted to abscise) / n_fruitlets``.
- A pair with no fruitlet measured on both days has ``n_fruitlets = 0`` and ``mfg_mm`` and
  ``abscise_percent`` NULL.

Per fruitlet, ``predicted_abscise`` is exactly the flag the summary counts: ``True``/``False`` for
kept growths, NULL for missing fruitlets *and for outliers* (the thesis leaves outliers out of
the prediction altogether, so they get none). The extra column ``outlier`` (BOOLEAN; the contract
welcomes more columns) says which growths were left out: ``True``/``False`` for every growth, NULL
where there is no growth. :func:`growth_summary` recomputes everything from ``growth_mm`` with the
same code, so the flags and the summary agree by construction, also on rows read back from the
table store.

``growth_summary`` carries two more columns beside the contract's: ``growth_noise_mm``, the std of
a growth's measurement noise estimated from the season's own tracks, and
``abscise_percent_corrected``, Greene's rule with that noise taken out
(:mod:`~smallcrop_pipelines.growth.noise`; NULL where there is no estimate, e.g. a season of two
capture days, unless a noise measured on another season is configured for the source: then
``growth_noise_from`` says ``configured`` instead of ``season``). ``abscise_percent`` itself is
the rule on the measured growths, as the contract and the thesis define it.

And two more, ``abscise_percent_low`` and ``abscise_percent_high``: a 90 % interval for
``abscise_percent`` from the sampling of fruitlets alone (:func:`abscise_interval`; a bootstrap over
the pair's fruitlets, each resample through all the rules above). A grower samples some fruitlets
of a block; the interval says how far another sample of as many fruitlets of the same block could
put the percentage. It is wide for the samples of a few dozen fruitlets that one capture per
cluster sizes (about ±9 points at 60 fruitlets and 15 %), and it does not cover measurement noise
(which moves the percentage up over short intervals: :mod:`~smallcrop_pipelines.growth.noise`) nor
a sample that is not a random one of the block's fruitlets.

Output types (for :func:`~smallcrop_pipelines.storage.schema.validate_rows` and DuckDB): day
columns hold :class:`datetime.date` (``object`` dtype), integers ``int64``, nullable doubles
``Float64`` and booleans ``boolean`` (``pd.NA`` for NULL), text ``str``.

Pure pandas/numpy: no Dagster, no Open3D.
"""

from __future__ import annotations

import datetime as dt
import math
import numbers
from collections.abc import Iterable, Mapping

import numpy as np
import pandas as pd

from smallcrop_pipelines.growth.noise import corrected_abscise_percent, growth_noise, size_noise
from smallcrop_pipelines.storage.schema import TABLES

#: Growths with a Z-score magnitude above this are outliers (thesis §5.3.2, §5.3.4).
Z_THRESHOLD = 3.0
#: The Z-score rule applies only to a day pair with at least this many growths (CONTRACTS.md §6).
MIN_GROWTHS_FOR_OUTLIERS = 3
#: The MFG is the median growth of the fastest-growing ``TOP_PERCENT`` % (thesis Table 5.3).
TOP_PERCENT = 15
#: A fruitlet growing at less than this fraction of the MFG is predicted to abscise (thesis §5.1).
ABSCISE_FRACTION = 0.5

#: Columns of :func:`fruitlet_growth`'s frame: the contract's (CONTRACTS.md §6, from the one
#: registry in :mod:`smallcrop_pipelines.storage.schema`), then ``outlier``.
GROWTH_COLUMNS: tuple[str, ...] = (*TABLES["fruitlet_growth"], "outlier")
#: Columns of :func:`growth_summary`'s frame: the contract's, in its order, then the noise-corrected
#: abscise percent and the noise it corrects for (:mod:`~smallcrop_pipelines.growth.noise`), the
#: sampling interval of the abscise percent (:func:`abscise_interval`), and where the noise came from.
SUMMARY_COLUMNS: tuple[str, ...] = (
    *TABLES["growth_summary"],
    "growth_noise_mm",
    "abscise_percent_corrected",
    "abscise_percent_low",
    "abscise_percent_high",
    "growth_noise_from",
)
#: ``growth_noise_from``: the noise was estimated from the season's own tracks, or came from the
#: configuration (a season that gives no estimate; :func:`growth_summary`'s ``fallback_noise``).
NOISE_FROM_SEASON = "season"
NOISE_FROM_CONFIGURED = "configured"
#: The abscise percent's sampling interval (:func:`abscise_interval`): its coverage, the bootstrap
#: resamples it is taken from, their random seed (fixed: a re-run gives the same interval), and the
#: fewest growths a day pair needs for one.
INTERVAL_LEVEL = 0.9
BOOTSTRAP_RESAMPLES = 1000
BOOTSTRAP_SEED = 0
MIN_GROWTHS_FOR_INTERVAL = 10
#: Growths per batch of bootstrap resamples (rows × growths; bounds the memory of one batch).
RESAMPLE_BATCH = 1_000_000
#: The columns :func:`fruitlet_growth` needs in its input (more are ignored).
MEASUREMENT_COLUMNS: tuple[str, ...] = ("track_id", "tag_id", "day", "diameter_mm")


# --------------------------------------------------------------------------------------------
# The rules on one day pair's growths


def top_count(n: int) -> int:
    """How many of ``n`` growths make the fastest-growing 15 %: ``max(1, ceil(0.15 n))``; 0 for 0.

    Integer arithmetic (``ceil(15 n / 100)``), so exact for every ``n`` by construction rather
    than by the luck of floating-point rounding of ``0.15 * n`` at multiples of 20.

    Raises:
        ValueError: ``n`` negative or not an integer.
    """
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 0:
        raise ValueError(f"n must be a non-negative integer (got {n!r})")
    n = int(n)
    if n == 0:
        return 0
    return max(1, -(-TOP_PERCENT * n // 100))


def outlier_mask(growths: Iterable[float]) -> np.ndarray:
    """Which growths are outliers: ``|g - mean| / std > 3`` (population std), given >= 3 growths.

    Fewer than :data:`MIN_GROWTHS_FOR_OUTLIERS` growths, or a standard deviation of 0: none.

    Args:
        growths: finite growths (mm) of one day pair.

    Returns:
        A boolean array, one entry per growth.
    """
    return _outlier_rows(_as_growths(growths)[None, :])[0]


def median_fastest_growth(kept: Iterable[float]) -> float | None:
    """The MFG: the median of the largest :func:`top_count` growths; ``None`` for no growths."""
    g = np.sort(_as_growths(kept))
    mfg = float(_mfg_rows(g[None, :], np.array([len(g)]))[0])
    return None if math.isnan(mfg) else mfg


def pair_statistics(growths: Iterable[float]) -> tuple[np.ndarray, float | None, np.ndarray]:
    """All the rules on one day pair's growths.

    Args:
        growths: the finite growths (mm) of the fruitlets measured on both days.

    Returns:
        ``(outlier, mfg_mm, abscise)``: the outlier mask; the MFG of the kept growths (``None``
        when none is kept); and per growth whether it is predicted to abscise (``False`` for
        outliers, which the caller reports as NULL).
    """
    outlier, mfg, abscise = _rules(_as_growths(growths)[None, :])
    return outlier[0], (None if math.isnan(mfg[0]) else float(mfg[0])), abscise[0]


def _as_growths(values: Iterable[float]) -> np.ndarray:
    return np.asarray(list(values) if not isinstance(values, np.ndarray) else values, dtype=float)


# The rules on many sets of growths at once, one set per row (all of one length): the one
# implementation behind the functions above and the bootstrap of :func:`abscise_interval`.


def _outlier_rows(g: np.ndarray) -> np.ndarray:
    """(B, n) growths -> (B, n) outlier mask (:func:`outlier_mask`, per row)."""
    if g.shape[1] < MIN_GROWTHS_FOR_OUTLIERS:
        return np.zeros(g.shape, dtype=bool)
    std = np.std(g, axis=1, ddof=0, keepdims=True)
    usable = (std != 0.0) & np.isfinite(std)
    with np.errstate(divide="ignore", invalid="ignore"):
        return usable & (np.abs(g - np.mean(g, axis=1, keepdims=True)) / std > Z_THRESHOLD)


def _mfg_rows(ascending: np.ndarray, n_kept: np.ndarray) -> np.ndarray:
    """(B, n) rows sorted ascending whose last ``n_kept[b]`` entries are the kept growths ->
    (B,) MFG (:func:`median_fastest_growth`; NaN for a row without kept growths)."""
    n = ascending.shape[1]
    if n == 0:
        return np.full(len(ascending), np.nan)
    k = np.where(n_kept > 0, np.maximum(1, -(-TOP_PERCENT * n_kept // 100)), 0)  # top_count, per row
    rows = np.arange(len(ascending))
    lo = np.clip(n - k + (k - 1) // 2, 0, n - 1)  # the middle one or two of the last k
    hi = np.clip(n - k + k // 2, 0, n - 1)
    mfg = (ascending[rows, lo] + ascending[rows, hi]) / 2.0
    return np.where(k > 0, mfg, np.nan)


def _rules(g: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(B, n) growths -> ``(outlier (B, n), mfg (B,), abscise (B, n))``: :func:`pair_statistics`
    per row (MFG NaN where no growth is kept)."""
    outlier = _outlier_rows(g)
    ascending = np.sort(np.where(outlier, -np.inf, g), axis=1)  # outliers first, then the kept ones
    mfg = _mfg_rows(ascending, (~outlier).sum(axis=1))
    with np.errstate(invalid="ignore"):
        abscise = ~outlier & (g < ABSCISE_FRACTION * mfg[:, None])
    return outlier, mfg, abscise


def abscise_interval(
    growths: Iterable[float],
    level: float = INTERVAL_LEVEL,
    resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> tuple[float, float] | None:
    """A ``level`` interval (percentile bootstrap) for the abscise percent of one day pair, from
    the sampling of fruitlets: ``resamples`` times, as many growths drawn with replacement from
    ``growths``, each resample through the rules of :func:`pair_statistics` (outliers, MFG and
    the 50 % line all recomputed; the resamples in batches, one implementation of the rules); the interval runs between the ``(1 ∓ level) / 2`` quantiles of the resamples'
    percentages. ``None`` with fewer than :data:`MIN_GROWTHS_FOR_INTERVAL` growths.

    Deterministic: the growths are sorted before resampling and the seed is fixed, so the same
    growths in any order give the same interval.

    Args:
        growths: the finite growths (mm) of the fruitlets measured on both days, outliers included
            (each resample applies the outlier rule to itself).

    Raises:
        ValueError: ``level`` not in (0, 1) or ``resamples`` < 1.
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must lie in (0, 1) (got {level!r})")
    if resamples < 1:
        raise ValueError(f"resamples must be at least 1 (got {resamples!r})")
    g = np.sort(np.asarray(list(growths) if not isinstance(growths, np.ndarray) else growths, dtype=float))
    if g.size < MIN_GROWTHS_FOR_INTERVAL:
        return None
    rng = np.random.default_rng(seed)
    percents = np.empty(resamples)
    rows = max(1, RESAMPLE_BATCH // g.size)  # resamples at a time (bounded memory)
    for b0 in range(0, resamples, rows):
        draws = g[rng.integers(0, g.size, (min(rows, resamples - b0), g.size))]
        outlier, mfg, abscise = _rules(draws)
        kept = (~outlier).sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            percents[b0 : b0 + len(draws)] = np.where(
                np.isfinite(mfg) & (kept > 0), 100.0 * abscise.sum(axis=1) / kept, np.nan
            )
    low, high = np.nanquantile(percents, [(1.0 - level) / 2.0, (1.0 + level) / 2.0])
    return float(low), float(high)


# --------------------------------------------------------------------------------------------
# Tables


def fruitlet_growth(measurements: pd.DataFrame, source: str) -> pd.DataFrame:
    """Growth of every fruitlet over every pair of capture days (rows of ``fruitlet_growth``).

    Args:
        measurements: one row per measurement, columns ``track_id`` (text, one per physical
            fruitlet, stable across days), ``tag_id`` (integer, the same for all rows of a track),
            ``day`` (:class:`datetime.date`; ``datetime``/``Timestamp``/``datetime64`` values are
            taken as their calendar day, as the table store returns ``DATE`` columns) and
            ``diameter_mm``; more columns are ignored. Several measurements of one fruitlet on one
            day (e.g. two captures of a cluster) are **averaged** (their mean is that day's
            diameter). A missing or non-finite ``diameter_mm`` means "not measured" (the row is
            dropped); the capture days are the distinct days with at least one measured fruitlet.
        source: the ``source`` column's value, ``"vision"`` or ``"caliper"`` (any non-empty text).

    Returns:
        One row per (fruitlet measured on ``start_day``, ``start_day < end_day``), for every pair of
        capture days, with the columns :data:`GROWTH_COLUMNS`, sorted by ``start_day``,
        ``end_day``, ``track_id``. ``growth_mm = end_mm - start_mm``. ``end_mm``, ``growth_mm``,
        ``predicted_abscise`` and ``outlier`` are NULL when the fruitlet was not measured on
        ``end_day``; ``predicted_abscise`` is NULL for outliers too (see the module docstring).
        An empty input gives an empty frame with these columns.

    Raises:
        ValueError: ``source`` empty or not text; a required column missing; a missing
            ``track_id``, ``tag_id`` or ``day``; a non-integral ``tag_id``; a track with two
            ``tag_id``; a diameter that is not a number or is <= 0.
    """
    if not isinstance(source, str) or not source.strip():
        raise ValueError(f"source must be non-empty text, e.g. 'vision' or 'caliper' (got {source!r})")
    m = _clean_measurements(measurements)
    columns: dict[str, list] = {name: [] for name in GROWTH_COLUMNS}
    if len(m):
        tag_of = m.groupby("track_id", sort=False)["tag_id"].first()
        by_day = {day: sub.set_index("track_id")["diameter_mm"] for day, sub in m.groupby("day", sort=True)}
        days = sorted(by_day)
        for i, start in enumerate(days):
            start_mm = by_day[start].sort_index()
            for end in days[i + 1 :]:
                end_mm = by_day[end].reindex(start_mm.index)
                measured = end_mm.notna().to_numpy()
                growth = (end_mm - start_mm).to_numpy(dtype=float)
                outlier, _, abscise = pair_statistics(growth[measured])
                flag = np.full(len(growth), None, dtype=object)
                out = np.full(len(growth), None, dtype=object)
                flag[np.flatnonzero(measured)[~outlier]] = abscise[~outlier]
                out[measured] = outlier
                n = len(start_mm)
                columns["track_id"].extend(start_mm.index)
                columns["tag_id"].extend(tag_of.loc[start_mm.index])
                columns["start_day"].extend([start] * n)
                columns["end_day"].extend([end] * n)
                columns["start_mm"].extend(start_mm.to_numpy(dtype=float))
                columns["end_mm"].extend(end_mm.to_numpy(dtype=float))
                columns["growth_mm"].extend(growth)
                columns["predicted_abscise"].extend(flag)
                columns["outlier"].extend(out)
    n_rows = len(columns["track_id"])
    return pd.DataFrame(
        {
            "source": pd.Series([source] * n_rows, dtype=str),
            "track_id": pd.Series(columns["track_id"], dtype=str),
            "tag_id": pd.Series(columns["tag_id"], dtype="int64"),
            "start_day": pd.Series(columns["start_day"], dtype=object),
            "end_day": pd.Series(columns["end_day"], dtype=object),
            "start_mm": pd.Series(columns["start_mm"], dtype="float64"),
            "end_mm": _nullable_float(columns["end_mm"]),
            "growth_mm": _nullable_float(columns["growth_mm"]),
            "predicted_abscise": pd.Series(_none_to_na(columns["predicted_abscise"]), dtype="boolean"),
            "outlier": pd.Series(_none_to_na(columns["outlier"]), dtype="boolean"),
        }
    )


def growth_summary(growth: pd.DataFrame, fallback_noise: Mapping[str, float] | None = None) -> pd.DataFrame:
    """One row per (source, start_day, end_day) of ``growth`` (rows of ``growth_summary``).

    Recomputed from ``growth_mm`` with the same rules as :func:`fruitlet_growth` (module
    docstring), so it agrees with the ``predicted_abscise`` flags by construction; the
    ``predicted_abscise`` and ``outlier`` columns, if present, are not read. Works on the frame
    :func:`fruitlet_growth` returns and on rows read back from the table store.

    Args:
        growth: columns ``source``, ``start_day``, ``end_day``, ``growth_mm`` (NULL: the fruitlet
            was not measured on ``end_day``); more columns are ignored.
        fallback_noise: per source, the std of a growth's noise (mm) for a source whose rows give
            no estimate of their own (e.g. two capture days): then its
            ``abscise_percent_corrected`` uses it and ``growth_noise_from`` is
            :data:`NOISE_FROM_CONFIGURED` (:data:`NOISE_FROM_SEASON` for the season's own
            estimate, NULL for none). The season's own estimate always comes first.

    Returns:
        Columns :data:`SUMMARY_COLUMNS`, sorted by ``source``, ``start_day``, ``end_day``:
        ``n_fruitlets`` (growths kept), ``n_missing`` (NULL growths), ``n_outliers``, ``mfg_mm``
        and ``abscise_percent`` (NULL when no growth is kept). Empty input: an empty frame.

    Raises:
        ValueError: a required column missing; a missing source or day; a growth that is not a
            number or is infinite.
    """
    if not isinstance(growth, pd.DataFrame):
        raise ValueError(f"growth must be a pandas DataFrame (got {type(growth).__name__})")
    _require(growth, ("source", "start_day", "end_day", "growth_mm"), "growth")
    g = pd.DataFrame(
        {
            "source": growth["source"],
            "start_day": _as_dates(growth["start_day"], "start_day"),
            "end_day": _as_dates(growth["end_day"], "end_day"),
            "growth_mm": _as_floats(growth["growth_mm"], "growth_mm"),
        }
    )
    if g["source"].isna().any():
        raise ValueError("growth: column 'source' has a missing value")
    if np.isinf(g["growth_mm"].to_numpy(dtype=float)).any():
        raise ValueError("growth: column 'growth_mm' must be finite or NULL (got inf)")
    sigma = _growth_noise_by_source(growth, g)
    noise_from = {source: NOISE_FROM_SEASON for source, value in sigma.items() if value is not None}
    for source, value in (fallback_noise or {}).items():
        if isinstance(value, bool) or not isinstance(value, numbers.Real) or not 0.0 <= value < math.inf:
            raise ValueError(f"fallback_noise[{source!r}] must be a finite number of mm >= 0 (got {value!r})")
        if sigma.get(source) is None:
            sigma[source] = float(value)
            noise_from[source] = NOISE_FROM_CONFIGURED
    rows: dict[str, list] = {name: [] for name in SUMMARY_COLUMNS}
    for (source, start, end), sub in g.groupby(["source", "start_day", "end_day"], sort=True):
        values = sub["growth_mm"].to_numpy(dtype=float)
        present = values[~np.isnan(values)]
        outlier, mfg, abscise = pair_statistics(present)
        n_kept = int((~outlier).sum())
        noise = sigma.get(source)
        rows["growth_noise_mm"].append(noise)
        rows["growth_noise_from"].append(noise_from.get(source))
        rows["abscise_percent_corrected"].append(
            corrected_abscise_percent(present[~outlier], noise, TOP_PERCENT, ABSCISE_FRACTION)
        )
        rows["source"].append(str(source))
        rows["start_day"].append(start)
        rows["end_day"].append(end)
        rows["n_fruitlets"].append(n_kept)
        rows["n_missing"].append(int(len(values) - len(present)))
        rows["n_outliers"].append(int(outlier.sum()))
        rows["mfg_mm"].append(mfg)
        rows["abscise_percent"].append(None if mfg is None else 100.0 * int(abscise.sum()) / n_kept)
        interval = abscise_interval(present)
        rows["abscise_percent_low"].append(None if interval is None else interval[0])
        rows["abscise_percent_high"].append(None if interval is None else interval[1])
    return pd.DataFrame(
        {
            "source": pd.Series(rows["source"], dtype=str),
            "start_day": pd.Series(rows["start_day"], dtype=object),
            "end_day": pd.Series(rows["end_day"], dtype=object),
            "n_fruitlets": pd.Series(rows["n_fruitlets"], dtype="int64"),
            "n_missing": pd.Series(rows["n_missing"], dtype="int64"),
            "n_outliers": pd.Series(rows["n_outliers"], dtype="int64"),
            "mfg_mm": _nullable_float(rows["mfg_mm"]),
            "abscise_percent": _nullable_float(rows["abscise_percent"]),
            "growth_noise_mm": _nullable_float(rows["growth_noise_mm"]),
            "abscise_percent_corrected": _nullable_float(rows["abscise_percent_corrected"]),
            "abscise_percent_low": _nullable_float(rows["abscise_percent_low"]),
            "abscise_percent_high": _nullable_float(rows["abscise_percent_high"]),
            "growth_noise_from": pd.Series(rows["growth_noise_from"], dtype=object),
        }
    )


def _growth_noise_by_source(growth: pd.DataFrame, cleaned: pd.DataFrame) -> dict[object, float | None]:
    """Per source, the std of a growth's noise from the diameters the growth rows carry (each
    fruitlet's ``start_mm`` on every start day and ``end_mm`` on every end day; ``cleaned``: the
    rows' source and days as :func:`growth_summary` parsed them); empty when the rows lack
    ``track_id``, ``start_mm`` or ``end_mm``."""
    if not {"track_id", "start_mm", "end_mm"} <= set(growth.columns) or not len(growth):
        return {}
    parts = []
    for day, size in (("start_day", "start_mm"), ("end_day", "end_mm")):
        parts.append(
            pd.DataFrame(
                {
                    "source": cleaned["source"].to_numpy(),
                    "track_id": growth["track_id"].astype(str).to_numpy(),
                    "day": cleaned[day].to_numpy(),
                    "diameter_mm": _as_floats(growth[size], size).to_numpy(),
                }
            )
        )
    sizes = pd.concat(parts, ignore_index=True)
    sizes = sizes[np.isfinite(sizes["diameter_mm"].to_numpy(dtype=float))]
    sizes = sizes.drop_duplicates(["source", "track_id", "day"])
    return {source: growth_noise(size_noise(sub)) for source, sub in sizes.groupby("source", sort=False)}


def growth_tables(measurements: pd.DataFrame, source: str) -> tuple[pd.DataFrame, pd.DataFrame]:
    """``(fruitlet_growth(measurements, source), growth_summary(of that))`` in one call."""
    growth = fruitlet_growth(measurements, source)
    return growth, growth_summary(growth)


# --------------------------------------------------------------------------------------------
# Input cleaning


def _require(frame: pd.DataFrame, needed: Iterable[str], what: str) -> None:
    missing = [c for c in needed if c not in frame.columns]
    if missing:
        raise ValueError(f"{what}: missing column(s) {missing} (have {list(frame.columns)})")


def _clean_measurements(measurements: pd.DataFrame) -> pd.DataFrame:
    """``track_id, tag_id, day, diameter_mm``, measured rows only, one row per (track, day) (mean)."""
    if not isinstance(measurements, pd.DataFrame):
        raise ValueError(f"measurements must be a pandas DataFrame (got {type(measurements).__name__})")
    _require(measurements, MEASUREMENT_COLUMNS, "measurements")
    if measurements["track_id"].isna().any():
        raise ValueError("measurements: column 'track_id' has a missing value")
    m = pd.DataFrame(
        {
            "track_id": measurements["track_id"].astype(str).to_numpy(dtype=object),
            "tag_id": _as_ints(measurements["tag_id"], "tag_id").to_numpy(),
            "day": _as_dates(measurements["day"], "day").to_numpy(),
            "diameter_mm": _as_floats(measurements["diameter_mm"], "diameter_mm").to_numpy(),
        }
    )
    tags = m.groupby("track_id")["tag_id"].nunique()
    if (tags > 1).any():
        track = tags.index[tags > 1][0]
        found = sorted(m.loc[m["track_id"] == track, "tag_id"].unique().tolist())
        raise ValueError(f"measurements: track {track!r} has several tag_id values {found}")
    m = m[np.isfinite(m["diameter_mm"].to_numpy(dtype=float))]
    if (m["diameter_mm"] <= 0).any():
        bad = m.loc[m["diameter_mm"] <= 0].iloc[0]
        raise ValueError(
            f"measurements: diameter_mm must be > 0 (got {bad['diameter_mm']!r} for track "
            f"{bad['track_id']!r} on {bad['day']})"
        )
    return m.groupby(["track_id", "day"], as_index=False, sort=True).agg(
        tag_id=("tag_id", "first"), diameter_mm=("diameter_mm", "mean")
    )


def _as_dates(values: pd.Series, column: str) -> pd.Series:
    """Calendar days (:class:`datetime.date`, object dtype); datetimes are taken as their date."""
    if pd.api.types.is_datetime64_any_dtype(values.dtype):
        if values.isna().any():
            raise ValueError(f"column {column!r} has a missing day")
        return pd.Series(values.dt.date.to_numpy(dtype=object), index=values.index, dtype=object)

    def one(value: object) -> dt.date:
        if isinstance(value, dt.datetime):  # pd.Timestamp too
            if pd.isna(value):
                raise ValueError(f"column {column!r} has a missing day")
            return value.date()
        if isinstance(value, dt.date):
            return value
        if isinstance(value, np.datetime64) and not np.isnat(value):
            return pd.Timestamp(value).date()
        if (
            value is None
            or value is pd.NA
            or value is pd.NaT
            or (isinstance(value, float) and math.isnan(value))
        ):
            raise ValueError(f"column {column!r} has a missing day")
        raise ValueError(f"column {column!r} must hold dates (got {type(value).__name__} {value!r})")

    return pd.Series([one(v) for v in values], index=values.index, dtype=object)


def _as_floats(values: pd.Series, column: str) -> pd.Series:
    """float64 with NaN for missing values; text and the like refused."""
    if values.dtype == bool or pd.api.types.is_bool_dtype(values.dtype):
        raise ValueError(f"column {column!r} must hold numbers (got booleans)")
    try:
        return pd.Series(pd.to_numeric(values, errors="raise"), index=values.index).astype("float64")
    except (ValueError, TypeError) as err:
        raise ValueError(f"column {column!r} must hold numbers ({err})") from None


def _as_ints(values: pd.Series, column: str) -> pd.Series:
    """int64; missing or non-integral values refused."""
    f = _as_floats(values, column)
    if f.isna().any():
        raise ValueError(f"column {column!r} has a missing value")
    a = f.to_numpy(dtype=float)
    if not (np.isfinite(a).all() and (a == np.round(a)).all()):
        bad = next(v for v in a if not (math.isfinite(v) and v == round(v)))
        raise ValueError(f"column {column!r} must hold integers (got {bad!r})")
    if pd.api.types.is_integer_dtype(values.dtype):
        return pd.Series(values.to_numpy(dtype="int64"), index=values.index)
    return pd.Series(a.astype("int64"), index=values.index)


def _none_to_na(values: list) -> list:
    return [pd.NA if v is None else bool(v) for v in values]


def _nullable_float(values: list) -> pd.Series:
    """``Float64`` with ``pd.NA`` for ``None``/NaN, so that DuckDB stores NULL, not NaN."""
    return pd.Series(
        [pd.NA if v is None or (isinstance(v, float) and math.isnan(v)) else float(v) for v in values],
        dtype="Float64",
    )
