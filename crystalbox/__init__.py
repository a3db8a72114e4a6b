"""crystalbox: explainable machine-learning control.

The shared kernel of the coordinator, the workers and the analysis service, in two layers:

- the science core, the modules directly in this package: the problem model
  (``model``, ``topology``, ``problem``), the primitive registry and the control-law codec
  (``primitives``, ``expression``, ``corpus``), the reference simulation and frequency
  measures (``simulation``, ``frequency``, ``evaluation``), the evaluator protocol
  (``evaluator``), the record codec (``records``), a final front's member as a record
  (``front``) and the configuration (``config``). It needs numpy, scipy, sympy, deap and msgpack, and
  never zenoh, numba, mcap or matplotlib;
- the transport and log layer, :mod:`crystalbox.io`: the bus, its messages and the
  dispatcher, the MCAP run log, child processes.

:mod:`crystalbox.cli` is the command line, the one place that imports the services.
Services import this package, never each other. ``docs/architecture.md`` has the rules
and ``tests/test_architecture.py`` enforces them.

The public names below are loaded on first use (SPEC 1 lazy loading), so that
``import crystalbox`` and ``crystalbox --help`` stay fast.
"""

import importlib

#: Public name -> the core module that defines it.
_EXPORTS = {
    "ProblemConfig": "config", "load_config": "config", "parse_config": "config",
    "ConfigError": "errors", "CrystalboxError": "errors", "ExpressionError": "errors", "ProtocolError": "errors",
    "Evaluator": "evaluator", "evaluate_pairs": "evaluator",
    "Evaluation": "evaluation", "evaluate": "evaluation", "score_trajectory": "evaluation",
    "uncontrolled_amplitudes": "evaluation",
    "ControlLaw": "expression", "TreeLimits": "expression", "decode_law": "expression", "encode_law": "expression",
    "law_from_deap": "expression", "law_from_wire": "expression", "law_to_deap": "expression",
    "law_to_wire": "expression", "make_law": "expression", "parse_infix": "expression", "simplified": "expression",
    "to_infix": "expression", "to_sympy": "expression",
    "FrontMember": "front",
    "FrequencyMeasure": "frequency", "MeasureSettings": "frequency", "kuramoto_order_parameter": "frequency",
    "observed_frequencies": "frequency",
    "OscillatorNetwork": "model", "vector_field": "model", "vector_field_coefficients": "model",
    "Primitives": "primitives", "deap_primitive_set": "primitives",
    "CostKind": "problem", "Objectives": "problem", "Problem": "problem",
    "IntegrationStatus": "simulation", "KernelSettings": "simulation", "SimulationSettings": "simulation",
    "Trajectory": "simulation", "simulate": "simulation",
}

__all__ = sorted([*_EXPORTS, "__version__"])


def __getattr__(name: str):
    if name == "__version__":
        from importlib.metadata import PackageNotFoundError, version

        try:
            value = version("crystalbox")
        except PackageNotFoundError:  # running from a source tree that is not installed
            value = "0+unknown"
    elif name in _EXPORTS:
        value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return __all__
