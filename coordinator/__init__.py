"""The coordinator: NSGA-II genetic programming that farms candidate laws out to workers.

It imports :mod:`crystalbox` only and talks to workers over the bus. The search is
:class:`Evolution` (ask/tell, pure apart from DEAP's seeded generator); :func:`run` is
the edge that hosts the router, starts workers and writes the front.
"""

from .cache import CacheStats, EvaluationCache
from .evolution import Evolution, EvolutionSnapshot, GenerationSummary, Scored, evolve
from .front import front_json, front_records, front_table
from .replay import (
    RunLog,
    RunLogError,
    format_replay,
    front_publication,
    publish_replay,
    read_run_log,
    replay_json,
)
from .run import GenerationRecord, Progress, RunError, RunResult, run
from .runlog import RunLogWriter

__all__ = [
    "CacheStats", "EvaluationCache", "Evolution", "EvolutionSnapshot", "GenerationRecord", "GenerationSummary",
    "Progress", "RunError", "RunLog", "RunLogError", "RunLogWriter", "RunResult", "Scored", "evolve",
    "format_replay", "front_json", "front_publication", "front_records", "front_table", "publish_replay",
    "read_run_log", "replay_json", "run",
]
