"""Stereo benchmark: SGBM on a 1440×1080 pair, and the whole stereo stage per capture with I/O.

Run ``.venv/bin/python benchmarks/stereo.py [--captures N] [--write]``. It prints

1. the SGBM table of :mod:`benchmarks.stereo_sgbm` (median seconds, pixels per second, peak
   memory; fruitlet range 0.2 m and panicle range 0.3 m), and
2. the stereo asset chain per simulated 1440×1080 capture through Dagster, exactly as
   ``smallcrop run stereo`` runs it (read + validate + rectify + Zarr write, disparity, table
   row; the Dagster run overhead included), with the share spent in the disparity itself,

and with ``--write`` replaces the stereo section of ``BENCHMARKS.md`` with the results, the
machine and the date. Both parts run in one process, one after the other, so their ratio is
meaningful even on a noisy machine.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from benchmarks.stereo_sgbm import format_table  # noqa: E402
from benchmarks.stereo_sgbm import run as run_sgbm  # noqa: E402

BEGIN, END = "<!-- stereo:begin -->", "<!-- stereo:end -->"


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, {platform.system()}"


def run_pipeline(n_captures: int, seed: int) -> dict[str, float]:
    """The stereo stage through Dagster on ``n_captures`` simulated 1440×1080 captures."""
    from smallcrop_pipelines.runner import run_captures
    from smallcrop_pipelines.sim.generate import simulate_captures
    from smallcrop_pipelines.storage.tables import TableStore

    with tempfile.TemporaryDirectory() as tmp:
        root, truth, out = Path(tmp) / "captures", Path(tmp) / "truth", Path(tmp) / "out"
        simulate_captures(root, truth, n_captures=n_captures, seed=seed)
        start = time.perf_counter()
        summary = run_captures(root, out, progress=lambda m: None)
        total = time.perf_counter() - start
        if summary.failed:
            raise RuntimeError(f"benchmark captures failed: {summary.failed}")
        rows = TableStore(out / "smallcrop.duckdb").read("stereo_frames")
    per_capture = total / n_captures
    disparity = statistics.median(rows["disparity_s"])
    return {
        "captures": n_captures,
        "per_capture_s": per_capture,
        "disparity_median_s": disparity,
        "disparity_share": disparity / per_capture,
        "valid_fraction_median": statistics.median(rows["valid_fraction"]),
    }


def format_pipeline(result: dict[str, float]) -> str:
    return "\n".join(
        [
            "| captures | whole stereo stage per capture (s) | disparity alone, median (s) | disparity share | valid px |",
            "|---|---|---|---|---|",
            f"| {result['captures']} | {result['per_capture_s']:.2f} | {result['disparity_median_s']:.2f} "
            f"| {result['disparity_share']:.0%} | {result['valid_fraction_median']:.0%} |",
        ]
    )


#: Hand-written notes in a section start with this line; ``write_section`` keeps them.
NOTES = "Notes (written by hand"
#: What kept notes are marked with (once): they describe the run they were written after.
KEPT_NOTES = "*(Kept by `--write` from an earlier run: check them against the numbers above.)*"


def write_section(text: str, begin: str = BEGIN, end: str = END, path: Path | None = None) -> None:
    """Replace the ``begin``..``end`` block of BENCHMARKS.md (or ``path``) by ``text`` (append it
    when missing). Hand-written notes of the old block (from a line starting :data:`NOTES` to the
    next heading or the block's end) are kept at the end of the new one, marked :data:`KEPT_NOTES`, unless ``text``
    brings notes of its own: a re-run must not silently drop what someone wrote about the numbers,
    nor pass old notes off as written for the new ones."""
    path = path or REPO / "BENCHMARKS.md"
    current = path.read_text(encoding="utf-8") if path.is_file() else "# Benchmarks\n"
    if begin in current and end in current:
        head, rest = current.split(begin, 1)
        old_block, tail = rest.split(end, 1)
        at = old_block.find(NOTES)
        if at >= 0 and NOTES not in text:
            notes = old_block[at:]
            heading = notes.find("\n#")  # the notes end at the next heading, or with the block
            notes = (notes if heading < 0 else notes[:heading]).strip()
            if KEPT_NOTES not in notes:
                notes = KEPT_NOTES + "\n\n" + notes
            text = text.rstrip("\n") + "\n\n" + notes + "\n"
        current = head + f"{begin}\n{text}\n{end}" + tail
    else:
        current = current.rstrip() + "\n\n" + f"{begin}\n{text}\n{end}" + "\n"
    path.write_text(current, encoding="utf-8")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--captures", type=int, default=6)
    parser.add_argument("--seed", type=int, default=2027)
    parser.add_argument("--write", action="store_true", help="update BENCHMARKS.md")
    args = parser.parse_args()
    sgbm = format_table(run_sgbm())
    print(sgbm)
    pipeline = format_pipeline(run_pipeline(args.captures, args.seed))
    print(pipeline)
    if args.write:
        write_section(
            "## Stereo (`benchmarks/stereo.py`)\n\n"
            f"Machine: {machine()}. Date: {dt.date.today().isoformat()}.\n"
            "Target: ≤ 0.6 s per 1440×1080 pair for the disparity itself at the fruitlet range.\n\n"
            "### SGBM on one 1440×1080 pair\n\n"
            f"{sgbm}\n\n"
            f"### The stereo stage per simulated capture, through Dagster (seed {args.seed})\n\n"
            f"{pipeline}\n"
        )


if __name__ == "__main__":
    main()
