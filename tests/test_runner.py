"""Command-line runs recover from a run killed inside a pooled step."""

import os
import socket
import subprocess
import threading

import dagster as dg
import numpy as np
import pytest
from dagster._core.storage.dagster_run import DagsterRun, DagsterRunStatus

from smallcrop_pipelines.runner import HOST_TAG, PID_TAG, open_instance, release_stale_claims, run_captures


def dead_pid() -> int:
    proc = subprocess.Popen(["true"])
    proc.wait()
    return proc.pid


def test_slot_of_a_killed_cli_run_is_freed_and_the_run_marked_failed(capture_root, tmp_path):
    out = tmp_path / "out"
    instance = open_instance(out)
    storage = instance.event_log_storage
    storage.initialize_concurrency_limit_to_default("duckdb_writer")
    killed = DagsterRun(
        job_name="stereo",
        run_id="killed-run",
        status=DagsterRunStatus.STARTED,
        tags={PID_TAG: str(dead_pid()), HOST_TAG: socket.gethostname()},
    )
    instance.add_run(killed)
    storage.claim_concurrency_slot("duckdb_writer", "killed-run", "stereo_frames")
    storage.claim_concurrency_slot("duckdb_writer", "unknown-run", "stereo_frames")  # pending behind it

    result: dict = {}
    worker = threading.Thread(
        target=lambda: result.setdefault("s", run_captures(capture_root, out, progress=lambda m: None))
    )
    worker.start()
    worker.join(timeout=300)  # generous: a loaded CI machine is slow; a stale slot waits forever
    assert not worker.is_alive(), "the run waited on a stale pool slot"
    assert len(result["s"].succeeded) == 3
    assert instance.get_run_by_id("killed-run").status == DagsterRunStatus.FAILURE
    assert storage.get_concurrency_info("duckdb_writer").claimed_slots == []


def test_live_runs_keep_their_slots(tmp_path):
    instance = open_instance(tmp_path / "out")
    storage = instance.event_log_storage
    storage.initialize_concurrency_limit_to_default("duckdb_writer")
    live = DagsterRun(
        job_name="stereo",
        run_id="live-run",
        status=DagsterRunStatus.STARTED,
        tags={PID_TAG: str(subprocess.os.getpid()), HOST_TAG: socket.gethostname()},
    )
    instance.add_run(live)
    storage.claim_concurrency_slot("duckdb_writer", "live-run", "stereo_frames")
    assert release_stale_claims(instance, progress=lambda m: None) == 0
    assert [s.run_id for s in storage.get_concurrency_info("duckdb_writer").claimed_slots] == ["live-run"]
    assert instance.get_run_by_id("live-run").status == DagsterRunStatus.STARTED
    assert isinstance(instance, dg.DagsterInstance)


def test_workers_run_batches_in_processes_of_their_own_with_the_same_results(capture_root, tmp_path):
    from smallcrop_pipelines.capture.layout import discover_captures
    from smallcrop_pipelines.storage.arrays import ArrayStore

    one = run_captures(capture_root, tmp_path / "one", workers=1, progress=lambda m: None)
    messages: list[str] = []
    two = run_captures(capture_root, tmp_path / "two", workers=2, batch_size=1, progress=messages.append)
    assert two.failed == [] and one.failed == [], (two.failed, one.failed, messages)
    assert two.succeeded == one.succeeded and len(two.succeeded) == 3
    assert "3 batches on 2 worker processes" in messages
    pids = {run.tags[PID_TAG] for run in open_instance(tmp_path / "two").get_runs()}
    assert len(pids) == 2 and str(os.getpid()) not in pids
    for ref in discover_captures(capture_root)[0]:
        disparity = [
            ArrayStore(tmp_path / name / "smallcrop.zarr").read_array("disparities", ref.key, "disparity_px")
            for name in ("one", "two")
        ]
        np.testing.assert_array_equal(*disparity)


def test_batches_a_worker_did_not_report_run_in_the_main_process(capture_root, tmp_path, monkeypatch):
    import smallcrop_pipelines.batch_worker as batch_worker

    monkeypatch.setattr(batch_worker.sys, "executable", "/bin/true")  # "workers" that exit at once
    messages: list[str] = []
    summary = run_captures(capture_root, tmp_path / "out", workers=2, progress=messages.append)
    assert len(summary.succeeded) == 3 and summary.failed == []
    assert sum("a worker process stopped early" in m for m in messages) == 2
    pids = {run.tags[PID_TAG] for run in open_instance(tmp_path / "out").get_runs()}
    assert pids == {str(os.getpid())}


def test_worker_count_follows_the_request_or_the_run_size(monkeypatch):
    from smallcrop_pipelines.runner import MIN_CAPTURES_PER_WORKER, choose_workers

    monkeypatch.delenv("SMALLCROP_WORKERS", raising=False)
    monkeypatch.setattr(os, "cpu_count", lambda: 8)
    assert choose_workers(None, MIN_CAPTURES_PER_WORKER * 2 - 1) == 1  # too few to pay two starts
    assert choose_workers(None, MIN_CAPTURES_PER_WORKER * 2) == 2
    assert choose_workers(None, 10_000) == 2  # at most 2 unless asked
    assert choose_workers(4, 10_000) == 4 and choose_workers(4, 3) == 3 and choose_workers(3, 0) == 1
    monkeypatch.setattr(os, "cpu_count", lambda: 1)
    assert choose_workers(None, 10_000) == 1
    monkeypatch.setenv("SMALLCROP_WORKERS", "3")
    assert choose_workers(None, 10) == 3
    with pytest.raises(ValueError, match="workers"):
        choose_workers(0, 10)


@pytest.mark.parametrize(
    ("n", "batch_size", "workers", "size", "batches"),
    [
        (160, 32, 2, 27, 6),  # not 5 of 32: one worker would run the fifth alone
        (64, 32, 2, 32, 2),
        (64, 16, 2, 16, 4),
        (10, 32, 2, 5, 2),
        (7, 32, 1, 7, 1),
        (100, 32, 3, 17, 6),
        (1, 1, 2, 1, 1),
        (0, 32, 2, 32, 0),
    ],
)
def test_batches_are_balanced_over_the_workers(n, batch_size, workers, size, batches):
    from smallcrop_pipelines.runner import balanced_batch_size

    got = balanced_batch_size(n, batch_size, workers)
    assert got == size and got <= max(batch_size, 1)
    n_batches = -(-n // got)
    assert n_batches == batches
    assert n_batches % workers == 0 or n_batches < workers or workers == 1
