"""The analysis service's log ``analysis.mcap``: the /analysis channel's schema and its writer.

One message per analysed law, beside the run's ``run.mcap``
(:func:`crystalbox.io.runlog.analysis_log_path`); the generic MCAP writer and reader are
the shared ones in :mod:`crystalbox.io.runlog`, this module only says what the channel
holds. Writing one::

    with AnalysisLogWriter(analysis_log_path(run_mcap), run_id=run_id, run_log=run_mcap) as log:
        log.write("/analysis", record)        # one record per analysed law

Non-finite numbers are ``"nan"``, ``"inf"``, ``"-inf"`` (:mod:`crystalbox.records`).
Format version 1 wrote some of them, inside ``continuation`` and the critical values, as
null; a reader of such a file maps them with ``number_from_json(..., legacy_null=True)``.
A reader that does not import this module (``crystalbox replay``) checks the records
against the schema stored in the file.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from types import MappingProxyType
from typing import Any

from crystalbox.io.runlog import NUMBERS, TREE, ChannelSpec, Encoding, LogKind, LogWriter, read_log
from crystalbox.records import NUMBER_SCHEMA, json_data

TOPIC = "/analysis"

_LAW = {"type": "object", "required": ["tree", "infix"],
        "properties": {"tree": TREE, "infix": {"type": "string"}}}
NUMBER_OR_NULL = {**NUMBER_SCHEMA, "type": ["number", "string", "null"]}
_COMPLEX = {"type": "array", "items": NUMBER_SCHEMA, "minItems": 2, "maxItems": 2, "description": "[real, imaginary]"}
# analysis.branches.ContinuationResult.to_json(): the keys the continuation engine fixes as a contract.
_CONTINUATION = {
    "type": "object", "required": ["parameter", "branches", "special_points"],
    "properties": {
        "parameter": {"type": "string"}, "bounds": NUMBERS,
        "state_names": {"type": "array", "items": {"type": "string"}},
        "fixed": {"type": "object", "additionalProperties": NUMBER_SCHEMA}, "engine": {"type": "string"},
        "branches": {"type": "array", "items": {
            "type": "object", "required": ["param", "states", "stable"],
            "properties": {"param": NUMBERS, "states": {"type": "array", "items": NUMBERS},
                           "stable": {"type": "array", "items": {"type": "boolean"}},
                           "unstable_count": {"type": "array", "items": {"type": "integer"}},
                           "ends": {"type": "array", "items": {"type": "string"}}}}},
        "special_points": {"type": "array", "items": {
            "type": "object", "required": ["kind", "param", "state", "located"],
            "properties": {"kind": {"enum": ["fold", "hopf", "branch", "endpoint"]}, "param": NUMBER_SCHEMA,
                           "lyapunov": NUMBER_OR_NULL, "criticality": {"enum": ["super", "sub", "degenerate", None]},
                           "state": NUMBERS, "located": {"type": "boolean"}, "bracket": NUMBERS,
                           "residual": NUMBER_SCHEMA, "branch": {"type": "integer"}, "meaning": {"type": "string"},
                           "end_reason": {"type": ["string", "null"]}, "engine": {"type": "string"}}}},
    },
}

SCHEMA: Mapping[str, Any] = {
    "title": "crystalbox.Analysis", "type": "object",
    "description": "one analysed law; every key beyond the required ones may be absent or null",
    "required": ["run_id", "law", "status"],
    "properties": {
        "run_id": {"type": "string"}, "front_index": {"type": ["integer", "null"]},
        "source": {"enum": ["run", "replay", "cli"]},
        "status": {"type": "string", "description": "ok, or a failure code of the analysis"},
        "message": {"type": ["string", "null"]},
        "law": _LAW,
        "simplified": {"type": ["object", "null"],
                       "properties": {"infix": {"type": "string"}, "latex": {"type": "string"},
                                      "tree": {**TREE, "type": ["object", "null"]}}},
        "averaged_equations": {
            "type": ["object", "null"],
            "properties": {"variables": {"type": "array", "items": {"type": "string"}},
                           "equations": {"type": "array", "items": {
                               "type": "object", "required": ["lhs", "rhs"],
                               "properties": {"lhs": {"type": "string"}, "rhs": {"type": "string"}},
                               "description": "LaTeX, e.g. lhs \\dot R_0"}},
                           "parameters": {"type": "object", "additionalProperties": NUMBER_SCHEMA}}},
        "equilibria": {"type": "array", "items": {
            "type": "object", "required": ["state", "stable"],
            "properties": {"state": NUMBERS, "state_names": {"type": "array", "items": {"type": "string"}},
                           "stable": {"type": ["boolean", "null"]},
                           "eigenvalues": {"type": "array", "items": _COMPLEX},
                           "kind": {"type": "string"}, "meaning": {"type": "string"}}}},
        "continuation": {"type": "array", "items": _CONTINUATION},
        "curves": {"type": "array", "items": {"type": "object",
                                              "description": "analysis.branches.Curve.to_json()"}},
        "critical_values": {"type": "array", "items": {
            "type": "object", "required": ["parameter", "predicted", "full_system", "below", "above", "method"],
            "description": "analysis.parameter_study.ThresholdEntry.to_json(): an edge of a region, predicted and "
                           "located on the full system",
            "properties": {"parameter": {"type": "string"}, "predicted": NUMBER_SCHEMA,
                           "predicted_by": {"enum": ["averaged", "full_orbit", "harmonic_balance", "none"]},
                           "full_system": NUMBER_SCHEMA, "below": {"type": "string"}, "above": {"type": "string"},
                           "method": {"type": "string"}, "kind": {"type": "string"}, "located": {"type": "boolean"},
                           "averaging_error": NUMBER_SCHEMA, "status": {"type": ["string", "null"]},
                           "search": {"type": ["object", "null"]}}}},
        "regions": {"type": "array", "items": {
            "type": "object", "required": ["parameter", "regions"],
            "properties": {"parameter": {"type": "string"}, "regions": {"type": "array", "items": {
                "type": "object", "required": ["from", "to", "regime"],
                "properties": {"from": NUMBER_SCHEMA, "to": NUMBER_SCHEMA,
                               "regime": {"enum": ["phase_locked", "libration", "drifting", "quenched"]},
                               "attractors": {"type": "array", "items": {"type": "string"}}}}}}}},
        "cycles": {"type": "array", "items": {"type": "object",
                                              "description": "analysis.cycles.CycleBranch.to_json()"}},
        "harmonic_balance": {"type": ["object", "null"],
                             "properties": {"convergence": {"type": "array", "items": {"type": "object"}},
                                            "branch": {"type": ["object", "null"]}}},
        "orbit": {"type": ["object", "null"],
                  "description": "analysis.orbits.OrbitBranch.to_json(): the full system's periodic orbit continued "
                                 "in the law parameter where first-order averaging does not see it"},
        "warnings": {"type": "array", "items": {"type": "string"}},
        "explanations": {"type": "array", "items": {"type": "string"},
                         "description": "what the law does to each oscillator's first harmonic on the predicted orbit"},
        "notes": {"type": "array", "items": {"type": "string"}},
        "floquet": {"type": ["object", "null"], "required": ["verdict"],
                    "properties": {"verdict": {"type": "string"},
                                   "multipliers": {"type": "array", "items": _COMPLEX},
                                   "message": {"type": ["string", "null"]}}},
        "stages": {"type": "array", "description": "analysis.study.StageResult.to_json(), one per stage run",
                   "items": {"type": "object", "required": ["stage", "status"],
                             "properties": {"stage": {"type": "string"}, "title": {"type": "string"},
                                            "status": {"enum": ["ok", "failed", "skipped"]},
                                            "message": {"type": ["string", "null"]},
                                            "seconds": {"type": "number"}}}},
        "report": {"type": ["string", "null"], "description": "path of the report written"},
        "seconds": {"type": "number"},
    },
}

CHANNELS: Mapping[str, ChannelSpec] = MappingProxyType(
    {TOPIC: ChannelSpec(topic=TOPIC, encoding=Encoding.JSON, schema=SCHEMA)})


class AnalysisLogWriter(LogWriter):
    """Writes ``analysis.mcap``: the /analysis channel, flushed after every record.

    Parameters
    ----------
    path
        Usually :func:`~crystalbox.io.runlog.analysis_log_path` of the run log.
    run_id
        The analysed run's id (from its /run message or the front publication).
    run_log
        The run log analysed, if known (recorded in the metadata ``crystalbox.analysis``).
    """

    def __init__(self, path: str | Path, *, run_id: str, run_log: str | Path | None = None) -> None:
        super().__init__(path, LogKind.ANALYSIS, channels=CHANNELS, metadata={
            "crystalbox.analysis": {"run_id": run_id, "run_log": "" if run_log is None else str(run_log)}})
        self.run_id = run_id

    def write(self, topic: str, record: Mapping[str, Any], *, log_time: int | None = None,
              publish_time: int | None = None) -> None:
        """One /analysis record (checked for the required keys), then a flush.

        Floats anywhere in the record go through :func:`crystalbox.records.json_data`
        (non-finite as ``"nan"``, ``"inf"``, ``"-inf"``), tuples as arrays.

        Raises
        ------
        RunLogError
            If the record lacks a required key.
        """
        CHANNELS[topic].check(dict(record))
        super().write(topic, json_data(record), log_time=log_time, publish_time=publish_time)
        self.flush()


def read_analysis_log(path: str | Path) -> tuple[Mapping[str, Any], ...]:
    """The /analysis records of an ``analysis.mcap`` (up to the last complete one).

    Raises
    ------
    RunLogError
        As :func:`crystalbox.io.runlog.read_log`.
    """
    return tuple(read_log(path, LogKind.ANALYSIS, channels=CHANNELS).records(TOPIC))


__all__ = ["AnalysisLogWriter", "CHANNELS", "SCHEMA", "TOPIC", "read_analysis_log"]
