"""`dagster dev` (webserver + daemon) runs the capture sensor and processes new captures.

Slow (starts real Dagster processes), but it is the only test that shows the sensor working
under the daemon exactly as a user runs it.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from smallcrop_pipelines.runner import instance_home
from smallcrop_pipelines.storage.tables import TableStore

REPO = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_dagster_dev_daemon_processes_new_captures(capture_root, tmp_path):
    out = tmp_path / "out"
    home = instance_home(out)
    env = {
        **os.environ,
        "DAGSTER_HOME": str(home),
        "SMALLCROP_CAPTURES": str(capture_root),
        "SMALLCROP_OUT": str(out),
        "SMALLCROP_SENSOR_INTERVAL_S": "5",
    }
    log = (tmp_path / "dagster-dev.log").open("w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "dagster", "dev", "-w", str(REPO / "workspace.yaml"), "-p", str(free_port())],
        cwd=REPO,
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    tables = TableStore(out / "smallcrop.duckdb")
    try:
        deadline = time.monotonic() + 240
        n = 0
        while time.monotonic() < deadline and proc.poll() is None:
            time.sleep(3)
            try:
                n = len(tables.read("stereo_frames"))
            except Exception:  # noqa: BLE001 - the file may be mid-write by the run; poll again
                continue
            if n == 3:
                break
        assert n == 3, (tmp_path / "dagster-dev.log").read_text()[-4000:]
    finally:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
        log.close()
