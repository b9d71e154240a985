"""Batches of captures in one run: planning (batch_runs) and the per-capture reporting of a batch."""

import datetime as dt

import dagster as dg
import pytest

from smallcrop_pipelines.assets.batch import (
    CAPTURE_BACKFILL,
    DATA_VERSION_TAG,
    RANGE_END_TAG,
    RANGE_START_TAG,
    CaptureOutput,
    materialize_captures,
)
from smallcrop_pipelines.assets.captures import PlannedRun, batch_runs
from smallcrop_pipelines.capture.layout import CaptureRef, CaptureVersions
from smallcrop_pipelines.runner import failure_reason

A = (dg.AssetKey("a"), dg.AssetKey("b"))
B = (dg.AssetKey("a"),)


def planned(key: str, assets=A) -> PlannedRun:
    ref = CaptureRef(key, "fruitlets", f"fruitlets/2024-05-01/{key}", dt.date(2024, 5, 1), "", key)
    return PlannedRun(ref, CaptureVersions(images=f"i-{key}", pose=f"p-{key}"), assets)


def test_batches_are_consecutive_partitions_with_the_same_assets():
    order = ["k0", "k1", "k2", "k3", "k4", "k5", "k6"]
    runs = [planned("k0"), planned("k1"), planned("k2", B), planned("k3"), planned("k5"), planned("k6")]
    batches = batch_runs(runs, order, max_size=16)
    # k2 needs other assets and k4 has nothing to do: a range may not cover them
    assert [b.keys for b in batches] == [["k0", "k1"], ["k3"], ["k5", "k6"], ["k2"]]
    assert (
        batches[0].tags == {RANGE_START_TAG: "k0", RANGE_END_TAG: "k1"} and batches[0].partition_key is None
    )
    assert batches[1].tags == {} and batches[1].partition_key == "k3"
    assert batches[1].run_key == runs[3].run_key  # one capture: the capture's own run key
    assert [b.keys for b in batch_runs(runs, order, max_size=1)] == [
        ["k0"],
        ["k1"],
        ["k3"],
        ["k5"],
        ["k6"],
        ["k2"],
    ]


def test_batch_run_keys_follow_content_and_assets():
    order = ["k0", "k1"]
    both = batch_runs([planned("k0"), planned("k1")], order)[0]
    assert both.run_key == batch_runs([planned("k0"), planned("k1")], order)[0].run_key
    assert both.run_key != batch_runs([planned("k0", B), planned("k1", B)], order)[0].run_key
    with pytest.raises(ValueError, match="not a registered partition"):
        batch_runs([planned("zz")], order)
    with pytest.raises(ValueError, match=">= 1"):
        batch_runs([planned("k0")], order, max_size=0)


P = dg.DynamicPartitionsDefinition(name="captures")


@dg.asset(partitions_def=P, backfill_policy=CAPTURE_BACKFILL)
def numbers(context: dg.AssetExecutionContext):
    def one(key: str) -> CaptureOutput:
        if key == "bad":
            raise ValueError(f"{key}/left.png: unreadable")
        return CaptureOutput(metadata={"capture": key}, data_version=f"v-{key}")

    yield from materialize_captures(context, one)


@dg.asset(partitions_def=P, backfill_policy=CAPTURE_BACKFILL, deps=[numbers])
def after(context: dg.AssetExecutionContext):
    yield from materialize_captures(context, lambda key: CaptureOutput(metadata={"capture": key}))


def latest(instance, asset: str) -> dict[str, dg.AssetMaterialization]:
    records = instance.fetch_materializations(dg.AssetKey(asset), limit=100, ascending=False).records
    out: dict[str, dg.AssetMaterialization] = {}
    for record in records:
        out.setdefault(record.asset_materialization.partition, record.asset_materialization)
    return out


def run(instance, keys: list[str]) -> dg.ExecuteInProcessResult:
    job = dg.define_asset_job("j", selection=[numbers, after])
    defs = dg.Definitions(assets=[numbers, after], jobs=[job])
    tags = {RANGE_START_TAG: keys[0], RANGE_END_TAG: keys[-1]} if len(keys) > 1 else {}
    return defs.resolve_job_def("j").execute_in_process(
        instance=instance, partition_key=None if len(keys) > 1 else keys[0], tags=tags, raise_on_error=False
    )


def test_a_batch_reports_each_capture_with_its_own_metadata_and_version():
    instance = dg.DagsterInstance.ephemeral()
    instance.add_dynamic_partitions("captures", ["c1", "c2", "c3"])
    assert run(instance, ["c1", "c2", "c3"]).success
    got = latest(instance, "numbers")
    assert set(got) == {"c1", "c2", "c3"}
    for key, event in got.items():
        assert event.metadata["capture"].value == key
        assert event.tags[DATA_VERSION_TAG] == f"v-{key}"
    assert set(latest(instance, "after")) == {"c1", "c2", "c3"}


def test_a_failing_capture_fails_the_batch_but_the_others_are_materialised():
    instance = dg.DagsterInstance.ephemeral()
    instance.add_dynamic_partitions("captures", ["c1", "bad", "c3"])
    result = run(instance, ["c1", "bad", "c3"])
    assert not result.success
    reason = failure_reason(result)
    assert reason.startswith("numbers: ") and "1 of 3 capture(s) failed" in reason
    assert "bad: ValueError: bad/left.png: unreadable" in reason
    assert set(latest(instance, "numbers")) == {"c1", "c3"}  # what follows was skipped
    assert latest(instance, "after") == {}
    # alone, the capture's own error is the step's
    alone = failure_reason(run(instance, ["bad"]))
    assert alone == "numbers: bad/left.png: unreadable"
