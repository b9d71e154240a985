"""Fruitlet benchmark: a simulated season through the fruitlet pipeline, next to thesis Tables 5.1–5.5.

Run ``.venv/bin/python benchmarks/fruitlets.py [--clusters 40] [--days 4] [--seed S] [--out DIR]
[--encoding E] [--write]``. It

1. simulates a season (:func:`smallcrop_pipelines.sim.season.simulate_fruitlet_season`; 1440×1080,
   one capture per cluster per day; ``--days 4`` gives the thesis' days 1, 4, 6 and 8; ``--encoding
   srgb``: stored as a camera's sRGB images, the same scenes) into
   ``DIR/captures`` with its truth in ``DIR/truth``;
2. runs the pipeline through Dagster exactly as ``smallcrop run fruitlets`` does
   (:func:`smallcrop_pipelines.runner.run_fruitlets`) into ``DIR/out``, timing it end to end;
3. reads ``fruitlet_sizes``, ``fruitlet_tracks`` and ``growth_summary`` from ``DIR/out/smallcrop.duckdb``
   (read-only) and evaluates them against the truth
   (:mod:`smallcrop_pipelines.evaluation.fruitlets`);
4. reads the step durations per asset from the Dagster instance in ``DIR/out/.dagster``
   (STEP_START → STEP_SUCCESS of every run's event log);
5. prints size statistics per day (Table 5.1), MAE/MAPE per day (Table 5.2), R², MFG and abscise
   percent (Tables 5.3/5.5; beside it the noise-corrected percent, ``growth_summary``'s
   ``abscise_percent_corrected``, against the whole season and against the same fruit's true
   sizes), per-module runtimes (Table 5.4), detection, classification and association, each
   beside the thesis' numbers, and the issue's targets with PASS/FAIL (rows that are not
   targets say so);
6. times the work of ``fruitlet_tracks`` with each associator of ``--associators`` (default
   ``hungarian,gnn``) on the stored season, side by side in this process, with the association
   accuracy and abscise percent each one gives (*Associators side by side*).

``--write`` replaces the fruitlet section of ``BENCHMARKS.md`` (machine, date, seed, versions).
``--evaluate-only`` skips steps 1–2 and evaluates what ``DIR`` already holds. Without a
pipeline (no ``run_fruitlets`` yet) it stops with exit status 2 and prints no results.
"""

from __future__ import annotations

import argparse
import datetime as dt
import math
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.stereo import machine, write_section  # noqa: E402

BEGIN, END = "<!-- fruitlets:begin -->", "<!-- fruitlets:end -->"
#: A seed no test, benchmark or development try of this repository uses (they use 0–12, 21–41, 99, 2027).
DEFAULT_SEED = 52_021
THESIS_DAYS = ("2021-05-18", "2021-05-21", "2021-05-23", "2021-05-25")  # Day 1, 4, 6, 8

# Thesis ch. 5 (Stereo vision for small crops), copied from the text.
#: Table 5.1: CVSP mean, median, std; CM mean, median, std (mm).
THESIS_5_1 = {
    "Day 1": (6.41, 6.25, 1.45, 5.45, 5.30, 1.21),
    "Day 4": (8.18, 8.07, 1.63, 7.58, 7.40, 1.68),
    "Day 6": (9.32, 9.29, 2.15, 9.01, 9.10, 2.19),
    "Day 8": (9.83, 9.80, 2.35, 9.53, 9.60, 2.37),
}
#: Table 5.2: CM mean (mm), MAE (mm), MAPE (%).
THESIS_5_2 = {
    "Day 1": (5.45, 1.04, 21.3),
    "Day 4": (7.58, 0.749, 11.1),
    "Day 6": (9.01, 0.691, 8.67),
    "Day 8": (9.53, 0.719, 8.45),
}
THESIS_R2 = 0.826  # Fig. 5.13, linear fit CM vs CVSP
#: Tables 5.3 (CVSP, sizing with hand ids) and 5.5 (FGMP, end to end): MFG (mm), CM MFG, AP (%), CM AP.
THESIS_5_3 = ("Day 4-8", 3.76, 4.00, 55.6, 54.8)
THESIS_5_5 = ("Day 4-8", 3.89, 4.00, 57.6, 54.8)
#: Table 5.4: mean, median, std (s) per module on an RTX 3070; association 0.570 ± 0.0224 s per pair.
THESIS_5_4 = {
    "RAFT-Stereo": (4.05, 4.03, 0.144),
    "Mask R-CNN": (0.205, 0.203, 0.0198),
    "pix2pix": (0.0683, 0.0650, 0.0400),
    "Sizing": (0.0189, 0.0184, 0.00686),
    "Total": (4.34, 4.32, 0.152),
}
THESIS_ASSOCIATION_S = (0.570, 0.0224)
#: Which thesis module an asset step corresponds to (by a word in its name).
THESIS_MODULE_OF = (
    ("dispar", "RAFT-Stereo"),
    ("detect", "Mask R-CNN + pix2pix"),
    ("segment", "Mask R-CNN + pix2pix"),
    ("mask", "Mask R-CNN + pix2pix"),
    ("siz", "Sizing"),
    ("track", "association (0.570 s per image pair)"),
)
# The targets.
TARGET_RECALL = 0.95
TARGET_MAE_MM = 0.5
TARGET_AP_POINTS = 2.0
TARGET_S_PER_CAPTURE = 1.0


# --------------------------------------------------------------------------------------------
# Formatting


def _cell(value: object, digits: int = 2) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def md_table(header: list[str], rows: list[list[object]], digits: int = 2) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(_cell(v, digits) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def _pct(x: float) -> str:
    return "–" if x is None or math.isnan(x) else f"{100 * x:.1f} %"


def day_labels(days: list[dt.date]) -> dict[dt.date, str]:
    return {d: f"Day {(d - days[0]).days + 1}" for d in days}


# --------------------------------------------------------------------------------------------
# Runtimes from the Dagster instance


def step_durations(out: Path) -> tuple[dict[str, list[float]], list[float]]:
    """``({step_key: [seconds per run]}, [run seconds])`` from every run of the instance in OUT."""
    import dagster as dg

    from smallcrop_pipelines.runner import open_instance

    instance = open_instance(out)
    steps: dict[str, list[float]] = defaultdict(list)
    runs: list[float] = []
    kinds = {dg.DagsterEventType.STEP_START, dg.DagsterEventType.STEP_SUCCESS}
    for record in instance.get_run_records():
        if record.start_time and record.end_time:
            runs.append(record.end_time - record.start_time)
        started: dict[str, float] = {}
        for entry in instance.all_logs(record.dagster_run.run_id, of_type=kinds):
            event = entry.dagster_event
            if event is None or entry.step_key is None:
                continue
            if event.event_type == dg.DagsterEventType.STEP_START:
                started[entry.step_key] = entry.timestamp
            elif entry.step_key in started:
                steps[entry.step_key].append(entry.timestamp - started.pop(entry.step_key))
    return dict(steps), runs


def _thesis_module(step: str) -> str:
    name = step.lower()
    return next((label for word, label in THESIS_MODULE_OF if word in name), "")


def runtime_table(steps: dict[str, list[float]], n_captures: int) -> str:
    rows = []
    for step in sorted(steps, key=lambda s: -sum(steps[s])):
        d = steps[step]
        rows.append(
            [
                step,
                len(d),
                sum(d) / n_captures,
                statistics.mean(d),
                statistics.median(d),
                statistics.stdev(d) if len(d) > 1 else float("nan"),
                _thesis_module(step),
            ]
        )
    table = md_table(
        ["asset step", "steps run", "s per capture", "mean s per step", "median s", "std s", "thesis module"],
        rows,
        digits=3,
    )
    thesis = md_table(
        ["thesis module (RTX 3070)", "mean s", "median s", "std s"],
        [[k, *v] for k, v in THESIS_5_4.items()],
        digits=4,
    )
    return f"{table}\n\nThesis Table 5.4 (per image):\n\n{thesis}"


# --------------------------------------------------------------------------------------------
# Report


def report(result, days: list[dt.date], timing: dict[str, float], steps: dict[str, list[float]]) -> str:
    from smallcrop_pipelines.evaluation.fruitlets import BUDGET_STEPS, TARGET_MIN_VISIBLE

    labels = day_labels(days)
    thesis_labels = list(THESIS_5_1)
    same_days = [d.isoformat() for d in days] == list(THESIS_DAYS)
    d, a, fit = result.detection, result.association, result.fit
    out: list[str] = []

    out.append("### Detection and classification (in-cluster truth fruit at least half visible = target)\n")
    out.append(
        md_table(
            ["measure", "ours", "target"],
            [
                [
                    "recall, target fruit",
                    f"{_pct(d['recall_target'])} ({d['n_target_matched']}/{d['n_target']})",
                    "≥ 95 %",
                ],
                [
                    "recall, every visible truth fruit",
                    f"{_pct(d['recall'])} ({d['n_matched']}/{d['n_truth']})",
                    "",
                ],
                ["precision, all detections", f"{_pct(d['precision'])} of {d['n_detections']}", ""],
                [
                    "precision, in-cluster detections",
                    f"{_pct(d['precision_in_cluster'])} of {d['n_in_cluster_detections']}",
                    "",
                ],
                ["cluster / non-cluster accuracy, matched", _pct(d["classification_accuracy"]), ""],
                ["target fruit classified in-cluster", _pct(d["target_classified_in_cluster"]), ""],
            ],
        )
    )
    out.append(
        f"\nMatching: Hungarian per capture on centre distance, gated by the truth fruit's projected radius "
        f"(D/2 · disparity / baseline); target = in-cluster, visible_fraction ≥ {TARGET_MIN_VISIBLE}.\n"
    )

    out.append("### Size statistics per day (Table 5.1; mm)\n")
    st = result.size_stats.set_index(["day", "source"])
    rows = []
    for i, day in enumerate(days):
        v, t = st.loc[(day, "vision")], st.loc[(day, "truth")]
        th = THESIS_5_1.get(thesis_labels[i]) if same_days else None
        rows.append(
            [
                labels[day],
                int(v["n"]),
                v["mean_mm"],
                v["median_mm"],
                v["std_mm"],
                v["min_mm"],
                v["max_mm"],
                int(t["n"]),
                t["mean_mm"],
                t["median_mm"],
                t["std_mm"],
                t["min_mm"],
                t["max_mm"],
                *(th if th else [None] * 6),
            ]
        )
    out.append(
        md_table(
            [
                "day",
                "vision n",
                "mean",
                "median",
                "std",
                "min",
                "max",
                "truth n",
                "mean",
                "median",
                "std",
                "min",
                "max",
                "thesis CVSP mean",
                "med",
                "std",
                "thesis CM mean",
                "med",
                "std",
            ],
            rows,
        )
    )
    out.append(
        "\nvision: in-cluster detections; truth: every in-cluster fruit present that day (as calipers).\n"
    )

    out.append("### Sizing error per day vs truth (Table 5.2; matched target fruit)\n")
    e = result.errors.set_index("day")
    rows = []
    for i, day in enumerate(days):
        if day not in e.index:
            continue
        r = e.loc[day]
        th = THESIS_5_2.get(thesis_labels[i]) if same_days else None
        rows.append(
            [
                labels[day],
                int(r["n"]),
                r["truth_mean_mm"],
                r["mae_mm"],
                r["mape_percent"],
                r["bias_mm"],
                *(th if th else [None] * 3),
            ]
        )
    overall = e.loc["all"]
    rows.append(
        [
            "all",
            int(overall["n"]),
            overall["truth_mean_mm"],
            overall["mae_mm"],
            overall["mape_percent"],
            overall["bias_mm"],
            None,
            None,
            None,
        ]
    )
    out.append(
        md_table(
            [
                "day",
                "n",
                "truth mean mm",
                "MAE mm",
                "MAPE %",
                "bias mm",
                "thesis CM mean",
                "thesis MAE",
                "thesis MAPE %",
            ],
            rows,
            digits=3,
        )
    )
    out.append(
        f"\nR² (linear fit, as Fig. 5.13): {_cell(fit['r2_fit'], 3)} (thesis {THESIS_R2}); "
        f"R² against measured = truth: {_cell(fit['r2_identity'], 3)}; fit slope {_cell(fit['slope'], 3)}, "
        f"intercept {_cell(fit['intercept'], 3)} mm; matched target fruit without a size: {fit['n_unsized']}.\n"
    )

    out.append(
        "### Growth: MFG and abscise percent, vision vs the growth model on the truth (Tables 5.3, 5.5)\n"
    )
    rows = []
    for g in result.growth.itertuples(index=False):
        pair = f"{labels.get(g.start_day, g.start_day)}–{labels.get(g.end_day, g.end_day)}".replace(
            "Day ", ""
        )
        rows.append(
            [
                f"Day {pair}",
                g.n_fruitlets_vision,
                g.n_fruitlets_truth,
                g.mfg_mm_vision,
                g.mfg_mm_truth,
                g.abscise_percent_vision,
                g.abscise_percent_truth,
                g.abscise_diff_points,
                sampling_error_points(g.abscise_percent_truth, g.n_fruitlets_vision),
                g.abscise_percent_corrected_vision,
                g.abscise_corrected_diff_points,
                interval_cell(g.abscise_percent_low_vision, g.abscise_percent_high_vision),
                {True: "yes", False: "no", None: "–"}[known_flag(g.truth_in_interval)],
            ]
        )
    out.append(
        md_table(
            [
                "days",
                "vision n",
                "truth n",
                "vision MFG mm",
                "truth MFG mm",
                "vision AP %",
                "truth AP %",
                "AP diff (points)",
                "sampling s.e. (points)",
                "vision AP corrected %",
                "corrected diff (points)",
                "vision AP 90 % interval",
                "truth inside",
            ],
            rows,
        )
    )
    out.append(
        "\nSampling s.e.: the standard error of an abscise percent counted on `vision n` fruit drawn at "
        "random from fruit whose rate is the truth's, `100 √(p (1 − p) / n)`: the scatter that no "
        "sizing can remove at that many fruit (the 2-point target is below it on this season). "
        "*Corrected*: the `growth_summary` column `abscise_percent_corrected`, Greene's rule with the "
        "growth noise the season's own tracks imply taken out (`smallcrop_pipelines/growth/noise.py`; "
        "not the contract's `abscise_percent`, which the targets below judge). *90 % interval*: "
        "`growth_summary.abscise_percent_low` .. `abscise_percent_high`, the pipeline's own sampling "
        "interval (a bootstrap over the fruit it sized; `smallcrop_pipelines/growth/model.py`), which "
        "does not cover measurement noise.\n"
    )
    out.append(
        f"\nThesis {THESIS_5_3[0]}: CVSP MFG {THESIS_5_3[1]} mm vs CM {THESIS_5_3[2]} mm, AP {THESIS_5_3[3]} % vs "
        f"{THESIS_5_3[4]} % (Table 5.3, fruit ids by hand); end to end (FGMP, Table 5.5) MFG {THESIS_5_5[1]} mm, "
        f"AP {THESIS_5_5[3]} % vs {THESIS_5_5[4]} %.\n"
    )
    budget = getattr(result, "budget", None)
    if budget is not None and len(budget):
        out.append(
            "Where the abscise-percent gap comes from (Greene's model on: every in-cluster fruit with true "
            "sizes; only the fruit the pipeline detected and tracked correctly on both days, true sizes; "
            "of those only the ones it sized on both days, true sizes; the same with the pipeline's sizes; "
            "the pipeline; its `abscise_percent_corrected`). The third column is what calipers on the "
            "fruit the pipeline sized would give — the comparison of thesis Table 5.3 (fruit ids by "
            "hand) — and the gap from it to the pipeline is the sizes' part; the gap from the truth to "
            "it, which fruit are seen and sized:\n"
        )
        rows = []
        for b in budget.itertuples(index=False):
            pair = f"{labels.get(b.start_day, b.start_day)}–{labels.get(b.end_day, b.end_day)}".replace(
                "Day ", ""
            )
            rows.append(
                [f"Day {pair}"]
                + [f"{getattr(b, f'{step}_ap'):.1f} ({getattr(b, f'{step}_n'):.0f})" for step in BUDGET_STEPS]
                + [f"{b.vision_apc:.1f}"]
            )
        out.append(
            md_table(
                [
                    "days",
                    "truth AP % (n)",
                    "tracked, true sizes",
                    "tracked and sized, true sizes",
                    "tracked and sized, vision sizes",
                    "pipeline",
                    "pipeline, noise-corrected",
                ],
                rows,
            )
            + "\n"
        )

    out.append("### Association (tracks across days)\n")
    out.append(
        f"Association accuracy (pairs of detections of one in-cluster truth fruit on consecutive days with the "
        f"same track_id): {_pct(a['association_accuracy'])} of {a['n_pairs']} pairs (thesis matching score 95.1 %); "
        f"track purity {_pct(a['track_purity'])} over {a['n_tracks']} tracks; matched in-cluster detections "
        f"without a track: {a['n_untracked_matched']}.\n"
    )

    n = timing["captures"]
    out.append(f"### Runtimes per module (Table 5.4), {n} captures\n")
    out.append(runtime_table(steps, n) if steps else "No step events in the instance.")
    out.append(
        "\n"
        + md_table(
            ["end to end", "s per capture"],
            [
                [
                    "`run_fruitlets` wall time / captures (Dagster overhead included)",
                    timing["pipeline_s"] / n,
                ],
                ["Dagster runs (start → end) / captures", timing["runs_s"] / n],
                ["sum of asset steps / captures", timing["steps_s"] / n],
                ["simulation (not part of the pipeline) / captures", timing["simulate_s"] / n],
            ],
            digits=3,
        )
    )
    out.append(f"\nThesis: {THESIS_5_4['Total'][0]} s per image (RTX 3070), most of it RAFT-Stereo.\n")

    wall = not math.isnan(timing["pipeline_s"])
    e2e = timing["pipeline_s"] if wall else timing["runs_s"]
    growth = result.growth
    ap = growth["abscise_diff_points"].abs()
    pair_name, pair_ap = thesis_pair_ap(growth, days)
    _, pair_apc = thesis_pair_ap(growth, days, "abscise_corrected_diff_points")
    inside = growth.loc[on_thesis_pair(growth, days), "truth_in_interval"]
    pair_in = known_flag(inside.iloc[0]) if len(inside) else None
    checks = [
        (
            "detection recall on target fruit ≥ 95 %",
            _pct(d["recall_target"]),
            d["recall_target"] >= TARGET_RECALL,
        ),
        (
            "MAE ≤ 0.5 mm (all days, target fruit)",
            f"{overall['mae_mm']:.3f} mm",
            overall["mae_mm"] <= TARGET_MAE_MM,
        ),
        (
            f"abscise percent within 2 points of the truth's ({pair_name}, as Table 5.3)",
            f"{pair_ap:.2f} points",
            None if math.isnan(pair_ap) else pair_ap <= TARGET_AP_POINTS,
        ),
        (
            f"noise-corrected abscise percent within 2 points ({pair_name}; not the target's column)",
            f"{pair_apc:.2f} points",
            None if math.isnan(pair_apc) else pair_apc <= TARGET_AP_POINTS,
        ),
        (
            "abscise percent within 2 points on every day pair (not a target; the spread)",
            f"max {ap.max():.2f} points" if len(ap) else "–",
            bool(len(ap)) and ap.max() <= TARGET_AP_POINTS,
        ),
        (
            f"truth's abscise percent inside the pipeline's 90 % sampling interval ({pair_name}; not a target)",
            "–" if pair_in is None else ("inside" if pair_in else "outside"),
            pair_in,
        ),
        *same_fruit_checks(getattr(result, "budget", None), pair_name, days),
        (
            "end to end ≤ 1.0 s per 1440×1080 capture",
            f"{e2e / n:.3f} s"
            + ("" if wall else " (sum of the Dagster runs: no wall time with --evaluate-only)"),
            None if math.isnan(e2e) else e2e / n <= TARGET_S_PER_CAPTURE,
        ),
    ]
    out.append("### Targets\n")
    verdict = {True: "PASS", False: "FAIL", None: "not measured"}
    out.append(md_table(["target", "ours", "met"], [[c, v, verdict[ok]] for c, v, ok in checks]))
    for note in result.notes:
        out.append(f"\nNote: {note}")
    return "\n".join(out)


# --------------------------------------------------------------------------------------------
# Running


def same_fruit_checks(budget, pair_name: str, days: list[dt.date]) -> list[tuple[str, str, bool | None]]:
    """Rows of the targets table that are not targets: the pipeline's abscise percent (as the
    contract's column, and noise-corrected) against Greene's model on the true sizes of the fruit
    it tracked and sized — what thesis Table 5.3 compares (vision and calipers on the same fruit):
    |difference| on the thesis's day pair and the largest over all pairs."""
    if budget is None or not len(budget):
        return []
    on_pair = on_thesis_pair(budget, days)
    rows = []
    for column, name in (("vision_ap", "abscise percent"), ("vision_apc", "noise-corrected abscise percent")):
        diff = (budget[column] - budget["sized_truth_sizes_ap"]).abs()
        at = float(diff[on_pair].iloc[0]) if on_pair.any() else float("nan")
        rows.append(
            (
                f"{name} within 2 points of the same fruit's true sizes, {pair_name} and every pair "
                "(not a target: Table 5.3's comparison)",
                f"{pair_name} {at:.2f}, largest {diff.max():.2f} points",
                None if math.isnan(at) else bool(at <= TARGET_AP_POINTS and diff.max() <= TARGET_AP_POINTS),
            )
        )
    return rows


def interval_cell(low: float, high: float) -> str:
    """``low–high`` (one decimal), or ``–`` without an interval (NaN)."""
    return "–" if math.isnan(low) or math.isnan(high) else f"{low:.1f}–{high:.1f}"


def known_flag(value) -> bool | None:
    """A nullable boolean cell as ``True``/``False``, or ``None`` where it is NA."""
    try:
        return bool(value)
    except TypeError:  # pd.NA
        return None


def on_thesis_pair(frame, days: list[dt.date]):
    """Which rows of a per-day-pair frame (``start_day``, ``end_day``) are the thesis' day pair
    (Day 4–8: the second capture day to the last, where fruit are ≥ 6 mm; the first to the last
    with fewer than three days)."""
    first = days[1] if len(days) >= 3 else days[0]
    return (frame["start_day"] == first) & (frame["end_day"] == days[-1])


def thesis_pair_ap(growth, days: list[dt.date], column: str = "abscise_diff_points") -> tuple[str, float]:
    """The thesis' day pair (:func:`on_thesis_pair`) and its abscise-percent difference
    (``column`` of :func:`growth_comparison`'s frame; vision − truth, points), absolute; NaN: no
    such row or no value."""
    labels = day_labels(days)
    first = days[1] if len(days) >= 3 else days[0]
    pair = growth[on_thesis_pair(growth, days)]
    pair_ap = float(abs(pair[column].iloc[0])) if len(pair) else float("nan")
    return f"{labels[first]}–{labels[days[-1]].replace('Day ', '')}", pair_ap


def compare_associators(
    captures: Path,
    out: Path,
    truth,
    days: list[dt.date],
    baseline_m: float,
    kinds: list[str],
    wall_s: float = float("nan"),
) -> str:
    """``fruitlet_tracks``' work (:func:`~smallcrop_pipelines.assets.fruitlets.season_tracks`: reading
    the observations and matching, not storing) with each associator on the stored season, side by
    side in this process, and what each gives (association accuracy, track purity, abscise percent
    from the growth model on its tracks). Each is run twice, alternating, and its faster run is
    kept: the first run in a process pays for imports (torch) that the pipeline's own season run
    has already paid here. The preset's associator is the one the pipeline ran (with its
    configuration, :func:`~smallcrop_pipelines.definitions.build_resources`); the others have
    their defaults."""
    from smallcrop_pipelines.assets.fruitlets import season_tracks
    from smallcrop_pipelines.definitions import build_resources
    from smallcrop_pipelines.evaluation.fruitlets import evaluate
    from smallcrop_pipelines.resources.association import ASSOCIATION_BACKENDS
    from smallcrop_pipelines.resources.stores import stores_for_out

    stores = stores_for_out(out)
    tables, arrays = stores["tables"], stores["arrays"]
    sizes = tables.read("fruitlet_sizes")
    n_captures = int(sizes.groupby(["day", "capture"]).ngroups) or 1
    configured = build_resources(captures, out)["association"]
    default = configured.describe()["name"]
    seconds: dict[str, list[float]] = defaultdict(list)
    frames = {}
    for _ in range(2):
        for kind in kinds:
            backend = configured if kind == default else ASSOCIATION_BACKENDS[kind]()
            t0 = time.perf_counter()
            frames[kind] = season_tracks(tables, arrays, backend)
            seconds[kind].append(time.perf_counter() - t0)
    rows = []
    for kind in kinds:
        result = evaluate(sizes, frames[kind], truth, baseline_m=baseline_m)
        a = result.association
        pair_name, pair_ap = thesis_pair_ap(result.growth, days)
        best = min(seconds[kind])
        rows.append(
            [
                f"{kind} (the default)" if kind == default else kind,
                f"{best:.2f}",
                f"{best / n_captures:.3f}",
                _pct(a["association_accuracy"]),
                _pct(a["track_purity"]),
                f"{pair_ap:.2f}",
                "–"
                if math.isnan(wall_s) or default not in seconds
                else f"{(wall_s + best - min(seconds[default])) / n_captures:.3f}",
            ]
        )
    table = md_table(
        [
            "associator",
            "fruitlet_tracks work s (best of 2)",
            "s per capture",
            "association accuracy",
            "track purity",
            f"abscise diff {pair_name} (points)",
            "end to end s per capture (estimated)",
        ],
        rows,
    )
    return (
        "### Associators side by side (this season, this process)\n\n"
        + table
        + "\n\nThe work of `fruitlet_tracks` (observations read from the stores, pairs matched; "
        "not the table's write) with each associator in turn on the season stored above; abscise "
        "percent from the growth model on each one's tracks (recomputed, so it can differ by "
        "rounding from the growth table above for the default). The season run is serial after the "
        "capture runs: a difference here adds to the end-to-end wall time one for one, so the last "
        "column is the `run_fruitlets` wall time of this run with the default's work swapped for "
        "each one's (an estimate: the rest of the run is taken as it was).\n"
    )


def season_days(days: str) -> list[str]:
    """``"4"`` -> the thesis' first 4 days (more: every 2 days after); else a comma-separated list."""
    if days.strip().isdigit():
        n = int(days)
        if n < 1:
            raise SystemExit("--days must be >= 1")
        out = list(THESIS_DAYS[:n])
        last = dt.date.fromisoformat(THESIS_DAYS[-1])
        out += [(last + dt.timedelta(days=2 * k)).isoformat() for k in range(1, n - len(THESIS_DAYS) + 1)]
        return out
    return [d.strip() for d in days.split(",") if d.strip()]


def versions() -> str:
    import cv2
    import dagster
    import duckdb
    import numpy

    try:
        commit = subprocess.run(
            ["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(REPO), "status", "--porcelain"], capture_output=True, text=True
        ).stdout
        commit += " + uncommitted changes" if dirty.strip() else ""
    except (OSError, subprocess.CalledProcessError):
        commit = "unknown"
    return (
        f"Python {platform.python_version()}, numpy {numpy.__version__}, OpenCV {cv2.__version__}, "
        f"Dagster {dagster.__version__}, DuckDB {duckdb.__version__}; commit {commit}"
    )


def sampling_error_points(truth_percent: float, n: int) -> float:
    """Binomial standard error (percentage points) of a percentage counted on ``n`` fruit whose
    true rate is ``truth_percent``; NaN without fruit or rate."""
    try:
        p, n = float(truth_percent) / 100.0, int(n)
    except (TypeError, ValueError):
        return float("nan")
    if not (n > 0 and 0.0 <= p <= 1.0):
        return float("nan")
    return 100.0 * math.sqrt(p * (1.0 - p) / n)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clusters", type=int, default=40)
    parser.add_argument(
        "--days", default="4", help="a number (thesis days 1, 4, 6, 8, ...) or YYYY-MM-DD,..."
    )
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED)
    parser.add_argument("--out", type=Path, default=None, help="work folder (default: a temporary one)")
    parser.add_argument(
        "--batch-size", type=int, default=None, help="captures per Dagster run (default: the runner's)"
    )
    parser.add_argument(
        "--encoding",
        default="linear",
        help="how the season's images are stored (simulate fruitlets --encoding: linear, srgb or a gamma)",
    )
    parser.add_argument("--write", action="store_true", help="update BENCHMARKS.md")
    parser.add_argument(
        "--evaluate-only", action="store_true", help="evaluate DIR as it is (no simulation or run)"
    )
    parser.add_argument(
        "--associators",
        default="hungarian,gnn",
        help="associators to time side by side on the stored season (comma-separated; '' for none)",
    )
    args = parser.parse_args(argv)
    if args.evaluate_only and args.out is None:
        parser.error("--evaluate-only needs --out DIR")
    with tempfile.TemporaryDirectory() as tmp:
        work = args.out or Path(tmp)
        return run(work, args)


def run(work: Path, args) -> int:
    from smallcrop_pipelines.capture.rig import load_rig
    from smallcrop_pipelines.evaluation.fruitlets import evaluate, load_truth
    from smallcrop_pipelines.sim.season import simulate_fruitlet_season
    from smallcrop_pipelines.storage.tables import TableStore

    root, truth_dir, out = work / "captures", work / "truth", work / "out"
    days = season_days(args.days)
    timing = {"simulate_s": float("nan"), "pipeline_s": float("nan")}
    if not args.evaluate_only:
        try:
            from smallcrop_pipelines.runner import run_fruitlets
        except ImportError:
            print(
                "benchmarks/fruitlets.py: the fruitlet pipeline (smallcrop_pipelines.runner.run_fruitlets) "
                "is not there yet; no results.",
                file=sys.stderr,
            )
            return 2
        t0 = time.perf_counter()
        simulate_fruitlet_season(
            root, truth_dir, n_clusters=args.clusters, days=days, seed=args.seed, encoding=args.encoding
        )
        timing["simulate_s"] = time.perf_counter() - t0
        print(
            f"simulated {args.clusters} clusters × {len(days)} days in {timing['simulate_s']:.0f} s",
            flush=True,
        )
        t0 = time.perf_counter()
        batch = {} if args.batch_size is None else {"batch_size": args.batch_size}
        result = run_fruitlets(root, out, progress=lambda message: None, **batch)
        timing["pipeline_s"] = time.perf_counter() - t0
        summary, season = result if isinstance(result, tuple) else (result, None)
        failed = list(getattr(summary, "failed", []) or [])
        if failed:
            print(f"{len(failed)} capture(s) failed, e.g. {failed[0]}", file=sys.stderr)
        if season is not None and not getattr(season, "success", True):
            print("the season run (tracks, growth) failed; see `smallcrop ui --out OUT`", file=sys.stderr)
        print(f"pipeline: {timing['pipeline_s']:.0f} s", flush=True)
    truth, _ = load_truth(truth_dir)
    n_captures = int(truth.groupby(["day", "capture"]).ngroups)
    if args.evaluate_only:  # describe the season DIR holds, not the arguments' defaults
        args.clusters = int(truth["tag_id"].nunique())
        days = sorted({d.isoformat() for d in truth["day"]})
        args.days = ",".join(days)
    store = TableStore(out / "smallcrop.duckdb")
    sizes, tracks = store.read("fruitlet_sizes"), store.read("fruitlet_tracks")
    summary_rows = store.read("growth_summary")
    result = evaluate(
        sizes,
        tracks,
        truth,
        baseline_m=load_rig(root / "rig.yaml").baseline_m,
        growth_summary=summary_rows[summary_rows["source"] == "vision"] if len(summary_rows) else None,
    )
    steps, runs = step_durations(out)
    timing.update(
        captures=n_captures,
        runs_s=sum(runs) if runs else float("nan"),
        steps_s=sum(sum(v) for v in steps.values()) if steps else float("nan"),
    )
    text = report(result, sorted(set(truth["day"])), timing, steps)
    kinds = [k.strip() for k in args.associators.split(",") if k.strip()]
    if kinds:
        text += "\n" + compare_associators(
            root,
            out,
            truth,
            sorted(set(truth["day"])),
            load_rig(root / "rig.yaml").baseline_m,
            kinds,
            wall_s=timing["pipeline_s"],
        )
    rig = load_rig(root / "rig.yaml")
    if args.evaluate_only:  # the season DIR holds: its seed is not known here
        seed, command = "seed not known", f"--evaluate-only --out {work}"
    else:
        seed = f"seed {args.seed}"
        command = f"--clusters {args.clusters} --days {args.days} --seed {args.seed}" + (
            "" if args.encoding == "linear" else f" --encoding {args.encoding}"
        )
    header = (
        "## Fruitlets (`benchmarks/fruitlets.py`)\n\n"
        f"Machine: {machine()}. Date: {dt.date.today().isoformat()}. {versions()}.\n"
        f"Season: {args.clusters} clusters × {len(days)} days ({', '.join(days)}), {seed}, "
        f"{rig.width}×{rig.height} (fx {rig.fx:g} px, baseline {rig.baseline_m:g} m), "
        f"{n_captures} captures, images stored {rig.encoding}. Command: `.venv/bin/python "
        f"benchmarks/fruitlets.py {command}`.\n"
    )
    print(header)
    print(text)
    if args.write:
        write_section(header + "\n" + text + "\n", BEGIN, END)
    return 0


if __name__ == "__main__":
    sys.exit(main())
