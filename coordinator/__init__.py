"""The coordinator: NSGA-II genetic programming that farms candidate laws out to workers.

It imports :mod:`crystalbox` only and talks to workers over the bus. Its settings are
:class:`GPSettings` (``[gp]``, :mod:`coordinator.settings`) and :class:`RunSettings`; the
search is :class:`Evolution` (ask/tell, pure apart from DEAP's seeded generator) driven by
:func:`coordinator.search.search` through any :class:`crystalbox.evaluator.Evaluator`,
with :mod:`coordinator.observers` (the run log, the progress) told as it goes; :func:`run`
is the edge that hosts the router, starts workers and writes the front.
"""

from .cache import CacheStats, EvaluationCache
from .evolution import Evolution, EvolutionSnapshot, GenerationSummary, Scored, evolve
from .front import front_json, front_records, front_table
from .observers import (
    Broadcast,
    EvaluationsDone,
    FrontFilesObserver,
    GenerationAsked,
    GenerationRecord,
    GenerationTold,
    LogPromotionObserver,
    Progress,
    ProgressObserver,
    RunLogObserver,
    SearchObserver,
)
from .publication import publish_front
from .replay import (
    CorruptLogError,
    RunLog,
    RunLogError,
    check_resumable,
    format_replay,
    front_publication,
    publish_replay,
    read_run_log,
    replay_json,
)
from .pool import RunError
from .run import RunResult, logged_search_config, run
from .runlog import RunLogWriter
from .search import SearchOutcome, search
from .settings import GPSettings, RunSettings, SearchConfig, gp_settings, load_search_config, search_config

__all__ = [
    "Broadcast", "CacheStats", "CorruptLogError", "EvaluationCache", "EvaluationsDone", "Evolution",
    "EvolutionSnapshot", "FrontFilesObserver", "GPSettings", "GenerationAsked", "GenerationRecord", "GenerationSummary", "GenerationTold",
    "LogPromotionObserver", "Progress",
    "ProgressObserver", "RunError", "RunLog", "RunLogError", "RunLogObserver", "RunLogWriter", "RunResult",
    "RunSettings", "Scored", "SearchConfig", "SearchObserver", "SearchOutcome", "check_resumable", "evolve",
    "format_replay",
    "front_json", "front_publication", "front_records", "front_table", "gp_settings", "load_search_config",
    "logged_search_config",
    "publish_front", "publish_replay", "read_run_log", "replay_json", "run", "search", "search_config",
]
