"""Runner benchmark: the fruitlet captures of one season through Dagster, configurations side by side.

Run ``.venv/bin/python benchmarks/batching.py [--clusters 6] [--days 2] [--batch-size 16]
[--repeats 2] [--write]``. Simulates a small season once, then materialises every capture's
assets (stereo, tags, masks, sizes; exactly ``smallcrop run fruitlets`` without the season run)
into fresh output roots, once per configuration and pass, the configurations alternating so that
load from other processes hits all alike:

* ``a run per capture``: ``--batch-size 1``, Dagster's own SQLite storage, one process (the
  runner before batching);
* ``batches, Dagster's storage``: batches, ``storage: sqlite`` in ``dagster.yaml``, one process;
* ``batches, pooled storage``: batches, the runner's default storage
  (:class:`~smallcrop_pipelines.storage.dagster_sqlite.SmallcropSqliteStorage`), one process;
* ``batches, pooled storage, 2 workers``: the same with two worker processes (the default on a
  2-core machine).

Prints seconds per capture of each (median over passes), its ratio to the first, and the Dagster
events stored per capture. With ``--write`` the table replaces the batching section of
BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.fruitlets import md_table, versions  # noqa: E402
from benchmarks.stereo import machine, write_section  # noqa: E402

BEGIN, END = "<!-- batching:begin -->", "<!-- batching:end -->"
DEFAULT_SEED = 61021


@dataclass(frozen=True)
class Setting:
    name: str
    batched: bool
    pooled_storage: bool
    workers: int


SETTINGS = (
    Setting("a run per capture, Dagster's storage, 1 process", False, False, 1),
    Setting("batches, Dagster's storage, 1 process", True, False, 1),
    Setting("batches, pooled storage, 1 process", True, True, 1),
    Setting("batches, pooled storage, 2 workers", True, True, 2),
)


def one_pass(root: Path, out: Path, setting: Setting, batch_size: int) -> tuple[float, int, int]:
    """(wall seconds, captures run, events stored) of materialising every capture of ``root``."""
    import yaml

    from smallcrop_pipelines.assets.captures import SECTION_ASSETS
    from smallcrop_pipelines.runner import INSTANCE_DIR, INSTANCE_YAML, open_instance, run_captures

    if not setting.pooled_storage:  # a storage of the user's own: the runner leaves it alone
        home = (out / INSTANCE_DIR).resolve()
        home.mkdir(parents=True)
        config = {**INSTANCE_YAML, "storage": {"sqlite": {"base_dir": str(home)}}}
        (home / "dagster.yaml").write_text(yaml.safe_dump(config), encoding="utf-8")
    t0 = time.perf_counter()
    summary = run_captures(
        root,
        out,
        sections=("fruitlets",),
        section_assets=SECTION_ASSETS,
        batch_size=batch_size if setting.batched else 1,
        workers=setting.workers,
        progress=lambda message: None,
    )
    wall = time.perf_counter() - t0
    if summary.failed:
        raise SystemExit(f"benchmarks/batching.py: captures failed: {summary.failed[:3]}")
    instance = open_instance(out)
    events = sum(len(instance.all_logs(r.run_id)) for r in instance.get_runs())
    instance.dispose()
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

    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        root = work / "captures"
        simulate_fruitlet_season(
            root, work / "truth", n_clusters=args.clusters, days=args.days.split(","), seed=args.seed
        )
        per_capture: dict[Setting, list[float]] = {setting: [] for setting in SETTINGS}
        events: dict[Setting, int] = {}
        for r in range(args.repeats):
            for k, setting in enumerate(SETTINGS):
                wall, n, n_events = one_pass(root, work / f"out-{k}-{r}", setting, args.batch_size)
                per_capture[setting].append(wall / n)
                events[setting] = n_events // n
                print(f"{setting.name}: {wall / n:.3f} s per capture ({n} captures)", flush=True)
    load_after = os.getloadavg()[0]
    medians = {setting: statistics.median(v) for setting, v in per_capture.items()}
    first = medians[SETTINGS[0]]
    table = md_table(
        ["configuration", "s per capture (median of passes)", "Dagster events per capture", "ratio"],
        [[s.name, medians[s], events[s], medians[s] / first] for s in SETTINGS],
        digits=3,
    )
    text = (
        "## Batching, storage and workers (`benchmarks/batching.py`)\n\n"
        f"Machine: {machine()}. Date: {dt.date.today().isoformat()}. {versions()}.\n"
        f"Season: {args.clusters} clusters × {len(args.days.split(','))} days, seed {args.seed}; every "
        f"capture's stereo, tag, mask and size assets through Dagster, batches of {args.batch_size}, "
        f"{args.repeats} alternating passes each. Command: `.venv/bin/python benchmarks/batching.py --clusters {args.clusters} --days "
        f"{args.days} --batch-size {args.batch_size}`. Load average (1 min) before / after: "
        f"{load_before:.1f} / {load_after:.1f} (2 cores: above ~1 another process shared the machine).\n\n{table}\n"
    )
    print(text)
    if args.write:
        write_section(text, BEGIN, END)
    return 0


if __name__ == "__main__":
    sys.exit(main())
