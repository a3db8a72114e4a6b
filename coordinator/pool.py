"""The local worker processes of a run over the bus, and the evaluator that watches them.

:class:`WorkerPool` starts ``count`` processes of ``crystalbox worker --connect <endpoint>
--procs 1`` (:func:`crystalbox.io.processes.start_crystalbox`), one log each under the
run's ``logs/``, and stops them on exit; :class:`PoolEvaluator` is the run's bus evaluator,
which refuses to wait on local workers that are all gone.
"""

from __future__ import annotations

import logging
import subprocess
import time
from collections.abc import Sequence
from pathlib import Path

from crystalbox.errors import CrystalboxError
from crystalbox.evaluation import Evaluation
from crystalbox.expression import ControlLaw
from crystalbox.io.dispatch import DispatchedEvaluator, Dispatcher
from crystalbox.io.processes import start_crystalbox, stop_processes
from crystalbox.problem import Problem

logger = logging.getLogger(__name__)

# Workers load the compiled kernel from numba's cache in about a second (`crystalbox run` compiles it
# first: 20-30 s cold on a shared 2-core machine, too long for every child to do at once).
WORKER_START_TIMEOUT = 60.0
WORKER_STOP_TIMEOUT = 10.0


class RunError(CrystalboxError):
    """A run cannot proceed: no worker came up, or all local workers died."""


class WorkerPool:
    """``count`` local ``crystalbox worker --procs 1`` processes, one log each; stopped on exit."""

    def __init__(self, count: int, endpoint: str, log_dir: Path) -> None:
        self.count = count
        self.endpoint = endpoint
        self.log_dir = log_dir
        self.processes: list[subprocess.Popen] = []

    def __enter__(self) -> WorkerPool:
        try:
            for i in range(self.count):
                self.processes.append(start_crystalbox(["worker", "--connect", self.endpoint, "--procs", "1"],
                                                       log=self.log_dir / f"worker-{i}.log"))
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *_exc: object) -> None:
        stop_processes(self.processes, WORKER_STOP_TIMEOUT)

    def all_dead(self) -> bool:
        return bool(self.processes) and all(process.poll() is not None for process in self.processes)

    def wait_until_up(self, dispatcher: Dispatcher) -> None:
        """Wait until every worker is live, or go on with those that are once ``WORKER_START_TIMEOUT`` passes.

        Raises
        ------
        RunError
            If all of them exit, or none is live by the deadline.
        """
        deadline = time.monotonic() + WORKER_START_TIMEOUT
        # One-second waits on the liveliness event, so that dead processes are noticed too.
        while not dispatcher.wait_for(lambda live: len(live) >= self.count, 1.0):
            if self.all_dead():
                raise RunError(f"all local workers exited (logs in {self.log_dir})")
            if time.monotonic() >= deadline:
                if dispatcher.workers():
                    break
                raise RunError(f"no worker came up within {WORKER_START_TIMEOUT} s (logs in {self.log_dir})")
        logger.info("%d of %d workers up", len(dispatcher.workers()), self.count)


class PoolEvaluator:
    """The bus evaluator, refusing to wait on local workers that are all gone."""

    def __init__(self, dispatched: DispatchedEvaluator, dispatcher: Dispatcher, pool: WorkerPool) -> None:
        self._dispatched = dispatched
        self._dispatcher = dispatcher
        self._pool = pool

    def evaluate(self, problem: Problem, laws: Sequence[ControlLaw], *,
                 timeout: float | None = None) -> list[Evaluation]:
        if self._pool.all_dead() and not self._dispatcher.workers():
            raise RunError(f"all local workers exited (logs in {self._pool.log_dir})")
        return self._dispatched.evaluate(problem, laws, timeout=timeout)
