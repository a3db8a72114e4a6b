"""The coordinator: NSGA-II genetic programming that farms candidate laws out to workers.

It imports :mod:`crystalbox` only and talks to workers over the bus. The search is
:class:`Evolution` (ask/tell, pure apart from DEAP's seeded generator); :func:`run` is
the edge that hosts the router, starts workers and writes the front.
"""

from .cache import CacheStats, EvaluationCache
from .evolution import Evolution, GenerationSummary, Scored, evolve
from .front import front_json, front_records, front_table
from .run import GenerationRecord, Progress, RunError, RunResult, run

__all__ = [
    "CacheStats", "EvaluationCache", "Evolution", "GenerationRecord", "GenerationSummary", "Progress", "RunError",
    "RunResult", "Scored", "evolve", "front_json", "front_records", "front_table", "run",
]
