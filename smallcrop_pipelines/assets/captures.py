"""Capture registration: the ``captures`` dynamic partitions, the run planner and the sensor.

One planner, :func:`plan_capture_runs`, decides what to run for a capture root; the sensor
(``capture_sensor``, under the daemon) and the CLI (``smallcrop run ...``) both use it, so they
agree on what "new" and "changed" mean:

* a capture whose key is not yet a partition is *new*: it is registered, then all its
  per-capture assets run;
* a registered capture whose content versions (:func:`capture_versions`) differ from the data
  versions Dagster recorded for its last materialisation re-runs only the assets that depend on
  the changed files (images + rig -> the stereo chain; ``pose.txt`` -> ``frame_poses``);
* an unchanged capture runs nothing.
"""

import hashlib
import json
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import dagster as dg

from smallcrop_pipelines.assets.batch import (
    CAPTURE_BACKFILL,
    DATA_VERSION_TAG,
    RANGE_END_TAG,
    RANGE_START_TAG,
)
from smallcrop_pipelines.capture.layout import (
    CaptureRef,
    CaptureVersions,
    LayoutProblem,
    capture_versions,
    discover_captures,
)
from smallcrop_pipelines.resources.cameras import ReplayStereoCamera
from smallcrop_pipelines.resources.stores import TableStoreResource

CAPTURES = dg.DynamicPartitionsDefinition(name="captures")


def capture_asset(**kwargs):
    """``dg.asset`` for a per-capture stage: partitioned by :data:`CAPTURES`, a range of captures
    run as one batch (:data:`~smallcrop_pipelines.assets.batch.CAPTURE_BACKFILL`); ``kwargs`` go
    to ``dg.asset``."""
    return dg.asset(partitions_def=CAPTURES, backfill_policy=CAPTURE_BACKFILL, **kwargs)


STEREO_SECTIONS = ("fruitlets", "sorghum")

# Asset keys of the per-capture assets and the input each one depends on. The stereo chain
# depends on the images and the rig; frame_poses only on pose.txt.
IMAGE_ASSETS = (dg.AssetKey("rectified_frames"), dg.AssetKey("disparities"), dg.AssetKey("stereo_frames"))
POSE_ASSETS = (dg.AssetKey("frame_poses"),)
#: Per-capture assets of each pipeline beyond the stereo chain, in run order, per layout section.
FRUITLET_CAPTURE_ASSETS = (
    dg.AssetKey("cluster_tags"),
    dg.AssetKey("fruitlet_masks"),
    dg.AssetKey("fruitlet_sizes"),
)
#: What a full run does per section (images + rig -> these): the sensor's plan.
SECTION_ASSETS: dict[str, tuple[dg.AssetKey, ...]] = {
    "fruitlets": IMAGE_ASSETS + FRUITLET_CAPTURE_ASSETS,
    "sorghum": IMAGE_ASSETS,
}
#: Only the stereo chain, whatever the section (``smallcrop run stereo``).
STEREO_ONLY: dict[str, tuple[dg.AssetKey, ...]] = {"fruitlets": IMAGE_ASSETS, "sorghum": IMAGE_ASSETS}
VERSION_SOURCES = {IMAGE_ASSETS[0]: "images", POSE_ASSETS[0]: "pose"}
#: Most captures one run materialises (``SMALLCROP_BATCH_SIZE``): bigger batches spread the
#: per-run and per-step overhead thinner; a batch with a failing capture is re-run capture by
#: capture by the CLI, so very large batches make a failure costlier. (64 fruitlet captures on
#: 2 workers, 2026-12-22: 2 batches of 32 took 57–64 s, 4 of 16 66 s: a run costs ~3 s.)
DEFAULT_BATCH_SIZE = int(os.environ.get("SMALLCROP_BATCH_SIZE", "32"))


@dataclass(frozen=True)
class PlannedRun:
    """What to materialise for one capture."""

    ref: CaptureRef
    versions: CaptureVersions
    asset_keys: tuple[dg.AssetKey, ...]

    @property
    def run_key(self) -> str:
        """Unique per capture and content: the sensor never launches the same work twice."""
        return f"{self.ref.key}:{self.versions.images}:{self.versions.pose}"


@dataclass(frozen=True)
class PlannedBatch:
    """Captures materialised in one run: the same assets, consecutive ``captures`` partitions."""

    runs: tuple[PlannedRun, ...]

    @property
    def keys(self) -> list[str]:
        return [run.ref.key for run in self.runs]

    @property
    def asset_keys(self) -> tuple[dg.AssetKey, ...]:
        return self.runs[0].asset_keys

    @property
    def run_key(self) -> str:
        """Unique per set of captures, their content and the assets to run (one capture: its
        :attr:`PlannedRun.run_key`). After a batch with a failing capture, the others need other
        assets than the failed one, so they are planned (and keyed) apart from it."""
        if len(self.runs) == 1:
            return self.runs[0].run_key
        text = "\n".join(
            [*(run.run_key for run in self.runs), *(k.to_user_string() for k in self.asset_keys)]
        )
        digest = hashlib.sha256(text.encode()).hexdigest()[:24]
        return f"batch:{self.runs[0].ref.key}..{self.runs[-1].ref.key}:{digest}"

    @property
    def partition_key(self) -> str | None:
        """The partition of a one-capture run (``None`` for a range)."""
        return self.runs[0].ref.key if len(self.runs) == 1 else None

    @property
    def tags(self) -> dict[str, str]:
        """Run tags selecting the batch's partition range (none for one capture)."""
        if len(self.runs) == 1:
            return {}
        return {RANGE_START_TAG: self.runs[0].ref.key, RANGE_END_TAG: self.runs[-1].ref.key}

    def describe(self) -> str:
        first = self.runs[0].ref.relpath
        return (
            first
            if len(self.runs) == 1
            else f"{first} … {self.runs[-1].ref.relpath} ({len(self.runs)} captures)"
        )


def batch_runs(
    runs: Iterable[PlannedRun], partition_order: list[str], max_size: int = DEFAULT_BATCH_SIZE
) -> list[PlannedBatch]:
    """Group planned runs into batches: same assets, consecutive in ``partition_order``, at most ``max_size``.

    A Dagster partition range covers every partition between its ends, so a batch never spans a
    capture that is not in it. ``partition_order`` is the registered order of the ``captures``
    partitions (new keys appended in plan order, as the CLI and the sensor register them).
    """
    if max_size < 1:
        raise ValueError(f"batch size must be >= 1 (got {max_size})")
    index = {key: i for i, key in enumerate(partition_order)}
    groups: dict[tuple[dg.AssetKey, ...], list[PlannedRun]] = {}
    for run in runs:
        if run.ref.key not in index:
            raise ValueError(f"capture {run.ref.key} is not a registered partition")
        groups.setdefault(run.asset_keys, []).append(run)
    batches: list[PlannedBatch] = []
    for members in groups.values():
        members.sort(key=lambda r: index[r.ref.key])
        current: list[PlannedRun] = []
        for run in members:
            if current and (len(current) >= max_size or index[run.ref.key] != index[current[-1].ref.key] + 1):
                batches.append(PlannedBatch(tuple(current)))
                current = []
            current.append(run)
        if current:
            batches.append(PlannedBatch(tuple(current)))
    return batches


@dataclass
class CapturePlan:
    """The outcome of planning a capture root."""

    new_keys: list[str] = field(default_factory=list)
    runs: list[PlannedRun] = field(default_factory=list)
    unchanged: list[CaptureRef] = field(default_factory=list)
    problems: list[LayoutProblem] = field(default_factory=list)


def recorded_data_versions(instance: dg.DagsterInstance, asset_key: dg.AssetKey) -> dict[str, str]:
    """The data version of the latest materialisation of each partition of ``asset_key``."""
    latest: dict[str, str] = {}
    cursor = None
    while True:
        result = instance.fetch_materializations(
            dg.AssetRecordsFilter(asset_key=asset_key), limit=1000, cursor=cursor, ascending=False
        )
        for record in result.records:
            event = record.asset_materialization
            if event is None or event.partition is None or event.partition in latest:
                continue
            version = (event.tags or {}).get(DATA_VERSION_TAG)
            if version is not None:
                latest[event.partition] = version
        if not result.has_more:
            return latest
        cursor = result.cursor


def plan_capture_runs(
    instance: dg.DagsterInstance,
    root: str | Path,
    sections: Iterable[str] = STEREO_SECTIONS,
    section_assets: dict[str, tuple[dg.AssetKey, ...]] | None = None,
) -> CapturePlan:
    """Plan the per-capture runs for a capture root (see the module docstring).

    Args:
        instance: the Dagster instance holding the partitions and materialisations.
        root: the capture root.
        sections: layout sections to consider (stereo sections by default).
        section_assets: the image-derived assets to keep up to date per section (default
            :data:`SECTION_ASSETS`). A capture whose images changed runs all of them; one whose
            images did not change runs those never materialised for it (and what follows them).

    Returns:
        The plan; registering ``new_keys`` as partitions is the caller's job (the sensor does it
        through a ``SensorResult``, the CLI directly) so that a dry run changes nothing.
    """
    refs, problems = discover_captures(root)
    wanted = set(sections)
    refs = [r for r in refs if r.section in wanted]
    registered = set(instance.get_dynamic_partitions(CAPTURES.name))
    per_section = SECTION_ASSETS if section_assets is None else section_assets
    recorded = {key: recorded_data_versions(instance, key) for key in VERSION_SOURCES}
    wanted_keys = {k for s in wanted for k in per_section.get(s, IMAGE_ASSETS)} - set(VERSION_SOURCES)
    done = {key: set(recorded_data_versions(instance, key)) for key in wanted_keys}
    plan = CapturePlan(problems=problems)
    for ref in refs:
        versions = capture_versions(root, ref)
        if ref.key not in registered:
            plan.new_keys.append(ref.key)
        todo: list[dg.AssetKey] = []
        chain = per_section.get(ref.section, IMAGE_ASSETS)
        if recorded[IMAGE_ASSETS[0]].get(ref.key) != versions.images:
            todo.extend(chain)
        else:
            missing = [i for i, k in enumerate(chain) if k in done and ref.key not in done[k]]
            if missing:
                todo.extend(chain[missing[0] :])
        if recorded[POSE_ASSETS[0]].get(ref.key) != versions.pose:
            todo.extend(POSE_ASSETS)
        if todo:
            plan.runs.append(PlannedRun(ref, versions, tuple(todo)))
        else:
            plan.unchanged.append(ref)
    return plan


def _problem_cursor(context: dg.SensorEvaluationContext) -> set[str]:
    try:
        return set(json.loads(context.cursor)) if context.cursor else set()
    except (TypeError, ValueError):
        return set()


def build_capture_sensor(job) -> dg.SensorDefinition:
    """The sensor that watches the camera's capture root and registers each new capture.

    Each evaluation discovers the root, adds new captures as ``captures`` partitions (exactly
    once: a key already registered is never added again) and requests one run per batch of
    captures with the same work to do (:func:`batch_runs`, at most ``SMALLCROP_BATCH_SIZE``),
    keyed by content so that the same captures are never launched twice for the same files.
    Layout problems are logged once each (remembered in the cursor). The evaluation interval is
    ``SMALLCROP_SENSOR_INTERVAL_S`` seconds (default 60): each evaluation hashes the capture files.
    """

    @dg.sensor(
        name="capture_sensor",
        job=job,
        minimum_interval_seconds=int(os.environ.get("SMALLCROP_SENSOR_INTERVAL_S", "60")),
        default_status=dg.DefaultSensorStatus.RUNNING,
        description="Registers new captures under the capture root as partitions and runs them.",
    )
    def capture_sensor(context: dg.SensorEvaluationContext, camera: ReplayStereoCamera):
        root = Path(camera.root)
        if not root.is_dir():
            return dg.SkipReason(f"capture root {root} does not exist (set SMALLCROP_CAPTURES)")
        plan = plan_capture_runs(context.instance, root, section_assets=SECTION_ASSETS)
        reported = _problem_cursor(context)
        for problem in plan.problems:
            if str(problem) not in reported:
                context.log.warning(f"skipped (does not match the layout): {problem}")
                reported.add(str(problem))
        order = [*context.instance.get_dynamic_partitions(CAPTURES.name), *plan.new_keys]
        requests = [
            dg.RunRequest(
                run_key=batch.run_key,
                partition_key=batch.partition_key,
                asset_selection=list(batch.asset_keys),
                tags={"smallcrop/capture": batch.describe(), **batch.tags},
            )
            for batch in batch_runs(plan.runs, order)
        ]
        if plan.new_keys:
            context.log.info(f"registering {len(plan.new_keys)} new capture(s)")
        return dg.SensorResult(
            run_requests=requests,
            dynamic_partitions_requests=[CAPTURES.build_add_request(plan.new_keys)] if plan.new_keys else [],
            cursor=json.dumps(sorted(reported)),
            skip_reason=None if requests or plan.new_keys else "no new or changed captures",
        )

    return capture_sensor


def step_failure_reason(events: Iterable[dg.DagsterEvent]) -> str:
    """The one-line reason of the first failed step among ``events``: its innermost error message."""
    for event in events:
        if event.is_step_failure and event.step_failure_data is not None:
            error = event.step_failure_data.error
            while error is not None and error.cause is not None:
                error = error.cause
            if error is not None:
                message = error.message.strip()
                prefix = f"{error.cls_name}: "
                if error.cls_name and message.startswith(prefix):
                    message = message[len(prefix) :]
                elif error.cls_name and f".{prefix}" in message.splitlines()[0]:
                    message = message.split(f".{prefix}", 1)[1]
                return f"{event.step_key}: {message.splitlines()[-1] if message else error.cls_name}"
    return "run failed (see the Dagster UI for the log)"


def failed_capture_row(ref: CaptureRef, fingerprint: str, reason: str):
    """The ``captures`` table row of a capture whose run failed (``status = 'failed'``, the reason)."""
    import pandas as pd

    return pd.DataFrame(
        [
            {
                "capture_key": ref.key,
                "section": ref.section,
                "relpath": ref.relpath,
                "day": ref.day,
                "group_name": ref.group,
                "fingerprint": fingerprint,
                "registered_at": pd.Timestamp.now(tz="UTC").tz_localize(None),
                "status": "failed",
                "error": reason,
            }
        ]
    )


def build_capture_failure_sensor(job) -> dg.SensorDefinition:
    """Records a failed one-capture run of ``job`` in the ``captures`` table, as the CLI does.

    Runs launched by the daemon (the capture sensor's) get the same ``status = 'failed'`` row
    and reason as ``smallcrop run``. A failed batch is not recorded: its captures that did not
    fail were materialised, the capture sensor plans the rest again, and a capture that fails
    on its own then gets its row.
    """

    @dg.run_failure_sensor(
        name="capture_failure_sensor",
        monitored_jobs=[job],
        default_status=dg.DefaultSensorStatus.RUNNING,
        description="Records the reason of a failed capture run in the captures table.",
    )
    def capture_failure_sensor(
        context: dg.RunFailureSensorContext, camera: ReplayStereoCamera, tables: TableStoreResource
    ):
        key = context.dagster_run.tags.get("dagster/partition")
        if key is None:
            return
        try:
            ref = camera.locate(key)
        except Exception as err:  # the capture's folder is gone: nothing to record it against
            context.log.warning(f"failed run {context.dagster_run.run_id}: capture {key}: {err}")
            return
        reason = step_failure_reason(e for e in context.get_step_failure_events())
        row = failed_capture_row(ref, capture_versions(camera.root, ref).images, reason)
        tables.replace_partition("captures", row, key={"capture_key": key})
        context.log.info(f"{ref.relpath}: recorded as failed ({reason})")

    return capture_failure_sensor
