"""The ``smallcrop`` command (CONTRACTS.md §7).

Thin by design: ``run`` and ``demo`` drive Dagster (see :mod:`smallcrop_pipelines.runner`);
``disparity`` and ``calibrate`` call the stereo package directly. Exit status 0 on success,
non-zero with a one-line reason on stderr (naming the failing file or partition) otherwise.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from smallcrop_pipelines.errors import InputError

NOT_YET = {
    # command -> the part of the thesis it needs, not built yet (said plainly instead of faking a
    # result; no issue has been filed for these parts so far)
    ("simulate", "sorghum"): "the sorghum panicle simulator (sorghum seed counting, thesis ch. 4)",
    ("run", "sorghum"): "sorghum seed counting (thesis ch. 4); `smallcrop run stereo` runs the stereo stage",
    ("run", "seed-scans"): "seed-scan counting (sorghum seed counting, thesis ch. 4)",
    ("run", "nbv"): "next-best-view planning (thesis ch. 6)",
}


class CommandError(Exception):
    """A failure to report as one line on stderr with a non-zero exit."""


def _board(text: str) -> tuple[int, int]:
    try:
        cols, rows = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--board must be COLSxROWS, e.g. 9x6 (got {text!r})") from None
    if cols < 2 or rows < 2:
        raise argparse.ArgumentTypeError(f"--board needs at least 2x2 inner corners (got {text!r})")
    return cols, rows


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="smallcrop", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("demo", help="simulate a small season of every kind and run every pipeline")
    demo.add_argument("--out", default="demo-out", help="output root (default: ./demo-out)")
    demo.add_argument("--captures", type=int, default=4, help="number of simulated captures")
    demo.add_argument("--seed", type=int, default=7)

    simulate = sub.add_parser("simulate", help="write simulated data in the contract layout")
    sim_sub = simulate.add_subparsers(dest="kind", required=True)
    for kind, count in (("fruitlets", "--clusters"), ("sorghum", "--panicles")):
        p = sim_sub.add_parser(kind)
        p.add_argument("--out", required=True)
        p.add_argument("--truth", required=True)
        p.add_argument(count, type=int, default=None)
        p.add_argument("--seed", type=int, default=0)
        if kind == "fruitlets":
            p.add_argument("--days", default=None)
            p.add_argument(
                "--encoding",
                default="linear",
                help="how the images are stored: linear (default, the renderer's values), srgb, "
                "or a gamma in [1, 3] (rig.yaml's encoding; the same scenes otherwise)",
            )
            p.add_argument("--width", type=int, default=1440, help="image width, px (default 1440)")
            p.add_argument("--height", type=int, default=1080, help="image height, px (default 1080)")
            p.add_argument(
                "--fx",
                type=float,
                default=None,
                help="focal length, px (default: 1750 at 1440 px wide, scaled with --width)",
            )
            p.add_argument("--baseline-m", type=float, default=0.06, help="stereo baseline, m (default 0.06)")
            p.add_argument(
                "--distance-m",
                type=float,
                nargs=2,
                metavar=("NEAR", "FAR"),
                default=None,
                help="range of the hand-held camera's distance to the cluster, m (default 0.2 0.35)",
            )
            p.add_argument(
                "--captures-per-cluster",
                type=int,
                default=1,
                help="captures of each cluster per day, each from its own pose (default 1)",
            )
        else:
            p.add_argument("--frames", type=int, default=None)
    scene = sim_sub.add_parser("scene", help="a random plant scene (scene.yaml + meshes)")
    scene.add_argument("--out", required=True)
    scene.add_argument("--seed", type=int, default=0)
    captures = sim_sub.add_parser("captures", help="a small generic capture root (demo data)")
    captures.add_argument("--out", required=True)
    captures.add_argument("--truth", required=True)
    captures.add_argument("--captures", type=int, default=4)
    captures.add_argument("--seed", type=int, default=0)
    coco = sim_sub.add_parser("coco", help="a simulated fruitlet season as COCO instance-segmentation labels")
    coco.add_argument("--out", required=True, help="dataset folder: annotations.json + images/")
    coco.add_argument("--clusters", type=int, default=4)
    coco.add_argument("--days", default=None, help="YYYY-MM-DD,... (default: as simulate fruitlets)")
    coco.add_argument("--seed", type=int, default=0)
    coco.add_argument("--width", type=int, default=1440)
    coco.add_argument("--height", type=int, default=1080)

    run = sub.add_parser("run", help="run a pipeline through Dagster")
    run_sub = run.add_subparsers(dest="pipeline", required=True)
    stereo = run_sub.add_parser("stereo", help="the stereo stage for every capture under ROOT")
    stereo.add_argument("--captures", required=True)
    stereo.add_argument("--out", required=True)
    stereo.add_argument("--points", action="store_true", help="also store metric point clouds")
    for name in ("fruitlets", "sorghum", "seed-scans"):
        p = run_sub.add_parser(name)
        p.add_argument("--captures", required=True)
        p.add_argument("--out", required=True)
    for p in (stereo, run_sub.choices["fruitlets"]):
        p.add_argument(
            "--batch-size",
            type=int,
            default=None,
            help="most captures per Dagster run (default: SMALLCROP_BATCH_SIZE or 32; 1: a run per capture)",
        )
        p.add_argument(
            "--workers",
            type=int,
            default=None,
            help="processes running batches side by side (default: SMALLCROP_WORKERS, else one per core, "
            "at most 2, for runs of at least 16 captures per worker)",
        )
    nbv = run_sub.add_parser("nbv")
    nbv.add_argument("--scene", required=True)
    nbv.add_argument("--out", required=True)
    nbv.add_argument("--planner", choices=["fvp", "sm-fvp", "nag-fvp", "rvp"], default="fvp")
    nbv.add_argument("--budget-s", type=float, default=120.0)
    nbv.add_argument("--seed", type=int, default=0)
    calipers = run_sub.add_parser("calipers")
    calipers.add_argument("--csv", required=True)
    calipers.add_argument("--out", required=True)

    report = sub.add_parser("report", help="write OUT/report.html")
    report.add_argument("--out", required=True)

    disparity = sub.add_parser("disparity", help="one pair with the configured disparity backend")
    disparity.add_argument("left")
    disparity.add_argument("right")
    disparity.add_argument("--rig", required=True)
    disparity.add_argument("--out", required=True, help="FILE.npy: float32 (height, width), NaN = invalid")
    disparity.add_argument("--backend", choices=["sgbm", "torchscript"], default="sgbm")
    disparity.add_argument("--model", help="TorchScript file for --backend torchscript")
    disparity.add_argument("--working-distance-m", type=float, default=None)

    calibrate = sub.add_parser("calibrate", help="chessboard stereo pairs -> rig.yaml")
    calibrate.add_argument("--pairs", required=True)
    calibrate.add_argument("--board", required=True, type=_board, help="inner corners COLSxROWS, e.g. 9x6")
    calibrate.add_argument("--square-mm", required=True, type=float)
    calibrate.add_argument("--out", required=True)

    ui = sub.add_parser("ui", help="open the Dagster UI on an output root (dagster dev)")
    ui.add_argument("--out", required=True)
    ui.add_argument("--captures", default=None, help="capture root (default: the one last run into OUT)")
    ui.add_argument("--port", type=int, default=3000)
    return parser


# ----------------------------------------------------------------------------- commands


def cmd_disparity(args: argparse.Namespace) -> int:
    import numpy as np

    from smallcrop_pipelines.capture.frames import check_pair, read_image
    from smallcrop_pipelines.capture.rig import StereoRig, load_rig
    from smallcrop_pipelines.resources.disparity import DISPARITY_BACKENDS
    from smallcrop_pipelines.stereo.rectify import rectification_for, rectify_pair

    rig = load_rig(args.rig)
    left_path, right_path = Path(args.left), Path(args.right)
    left, right = read_image(left_path), read_image(right_path)
    check_pair(left, right, rig, left_path, right_path)
    if not isinstance(rig, StereoRig):
        rect = rectification_for(rig)
        left, right = rectify_pair(left, right, rect)
        rig = rect.rig
        print("rectified the pair from the unrectified rig (the disparity is in rectified left-image pixels)")
    config: dict = {}
    if args.backend == "torchscript":
        if not args.model:
            raise CommandError("disparity: --backend torchscript needs --model FILE")
        config["model_path"] = args.model
    backend = DISPARITY_BACKENDS[args.backend](**config)
    start = time.perf_counter()
    kwargs = {} if args.working_distance_m is None else {"working_distance_m": args.working_distance_m}
    disp = backend.compute(left, right, rig, **kwargs).astype(np.float32)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.save(out, disp)
    valid = np.isfinite(disp)
    print(
        f"wrote {out}: {disp.shape[1]}×{disp.shape[0]} float32, {valid.mean():.1%} valid, "
        f"{time.perf_counter() - start:.2f} s ({args.backend})"
    )
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    from smallcrop_pipelines.capture.rig import save_rig
    from smallcrop_pipelines.stereo.calibrate import calibrate_stereo

    cols, rows = args.board
    result = calibrate_stereo(args.pairs, cols, rows, args.square_mm)
    for name, reason in result.skipped:
        print(f"skipped pair {name}: {reason}")
    path = save_rig(result.rig, args.out)
    print(
        f"wrote {path} from {len(result.used)} pair(s): RMS reprojection error {result.rms_px:.3f} px, "
        f"baseline {result.rig.baseline_m * 1000:.1f} mm"
    )
    return 0


def _print_summary(summary, out: Path) -> int:
    print(
        f"{len(summary.succeeded)} capture(s) processed, {len(summary.unchanged)} unchanged, "
        f"{len(summary.failed)} failed, {len(summary.problems)} path(s) skipped"
    )
    for relpath, reason in summary.failed:
        print(f"failed: {relpath}: {reason}", file=sys.stderr)
    if summary.batch_failures and not summary.failed:
        # every capture succeeded alone, so what failed was the batch itself: right, but slow
        print(
            f"smallcrop: warning: {len(summary.batch_failures)} batch(es) of captures failed as a whole "
            f"and were re-run one capture at a time, which then all succeeded (slower than it should "
            f"be; please report it); first reason: {summary.batch_failures[0]}",
            file=sys.stderr,
        )
    if summary.failed:
        first, reason = summary.failed[0]
        print(
            f"smallcrop: {len(summary.failed)} capture(s) failed; first: {first}: {reason}", file=sys.stderr
        )
        return 1
    return 0


def _batch(args: argparse.Namespace) -> dict[str, int]:
    """``batch_size`` and ``workers`` of ``run stereo`` / ``run fruitlets`` (those given)."""
    chosen = {}
    for option, value in (("batch-size", args.batch_size), ("workers", args.workers)):
        if value is None:
            continue
        if value < 1:
            raise CommandError(f"--{option} must be >= 1 (got {value})")
        chosen[option.replace("-", "_")] = value
    return chosen


def cmd_run_stereo(args: argparse.Namespace) -> int:
    import dagster as dg

    from smallcrop_pipelines.runner import run_captures

    extra = [dg.AssetKey("point_clouds")] if args.points else []
    summary = run_captures(
        args.captures,
        args.out,
        extra_assets=extra,
        env=os.environ.get("SMALLCROP_ENV", "local"),
        **_batch(args),
    )
    return _print_summary(summary, Path(args.out))


def cmd_run_fruitlets(args: argparse.Namespace) -> int:
    from smallcrop_pipelines.runner import failure_reason, run_fruitlets

    summary, season = run_fruitlets(
        args.captures, args.out, env=os.environ.get("SMALLCROP_ENV", "local"), **_batch(args)
    )
    status = _print_summary(summary, Path(args.out))
    if not season.success:
        raise CommandError(f"run fruitlets: season: {failure_reason(season)}")
    _print_fruitlet_outcomes(Path(args.out))
    _print_growth(Path(args.out), "vision")
    return status


def _print_fruitlet_outcomes(out: Path) -> None:
    from smallcrop_pipelines.storage.tables import TableStore

    store = TableStore(out / "smallcrop.duckdb")
    if "fruitlet_captures" not in store.tables():
        return
    caps = store.read("fruitlet_captures")
    sizes = store.read("fruitlet_sizes") if "fruitlet_sizes" in store.tables() else None
    n_sized = int(sizes["diameter_mm"].notna().sum()) if sizes is not None and len(sizes) else 0
    print(f"fruitlets: {len(caps)} capture(s), {n_sized} fruitlet(s) sized")
    for row in caps[caps["status"] != "ok"].itertuples():
        print(f"  {row.relpath}: {row.status}: {row.error}")


def cmd_run_calipers(args: argparse.Namespace) -> int:
    from smallcrop_pipelines.runner import failure_reason, run_calipers

    result = run_calipers(args.csv, args.out, env=os.environ.get("SMALLCROP_ENV", "local"))
    if not result.success:
        raise CommandError(f"run calipers: {failure_reason(result)}")
    _print_growth(Path(args.out), "caliper")
    print(
        f"caliper growth written to {Path(args.out) / 'smallcrop.duckdb'} (fruitlet_growth, growth_summary)"
    )
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from smallcrop_pipelines.runner import failure_reason, run_report

    out = Path(args.out).resolve()
    result = run_report(out, env=os.environ.get("SMALLCROP_ENV", "local"))
    if not result.success:
        raise CommandError(f"report: {failure_reason(result)}")
    metadata = {}
    for event in result.get_asset_materialization_events():
        if event.asset_key and event.asset_key.path[-1] == "season_report":
            metadata = event.materialization.metadata
    figures = getattr(metadata.get("figures"), "value", "?")
    notes = getattr(metadata.get("no_data"), "value", None) or []
    print(f"wrote {out / 'report.html'} ({figures} figure(s) beside it, {len(notes)} 'no data' note(s))")
    return 0


def _print_growth(out: Path, source: str) -> None:
    """One line per pair of days of ``growth_summary`` for ``source``."""
    from smallcrop_pipelines.storage.tables import TableStore

    summary = TableStore(out / "smallcrop.duckdb").read("growth_summary", where={"source": source})
    for row in summary.sort_values(["start_day", "end_day"]).itertuples(index=False):
        mfg = "—" if pd_isna(row.mfg_mm) else f"{row.mfg_mm:.2f} mm"
        pct = "—" if pd_isna(row.abscise_percent) else f"{row.abscise_percent:.1f} %"
        print(
            f"{source} {row.start_day:%Y-%m-%d} → {row.end_day:%Y-%m-%d}: {row.n_fruitlets} fruit measured "
            f"on both days, {row.n_missing} missing, {row.n_outliers} outliers; MFG {mfg}, "
            f"predicted to abscise {pct}"
        )


def pd_isna(value) -> bool:
    import pandas as pd

    return value is None or bool(pd.isna(value))


def cmd_simulate_scene(args: argparse.Namespace) -> int:
    import numpy as np

    from smallcrop_pipelines.sim.generate import random_plant_scene
    from smallcrop_pipelines.sim.scene import save_scene

    scene = random_plant_scene(np.random.default_rng(args.seed))
    path = save_scene(scene, args.out)
    print(f"wrote scene {path}")
    return 0


DEFAULT_SEASON_DAYS = "2024-05-06,2024-05-09,2024-05-13"


def _season_days(text: str | None, command: str) -> list:
    """``--days YYYY-MM-DD,...`` (default :data:`DEFAULT_SEASON_DAYS`) as dates."""
    import datetime as dt

    try:
        return [
            dt.date.fromisoformat(d.strip()) for d in (text or DEFAULT_SEASON_DAYS).split(",") if d.strip()
        ]
    except ValueError:
        raise CommandError(f"{command}: --days must be YYYY-MM-DD,YYYY-MM-DD,... (got {text!r})") from None


def cmd_simulate_fruitlets(args: argparse.Namespace) -> int:
    from smallcrop_pipelines.capture.rig import normalise_encoding
    from smallcrop_pipelines.sim.generate import default_camera
    from smallcrop_pipelines.sim.season import (
        DISTANCE_M,
        captures_per_cluster_checked,
        hand_held_distance_m,
        simulate_fruitlet_season,
    )

    days = _season_days(args.days, "simulate fruitlets")
    clusters = 4 if args.clusters is None else args.clusters
    start = time.perf_counter()
    try:
        encoding = normalise_encoding(args.encoding)
    except ValueError as exc:
        print(f"smallcrop: simulate fruitlets: --encoding {exc}", file=sys.stderr)
        return 2
    try:
        default_camera(args.width, args.height, fx=args.fx, baseline_m=args.baseline_m)
        distance_m = hand_held_distance_m(args.distance_m or DISTANCE_M)
        captures_per_cluster_checked(args.captures_per_cluster)
    except ValueError as exc:
        print(f"smallcrop: simulate fruitlets: {exc}", file=sys.stderr)
        return 2
    written = simulate_fruitlet_season(
        args.out,
        args.truth,
        n_clusters=clusters,
        days=days,
        seed=args.seed,
        encoding=encoding,
        width=args.width,
        height=args.height,
        fx=args.fx,
        baseline_m=args.baseline_m,
        distance_m=distance_m,
        captures_per_cluster=args.captures_per_cluster,
    )
    print(
        f"wrote {len(written)} capture(s) of {clusters} cluster(s) over {len(days)} day(s) under {args.out} "
        f"(truth in {Path(args.truth) / 'fruitlets.csv'}) in {time.perf_counter() - start:.0f} s"
    )
    return 0


def cmd_simulate_captures(args: argparse.Namespace) -> int:
    from smallcrop_pipelines.sim.generate import simulate_captures

    written = simulate_captures(args.out, args.truth, n_captures=args.captures, seed=args.seed)
    print(f"wrote {len(written)} capture(s) under {args.out} (truth in {args.truth})")
    return 0


def cmd_simulate_coco(args: argparse.Namespace) -> int:

    from smallcrop_pipelines.sim.coco import export_fruitlet_coco

    days = _season_days(args.days, "simulate coco")
    if args.width < 16 or args.height < 16:
        raise CommandError(
            f"simulate coco: --width and --height must be >= 16 (got {args.width}x{args.height})"
        )
    start = time.perf_counter()
    done = export_fruitlet_coco(
        args.out, n_clusters=args.clusters, days=days, seed=args.seed, width=args.width, height=args.height
    )
    print(
        f"wrote {done.n_images} image(s) with {done.n_annotations} fruitlet mask(s) ({done.n_cluster} "
        f"fruitlet_cluster, {done.n_other} fruitlet_other) to {done.annotations_path} "
        f"in {time.perf_counter() - start:.0f} s"
    )
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from smallcrop_pipelines.runner import (
        failure_reason,
        run_calipers,
        run_captures,
        run_fruitlets,
        run_report,
    )
    from smallcrop_pipelines.sim.calipers import simulate_caliper_season
    from smallcrop_pipelines.sim.generate import simulate_captures
    from smallcrop_pipelines.sim.season import simulate_fruitlet_season

    out = Path(args.out).resolve()
    captures, truth = out / "sim" / "captures", out / "sim" / "truth"
    start = time.perf_counter()
    print(f"[demo] simulating {args.captures} stereo capture(s) (seed {args.seed}) into {captures}")
    simulate_captures(captures, truth, n_captures=args.captures, seed=args.seed)
    print(f"[demo] running the stereo pipeline through Dagster (instance: {out / '.dagster'})")
    status = _print_summary(run_captures(captures, out, env="sim", extra_assets=[]), out)

    season_root, season_truth = out / "sim" / "season", out / "sim" / "season_truth"
    days = ["2024-05-01", "2024-05-04"]
    print(f"[demo] simulating a fruitlet season: 3 clusters on {', '.join(days)} into {season_root}")
    simulate_fruitlet_season(season_root, season_truth, n_clusters=3, days=days, seed=args.seed)
    print("[demo] running the fruitlet pipeline (tags, masks, sizes, tracks, growth) through Dagster")
    summary, season = run_fruitlets(season_root, out, env="sim")
    status = _print_summary(summary, out) or status
    if not season.success:
        print(f"smallcrop: demo: fruitlet season failed: {failure_reason(season)}", file=sys.stderr)
        status = status or 1
    else:
        _print_fruitlet_outcomes(out)
        _print_growth(out, "vision")

    calipers = out / "sim" / "calipers.csv"
    simulate_caliper_season(calipers, seed=args.seed)
    print(f"[demo] running the growth model on a simulated caliper season ({calipers})")
    result = run_calipers(calipers, out, env="sim")
    if not result.success:
        print(f"smallcrop: demo: growth model failed: {failure_reason(result)}", file=sys.stderr)
        status = status or 1
    else:
        _print_growth(out, "caliper")
    report = run_report(out, env="sim")
    if report.success:
        print(f"[demo] season report: {out / 'report.html'}")
    else:
        print(f"smallcrop: demo: report failed: {failure_reason(report)}", file=sys.stderr)
        status = status or 1
    print(f"[demo] finished in {time.perf_counter() - start:.0f} s")
    print("[demo] pipelines run: stereo; fruitlets (cluster_tags, fruitlet_masks, fruitlet_sizes,")
    print("[demo]   fruitlet_tracks); growth model on vision and caliper data; the season report.")
    print("[demo] not built yet, so not in the demo: sorghum seed counting (ch. 4), next-best-view (ch. 6).")
    print(f"[demo] tables: {out / 'smallcrop.duckdb'}   arrays: {out / 'smallcrop.zarr'}")
    print(f"[demo] open the runs, logs and asset graph in the Dagster UI:  smallcrop ui --out {out}")
    return status


def cmd_ui(args: argparse.Namespace) -> int:
    from smallcrop_pipelines.runner import instance_home, read_settings

    out = Path(args.out).resolve()
    settings = read_settings(out)
    captures = args.captures or settings.get("captures")
    if not captures:
        raise CommandError(f"ui: no capture root known for {out}; pass --captures ROOT")
    env = {
        **os.environ,
        "DAGSTER_HOME": str(instance_home(out)),
        "SMALLCROP_CAPTURES": str(Path(captures).resolve()),
        "SMALLCROP_OUT": str(out),
        "SMALLCROP_ENV": settings.get("env", os.environ.get("SMALLCROP_ENV", "local")),
    }
    cmd = [
        sys.executable, "-m", "dagster", "dev", "-m", "smallcrop_pipelines.definitions", "-p", str(args.port),
    ]  # fmt: skip
    print(f"starting the Dagster UI on http://127.0.0.1:{args.port} (Ctrl-C stops it)")
    os.execvpe(cmd[0], cmd, env)
    return 0  # pragma: no cover - exec does not return


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    key = tuple(
        v for v in (args.command, getattr(args, "kind", None) or getattr(args, "pipeline", None)) if v
    )
    try:
        if key in NOT_YET:
            raise CommandError(f"{' '.join(key)}: not implemented yet: {NOT_YET[key]}")
        handler = {
            ("demo",): cmd_demo,
            ("disparity",): cmd_disparity,
            ("calibrate",): cmd_calibrate,
            ("run", "stereo"): cmd_run_stereo,
            ("run", "fruitlets"): cmd_run_fruitlets,
            ("run", "calipers"): cmd_run_calipers,
            ("report",): cmd_report,
            ("simulate", "scene"): cmd_simulate_scene,
            ("simulate", "fruitlets"): cmd_simulate_fruitlets,
            ("simulate", "captures"): cmd_simulate_captures,
            ("simulate", "coco"): cmd_simulate_coco,
            ("ui",): cmd_ui,
        }[key]
        return handler(args)
    except (InputError, CommandError, FileNotFoundError, ValueError) as err:
        print(f"smallcrop: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
