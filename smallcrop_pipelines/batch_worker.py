"""Worker processes of a command-line run: batches of captures side by side (``--workers``).

:func:`run_in_workers` starts ``python -m smallcrop_pipelines.batch_worker`` processes (not
``multiprocessing``: a spawned child would import the caller's main script again, which breaks
scripts without an ``if __name__ == "__main__"`` guard). Each gets its share of the batches on
stdin (a pickle, from the parent process that started it), builds the capture job and opens the
instance once, runs its batches one after the other — each a Dagster run, exactly as the parent
would run it — and writes one JSON line per finished batch on stdout. The parent reports them
as they come. Batches a worker did not report (it crashed or was killed) are returned to the
caller, which runs them itself.
"""

from __future__ import annotations

import json
import os
import pickle
import selectors
import subprocess
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import dagster as dg

from smallcrop_pipelines.assets.captures import PlannedBatch


def run_in_workers(
    captures: Path,
    out: Path,
    env: str,
    batches: Sequence[PlannedBatch],
    extra_assets: tuple[dg.AssetKey, ...],
    workers: int,
    on_done: Callable[[int, object], None],
) -> list[int]:
    """Run ``batches`` on ``workers`` processes; ``on_done(index, BatchOutcome)`` per finished batch.

    Returns:
        The indices of the batches no worker reported (to be run by the caller).
    """
    from smallcrop_pipelines.runner import BatchOutcome

    shares = [list(range(i, len(batches), workers)) for i in range(workers)]
    selector = selectors.DefaultSelector()
    procs: list[subprocess.Popen] = []
    reported: set[int] = set()
    try:
        for share in shares:
            if not share:
                continue
            proc = subprocess.Popen(
                [sys.executable, "-m", __name__],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                env={**os.environ, "PYTHONUNBUFFERED": "1"},
            )
            job = (str(captures), str(out), env, [(i, batches[i]) for i in share], extra_assets)
            assert proc.stdin is not None and proc.stdout is not None
            try:
                proc.stdin.write(pickle.dumps(job))
                proc.stdin.close()
            except BrokenPipeError:  # it died at once: its batches stay unreported
                pass
            selector.register(proc.stdout, selectors.EVENT_READ, proc)
            procs.append(proc)
        open_streams = len(procs)
        while open_streams:
            for key, _ in selector.select():
                line = key.fileobj.readline()  # type: ignore[union-attr]
                if not line:
                    selector.unregister(key.fileobj)
                    open_streams -= 1
                    continue
                message = json.loads(line)
                reported.add(message["index"])
                on_done(
                    message["index"], BatchOutcome(message["run_id"], message["success"], message["reason"])
                )
    except BaseException:
        for proc in procs:  # interrupted (Ctrl-C) or a bad message: stop the workers too
            proc.kill()
        raise
    finally:
        for proc in procs:
            proc.wait()
        selector.close()
    return [i for i in range(len(batches)) if i not in reported]


def main() -> int:
    from smallcrop_pipelines.definitions import build_definitions, capture_job
    from smallcrop_pipelines.runner import execute_batch, open_instance

    captures, out, env, batches, extra_assets = pickle.load(sys.stdin.buffer)
    job = build_definitions(Path(captures), Path(out), env).resolve_job_def(capture_job.name)
    instance = open_instance(out)
    for index, batch in batches:
        outcome = execute_batch(job, instance, batch, extra_assets)
        message = {
            "index": index,
            "run_id": outcome.run_id,
            "success": outcome.success,
            "reason": outcome.reason,
        }
        sys.stdout.write(json.dumps(message) + "\n")
        sys.stdout.flush()
    instance.dispose()
    return 0


if __name__ == "__main__":
    sys.exit(main())
