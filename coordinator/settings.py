"""The search's settings: ``[gp]`` as the coordinator reads it, and one run's settings.

::

    config = load_search_config("examples/sync.toml")      # problem + GPSettings, [gp] fully checked
    result = run(config, RunSettings(out_dir="out", workers=2))

The core (:mod:`crystalbox.config`) reads the problem and, of ``[gp]``, only what the
workers need (the constant fit); :func:`search_config` validates the rest of ``[gp]`` into
:class:`GPSettings` and rejects its unknown keys with the nearest known one suggested, so
a typo in ``[gp]`` is an error for ``crystalbox run`` as before.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from crystalbox.config import CONSTANT_FIT_KEYS, ConfigTable, ProblemConfig, load_config, probability
from crystalbox.errors import ConfigError, CrystalboxError
from crystalbox.evaluation import with_measure
from crystalbox.frequency import FrequencyMeasure
from crystalbox.io.dispatch import DispatchSettings
from crystalbox.io.keys import is_run_id
from crystalbox.io.protocol import problem_from_wire, problem_hash
from crystalbox.problem import ConstantFit, ConstantOptimizer, Problem

TRAJECTORY_POINTS = 2000  # samples of each final-front law's trajectory kept in /trajectory
PREVIEW_POINTS = 200  # and in /trajectory/preview


class TreeGeneration(enum.StrEnum):
    HALF_AND_HALF = "half_and_half"


class MultiObjectiveAlgorithm(enum.StrEnum):
    NSGA2 = "nsga2"


class ParentSelection(enum.StrEnum):
    TOURNAMENT = "tournament"


class Breeding(enum.StrEnum):
    VAR_OR = "var_or"


class Crossover(enum.StrEnum):
    ONE_POINT = "one_point"


class Mutation(enum.StrEnum):
    UNIFORM = "uniform"


@dataclass(frozen=True, slots=True, kw_only=True)
class GPSettings:
    """The genetic-programming setup (the paper's table ``tab:setup``).

    The five constant-fit fields are the core's :class:`~crystalbox.problem.ConstantFit`
    spelled out: they are read once, by :mod:`crystalbox.config`, and kept here flat so
    that the run log's ``settings.gp`` (and resuming old logs, which compares it) stays as
    it was. :attr:`constant_fit` puts them back together.
    """

    seed: int
    population: int = 500
    generations: int = 20
    algorithm: MultiObjectiveAlgorithm = MultiObjectiveAlgorithm.NSGA2
    tree_generation: TreeGeneration = TreeGeneration.HALF_AND_HALF
    min_height: int = 1
    max_height: int = 4
    selection: ParentSelection = ParentSelection.TOURNAMENT
    tournament_size: int = 2
    breeding: Breeding = Breeding.VAR_OR
    crossover: Crossover = Crossover.ONE_POINT
    crossover_probability: float = 0.5
    crossover_max_height: int = 20
    mutation: Mutation = Mutation.UNIFORM
    mutation_probability: float = 0.2
    mutation_max_height: int = 20
    constant_optimizer: ConstantOptimizer = ConstantOptimizer.LEASTSQ
    initial_constant: float = 1.0
    constant_budget: int = 20  # simulations per candidate law that uses constants
    constant_lower: float = -10.0  # the bounded optimiser's search interval
    constant_upper: float = 10.0
    target: float | None = None  # stop early once the best first cost is <= target

    @property
    def constant_fit(self) -> ConstantFit:
        """The worker-side constant fit these settings ask for."""
        return ConstantFit(optimizer=self.constant_optimizer, initial=self.initial_constant,
                           budget=self.constant_budget, lower=self.constant_lower, upper=self.constant_upper)


@dataclass(frozen=True, slots=True, kw_only=True)
class SearchConfig:
    """A configuration for a search: the evaluation problem and the GP that searches it."""

    problem: Problem
    gp: GPSettings
    description: str = ""

    @property
    def search_problem(self) -> Problem:
        """The problem the search evaluates: :attr:`problem` with ``gp``'s constant fit.

        :attr:`problem` itself keeps its constants as written (``ConstantOptimizer.NONE``).
        """
        return dataclasses.replace(self.problem, constant_fit=self.gp.constant_fit)


def gp_settings(config: ProblemConfig) -> GPSettings:
    """``[gp]`` of ``config`` as :class:`GPSettings`, every key checked.

    Raises
    ------
    ConfigError
        Naming the first offending key of ``[gp]`` (an unknown one with the nearest known key).
    """
    table = ConfigTable(dict(config.gp_table), "gp")
    for name in CONSTANT_FIT_KEYS:  # read and checked by the core: known keys, taken from config.constant_fit
        table.raw(name, None)
    fit = config.constant_fit
    settings = GPSettings(
        seed=table.integer("seed", minimum=0),
        population=table.integer("population", 500, minimum=2),
        generations=table.integer("generations", 20, minimum=0),
        algorithm=table.choice("algorithm", MultiObjectiveAlgorithm, MultiObjectiveAlgorithm.NSGA2),
        tree_generation=table.choice("tree_generation", TreeGeneration, TreeGeneration.HALF_AND_HALF),
        min_height=table.integer("min_height", 1, minimum=0),
        max_height=table.integer("max_height", 4, minimum=0),
        selection=table.choice("selection", ParentSelection, ParentSelection.TOURNAMENT),
        tournament_size=table.integer("tournament_size", 2, minimum=1),
        breeding=table.choice("breeding", Breeding, Breeding.VAR_OR),
        crossover=table.choice("crossover", Crossover, Crossover.ONE_POINT),
        crossover_probability=table.number("crossover_probability", 0.5, check=probability),
        crossover_max_height=table.integer("crossover_max_height", 20, minimum=0),
        mutation=table.choice("mutation", Mutation, Mutation.UNIFORM),
        mutation_probability=table.number("mutation_probability", 0.2, check=probability),
        mutation_max_height=table.integer("mutation_max_height", 20, minimum=0),
        constant_optimizer=fit.optimizer,
        initial_constant=fit.initial,
        constant_budget=fit.budget,
        constant_lower=fit.lower,
        constant_upper=fit.upper,
        target=table.optional_number("target"),
    )
    if settings.max_height < settings.min_height:
        raise ConfigError(f"gp.max_height must be >= gp.min_height ({settings.min_height}), got {settings.max_height}")
    if settings.crossover_probability + settings.mutation_probability > 1:
        raise ConfigError(
            "gp.crossover_probability + gp.mutation_probability must be <= 1 (varOr picks one of them), got "
            f"{settings.crossover_probability} + {settings.mutation_probability}"
        )
    table.finish()
    return settings


def search_config(config: ProblemConfig) -> SearchConfig:
    """``config`` with its ``[gp]`` validated for a search.

    Raises
    ------
    ConfigError
        If ``[gp]`` has an invalid value or an unknown key.
    """
    return SearchConfig(problem=config.problem, gp=gp_settings(config), description=config.description)


def load_search_config(path: str | Path) -> SearchConfig:
    """:func:`crystalbox.config.load_config` and :func:`search_config`; errors name the file.

    Raises
    ------
    ConfigError
        If the file cannot be read or fails validation, ``[gp]`` included.
    """
    config = load_config(path)
    try:
        return search_config(config)
    except ConfigError as error:
        raise ConfigError(f"{Path(path)}: {error}") from None


def logged_search_config(run: Mapping[str, Any], where: str) -> SearchConfig:
    """The configuration a logged run searched with, overrides included, from its ``/run`` record.

    ``crystalbox run --resume LOG`` without a configuration file runs with this. A log is
    a file and may have been edited or damaged: it is validated as a configuration file
    is. The problem comes from ``settings.search_problem`` (the canonical wire form,
    validated as a peer's problem is), ``[gp]`` from ``settings.gp`` read as the ``[gp]``
    table of a configuration file (:func:`gp_settings`: every key known, every value in
    range), its constant fit being the search problem's; the result must give back exactly
    the logged ``settings.problem``, ``settings.gp`` and ``problem_hash``, so that a resume
    from it is the logged run.

    Parameters
    ----------
    run
        The ``/run`` record.
    where
        The log's path, for messages.

    Raises
    ------
    ConfigError
        If the record does not rebuild into the configuration it describes, or holds a
        value a configuration file may not (naming the key).
    """
    from .runlog import plain  # here: coordinator.runlog imports this module

    try:
        settings = run["settings"]
        search_problem = problem_from_wire(settings["search_problem"])
        logged_gp = settings["gp"]
        if not isinstance(logged_gp, Mapping):
            raise TypeError(f"settings.gp must be a map, got {type(logged_gp).__name__}")
        # As TOML holds it: no null (an unset target is left out), the enums by value.
        table = {str(name): value for name, value in logged_gp.items() if value is not None}
        gp = gp_settings(ProblemConfig(problem=search_problem, constant_fit=search_problem.constant_fit,
                                       gp_table=table))
        config = SearchConfig(problem=dataclasses.replace(search_problem, constant_fit=ConstantFit()), gp=gp,
                              description=str(settings.get("description", "")))
        same = (plain(config.problem) == settings["problem"] and plain(config.gp) == logged_gp
                and problem_hash(config.search_problem) == run["problem_hash"])
    except (CrystalboxError, KeyError, TypeError, ValueError) as error:
        raise ConfigError(f"{where}: cannot rebuild the logged configuration ({error}); "
                          f"give the configuration file as well"[:400]) from None
    if not same:
        raise ConfigError(f"{where}: the logged configuration does not rebuild into the logged problem and [gp] "
                          f"(edited, or written by another version?); give the configuration file as well")
    return config


@dataclass(frozen=True, slots=True, kw_only=True)
class RunSettings:
    """How one run is carried out (``crystalbox run``'s options), validated as it is built.

    Parameters
    ----------
    out_dir
        Directory for ``front.json``, ``front.txt``, ``run.mcap`` and worker logs (created).
    workers
        Local worker processes to start; None: one per core; 0: evaluate in the run's own
        process (``run(..., evaluator=LocalEvaluator())``, no router).
    population, generations, seed
        Override ``[gp]``'s values (None: as configured).
    measure
        Override ``[measure].kind`` (None: as configured).
    listen
        The embedded router's endpoint (None: ``tcp/127.0.0.1:7447``).
    no_workers
        Start no local worker: serve the router for remote ones. With ``workers`` given,
        wait (up to the run's worker start timeout) until that many are connected.
    resume
        A killed run's ``run.mcap``: continue from its last complete generation (same
        configuration and overrides, checked; :func:`logged_search_config` gives them; it
        may be ``out_dir/run.mcap`` itself, which is replaced only once the resumed run is
        running). A log with no complete generation restarts the run from its
        configuration and seed.
    config_toml
        The configuration's TOML text, recorded in the log as given.
    dispatch
        Batching and timeouts of the dispatcher (runs over the bus).
    trajectory_points, preview_points
        Samples kept per final-front trajectory in ``/trajectory`` and ``/trajectory/preview``.
    log
        Write ``run.mcap`` (False: none, for measuring the logging overhead).
    publish
        A run over the bus publishes its final front on ``crystalbox/front`` as it ends.
    worker_wait
        Seconds the run waits with no worker connected before it fails (a
        :class:`~coordinator.pool.RunError` naming the endpoint, the local workers that
        exited and the resume command; the log is finished and resumable). None: it waits
        as long as it takes, warning periodically. It sets the dispatcher's
        ``DispatchSettings.worker_wait``. Refused for a run in process (``workers=0``
        without ``no_workers``), which has no worker to wait for.
    insecure
        Allow a non-loopback ``listen`` endpoint without TLS (refused otherwise).
    run_id
        The run's id (1-128 of ``[A-Za-z0-9_.-]``) in its log and its published front;
        None: a new random one. ``crystalbox run --analyze`` chooses it first, so that its
        analysis service takes this run's front and no other.

    Raises
    ------
    ConfigError
        On an invalid value, saying which and what is allowed.
    """

    out_dir: Path
    workers: int | None = None
    population: int | None = None
    generations: int | None = None
    seed: int | None = None
    measure: FrequencyMeasure | None = None
    listen: str | None = None
    no_workers: bool = False
    resume: Path | None = None
    config_toml: str | None = None
    dispatch: DispatchSettings = DispatchSettings()
    trajectory_points: int = TRAJECTORY_POINTS
    preview_points: int = PREVIEW_POINTS
    log: bool = True
    publish: bool = True
    worker_wait: float | None = None
    insecure: bool = False
    run_id: str | None = None

    def __post_init__(self) -> None:
        # Paths as given (str or Path), kept as Path: frozen, so through object.__setattr__.
        object.__setattr__(self, "out_dir", Path(self.out_dir))
        if self.resume is not None:
            object.__setattr__(self, "resume", Path(self.resume))
        for name, minimum in (("workers", 0), ("population", 2), ("generations", 0), ("seed", 0)):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, int)):
                raise ConfigError(f"{name} must be an integer, got {value!r}")
            if value is not None and value < minimum:
                raise ConfigError(f"{name} must be >= {minimum}, got {value}")
        for name in ("trajectory_points", "preview_points"):
            if getattr(self, name) < 2:
                raise ConfigError(f"{name} must be >= 2, got {getattr(self, name)}")
        if self.worker_wait is not None and (isinstance(self.worker_wait, bool)
                                             or not isinstance(self.worker_wait, (int, float))
                                             or not math.isfinite(self.worker_wait) or self.worker_wait <= 0):
            raise ConfigError(f"worker_wait must be a number of seconds > 0, got {self.worker_wait!r}")
        if self.worker_wait is not None and self.in_process:
            raise ConfigError("worker_wait (--worker-wait) bounds the wait for workers over the bus; workers=0 "
                              "(--workers 0) evaluates in this process, with no worker to wait for: drop one of them")
        if self.run_id is not None and not is_run_id(self.run_id):
            raise ConfigError(f"run_id must be 1-128 characters from [A-Za-z0-9_.-], got {self.run_id!r:.80}")
        if self.measure is not None and not isinstance(self.measure, FrequencyMeasure):
            known = [m.value for m in FrequencyMeasure]
            if self.measure not in known:
                raise ConfigError(f"measure must be one of {', '.join(map(repr, known))}, got {self.measure!r}")
            object.__setattr__(self, "measure", FrequencyMeasure(self.measure))

    @property
    def worker_count(self) -> int:
        """The workers to start (or, with ``no_workers``, to wait for): ``workers``, else one per core."""
        return (os.cpu_count() or 1) if self.workers is None else self.workers

    @property
    def in_process(self) -> bool:
        """Whether the run evaluates in its own process (``workers=0`` and no remote workers)."""
        return self.workers == 0 and not self.no_workers

    def applied(self, config: SearchConfig) -> SearchConfig:
        """``config`` with these settings' overrides of ``[gp]`` and ``[measure]``."""
        changes = {name: getattr(self, name) for name in ("population", "generations", "seed")
                   if getattr(self, name) is not None}
        problem = config.problem if self.measure is None else with_measure(config.problem, self.measure)
        return dataclasses.replace(config, problem=problem, gp=dataclasses.replace(config.gp, **changes))
