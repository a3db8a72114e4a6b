"""crystalbox: explainable machine-learning control.

The shared kernel of the coordinator, the workers and the analysis service: the problem
model, the reference simulation and frequency measures, the primitive set and the tree
codec, and the configuration. Services import this package, never each other.
"""

from importlib.metadata import PackageNotFoundError, version

from .config import GPSettings, ProblemConfig, load_config, parse_config
from .errors import ConfigError, CrystalboxError, ExpressionError, ProtocolError
from .evaluation import Evaluation, evaluate, score_trajectory, uncontrolled_amplitudes
from .expression import (
    ControlLaw,
    TreeLimits,
    decode_law,
    encode_law,
    law_from_deap,
    law_from_wire,
    law_to_deap,
    law_to_wire,
    make_law,
    parse_infix,
    simplified,
    to_infix,
    to_sympy,
)
from .frequency import FrequencyMeasure, MeasureSettings, kuramoto_order_parameter, observed_frequencies
from .model import OscillatorNetwork, vector_field, vector_field_coefficients
from .primitives import Primitives, deap_primitive_set
from .problem import CostKind, Objectives, Problem
from .simulation import IntegrationStatus, KernelSettings, SimulationSettings, Trajectory, simulate

try:
    __version__ = version("crystalbox")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0+unknown"

__all__ = [
    "ConfigError", "ControlLaw", "CostKind", "CrystalboxError", "Evaluation", "ExpressionError",
    "FrequencyMeasure", "GPSettings", "IntegrationStatus", "KernelSettings", "MeasureSettings", "Objectives",
    "OscillatorNetwork", "Primitives", "Problem", "ProblemConfig", "ProtocolError", "SimulationSettings",
    "Trajectory", "TreeLimits", "__version__", "decode_law", "deap_primitive_set", "encode_law", "evaluate",
    "kuramoto_order_parameter", "law_from_deap", "law_from_wire", "law_to_deap", "law_to_wire", "load_config",
    "make_law", "observed_frequencies", "parse_config", "parse_infix", "score_trajectory", "simplified",
    "simulate", "to_infix", "to_sympy", "uncontrolled_amplitudes", "vector_field", "vector_field_coefficients",
]
