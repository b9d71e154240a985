"""Classical fruitlet detector benchmark: recall, precision, sizing and speed, without Dagster.

Run ``.venv/bin/python benchmarks/detection.py [--seeds 101,202] [--clusters 6] [--days 2]
[--compare [--compare-rev REV]] [--limit N] [--explain] [--growth] [--min-outline-seen F]
[--diameter-fit FIT] [--encoding E] [--left-only] [--width W --height H --fx F --baseline-m B]
[--downscale N] [--distance-m NEAR FAR]``. Per seed it

1. simulates a small season (:func:`smallcrop_pipelines.sim.season.simulate_fruitlet_season`,
   1440×1080, one capture per cluster per day; ``--days 2`` gives the thesis' days 1 and 8;
   ``--encoding srgb``: the same scenes stored as a camera's sRGB images; ``--width``,
   ``--height``, ``--fx``, ``--baseline-m``: another camera — the pipeline must hold its accuracy
   on any rig, nothing in it is tuned to the default's pixels; ``--distance-m NEAR FAR``: the
   hand-held camera held nearer or farther) and
   caches the captures, their SGBM disparities (over the band the ``disparities`` asset searches:
   :func:`~smallcrop_pipelines.stereo.disparity.search_band`) and cluster tags under
   ``/tmp/det_cache/`` (so a second run only segments);
2. per capture runs the in-process chain of the fruitlet pipeline: the left image
   (``ReplayStereoCamera.read``), ``SgbmDisparity().compute`` over the pipeline's fruitlet search range,
   ``detect_tags`` + ``cluster_tag``, :func:`~smallcrop_pipelines.fruitlets.classical.segment_fruitlets`
   and, as the segmentation resource does by default, the same on the part of the right image
   around the cluster (:func:`~smallcrop_pipelines.fruitlets.views.segment_right`; ``--left-only``:
   not), then :func:`~smallcrop_pipelines.fruitlets.views.size_views` (``--min-outline-seen``,
   ``--diameter-fit``: ``size_detection``'s ``min_outline_seen``, ``diameter_fit``), timing the
   segmentation of both images;
3. builds a ``fruitlet_sizes``-like frame and scores it with
   :mod:`smallcrop_pipelines.evaluation.fruitlets` (the matching the real benchmark uses).

``--explain`` lists each missed target fruit with the furthest stage a blob candidate at its centre
reached in the segmenter (``segment_fruitlets(..., explain=[])``, its
:data:`~smallcrop_pipelines.fruitlets.classical.EXPLAIN_STAGES`) and the values checked there, and
counts the misses per stage.

``--growth`` runs Greene's growth model (MFG, abscise percent per day pair) on each season's
detections as if association and cluster classification were perfect (each matched in-cluster
truth fruit is its own track; :func:`oracle_growth`), step by step as the fruitlet benchmark's
abscise budget (:func:`~smallcrop_pipelines.evaluation.fruitlets.abscise_budget`): every
in-cluster fruit with true sizes (the truth), the detected ones with true sizes, the sized ones
with true sizes, the sized ones with the detector's sizes. So what detection and sizing alone do to
the abscise percent is seen without the full Dagster run, and apart from association errors. It
also prints the error of the growths themselves (:func:`growth_errors`), per day pair how far
Gaussian noise of that std alone moves the truth's abscise percent (:func:`noise_shift`), and the
pipeline's abscise-percent error per day pair averaged over the seasons (short and long
intervals behave differently: noise decides the 2-day pairs, the sample the longer ones), each
beside the noise-corrected percent (``growth_summary.abscise_percent_corrected``,
:mod:`~smallcrop_pipelines.growth.noise`).

``--compare`` also runs the committed (``git show HEAD:``, or ``--compare-rev REV``) version of
the classical module on the same captures in the same process and prints both rows and the
speed ratio. Never develop on
the held-out seed 52021 (``benchmarks/fruitlets.py``) or the association evaluation seeds 9000–9199.
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import subprocess
import sys
import tempfile
import time
from functools import partial
from pathlib import Path

import numpy as np
import pandas as pd

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from smallcrop_pipelines.capture.rig import linear_rgb, normalise_encoding  # noqa: E402
from smallcrop_pipelines.evaluation.fruitlets import (  # noqa: E402
    BUDGET_STEPS,
    _clean_sizes,
    _clean_truth,
    _joined,
    abscise_budget,
    detection_metrics,
    in_interval,
    load_truth,
    match_detections,
    size_errors,
    vision_growth,
)
from smallcrop_pipelines.fruitlets.sizing import (  # noqa: E402
    DIAMETER_FIT,
    DIAMETER_FITS,
    MIN_OUTLINE_SEEN,
    size_record,
)
from smallcrop_pipelines.fruitlets.tags import TagDetection  # noqa: E402
from smallcrop_pipelines.fruitlets.views import segment_crop, segment_right, size_views  # noqa: E402

CACHE = Path("/tmp/det_cache")
DAYS = ("2021-05-18", "2021-05-21", "2021-05-23", "2021-05-25")  # thesis days 1, 4, 6, 8
FORBIDDEN = {52_021, *range(9000, 9200)}


def _days(n: int) -> list[str]:
    if n == 1:
        return [DAYS[0]]
    if n == 2:
        return [DAYS[0], DAYS[3]]
    return list(DAYS[:n])


def _npz(folder: Path, relpath: str) -> Path:
    return folder / (relpath.replace("/", "__") + ".npz")


def prepare(
    seed: int,
    clusters: int,
    n_days: int,
    encoding: str | float = "linear",
    camera: dict | None = None,
    downscale: int | None = None,
    distance_m: tuple[float, float] | None = None,
) -> tuple[Path, list[dict]]:
    """Simulate (once) and return the cache folder and its per-capture records (``encoding``: the
    images', ``simulate_fruitlet_season``'s; the same scenes for every encoding; ``camera``:
    ``width``, ``height``, ``fx``, ``baseline_m`` for another camera than the default;
    ``downscale``: SGBM's, default the resource's for that camera; ``distance_m``: the hand-held
    camera's range, default the simulator's)."""
    from smallcrop_pipelines.assets.stereo import StereoConfig
    from smallcrop_pipelines.fruitlets.tags import cluster_tag, detect_tags
    from smallcrop_pipelines.resources.cameras import ReplayStereoCamera
    from smallcrop_pipelines.resources.disparity import SgbmDisparity
    from smallcrop_pipelines.sim.generate import default_camera
    from smallcrop_pipelines.sim.season import DISTANCE_M, simulate_fruitlet_season
    from smallcrop_pipelines.stereo.disparity import auto_downscale, search_band

    stereo = StereoConfig()  # the pipeline's own search range for fruitlet captures
    distance, tolerance = stereo.working_distance_m("fruitlets"), stereo.depth_tolerance("fruitlets")
    folder = CACHE / f"s{seed}_c{clusters}_d{n_days}_w{distance:g}_t{tolerance:g}"
    if encoding != "linear":
        folder = folder.with_name(f"{folder.name}_e{encoding}")
    camera = {k: v for k, v in (camera or {}).items() if v is not None}
    if camera:
        folder = folder.with_name(folder.name + "".join(f"_{k}{v:g}" for k, v in sorted(camera.items())))
    if downscale is None:  # the resource's default for this camera
        downscale = auto_downscale(default_camera(**camera).rig)
    if downscale != 2:
        folder = folder.with_name(f"{folder.name}_ds{downscale}")
    if distance_m is not None:
        folder = folder.with_name(f"{folder.name}_at{distance_m[0]:g}-{distance_m[1]:g}")
    done = folder / "done"
    t0 = time.perf_counter()
    if not done.exists():
        folder.mkdir(parents=True, exist_ok=True)
        simulate_fruitlet_season(
            folder / "captures",
            folder / "truth",
            n_clusters=clusters,
            days=_days(n_days),
            seed=seed,
            encoding=encoding,
            **camera,
            distance_m=distance_m or DISTANCE_M,
        )
        replay = ReplayStereoCamera(root=str(folder / "captures"))
        for ref in replay.captures():
            frame = replay.read(ref.relpath)
            tags = detect_tags(frame.left)
            try:
                tag = cluster_tag(tags, ref.relpath)
            except Exception:  # no usable tag: the pipeline does not segment this capture
                continue
            np.savez_compressed(
                _npz(folder, ref.relpath),
                corners=tag.corners_px,
                tag=np.array([tag.tag_id, tag.hamming, tag.decision_margin], dtype=np.float64),
            )
        done.write_text("ok")
    replay = ReplayStereoCamera(root=str(folder / "captures"))
    sgbm = SgbmDisparity(downscale=downscale)
    records, computed = [], 0
    for npz in sorted(folder.glob("*.npz")):
        relpath = npz.stem.replace("__", "/")
        z = dict(np.load(npz))
        frame = replay.read(relpath)
        # the band the pipeline searches (the disparities asset's search_band); a disparity of
        # the cache (the configured band's unless it says otherwise) is recomputed when it differs
        band = search_band(frame.left, frame.right, frame.rig, distance, tolerance, auto_downscale(frame.rig))
        searched = (float(z.get("band_m", distance)), float(z.get("band_t", tolerance)))
        if "disparity" not in z or searched != (band.working_distance_m, band.depth_tolerance):
            z["disparity"] = sgbm.compute(
                frame.left,
                frame.right,
                frame.rig,
                working_distance_m=band.working_distance_m,
                depth_tolerance=band.depth_tolerance,
            )
            z["band_m"], z["band_t"] = np.float64(band.working_distance_m), np.float64(band.depth_tolerance)
            np.savez_compressed(npz, **z)
            computed += 1
        c = z["corners"]
        tid, ham, margin = z["tag"]
        parts = relpath.split("/")
        records.append(
            {
                "relpath": relpath,
                "day": parts[-2],
                "capture": parts[-1],
                "left": frame.left,
                "right": frame.right,
                "rig": frame.rig,
                "disparity": z["disparity"],
                "tag": TagDetection(int(tid), c, c.mean(axis=0), int(ham), float(margin)),
            }
        )
    if computed:
        print(
            f"[seed {seed}] disparities of {computed} capture(s) in {time.perf_counter() - t0:.0f} s",
            flush=True,
        )
    return folder, records


def head_module(rev: str = "HEAD"):
    """The committed classical module (at ``rev``), imported from ``git show REV:``."""
    src = subprocess.run(
        ["git", "show", f"{rev}:smallcrop_pipelines/fruitlets/classical.py"],
        cwd=REPO,
        check=True,
        capture_output=True,
        text=True,
    ).stdout
    path = Path(tempfile.gettempdir()) / "classical_head.py"
    path.write_text(src, encoding="utf-8")
    spec = importlib.util.spec_from_file_location("classical_head", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["classical_head"] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def run(segment, records: list[dict], right_view: bool = True, **sizing) -> tuple[pd.DataFrame, list[float]]:
    """Segment and size every record, as the ``fruitlet_masks`` and ``fruitlet_sizes`` assets do
    (``right_view``: also segment the right image around the cluster, the segmenter resource's
    default; ``sizing``: keywords of ``size_detection``). The times are the segmentation's, both
    images."""
    rows, times = [], []
    for rec in records:
        t0 = time.perf_counter()
        enc = rec["rig"].encoding
        fruits = segment(
            linear_rgb(rec["left"], enc), rec["disparity"], rec["rig"], rec["tag"]
        )  # as the resource
        dets = [f.detection for f in fruits]
        right, right_disp = [], None
        if right_view and dets:
            right, right_disp, _ = segment_right(
                partial(segment_crop, lambda *a: [f.detection for f in segment(*a)]),
                linear_rgb(rec["right"], enc),
                rec["disparity"],
                rec["rig"],
                rec["tag"],
                dets,
            )
        times.append(time.perf_counter() - t0)
        sizes = size_views(dets, right, rec["disparity"], right_disp, rec["rig"], **sizing)
        for i, (f, s) in enumerate(zip(fruits, sizes, strict=True)):
            det = f.detection
            rows.append(
                {
                    "day": rec["day"],
                    "capture": rec["capture"],
                    "detection_id": i,
                    "tag_id": rec["tag"].tag_id,
                    **size_record(det, s),
                    "bump_px": getattr(f, "bump_px", math.nan),
                    "bump_expected_px": getattr(f, "bump_expected_px", math.nan),
                }
            )
    cols = ["day", "capture", "detection_id", "tag_id", "in_cluster", "score", "u_px", "v_px", "major_px"]
    cols += ["minor_px", "disparity_px", "diameter_mm", "bump_px", "bump_expected_px", "sized_from"]
    return pd.DataFrame(rows, columns=cols), times


def score(sizes: pd.DataFrame, truth: pd.DataFrame, baseline_m: float) -> tuple[dict, pd.DataFrame]:
    s, t = _clean_sizes(sizes), _clean_truth(truth)
    joined = _joined(match_detections(s, t, baseline_m=baseline_m), s, t)
    extra = s[["day", "capture", "detection_id", "score", "bump_px", "bump_expected_px"]]
    joined = joined.merge(
        extra.astype({"detection_id": "Int64"}), on=["day", "capture", "detection_id"], how="left"
    )
    det = detection_metrics(joined)
    m = joined[joined["target"] & joined["detection_id"].notna()]
    err = (m["diameter_mm_det"] - m["diameter_mm_truth"]).to_numpy(float)
    err = err[np.isfinite(err)]
    _, fit = size_errors(joined)
    out = {
        "recall_target": det["recall_target"],
        "recall": det["recall"],
        "precision": det["precision"],
        "precision_in": det["precision_in_cluster"],
        "class_acc": det["classification_accuracy"],
        "mae": float(np.mean(np.abs(err))) if err.size else math.nan,
        "bias": float(np.mean(err)) if err.size else math.nan,
        "std": float(np.std(err, ddof=1)) if err.size > 1 else math.nan,
        "n_target": det["n_target"],
        "n_det": det["n_detections"],
        "n_in": det["n_in_cluster_detections"],
        "n_sized": int(err.size),
    }
    return out, joined


def oracle_growth(joined: pd.DataFrame, sizes: pd.DataFrame, truth: pd.DataFrame) -> pd.DataFrame:
    """The abscise budget of one season's detections with a perfect associator and classifier.

    ``joined``: the season's matches (:func:`score`'s). Each detection matched to an in-cluster
    truth fruit is put in that fruit's track, in-cluster; the others (false positives, fruit of
    other clusters) in none. Returns
    :func:`~smallcrop_pipelines.evaluation.fruitlets.abscise_budget`'s rows (one per day pair); its
    ``tracked_*`` steps are then "detected", and its ``vision`` step equals
    ``tracked_vision_sizes``."""
    hit = joined[
        joined["detection_id"].notna() & joined["fruit_id"].notna() & joined["in_cluster_truth"].eq(True)
    ]
    tracks = pd.DataFrame(
        {
            "day": hit["day"],
            "capture": hit["capture"],
            "detection_id": hit["detection_id"].astype("int64"),
            "track_id": hit["fruit_id"].astype("int64").astype(str),
            "in_cluster": True,
        }
    )
    return abscise_budget(joined, tracks, _clean_truth(truth), vision_growth(_clean_sizes(sizes), tracks))


def _day_pair_differences(by_fruit: pd.DataFrame):
    """``(day_a, day_b, values)`` for every pair of the columns (days, earlier first) of a
    fruit × day table: ``by_fruit[b] − by_fruit[a]`` over the fruit with both."""
    days = sorted(by_fruit.columns)
    for i, a in enumerate(days):
        for b in days[i + 1 :]:
            yield a, b, (by_fruit[b] - by_fruit[a]).dropna().to_numpy(float)


def growth_errors(joined: pd.DataFrame) -> np.ndarray:
    """Per in-cluster truth fruit sized on two days: measured growth − true growth (mm), every pair
    of days (the noise the growth model sees, apart from which fruit are sized)."""
    m = joined[joined["in_cluster_truth"].eq(True) & joined["detection_id"].notna()]
    m = m[np.isfinite(m["diameter_mm_det"].to_numpy(float))]
    err = (m["diameter_mm_det"] - m["diameter_mm_truth"]).to_numpy(float)
    by_fruit = pd.Series(err, index=pd.MultiIndex.from_arrays([m["fruit_id"], m["day"]])).unstack()
    out = [values for _, _, values in _day_pair_differences(by_fruit)]
    return np.concatenate(out) if out else np.zeros(0)


def noise_shift(truth: pd.DataFrame, sigma_mm: float, draws: int = 200, seed: int = 0) -> pd.DataFrame:
    """Per day pair, how far growth noise alone moves the truth's abscise percent (points): Greene's
    model on every in-cluster fruit's true growth plus N(0, ``sigma_mm``), mean over ``draws``, less
    the noiseless percent. Rows ``start_day, end_day, noise_shift``."""
    from smallcrop_pipelines.growth.model import pair_statistics

    t = _clean_truth(truth)
    sizes = t[t["in_cluster"]].pivot_table(index="fruit_id", columns="day", values="diameter_mm")
    rng = np.random.default_rng(seed)

    def percent(values: np.ndarray) -> float:
        outlier, _, abscise = pair_statistics(values)
        return 100.0 * float(abscise[~outlier].mean()) if (~outlier).any() else math.nan

    rows = []
    for a, b, g in _day_pair_differences(sizes):
        if g.size == 0:
            continue
        noisy = [percent(g + rng.normal(0.0, sigma_mm, g.size)) for _ in range(draws)]
        rows.append({"start_day": a, "end_day": b, "noise_shift": float(np.nanmean(noisy)) - percent(g)})
    return pd.DataFrame(rows, columns=["start_day", "end_day", "noise_shift"])


def print_growth(
    name: str, budgets: list[pd.DataFrame], errors: np.ndarray, truths: dict[int, pd.DataFrame]
) -> None:
    """The oracle abscise budget of every season, and its mean over all their day pairs; beside it
    the shift that growth noise of the measured std alone gives (:func:`noise_shift`)."""
    steps = BUDGET_STEPS[:4]
    labels = ("truth", "detected, true sizes", "sized, true sizes", "sized, our sizes")
    table = pd.concat(budgets, ignore_index=True)
    sigma = float(np.std(errors, ddof=1)) if errors.size > 1 else math.nan
    if math.isfinite(sigma):
        shifts = pd.concat(
            [noise_shift(t, sigma).assign(seed=k) for k, t in truths.items()], ignore_index=True
        )
        table = table.merge(shifts, on=["seed", "start_day", "end_day"], how="left")
    else:
        table["noise_shift"] = math.nan
    print(f"\n[{name}] Greene's model with perfect association and class (abscise percent (n) per day pair):")
    rows = []
    for b in table.itertuples(index=False):
        cells = [f"{getattr(b, f'{k}_ap'):5.1f} ({getattr(b, f'{k}_n'):.0f})" for k in steps]
        corrected_cell = f"{getattr(b, f'{steps[3]}_apc'):5.1f}"
        rows.append(
            [
                b.seed,
                f"{str(b.start_day)[5:]}/{str(b.end_day)[5:]}",
                *cells,
                f"{b.noise_shift:+5.1f}",
                corrected_cell,
            ]
        )
    noise_label = f"noise alone (σ {sigma:.2f} mm)"
    columns = ["seed", "days", *labels, noise_label, "our sizes, corrected"]
    print(pd.DataFrame(rows, columns=columns).to_string(index=False))
    print(f"[{name}] over {len(table)} day pairs, step − truth in points: mean (mean absolute)")
    for k, label in zip(steps[1:], labels[1:], strict=True):
        diff = table[f"{k}_ap"] - table["truth_ap"]
        print(f"  {label:<22} {diff.mean():+6.2f} ({diff.abs().mean():5.2f})")
    corrected = table[f"{steps[3]}_apc"] - table["truth_ap"]
    print(f"  {'  the same, corrected':<22} {corrected.mean():+6.2f} ({corrected.abs().mean():5.2f})")
    print(
        f"  {noise_label:<22} {table['noise_shift'].mean():+6.2f} ({table['noise_shift'].abs().mean():5.2f})"
    )
    print(
        f"[{name}] per day pair over the seasons, sized with our sizes − truth: mean (mean absolute); "
        "noise-corrected"
    )
    diff = (table[f"{steps[3]}_ap"] - table["truth_ap"]).rename("d")
    for (a, b), d in diff.groupby([table["start_day"], table["end_day"]]):
        span = (pd.Timestamp(b) - pd.Timestamp(a)).days
        c = corrected[d.index]
        print(
            f"  {str(a)[5:]}/{str(b)[5:]} ({span} days, {len(d)} seasons) {d.mean():+6.2f} ({d.abs().mean():5.2f})"
            f"; {c.mean():+6.2f} ({c.abs().mean():5.2f})"
        )
    low, high = table[f"{steps[3]}_low"], table[f"{steps[3]}_high"]
    has = low.notna() & high.notna()
    inside = in_interval(table["truth_ap"], low, high).fillna(False).astype(bool)
    same = in_interval(table[f"{steps[2]}_ap"], low, high).fillna(False).astype(bool)
    gap = (pd.to_datetime(table["end_day"]) - pd.to_datetime(table["start_day"])).dt.days
    print(
        f"[{name}] the sized fruit's 90 % sampling interval (growth_summary.abscise_percent_low/high) "
        f"over {int(has.sum())} day pairs: holds the truth's percent in {100 * inside[has].mean():.0f} %, "
        f"the same fruit's true-size percent in {100 * same[has].mean():.0f} %; mean width "
        f"{(high - low)[has].mean():.1f} points; by days apart: "
        + ", ".join(f"{g} days {100 * inside[has & (gap == g)].mean():.0f} %" for g in sorted(set(gap[has])))
    )
    if errors.size:
        robust = 1.4826 * float(np.median(np.abs(errors - np.median(errors))))
        print(
            f"[{name}] growth error (sized on both days, {errors.size} fruit × day pairs): std "
            f"{np.std(errors, ddof=1):.3f} mm, robust std {robust:.3f} mm, beyond 0.3 mm "
            f"{100 * np.mean(np.abs(errors) > 0.3):.1f} %"
        )


HEADER = (
    f"{'version':<8} {'seed':>5} {'caps':>4} {'nT':>4} {'recT':>6} {'recAll':>6} {'prec':>6} {'precIn':>6} "
    f"{'class':>6} {'MAE':>5} {'bias':>6} {'std':>5} {'sized':>5} {'nDet':>5} {'ms/cap':>7}"
)


def line(name: str, seed: object, n_caps: int, m: dict, ms: float) -> str:
    return (
        f"{name:<8} {seed!s:>5} {n_caps:>4} {m['n_target']:>4} {100 * m['recall_target']:6.1f} "
        f"{100 * m['recall']:6.1f} {100 * m['precision']:6.1f} {100 * m['precision_in']:6.1f} "
        f"{100 * m['class_acc']:6.1f} {m['mae']:5.2f} {m['bias']:+6.2f} {m['std']:5.2f} {m['n_sized']:>5} "
        f"{m['n_det']:>5} {ms:7.0f}"
    )


def explain_misses(joined: pd.DataFrame, truth: pd.DataFrame, records: list[dict], seed: int) -> list[dict]:
    """Per missed target fruit of ``joined`` (one seed): the furthest segmenter stage reached by a
    candidate centred on it (within 0.6 of its radius) at a radius 0.5–2× its own."""
    from smallcrop_pipelines.fruitlets.classical import EXPLAIN_STAGES, segment_fruitlets

    order = {s: i for i, s in enumerate(EXPLAIN_STAGES)}
    by_capture = {(r["day"], f"{seed}_{r['capture']}"): r for r in records}
    misses = joined[joined["target"] & joined["detection_id"].isna()]
    where = truth[["day", "capture", "fruit_id", "u_px", "v_px"]].astype({"day": str, "fruit_id": "Int64"})
    misses = misses.astype({"day": str}).merge(where, on=["day", "capture", "fruit_id"], how="left")
    out = []
    for (day, capture), group in misses.groupby(["day", "capture"]):
        rec = by_capture[(str(day), capture)]
        log: list[dict] = []
        light = linear_rgb(rec["left"], rec["rig"].encoding)  # as the resource (and `run`)
        segment_fruitlets(light, rec["disparity"], rec["rig"], rec["tag"], explain=log)
        for _, m in group.iterrows():
            u, v = float(m["u_px"]), float(m["v_px"])
            d = rec["disparity"]
            y0, x0 = int(round(v)), int(round(u))
            win = d[max(0, y0 - 3) : y0 + 4, max(0, x0 - 3) : x0 + 4]
            disp = float(np.nanmax(win)) if np.isfinite(win).any() else math.nan
            r_px = 0.5 * float(m["diameter_mm_truth"]) / 1000 * disp / rec["rig"].baseline_m
            near = [
                e
                for e in log
                if math.hypot(e["x"] - u, e["y"] - v) < max(4.0, 0.6 * r_px)
                and (not math.isfinite(r_px) or 0.5 * r_px <= e["r"] <= 2.0 * r_px)
            ]
            best = max(near, key=lambda e: order[e["stage"]]) if near else None
            detail = {k: v for k, v in (best or {}).items() if k not in ("stage", "x", "y")}
            out.append(
                {
                    "seed": seed,
                    "day": day,
                    "capture": capture,
                    "fruit_id": int(m["fruit_id"]),
                    "diameter_mm": float(m["diameter_mm_truth"]),
                    "visible": float(m["visible_fraction"]),
                    "r_px": r_px,
                    "disparity_px": disp,
                    "stage": best["stage"] if best else "no blob candidate",
                    "detail": ", ".join(f"{k}={v:.3g}" for k, v in detail.items()),
                }
            )
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="101,202,303,404")
    ap.add_argument("--clusters", type=int, default=6)
    ap.add_argument("--days", type=int, default=2)
    ap.add_argument("--compare", action="store_true", help="also run the HEAD version, side by side")
    ap.add_argument("--compare-rev", default="HEAD", help="the git revision --compare runs (default HEAD)")
    ap.add_argument("--limit", type=int, default=None, help="at most this many captures per seed")
    ap.add_argument("--dump", default=None, help="write the joined match frame (CSV) here")
    ap.add_argument("--explain", action="store_true", help="why each missed target fruit was missed")
    ap.add_argument(
        "--min-outline-seen",
        type=float,
        default=MIN_OUTLINE_SEEN,
        help="size only outlines seen at least this much (sizing.MIN_OUTLINE_SEEN)",
    )
    ap.add_argument(
        "--diameter-fit",
        choices=DIAMETER_FITS,
        default=DIAMETER_FIT,
        help="what the diameter in px is taken from (sizing.DIAMETER_FIT)",
    )
    ap.add_argument(
        "--encoding",
        default="linear",
        help="the simulated images' encoding (simulate_fruitlet_season's: linear, srgb or a gamma)",
    )
    for name, kind, what in (
        ("--width", int, "image width, px"),
        ("--height", int, "image height, px"),
        ("--fx", float, "focal length, px"),
        ("--baseline-m", float, "stereo baseline, m"),
    ):
        ap.add_argument(
            name, type=kind, default=None, help=f"the simulated camera's {what} (default: the simulator's)"
        )
    ap.add_argument("--downscale", type=int, default=None, help="SGBM's downscale (default: the resource's)")
    ap.add_argument(
        "--distance-m",
        type=float,
        nargs=2,
        metavar=("NEAR", "FAR"),
        default=None,
        help="the hand-held camera's distance range, m (default: the simulator's, 0.2 0.35)",
    )
    ap.add_argument(
        "--growth", action="store_true", help="the abscise percent with perfect association and class"
    )
    ap.add_argument(
        "--left-only",
        action="store_true",
        help="size from the left image only (the segmenter resource's right_view=False, as the thesis)",
    )
    args = ap.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    try:
        encoding = normalise_encoding(args.encoding)
    except ValueError as exc:
        ap.error(f"--encoding {exc}")
    if FORBIDDEN & set(seeds):
        ap.error("seeds 52021 and 9000-9199 are held out; use development seeds")

    from smallcrop_pipelines.fruitlets import classical

    versions = {"new": classical.segment_fruitlets}
    if args.compare:
        versions["main"] = head_module(args.compare_rev).segment_fruitlets
    all_sizes = {k: [] for k in versions}
    all_truth, all_times = [], {k: [] for k in versions}
    joined_all, explained = [], []
    budgets: dict[str, list[pd.DataFrame]] = {k: [] for k in versions}
    growth_err: dict[str, list[np.ndarray]] = {k: [] for k in versions}
    truths: dict[int, pd.DataFrame] = {}
    baseline = None
    print(HEADER)
    for seed in seeds:
        sim_camera = {
            "width": args.width,
            "height": args.height,
            "fx": args.fx,
            "baseline_m": args.baseline_m,
        }
        distance = None if args.distance_m is None else tuple(args.distance_m)
        folder, records = prepare(
            seed, args.clusters, args.days, encoding, sim_camera, args.downscale, distance
        )
        records = records[: args.limit] if args.limit else records
        truth, _ = load_truth(folder / "truth")
        keep = {(r["day"], r["capture"]) for r in records}
        truth = truth[[(str(d), c) in keep for d, c in zip(truth["day"], truth["capture"], strict=True)]]
        truth = truth.assign(capture=truth["capture"].map(lambda c, s=seed: f"{s}_{c}"))
        all_truth.append(truth)
        truths[seed] = truth
        baseline = records[0]["rig"].baseline_m
        for name, fn in versions.items():
            sizes, times = run(
                fn,
                records,
                right_view=not args.left_only,
                min_outline_seen=args.min_outline_seen,
                diameter_fit=args.diameter_fit,
            )
            sizes = sizes.assign(capture=sizes["capture"].map(lambda c, s=seed: f"{s}_{c}"))
            m, joined = score(sizes, truth, baseline)
            if args.growth:
                budgets[name].append(oracle_growth(joined, sizes, truth).assign(seed=seed))
                growth_err[name].append(growth_errors(joined))
            if name == "new":
                joined_all.append(joined.assign(seed=seed))
                if args.explain:
                    explained += explain_misses(joined, truth, records, seed)
            all_sizes[name].append(sizes)
            all_times[name] += times
            print(line(name, seed, len(records), m, 1000 * float(np.mean(times))), flush=True)
    truth = pd.concat(all_truth, ignore_index=True)
    print("-" * len(HEADER))
    means = {}
    for name in versions:
        m, _ = score(pd.concat(all_sizes[name], ignore_index=True), truth, baseline)
        means[name] = float(np.mean(all_times[name]))
        print(line(name, "all", len(all_times[name]), m, 1000 * means[name]))
    if args.compare:
        print(
            f"speed: new {1000 * means['new']:.0f} ms vs main {1000 * means['main']:.0f} ms per capture "
            f"-> {means['main'] / means['new']:.1f}x faster"
        )
    if args.explain:
        table = pd.DataFrame(explained)
        if len(table):
            print("\nmissed target fruit, the furthest stage a candidate on it reached:")
            print(table.to_string(index=False, float_format=lambda v: f"{v:.3g}"))
            print("\nmisses per stage:")
            print(table["stage"].value_counts().to_string())
    if args.growth:
        for name in versions:
            print_growth(name, budgets[name], np.concatenate(growth_err[name]), truths)
    if args.dump:
        pd.concat(joined_all, ignore_index=True).to_csv(args.dump, index=False)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
