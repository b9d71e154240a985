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

import json
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import dagster as dg

from smallcrop_pipelines.capture.layout import (
    CaptureRef,
    CaptureVersions,
    LayoutProblem,
    capture_versions,
    discover_captures,
)
from smallcrop_pipelines.resources.cameras import ReplayStereoCamera

CAPTURES = dg.DynamicPartitionsDefinition(name="captures")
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
DATA_VERSION_TAG = "dagster/data_version"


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
    once: a key already registered is never added again) and requests one run per capture with
    work to do, keyed by content so that a capture is never launched twice for the same files.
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
        requests = [
            dg.RunRequest(
                run_key=run.run_key,
                partition_key=run.ref.key,
                asset_selection=list(run.asset_keys),
                tags={"smallcrop/capture": run.ref.relpath},
            )
            for run in plan.runs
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
