"""The local worker processes of a run over the bus, and the evaluator that watches them.

:class:`WorkerPool` keeps ``count`` processes of ``crystalbox worker --connect <endpoint>
--procs 1`` running (a :class:`crystalbox.io.processes.Supervisor`: a worker that dies is
restarted with a backoff, one log each under the run's ``logs/``, a restart appending to
it) and stops them on exit; :class:`PoolEvaluator` is the run's bus evaluator, which
refuses to wait on local workers once the supervisor gave them all up. A worker's death
costs the run nothing but time: the dispatcher sends its tasks elsewhere, the results are
a function of the law and the problem only, so the front is the same.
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
from crystalbox.io.limits import WorkerLimits
from crystalbox.io.processes import RestartPolicy, Supervisor
from crystalbox.problem import Problem

logger = logging.getLogger(__name__)

# Workers load the compiled kernel from numba's cache in about a second (`crystalbox run` compiles it
# first: 20-30 s cold on a shared 2-core machine, too long for every child to do at once).
WORKER_START_TIMEOUT = 60.0
WORKER_STOP_TIMEOUT = 10.0


class RunError(CrystalboxError):
    """A run cannot proceed: no worker came up, or the local workers died and were given up."""


class WorkerPool:
    """``count`` local ``crystalbox worker --procs 1`` processes, one log each, kept running; stopped on exit.

    ``processes`` are the current child of each slot (slot i logs to ``log_dir/worker-<i>.log``).
    ``limits`` are handed to the workers as options (None: their defaults); a run passes
    ``WorkerLimits().admitting(problem)``, so that its own problem is never refused.
    """

    def __init__(self, count: int, endpoint: str, log_dir: Path, *, policy: RestartPolicy = RestartPolicy(),
                 limits: WorkerLimits | None = None) -> None:
        self.count = count
        self.endpoint = endpoint
        self.log_dir = log_dir
        arguments = ["worker", "--connect", endpoint, "--procs", "1", *([] if limits is None else limits.arguments())]
        self.supervisor = Supervisor(arguments, count, name="local worker", log_dir=log_dir, policy=policy)

    def __enter__(self) -> WorkerPool:
        self.supervisor.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.supervisor.stop(WORKER_STOP_TIMEOUT)

    @property
    def processes(self) -> list[subprocess.Popen]:
        return self.supervisor.processes

    def given_up(self) -> bool:
        """Whether the supervisor gave up every local worker (none runs, none will be restarted)."""
        return self.supervisor.exhausted

    def give_up_reason(self) -> str | None:
        """Why a run must stop waiting for workers (every local one given up), or None to go on waiting."""
        return str(self._given_up_error()) if self.given_up() else None

    def _given_up_error(self) -> RunError:
        return RunError(f"the local workers died and were given up ({'; '.join(self.supervisor.failures())})")

    def wait_until_up(self, dispatcher: Dispatcher) -> None:
        """Wait until every worker is live, or go on with those that are once ``WORKER_START_TIMEOUT`` passes.

        Raises
        ------
        RunError
            If the supervisor gives every worker up, or none is live by the deadline.
        """
        deadline = time.monotonic() + WORKER_START_TIMEOUT
        # One-second waits on the liveliness event, so that given-up workers are noticed too.
        while not dispatcher.wait_for(lambda live: len(live) >= self.count, 1.0):
            if self.given_up():
                raise self._given_up_error()
            if time.monotonic() >= deadline:
                if dispatcher.workers():
                    break
                raise RunError(f"no worker came up within {WORKER_START_TIMEOUT} s (logs in {self.log_dir})")
        logger.info("%d of %d workers up", len(dispatcher.workers()), self.count)


class PoolEvaluator:
    """The bus evaluator, refusing to wait on local workers that the supervisor gave up."""

    def __init__(self, dispatched: DispatchedEvaluator, dispatcher: Dispatcher, pool: WorkerPool) -> None:
        self._dispatched = dispatched
        self._dispatcher = dispatcher
        self._pool = pool

    def evaluate(self, problem: Problem, laws: Sequence[ControlLaw], *,
                 timeout: float | None = None) -> list[Evaluation]:
        if self._pool.given_up() and not self._dispatcher.workers():
            raise self._pool._given_up_error()
        return self._dispatched.evaluate(problem, laws, timeout=timeout)
