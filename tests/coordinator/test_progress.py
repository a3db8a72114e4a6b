"""The progress of a generation that needs no evaluation says how many workers are connected."""

from __future__ import annotations

import time
from types import SimpleNamespace

from coordinator.observers import GenerationAsked, ProgressObserver


def test_a_generation_of_cache_hits_reports_the_workers_connected_not_none():
    reports = []
    observer = ProgressObserver(reports.append)
    laws = ("law-a", "law-b")
    observer.generation_asked(GenerationAsked(generation=3, laws=laws, cache_hits=2, started=time.perf_counter()))
    # Every law answered by the cache: no slice came back, so no report carried the worker count.
    told = SimpleNamespace(record=SimpleNamespace(generation=3, best_first_cost=0.5),
                           snapshot=SimpleNamespace(population=[SimpleNamespace(costs=(0.5, 2.0))]), workers=2)
    observer.generation_told(told)
    (report,) = reports
    assert report.told and report.done == report.total == 2
    assert report.workers_alive == 2  # before: 0, which the display shows as "no worker connected"
    assert report.best_costs == (0.5, 2.0)
