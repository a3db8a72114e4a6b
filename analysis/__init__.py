"""The analysis service: symbolic simplification, averaging and continuation of found laws.

It imports :mod:`crystalbox` only and reads fronts from the bus or the run log.

Analysis I (this package today): from a found control law to its averaged
amplitude/phase equations, their equilibria and stability, and a synchronisation
prediction checked against the full simulation.

* :func:`prepare_law` — fold constants, simplify, classify ("linear velocity feedback on
  oscillator 0 with gain 26.01"), effective linear coefficients (the paper's a0, a1, c0, c1).
* :func:`average` — first-order averaging for N oscillators, exact (sympy) for polynomial
  laws, trapezoid quadrature over the fast phase otherwise; an :class:`AveragedSystem`.
* :func:`find_equilibria`, :func:`is_synchronised` — stationary states and their stability.
* :func:`validate` — averaged prediction versus the reference simulation on a grid.
* :func:`analyze`, :func:`apply_overrides` — the pure entry point of ``crystalbox analyze``.

The derivation is in ``docs/averaging.md``.
"""

from .analyze import Analysis, analyze
from .averaging import AveragedSystem, AveragingMethod, average, forcing_terms, reduced_trajectory_start
from .equilibria import (
    Equilibrium,
    EquilibriumSearch,
    EquilibriumSettings,
    NewtonStatus,
    Stability,
    find_equilibria,
    is_synchronised,
)
from .numeric import evaluate_expressions
from .overrides import apply_overrides, override_names
from .symbolic import LawKind, LinearCoefficients, PreparedLaw, fold_constants, prepare_law
from .validation import PointComparison, ValidationReport, ValidationSettings, compare_point, validate

__all__ = [
    "Analysis", "AveragedSystem", "AveragingMethod", "Equilibrium", "EquilibriumSearch", "EquilibriumSettings",
    "LawKind", "LinearCoefficients", "NewtonStatus", "PointComparison", "PreparedLaw", "Stability",
    "ValidationReport", "ValidationSettings", "analyze", "apply_overrides", "average", "compare_point",
    "evaluate_expressions", "find_equilibria", "fold_constants", "forcing_terms", "is_synchronised",
    "override_names", "prepare_law", "reduced_trajectory_start", "validate",
]
