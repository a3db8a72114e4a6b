"""Limit cycles of the averaged system: born at Hopf points, continued to their ends.

A supercritical Hopf point of the averaged amplitude/phase equations is not the edge of
a locking window: on the side where the equilibrium is unstable a stable limit cycle of
the averaged system exists. While every ``z_j = R_j e^{i(θ_j − θ_r)}`` of the rotating
frame (:mod:`analysis.frame`) stays off 0 without winding around it, ψ only *librates*
and the pair is still frequency-locked (a modulated locked state). Where the cycle's
smallest amplitude reaches 0 the libration turns into a *rotation*: ψ slips by 2π once
per period and the mean frequencies differ by ``|ΔΩ| = 2π/T`` (drifting). The rotation
cycle usually ends where its period diverges (a saddle-node on the invariant circle or
a homoclinic orbit).

Method
------
* **Periodic orbits by single shooting** in the rotating frame (regular where an
  amplitude other than the reference's vanishes): unknowns ``(x0, T, p)`` with
  ``φ_T(x0; p) − x0 = 0`` and the phase condition ``f(x̂0)·(x0 − x̂0) = 0`` (x̂0 the
  previous point: the new start stays on the hyperplane through it across the flow).
  The averaged system has dimension 2N − 1 (3 for a pair) and its non-trivial
  multipliers are small (``e^{λT}`` with ``λ ≈ −0.08`` and ``T`` of several hundred),
  so single shooting is well conditioned and cheaper than a collocation mesh, which
  would need adaptive refinement where the period diverges. The monodromy ``M`` and
  ``∂φ/∂p`` come from the variational equations ``Φ̇ = F_x Φ``, ``ẇ = F_x w + F_p``
  (analytic F_x and F_p) integrated with the orbit (scipy ``solve_ivp``, DOP853 or
  LSODA).
* **Pseudo-arclength** in the scaled unknowns ``(x0, ln(T/T_H), p/scale)`` with the
  kernels of :class:`analysis.arclength.PseudoArclength`; the logarithm of the period
  keeps the steps finite where the period grows by orders of magnitude.
* **Start by branch switching**: at the Hopf point ``x_H`` with ``F_x q = iω q`` the
  first cycle is corrected from ``x_H + ε Re q/|Re q|``, ``T = 2π/ω``, ``p = p_H`` with
  the amplitude fixed (``Re q·(x0 − x_H) = ε|Re q|``) and ``Im q·(x0 − x_H) = 0`` as the
  phase condition; ``±ε`` are the same cycle, so the branch has one direction.
* **Special points** from sign changes of test functions between accepted points,
  located by the Illinois (regula falsi) iteration on the arclength along the
  secant, each iterate corrected by Newton: ``cycle_end`` (reason ``amplitude_zero``)
  on ``±min_t |z_j(t)|`` (the sign of the winding number, + for 0); ``cycle_fold`` on
  the parameter component of the tangent; ``period_doubling`` on ``∏(1 + μ)``;
  ``torus`` on ``∏_{i<j}(μ_i μ_j − 1)`` over the non-trivial multipliers (changing sign
  with a complex pair on the unit circle).

:func:`cycle_attractor` integrates the frame system at one parameter value until it
settles and says what attracts: an equilibrium, a libration or a rotation cycle, or an
amplitude collapse — the independent check of the branch and the regime of a region.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import sympy
from scipy.integrate import solve_ivp
from scipy.optimize import minimize_scalar

from crystalbox import ControlLaw, Problem
from crystalbox.expression import symbol
from crystalbox.records import json_number

from .arclength import ContinuationProblem, PseudoArclength, check_arclength_steps
from .averaging import AveragingMethod
from .branches import PointKind, SpecialPoint
from .equilibria import Stability
from .floquet import classify_multipliers
from .frame import RotatingFrame, rotating_frame
from .numeric import Program, compile_expressions

_TAU = sympy.Symbol("tau", real=True)  # the fast phase of numerically averaged systems
_SAMPLES = 1024  # orbit samples for amplitudes and winding numbers


class CycleKind(enum.StrEnum):
    """Kind of a special point on a branch of cycles."""

    CYCLE_END = "cycle_end"  # the libration ends (amplitude_zero) or the branch ends (period_diverges)
    CYCLE_FOLD = "cycle_fold"  # the parameter turns: a multiplier through +1
    PERIOD_DOUBLING = "period_doubling"  # a non-trivial multiplier through −1
    TORUS = "torus"  # a complex pair of multipliers through the unit circle (Neimark–Sacker)


class CycleEndReason(enum.StrEnum):
    """Why a branch of cycles stops (and why it starts: at the Hopf point)."""

    HOPF = "hopf"
    PARAMETER_BOUND = "parameter_bound"
    PERIOD_DIVERGES = "period_diverges"
    REFERENCE_AMPLITUDE_ZERO = "reference_amplitude_zero"
    MAX_STEPS = "max_steps"
    CORRECTOR_FAILED = "corrector_failed"
    START_FAILED = "start_failed"

    @property
    def message(self) -> str:
        """A readable sentence for reports."""
        return _END_MESSAGES[self]


_END_MESSAGES = {
    CycleEndReason.HOPF: "born at the Hopf point",
    CycleEndReason.PARAMETER_BOUND: "parameter bound reached",
    CycleEndReason.PERIOD_DIVERGES: (
        "the period exceeds max_period: it diverges (homoclinic orbit or saddle-node on the invariant circle)"
    ),
    CycleEndReason.REFERENCE_AMPLITUDE_ZERO: (
        "the reference oscillator's amplitude reached amplitude_floor on the orbit: the frame is singular there"
    ),
    CycleEndReason.MAX_STEPS: "step budget exhausted: increase max_steps",
    CycleEndReason.CORRECTOR_FAILED: (
        "shooting Newton failed at the minimum step: decrease min_step or loosen tolerance"
    ),
    CycleEndReason.START_FAILED: (
        "no cycle found near the Hopf point at amplitude epsilon (degenerate Hopf, or one "
        "whose cycle is on the other side: try a smaller epsilon)"
    ),
}


class AttractorKind(enum.StrEnum):
    """What a trajectory of the averaged system settles on."""

    EQUILIBRIUM = "equilibrium"  # a phase-locked state (or quenched if its amplitudes are 0)
    LIBRATION = "libration"  # a cycle on which no z_j winds around 0: still frequency-locked
    ROTATION = "rotation"  # a cycle on which some z_j winds: ψ slips, the pair drifts
    COLLAPSE = "collapse"  # the reference amplitude fell to the floor (quenched, or frame singular)
    UNSETTLED = "unsettled"  # no equilibrium and no closing return map within max_time


@dataclass(frozen=True, slots=True, kw_only=True)
class CycleSettings:
    """Settings of :func:`continue_cycle`; immutable and validated.

    Parameters
    ----------
    epsilon
        Amplitude (state units) of the first cycle, along ``Re q`` from the Hopf point.
    step, min_step, max_step
        Initial, smallest and largest arclength step in ``(x0, ln(T/T_H), p/scale)``.
    max_steps
        Accepted points of the branch (the iteration budget).
    growth
        Factor on the step after an easy correction (at most 3 Newton iterations).
    max_turn
        Largest angle (radians) between successive tangents; larger counts as a failed step.
    tolerance
        Newton stops when ``max |φ_T(x0) − x0|`` and the two scalar conditions are below it.
    max_iterations
        Newton iterations per correction.
    rtol, atol
        Tolerances of the integrations.
    integrator
        ``"DOP853"`` or ``"LSODA"``.
    max_period
        The branch ends (``period_diverges``) where the period exceeds this (time units).
    amplitude_floor
        The branch ends where the reference amplitude falls to this on the orbit.
    stability_tolerance
        Multiplier moduli within this of 1 count as neutral.
    locate
        Locate special points (else only bracket them).
    location_tolerance
        Target relative accuracy of located points in the parameter.
    max_location_iterations
        Corrections per located point.
    """

    epsilon: float = 0.02
    step: float = 0.02
    min_step: float = 1e-6
    max_step: float = 0.1  # 0.15 let sin(xdot1) on the sync preset jump to another branch
    max_steps: int = 200
    growth: float = 1.5
    max_turn: float = 0.5
    tolerance: float = 1e-8
    max_iterations: int = 8
    rtol: float = 1e-9
    atol: float = 1e-11
    integrator: str = "DOP853"
    max_period: float = 5000.0
    amplitude_floor: float = 1e-3
    stability_tolerance: float = 1e-6
    locate: bool = True
    location_tolerance: float = 1e-7
    max_location_iterations: int = 30

    def __post_init__(self) -> None:
        if not 0 < self.epsilon < 1:
            raise ValueError(f"epsilon must be in (0, 1) (state units), got {self.epsilon}")
        check_arclength_steps(self)
        if not 0 < self.tolerance < 1e-3:
            raise ValueError(f"tolerance must be in (0, 1e-3), got {self.tolerance}")
        if self.max_iterations < 2:
            raise ValueError(f"max_iterations must be >= 2, got {self.max_iterations}")
        if not (0 < self.rtol < 1e-3 and 0 < self.atol < 1e-3):
            raise ValueError(f"rtol and atol must be in (0, 1e-3), got {self.rtol}, {self.atol}")
        if self.integrator not in ("DOP853", "LSODA"):
            raise ValueError(f"integrator must be 'DOP853' or 'LSODA', got {self.integrator!r}")
        if not (math.isfinite(self.max_period) and self.max_period > 0):
            raise ValueError(f"max_period must be finite and positive, got {self.max_period}")
        if not 0 < self.amplitude_floor < 0.1:
            raise ValueError(f"amplitude_floor must be in (0, 0.1), got {self.amplitude_floor}")
        if not self.stability_tolerance >= 0:
            raise ValueError(f"stability_tolerance must be >= 0, got {self.stability_tolerance}")
        if not 0 < self.location_tolerance < 1e-2:
            raise ValueError(f"location_tolerance must be in (0, 1e-2), got {self.location_tolerance}")
        if self.max_location_iterations < 1:
            raise ValueError(f"max_location_iterations must be >= 1, got {self.max_location_iterations}")


@dataclass(frozen=True, slots=True, kw_only=True)
class AttractorSettings:
    """Settings of :func:`cycle_attractor`; immutable and validated.

    Parameters
    ----------
    transient
        Time integrated before the motion is examined.
    max_time
        Longest time integrated after the transient while looking for returns.
    returns
        Returns to the section after the transient; the map closes when the last two
        return points differ by less than ``closure_tolerance`` (max-norm).
    closure_tolerance
        See ``returns``; shooting then polishes the cycle.
    equilibrium_tolerance
        ``max |F(x)|`` below which the end of the transient counts as near an equilibrium.
    cycle
        Settings of the shooting Newton that polishes a cycle (tolerances, floor, integrator).
    """

    transient: float = 4000.0
    max_time: float = 2e4
    returns: int = 6
    closure_tolerance: float = 1e-4
    equilibrium_tolerance: float = 1e-6
    cycle: CycleSettings = CycleSettings()

    def __post_init__(self) -> None:
        if not (self.transient >= 0 and math.isfinite(self.transient)):
            raise ValueError(f"transient must be finite and >= 0, got {self.transient}")
        if not (self.max_time > 0 and math.isfinite(self.max_time)):
            raise ValueError(f"max_time must be finite and positive, got {self.max_time}")
        if self.returns < 2:
            raise ValueError(f"returns must be >= 2, got {self.returns}")
        if not 0 < self.closure_tolerance < 1:
            raise ValueError(f"closure_tolerance must be in (0, 1), got {self.closure_tolerance}")
        if not 0 < self.equilibrium_tolerance < 1:
            raise ValueError(f"equilibrium_tolerance must be in (0, 1), got {self.equilibrium_tolerance}")


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class CyclePoint:
    """One periodic orbit of the averaged system on a branch.

    Attributes
    ----------
    value
        The parameter.
    state
        The orbit's start ``x0`` in the frame (``R_r, Re z_j, Im z_j``).
    polar
        The same start in the polar chart ``(R_0 … R_{N−1}, ψ_1 … ψ_{N−1})``, ψ in (−π, π].
    period
        T.
    multipliers
        Floquet multipliers by decreasing modulus (one of them ≈ 1).
    trivial_error
        ``|μ_trivial − 1|``: a check of the computation.
    stability
        From the non-trivial multipliers.
    min_amplitudes, max_amplitudes
        Every oscillator's amplitude ``R_j`` over the orbit.
    winding
        Winding number of each ``z_j`` (j ≠ reference, frame order) around 0 per period.
    frequency_difference
        ``Ω_j − Ω_r = 2π·winding/T`` per ``z_j``: 0 on a libration.
    """

    value: float
    state: np.ndarray
    polar: np.ndarray
    period: float
    multipliers: tuple[complex, ...]
    trivial_error: float
    stability: Stability
    min_amplitudes: np.ndarray
    max_amplitudes: np.ndarray
    winding: tuple[int, ...]
    frequency_difference: tuple[float, ...]

    @property
    def libration(self) -> bool:
        """No ``z_j`` winds around 0: ψ oscillates without slipping."""
        return all(w == 0 for w in self.winding)

    def to_json(self) -> dict:
        return {
            "param": json_number(self.value),
            "state": [json_number(s) for s in self.state],
            "polar": [json_number(s) for s in self.polar],
            "period": json_number(self.period),
            "multipliers": [[json_number(m.real), json_number(m.imag)] for m in self.multipliers],
            "trivial_error": json_number(self.trivial_error),
            "stability": str(self.stability),
            "min_amplitudes": [json_number(a) for a in self.min_amplitudes],
            "max_amplitudes": [json_number(a) for a in self.max_amplitudes],
            "winding": list(self.winding),
            "frequency_difference": [json_number(f) for f in self.frequency_difference],
        }


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class CycleSpecialPoint:
    """A special point on a branch of cycles.

    Attributes
    ----------
    kind, reason
        What happens; ``reason`` for ``cycle_end`` only (``amplitude_zero`` or
        ``period_diverges``).
    parameter, value
        Name and value of the parameter (for ``period_diverges`` the last computed value;
        the extrapolated limit is the other end of ``bracket``).
    state, polar, period, multipliers
        The cycle there (frame and polar start, ψ wrapped).
    located
        Located to ``location_tolerance`` (else only bracketed).
    bracket
        Parameter values of the branch points around it.
    meaning
        A sentence for the report.
    """

    kind: CycleKind
    reason: str | None
    parameter: str
    value: float
    state: np.ndarray
    polar: np.ndarray
    period: float
    multipliers: tuple[complex, ...]
    located: bool
    bracket: tuple[float, float]
    meaning: str

    def to_json(self) -> dict:
        return {
            "kind": str(self.kind),
            "reason": self.reason,
            "parameter": self.parameter,
            "param": json_number(self.value),
            "state": [json_number(s) for s in self.state],
            "polar": [json_number(s) for s in self.polar],
            "period": json_number(self.period),
            "multipliers": [[json_number(m.real), json_number(m.imag)] for m in self.multipliers],
            "located": bool(self.located),
            "bracket": [json_number(b) for b in self.bracket],
            "meaning": self.meaning,
        }


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class CycleBranch:
    """The branch of cycles born at one Hopf point.

    Attributes
    ----------
    parameter
        Name of the continuation parameter.
    hopf_value
        Parameter value of the Hopf point.
    reference
        The oscillator the frame turns with (largest amplitude at the Hopf point).
    points
        The cycles in branch order (from the Hopf point).
    special_points
        In branch order.
    ends
        ``(hopf, why the branch stops)``.
    message
        A sentence: where and why it stopped.
    """

    parameter: str
    hopf_value: float
    reference: int
    points: tuple[CyclePoint, ...]
    special_points: tuple[CycleSpecialPoint, ...]
    ends: tuple[CycleEndReason, CycleEndReason]
    message: str

    def __len__(self) -> int:
        return len(self.points)

    def to_json(self) -> dict:
        return {
            "parameter": self.parameter,
            "hopf_value": json_number(self.hopf_value),
            "reference": int(self.reference),
            "points": [p.to_json() for p in self.points],
            "special_points": [p.to_json() for p in self.special_points],
            "ends": [str(e) for e in self.ends],
            "message": self.message,
        }


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Attractor:
    """What a trajectory of the averaged (frame) system settles on at one parameter value.

    Attributes
    ----------
    kind
        Equilibrium, libration, rotation, collapse or unsettled.
    value
        The parameter.
    state
        A point of the attractor (frame); the cycle's start for a cycle.
    amplitudes
        ``R_j`` at an equilibrium; the mean over the orbit for a cycle.
    min_amplitudes, max_amplitudes
        Over the orbit (equal to ``amplitudes`` for an equilibrium).
    period
        T of a cycle; NaN otherwise.
    winding
        Per ``z_j``; zeros unless a rotation.
    frequency_difference
        ``|ΔΩ| = max_j |winding_j|·2π/T``; 0 for an equilibrium or a libration.
    multipliers
        Floquet multipliers of a polished cycle (else empty).
    message
        A sentence.
    """

    kind: AttractorKind
    value: float
    state: np.ndarray
    amplitudes: np.ndarray
    min_amplitudes: np.ndarray
    max_amplitudes: np.ndarray
    period: float
    winding: tuple[int, ...]
    frequency_difference: float
    multipliers: tuple[complex, ...]
    message: str

    def to_json(self) -> dict:
        return {
            "kind": str(self.kind),
            "param": json_number(self.value),
            "state": [json_number(s) for s in self.state],
            "amplitudes": [json_number(a) for a in self.amplitudes],
            "min_amplitudes": [json_number(a) for a in self.min_amplitudes],
            "max_amplitudes": [json_number(a) for a in self.max_amplitudes],
            "period": json_number(self.period),
            "winding": list(self.winding),
            "frequency_difference": json_number(self.frequency_difference),
            "multipliers": [[json_number(m.real), json_number(m.imag)] for m in self.multipliers],
            "message": self.message,
        }


# ---------------------------------------------------------------------------------------
# The flow and its variational equations.


@dataclass(frozen=True, slots=True, eq=False)
class _Flow:
    """F, F_x and F_p of a problem at one parameter value: tapes over the state alone.

    The parameters (and on the numerical path the quadrature nodes of the fast phase)
    are bound once per parameter value (:meth:`Program.bind`), so that each of the some
    10³ right-hand-side calls of a shot evaluates only what depends on the state, on
    Python floats (:meth:`Program.run_floats`); on the numerical path the mean over the
    nodes is taken through the parts polynomial in the state, and only the rest (the
    law's non-polynomial terms) is evaluated on the nodes.
    """

    programs: tuple[Program, Program]  # unbound: (F, F_x row-major, F_p) and F alone
    env: dict  # the bound values: parameters, and the nodes of τ on the numerical path
    average: bool  # the numerical path: outputs are means over the nodes
    states: tuple[sympy.Symbol, ...]
    linear_program: Program  # programs[0] bound
    field_programs: list  # programs[1] bound on first use (most shots need F only at their end)

    @classmethod
    def at(cls, problem: ContinuationProblem, value: float, programs: tuple[Program, Program]) -> _Flow:
        system = problem.system
        env = {symbol(n): float(v) for n, v in (system.parameters | problem.values(value)).items()}
        numerical = system.method is AveragingMethod.NUMERICAL
        if numerical:
            nodes = system.quadrature_nodes
            env[_TAU] = 2.0 * np.pi * np.arange(nodes) / nodes
        return cls(programs, env, numerical, tuple(symbol(n) for n in system.state_names),
                   programs[0].bind(env, average=numerical), [])

    @staticmethod
    def _run(program: Program, values: dict) -> np.ndarray:
        try:
            return np.array(program.run_floats(values))
        except ArithmeticError:
            pass  # the tape's numpy semantics below give inf/NaN rows instead
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            return np.array([float(r) for r in program.run(values)])

    def linearised(self, x: np.ndarray) -> np.ndarray:
        """``(F, F_x row-major, F_p)`` at ``x``, concatenated."""
        return self._run(self.linear_program, dict(zip(self.states, x.tolist())))

    def field(self, x: np.ndarray) -> np.ndarray:
        if not self.field_programs:
            self.field_programs.append(self.programs[1].bind(self.env, average=self.average))
        return self._run(self.field_programs[0], dict(zip(self.states, x.tolist())))


def _flow_programs(problem: ContinuationProblem) -> tuple[Program, Program]:
    """Tapes for ``(F, F_x, F_p)`` (F_p along the parameter's direction, exact) and for F alone."""
    system = problem.system
    direction = [(symbol(name), c) for name, c in problem.parameter.direction]
    derivative = [sympy.Add(*(c * sympy.diff(rhs, s) for s, c in direction)) for rhs in system.right_hand_sides]
    full = compile_expressions([*system.right_hand_sides, *(e for row in system.jacobian_entries for e in row),
                                *derivative])
    return full, compile_expressions(system.right_hand_sides)


@dataclass(frozen=True, slots=True, eq=False)
class _Shot:
    """One integration over a period with the variational equations."""

    end: np.ndarray  # φ_T(x0)
    monodromy: np.ndarray  # ∂φ_T/∂x0
    sensitivity: np.ndarray  # ∂φ_T/∂p
    field_end: np.ndarray  # F(φ_T(x0))
    ok: bool


def _shoot(flow: _Flow, x0: np.ndarray, period: float, settings: CycleSettings) -> _Shot:
    d = x0.size

    def rhs(_t, y):
        x = y[:d]
        out = flow.linearised(x)
        f, jac, fp = out[:d], out[d:d + d * d].reshape(d, d), out[d + d * d:]
        phi = y[d:d + d * d].reshape(d, d)
        w = y[d + d * d:]
        return np.concatenate((f, (jac @ phi).ravel(), jac @ w + fp))

    y0 = np.concatenate((x0, np.eye(d).ravel(), np.zeros(d)))
    nan = np.full(d, np.nan)
    if not (np.all(np.isfinite(x0)) and math.isfinite(period) and 0 < period <= 2 * settings.max_period):
        return _Shot(nan, np.full((d, d), np.nan), nan, nan, False)
    with np.errstate(all="ignore"):
        solution = solve_ivp(rhs, (0.0, period), y0, method=settings.integrator, rtol=settings.rtol,
                             atol=settings.atol)
    y = solution.y[:, -1]
    if not (solution.success and np.all(np.isfinite(y))):
        return _Shot(nan, np.full((d, d), np.nan), nan, nan, False)
    end = y[:d]
    return _Shot(end, y[d:d + d * d].reshape(d, d), y[d + d * d:], flow.linearised(end)[:d], True)


def _orbit(flow: _Flow, x0: np.ndarray, period: float, settings: CycleSettings):
    """Dense output of the bare orbit over one period (for amplitudes and winding)."""
    with np.errstate(all="ignore"):
        solution = solve_ivp(lambda _t, x: flow.field(x), (0.0, period), x0, method=settings.integrator,
                             rtol=settings.rtol, atol=settings.atol, dense_output=True)
    return solution.sol if solution.success else None


def _winding(z: np.ndarray, closest: complex) -> int:
    """Signed crossings of the ray from 0 pointing away from the orbit's closest point.

    The ray is far from where the curve passes near 0, so the sampled crossings are
    reliable even when the angle of ``z`` turns quickly there.
    """
    direction = -closest / abs(closest) if abs(closest) > 0 else 1.0
    z = np.append(z[:-1], z[0])  # closed exactly: a crossing between the last sample and the first counts once
    w = z / direction  # the ray is the positive real axis of w
    im, re = w.imag, w.real
    count = 0
    for a in range(len(w) - 1):
        if (im[a] < 0) != (im[a + 1] < 0):
            s = im[a] / (im[a] - im[a + 1])
            if re[a] + s * (re[a + 1] - re[a]) > 0:
                count += 1 if im[a + 1] > im[a] else -1
    return count


def _orbit_measures(frame: RotatingFrame, sol, period: float):
    """(min R_j, max R_j, winding per z_j, min |z_j| per z_j, mean R_j) over the orbit."""
    t = np.linspace(0.0, period, _SAMPLES + 1)
    states = sol(t).T
    radii = frame.amplitudes(states)
    minima, maxima = radii.min(axis=0), radii.max(axis=0)
    windings, closest_moduli = [], []
    for i, j in enumerate(frame.others):
        z = states[:, 1 + 2 * i] + 1j * states[:, 2 + 2 * i]
        a = int(np.argmin(np.abs(z)))
        lo, hi = t[max(a - 1, 0)], t[min(a + 1, _SAMPLES)]

        def modulus(s, i=i):
            x = sol(s)
            return math.hypot(x[1 + 2 * i], x[2 + 2 * i])

        best = minimize_scalar(modulus, bounds=(lo, hi), method="bounded", options={"xatol": 1e-9 * period})
        tmin = float(best.x) if best.fun < abs(z[a]) else float(t[a])
        xmin = sol(tmin)
        closest = complex(xmin[1 + 2 * i], xmin[2 + 2 * i])
        minima[j] = min(minima[j], abs(closest))
        closest_moduli.append(abs(closest))
        windings.append(_winding(z, closest))
    return minima, maxima, tuple(windings), tuple(closest_moduli), radii.mean(axis=0)


# ---------------------------------------------------------------------------------------
# Continuation.


@dataclass(frozen=True, slots=True, eq=False)
class _Accepted:
    """A corrected point with what the step control and the detection need."""

    z: np.ndarray
    tangent: np.ndarray
    point: CyclePoint
    tests: dict  # (kind, index) -> test value
    anchor_field: np.ndarray  # F(x0): the phase condition of the next step


class _Shooting:
    """The shooting problem in scaled unknowns z = (x0, ln(T/T_H), p/scale)."""

    def __init__(self, frame: RotatingFrame, problem: ContinuationProblem, period_unit: float,
                 settings: CycleSettings) -> None:
        self.frame, self.problem, self.unit, self.settings = frame, problem, period_unit, settings
        self.programs = _flow_programs(problem)
        self.d = problem.dimension
        self._cache: tuple[bytes, _Shot, _Flow] | None = None
        self.phase_normal = np.zeros(self.d)
        self.phase_point = np.zeros(self.d)

    def unpack(self, z: np.ndarray) -> tuple[np.ndarray, float, float]:
        return z[: self.d], float(self.unit * math.exp(z[self.d])), float(z[self.d + 1] * self.problem.scale)

    def pack(self, x: np.ndarray, period: float, value: float) -> np.ndarray:
        return np.concatenate((x, [math.log(period / self.unit), value / self.problem.scale]))

    def flow(self, value: float) -> _Flow:
        return _Flow.at(self.problem, value, self.programs)

    def shot(self, z: np.ndarray) -> tuple[_Shot, _Flow]:
        key = z.tobytes()
        if self._cache is None or self._cache[0] != key:
            x, period, value = self.unpack(z)
            flow = self.flow(value)
            self._cache = (key, _shoot(flow, x, period, self.settings), flow)
        return self._cache[1], self._cache[2]

    def residual(self, z: np.ndarray) -> np.ndarray:
        shot, _ = self.shot(z)
        x = z[: self.d]
        return np.append(shot.end - x, self.phase_normal @ (x - self.phase_point))

    def jacobian(self, z: np.ndarray, normal: np.ndarray | None = None) -> np.ndarray:
        """``[M − I, T·F(φ_T), scale·φ_p; normalᵀ, 0, 0]`` (normal: the current phase condition's)."""
        shot, _ = self.shot(z)
        _, period, _ = self.unpack(z)
        top = np.column_stack((shot.monodromy - np.eye(self.d), period * shot.field_end,
                               self.problem.scale * shot.sensitivity))
        normal = self.phase_normal if normal is None else normal
        return np.vstack((top, np.append(normal, [0.0, 0.0])))

    def admissible(self, z: np.ndarray) -> bool:
        if not np.all(np.isfinite(z)) or z[0] <= 0:
            return False
        return self.unit * math.exp(min(z[self.d], 50.0)) <= 2 * self.settings.max_period

    def correct(self, start: np.ndarray, row: np.ndarray, target: float, max_change: float = math.inf):
        return PseudoArclength().solve(
            self.residual, self.jacobian, start, row, target, tolerance=self.settings.tolerance,
            max_iterations=self.settings.max_iterations, admissible=self.admissible, max_change=max_change,
        )

    def accept(self, z: np.ndarray, previous_tangent: np.ndarray | None) -> _Accepted | None:
        """Tangent, multipliers, orbit measures and test functions at a corrected z."""
        shot, flow = self.shot(z)
        if not shot.ok:
            return None
        x, period, value = self.unpack(z)
        across = flow.field(x)
        # The tangent under the phase condition the next step uses (anchored here, across
        # the flow): tangents under different phase conditions differ by a shift along
        # the orbit, which the turn test would take for a jump.
        tangent = PseudoArclength().tangent(self.jacobian(z, across / np.linalg.norm(across)), previous_tangent)
        sol = _orbit(flow, x, period, self.settings)
        if sol is None:
            return None
        minima, maxima, winding, closest, _ = _orbit_measures(self.frame, sol, period)
        ordered, trivial, error, stability = classify_multipliers(np.linalg.eigvals(shot.monodromy),
                                                                  self.settings.stability_tolerance)
        point = CyclePoint(
            value=value, state=np.array(x), polar=self.frame.to_polar(x), period=period, multipliers=ordered,
            trivial_error=error, stability=stability, min_amplitudes=minima, max_amplitudes=maxima,
            winding=winding, frequency_difference=tuple(2 * math.pi * w / period for w in winding),
        )
        others = [m for i, m in enumerate(ordered) if i != trivial]
        tests = {(CycleKind.CYCLE_FOLD, 0): float(tangent[-1])}
        for i, (w, c) in enumerate(zip(winding, closest)):
            tests[(CycleKind.CYCLE_END, i)] = c if w == 0 else -c
        tests[(CycleKind.PERIOD_DOUBLING, 0)] = float(np.prod([1 + m for m in others]).real)
        pairs = [others[a] * others[b] - 1 for a in range(len(others)) for b in range(a + 1, len(others))]
        tests[(CycleKind.TORUS, 0)] = float(np.prod(pairs).real) if pairs else 1.0
        return _Accepted(z=np.array(z), tangent=tangent, point=point, tests=tests, anchor_field=across)

    def anchor(self, accepted: _Accepted) -> None:
        """Phase condition of the next corrections: across the flow at ``accepted``'s start."""
        self.phase_point = accepted.z[: self.d].copy()
        self.phase_normal = accepted.anchor_field / np.linalg.norm(accepted.anchor_field)


def _check_inputs(problem: Problem, polar: ContinuationProblem, hopf: SpecialPoint) -> None:
    if hopf.kind is not PointKind.HOPF:
        raise ValueError(f"a cycle branch starts at a Hopf point, got a special point of kind {hopf.kind}")
    if hopf.parameter != polar.name:
        raise ValueError(f"the Hopf point is in {hopf.parameter!r} but the problem continues {polar.name!r}")
    if polar.size != problem.network.size:
        raise ValueError(f"the continuation problem has {polar.size} oscillators, the problem {problem.network.size}")
    if len(hopf.state) != polar.dimension:
        raise ValueError(f"the Hopf state has {len(hopf.state)} components, expected {polar.dimension}")
    low, high = polar.bounds
    if not (math.isfinite(hopf.value) and low <= hopf.value <= high):
        raise ValueError(f"the Hopf value {hopf.value} is outside the bounds {polar.bounds}")
    if not np.all(np.isfinite(hopf.state)) or min(hopf.state[: polar.size]) < 0:
        raise ValueError(f"the Hopf state must be finite with non-negative amplitudes, got {hopf.state}")


def continue_cycle(
    problem: Problem,
    law: ControlLaw,
    polar: ContinuationProblem,
    hopf: SpecialPoint,
    settings: CycleSettings = CycleSettings(),
) -> CycleBranch:
    """Continue the limit cycle born at a Hopf point of a polar continuation.

    Parameters
    ----------
    problem, law
        The problem and the law the polar system was averaged from (for ``gamma`` the
        :func:`~analysis.parameters.gain_law` of the law).
    polar
        The polar continuation problem the Hopf point was found on (parameter, bounds,
        fixed values; its system's averaging method is used for the frame).
    hopf
        A special point of kind ``hopf`` of that continuation.
    settings
        Steps, tolerances, budgets.

    Returns
    -------
    CycleBranch
        In the frame turning with the oscillator of largest amplitude at the Hopf point;
        the points from the Hopf point to the end of the branch, special points located.

    Raises
    ------
    ValueError
        On a special point that is not a Hopf point of ``polar``, or mismatched inputs.
    """
    _check_inputs(problem, polar, hopf)
    polar_state = np.array(hopf.state, dtype=float)
    reference = int(np.argmax(polar_state[: polar.size]))
    frame = rotating_frame(problem, law, reference=reference, method=polar.system.method)
    framed = ContinuationProblem(system=frame.system, parameter=polar.parameter, bounds=polar.bounds,
                                 fixed=polar.fixed)
    x_h = frame.from_polar(polar_state)
    value_h = float(hopf.value)
    eigenvalues, vectors = np.linalg.eig(framed.jacobian(x_h, value_h))
    pick = int(np.argmin(np.abs(eigenvalues.real) - 1e-3 * np.abs(eigenvalues.imag)))
    omega = abs(float(eigenvalues[pick].imag))
    name = polar.name
    if not omega > 0:
        raise ValueError(f"no complex pair on the imaginary axis at the Hopf point {name} = {value_h}")
    q = vectors[:, pick] if eigenvalues[pick].imag > 0 else np.conj(vectors[:, pick])
    q = q * np.exp(-1j * math.atan2(2 * (q.real @ q.imag), q.real @ q.real - q.imag @ q.imag) / 2)
    re_q, im_q = q.real / np.linalg.norm(q.real), q.imag
    shooting = _Shooting(frame, framed, 2 * math.pi / omega, settings)

    def branch(points, specials, end: CycleEndReason, message: str) -> CycleBranch:
        return CycleBranch(parameter=name, hopf_value=value_h, reference=reference, points=tuple(points),
                           special_points=tuple(specials), ends=(CycleEndReason.HOPF, end), message=message)

    # The first cycle: amplitude fixed along Re q, phase fixed across the flow (Im q).
    shooting.phase_point, shooting.phase_normal = x_h, im_q / np.linalg.norm(im_q)
    start = shooting.pack(x_h + settings.epsilon * re_q, 2 * math.pi / omega, value_h)
    row = np.concatenate((re_q, [0.0, 0.0]))
    correction = shooting.correct(start, row, row @ start)
    first = shooting.accept(correction.z, None) if correction.converged else None
    if first is None:
        return branch([], [], CycleEndReason.START_FAILED,
                      f"{CycleEndReason.START_FAILED.message} ({name} = {value_h:.8g}, epsilon = {settings.epsilon})")
    hopf_z = shooting.pack(x_h, 2 * math.pi / omega, value_h)
    # Away from the Hopf point (the SVD's null vector has an arbitrary sign); the fold test
    # is the tangent's parameter component, so it follows the orientation.
    tangent = first.tangent if first.tangent @ (first.z - hopf_z) >= 0 else -first.tangent
    tests = {**first.tests, (CycleKind.CYCLE_FOLD, 0): float(tangent[-1])}
    current = _Accepted(z=first.z, tangent=tangent, point=first.point, tests=tests,
                        anchor_field=first.anchor_field)
    accepted = [current]
    specials: list[CycleSpecialPoint] = []
    step = settings.step
    low, high = polar.bounds
    end, message = CycleEndReason.MAX_STEPS, CycleEndReason.MAX_STEPS.message
    while True:
        if len(accepted) >= settings.max_steps:
            break
        shooting.anchor(current)
        predictor = current.z + step * current.tangent
        correction = shooting.correct(predictor, current.tangent, current.tangent @ predictor,
                                      max_change=max(4 * step, 0.05))
        candidate = shooting.accept(correction.z, current.tangent) if correction.converged else None
        if candidate is not None and candidate.tangent @ current.tangent < math.cos(settings.max_turn):
            candidate = None
        if candidate is None:
            if step <= settings.min_step:
                end = CycleEndReason.CORRECTOR_FAILED
                message = (f"{end.message}: last cycle at {name} = {current.point.value:.8g}, "
                           f"T = {current.point.period:.6g}")
                break
            step = max(step / 2, settings.min_step)
            continue
        specials += _detect(shooting, current, candidate, name, settings)
        accepted.append(candidate)
        current = candidate
        point = candidate.point
        if correction.iterations <= 3:
            step = min(step * settings.growth, settings.max_step)
        if not low <= point.value <= high:
            end, message = CycleEndReason.PARAMETER_BOUND, f"parameter bound reached at {name} = {point.value:.8g}"
            break
        if point.min_amplitudes[reference] <= settings.amplitude_floor:
            end = CycleEndReason.REFERENCE_AMPLITUDE_ZERO
            message = f"{end.message} ({name} = {point.value:.8g})"
            break
        if point.period > settings.max_period:
            end = CycleEndReason.PERIOD_DIVERGES
            special = _period_divergence(accepted, name)
            specials.append(special)
            message = special.meaning
            break
    return branch([a.point for a in accepted], specials, end, message)


def _period_divergence(accepted: Sequence[_Accepted], name: str) -> CycleSpecialPoint:
    """The end where T passes max_period; 1/T² extrapolated linearly to 0 (SNIC law T ∝ |p − p*|^−½)."""
    last = accepted[-1].point
    tail = [a.point for a in accepted[-4:]]
    values = np.array([p.value for p in tail])
    inverse = np.array([p.period ** -2 for p in tail])
    limit = math.nan
    if len(tail) >= 2 and np.ptp(values) > 0:
        slope, intercept = np.polyfit(values, inverse, 1)
        if slope != 0:
            limit = float(-intercept / slope)
    meaning = (
        f"the cycle's period diverges: T = {last.period:.6g} > max_period at {name} = {last.value:.8g}; "
        f"1/T² extrapolates to 0 at {name} ≈ {limit:.6g} (a saddle-node on the invariant circle when an "
        "equilibrium fold lies there, T ∝ |p − p*|^−½; a homoclinic orbit otherwise)"
    )
    return CycleSpecialPoint(
        kind=CycleKind.CYCLE_END, reason="period_diverges", parameter=name, value=last.value, state=last.state,
        polar=last.polar, period=last.period, multipliers=last.multipliers, located=False,
        bracket=(last.value, limit), meaning=meaning,
    )


def _detect(shooting: _Shooting, a: _Accepted, b: _Accepted, name: str,
            settings: CycleSettings) -> list[CycleSpecialPoint]:
    """Special points between two accepted points: every test function that changes sign."""
    found = []
    for key, before in a.tests.items():
        after = b.tests[key]
        if not (math.isfinite(before) and math.isfinite(after)) or (before > 0) == (after > 0):
            continue
        kind, index = key
        located = _locate(shooting, a, b, key, settings) if settings.locate else None
        where = located or (a if abs(before) < abs(after) else b)
        if kind is CycleKind.TORUS and not any(abs(m.imag) > 1e-8 and abs(abs(m) - 1.0) < 1e-3
                                               for m in where.point.multipliers):
            continue  # the product test also vanishes for a real pair with μ1·μ2 = 1: no torus there
        found.append(_special(kind, index, where, located is not None, (a.point.value, b.point.value), b, name,
                              shooting.frame))
    return sorted(found, key=lambda s: abs(s.value - a.point.value))


def _locate(shooting: _Shooting, a: _Accepted, b: _Accepted, key, settings: CycleSettings) -> _Accepted | None:
    """Illinois iteration on the arclength s along a's tangent; each iterate corrected by Newton."""
    s_low, s_high = 0.0, float(a.tangent @ (b.z - a.z))
    g_low, g_high = a.tests[key], b.tests[key]
    side = 0
    p_scale = max(abs(a.point.value), 1e-3 * shooting.problem.scale)
    previous_value = math.inf
    for _ in range(settings.max_location_iterations):
        s = s_high - g_high * (s_high - s_low) / (g_high - g_low)
        if not s_low < s < s_high and not s_high < s < s_low:
            s = 0.5 * (s_low + s_high)
        fraction = s / s_high if s_high else 0.5
        guess = a.z + fraction * (b.z - a.z)
        shooting.anchor(a)
        correction = shooting.correct(guess, a.tangent, a.tangent @ a.z + s)
        here = shooting.accept(correction.z, a.tangent) if correction.converged else None
        if here is None:
            return None  # not located: the caller reports the bracket only
        g = here.tests[key]
        if abs(here.point.value - previous_value) <= settings.location_tolerance * p_scale or g == 0:
            return here
        previous_value = here.point.value
        if (g > 0) == (g_high > 0):
            s_high, g_high = s, g
            if side == 1:
                g_low /= 2
            side = 1
        else:
            s_low, g_low = s, g
            if side == -1:
                g_high /= 2
            side = -1
    return None


def _special(kind: CycleKind, index: int, where: _Accepted, located: bool, bracket, after: _Accepted,
             name: str, frame: RotatingFrame) -> CycleSpecialPoint:
    point = where.point
    value = point.value
    if kind is CycleKind.CYCLE_END:
        j = frame.others[index]
        r = frame.reference
        if after.point.winding[index] != 0:
            shift = abs(after.point.frequency_difference[index])
            meaning = (f"the libration cycle's minimum R{j} reaches 0 at {name} = {value:.8g}: beyond it ψ "
                       f"rotates and the pair drifts (|ΔΩ| = 2π/T = {shift:.5g} at {name} = "
                       f"{after.point.value:.6g})")
        else:
            meaning = (f"the rotation cycle's R{j} passes through 0 at {name} = {value:.8g}: beyond it "
                       f"z{j} no longer winds around 0 and ψ = θ{j} − θ{r} librates (frequency-locked again)")
        reason = "amplitude_zero"
    elif kind is CycleKind.CYCLE_FOLD:
        meaning = f"fold of cycles at {name} = {value:.8g}: the branch turns back, a multiplier passes through +1"
        reason = None
    elif kind is CycleKind.PERIOD_DOUBLING:
        meaning = f"period doubling at {name} = {value:.8g}: a multiplier passes through −1"
        reason = None
    else:
        meaning = (f"torus (Neimark–Sacker) bifurcation of the cycle at {name} = {value:.8g}: a complex pair of "
                   "multipliers crosses the unit circle")
        reason = None
    return CycleSpecialPoint(
        kind=kind, reason=reason, parameter=name, value=value, state=point.state, polar=point.polar,
        period=point.period, multipliers=point.multipliers, located=located, bracket=bracket, meaning=meaning,
    )


# ---------------------------------------------------------------------------------------
# Direct integration.


def cycle_attractor(
    frame: RotatingFrame,
    problem: ContinuationProblem,
    value: float,
    start: Sequence[float],
    settings: AttractorSettings = AttractorSettings(),
) -> Attractor:
    """Integrate the frame system at one parameter value from ``start`` and classify what attracts.

    Parameters
    ----------
    frame
        The rotating frame (its reference and size name the state components).
    problem
        A continuation problem on ``frame.system`` (parameter and fixed values).
    value
        The parameter value.
    start
        Initial state in the frame.
    settings
        Transient, time budget, closure test and the shooting settings that polish a cycle.

    Returns
    -------
    Attractor
        ``collapse`` if the reference amplitude reaches the floor, ``equilibrium`` if the
        field vanishes at the end of the transient, a ``libration`` or ``rotation`` cycle
        when the return map to a section across the flow closes (polished by shooting),
        ``unsettled`` otherwise.

    Raises
    ------
    ValueError
        If ``problem`` is not on ``frame.system`` or ``start`` has the wrong shape or
        a non-positive reference amplitude.
    """
    if problem.system is not frame.system:
        raise ValueError("the continuation problem must be on the frame's system (frame.system)")
    x = np.array(start, dtype=float)
    if x.shape != (problem.dimension,) or not np.all(np.isfinite(x)) or x[0] <= 0:
        raise ValueError(f"start must be a finite frame state of {problem.dimension} components with R_ref > 0, "
                         f"got {start}")
    value = float(value)
    cycle = settings.cycle
    shooting = _Shooting(frame, problem, 1.0, cycle)
    flow = shooting.flow(value)
    others = len(frame.others)
    zeros = (0,) * others
    floor = cycle.amplitude_floor

    def result(kind, state, amplitudes, low, high, period=math.nan, winding=zeros, shift=0.0, multipliers=(),
               message=""):
        return Attractor(kind=kind, value=value, state=np.asarray(state), amplitudes=amplitudes,
                         min_amplitudes=low, max_amplitudes=high, period=period, winding=winding,
                         frequency_difference=shift, multipliers=tuple(multipliers), message=message)

    def collapse(_t, y):
        return y[0] - floor

    collapse.terminal = True

    def integrate(y0, duration, events):
        with np.errstate(all="ignore"):
            return solve_ivp(lambda _t, y: flow.field(y), (0.0, duration), y0, method=cycle.integrator,
                             rtol=1e-9, atol=1e-11, events=events)

    run = integrate(x, max(settings.transient, 1e-9), [collapse])
    if run.status == 1 or not np.all(np.isfinite(run.y[:, -1])):
        radii = frame.amplitudes(run.y[:, -1])
        return result(AttractorKind.COLLAPSE, run.y[:, -1], radii, radii, radii,
                      message=f"the reference amplitude R{frame.reference} fell to {floor}: quenched (or the "
                              "frame is singular)")
    x = run.y[:, -1]
    if np.max(np.abs(flow.field(x))) < settings.equilibrium_tolerance:
        radii = frame.amplitudes(x)
        return result(AttractorKind.EQUILIBRIUM, x, radii, radii, radii,
                      message=f"settles on an equilibrium with amplitudes {np.round(radii, 6).tolist()}")
    normal = flow.field(x)
    normal = normal / np.linalg.norm(normal)
    anchor = x.copy()

    def section(_t, y):
        return normal @ (y - anchor)

    section.direction = 1.0
    run = integrate(x, settings.max_time, [collapse, section])
    if run.t_events[0].size:
        radii = frame.amplitudes(run.y_events[0][0])
        return result(AttractorKind.COLLAPSE, run.y_events[0][0], radii, radii, radii,
                      message=f"the reference amplitude R{frame.reference} fell to {floor}")
    times, points = run.t_events[1], run.y_events[1]
    times, points = times[times > 1e-6], points[times > 1e-6]
    end = run.y[:, -1]
    if np.max(np.abs(flow.field(end))) < settings.equilibrium_tolerance:
        radii = frame.amplitudes(end)
        return result(AttractorKind.EQUILIBRIUM, end, radii, radii, radii,
                      message=f"settles on an equilibrium with amplitudes {np.round(radii, 6).tolist()}")
    if len(times) < settings.returns or np.max(np.abs(points[-1] - points[-2])) > settings.closure_tolerance:
        radii = frame.amplitudes(end)
        return result(AttractorKind.UNSETTLED, end, radii, radii, radii,
                      message=f"neither an equilibrium nor a closing return map within max_time = {settings.max_time}")
    guess_x, guess_t = points[-1], float(times[-1] - times[-2])
    shooting.unit = guess_t
    shooting.phase_point, shooting.phase_normal = guess_x, normal
    z = shooting.pack(guess_x, guess_t, value)
    row = np.zeros(z.size)
    row[-1] = 1.0
    correction = shooting.correct(z, row, z[-1])
    polished = shooting.accept(correction.z, None) if correction.converged else None
    if polished is None:
        period, multipliers, state = guess_t, (), guess_x
    else:
        period, multipliers, state = polished.point.period, polished.point.multipliers, polished.point.state
    sol = _orbit(flow, state, period, cycle)
    if sol is None:
        return result(AttractorKind.UNSETTLED, guess_x, frame.amplitudes(guess_x), frame.amplitudes(guess_x),
                      frame.amplitudes(guess_x),
                      message=f"the return map closes (T ≈ {guess_t:.6g}) but the orbit could not be integrated")
    low, high, winding, _, mean = _orbit_measures(frame, sol, period)
    shift = max(abs(w) for w in winding) * 2 * math.pi / period if winding else 0.0
    if any(winding):
        kind = AttractorKind.ROTATION
        message = f"a rotation cycle (winding {list(winding)}, T = {period:.6g}): drifting, |ΔΩ| = {shift:.6g}"
    else:
        kind = AttractorKind.LIBRATION
        message = f"a libration cycle (T = {period:.6g}): ψ oscillates without slipping, frequency-locked"
    return result(kind, state, mean, low, high, period=period, winding=winding, shift=shift,
                  multipliers=multipliers, message=message)

