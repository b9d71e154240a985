"""Fruitlet pipeline vs the simulator's truth: detection, sizing, tracks and growth (thesis §5.3.2).

Inputs are plain :class:`pandas.DataFrame` objects: the pipeline's tables (CONTRACTS.md §6:
``fruitlet_sizes``, ``fruitlet_tracks``, optionally ``growth_summary``) as read from the table
store, and the truth of CONTRACTS.md §5 (``TRUTH/fruitlets.csv``; :func:`load_truth`). Nothing
here reads files of the pipeline or imports Dagster.

**Matching** (:func:`match_detections`). Per (day, capture) the detections are matched to the
truth fruit one-to-one with the Hungarian method (:func:`scipy.optimize.linear_sum_assignment`)
on the distance between the detection's centre ``(u_px, v_px)`` and the truth fruit's projected
centre. A pair is allowed only when that distance is at most the truth fruit's projected radius
(the *gate*): the detection's centre lies on the truth fruit's disc in the image. The radius is
physics, not a tuned constant: a sphere of diameter ``D`` at depth ``Z`` spans
``fx · D / Z`` px, and ``Z = fx · B / d`` for disparity ``d`` and baseline ``B``, so

    gate_px = (D_truth / 2) · d_detection / B

with the detection's own ``disparity_px``. Where a detection has no valid disparity (NULL,
non-finite or <= 0) the gate is the detection's own apparent radius, ``major_px / 2``. Infeasible
pairs get a cost far above any distance, so the assignment first maximises the number of gated
matches and then minimises their total distance. The captures of the two tables are compared by
folder name (the last path component, so ``fruitlets/2021-05-18/c000`` and ``c000`` agree) and day.
Truth fruit with ``visible_fraction == 0`` (fully hidden or outside the image) cannot be detected
and are left out of matching and recall.

**Target subset** (the issue's targets): in-cluster truth fruit with ``visible_fraction >=``
:data:`TARGET_MIN_VISIBLE` (at least half visible).

**Metrics** (:func:`evaluate` returns them all in a :class:`FruitletEvaluation`):

* recall (matched truth fruit / truth fruit) overall and on the target subset; precision
  (matched detections / detections) overall and of the in-cluster class (in-cluster detections
  matched to an in-cluster truth fruit / in-cluster detections); in-cluster classification
  accuracy over all matched pairs, and the share of matched target fruit classified in-cluster;
* sizing on the matched target fruit with a finite ``diameter_mm``, per day and overall: MAE,
  MAPE (100 · |error| / truth), bias (mean signed error), and R² of measured vs truth, both as the
  thesis' Fig. 5.13 gives it (the squared correlation of the linear fit, ``r2_fit``) and against
  the identity line (``r2_identity = 1 - Σ(measured - truth)² / Σ(truth - mean)²``);
* size statistics per day in the style of Table 5.1 (n, mean, median, sample std, min, max) of
  the in-cluster detections (``vision``), all in-cluster truth fruit present that day (``truth``,
  what calipers would measure) and the target subset (``truth_target``);
* tracks: association accuracy (of the pairs of detections of one in-cluster truth fruit on two
  consecutive capture days, the share with the same ``track_id``; a detection without a track
  counts as a miss) and track purity (of the tracked detections matched to in-cluster truth
  fruit, the share that belong to their track's most frequent truth fruit);
* growth: Greene's model (:mod:`smallcrop_pipelines.growth.model`) run on the truth (in-cluster
  fruit, ``fruit_id`` as the track) beside the vision ``growth_summary`` per day pair: fruit
  kept, MFG and abscise percent of each, and their differences.
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from smallcrop_pipelines.growth import model as growth_model
from smallcrop_pipelines.sim.season import FRUITLET_TRUTH_COLUMNS

#: The target subset: in-cluster truth fruit at least this share visible.
TARGET_MIN_VISIBLE = 0.5
#: Columns of ``TRUTH/fruitlets.csv`` (CONTRACTS.md §5).
TRUTH_COLUMNS = FRUITLET_TRUTH_COLUMNS
SIZE_COLUMNS = ("day", "capture", "detection_id", "in_cluster", "u_px", "v_px", "major_px", "disparity_px")
TRACK_COLUMNS = ("day", "capture", "detection_id", "track_id")
#: Columns of :func:`match_detections`' frame.
MATCH_COLUMNS = ("day", "capture", "fruit_id", "detection_id", "distance_px", "gate_px")
_INFEASIBLE = 1e12


# --------------------------------------------------------------------------------------------
# Input


def load_truth(truth_dir: str | Path) -> tuple[pd.DataFrame, pd.DataFrame | None]:
    """``(fruitlets, fruitlet_growth)`` from a truth folder (the second is ``None`` when absent)."""
    truth_dir = Path(truth_dir)
    fruit = _clean_truth(pd.read_csv(truth_dir / "fruitlets.csv", dtype={"capture": str}))
    growth_path = truth_dir / "fruitlet_growth.csv"
    growth = pd.read_csv(growth_path) if growth_path.is_file() else None
    return fruit, growth


def _days(values: pd.Series) -> pd.Series:
    """Calendar days (:class:`datetime.date`) from dates, datetimes, timestamps or ISO text."""
    out = [
        v if isinstance(v, dt.date) and not isinstance(v, dt.datetime) else pd.Timestamp(v).date()
        for v in values
    ]
    return pd.Series(out, index=values.index, dtype=object)


def _bools(values: pd.Series) -> pd.Series:
    def one(v: object) -> bool:
        if isinstance(v, str):
            if v.strip().lower() not in ("true", "false"):
                raise ValueError(f"expected true/false (got {v!r})")
            return v.strip().lower() == "true"
        return bool(v)

    return pd.Series([one(v) for v in values], index=values.index, dtype=bool)


def _capture_names(values: pd.Series) -> pd.Series:
    return values.astype(str).str.rstrip("/").str.rsplit("/", n=1).str[-1]


def _require(frame: pd.DataFrame, columns, what: str) -> None:
    missing = [c for c in columns if c not in frame.columns]
    if missing:
        raise ValueError(f"{what}: missing column(s) {', '.join(missing)}")


def _clean_truth(truth: pd.DataFrame) -> pd.DataFrame:
    _require(truth, TRUTH_COLUMNS, "truth fruitlets")
    t = truth.copy()
    t["day"] = _days(t["day"])
    t["capture"] = _capture_names(t["capture"])
    t["fruit_id"] = t["fruit_id"].astype("int64")
    t["in_cluster"] = _bools(t["in_cluster"])
    for c in ("u_px", "v_px", "diameter_mm", "visible_fraction"):
        t[c] = t[c].astype(float)
    return t.reset_index(drop=True)


def _clean_sizes(sizes: pd.DataFrame) -> pd.DataFrame:
    _require(sizes, SIZE_COLUMNS, "fruitlet_sizes")
    s = sizes.copy()
    s["day"] = _days(s["day"])
    s["capture"] = _capture_names(s["capture"])
    s["detection_id"] = s["detection_id"].astype("int64")
    s["in_cluster"] = _bools(s["in_cluster"])
    for c in ("u_px", "v_px", "major_px", "disparity_px", "diameter_mm"):
        if c in s.columns:
            s[c] = pd.to_numeric(s[c], errors="coerce").astype(float)
    if "diameter_mm" not in s.columns:
        s["diameter_mm"] = np.nan
    if s.duplicated(["day", "capture", "detection_id"]).any():
        raise ValueError("fruitlet_sizes: (day, capture, detection_id) must be unique")
    return s.reset_index(drop=True)


# --------------------------------------------------------------------------------------------
# Matching


def gate_px(truth_diameter_mm: np.ndarray, disparity_px: np.ndarray, major_px: np.ndarray, baseline_m: float):
    """(n_det, n_truth) gates: the truth fruit's projected radius at the detection's disparity
    (``D / 2 · d / B``), or the detection's own ``major_px / 2`` where its disparity is invalid."""
    if not baseline_m > 0:
        raise ValueError(f"baseline_m must be > 0 (got {baseline_m})")
    d = np.asarray(disparity_px, dtype=float)[:, None]
    radius = np.asarray(truth_diameter_mm, dtype=float)[None, :] / 2000.0 * d / baseline_m
    own = np.nan_to_num(np.asarray(major_px, dtype=float) / 2.0, nan=0.0)[:, None]
    valid = np.isfinite(d) & (d > 0)
    return np.where(valid, radius, np.broadcast_to(own, radius.shape))


def match_detections(sizes: pd.DataFrame, truth: pd.DataFrame, *, baseline_m: float) -> pd.DataFrame:
    """One-to-one, gated matching of detections to truth fruit per (day, capture) (module docstring).

    Args:
        sizes: ``fruitlet_sizes`` rows (at least :data:`SIZE_COLUMNS`).
        truth: ``TRUTH/fruitlets.csv`` rows.
        baseline_m: the rig's baseline (``rig.yaml``), for the gate.

    Returns:
        Columns :data:`MATCH_COLUMNS`: one row per matched pair, per unmatched detectable truth
        fruit (``detection_id`` NA) and per unmatched detection (``fruit_id`` NA); ``distance_px``
        and ``gate_px`` are NaN for unmatched rows. ``fruit_id`` / ``detection_id`` are ``Int64``.
    """
    from scipy.optimize import linear_sum_assignment

    s, t = _clean_sizes(sizes), _clean_truth(truth)
    t = t[t["visible_fraction"] > 0]
    keys = sorted(
        set(zip(s["day"], s["capture"], strict=True)) | set(zip(t["day"], t["capture"], strict=True))
    )
    s_groups = {k: g for k, g in s.groupby(["day", "capture"], sort=False)}
    t_groups = {k: g for k, g in t.groupby(["day", "capture"], sort=False)}
    rows: list[tuple] = []
    for key in keys:
        det = s_groups.get(key, s.iloc[:0])
        tru = t_groups.get(key, t.iloc[:0])
        pairs: list[tuple[int, int, float, float]] = []
        if len(det) and len(tru):
            du = det["u_px"].to_numpy()[:, None] - tru["u_px"].to_numpy()[None, :]
            dv = det["v_px"].to_numpy()[:, None] - tru["v_px"].to_numpy()[None, :]
            dist = np.hypot(du, dv)
            gate = gate_px(tru["diameter_mm"], det["disparity_px"], det["major_px"], baseline_m)
            ok = np.isfinite(dist) & (dist <= gate)
            cost = np.where(ok, dist, _INFEASIBLE)
            for i, j in zip(*linear_sum_assignment(cost), strict=True):
                if ok[i, j]:
                    pairs.append((i, j, float(dist[i, j]), float(gate[i, j])))
        used_d = {i for i, _, _, _ in pairs}
        used_t = {j for _, j, _, _ in pairs}
        det_ids, fruit_ids = det["detection_id"].to_numpy(), tru["fruit_id"].to_numpy()
        for i, j, d, g in pairs:
            rows.append((*key, int(fruit_ids[j]), int(det_ids[i]), d, g))
        rows += [(*key, int(fruit_ids[j]), None, np.nan, np.nan) for j in range(len(tru)) if j not in used_t]
        rows += [(*key, None, int(det_ids[i]), np.nan, np.nan) for i in range(len(det)) if i not in used_d]
    out = pd.DataFrame(rows, columns=list(MATCH_COLUMNS))
    out["day"] = out["day"].astype(object)
    out["capture"] = out["capture"].astype(str)
    for c in ("fruit_id", "detection_id"):
        out[c] = pd.array([None if v is None or pd.isna(v) else int(v) for v in out[c]], dtype="Int64")
    for c in ("distance_px", "gate_px"):
        out[c] = out[c].astype(float)
    return out


# --------------------------------------------------------------------------------------------
# Metrics


def _ratio(num: int, den: int) -> float:
    return num / den if den else math.nan


def _joined(matches: pd.DataFrame, sizes: pd.DataFrame, truth: pd.DataFrame) -> pd.DataFrame:
    """Matches with the truth's and the detection's columns (``*_truth`` / ``*_det``)."""
    t = truth[["day", "capture", "fruit_id", "tag_id", "in_cluster", "diameter_mm", "visible_fraction"]]
    s = sizes[["day", "capture", "detection_id", "in_cluster", "diameter_mm"]]
    m = matches.merge(t.astype({"fruit_id": "Int64"}), on=["day", "capture", "fruit_id"], how="left")
    m = m.merge(
        s.astype({"detection_id": "Int64"}),
        on=["day", "capture", "detection_id"],
        how="left",
        suffixes=("_truth", "_det"),
    )
    m["target"] = m["in_cluster_truth"].eq(True) & (m["visible_fraction"] >= TARGET_MIN_VISIBLE)
    return m


def detection_metrics(joined: pd.DataFrame) -> dict[str, float]:
    """Recall, precision and in-cluster classification (see the module docstring)."""
    truth_rows = joined[joined["fruit_id"].notna()]
    det_rows = joined[joined["detection_id"].notna()]
    matched = joined[joined["fruit_id"].notna() & joined["detection_id"].notna()]
    target = truth_rows[truth_rows["target"]]
    target_matched = target[target["detection_id"].notna()]
    det_in = det_rows[det_rows["in_cluster_det"].eq(True)]
    det_in_ok = det_in[det_in["in_cluster_truth"].eq(True)]
    same_class = matched["in_cluster_det"].astype(bool) == matched["in_cluster_truth"].astype(bool)
    return {
        "n_truth": len(truth_rows),
        "n_detections": len(det_rows),
        "n_matched": len(matched),
        "recall": _ratio(truth_rows["detection_id"].notna().sum(), len(truth_rows)),
        "precision": _ratio(len(matched), len(det_rows)),
        "n_target": len(target),
        "n_target_matched": len(target_matched),
        "recall_target": _ratio(len(target_matched), len(target)),
        "n_in_cluster_detections": len(det_in),
        "precision_in_cluster": _ratio(len(det_in_ok), len(det_in)),
        "classification_accuracy": _ratio(int(same_class.sum()), len(matched)),
        "target_classified_in_cluster": _ratio(
            int(target_matched["in_cluster_det"].eq(True).sum()), len(target_matched)
        ),
    }


def _error_row(label: object, truth_mm: np.ndarray, meas_mm: np.ndarray) -> dict[str, object]:
    err = meas_mm - truth_mm
    n = len(err)
    return {
        "day": label,
        "n": n,
        "truth_mean_mm": float(np.mean(truth_mm)) if n else math.nan,
        "vision_mean_mm": float(np.mean(meas_mm)) if n else math.nan,
        "mae_mm": float(np.mean(np.abs(err))) if n else math.nan,
        "mape_percent": float(np.mean(100.0 * np.abs(err) / truth_mm)) if n else math.nan,
        "bias_mm": float(np.mean(err)) if n else math.nan,
    }


def size_errors(joined: pd.DataFrame) -> tuple[pd.DataFrame, dict[str, float]]:
    """Per-day and overall (``day == "all"``) errors on the matched target fruit with a finite
    measured diameter (Table 5.2 style), and ``{r2_fit, r2_identity, slope, intercept, n,
    n_unsized}`` of measured vs truth."""
    m = joined[joined["target"] & joined["detection_id"].notna()]
    sized = m[np.isfinite(m["diameter_mm_det"].to_numpy(dtype=float))]
    rows = [
        _error_row(day, g["diameter_mm_truth"].to_numpy(float), g["diameter_mm_det"].to_numpy(float))
        for day, g in sized.groupby("day", sort=True)
    ]
    truth_mm = sized["diameter_mm_truth"].to_numpy(float)
    meas_mm = sized["diameter_mm_det"].to_numpy(float)
    rows.append(_error_row("all", truth_mm, meas_mm))
    fit = {"n": len(sized), "n_unsized": len(m) - len(sized)}
    if len(sized) >= 2 and np.ptp(truth_mm) > 0:
        slope, intercept = np.polyfit(truth_mm, meas_mm, 1)
        r = np.corrcoef(truth_mm, meas_mm)[0, 1]
        ss_tot = float(np.sum((truth_mm - truth_mm.mean()) ** 2))
        fit.update(
            r2_fit=float(r * r),
            r2_identity=1.0 - float(np.sum((meas_mm - truth_mm) ** 2)) / ss_tot,
            slope=float(slope),
            intercept=float(intercept),
        )
    else:
        fit.update(r2_fit=math.nan, r2_identity=math.nan, slope=math.nan, intercept=math.nan)
    return pd.DataFrame(rows), fit


def _stats(day: object, source: str, values: np.ndarray) -> dict[str, object]:
    v = values[np.isfinite(values)]
    n = len(v)
    return {
        "day": day,
        "source": source,
        "n": n,
        "mean_mm": float(np.mean(v)) if n else math.nan,
        "median_mm": float(np.median(v)) if n else math.nan,
        "std_mm": float(np.std(v, ddof=1)) if n > 1 else math.nan,
        "min_mm": float(np.min(v)) if n else math.nan,
        "max_mm": float(np.max(v)) if n else math.nan,
    }


def size_statistics(sizes: pd.DataFrame, truth: pd.DataFrame) -> pd.DataFrame:
    """Table 5.1 style: per day, the in-cluster detections (``vision``), all in-cluster truth fruit
    (``truth``) and the target subset (``truth_target``)."""
    rows = []
    days = sorted(set(truth["day"]) | set(sizes["day"]))
    for day in days:
        s = sizes[(sizes["day"] == day) & sizes["in_cluster"]]
        t = truth[(truth["day"] == day) & truth["in_cluster"]]
        rows.append(_stats(day, "vision", s["diameter_mm"].to_numpy(float)))
        rows.append(_stats(day, "truth", t["diameter_mm"].to_numpy(float)))
        tt = t[t["visible_fraction"] >= TARGET_MIN_VISIBLE]
        rows.append(_stats(day, "truth_target", tt["diameter_mm"].to_numpy(float)))
    return pd.DataFrame(rows)


def association_metrics(joined: pd.DataFrame, tracks: pd.DataFrame, days: list[dt.date]) -> dict[str, float]:
    """Association accuracy over consecutive capture days and track purity (module docstring)."""
    _require(tracks, TRACK_COLUMNS, "fruitlet_tracks")
    tr = tracks[list(TRACK_COLUMNS)].copy()
    tr["day"] = _days(tr["day"])
    tr["capture"] = _capture_names(tr["capture"])
    tr["detection_id"] = tr["detection_id"].astype("Int64")
    m = joined[
        joined["detection_id"].notna() & joined["fruit_id"].notna() & joined["in_cluster_truth"].eq(True)
    ]
    m = m.merge(tr, on=["day", "capture", "detection_id"], how="left")
    n_pairs = n_same = 0
    by_fruit_day = {k: g["track_id"].tolist() for k, g in m.groupby(["fruit_id", "day"], sort=False)}
    next_day = dict(zip(days[:-1], days[1:], strict=True))
    for (fruit, day), tracks_a in by_fruit_day.items():
        if day not in next_day or (fruit, next_day[day]) not in by_fruit_day:
            continue
        for a in tracks_a:
            for b in by_fruit_day[(fruit, next_day[day])]:
                n_pairs += 1
                n_same += bool(pd.notna(a) and pd.notna(b) and a == b)
    tracked = m[m["track_id"].notna()]
    majority = sum(int(g["fruit_id"].value_counts().iloc[0]) for _, g in tracked.groupby("track_id"))
    return {
        "n_pairs": n_pairs,
        "association_accuracy": _ratio(n_same, n_pairs),
        "n_tracks": int(tracked["track_id"].nunique()),
        "n_tracked_detections": len(tracked),
        "track_purity": _ratio(majority, len(tracked)),
        "n_untracked_matched": int(m["track_id"].isna().sum()),
    }


def truth_growth(truth: pd.DataFrame) -> pd.DataFrame:
    """Greene's model on the truth: ``growth_summary`` rows (source ``truth``) of the in-cluster
    fruit with ``fruit_id`` as the track (every fruit present, as calipers measure them)."""
    t = truth[truth["in_cluster"]]
    measurements = pd.DataFrame(
        {
            "track_id": t["fruit_id"].astype(str),
            "tag_id": t["tag_id"].astype("int64"),
            "day": t["day"],
            "diameter_mm": t["diameter_mm"],
        }
    )
    return growth_model.growth_tables(measurements, "truth")[1]


def vision_growth(sizes: pd.DataFrame, tracks: pd.DataFrame) -> pd.DataFrame:
    """``growth_summary`` rows (source ``vision``) from in-cluster sizes joined with tracks, as the
    ``fruitlet_growth`` asset computes them (used when no vision ``growth_summary`` is given):
    cluster membership is the track's (its ``in_cluster`` column) when the tracks carry it, else
    each detection's own class
    (:func:`~smallcrop_pipelines.assets.growth.vision_measurements`)."""
    tr = tracks.copy()
    tr["day"] = _days(tr["day"])
    tr["capture"] = _capture_names(tr["capture"])
    tr["detection_id"] = tr["detection_id"].astype("int64")
    track_class = "in_cluster" in tr.columns
    keep = (*TRACK_COLUMNS, "in_cluster") if track_class else TRACK_COLUMNS
    tr = tr.drop(columns=[c for c in tr.columns if c not in keep])  # tag_id: from the sizes
    s = sizes.drop(columns=["in_cluster"]) if track_class else sizes[sizes["in_cluster"]]
    j = s.merge(tr, on=["day", "capture", "detection_id"], how="inner")
    if track_class:
        j = j[j["in_cluster"].astype(bool)]
    j = j[np.isfinite(j["diameter_mm"].to_numpy(float))]
    _require(j, ("tag_id",), "fruitlet_sizes")
    measurements = j[["track_id", "tag_id", "day", "diameter_mm"]]
    return growth_model.growth_tables(measurements, "vision")[1]


#: Steps of :func:`abscise_budget`, from the truth to the pipeline.
BUDGET_STEPS = ("truth", "tracked_truth_sizes", "sized_truth_sizes", "tracked_vision_sizes", "vision")


def abscise_budget(
    joined: pd.DataFrame, tracks: pd.DataFrame, truth: pd.DataFrame, vision_summary: pd.DataFrame
) -> pd.DataFrame:
    """Where the vision abscise percent departs from the truth's, step by step, per day pair.

    Greene's model (MFG and abscise percent) on four sets of measurements:

    * ``truth``: every in-cluster fruit present on both days, true sizes (what calipers give);
    * ``tracked_truth_sizes``: only the in-cluster fruit the pipeline detected *and* tracked
      correctly on both days (the detection's track is its fruit's majority track), true sizes —
      the effect of which fruit the pipeline sees;
    * ``sized_truth_sizes``: of those, only the detections the pipeline gave a size (the sizing
      rules leave out outlines too hidden, too flat or without disparity), true sizes — the
      effect of which fruit get a size;
    * ``tracked_vision_sizes``: the same sized detections with the pipeline's sizes — the effect
      of the size error;
    * ``vision``: the pipeline's ``growth_summary`` — adds false positives, misclassified and
      mis-associated detections.

    Returns:
        One row per (start_day, end_day) with ``<step>_n`` and ``<step>_ap`` for each step,
        ``<step>_apc``, its noise-corrected abscise percent, and ``<step>_low`` .. ``<step>_high``,
        the abscise percent's 90 % sampling interval (NaN where there is none).
    """
    tr = tracks.copy()
    tr["day"] = _days(tr["day"])
    tr["capture"] = _capture_names(tr["capture"])
    tr["detection_id"] = tr["detection_id"].astype("Int64")
    m = joined[
        joined["fruit_id"].notna() & joined["detection_id"].notna() & joined["in_cluster_truth"].eq(True)
    ]
    m = m.merge(tr[["day", "capture", "detection_id", "track_id"]], on=["day", "capture", "detection_id"])
    majority = m.groupby("track_id")["fruit_id"].agg(lambda v: v.value_counts().index[0])
    ok = m[m["fruit_id"].to_numpy() == majority.reindex(m["track_id"]).to_numpy()]
    ok = ok.merge(truth[["day", "capture", "fruit_id", "tag_id"]].astype({"fruit_id": "Int64"}), how="left")

    def summary(diameter: str, sized_only: bool = False) -> pd.DataFrame:
        keep = np.isfinite(ok[diameter].to_numpy(dtype=float))
        if sized_only:
            keep &= np.isfinite(ok["diameter_mm_det"].to_numpy(dtype=float))
        values = ok[keep]
        measurements = pd.DataFrame(
            {
                "track_id": values["fruit_id"].astype(str),
                "tag_id": values["tag_id"].astype("int64"),
                "day": values["day"],
                "diameter_mm": values[diameter].astype(float),
            }
        )
        return growth_model.growth_tables(measurements, "vision")[1]

    sets = {
        "truth": truth_growth(truth),
        "tracked_truth_sizes": summary("diameter_mm_truth"),
        "sized_truth_sizes": summary("diameter_mm_truth", sized_only=True),
        "tracked_vision_sizes": summary("diameter_mm_det"),
        "vision": vision_summary[vision_summary["source"] == "vision"]
        if "source" in vision_summary.columns
        else vision_summary,
    }
    out: pd.DataFrame | None = None
    for step, frame in sets.items():
        f = frame[["start_day", "end_day", "n_fruitlets", "abscise_percent"]].copy()
        for c in ("abscise_percent_corrected", "abscise_percent_low", "abscise_percent_high"):
            f[c] = frame.get(c, np.nan)
        f["start_day"], f["end_day"] = _days(f["start_day"]), _days(f["end_day"])
        f = f.rename(
            columns={
                "n_fruitlets": f"{step}_n",
                "abscise_percent": f"{step}_ap",
                "abscise_percent_corrected": f"{step}_apc",
                "abscise_percent_low": f"{step}_low",
                "abscise_percent_high": f"{step}_high",
            }
        )
        for c in (f"{step}_ap", f"{step}_apc", f"{step}_low", f"{step}_high"):
            f[c] = pd.to_numeric(f[c], errors="coerce").astype(float)
        out = f if out is None else out.merge(f, on=["start_day", "end_day"], how="outer")
    return out.sort_values(["start_day", "end_day"]).reset_index(drop=True)


def in_interval(values: pd.Series, low: pd.Series, high: pd.Series) -> pd.Series:
    """Per row whether ``low <= value <= high`` (nullable boolean; NA where any of them is)."""
    inside = pd.Series((values >= low) & (values <= high), dtype="boolean")
    return inside.mask(values.isna() | low.isna() | high.isna())


def growth_comparison(truth_summary: pd.DataFrame, vision_summary: pd.DataFrame) -> pd.DataFrame:
    """Per day pair: kept fruit, MFG and abscise percent of the truth and of vision, side by side,
    vision's noise-corrected abscise percent (``abscise_percent_corrected_vision``) and its sampling
    interval (``abscise_percent_low_vision`` .. ``abscise_percent_high_vision``; NaN where the
    summary has none) against the truth's own percent, and ``truth_in_interval`` (NA without an
    interval)."""
    cols = ["start_day", "end_day", "n_fruitlets", "n_missing", "mfg_mm", "abscise_percent"]
    extra = ("abscise_percent_corrected", "abscise_percent_low", "abscise_percent_high")

    def prep(frame: pd.DataFrame) -> pd.DataFrame:
        f = frame[cols].copy()
        for c in extra:
            f[c] = frame.get(c, np.nan)
        f["start_day"], f["end_day"] = _days(f["start_day"]), _days(f["end_day"])
        for c in ("mfg_mm", "abscise_percent", *extra):
            f[c] = pd.to_numeric(f[c], errors="coerce").astype(float)
        return f

    v = vision_summary
    if "source" in v.columns:
        v = v[v["source"] == "vision"]
    out = prep(truth_summary).merge(
        prep(v), on=["start_day", "end_day"], how="outer", suffixes=("_truth", "_vision")
    )
    out["mfg_diff_mm"] = out["mfg_mm_vision"] - out["mfg_mm_truth"]
    out["abscise_diff_points"] = out["abscise_percent_vision"] - out["abscise_percent_truth"]
    out["abscise_corrected_diff_points"] = (
        out["abscise_percent_corrected_vision"] - out["abscise_percent_truth"]
    )
    out["truth_in_interval"] = in_interval(
        out["abscise_percent_truth"], out["abscise_percent_low_vision"], out["abscise_percent_high_vision"]
    )
    return out.sort_values(["start_day", "end_day"]).reset_index(drop=True)


# --------------------------------------------------------------------------------------------
# All at once


@dataclass
class FruitletEvaluation:
    """Everything :func:`evaluate` computes (see the module docstring)."""

    days: list[dt.date]
    matches: pd.DataFrame
    detection: dict[str, float]
    errors: pd.DataFrame
    fit: dict[str, float]
    size_stats: pd.DataFrame
    association: dict[str, float]
    growth: pd.DataFrame
    notes: list[str] = field(default_factory=list)
    #: :func:`abscise_budget`: the abscise percent from the truth to the pipeline, step by step.
    budget: pd.DataFrame | None = None


def evaluate(
    sizes: pd.DataFrame,
    tracks: pd.DataFrame,
    truth: pd.DataFrame,
    *,
    baseline_m: float,
    growth_summary: pd.DataFrame | None = None,
) -> FruitletEvaluation:
    """Evaluate the fruitlet pipeline's tables against the truth.

    Args:
        sizes: ``fruitlet_sizes`` rows.
        tracks: ``fruitlet_tracks`` rows.
        truth: ``TRUTH/fruitlets.csv`` rows (:func:`load_truth`).
        baseline_m: the rig's baseline in metres (for the matching gate).
        growth_summary: the pipeline's ``growth_summary`` rows (its ``vision`` rows are used);
            ``None``: recomputed from ``sizes`` and ``tracks`` with the growth model.
    """
    s, t = _clean_sizes(sizes), _clean_truth(truth)
    days = sorted(set(t["day"]))
    matches = match_detections(s, t, baseline_m=baseline_m)
    joined = _joined(matches, s, t)
    errors, fit = size_errors(joined)
    notes = []
    if growth_summary is None or not len(growth_summary):
        notes.append(
            "vision growth recomputed from fruitlet_sizes ⋈ fruitlet_tracks (no growth_summary rows)"
        )
        growth_summary = vision_growth(s, tracks)
    return FruitletEvaluation(
        days=days,
        matches=matches,
        detection=detection_metrics(joined),
        errors=errors,
        fit=fit,
        size_stats=size_statistics(s, t),
        association=association_metrics(joined, tracks, days),
        growth=growth_comparison(truth_growth(t), growth_summary),
        notes=notes,
        budget=abscise_budget(joined, tracks, t, growth_summary) if len(tracks) else None,
    )
