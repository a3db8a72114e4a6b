"""The analysis service: symbolic simplification, averaging and continuation of found laws.

It imports :mod:`crystalbox` only and reads fronts from the bus or the run log.

Analysis I: from a found control law to its averaged amplitude/phase equations, their
equilibria and stability, and a synchronisation prediction checked against the full
simulation. Analysis II: continuation and bifurcation analysis of those equations, a
second engine (AUTO-07p), Floquet multipliers of the full system, the full system's own
critical values, and the report and service for a whole front.

* :func:`prepare_law` — fold constants, simplify, classify ("linear velocity feedback on
  oscillator 0 with gain 26.01"), effective linear coefficients (the paper's a0, a1, c0, c1).
* :func:`average` — first-order averaging for N oscillators, exact (sympy) for polynomial
  laws, trapezoid quadrature over the fast phase otherwise; an :class:`AveragedSystem`.
* :func:`find_equilibria`, :func:`is_synchronised` — stationary states and their stability.
* :func:`validate` — averaged prediction versus the reference simulation on a grid.
* :func:`analyze`, :func:`apply_overrides` — the pure entry point of ``crystalbox analyze``.

* :func:`continue_law`, :func:`continue_equilibria` — one-parameter continuation with
  located folds, Hopf and branch points (:class:`ContinuationResult`), the engine an
  argument: :data:`CRYSTALBOX` (native pseudo-arclength, the default) or
  :class:`AutoEngine` (AUTO-07p); :func:`run_continuation` — the native engine's
  function; :func:`curves_of` and :func:`contour_data` — the two-parameter plane.
* :func:`first_lyapunov_coefficient`, :func:`hopf_lyapunov` — super- or subcritical Hopf
  points; :func:`rotating_frame` — the averaged equations in a frame regular where an
  amplitude vanishes; :func:`continue_cycle` — the cycles born at Hopf points, to where a
  libration turns into a rotation; :func:`regime_map` — phase-locked, libration,
  drifting, quenched from all attractors; :func:`study_parameter` — all of it for one
  parameter, with the full system's thresholds (``analyze --continue``).
* :func:`floquet` — multipliers of the full system's periodic orbit by shooting;
  :func:`continue_orbit` — that orbit continued, its folds, period doublings and tori;
  :func:`harmonic_balance`, :func:`harmonic_convergence`, :func:`continue_harmonic_balance`
  — the locked orbit as a Fourier series; :func:`locate_thresholds` — the full system's
  own critical values by k-section on direct simulations; :func:`first_harmonic`,
  :func:`effective_gain_sentence`, :func:`orbit_validity` — describing functions and the
  validity of averaging on the predicted orbit.
* :func:`amplitude_equations`, :func:`compare_order_parameter` — averaging at N in closed
  form for linear (mean-field) laws, and the predicted Kuramoto r against the simulated.
* :func:`study_law`, :func:`write_report`, :func:`analyze_publication`, :func:`serve` —
  the analysis service; :class:`Isolation` — each received law studied in a child
  process under a deadline.

The derivation is in ``docs/averaging.md``, the methods in ``docs/continuation.md``.
"""

from .analyze import Analysis, analyze
from .auto07p import Auto07pError, AutoEngine, AutoSettings, auto07p_available
from .averaging import AveragedSystem, AveragingMethod, average, forcing_terms, reduced_trajectory_start
from .branches import Branch, ContinuationResult, Curve, EndReason, PointKind, SpecialPoint
from .cycles import Attractor, CycleBranch, CycleSettings, continue_cycle, cycle_attractor
from .describing import FirstHarmonic, effective_gain_sentence, first_harmonic, orbit_validity
from .frame import RotatingFrame, rotating_frame
from .harmonic_balance import (
    HarmonicBalanceResult,
    HarmonicBalanceSettings,
    HarmonicBranch,
    continue_harmonic_balance,
    harmonic_balance,
    harmonic_convergence,
)
from .lyapunov import Criticality, LyapunovCoefficient, first_lyapunov_coefficient, hopf_lyapunov
from .orbits import OrbitBranch, OrbitSettings, continue_orbit
from .parameter_study import ParameterStudy, ThresholdEntry, study_parameter
from .regimes import Regime, RegimeMap, Region, regime_map
from .thresholds import FullRegime, Threshold, ThresholdSettings, locate_threshold, locate_thresholds
from .arclength import ContinuationProblem, ContinuationSettings, PseudoArclength
from .continuation import CRYSTALBOX, Crystalbox, iterate_continuation
from .continuation import continuation as run_continuation
from .engine import Engine, continue_equilibria, continue_law
from .equilibria import (
    Equilibrium,
    EquilibriumSearch,
    EquilibriumSettings,
    NewtonStatus,
    Stability,
    find_equilibria,
    is_synchronised,
)
from .floquet import FloquetResult, FloquetSettings, FloquetStatus, floquet
from .network import (
    AmplitudeEquations,
    OrderParameterComparison,
    OrderParameterPrediction,
    OrderParameterSettings,
    PredictionStatus,
    amplitude_equations,
    compare_order_parameter,
    mean_field_law,
    predict_order_parameter,
)
from .numeric import evaluate_expressions
from .overrides import apply_overrides, override_names
from .parameters import ContinuationParameter, apply_parameter, continuation_parameter, parameter_names
from .report import FrontReport, analysis_record, write_report
from .isolation import Isolation
from .service import FrontAnalysis, FrontRefused, ServiceSettings, analyze_publication, serve
from .study import LawStudy, Stage, StageResult, StageStatus, StudySettings, study_law
from .symbolic import LawKind, LinearCoefficients, PreparedLaw, fold_constants, prepare_law
from .tongue import ArnoldTongue, arnold_tongue
from .two_parameter import ContourData, contour_data, curves_of
from .validation import PointComparison, ValidationReport, ValidationSettings, compare_point, validate

__all__ = [
    "Attractor", "CycleBranch", "CycleSettings", "continue_cycle", "cycle_attractor", "FirstHarmonic",
    "effective_gain_sentence", "first_harmonic", "orbit_validity", "RotatingFrame", "rotating_frame",
    "HarmonicBalanceResult", "HarmonicBalanceSettings", "HarmonicBranch", "continue_harmonic_balance",
    "harmonic_balance", "harmonic_convergence", "Criticality", "LyapunovCoefficient", "first_lyapunov_coefficient",
    "hopf_lyapunov", "OrbitBranch", "OrbitSettings", "continue_orbit", "ParameterStudy", "ThresholdEntry",
    "study_parameter", "Regime", "RegimeMap", "Region", "regime_map", "FullRegime", "Threshold", "ThresholdSettings",
    "locate_threshold", "locate_thresholds",
    "AmplitudeEquations", "OrderParameterComparison", "OrderParameterPrediction", "OrderParameterSettings",
    "PredictionStatus", "amplitude_equations", "compare_order_parameter", "mean_field_law", "predict_order_parameter",
    "Analysis", "ArnoldTongue", "Auto07pError", "AutoEngine", "AutoSettings", "CRYSTALBOX", "Crystalbox",
    "AveragedSystem", "AveragingMethod", "Branch",
    "ContinuationParameter", "ContinuationProblem", "ContinuationResult",
    "ContinuationSettings", "ContourData", "Curve", "EndReason", "Engine", "Equilibrium",
    "EquilibriumSearch",
    "EquilibriumSettings", "FloquetResult", "FloquetSettings", "FloquetStatus", "FrontAnalysis", "FrontRefused",
    "FrontReport", "Isolation", "LawKind", "LawStudy", "LinearCoefficients", "NewtonStatus", "PointComparison", "PointKind",
    "PreparedLaw", "PseudoArclength", "ServiceSettings", "SpecialPoint", "Stability", "Stage", "StageResult",
    "StageStatus", "StudySettings",
    "ValidationReport", "ValidationSettings", "analysis_record", "analyze", "analyze_publication", "apply_overrides",
    "apply_parameter", "arnold_tongue", "auto07p_available", "average", "compare_point", 
    "continuation_parameter", "continue_equilibria", "continue_law", "contour_data",
    "curves_of", "evaluate_expressions", "find_equilibria", "floquet", "fold_constants", "forcing_terms",
    "is_synchronised", "iterate_continuation", "override_names", "parameter_names", "prepare_law",
    "reduced_trajectory_start", "run_continuation", "serve", "study_law", "validate", "write_report",
]
