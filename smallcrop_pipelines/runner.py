"""Running pipelines through Dagster from the command line, against an instance kept in ``OUT/``.

Every ``smallcrop run`` materialises assets with the same definitions the UI loads, against the
Dagster instance in ``OUT/.dagster`` (runs, logs and metadata show in ``smallcrop ui``).
Consecutive captures that need the same assets share a run (a batch,
:func:`~smallcrop_pipelines.assets.captures.batch_runs`); a batch in which a capture fails is
re-run capture by capture, so one bad capture fails alone and the others go on.
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import dagster as dg
import yaml

from smallcrop_pipelines.assets.captures import (
    CAPTURES,
    DEFAULT_BATCH_SIZE,
    STEREO_SECTIONS,
    CapturePlan,
    PlannedBatch,
    PlannedRun,
    batch_runs,
    failed_capture_row,
    plan_capture_runs,
    step_failure_reason,
)
from smallcrop_pipelines.storage.dagster_sqlite import storage_config

log = logging.getLogger("smallcrop")

INSTANCE_DIR = ".dagster"
SETTINGS_FILE = "smallcrop.yaml"
# One op at a time per pool (duckdb_writer, camera, arm, gpu) across all runs of this instance.
INSTANCE_YAML = {
    "telemetry": {"enabled": False},
    "concurrency": {"pools": {"default_limit": 1}},
    "run_monitoring": {"enabled": True, "free_slots_after_run_end_seconds": 30},
}
# The command prints its own one-line progress and failure reasons; the full Dagster log of every
# run (errors and stack traces included) stays in the instance and shows in `smallcrop ui`.
QUIET_RUN_CONFIG = {"loggers": {"console": {"config": {"log_level": "CRITICAL"}}}}


#: Keys of ``dagster.yaml`` that choose the instance's storage: when one is there, it is the user's.
STORAGE_KEYS = ("storage", "run_storage", "event_log_storage", "schedule_storage")


def instance_home(out: str | Path) -> Path:
    """``OUT/.dagster``, created with this project's ``dagster.yaml`` when missing.

    The instance stores its runs and events with :class:`~smallcrop_pipelines.storage.dagster_sqlite.
    SmallcropSqliteStorage` (Dagster's SQLite files, pooled connections) at ``OUT/.dagster``; the
    entry names the folder's absolute path, so it is rewritten when ``OUT`` has moved. A storage
    of the user's own in the file (``storage: sqlite: ...``, Postgres, ...) is left alone, and so
    is everything else in it.
    """
    home = Path(out).resolve() / INSTANCE_DIR
    home.mkdir(parents=True, exist_ok=True)
    path = home / "dagster.yaml"
    current = (yaml.safe_load(path.read_text(encoding="utf-8")) or {}) if path.is_file() else None
    config = dict(INSTANCE_YAML) if current is None else dict(current)
    ours = storage_config(str(home))
    storage = config.get("storage")
    if not any(key in config for key in STORAGE_KEYS) or (
        isinstance(storage, dict) and storage.get("custom", {}).get("module") == ours["custom"]["module"]
    ):
        config["storage"] = ours
    if config != current:
        path.write_text(yaml.safe_dump(config, sort_keys=False), encoding="utf-8")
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


PID_TAG, HOST_TAG = "smallcrop/pid", "smallcrop/host"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def release_stale_claims(instance: dg.DagsterInstance, progress: Callable[[str], None] = print) -> int:
    """Free concurrency-pool slots held by runs that can no longer release them.

    A command-line run killed inside a pooled step (``duckdb_writer``) leaves its slot claimed,
    and every later run would wait for it forever. A slot is stale when its run is unknown or
    finished, or when it is a command-line run of this host whose process is gone (that run is
    then marked failed, so the UI tells the truth). Runs launched by the daemon are left to the
    daemon's run monitoring.

    Returns:
        The number of runs whose slots were freed.
    """
    storage = instance.event_log_storage
    if not storage.supports_global_concurrency_limits:
        return 0
    freed: set[str] = set()
    for key in storage.get_concurrency_keys():
        info = storage.get_concurrency_info(key)
        # claimed slots and steps queued for one: a queued step of a dead run would be handed
        # the slot as soon as it is freed, and hold it forever in turn
        for run_id in dict.fromkeys(
            [s.run_id for s in info.claimed_slots] + [s.run_id for s in info.pending_steps]
        ):
            if run_id in freed:
                continue
            run = instance.get_run_by_id(run_id)
            dead_cli_run = (
                run is not None
                and not run.is_finished
                and run.tags.get(HOST_TAG) == socket.gethostname()
                and PID_TAG in run.tags
                and not _pid_alive(int(run.tags[PID_TAG]))
            )
            if run is None or run.is_finished or dead_cli_run:
                if dead_cli_run:
                    instance.report_run_failed(run, "the smallcrop process running it has gone")
                storage.free_concurrency_slots_for_run(run_id)
                freed.add(run_id)
                progress(f"freed the '{key}' pool slot of stale run {run_id}")
    return len(freed)


@dataclass
class RunSummary:
    """What a command-line run did, capture by capture."""

    succeeded: list[str] = field(default_factory=list)
    failed: list[tuple[str, str]] = field(default_factory=list)
    unchanged: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    run_ids: list[str] = field(default_factory=list)
    #: Why each batch of captures that failed as a whole failed (its captures were then run one
    #: by one, each failure its own; one capture's bad input is the usual reason).
    batch_failures: list[str] = field(default_factory=list)


def failure_reason(result: dg.ExecuteInProcessResult) -> str:
    """The one-line reason a run failed: the innermost error message of its first failed step."""
    return step_failure_reason(result.all_events)


#: Worker processes of a command-line run (``SMALLCROP_WORKERS``, ``--workers``): batches of
#: captures run side by side, each a Dagster run of its own. One process runs one step at a time
#: and most steps use one core, so a second process keeps the second core of a laptop busy.
#: Without a choice: one per CPU core, at most :data:`MAX_AUTO_WORKERS`, and only for runs of at
#: least :data:`MIN_CAPTURES_PER_WORKER` captures per worker — a worker takes ~5 s to start
#: (imports, definitions, instance), the work of about 4 captures.
MAX_AUTO_WORKERS = 2
MIN_CAPTURES_PER_WORKER = 16


def choose_workers(requested: int | None, n_captures: int) -> int:
    """How many processes run ``n_captures`` planned captures (``requested``: the caller's choice,
    else ``SMALLCROP_WORKERS``, else automatic; see :data:`MAX_AUTO_WORKERS`)."""
    if requested is None and os.environ.get("SMALLCROP_WORKERS"):
        requested = int(os.environ["SMALLCROP_WORKERS"])
    if requested is not None:
        if requested < 1:
            raise ValueError(f"workers must be >= 1 (got {requested})")
        return max(1, min(requested, n_captures))
    auto = min(MAX_AUTO_WORKERS, os.cpu_count() or 1)
    return max(1, min(auto, n_captures // MIN_CAPTURES_PER_WORKER))


def balanced_batch_size(n_captures: int, batch_size: int, workers: int) -> int:
    """Captures per batch: at most ``batch_size``, and as many batches as a multiple of
    ``workers``, so that every worker runs as many batches (none idles while another runs the
    last one). 160 captures, 32, 2 workers: 6 batches of 27 (not 5 of 32); 64, 32, 2: 2 of 32."""
    if n_captures < 1:
        return max(1, batch_size)
    rounds = -(-n_captures // (workers * batch_size))  # batches per worker
    return max(1, -(-n_captures // (workers * rounds)))


@dataclass(frozen=True)
class BatchOutcome:
    """What one batch run gave (picklable: it comes back from a worker process)."""

    run_id: str
    success: bool
    reason: str


def execute_batch(
    job: dg.JobDefinition,
    instance: dg.DagsterInstance,
    batch: PlannedBatch,
    extra_assets: Iterable[dg.AssetKey],
) -> BatchOutcome:
    selection = list(dict.fromkeys([*batch.asset_keys, *extra_assets]))
    result = job.execute_in_process(
        instance=instance,
        partition_key=batch.partition_key,
        asset_selection=selection,
        raise_on_error=False,
        run_config=QUIET_RUN_CONFIG,
        tags={
            "smallcrop/capture": batch.describe(),
            **batch.tags,
            PID_TAG: str(os.getpid()),
            HOST_TAG: socket.gethostname(),
        },
    )
    return BatchOutcome(result.run_id, result.success, "" if result.success else failure_reason(result))


def run_captures(
    captures: str | Path,
    out: str | Path,
    *,
    sections: Iterable[str] = STEREO_SECTIONS,
    env: str = "local",
    extra_assets: Iterable[dg.AssetKey] = (),
    section_assets: dict[str, tuple[dg.AssetKey, ...]] | None = None,
    batch_size: int = DEFAULT_BATCH_SIZE,
    workers: int | None = None,
    progress: Callable[[str], None] = print,
) -> RunSummary:
    """Register the captures under ``captures`` and materialise their new or changed assets.

    Args:
        captures: the capture root.
        out: the output root (stores and the Dagster instance live there).
        sections: layout sections to run.
        env: the resource preset.
        extra_assets: more per-capture assets to materialise for every capture that runs.
        section_assets: the per-capture assets of each section to keep up to date (default: the
            stereo chain only; see :func:`~smallcrop_pipelines.assets.captures.plan_capture_runs`).
        batch_size: most captures per Dagster run (consecutive captures needing the same assets
            share a run; a batch in which a capture fails is re-run capture by capture).
        workers: processes running batches side by side (1: all in this process; ``None``: see
            :func:`choose_workers`). Batches are sized so that every worker runs as many
            (:func:`balanced_batch_size`).
        progress: where one-line progress messages go.
    """
    from smallcrop_pipelines.assets.captures import STEREO_ONLY
    from smallcrop_pipelines.definitions import build_definitions, capture_job

    captures, out = Path(captures).resolve(), Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    remember_settings(out, captures=str(captures), env=env)
    instance = open_instance(out)
    release_stale_claims(instance, progress)
    defs = build_definitions(captures, out, env)
    job = defs.resolve_job_def(capture_job.name)
    extra = tuple(extra_assets)
    plan_for = STEREO_ONLY if section_assets is None else section_assets
    plan: CapturePlan = plan_capture_runs(instance, captures, sections, plan_for)
    summary = RunSummary(problems=[str(p) for p in plan.problems])
    for problem in plan.problems:
        progress(f"skipped (does not match the layout): {problem}")
    if plan.new_keys:
        instance.add_dynamic_partitions(CAPTURES.name, plan.new_keys)
        progress(f"registered {len(plan.new_keys)} new capture(s)")
    summary.unchanged = [ref.relpath for ref in plan.unchanged]
    if plan.unchanged:
        progress(f"{len(plan.unchanged)} capture(s) unchanged since their last run: nothing to do for them")
    order = instance.get_dynamic_partitions(CAPTURES.name)
    workers = choose_workers(workers, len(plan.runs))
    batches = batch_runs(plan.runs, order, balanced_batch_size(len(plan.runs), batch_size, workers))

    def failed(run: PlannedRun, reason: str) -> None:
        summary.failed.append((run.ref.relpath, reason))
        progress(f"    FAILED {run.ref.relpath}: {reason}")
        record_failed_capture(out, run.ref, run.versions.images, reason)

    def run_alone(run: PlannedRun) -> None:
        outcome = execute_batch(job, instance, PlannedBatch((run,)), extra)
        summary.run_ids.append(outcome.run_id)
        if outcome.success:
            summary.succeeded.append(run.ref.relpath)
        else:
            failed(run, outcome.reason)

    def finished(i: int, batch: PlannedBatch, outcome: BatchOutcome) -> None:
        summary.run_ids.append(outcome.run_id)
        progress(
            f"[{i}/{len(batches)}] {batch.describe()}: {', '.join(k.path[-1] for k in batch.asset_keys)}"
        )
        if outcome.success:
            summary.succeeded.extend(run.ref.relpath for run in batch.runs)
            return
        if len(batch.runs) == 1:
            failed(batch.runs[0], outcome.reason)
            return
        # the captures that did not fail are stored and materialised up to the failed step: plan
        # again what each still needs and run them one by one, so each failure is its own
        progress(f"    a capture of this batch failed ({outcome.reason}); running its captures one by one")
        summary.batch_failures.append(outcome.reason)
        keys = set(batch.keys)
        again = {
            r.ref.key: r
            for r in plan_capture_runs(instance, captures, sections, plan_for).runs
            if r.ref.key in keys
        }
        for run in batch.runs:
            if run.ref.key in again:
                progress(
                    f"    {run.ref.relpath}: {', '.join(k.path[-1] for k in again[run.ref.key].asset_keys)}"
                )
                run_alone(again[run.ref.key])
            else:
                summary.succeeded.append(run.ref.relpath)

    if workers == 1 or len(batches) == 1:
        for i, batch in enumerate(batches, 1):
            finished(i, batch, execute_batch(job, instance, batch, extra))
        return summary
    from smallcrop_pipelines.batch_worker import run_in_workers

    progress(f"{len(batches)} batches on {workers} worker processes")
    done = iter(range(1, len(batches) + 1))
    left = run_in_workers(
        captures,
        out,
        env,
        batches,
        extra,
        workers,
        lambda k, outcome: finished(next(done), batches[k], outcome),
    )
    for k in left:  # a worker died: run what it did not report here
        progress(f"    a worker process stopped early; running {batches[k].describe()} in this process")
        finished(next(done), batches[k], execute_batch(job, instance, batches[k], extra))
    rank = {run.ref.relpath: i for i, run in enumerate(plan.runs)}
    summary.succeeded.sort(key=lambda relpath: rank.get(relpath, len(rank)))  # plan order, not finish order
    return summary


def record_failed_capture(out: str | Path, ref, fingerprint: str, reason: str) -> None:
    """Give a failed capture its row in the ``captures`` table (``status = 'failed'``, the reason).

    Its earlier results stay as they were (a capture that ran before and now fails keeps them
    until it runs again); a later successful run replaces this row.
    """
    from smallcrop_pipelines.resources.stores import stores_for_out

    row = failed_capture_row(ref, fingerprint, reason)
    stores_for_out(out)["tables"].replace_partition("captures", row, key={"capture_key": ref.key})


def run_fruitlets(
    captures: str | Path,
    out: str | Path,
    *,
    env: str = "local",
    batch_size: int = DEFAULT_BATCH_SIZE,
    workers: int | None = None,
    progress: Callable[[str], None] = print,
) -> tuple[RunSummary, dg.ExecuteInProcessResult]:
    """The fruitlet pipeline: every new or changed capture of ``fruitlets/`` (stereo, tags, masks,
    sizes; in batches of up to ``batch_size`` captures per run, ``workers`` runs at a time), then one ``season`` run (tracks
    and growth tables over all captures).

    Returns:
        The per-capture summary and the season run's result.
    """
    from smallcrop_pipelines.assets.captures import SECTION_ASSETS
    from smallcrop_pipelines.definitions import build_definitions, season_job

    summary = run_captures(
        captures,
        out,
        sections=("fruitlets",),
        env=env,
        section_assets=SECTION_ASSETS,
        batch_size=batch_size,
        workers=workers,
        progress=progress,
    )
    progress("season: fruitlet tracks and growth tables")
    defs = build_definitions(Path(captures).resolve(), Path(out).resolve(), env)
    result = defs.resolve_job_def(season_job.name).execute_in_process(
        instance=open_instance(out),
        raise_on_error=False,
        run_config=QUIET_RUN_CONFIG,
        tags={"smallcrop/season": str(captures), PID_TAG: str(os.getpid()), HOST_TAG: socket.gethostname()},
    )
    summary.run_ids.append(result.run_id)
    return summary, result


def run_calipers(csv: str | Path, out: str | Path, *, env: str = "local") -> dg.ExecuteInProcessResult:
    """Import a caliper CSV and recompute the growth tables through Dagster (the ``growth`` job)."""
    from smallcrop_pipelines.definitions import build_definitions, growth_job

    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    instance = open_instance(out)
    release_stale_claims(instance)
    settings = read_settings(out)
    defs = build_definitions(settings.get("captures", str(out / "captures")), out, env)
    return defs.resolve_job_def(growth_job.name).execute_in_process(
        instance=instance,
        raise_on_error=False,
        run_config={
            **QUIET_RUN_CONFIG,
            "ops": {"caliper_measurements": {"config": {"csv": str(Path(csv).resolve())}}},
        },
        tags={"smallcrop/calipers": str(csv), PID_TAG: str(os.getpid()), HOST_TAG: socket.gethostname()},
    )


def report_definitions(out: str | Path, *, env: str = "local") -> tuple[dg.Definitions, str]:
    """The code location's definitions for ``OUT`` and the name of its ``report`` job.

    Uses the ``report`` job of :func:`~smallcrop_pipelines.definitions.build_definitions` when the
    code location wires one; otherwise a small code location with the growth and report assets
    and that job alone (same asset keys, so the runs and materialisations are the same in the UI).
    """
    from smallcrop_pipelines.assets.growth import GROWTH_ASSETS
    from smallcrop_pipelines.assets.report import REPORT_ASSETS, REPORT_JOB_ASSETS, REPORT_JOB_NAME
    from smallcrop_pipelines.definitions import build_definitions, growth_resource
    from smallcrop_pipelines.resources.stores import stores_for_out

    out = Path(out).resolve()
    settings = read_settings(out)
    defs = build_definitions(settings.get("captures", str(out / "captures")), out, env)
    if any(getattr(job, "name", None) == REPORT_JOB_NAME for job in defs.jobs or ()):
        return defs, REPORT_JOB_NAME
    job = dg.define_asset_job(name=REPORT_JOB_NAME, selection=dg.AssetSelection.assets(*REPORT_JOB_ASSETS))
    resources = {**stores_for_out(out), "growth": growth_resource(env)}
    defs = dg.Definitions(assets=[*GROWTH_ASSETS, *REPORT_ASSETS], jobs=[job], resources=resources)
    return defs, REPORT_JOB_NAME


def run_report(out: str | Path, *, env: str = "local") -> dg.ExecuteInProcessResult:
    """Recompute the growth tables from what ``OUT`` holds and write ``OUT/report.html`` through
    Dagster (the ``report`` job: ``fruitlet_growth``, ``growth_summary``, ``season_report``).

    Raises:
        FileNotFoundError: ``OUT`` holds no result tables at all (nothing is created then).
    """
    from smallcrop_pipelines.resources.stores import TABLES_NAME
    from smallcrop_pipelines.storage.tables import TableStore

    out = Path(out).resolve()
    database = out / TABLES_NAME
    if not database.is_file() or not TableStore(database).tables():
        raise FileNotFoundError(
            f"{database}: no result tables to report on; run a pipeline into {out} first "
            "(e.g. smallcrop run calipers --csv FILE --out OUT)"
        )
    instance = open_instance(out)
    release_stale_claims(instance)
    defs, job_name = report_definitions(out, env=env)
    return defs.resolve_job_def(job_name).execute_in_process(
        instance=instance,
        raise_on_error=False,
        run_config=QUIET_RUN_CONFIG,
        tags={"smallcrop/report": str(out), PID_TAG: str(os.getpid()), HOST_TAG: socket.gethostname()},
    )
