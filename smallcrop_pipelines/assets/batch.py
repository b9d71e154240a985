"""Per-capture assets over a batch of captures: one Dagster run materialises many partitions.

A Dagster run and each of its steps cost a fixed overhead (run and step events, resource set-up,
a store connection per write), which for a 1440×1080 capture was about as much as the work
itself. So every per-capture asset has a single-run backfill policy and computes all the
partitions of its run (``context.partition_keys``: one capture, or a contiguous range of the
``captures`` partitions) with :func:`materialize_captures`:

* each capture is computed on its own (``work(key)``); its table rows are written for the whole
  batch in one transaction at the end;
* a one-capture run reports exactly as before: one ``MaterializeResult`` with the capture's
  metadata and data version, and a failure is the capture's own exception;
* a batch yields the range's ``MaterializeResult`` (a summary) and then one
  ``AssetMaterialization`` per capture carrying that capture's metadata and data version, so the
  latest event of every partition describes that capture (the run planner reads the data
  versions from there);
* when captures of a batch fail, the others are still stored and materialised, then the step
  fails with :class:`CaptureBatchError` naming each failed capture and its reason; what follows
  in the run is skipped, and the caller re-plans (the CLI runs the failed captures alone, so each
  gets its own failure record).
"""

import hashlib
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import dagster as dg
import pandas as pd

from smallcrop_pipelines.resources.stores import TableStoreResource

DATA_VERSION_TAG = "dagster/data_version"
RANGE_START_TAG = "dagster/asset_partition_range_start"
RANGE_END_TAG = "dagster/asset_partition_range_end"
#: The backfill policy of every per-capture asset: a range of captures in one run.
CAPTURE_BACKFILL = dg.BackfillPolicy.single_run()
# Dagster marks the asset decorator's backfill_policy parameter beta; it is what batching needs
warnings.filterwarnings("ignore", message="Parameter `backfill_policy`", category=dg.BetaWarning)


@dataclass
class CaptureOutput:
    """What one capture's computation of an asset produced.

    Attributes:
        metadata: the capture's materialisation metadata.
        data_version: its content version (``None``: new data each time).
        rows: ``(table, rows, key)`` table partitions to replace (written with the batch's).
    """

    metadata: dict[str, Any]
    data_version: str | None = None
    rows: list[tuple[str, pd.DataFrame, dict[str, object]]] = field(default_factory=list)


class CaptureBatchError(RuntimeError):
    """Some captures of a batch failed (the others were stored and materialised)."""

    def __init__(self, asset: str, failures: list[tuple[str, BaseException]], total: int) -> None:
        self.failures = failures
        lines = "; ".join(f"{key}: {type(err).__name__}: {err}" for key, err in failures)
        super().__init__(f"{asset}: {len(failures)} of {total} capture(s) failed: {lines}")


def _fresh_version(run_id: str, key: str) -> str:
    return hashlib.sha256(f"{run_id}:{key}".encode()).hexdigest()[:24]


def materialize_captures(
    context: dg.AssetExecutionContext,
    work: Callable[[str], CaptureOutput],
    tables: TableStoreResource | None = None,
) -> Iterator[dg.MaterializeResult | dg.AssetMaterialization]:
    """Run ``work`` for every capture of the run and report the materialisations (module docstring).

    Args:
        context: the asset's context.
        work: computes one capture (by partition key) and returns its :class:`CaptureOutput`.
        tables: where the outputs' ``rows`` go (needed when ``work`` returns rows).

    Raises:
        CaptureBatchError: captures of a batch failed; a one-capture run re-raises its error.
    """
    keys = list(context.partition_keys)
    asset = context.asset_key.to_user_string()
    outputs: dict[str, CaptureOutput] = {}
    failures: list[tuple[str, BaseException]] = []
    for key in keys:
        try:
            outputs[key] = work(key)
        except Exception as err:
            if len(keys) == 1:
                raise
            context.log.error(f"{asset}: capture {key} failed: {type(err).__name__}: {err}")
            failures.append((key, err))
    writes = [part for out in outputs.values() for part in out.rows]
    if writes:
        if tables is None:
            raise ValueError(f"{asset}: table rows to write but no table store given")
        tables.replace_partitions(writes)
    if len(keys) == 1:
        out = outputs[keys[0]]
        version = dg.DataVersion(out.data_version) if out.data_version else None
        yield dg.MaterializeResult(metadata=out.metadata, data_version=version)
        return
    if not failures:
        yield dg.MaterializeResult(metadata={"captures": len(keys), "first": keys[0], "last": keys[-1]})
    for key, out in outputs.items():
        version = out.data_version or _fresh_version(context.run.run_id, key)
        yield dg.AssetMaterialization(
            asset_key=context.asset_key,
            partition=key,
            metadata=out.metadata,
            tags={DATA_VERSION_TAG: version},
        )
    if failures:
        raise CaptureBatchError(asset, failures, len(keys))
    context.log.info(f"{asset}: {len(keys)} capture(s) from {keys[0]} to {keys[-1]}")
