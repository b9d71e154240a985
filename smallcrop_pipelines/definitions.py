"""The Dagster code location: the one place where assets, resources, jobs, sensors and schedules are wired.

``dagster dev`` (from the repository root, via ``workspace.yaml``) loads ``defs`` below. Paths
come from the environment so that the UI, the daemon and the CLI see the same data:

* ``SMALLCROP_CAPTURES`` — the capture root (CONTRACTS.md §3), default ``./captures``;
* ``SMALLCROP_OUT`` — the output root (CONTRACTS.md §6), default ``./out``;
* ``SMALLCROP_ENV`` — the resource preset in the top-level ``resources/`` folder, default ``local``.

The CLI calls :func:`build_definitions` with explicit paths instead.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import dagster as dg
import yaml

from smallcrop_pipelines.assets.association import ASSOCIATION_ASSETS
from smallcrop_pipelines.assets.captures import build_capture_failure_sensor, build_capture_sensor
from smallcrop_pipelines.assets.fruitlets import FRUITLET_ASSETS, FRUITLET_CAPTURE_ASSETS, fruitlet_tracks
from smallcrop_pipelines.assets.growth import GROWTH_ASSETS, fruitlet_growth, growth_summary
from smallcrop_pipelines.assets.report import REPORT_ASSETS, REPORT_JOB_ASSETS, build_report_schedule
from smallcrop_pipelines.assets.segmentation import SEGMENTATION_ASSETS
from smallcrop_pipelines.assets.stereo import (
    STEREO_ASSETS,
    disparities,
    frame_poses,
    rectified_frames,
    stereo_frames,
)
from smallcrop_pipelines.resources.association import ASSOCIATION_BACKENDS
from smallcrop_pipelines.resources.cameras import ReplayStereoCamera
from smallcrop_pipelines.resources.disparity import DISPARITY_BACKENDS
from smallcrop_pipelines.resources.growth import GROWTH_BACKENDS
from smallcrop_pipelines.resources.segmentation import SEGMENTATION_BACKENDS
from smallcrop_pipelines.resources.stores import stores_for_out

PRESETS_DIR = Path(os.environ.get("SMALLCROP_RESOURCES", Path(__file__).resolve().parents[1] / "resources"))
# Used when the package is installed without the repository's resources/ folder.
DEFAULT_PRESET: dict[str, Any] = {
    "camera": {"kind": "replay"},
    "disparity": {"kind": "sgbm", "config": {}},
    "segmentation": {"kind": "classical", "config": {}},
    "association": {"kind": "gnn", "config": {}},
    "growth": {"kind": "greene", "config": {}},
}
CAMERA_KINDS = {"replay": ReplayStereoCamera}

stereo_job = dg.define_asset_job(
    name="stereo",
    selection=dg.AssetSelection.assets(rectified_frames, disparities, stereo_frames, frame_poses),
    description="Per capture: rectified pair, disparity, the stereo_frames row and the frame pose.",
)

capture_job = dg.define_asset_job(
    name="captures",
    selection=dg.AssetSelection.assets(
        rectified_frames, disparities, stereo_frames, frame_poses, *FRUITLET_CAPTURE_ASSETS
    ),
    description="Per capture, everything its layout section needs: the stereo stage, then (fruitlets/) tags, masks, sizes.",
)

season_job = dg.define_asset_job(
    name="season",
    selection=dg.AssetSelection.assets(fruitlet_tracks, fruitlet_growth, growth_summary),
    description="Across captures: fruitlet tracks, then the growth tables for every source.",
)

report_job = dg.define_asset_job(
    name="report",
    selection=dg.AssetSelection.assets(*REPORT_JOB_ASSETS),
    description="Recompute the growth tables from the stored measurements and write OUT/report.html.",
)

growth_job = dg.define_asset_job(
    name="growth",
    selection=dg.AssetSelection.assets(*GROWTH_ASSETS),
    description="Caliper import (optional) and the growth model for every source: fruitlet_growth, growth_summary.",
)


def load_preset(env: str) -> dict[str, Any]:
    """The resource preset ``resources/<env>.yaml`` (or the built-in default for ``local``).

    Raises:
        ValueError: no such preset, naming the folder searched.
    """
    path = PRESETS_DIR / f"{env}.yaml"
    if path.is_file():
        data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
        if not isinstance(data, dict):
            raise ValueError(f"{path}: must be a YAML mapping")
        return data
    if env == "local":
        return DEFAULT_PRESET
    available = sorted(p.stem for p in PRESETS_DIR.glob("*.yaml")) if PRESETS_DIR.is_dir() else []
    raise ValueError(f"SMALLCROP_ENV={env!r}: no preset {path} (available: {', '.join(available) or 'none'})")


def _choose(
    preset: dict[str, Any], name: str, kinds: dict[str, type], **extra: Any
) -> dg.ConfigurableResource:
    entry = preset.get(name) or DEFAULT_PRESET.get(name) or {}
    kind = entry.get("kind")
    if kind not in kinds:
        raise ValueError(f"resource preset: {name}.kind must be one of {sorted(kinds)} (got {kind!r})")
    try:
        return kinds[kind](**{**(entry.get("config") or {}), **extra})
    except (TypeError, ValueError) as err:  # pydantic's ValidationError is a ValueError
        raise ValueError(f"resource preset: {name}.config ({kind}) is not valid: {err}") from err


def growth_resource(env: str = "local", preset: dict[str, Any] | None = None) -> dg.ConfigurableResource:
    """The growth model's settings of the named preset (``growth``; every job that computes the
    growth tables takes them from here, so they all agree)."""
    return _choose(load_preset(env) if preset is None else preset, "growth", GROWTH_BACKENDS)


def build_resources(captures: str | Path, out: str | Path, env: str = "local") -> dict[str, Any]:
    """Resources for a capture root and output root, per the named preset."""
    preset = load_preset(env)
    return {
        "camera": _choose(preset, "camera", CAMERA_KINDS, root=str(captures)),
        "disparity": _choose(preset, "disparity", DISPARITY_BACKENDS),
        "segmentation": _choose(preset, "segmentation", SEGMENTATION_BACKENDS),
        "association": _choose(preset, "association", ASSOCIATION_BACKENDS),
        "growth": growth_resource(env, preset),
        **stores_for_out(out),
    }


def build_definitions(
    captures: str | Path | None = None, out: str | Path | None = None, env: str | None = None
) -> dg.Definitions:
    """The whole code location for the given capture and output roots (env vars by default)."""
    captures = captures or os.environ.get("SMALLCROP_CAPTURES", "captures")
    out = out or os.environ.get("SMALLCROP_OUT", "out")
    env = env or os.environ.get("SMALLCROP_ENV", "local")
    return dg.Definitions(
        assets=[
            *STEREO_ASSETS,
            *FRUITLET_ASSETS,
            *GROWTH_ASSETS,
            *REPORT_ASSETS,
            *SEGMENTATION_ASSETS,
            *ASSOCIATION_ASSETS,
        ],
        jobs=[stereo_job, capture_job, season_job, growth_job, report_job],
        schedules=[build_report_schedule(report_job)],
        sensors=[build_capture_sensor(capture_job), build_capture_failure_sensor(capture_job)],
        resources=build_resources(captures, out, env),
    )


defs = build_definitions()
