"""Child processes at the edges: stopping them cleanly, then firmly."""

from __future__ import annotations

import logging
import subprocess
from collections.abc import Sequence

logger = logging.getLogger(__name__)


def stop_processes(processes: Sequence[subprocess.Popen], timeout: float) -> list[int]:
    """SIGTERM every process still running, wait for each, SIGKILL any that outlives ``timeout``.

    SIGTERM first so that a worker can withdraw its liveliness token and close its
    session; SIGKILL only for one that hangs.

    Returns
    -------
    list[int]
        The exit codes, in the order of ``processes``.
    """
    for process in processes:
        if process.poll() is None:
            process.terminate()
    for process in processes:
        try:
            process.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            logger.warning("process %d did not stop in %.0f s: killing it", process.pid, timeout)
            process.kill()
            process.wait()
    return [process.returncode for process in processes]
