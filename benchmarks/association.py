"""Association benchmark: the attentional graph network against the Hungarian baseline (thesis §5.3.3).

Run ``.venv/bin/python benchmarks/association.py [--detector truth classical] [--write]``. On
simulated fruitlet seasons whose seeds were never used for training (9000… for the simulator's
default wind, falls and occlusion; 9100… for the harder setting of
:data:`~smallcrop_pipelines.association.dataset.HARD_LEVELS`), rendered at the production
resolution (1440×1080) with the pipeline's SGBM disparity and tag-frame centres (the median 3-D
point of each mask's valid disparities,
:func:`~smallcrop_pipelines.fruitlets.centres.fruit_centre_camera`), every pair of
captures of one tag on different days is matched by

* ``gnn`` — the shipped weights (``assets/association/association_gnn.pt``),
* the ablations of thesis Fig. 5.15 right, when their weights are in ``--ablations``
  (``simple_positional.pt``, ``no_tag.pt``, ``no_score.pt``, ``no_augmentation.pt``, and
  ``no_centre.pt`` and ``no_prior.pt`` for this project's two additions to the thesis: the
  centre encoder of the node features and the pairwise centre prior of the scores; made with
  ``--train-ablations [--training-cache DIR]``, which runs the ``association_model`` asset with
  the shipped weights' configuration and one switch changed),
* ``hungarian`` — the baseline (tag-frame centres, 8 mm gate, then the reprojection stage for the
  fruit left), without its reprojection stage, and with the anchors' 4 mm gate alone,
* ``gnn+anchors`` / ``gnn+veto`` — the network combined with the Hungarian pairs within the tight
  gate :data:`~smallcrop_pipelines.association.ANCHOR_GATE_M` (the ``gnn`` associator with
  ``anchors: fill`` / ``anchors: veto``), ``+reprojection`` with the baseline's reprojection stage,
* ``baseline+gnn`` — the ``gnn`` associator's default: the baseline's pairs first (8 mm gate and its
  reprojection stage), the network's among the detections left
  (:data:`~smallcrop_pipelines.association.FILL_GATE_M`),

and scored as in the thesis, over the target-cluster fruitlets: precision and recall of the
predicted matches, and the matching score — per pair, the share of the target-cluster fruitlets
of both captures whose association (their partner, or none when their fruit is not in the other
capture) is correct; averaged over pairs — against the match threshold (Fig. 5.15 left). Also the
milliseconds per pair on the CPU (features of both captures, the network, the matching; best of
three per pair, median over pairs; one torch thread — the matcher's default — and torch's default),
and each gnn variant's per-pair difference to the baseline with a 95 % interval from resampling
whole clusters. ``--detector classical`` runs the classical segmenter instead of the truth masks
(slower: ~1 s per capture). ``--development`` uses the development seeds (300… default, 302…
hard: where choices are made) instead. ``--seasons 6`` gives 216 pairs per setting (~40 s per
season to render on one core; ``--cache DIR`` keeps each rendered season, ~65 MB, for reruns). With
``--write`` the results replace the association section of ``BENCHMARKS.md``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import functools
import json
import os
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.stereo import machine, write_section  # noqa: E402
from smallcrop_pipelines.association import ANCHOR_GATE_M, FILL_GATE_M  # noqa: E402
from smallcrop_pipelines.fruitlets.association import DEFAULT_GATE_M, REPROJECTION_TOLERANCE  # noqa: E402

BEGIN, END = "<!-- association:begin -->", "<!-- association:end -->"
THRESHOLDS = (0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
ABLATIONS = {
    "simple_positional": ("simple positional descriptor", {"simple_positional": True}),
    "no_tag": ("no tag feature", {"use_tag_flag": False}),
    "no_score": ("no score feature", {"use_score": False}),
    "no_augmentation": ("no augmentation", {"augment": False}),
    "no_centre": ("no centre encoder (the thesis's local features only)", {"centre_encoder": False}),
    "no_prior": ("no pairwise centre prior", {"centre_prior": False}),
}
#: First seed of each setting: the evaluation seeds (never used for training or for choices).
SETTINGS = {"default": 9000, "hard": 9100}
#: The development seeds (``--development``; choices are made on these: the model card's table).
DEVELOPMENT_SETTINGS = {"default": 300, "hard": 302}
#: Variants of the gnn: (the matcher's rule, centre gate in m (0: none), anchor gate in m (0: no
#: anchors), anchor mode, reprojection tolerance (None: no reprojection stage)); the keys name the
#: table rows: "<rule>" for the network alone, "anchors: <mode>" for the network combined with the
#: tight-gate Hungarian anchors, "+ reprojection" with the baseline's reprojection stage after.
RULES = {
    "all": ("all", 0.03, 0.0, "fill", None),
    "either": ("either", 0.03, 0.0, "fill", None),
    "both": ("both", 0.03, 0.0, "fill", None),
    "all, no gate": ("all", 0.0, 0.0, "fill", None),
    "all + reprojection": ("all", 0.03, 0.0, "fill", REPROJECTION_TOLERANCE),
    "anchors: fill": ("all", 0.03, ANCHOR_GATE_M, "fill", None),
    "anchors: veto": ("all", 0.03, ANCHOR_GATE_M, "veto", None),
    "anchors: fill + reprojection": ("all", 0.03, ANCHOR_GATE_M, "fill", REPROJECTION_TOLERANCE),
    "baseline + gnn": ("all", FILL_GATE_M, DEFAULT_GATE_M, "fill", REPROJECTION_TOLERANCE),
}
#: What is timed per pair: the network alone (the matcher's own settings) and the gnn
#: associator's default combination (which skips the network where the baseline pairs every
#: detection of one capture).
TIMED = {
    "network": {},
    "baseline + gnn": dict(
        zip(
            ("rule", "gate_m", "anchor_gate_m", "anchor_mode", "reprojection_tolerance"),
            RULES["baseline + gnn"],
            strict=True,
        )
    ),
}
#: Matcher and rule shown in the tables for the combined variants.
ROW_NAMES = {
    "all + reprojection": ("gnn+reprojection", "all"),
    "anchors: fill": ("gnn+anchors", "all"),
    "anchors: veto": ("gnn+veto", "all"),
    "anchors: fill + reprojection": ("gnn+anchors+reprojection", "all"),
    "baseline + gnn": ("baseline+gnn", "all"),
}
#: The gnn associator's default rule (bold in the tables; the threshold and ablation tables use it).
DEFAULT_RULE = "all"


def labelled_set(
    setting: str,
    seasons: int,
    clusters: int,
    width: int,
    height: int,
    log,
    cache=None,
    detector: str = "truth",
    first_seed: int | None = None,
) -> list:
    """The labelled captures of a setting, seasons from ``first_seed`` (default: the setting's
    evaluation seed), each season pickled (zlib) in ``cache`` (a development convenience: a run
    with more seasons reuses the seasons already there), and the season seed of each capture (tag
    ids repeat across seasons)."""
    import pickle
    import zlib

    from smallcrop_pipelines.association.dataset import labelled_season, season_specs

    first = SETTINGS[setting] if first_seed is None else first_seed
    specs = season_specs(
        first,
        seasons,
        n_clusters=clusters,
        width=width,
        height=height,
        level_cycle=[setting],
        detector=detector,
    )
    out, season_of = [], []
    for spec in specs:
        path = None
        if cache:
            name = f"{setting}_{spec.seed}_{clusters}_{width}x{height}_{spec.key()}"
            # the season's key covers the simulator; the classical segmenter changes on its own
            suffix = "" if detector == "truth" else f"_{detector}_{segmenter_fingerprint()}"
            path = Path(cache) / f"{name}{suffix}.pkl.z"
        if path is not None and path.is_file():
            caps = pickle.loads(zlib.decompress(path.read_bytes()))
            out.extend(caps)
            season_of.extend([spec.seed] * len(caps))
            continue
        t = time.perf_counter()
        caps = list(labelled_season(spec))
        out.extend(caps)
        season_of.extend([spec.seed] * len(caps))
        log(f"{setting}: season {spec.seed}: {len(caps)} captures ({time.perf_counter() - t:.0f} s)")
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(".tmp")
            tmp.write_bytes(zlib.compress(pickle.dumps(caps, protocol=5), 1))
            tmp.replace(path)
    return out, season_of


@functools.lru_cache(maxsize=1)
def segmenter_fingerprint() -> str:
    """sha256 (12 hex) of the classical segmenter's source as this process imported it (its
    detections are cached by it; read once, so a file edited during a run does not rename the
    seasons still made with the imported code)."""
    import hashlib

    from smallcrop_pipelines.fruitlets import classical

    return hashlib.sha256(Path(classical.__file__).read_bytes()).hexdigest()[:12]


def pairs_of(caps: list, season_of: list[int]) -> list[tuple[int, int]]:
    """Index pairs (earlier, later) of captures of one cluster (season and tag) on different days."""
    groups: dict[tuple[int, int], list[int]] = {}
    for k, c in enumerate(caps):
        groups.setdefault((season_of[k], c.obs.tag_id), []).append(k)
    out = []
    for idx in groups.values():
        idx = sorted(idx, key=lambda k: (caps[k].obs.day, caps[k].obs.capture))
        for i, a in enumerate(idx):
            out.extend((a, b) for b in idx[i + 1 :] if caps[b].obs.day != caps[a].obs.day)
    return out


def evaluate_gnn(
    matcher,
    caps,
    pairs,
    per_pair: dict[str, list] | None = None,
    threshold: float | None = None,
    timed: bool = True,
) -> tuple[dict[str, dict[float, dict[str, float]]], dict[str, list[float]]]:
    """Metrics per pair rule (:data:`RULES`) and threshold, and the per-pair milliseconds of
    ``match`` (fresh features for every pair) for each of :data:`TIMED`: the network alone with
    the matcher's own settings, and the gnn associator's default combination. ``per_pair[rule]``
    (for the rules it names) gets each pair's matching score at ``threshold`` (None: no target
    fruitlet)."""
    from smallcrop_pipelines.association.train import MatchCounts, pair_counts

    counts = {rule: {t: MatchCounts() for t in THRESHOLDS} for rule in RULES}
    ms: dict[str, list[float]] = {name: [] for name in TIMED}
    for a, b in pairs:
        ca, cb = caps[a], caps[b]
        for name, settings in TIMED.items() if timed else ():
            best = float("inf")
            for _ in range(3):  # best of 3: the machine is shared
                matcher._nodes.clear()
                start = time.perf_counter()
                matcher.match(ca.obs, cb.obs, **settings)
                best = min(best, (time.perf_counter() - start) * 1000)
            ms[name].append(best)
        log_p, na, nb = matcher.log_assignment(ca.obs, cb.obs)
        anchor_cache: dict = {}
        for t in THRESHOLDS:
            for rule, (kept, gate, anchor_gate, mode, tol) in RULES.items():
                settings = matcher.settings(
                    threshold=t,
                    rule=kept,
                    gate_m=gate,
                    anchor_gate_m=anchor_gate,
                    anchor_mode=mode,
                    reprojection_tolerance=tol,
                )
                pred = matcher.pairs(ca.obs, cb.obs, log_p, na, nb, settings, anchor_cache=anchor_cache)
                c = pair_counts(pred, ca.fruit_id, ca.target, cb.fruit_id, cb.target)
                counts[rule][t].add(c)
                if per_pair is not None and rule in per_pair and t == threshold:
                    per_pair[rule].append(c.ms_sum if c.pairs else None)
    return {rule: {t: _summary(c) for t, c in by_t.items()} for rule, by_t in counts.items()}, ms


def time_tracks(matcher, caps, season_of: list[int], settings: dict, repeats: int = 3) -> dict[str, float]:
    """Milliseconds per pair as the pipeline's ``fruitlet_tracks`` spends them: ``build_tracks``
    over each cluster's captures with ``matcher.match(**settings)``, the matcher's feature cache
    emptied before each cluster, so each capture's features are computed once however many pairs
    it is in (the timing of :func:`evaluate_gnn` computes both captures' for every pair). Each
    cluster's best of ``repeats`` (the machine is shared); total time over the matcher's calls."""
    from smallcrop_pipelines.fruitlets.association import build_tracks

    groups: dict[tuple[int, int], list] = {}
    for k, c in enumerate(caps):
        groups.setdefault((season_of[k], c.obs.tag_id), []).append(c.obs)
    total, calls = 0.0, 0
    for observations in groups.values():
        best, counted = float("inf"), 0
        for _ in range(repeats):
            matcher._nodes.clear()
            counted = 0

            def match(previous, current):
                nonlocal counted
                counted += 1
                return matcher.match(previous, current, **settings)

            start = time.perf_counter()
            build_tracks(observations, match)
            best = min(best, time.perf_counter() - start)
        total += best
        calls += counted
    return {"ms_per_pair": 1000 * total / max(calls, 1), "pairs": calls, "clusters": len(groups)}


def evaluate_hungarian(
    caps, pairs, per_pair: list | None = None
) -> tuple[dict[str, dict[str, float]], list[float]]:
    """The baseline as the pipeline calls it ("all": every fruitlet, 8 mm gate), with
    ``in_cluster_only`` ("both"), without its reprojection stage ("3-D only") and with the anchors'
    tight gate alone ("anchors only")."""
    from smallcrop_pipelines.association.train import MatchCounts, pair_counts
    from smallcrop_pipelines.fruitlets.association import hungarian_match

    counts = {k: MatchCounts() for k in ("all", "both", "3-D only", "anchors only")}
    ms = []
    for a, b in pairs:
        ca, cb = caps[a], caps[b]
        start = time.perf_counter()
        pred = hungarian_match(ca.obs, cb.obs)
        ms.append((time.perf_counter() - start) * 1000)
        c = pair_counts(pred, ca.fruit_id, ca.target, cb.fruit_id, cb.target)
        counts["all"].add(c)
        if per_pair is not None:  # the baseline as the pipeline calls it
            per_pair.append(c.ms_sum if c.pairs else None)
        pred = hungarian_match(ca.obs, cb.obs, in_cluster_only=True)
        counts["both"].add(pair_counts(pred, ca.fruit_id, ca.target, cb.fruit_id, cb.target))
        pred = hungarian_match(ca.obs, cb.obs, reprojection_tolerance=None)
        counts["3-D only"].add(pair_counts(pred, ca.fruit_id, ca.target, cb.fruit_id, cb.target))
        pred = hungarian_match(ca.obs, cb.obs, gate_m=ANCHOR_GATE_M, reprojection_tolerance=None)
        counts["anchors only"].add(pair_counts(pred, ca.fruit_id, ca.target, cb.fruit_id, cb.target))
    return {rule: _summary(c) for rule, c in counts.items()}, ms


def _summary(c) -> dict[str, float]:
    return {
        "precision": c.precision,
        "recall": c.recall,
        "matching_score": c.matching_score,
        "pairs": c.pairs,
    }


def train_ablations(folder: Path, log, training_cache: str | None = None) -> None:
    """Train each missing ablation with the ``association_model`` asset (shipped config + one switch)."""
    import dagster as dg

    from smallcrop_pipelines.assets.association import association_model
    from smallcrop_pipelines.association import DEFAULT_WEIGHTS
    from smallcrop_pipelines.association.dataset import LEGACY_SGBM_BAND
    from smallcrop_pipelines.association.train import load_weights
    from smallcrop_pipelines.resources.stores import stores_for_out

    _, info = load_weights(DEFAULT_WEIGHTS)
    base = dict(info.get("asset_config") or {})
    if not base:
        raise SystemExit(f"{DEFAULT_WEIGHTS} records no asset_config: cannot repeat its training")
    # weights trained before the band was a setting used the legacy one
    band = dict(zip(("sgbm_working_distance_m", "sgbm_depth_tolerance"), LEGACY_SGBM_BAND, strict=True))
    base = {**band, **base}
    folder.mkdir(parents=True, exist_ok=True)
    for name, (_, switch) in ABLATIONS.items():
        target = folder / f"{name}.pt"
        if target.is_file():
            continue
        cfg = {**base, **switch, "weights_out": str(target), "cache_dir": training_cache or ""}
        log(f"training ablation {name}: {switch}")
        dg.materialize(
            [association_model],
            resources=stores_for_out(folder / "out"),
            run_config={"ops": {"association_model": {"config": cfg}}},
        )


def run(args, log) -> dict:
    import torch

    from smallcrop_pipelines.association import DEFAULT_WEIGHTS
    from smallcrop_pipelines.association.dataset import SGBM_BAND
    from smallcrop_pipelines.association.inference import GNNMatcher

    weights = Path(args.weights)
    models = {"gnn": (str(weights), "cross-day association (ours, shipped)")}
    abl = Path(args.ablations)
    for name, (label, _) in ABLATIONS.items():
        if (abl / f"{name}.pt").is_file():
            models[name] = (str(abl / f"{name}.pt"), label)
    matchers = {name: GNNMatcher.load(path, device="cpu") for name, (path, _) in models.items()}
    result: dict = {
        "machine": machine(),
        "date": dt.date.today().isoformat(),
        "torch": torch.__version__,
        "weights": str(weights.relative_to(REPO) if weights.is_relative_to(REPO) else weights),
        "sha256": matchers["gnn"].sha256,
        "size": [args.width, args.height],
        "detectors": args.detector,
        "seasons": args.seasons,
        "seed_set": "development" if args.development else "evaluation",
        "clusters": args.clusters,
        "anchor_gate_m": ANCHOR_GATE_M,
        "sgbm_band": list(SGBM_BAND),
        "classical_segmenter": segmenter_fingerprint(),
        "models": {k: v[1] for k, v in models.items()},
        "settings": {},
    }
    default_threads = torch.get_num_threads()
    result["load_before"] = round(os.getloadavg()[0], 2)
    runs = [(s, d) for d in args.detector for s in args.settings]
    if args.classical_default_only:
        runs = [(s, d) for s, d in runs if d == "truth" or s == "default"]
    first_seeds = DEVELOPMENT_SETTINGS if args.development else SETTINGS
    for setting, detector in runs:
        first = first_seeds[setting]
        caps, season_of = labelled_set(
            setting, args.seasons, args.clusters, args.width, args.height, log, args.cache, detector, first
        )
        pairs = pairs_of(caps, season_of)
        clusters = [(season_of[a], caps[a].obs.tag_id) for a, _ in pairs]
        seeds = [first, first + args.seasons - 1]
        entry: dict = {
            "seeds": seeds,
            "captures": len(caps),
            "pairs": len(pairs),
            "models": {},
            "detector": detector,
        }
        entry["target_fruitlets"] = int(sum(int(c.target.sum()) for c in caps))
        entry["clusters"] = len(set(clusters))
        per_pair: dict[str, list] = {"hungarian": [], **{rule: [] for rule in COMPARED}}
        h, h_ms = evaluate_hungarian(caps, pairs, per_pair["hungarian"])
        entry["hungarian"] = {**h, "ms_median": statistics.median(h_ms)}
        for name, matcher in matchers.items():
            matcher.threads = 1
            # the ablations' timings would be the shipped network's: not measured again
            metrics, ms = evaluate_gnn(
                matcher, caps, pairs, per_pair if name == "gnn" else None, args.threshold, timed=name == "gnn"
            )
            ms1 = ms["network"]
            entry["models"][name] = {
                "thresholds": metrics,
                "ms_median_1thread": statistics.median(ms1) if ms1 else None,
            }
            if name == "gnn":
                both = ms["baseline + gnn"]
                entry["models"][name]["ms_baseline_gnn_1thread"] = {
                    "median": statistics.median(both),
                    "p90": sorted(both)[int(0.9 * (len(both) - 1))],
                }
                matcher.threads = None  # torch's default
                _, ms2 = evaluate_gnn(matcher, caps, pairs)
                matcher.threads = 1
                entry["models"][name]["ms_median_default_threads"] = statistics.median(ms2["network"])
                entry["models"][name]["ms_p90_1thread"] = sorted(ms1)[int(0.9 * (len(ms1) - 1))]
                entry["models"][name]["ms_tracks_1thread"] = {
                    timed: time_tracks(matcher, caps, season_of, settings)
                    for timed, settings in TIMED.items()
                }
            log(f"{setting}, {detector}: {name} done")
        entry["against_hungarian"] = {
            rule: bootstrap_difference(per_pair[rule], per_pair["hungarian"], clusters) for rule in COMPARED
        }
        label = setting if detector == "truth" else f"{setting}, {detector} detections"
        result["settings"][label] = entry
    result["default_threads"] = default_threads
    result["load_after"] = round(os.getloadavg()[0], 2)
    result["default_weights_is_shipped"] = weights.resolve() == Path(DEFAULT_WEIGHTS).resolve()
    return result


#: gnn variants compared with the Hungarian baseline pair by pair (the cluster bootstrap).
COMPARED = ("all", "anchors: fill", "all + reprojection", "anchors: fill + reprojection", "baseline + gnn")


def bootstrap_difference(
    x: list, y: list, clusters: list, draws: int = 2000, seed: int = 0
) -> dict[str, float]:
    """Mean per-pair difference ``x − y`` of matching scores (pairs without target fruitlets left
    out) and its 95 % interval from ``draws`` resamples of whole clusters (the pairs of one
    cluster share its fruit, so they are not independent)."""
    import numpy as np

    keep = [k for k in range(len(x)) if x[k] is not None and y[k] is not None]
    names = sorted({clusters[k] for k in keep})
    index = {c: i for i, c in enumerate(names)}
    cl = np.array([index[clusters[k]] for k in keep])
    d = np.array([x[k] - y[k] for k in keep], dtype=float)
    sums, counts = np.bincount(cl, d, len(names)), np.bincount(cl, minlength=len(names))
    rng = np.random.default_rng(seed)
    pick = rng.integers(0, len(names), (draws, len(names)))
    means = sums[pick].sum(axis=1) / counts[pick].sum(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return {
        "mean": float(d.mean()),
        "low": float(lo),
        "high": float(hi),
        "better_pairs": int((d > 1e-9).sum()),
        "worse_pairs": int((d < -1e-9).sum()),
        "pairs": len(d),
    }


def _pct(x: float) -> str:
    return "–" if x != x else f"{100 * x:.1f} %"


def format_result(r: dict, threshold: float) -> str:
    lines = [
        "## Association (`benchmarks/association.py`)",
        "",
        f"Machine: {r['machine']}, torch {r['torch']}. Date: {r['date']}. Load average (1 min) before / "
        f"after the run: {r['load_before']} / {r['load_after']} (the machine is shared; timings move with it).",
        f"Weights: `{r['weights']}` (sha256 `{r['sha256'][:16]}…`). Captures rendered at "
        f"{r['size'][0]}×{r['size'][1]}; per setting {r['seasons']} seasons × {r['clusters']} clusters × 4 days "
        + (
            "(the development seeds: never used for training; choices are made on these)"
            if r.get("seed_set") == "development"
            else "(evaluation seeds: never used for training or for choices)"
        )
        + "; every pair of days of a tag. Disparity: the pipeline's default "
        f"SGBM on the rendered pair over its fruitlet depth band ({r.get('sgbm_band', ['?', '?'])[0]} m "
        f"± {r.get('sgbm_band', ['?', 0])[1]:.0%}); tag pose by `tag_pose_from_stereo` (robust plane); fruit centres in the "
        "tag frame: the median 3-D point of each mask's valid disparities moved r/√2 along its "
        "viewing ray to the fruit's centre (`smallcrop_pipelines.fruitlets.centres.fruit_centre_camera`). "
        "Detections: the truth masks with a detector's faults (misses, ±1 px masks, 3 % wrong classes), "
        "or, in the rows marked so, the classical segmenter's (labelled with the fruit they cover; "
        f"`smallcrop_pipelines/fruitlets/classical.py` sha256 `{r.get('classical_segmenter', '?')}`).",
        "Targets (issue 4): matching score ≥ 97 % at the default setting (thesis: 95.1 %), above the "
        "Hungarian baseline in the hard setting, ≤ 20 ms per pair on this machine (thesis: 570 ms on a GPU).",
        "",
        "Pair rules: *all* — any class (the gnn associator's and the Hungarian baseline's default); "
        "*either* — a pair is kept when at least one of its detections is classified in-cluster; "
        "*both* — both must be (the thesis's rule; `in_cluster_only` of the Hungarian baseline). The gnn also drops pairs whose tag-frame centres are more than 30 mm apart (*no "
        "gate*: without that); the Hungarian gate is 8 mm. As in the thesis only target-cluster "
        "fruitlets are scored: precision over predicted pairs involving one, recall over true matches "
        "between two, matching score per pair = share of the target fruitlets of both captures whose "
        "partner (or none) is right, mean over pairs.",
        f"*gnn+anchors*: the Hungarian pairs within {1000 * r['anchor_gate_m']:g} mm (`ANCHOR_GATE_M`, "
        "derived from the rig and the crop) are accepted first, the network's mutual best pairs (rule *all*, "
        "30 mm gate) "
        "fill in among the remaining detections (`anchor_mode: fill`); *gnn+veto*: the network's pairs minus "
        "those that contradict such an anchor (`anchor_mode: veto`). *+reprojection*: with the Hungarian "
        "baseline's reprojection stage — after the network's pairs, or with *fill* anchors part of them "
        "(before the network). *baseline+gnn* (the gnn associator's default): the anchors are the "
        "baseline as the pipeline runs it (8 mm gate, then its reprojection stage), the network pairs "
        f"the detections left within {1000 * FILL_GATE_M:g} mm (`FILL_GATE_M`).",
        "*ms / pair*: the median over pairs of the best of 3 calls of `match`, the features of both "
        "captures computed afresh for each pair; *as the pipeline runs it*: `build_tracks` over each "
        "cluster's captures (each capture matched with the one or two before it), each capture's "
        "features computed once — total time over the number of pairs matched.",
        "",
        f"### At the default match threshold ({threshold})",
        "",
        "| setting | seeds | pairs | target fruitlets | matcher | rule | precision | recall | matching score | ms / pair |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for setting, e in r["settings"].items():
        seeds = f"{e['seeds'][0]}–{e['seeds'][1]}"
        head = f"| {setting} | {seeds} | {e['pairs']} | {e['target_fruitlets']} "
        g = e["models"]["gnn"]
        timing = f"{g['ms_median_1thread']:.1f} (1 thread, the default; p90 {g['ms_p90_1thread']:.1f})"
        if r["default_threads"] > 1:
            timing += f", {g['ms_median_default_threads']:.1f} ({r['default_threads']} threads)"
        else:
            timing += "; torch's default was 1 thread (one core allowed)"
        both = g.get("ms_baseline_gnn_1thread")
        tracks = g.get("ms_tracks_1thread", {})
        if "network" in tracks:
            timing += f"; {tracks['network']['ms_per_pair']:.1f} as the pipeline runs it"
        row_timing = {DEFAULT_RULE: timing}
        if both:
            row_timing["baseline + gnn"] = f"{both['median']:.1f} (1 thread; p90 {both['p90']:.1f})"
            if "baseline + gnn" in tracks:
                row_timing["baseline + gnn"] += (
                    f"; {tracks['baseline + gnn']['ms_per_pair']:.1f} as the pipeline runs it"
                )
        for rule in RULES:
            m = g["thresholds"][rule][threshold]
            ms_text = _pct(m["matching_score"])
            name, shown = ROW_NAMES.get(rule, ("gnn", rule))
            lines.append(
                head + f"| {name} | {shown} | {_pct(m['precision'])} | {_pct(m['recall'])} | "
                f"{'**' + ms_text + '**' if rule == DEFAULT_RULE else ms_text} | {row_timing.get(rule, '')} |"
            )
        for rule in e["hungarian"]:
            if rule == "ms_median":
                continue
            h = e["hungarian"][rule]
            shown = {
                "anchors only": f"all, {1000 * r['anchor_gate_m']:g} mm gate, 3-D only (the anchors alone)",
                "3-D only": "all, 3-D only (no reprojection stage)",
            }.get(rule, rule)
            lines.append(
                head + f"| hungarian | {shown} | {_pct(h['precision'])} | {_pct(h['recall'])} | "
                f"{_pct(h['matching_score'])} | {e['hungarian']['ms_median']:.2f} |"
            )
    lines += [
        "",
        "### Against the Hungarian baseline, pair by pair",
        "",
        "Difference in matching score to the baseline (rule *all*, 8 mm gate) at the default threshold: "
        "mean over pairs, 95 % interval from 2000 resamples of whole clusters (a cluster's pairs share "
        "its fruit), and the number of pairs where the matcher is better / worse.",
        "",
        "| setting | clusters | pairs | matcher | difference | 95 % interval | pairs better / worse |",
        "|---|---|---|---|---|---|---|",
    ]
    for setting, e in r["settings"].items():
        for rule, b in e["against_hungarian"].items():
            name = ROW_NAMES.get(rule, ("gnn", rule))[0]
            lines.append(
                f"| {setting} | {e['clusters']} | {b['pairs']} | {name} | {100 * b['mean']:+.1f} points | "
                f"{100 * b['low']:+.1f} … {100 * b['high']:+.1f} | "
                f"{b['better_pairs']} / {b['worse_pairs']} |"
            )
    lines += [
        "",
        "### Against the match threshold (thesis Fig. 5.15 left): gnn, gnn+anchors and baseline+gnn, "
        f"rule *{DEFAULT_RULE}*",
        "",
    ]
    header = "| setting | measure | " + " | ".join(str(t) for t in THRESHOLDS) + " |"
    lines += [header, "|---|---|" + "---|" * len(THRESHOLDS)]
    for setting, e in r["settings"].items():
        for rule in (DEFAULT_RULE, "anchors: fill", "baseline + gnn"):
            by_t = e["models"]["gnn"]["thresholds"][rule]
            shown = ROW_NAMES.get(rule, ("gnn", rule))[0]
            for key in ("precision", "recall", "matching_score"):
                row = " | ".join(_pct(by_t[t][key]) for t in THRESHOLDS)
                lines.append(f"| {setting} | {shown}: {key.replace('_', ' ')} | {row} |")
    lines += [
        "",
        f"### Ablations (thesis Fig. 5.15 right): matching score against the threshold, rule *{DEFAULT_RULE}*",
        "",
    ]
    lines += [
        "| setting | model | " + " | ".join(str(t) for t in THRESHOLDS) + " |",
        "|---|---|" + "---|" * len(THRESHOLDS),
    ]
    for setting, e in r["settings"].items():
        for name, m in e["models"].items():
            row = " | ".join(_pct(m["thresholds"][DEFAULT_RULE][t]["matching_score"]) for t in THRESHOLDS)
            lines.append(f"| {setting} | {r['models'][name]} | {row} |")
        for rule in ("all", "both"):
            value = _pct(e["hungarian"][rule]["matching_score"])
            lines.append(
                f"| {setting} | Hungarian baseline, rule {rule} (no threshold) | "
                + " | ".join(value for _ in THRESHOLDS)
                + " |"
            )
    missing = [label for name, (label, _) in ABLATIONS.items() if name not in r["models"]]
    if missing:
        lines += ["", f"Not measured (no weights): {', '.join(missing)}."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    from smallcrop_pipelines.association import DEFAULT_MATCH_THRESHOLD, DEFAULT_WEIGHTS

    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--weights", default=str(DEFAULT_WEIGHTS))
    p.add_argument("--ablations", default=str(REPO / "out" / "association_ablations"))
    p.add_argument("--train-ablations", action="store_true", help="train missing ablation weights first")
    p.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    p.add_argument("--seasons", type=int, default=2)
    p.add_argument("--clusters", type=int, default=6)
    p.add_argument("--width", type=int, default=1440)
    p.add_argument("--height", type=int, default=1080)
    p.add_argument("--threshold", type=float, default=DEFAULT_MATCH_THRESHOLD)
    p.add_argument("--json", help="also write the raw results here")
    p.add_argument(
        "--detector",
        nargs="+",
        default=["truth"],
        choices=["truth", "classical"],
        help="detections: truth masks with a detector's faults, and/or the classical segmenter's",
    )
    p.add_argument(
        "--classical-default-only",
        action="store_true",
        help="classical detections for the default setting only",
    )
    p.add_argument(
        "--training-cache", help="training-set cache for --train-ablations (default: under --ablations)"
    )
    p.add_argument(
        "--development",
        action="store_true",
        help=f"the development seeds ({DEVELOPMENT_SETTINGS}) instead of the evaluation seeds ({SETTINGS})",
    )
    p.add_argument("--cache", help="keep the rendered evaluation captures here (pickles; for development)")
    p.add_argument("--write", action="store_true", help="replace the association section of BENCHMARKS.md")
    args = p.parse_args(argv)

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    if args.threshold not in THRESHOLDS:
        raise SystemExit(f"--threshold must be one of {THRESHOLDS}")
    if args.development and args.write:
        raise SystemExit("--write records the evaluation seeds: not with --development")
    if args.train_ablations:
        train_ablations(Path(args.ablations), log, args.training_cache)
    result = run(args, log)
    text = format_result(result, args.threshold)
    print(text)
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1, default=str), encoding="utf-8")
    if args.write:
        write_section(text, BEGIN, END)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
