"""Child processes at the edges: starting crystalbox sub-commands, stopping them cleanly, then firmly.

Every place that starts a process (the coordinator's local worker pool, ``crystalbox
worker --procs N``, the analysis service beside ``crystalbox run --analyze``) goes
through :func:`start_crystalbox`, so that a child runs the *installed* command with the
same interpreter and no ``PYTHONPATH`` set up by hand: what runs in the child is what
``pip install`` put in place, whatever the parent's working directory.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

logger = logging.getLogger(__name__)


def crystalbox_command() -> list[str]:
    """The command that runs ``crystalbox``: the console script beside ``sys.executable`` if present.

    Otherwise ``[sys.executable, "-m", "crystalbox.cli"]``, the same program run by the
    same interpreter (an install without scripts, e.g. ``pip install --no-deps -t``).
    """
    script = Path(sys.executable).with_name("crystalbox")
    if script.is_file() and os.access(script, os.X_OK):
        return [str(script)]
    return [sys.executable, "-m", "crystalbox.cli"]


def start_crystalbox(arguments: Sequence[str], *, log: str | Path | None = None,
                     environment: Mapping[str, str] | None = None) -> subprocess.Popen:
    """Start ``crystalbox <arguments>`` as a child process.

    Parameters
    ----------
    arguments
        The sub-command and its options, e.g. ``["worker", "--connect", endpoint, "--procs", "1"]``.
    log
        A file for the child's stdout and stderr (created with its directory, truncated).
        A file, not a pipe: nobody drains a pipe, and a full one blocks the child. None:
        the child writes to this process's stdout and stderr.
    environment
        Variables set for the child on top of this process's environment.

    Returns
    -------
    subprocess.Popen
        The child; stdin is ``/dev/null``. Stop it with :func:`stop_processes`.

    Raises
    ------
    OSError
        If the log file cannot be created or the command cannot be started.
    """
    command = [*crystalbox_command(), *arguments]
    env = None if environment is None else {**os.environ, **environment}
    if log is None:
        return subprocess.Popen(command, stdin=subprocess.DEVNULL, env=env)
    path = Path(log)
    path.parent.mkdir(parents=True, exist_ok=True)
    # The child holds its own copy of the descriptor: ours is closed as soon as it has started.
    with open(path, "wb") as output:
        return subprocess.Popen(command, stdin=subprocess.DEVNULL, stdout=output, stderr=subprocess.STDOUT, env=env)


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
