"""Running pipelines through Dagster from the command line, against an instance kept in ``OUT/``.

Every ``smallcrop run`` materialises assets with the same definitions the UI loads, against the
Dagster instance in ``OUT/.dagster`` (runs, logs and metadata show in ``smallcrop ui``). Each
capture is its own run, so one bad capture fails alone and the others go on.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import dagster as dg
import yaml

from smallcrop_pipelines.assets.captures import CAPTURES, STEREO_SECTIONS, CapturePlan, plan_capture_runs

log = logging.getLogger("smallcrop")

INSTANCE_DIR = ".dagster"
SETTINGS_FILE = "smallcrop.yaml"
# One op at a time per pool (duckdb_writer, camera, arm, gpu) across all runs of this instance.
INSTANCE_YAML = {
    "telemetry": {"enabled": False},
    "concurrency": {"pools": {"default_limit": 1}},
    "run_monitoring": {"enabled": True, "free_slots_after_run_end_seconds": 30},
}
QUIET_RUN_CONFIG = {"loggers": {"console": {"config": {"log_level": "WARNING"}}}}


def instance_home(out: str | Path) -> Path:
    """``OUT/.dagster``, created with this project's ``dagster.yaml`` when missing."""
    home = Path(out).resolve() / INSTANCE_DIR
    home.mkdir(parents=True, exist_ok=True)
    config = home / "dagster.yaml"
    if not config.is_file():
        config.write_text(yaml.safe_dump(INSTANCE_YAML, sort_keys=False), encoding="utf-8")
    return home


def open_instance(out: str | Path) -> dg.DagsterInstance:
    """The persistent Dagster instance of an output root."""
    return dg.DagsterInstance.from_config(str(instance_home(out)))


def remember_settings(out: str | Path, **settings: str) -> None:
    """Record paths (capture root, preset) in ``OUT/smallcrop.yaml`` for ``smallcrop ui``."""
    path = Path(out) / SETTINGS_FILE
    current = yaml.safe_load(path.read_text(encoding="utf-8")) if path.is_file() else {}
    current = {**(current or {}), **settings}
    path.write_text(yaml.safe_dump(current, sort_keys=True), encoding="utf-8")


def read_settings(out: str | Path) -> dict[str, str]:
    path = Path(out) / SETTINGS_FILE
    return (yaml.safe_load(path.read_text(encoding="utf-8")) or {}) if path.is_file() else {}


@dataclass
class RunSummary:
    """What a command-line run did, capture by capture."""

    succeeded: list[str] = field(default_factory=list)
    failed: list[tuple[str, str]] = field(default_factory=list)
    unchanged: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    run_ids: list[str] = field(default_factory=list)


def failure_reason(result: dg.ExecuteInProcessResult) -> str:
    """The one-line reason a run failed: the innermost error message of its first failed step."""
    for event in result.all_events:
        if event.is_step_failure and event.step_failure_data is not None:
            error = event.step_failure_data.error
            while error is not None and error.cause is not None:
                error = error.cause
            if error is not None:
                return f"{event.step_key}: {error.message.strip().splitlines()[-1]}"
    return "run failed (see the Dagster UI for the log)"


def run_captures(
    captures: str | Path,
    out: str | Path,
    *,
    sections: Iterable[str] = STEREO_SECTIONS,
    env: str = "local",
    extra_assets: Iterable[dg.AssetKey] = (),
    progress: Callable[[str], None] = print,
) -> RunSummary:
    """Register the captures under ``captures`` and materialise their new or changed assets.

    Args:
        captures: the capture root.
        out: the output root (stores and the Dagster instance live there).
        sections: layout sections to run.
        env: the resource preset.
        extra_assets: more per-capture assets to materialise for every capture that runs.
        progress: where one-line progress messages go.
    """
    from smallcrop_pipelines.definitions import build_definitions, stereo_job

    captures, out = Path(captures).resolve(), Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    remember_settings(out, captures=str(captures), env=env)
    instance = open_instance(out)
    defs = build_definitions(captures, out, env)
    job = defs.resolve_job_def(stereo_job.name)
    plan: CapturePlan = plan_capture_runs(instance, captures, sections)
    summary = RunSummary(problems=[str(p) for p in plan.problems])
    for problem in plan.problems:
        progress(f"skipped (does not match the layout): {problem}")
    if plan.new_keys:
        instance.add_dynamic_partitions(CAPTURES.name, plan.new_keys)
        progress(f"registered {len(plan.new_keys)} new capture(s)")
    summary.unchanged = [ref.relpath for ref in plan.unchanged]
    if plan.unchanged:
        progress(f"{len(plan.unchanged)} capture(s) unchanged since their last run: nothing to do for them")
    for i, run in enumerate(plan.runs, 1):
        selection = list(dict.fromkeys([*run.asset_keys, *extra_assets]))
        progress(f"[{i}/{len(plan.runs)}] {run.ref.relpath} ({run.ref.key}): {', '.join(k.path[-1] for k in selection)}")
        result = job.execute_in_process(
            instance=instance,
            partition_key=run.ref.key,
            asset_selection=selection,
            raise_on_error=False,
            run_config=QUIET_RUN_CONFIG,
            tags={"smallcrop/capture": run.ref.relpath},
        )
        summary.run_ids.append(result.run_id)
        if result.success:
            summary.succeeded.append(run.ref.relpath)
        else:
            reason = failure_reason(result)
            summary.failed.append((run.ref.relpath, reason))
            progress(f"    FAILED {run.ref.relpath}: {reason}")
    return summary
