"""Batching benchmark: the fruitlet captures of one season through Dagster, a run per capture vs batches.

Run ``.venv/bin/python benchmarks/batching.py [--clusters 6] [--days 2] [--batch-size 16] [--write]``.
Simulates a small season once, then materialises every capture's assets (stereo, tags, masks,
sizes; exactly ``smallcrop run fruitlets`` without the season run) into fresh output roots, with
``--batch-size 1`` (the old one run per capture) and with batches, alternating A, B, A, B so that
load from other processes hits both alike. Prints seconds per capture of each, their ratio, and
the Dagster events stored per capture (each event is a SQLite commit in the instance). With
``--write`` the table replaces the batching section of BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import datetime as dt
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.fruitlets import md_table, versions  # noqa: E402
from benchmarks.stereo import machine, write_section  # noqa: E402

BEGIN, END = "<!-- batching:begin -->", "<!-- batching:end -->"
DEFAULT_SEED = 61021


def one_pass(root: Path, out: Path, batch_size: int) -> tuple[float, int, int]:
    """(wall seconds, captures run, events stored) of materialising every capture of ``root``."""
    from smallcrop_pipelines.assets.captures import SECTION_ASSETS
    from smallcrop_pipelines.runner import open_instance, run_captures

    t0 = time.perf_counter()
    summary = run_captures(
        root,
        out,
        sections=("fruitlets",),
        section_assets=SECTION_ASSETS,
        batch_size=batch_size,
        progress=lambda message: None,
    )
    wall = time.perf_counter() - t0
    if summary.failed:
        raise SystemExit(f"benchmarks/batching.py: captures failed: {summary.failed[:3]}")
    instance = open_instance(out)
    events = sum(len(instance.all_logs(r.run_id)) for r in instance.get_runs())
    return wall, len(summary.succeeded), events


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clusters", type=int, default=6)
    parser.add_argument("--days", default="2021-05-18,2021-05-21")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--repeats", type=int, default=2, help="A/B pairs")
    parser.add_argument("--write", action="store_true", help="update BENCHMARKS.md")
    args = parser.parse_args(argv)

    from smallcrop_pipelines.sim.season import simulate_fruitlet_season

    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        root = work / "captures"
        simulate_fruitlet_season(
            root, work / "truth", n_clusters=args.clusters, days=args.days.split(","), seed=args.seed
        )
        per_capture: dict[int, list[float]] = {1: [], args.batch_size: []}
        events: dict[int, int] = {}
        for r in range(args.repeats):
            for size in (1, args.batch_size):
                wall, n, n_events = one_pass(root, work / f"out-{size}-{r}", size)
                per_capture[size].append(wall / n)
                events[size] = n_events // n
                print(f"batch size {size:3d}: {wall / n:.3f} s per capture ({n} captures)", flush=True)
    one, many = statistics.median(per_capture[1]), statistics.median(per_capture[args.batch_size])
    table = md_table(
        ["captures per run", "s per capture (median of passes)", "Dagster events per capture", "ratio"],
        [
            [1, one, events[1], 1.0],
            [args.batch_size, many, events[args.batch_size], many / one],
        ],
        digits=3,
    )
    text = (
        "## Batching (`benchmarks/batching.py`)\n\n"
        f"Machine: {machine()}. Date: {dt.date.today().isoformat()}. {versions()}.\n"
        f"Season: {args.clusters} clusters × {len(args.days.split(','))} days, seed {args.seed}; every "
        f"capture's stereo, tag, mask and size assets through Dagster, {args.repeats} alternating passes "
        f"each. Command: `.venv/bin/python benchmarks/batching.py --clusters {args.clusters} --days "
        f"{args.days} --batch-size {args.batch_size}`.\n\n{table}\n"
    )
    print(text)
    if args.write:
        write_section(text, BEGIN, END)
    return 0


if __name__ == "__main__":
    sys.exit(main())
