"""Shared fixtures: the paper's presets, a seeded random generator, and the bus: a short
problem, an in-process router, worker processes (tests/bus and tests/security use them)."""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import os
import subprocess
import threading
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from crystalbox import Evaluation, Problem, ProblemConfig, load_config
from crystalbox.io.bus import OPEN_BUS, Bus, free_tcp_endpoint
from crystalbox.io.processes import start_crystalbox, stop_processes

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"


@pytest.fixture(scope="session")
def sync_config() -> ProblemConfig:
    return load_config(EXAMPLES / "sync.toml")


@pytest.fixture(scope="session")
def desync_config() -> ProblemConfig:
    return load_config(EXAMPLES / "desync.toml")


@pytest.fixture
def rng(request) -> np.random.Generator:
    """A generator seeded from CRYSTALBOX_TEST_SEED (default 20261212), printed on failure."""
    seed = int(os.environ.get("CRYSTALBOX_TEST_SEED", "20261212"))
    request.node.user_properties.append(("seed", seed))
    return np.random.default_rng(seed)


WORKER_START_TIMEOUT = 45.0  # a cold numba cache compiles for ~7 s; two processes share two cores


@pytest.fixture(scope="session")
def short_problem() -> Problem:
    """The sync preset shortened to 50 periods and 1000 samples (milliseconds per law)."""
    problem = load_config(ROOT / "examples" / "sync.toml").problem
    period = 2 * math.pi / problem.network.omega[0]
    simulation = dataclasses.replace(problem.simulation, t_end=50 * period, n_samples=1000)
    return dataclasses.replace(problem, simulation=simulation)


@pytest.fixture
def router() -> Iterator[str]:
    """An embedded router on a free loopback port; yields its endpoint."""
    endpoint = free_tcp_endpoint()
    with Bus.router(endpoint):
        yield endpoint


@pytest.fixture
def bus(router: str) -> Iterator[Bus]:
    """A client session of :func:`router`."""
    with Bus.client(router) as client:
        yield client


@dataclasses.dataclass
class WorkerProcess:
    worker_id: str
    process: subprocess.Popen
    log_path: Path


@pytest.fixture
def spawn_worker(router: str, tmp_path: Path) -> Iterator[Callable[..., WorkerProcess]]:
    """Start ``crystalbox worker`` processes (the installed command); every one is stopped at teardown."""
    started: list[WorkerProcess] = []

    def spawn(worker_id: str, *, evaluator: str = "fast", namespace: str = "") -> WorkerProcess:
        log_path = tmp_path / f"{worker_id}.log"
        process = start_crystalbox(["worker", "--connect", router, "--worker-id", worker_id, "--evaluator", evaluator,
                                    "--namespace", namespace], log=log_path)
        worker = WorkerProcess(worker_id=worker_id, process=process, log_path=log_path)
        started.append(worker)
        return worker

    try:
        yield spawn
    finally:
        stop_processes([worker.process for worker in started], 10.0)


class LogEvent(logging.Handler):
    """Sets an event when a record containing ``text`` is logged on ``logger``."""

    def __init__(self, logger: str, text: str) -> None:
        super().__init__(level=logging.DEBUG)
        self.text = text
        self.event = threading.Event()
        self.messages: list[str] = []
        self._logger = logging.getLogger(logger)

    def emit(self, record: logging.LogRecord) -> None:
        message = record.getMessage()
        if self.text in message:
            self.messages.append(message)
            self.event.set()

    def __enter__(self) -> LogEvent:
        self._logger.addHandler(self)
        if self._logger.getEffectiveLevel() > logging.INFO:
            self._saved_level = self._logger.level
            self._logger.setLevel(logging.INFO)
        return self

    def __exit__(self, *_exc: object) -> None:
        self._logger.removeHandler(self)
        if hasattr(self, "_saved_level"):
            self._logger.setLevel(self._saved_level)


def same_evaluation(a: Evaluation, b: Evaluation) -> bool:
    """Field-by-field equality where NaN equals NaN (bit-exact floats otherwise)."""
    def same(x: object, y: object) -> bool:
        if isinstance(x, float) and isinstance(y, float):
            return (math.isnan(x) and math.isnan(y)) or x == y
        if isinstance(x, tuple) and isinstance(y, tuple):
            return len(x) == len(y) and all(same(p, q) for p, q in zip(x, y))
        return type(x) is type(y) and x == y

    return all(same(getattr(a, f.name), getattr(b, f.name)) for f in dataclasses.fields(Evaluation))


@pytest.fixture
def log_event() -> type[LogEvent]:
    return LogEvent


@pytest.fixture
def same() -> Callable[[Evaluation, Evaluation], bool]:
    return same_evaluation


@contextlib.contextmanager
def worker_thread(endpoint: str, worker_id: str, evaluator: str = "noop") -> Iterator[None]:
    """The real worker loop (``workers.service.run_worker``) on a thread of this process, stopped on exit:
    fast where no kernel is needed."""
    from workers.service import run_worker

    stop = threading.Event()
    thread = threading.Thread(target=run_worker, args=(endpoint,), daemon=True, name=f"worker {worker_id}",
                              kwargs={"worker_id": worker_id, "evaluator": evaluator, "stop": stop,
                                      "settings": OPEN_BUS})
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(timeout=10)
