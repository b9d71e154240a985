"""Fruitlet evaluation against truth (smallcrop_pipelines.evaluation.fruitlets), on hand-made tables."""

from __future__ import annotations

import datetime as dt
import math

import numpy as np
import pandas as pd
import pytest

from smallcrop_pipelines.evaluation import fruitlets as ev
from smallcrop_pipelines.growth import model as growth_model

D1, D2 = dt.date(2021, 5, 18), dt.date(2021, 5, 21)
B = 0.06  # baseline, m
# a 6 mm fruit at disparity 300 px has a projected radius of 0.003 * 300 / 0.06 = 15 px
DISP = 300.0


def _truth(rows):
    return pd.DataFrame(rows, columns=list(ev.TRUTH_COLUMNS))


def _sizes(rows):
    cols = [
        "day",
        "capture",
        "detection_id",
        "in_cluster",
        "u_px",
        "v_px",
        "major_px",
        "disparity_px",
        "diameter_mm",
    ]
    frame = pd.DataFrame(rows, columns=cols)
    frame.insert(2, "tag_id", 7)
    frame["score"] = 0.9
    frame["minor_px"] = frame["major_px"]
    return frame


def _tracks(rows):
    return pd.DataFrame(rows, columns=["day", "capture", "detection_id", "tag_id", "track_id"])


# day 1: fruit 1, 2 in-cluster and well visible, 3 neighbour, 4 in-cluster but mostly hidden, 5 hidden
TRUTH_D1 = [
    ("2021-05-18", "c000", 1, 7, "true", 100.0, 100.0, 6.0, 1.0),
    ("2021-05-18", "c000", 2, 7, "true", 130.0, 100.0, 6.0, 0.6),
    ("2021-05-18", "c000", 3, 7, "false", 300.0, 300.0, 6.0, 1.0),
    ("2021-05-18", "c000", 4, 7, "true", 500.0, 500.0, 6.0, 0.3),
    ("2021-05-18", "c000", 5, 7, "true", 50.0, 50.0, 6.0, 0.0),
]
SIZES_D1 = [
    (D1, "fruitlets/2021-05-18/c000", 0, True, 102.0, 101.0, 30.0, DISP, 6.4),  # fruit 1
    (D1, "fruitlets/2021-05-18/c000", 1, True, 125.0, 100.0, 30.0, DISP, 5.7),  # fruit 2
    (D1, "fruitlets/2021-05-18/c000", 2, False, 300.0, 310.0, 30.0, DISP, 6.0),  # fruit 3
    (D1, "fruitlets/2021-05-18/c000", 3, True, 700.0, 700.0, 30.0, DISP, 6.0),  # nothing there
]


def test_matching_is_one_to_one_gated_and_by_capture_name():
    m = ev.match_detections(_sizes(SIZES_D1), _truth(TRUTH_D1), baseline_m=B)
    pairs = m.dropna(subset=["fruit_id", "detection_id"])
    assert dict(zip(pairs["detection_id"], pairs["fruit_id"], strict=True)) == {0: 1, 1: 2, 2: 3}
    assert pairs["gate_px"].tolist() == pytest.approx([15.0] * 3)
    assert m[m["detection_id"].isna()]["fruit_id"].tolist() == [4]  # fruit 5 (hidden) is not matchable
    assert m[m["fruit_id"].isna()]["detection_id"].tolist() == [3]
    assert m["capture"].unique().tolist() == ["c000"]
    # two detections on one fruit: only one is matched (the nearer one)
    two = _sizes([SIZES_D1[0], (D1, "c000", 9, True, 99.0, 100.0, 30.0, DISP, 6.1)])
    m2 = ev.match_detections(two, _truth(TRUTH_D1[:1]), baseline_m=B)
    assert m2.dropna(subset=["fruit_id", "detection_id"])["detection_id"].tolist() == [9]
    # the gate is the truth fruit's projected radius: 16 px away from a 15 px radius fruit is no match
    far = _sizes([(D1, "c000", 0, True, 116.0, 100.0, 30.0, DISP, 6.0)])
    assert ev.match_detections(far, _truth(TRUTH_D1[:1]), baseline_m=B)["detection_id"].isna().sum() == 1
    near = _sizes([(D1, "c000", 0, True, 114.0, 100.0, 30.0, DISP, 6.0)])
    assert ev.match_detections(near, _truth(TRUTH_D1[:1]), baseline_m=B).dropna().shape[0] == 1
    # a detection without disparity is gated by its own apparent radius (major_px / 2)
    nodisp = _sizes([(D1, "c000", 0, True, 110.0, 100.0, 24.0, np.nan, np.nan)])
    assert (
        ev.match_detections(nodisp, _truth(TRUTH_D1[:1]), baseline_m=B)
        .dropna(subset=["fruit_id", "detection_id"])
        .shape[0]
        == 1
    )
    nodisp = _sizes([(D1, "c000", 0, True, 110.0, 100.0, 18.0, np.nan, np.nan)])
    assert (
        ev.match_detections(nodisp, _truth(TRUTH_D1[:1]), baseline_m=B)
        .dropna(subset=["fruit_id", "detection_id"])
        .empty
    )
    # the wrong day never matches
    other_day = _sizes([(D2, "c000", 0, True, 100.0, 100.0, 30.0, DISP, 6.0)])
    assert (
        ev.match_detections(other_day, _truth(TRUTH_D1[:1]), baseline_m=B)
        .dropna(subset=["fruit_id", "detection_id"])
        .empty
    )


def test_matching_maximises_matches_not_greedy():
    """Greedy nearest-first would give X to A and leave Y unmatched; the assignment matches both."""
    # radius 6 px: disparity 120 -> 0.003 * 120 / 0.06 = 6
    truth = _truth(
        [
            ("2021-05-18", "c000", 1, 7, "true", 0.0, 0.0, 6.0, 1),
            ("2021-05-18", "c000", 2, 7, "true", 8.0, 0.0, 6.0, 1),
        ]
    )
    sizes = _sizes(
        [
            (D1, "c000", 10, True, 3.0, 0.0, 12.0, 120.0, 6.0),
            (D1, "c000", 11, True, -4.0, 0.0, 12.0, 120.0, 6.0),
        ]
    )
    pairs = ev.match_detections(sizes, truth, baseline_m=B).dropna(subset=["fruit_id", "detection_id"])
    assert dict(zip(pairs["detection_id"], pairs["fruit_id"], strict=True)) == {10: 2, 11: 1}


def _season():
    """Two days of one cluster; fruit 2 shrinks out of sight on day 2 (abscised)."""
    truth = _truth(
        TRUTH_D1
        + [
            ("2021-05-21", "c001", 1, 7, "true", 200.0, 200.0, 7.5, 1.0),
            ("2021-05-21", "c001", 3, 7, "false", 400.0, 400.0, 7.0, 1.0),
            ("2021-05-21", "c001", 4, 7, "true", 250.0, 200.0, 6.3, 0.9),
        ]
    )
    sizes = _sizes(
        SIZES_D1
        + [
            (D2, "c001", 0, True, 201.0, 200.0, 30.0, DISP, 7.9),  # fruit 1
            (D2, "c001", 1, True, 250.0, 201.0, 30.0, DISP, 6.0),  # fruit 4
            (D2, "c001", 2, True, 400.0, 402.0, 30.0, DISP, 7.0),  # fruit 3, classified wrongly
        ]
    )
    tracks = _tracks(
        [
            (D1, "c000", 0, 7, "7/a"),
            (D1, "c000", 1, 7, "7/b"),
            (D1, "c000", 3, 7, "7/c"),
            (D2, "c001", 0, 7, "7/a"),
            (D2, "c001", 1, 7, "7/b"),  # fruit 4 wrongly continues fruit 2's track
            (D2, "c001", 2, 7, "7/d"),
        ]
    )
    return sizes, tracks, truth


def test_metrics_equal_hand_computed_values():
    sizes, tracks, truth = _season()
    r = ev.evaluate(sizes, tracks, truth, baseline_m=B)
    d = r.detection
    # detectable truth: day 1 fruit 1-4, day 2 fruit 1, 3, 4 = 7; matched: 1, 2, 3 | 1, 4, 3 = 6
    assert (d["n_truth"], d["n_matched"], d["n_detections"]) == (7, 6, 7)
    assert d["recall"] == pytest.approx(6 / 7) and d["precision"] == pytest.approx(6 / 7)
    # target: day 1 fruit 1, 2; day 2 fruit 1, 4 -> all matched
    assert (d["n_target"], d["n_target_matched"], d["recall_target"]) == (4, 4, 1.0)
    # classification over matched pairs: only day-2 fruit 3 is wrong
    assert d["classification_accuracy"] == pytest.approx(5 / 6)
    # in-cluster detections: day 1 dets 0, 1, 3; day 2 dets 0, 1, 2 -> matched to in-cluster truth: 4
    assert d["precision_in_cluster"] == pytest.approx(4 / 6)
    # sizing on the target pairs: errors day 1 +0.4, -0.3; day 2 +0.4, -0.3
    e = r.errors.set_index("day")
    assert e.loc[D1, "mae_mm"] == pytest.approx(0.35) and e.loc[D2, "mae_mm"] == pytest.approx(0.35)
    assert e.loc[D1, "mape_percent"] == pytest.approx((0.4 / 6 + 0.3 / 6) / 2 * 100)
    assert e.loc[D2, "mape_percent"] == pytest.approx((0.4 / 7.5 + 0.3 / 6.3) / 2 * 100)
    assert e.loc["all", "n"] == 4 and e.loc["all", "bias_mm"] == pytest.approx(0.05)
    t, v = np.array([6.0, 6.0, 7.5, 6.3]), np.array([6.4, 5.7, 7.9, 6.0])
    assert r.fit["r2_fit"] == pytest.approx(np.corrcoef(t, v)[0, 1] ** 2)
    assert r.fit["r2_identity"] == pytest.approx(1 - np.sum((v - t) ** 2) / np.sum((t - t.mean()) ** 2))
    # Table 5.1 rows
    st = r.size_stats.set_index(["day", "source"])
    assert st.loc[(D1, "vision"), "n"] == 3  # in-cluster detections of day 1
    assert st.loc[(D1, "vision"), "mean_mm"] == pytest.approx((6.4 + 5.7 + 6.0) / 3)
    assert st.loc[(D1, "truth"), "n"] == 4 and st.loc[(D1, "truth_target"), "n"] == 2
    assert st.loc[(D2, "truth"), "std_mm"] == pytest.approx(np.std([7.5, 6.3], ddof=1))
    # tracks: in-cluster fruit matched on both days: fruit 1 (same track 7/a) -> 1 of 1 pair;
    # fruit 3 is not in-cluster; purity over the tracked detections of in-cluster truth fruit:
    # 7/a holds fruit 1 twice, 7/b fruit 2 and fruit 4 -> 3 of 4
    a = r.association
    assert (a["n_pairs"], a["association_accuracy"]) == (1, 1.0)
    assert a["track_purity"] == pytest.approx(3 / 4) and a["n_tracks"] == 2


def test_broken_detections_lower_recall_and_precision():
    sizes, tracks, truth = _season()
    good = ev.evaluate(sizes, tracks, truth, baseline_m=B).detection
    shifted = sizes.copy()
    shifted.loc[shifted.index[:3], "u_px"] += 40.0  # three detections off their fruit
    broken = ev.evaluate(shifted, tracks, truth, baseline_m=B).detection
    assert broken["recall"] < good["recall"] and broken["precision"] < good["precision"]
    assert broken["recall_target"] < good["recall_target"]
    empty = ev.evaluate(sizes.iloc[:0], tracks.iloc[:0], truth, baseline_m=B)
    assert empty.detection["recall"] == 0.0 and math.isnan(empty.detection["precision"])


def test_wrong_tracks_lower_association_accuracy():
    sizes, tracks, truth = _season()
    bad = tracks.copy()
    bad.loc[bad["track_id"] == "7/a", "track_id"] = ["7/a", "7/x"]
    a = ev.evaluate(sizes, bad, truth, baseline_m=B).association
    assert a["association_accuracy"] == 0.0
    untracked = ev.evaluate(sizes, tracks[tracks["track_id"] != "7/a"], truth, baseline_m=B).association
    assert untracked["association_accuracy"] == 0.0 and untracked["n_untracked_matched"] == 2


def test_growth_side_by_side_with_the_model_on_truth():
    """Truth growth is Greene's model on the truth sizes; vision growth from its summary rows."""
    days = [D1, D2]
    rows = []
    growths = [2.0, 1.8, 0.5, 1.5, 0.2]
    for k, g in enumerate(growths):
        rows.append((days[0].isoformat(), "c000", k, 7, "true", 10.0 * k, 0.0, 6.0, 1.0))
        rows.append((days[1].isoformat(), "c000", k, 7, "true", 10.0 * k, 0.0, 6.0 + g, 1.0))
    rows.append((days[0].isoformat(), "c000", 9, 7, "true", 500.0, 0.0, 5.0, 1.0))  # abscised by day 2
    truth = _truth(rows)
    summary = ev.truth_growth(ev._clean_truth(truth))
    # 5 growths: top max(1, ceil(0.75)) = 1 -> MFG = 2.0; below 1.0: 0.5 and 0.2 -> 40 %
    assert summary["mfg_mm"].iloc[0] == pytest.approx(2.0)
    assert summary["abscise_percent"].iloc[0] == pytest.approx(40.0)
    assert summary["n_missing"].iloc[0] == 1
    vision = pd.DataFrame(
        {
            "source": ["vision", "caliper"],
            "start_day": [D1, D1],
            "end_day": [D2, D2],
            "n_fruitlets": [4, 5],
            "n_missing": [1, 0],
            "n_outliers": [0, 0],
            "mfg_mm": [1.9, 9.0],
            "abscise_percent": [50.0, 0.0],
        }
    )
    comp = ev.growth_comparison(summary, vision)
    assert len(comp) == 1
    row = comp.iloc[0]
    assert row["mfg_diff_mm"] == pytest.approx(-0.1) and row["abscise_diff_points"] == pytest.approx(10.0)
    assert row["n_fruitlets_truth"] == 5 and row["n_fruitlets_vision"] == 4
    assert np.isnan(row["abscise_corrected_diff_points"])  # a summary without the corrected column
    vision["abscise_percent_corrected"] = [44.5, 1.0]
    row = ev.growth_comparison(summary, vision).iloc[0]
    assert row["abscise_corrected_diff_points"] == pytest.approx(4.5)  # vision's, against the truth's 40 %
    assert pd.isna(row["truth_in_interval"])  # no interval columns
    vision["abscise_percent_low"], vision["abscise_percent_high"] = [30.0, 0.0], [55.0, 9.0]
    row = ev.growth_comparison(summary, vision).iloc[0]
    assert row["abscise_percent_low_vision"] == 30.0 and bool(row["truth_in_interval"])  # 40 in 30..55
    vision["abscise_percent_low"] = [41.0, 0.0]
    assert not ev.growth_comparison(summary, vision).iloc[0]["truth_in_interval"]


def test_vision_growth_recomputed_from_sizes_and_tracks():
    sizes, tracks, truth = _season()
    r = ev.evaluate(sizes, tracks, truth, baseline_m=B)
    assert r.notes  # no growth_summary given
    # vision tracks 7/a: 6.4 -> 7.9 (1.5), 7/b: 5.7 -> 6.0 (0.3); 7/c on day 1 only (missing)
    expect = growth_model.growth_tables(
        pd.DataFrame(
            {
                "track_id": ["7/a", "7/b", "7/c", "7/a", "7/b"],
                "tag_id": 7,
                "day": [D1, D1, D1, D2, D2],
                "diameter_mm": [6.4, 5.7, 6.0, 7.9, 6.0],
            }
        ),
        "vision",
    )[1]
    row = r.growth.iloc[0]
    assert row["mfg_mm_vision"] == pytest.approx(expect["mfg_mm"].iloc[0])
    assert row["abscise_percent_vision"] == pytest.approx(expect["abscise_percent"].iloc[0])
    assert row["n_missing_vision"] == 1


def test_vision_growth_takes_the_tracks_cluster_class_as_the_pipeline_does():
    """With ``fruitlet_tracks.in_cluster`` (the track's majority class) a detection classified out
    of its cluster on one day keeps its size, as in the ``fruitlet_growth`` asset."""
    sizes, tracks, _truth_rows = _season()
    own = ev.vision_growth(ev._clean_sizes(sizes), tracks)
    sizes.loc[(sizes["day"] == D2) & (sizes["detection_id"] == 0), "in_cluster"] = False  # 7/a on day 2
    assert (
        ev.vision_growth(ev._clean_sizes(sizes), tracks)["n_missing"].iloc[0] == own["n_missing"].iloc[0] + 1
    )
    by_track = tracks.assign(in_cluster=tracks["track_id"] != "7/d")
    again = ev.vision_growth(ev._clean_sizes(sizes), by_track)
    assert again["n_missing"].iloc[0] == own["n_missing"].iloc[0]
    assert again["mfg_mm"].iloc[0] == pytest.approx(own["mfg_mm"].iloc[0])
    # and a track out of the cluster takes its detections out even where they were in
    out = ev.vision_growth(ev._clean_sizes(sizes), tracks.assign(in_cluster=tracks["track_id"] == "7/b"))
    assert out["n_fruitlets"].iloc[0] == 1


def test_load_truth_reads_the_simulator_csvs(tmp_path):
    truth = _truth(TRUTH_D1)
    truth.to_csv(tmp_path / "fruitlets.csv", index=False)
    fruit, growth = ev.load_truth(tmp_path)
    assert growth is None and fruit["day"].iloc[0] == D1 and fruit["in_cluster"].dtype == bool
    with pytest.raises(ValueError, match="missing column"):
        ev.match_detections(_sizes(SIZES_D1).drop(columns=["u_px"]), truth, baseline_m=B)


def test_benchmark_report_formats_every_table():
    """benchmarks/fruitlets.py's report on a hand-made evaluation (no pipeline run)."""
    from benchmarks import fruitlets as bench

    sizes, tracks, truth = _season()
    r = ev.evaluate(sizes, tracks, truth, baseline_m=B)
    timing = {"captures": 2, "pipeline_s": 1.5, "runs_s": 1.2, "steps_s": 1.0, "simulate_s": 2.0}
    steps = {"disparities": [0.3, 0.4], "fruitlet_masks": [0.2, 0.1], "fruitlet_tracks": [0.05]}
    text = bench.report(r, [D1, D2], timing, steps)
    for heading in ("Table 5.1", "Table 5.2", "Tables 5.3, 5.5", "Table 5.4", "Targets"):
        assert heading in text
    assert "| Day 1–4 |" in text and "RAFT-Stereo" in text and "0.750 s" in text  # 1.5 s / 2 captures
    assert "| detection recall on target fruit ≥ 95 % | 100.0 % | PASS |" in text
    # the hand-made season's two fruit are too few for a sampling interval
    assert (
        "vision AP 90 % interval" in text
        and "sampling interval (Day 1–4; not a target) | – | not measured" in text
    )
    assert bench.interval_cell(2.0, 17.25) == "2.0–17.2" and bench.interval_cell(float("nan"), 3.0) == "–"
    assert bench.known_flag(pd.NA) is None and bench.known_flag(np.True_) is True
    assert bench.season_days("4") == list(bench.THESIS_DAYS)
    assert bench.season_days("2021-05-01,2021-05-09") == ["2021-05-01", "2021-05-09"]
    assert len(bench.season_days("6")) == 6


def test_the_abscise_budget_separates_which_fruit_are_sized_from_their_size_error():
    sizes, tracks, truth = _season()
    # fruit 1 (track 7/a) is the one fruit tracked correctly on both days; unsize it on day 2
    unsized = sizes.copy()
    unsized.loc[(unsized["capture"] == "c001") & (unsized["detection_id"] == 0), "diameter_mm"] = np.nan
    full = ev.evaluate(sizes, tracks, truth, baseline_m=B).budget.iloc[0]
    cut = ev.evaluate(unsized, tracks, truth, baseline_m=B).budget.iloc[0]
    assert full["tracked_truth_sizes_n"] == full["sized_truth_sizes_n"] == 1
    # (a step with no fruit measured on both days has no summary row: NaN)
    assert cut["tracked_truth_sizes_n"] == 1 and np.nan_to_num(cut["sized_truth_sizes_n"]) == 0
    assert np.nan_to_num(cut["tracked_vision_sizes_n"]) == 0


def test_the_detection_benchmarks_oracle_growth_tracks_each_matched_cluster_fruit_as_itself():
    """benchmarks/detection.py --growth: Greene's model as if association and class were perfect."""
    from benchmarks import detection as bench

    sizes, tracks, truth = _season()
    s, t = ev._clean_sizes(sizes), ev._clean_truth(truth)
    joined = ev._joined(ev.match_detections(s, t, baseline_m=B), s, t)
    oracle = bench.oracle_growth(joined, sizes, truth).iloc[0]
    # in the cluster on both days: fruit 1 and 4 (2 abscised); detected on both days: fruit 1 only
    # (fruit 4 was missed on day 1); the neighbour (3), classified in-cluster on day 2, is in no track
    assert oracle["truth_n"] == 2
    assert oracle["tracked_truth_sizes_n"] == oracle["tracked_vision_sizes_n"] == oracle["vision_n"] == 1
    # the pipeline's own tracks continue fruit 2 with fruit 4: one more (wrong) growth there
    assert ev.evaluate(sizes, tracks, truth, baseline_m=B).budget.iloc[0]["vision_n"] == 2
    # fruit 1 is measured 0.4 mm large on both days: its growth is right
    assert bench.growth_errors(joined) == pytest.approx([0.0], abs=1e-9)


def test_growth_noise_alone_moves_the_abscise_percent_up_and_none_leaves_it():
    """benchmarks/detection.py --growth: the shift that growth noise alone gives (noise_shift)."""
    from benchmarks import detection as bench

    # 20 fruit growing 1 mm over the two days, 3 of them slow (0.1 mm): 15 % abscise
    rows = []
    for k in range(20):
        d1 = 5.0 + 0.05 * k
        rows.append(("2021-05-18", "c000", k, 7, "true", 10.0 * k, 10.0, d1, 1.0))
        rows.append(("2021-05-21", "c001", k, 7, "true", 10.0 * k, 10.0, d1 + (0.1 if k < 3 else 1.0), 1.0))
    truth = _truth(rows)
    assert bench.noise_shift(truth, 0.0)["noise_shift"].tolist() == pytest.approx([0.0])
    # noise widens the fastest growers' tail (a larger MFG) and pushes normal growers under half of it
    assert bench.noise_shift(truth, 0.3, draws=50)["noise_shift"].iloc[0] > 5.0
