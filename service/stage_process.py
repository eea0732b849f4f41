"""One stage (or one job's MLflow closing) in a process of its own: the embedded mode's worker.

    python -m service.stage_process stage JOB_ID STAGE_NAME ROUND
    python -m service.stage_process close JOB_ID

The embedded executor (:mod:`service.executor`) starts this with ``subprocess`` (fork +
exec: a fresh interpreter, so no SQLite connection, lock or thread of the API crosses
into it) and the settings in the environment.  The stage runs in this process's main
thread, so a cancelled job interrupts it (KeyboardInterrupt from the heartbeat) and
SIGTERM ends it with its MLflow run KILLED.  It does not die with the API: if the API is
killed, the stage finishes and records its outputs, and the next API carries on.

Exit status: 0 done (ran, cached, skipped, cancelled); 2 the stage failed (the job is
failed with the reason); 75 the stage's lease is held by another live process (try later).
"""

from __future__ import annotations

import logging
import os
import socket
import sys
import uuid

EXIT_FAILED = 2
EXIT_WAIT = 75  # EX_TEMPFAIL


def owner_id() -> str:
    """The lease owner string: ``host:pid:nonce`` (the executor checks the pid on its host)."""
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:12]}"


def main(argv: list[str]) -> int:
    from service.execution import StageFailed, execute_stage, load_runner
    from service.mlflow_runs import close_job_runs, close_quietly, stage_tracking
    from service.settings import load_settings
    from service.store import JobStore

    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format=f"%(asctime)s %(levelname)s [stage-process {os.getpid()}] %(name)s: %(message)s")
    settings = load_settings()
    store = JobStore(settings.db_url)
    try:
        if argv[:1] == ["close"] and len(argv) == 2:
            if settings.tracking_enabled:
                close_job_runs(settings, store, argv[1])
            else:
                store.mark_closed(argv[1])
            return 0
        if argv[:1] != ["stage"] or len(argv) != 4:
            print(__doc__, file=sys.stderr)
            return 64
        job_id, name, round_ = argv[1], argv[2], int(argv[3])
        import torch

        torch.set_num_threads(settings.stage_threads)

        def tracking():
            return stage_tracking(settings, store, job_id) if settings.tracking_enabled else None

        try:
            result = execute_stage(store, settings, job_id, name, round_, owner_id(), runner=load_runner(settings),
                                   tracking=tracking, on_cancel=lambda: close_quietly(settings, store, job_id),
                                   interrupt=True)
        except StageFailed as exc:
            logging.getLogger("service.stage_process").error("%s", exc)
            return EXIT_FAILED
        return EXIT_WAIT if result.get("wait") else 0
    finally:
        store.dispose()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
