"""First-order averaging of the controlled oscillator network: amplitude/phase equations.

Method (Krylov–Bogoliubov first-order averaging; Guckenheimer & Holmes, *Nonlinear
Oscillations*, §4.1; Pikovsky, Rosenblum & Kurths, *Synchronization*, §8.1; the
derivation is written out in ``docs/averaging.md``). Each oscillator is written as

    ẍ_j + ω² x_j = G_j,
    G_j = (ω² − ω_j²) x_j + α_j ẋ_j (1 − β_j x_j²) + c1 Σ_m κ_jm x_m + c2 Σ_m ε_jm ẋ_m + g_j u,

with one *reference* frequency ω for all oscillators, here the mean of the ω_j (the
parameter ``omega_ref``). With ``x_j = R_j cos φ_j``, ``ẋ_j = −ω R_j sin φ_j``,
``φ_j = ωt + θ_j`` (variation of constants), averaging over one fast period gives

    Ṙ_j = −(1/ω) ⟨G_j sin φ_j⟩,        θ̇_j = −1/(ω R_j) ⟨G_j cos φ_j⟩,

where ⟨·⟩ is the mean over the fast phase τ = ωt ∈ [0, 2π) at fixed R, θ. The averages
depend on phase differences only, so the reduced state is
``(R_0, …, R_{N−1}, ψ_1, …, ψ_{N−1})`` with ``ψ_j = θ_j − θ_0``; ``θ̇_0`` is kept as the
frequency shift: a phase-locked state oscillates at ``Ω = ω + θ̇_0``.

Assumptions: G is small against ω² x (α, the couplings, the control gains and the
detunings ω_j − ω are all small compared with ω), and all oscillators are near the
1:1 resonance with ω. The error is O(ε²) over times O(1/ε).

Two paths, one result type, :class:`AveragedSystem`:

* ``symbolic`` — when the law is a polynomial in the sensors, the integrand is a
  polynomial in cos τ and sin τ and ⟨cos^p τ sin^q τ⟩ = (p−1)!!(q−1)!!/(p+q)!! for even
  p and q (0 otherwise) closes every integral exactly.
* ``numerical`` — any other law: the integrand (and its derivatives with respect to the
  state, taken by sympy) is evaluated on M equally spaced fast phases and averaged with
  the trapezoid rule, which is spectrally accurate for smooth periodic integrands
  (Trefethen & Weideman, SIAM Review 56, 2014). M is doubled until the vector field and
  Jacobian change by less than ``quadrature_tolerance`` at probe states.

Zero amplitude is singular in polar coordinates (θ_j is undefined, θ̇_j has 1/R_j):
:meth:`AveragedSystem.vector_field` returns NaN in the rows that divide by a zero
amplitude instead of raising, and :meth:`AveragedSystem.singular_oscillators` says which.
"""

from __future__ import annotations

import enum
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import sympy

from crystalbox import ControlLaw, ExpressionError, Problem
from crystalbox.expression import symbol

from .numeric import Program, compile_expressions
from .symbolic import PreparedLaw, prepare_law, sensor_symbols

logger = logging.getLogger(__name__)

#: Amplitudes at or below this are treated as zero (phase undefined).
AMPLITUDE_FLOOR = 1e-12
#: Above this ratio of an effective rate on the orbit to ω̄ first-order averaging is only qualitative
#: (:func:`analysis.describing.orbit_validity`).
VALIDITY_RATIO = 0.1
#: Name of the reference-frequency parameter.
REFERENCE_FREQUENCY = "omega_ref"

_TAU = sympy.Symbol("tau", real=True)
_COS = sympy.Symbol("C_tau", real=True)
_SIN = sympy.Symbol("S_tau", real=True)


class AveragingMethod(enum.StrEnum):
    """How the fast-phase averages are computed."""

    AUTO = "auto"  # symbolic when the law is a polynomial in the sensors, else numerical
    SYMBOLIC = "symbolic"
    NUMERICAL = "numerical"


def amplitude_name(j: int) -> str:
    """State name of oscillator j's amplitude: ``R<j>``."""
    return f"R{j}"


def phase_name(j: int) -> str:
    """State name of the phase difference ``θ_j − θ_0``: ``psi<j>``."""
    return f"psi{j}"


def model_parameter_names(size: int) -> tuple[str, ...]:
    """Names of the model parameters kept symbolic in the averaged equations."""
    names = [f"omega{j}" for j in range(size)] + [f"alpha{j}" for j in range(size)]
    names += [f"beta{j}" for j in range(size)]
    return (*names, "c1", "c2", REFERENCE_FREQUENCY)


#: Names the analysis continues in besides the law's own constants and the model's
#: parameters (:mod:`analysis.parameters`): the coupling ``c`` (= ``c2``), ``c1``, the
#: detuning ``delta_omega``. A law constant named so would be confused with them.
CONTINUATION_NAMES = ("c", "c1", "c2", "delta_omega")


def reserved_constant_names(size: int) -> frozenset[str]:
    """Names a law constant may not have in the analysis of an ``size``-oscillator problem.

    The model's parameters, the averaged system's amplitudes, phases and time, and the
    continuation parameters (:data:`CONTINUATION_NAMES`); ``gamma`` is not among them: a
    law constant named so is the gain continued in (:func:`analysis.parameters.gain_law`).
    """
    reserved = set(model_parameter_names(size)) | {amplitude_name(j) for j in range(size)}
    reserved |= {phase_name(j) for j in range(1, size)} | {"tau", "C_tau", "S_tau"}
    return frozenset(reserved | set(CONTINUATION_NAMES))


def model_parameter_values(problem: Problem) -> dict[str, float]:
    """Values of :func:`model_parameter_names` for a problem (ω_ref = mean ω_j)."""
    network = problem.network
    values = {f"omega{j}": float(w) for j, w in enumerate(network.omega)}
    values |= {f"alpha{j}": float(a) for j, a in enumerate(network.alpha)}
    values |= {f"beta{j}": float(b) for j, b in enumerate(network.beta)}
    values |= {"c1": float(network.c1), "c2": float(network.c2)}
    values[REFERENCE_FREQUENCY] = float(np.mean(network.omega))
    return values


_LATEX_NAMES = {REFERENCE_FREQUENCY: r"\bar{\omega}"}


def latex_symbol_names(symbols: Sequence[sympy.Symbol]) -> dict[sympy.Symbol, str]:
    """LaTeX for the symbols of the averaged equations (R_{0}, \\psi_{1}, \\alpha_{0}, …)."""
    names = {}
    for s in symbols:
        if s.name in _LATEX_NAMES:
            names[s] = _LATEX_NAMES[s.name]
            continue
        head = s.name.rstrip("0123456789")
        index = s.name[len(head):]
        greek = {"omega", "alpha", "beta", "psi", "theta"}
        base = f"\\{head}" if head in greek else head
        names[s] = f"{base}_{{{index}}}" if index else base
    return names


def _number(value: float) -> sympy.Expr:
    return sympy.Integer(int(value)) if float(value).is_integer() else sympy.Float(value)


def forcing_terms(problem: Problem, law_expression: sympy.Expr) -> tuple[sympy.Expr, ...]:
    """The perturbations ``G_j`` of ``ẍ_j + ω² x_j = G_j`` as sympy expressions.

    Model parameters are the symbols of :func:`model_parameter_names`; the coupling
    matrices and the actuator are the problem's numbers; ``x<m>``, ``xdot<m>`` are the
    sensor symbols.
    """
    network = problem.network
    size = network.size
    w = symbol(REFERENCE_FREQUENCY)
    c1, c2 = symbol("c1"), symbol("c2")
    x = [symbol(f"x{m}") for m in range(size)]
    v = [symbol(f"xdot{m}") for m in range(size)]
    terms = []
    for j in range(size):
        wj, aj, bj = symbol(f"omega{j}"), symbol(f"alpha{j}"), symbol(f"beta{j}")
        g = (w**2 - wj**2) * x[j] + aj * v[j] * (1 - bj * x[j] ** 2)
        g += c1 * sum(_number(network.kappa[j][m]) * x[m] for m in range(size))
        g += c2 * sum(_number(network.epsilon[j][m]) * v[m] for m in range(size))
        g += _number(network.actuator[j]) * law_expression
        terms.append(g)
    return tuple(terms)


def _expand(expression: sympy.Expr) -> sympy.Expr:
    # power_exp=False keeps a law's gain exp(exp(k) + cos(k)) in one piece.
    return sympy.expand(expression, power_exp=False)


def _double_factorial(n: int) -> int:
    return 1 if n <= 0 else n * _double_factorial(n - 2)


def trig_monomial_mean(p: int, q: int) -> sympy.Rational:
    """⟨cos^p τ sin^q τ⟩ over one period: (p−1)!!(q−1)!!/(p+q)!! for even p, q, else 0."""
    if p % 2 or q % 2:
        return sympy.Integer(0)
    return sympy.Rational(_double_factorial(p - 1) * _double_factorial(q - 1), _double_factorial(p + q))


def polynomial_mean(expression: sympy.Expr) -> sympy.Expr:
    """Exact fast-phase mean of a polynomial in ``C_tau = cos τ`` and ``S_tau = sin τ``."""
    poly = sympy.Poly(_expand(expression), _COS, _SIN)
    return sympy.Add(*(coeff * trig_monomial_mean(p, q) for (p, q), coeff in poly.terms()))


@dataclass(frozen=True, slots=True, kw_only=True)
class AveragedSystem:
    """The reduced amplitude/phase system of a controlled network.

    State ``(R_0, …, R_{N−1}, ψ_1, …, ψ_{N−1})``, ``ψ_j = θ_j − θ_0``.

    Attributes
    ----------
    method
        ``symbolic`` or ``numerical``.
    size
        Number of oscillators N.
    state_names, parameter_names, parameter_values
        Names of the state components; names and values of the parameters that occur.
    right_hand_sides
        Symbolic: the averaged right-hand sides. Numerical: the integrands in the fast
        phase ``tau`` whose means are the right-hand sides.
    jacobian_entries
        ∂(right-hand side)/∂(state), same convention, row-major.
    frequency_shift_expression
        θ̇_0 (or its integrand); a locked state oscillates at ``omega_ref + θ̇_0``.
    origin_linearisation
        The 2N × 2N real matrix of the averaged equations linearised at zero amplitude,
        in Cartesian slow variables ``(Re A_0 … Re A_{N−1}, Im A_0 … Im A_{N−1})`` with
        ``A_j = R_j e^{iθ_j}``: polar coordinates are singular there, Cartesian ones are
        not. ``Ȧ = M A`` with ``M = D/2 − i (P + diag(ω² − ω_j²)) / (2ω)``, where ``D`` and
        ``P`` are the velocity and position coefficients of the model linearised at the
        origin (``u`` replaced by its gradient at zero state).
    quadrature_nodes
        Numerical path: number of trapezoid nodes; 0 for the symbolic path.
    """

    method: AveragingMethod
    size: int
    state_names: tuple[str, ...]
    parameter_names: tuple[str, ...]
    parameter_values: tuple[float, ...]
    right_hand_sides: tuple[sympy.Expr, ...]
    jacobian_entries: tuple[tuple[sympy.Expr, ...], ...]
    frequency_shift_expression: sympy.Expr
    origin_linearisation: tuple[tuple[sympy.Expr, ...], ...]
    quadrature_nodes: int = 0
    _programs: tuple[Program, ...] = field(init=False, repr=False, compare=False)
    _symbols: dict[str, sympy.Symbol] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        # Compiled once: the tapes are what every vector-field call runs.
        programs = (
            compile_expressions(self.right_hand_sides),
            compile_expressions([e for row in self.jacobian_entries for e in row]),
            compile_expressions([self.frequency_shift_expression]),
            compile_expressions([e for row in self.origin_linearisation for e in row]),
        )
        object.__setattr__(self, "_programs", programs)
        names = self.parameter_names + self.state_names
        object.__setattr__(self, "_symbols", {name: symbol(name) for name in names})

    @property
    def dimension(self) -> int:
        """2N − 1."""
        return len(self.state_names)

    @property
    def parameters(self) -> dict[str, float]:
        """Parameter values as a fresh dict."""
        return dict(zip(self.parameter_names, self.parameter_values))

    def _values(self, state: np.ndarray, parameters: Mapping[str, float] | None, nodes: int | None) -> dict:
        state = np.asarray(state, dtype=float)
        if state.shape != (self.dimension,):
            raise ValueError(f"state must have shape ({self.dimension},), got {state.shape}")
        values = self.parameters
        if parameters:
            unknown = sorted(set(parameters) - set(values))
            if unknown:
                raise ValueError(f"unknown parameter(s) {', '.join(unknown)}; known: {', '.join(values)}")
            values.update({name: float(v) for name, v in parameters.items()})
        symbols = self._symbols
        env = {symbols[name]: value for name, value in values.items()}
        env.update({symbols[name]: value for name, value in zip(self.state_names, state.tolist())})
        if self.method is AveragingMethod.NUMERICAL:
            m = nodes or self.quadrature_nodes
            env[_TAU] = 2.0 * np.pi * np.arange(m) / m
        return env

    def _evaluate(self, program: Program, env: dict) -> np.ndarray:
        # Division by a zero amplitude is the polar singularity, reported as NaN rows.
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            raw = program.run(env)
            if self.method is AveragingMethod.NUMERICAL:
                m = len(env[_TAU])
                raw = [np.broadcast_to(r, (m,)).mean() for r in raw]
        out = np.array([float(r) for r in raw])
        out[~np.isfinite(out)] = np.nan
        return out

    def vector_field(
        self, state: np.ndarray, parameters: Mapping[str, float] | None = None, *, nodes: int | None = None
    ) -> np.ndarray:
        """The averaged right-hand side at ``state`` (NaN in rows singular there).

        Parameters
        ----------
        state
            ``(R_0 … R_{N−1}, ψ_1 … ψ_{N−1})``.
        parameters
            Values overriding :attr:`parameter_values` by name.
        nodes
            Numerical path only: quadrature nodes instead of :attr:`quadrature_nodes`.
        """
        return self._evaluate(self._programs[0], self._values(state, parameters, nodes))

    def jacobian(
        self, state: np.ndarray, parameters: Mapping[str, float] | None = None, *, nodes: int | None = None
    ) -> np.ndarray:
        """∂(vector field)/∂(state), shape (2N−1, 2N−1), analytic (sympy derivatives)."""
        values = self._evaluate(self._programs[1], self._values(state, parameters, nodes))
        return values.reshape(self.dimension, self.dimension)

    def frequency_shift(self, state: np.ndarray, parameters: Mapping[str, float] | None = None) -> float:
        """θ̇_0 at ``state``: a locked state's frequency is ``omega_ref + θ̇_0``."""
        return float(self._evaluate(self._programs[2], self._values(state, parameters, None))[0])

    def origin_matrix(self, parameters: Mapping[str, float] | None = None) -> np.ndarray:
        """:attr:`origin_linearisation` evaluated, shape (2N, 2N)."""
        env = self._values(np.ones(self.dimension), parameters, None)
        n = 2 * self.size
        return self._evaluate(self._programs[3], env).reshape(n, n)

    def singular_oscillators(self, state: np.ndarray) -> tuple[int, ...]:
        """Oscillators whose amplitude is at most :data:`AMPLITUDE_FLOOR` (phase undefined)."""
        amplitudes = np.asarray(state, dtype=float)[: self.size]
        return tuple(int(j) for j in np.flatnonzero(np.abs(amplitudes) <= AMPLITUDE_FLOOR))

    def latex(self) -> tuple[str, ...]:
        """The equations ``\\dot{R}_{0} = …`` in LaTeX (symbolic path), else empty."""
        if self.method is not AveragingMethod.SYMBOLIC:
            return ()
        symbols = sorted(
            {s for e in self.right_hand_sides for s in e.free_symbols} | {symbol(n) for n in self.state_names},
            key=lambda s: s.name,
        )
        names = latex_symbol_names(symbols)
        lines = []
        for name, rhs in zip(self.state_names, self.right_hand_sides):
            lhs = names[symbol(name)]
            lines.append(rf"\dot{{{lhs}}} = {sympy.latex(rhs, symbol_names=names)}")
        return tuple(lines)


def _substitutions(size: int, fast: str) -> tuple[dict, list, list, list]:
    """Sensor substitutions and sin φ_j, cos φ_j for the chosen fast-phase representation."""
    w = symbol(REFERENCE_FREQUENCY)
    radii = [symbol(amplitude_name(j)) for j in range(size)]
    thetas = [sympy.Integer(0)] + [symbol(phase_name(j)) for j in range(1, size)]
    if fast == "polynomial":
        c, s = _COS, _SIN
        cos_phi = [c * sympy.cos(t) - s * sympy.sin(t) for t in thetas]
        sin_phi = [s * sympy.cos(t) + c * sympy.sin(t) for t in thetas]
    else:
        cos_phi = [sympy.cos(_TAU + t) for t in thetas]
        sin_phi = [sympy.sin(_TAU + t) for t in thetas]
    subs = {}
    for m in range(size):
        subs[symbol(f"x{m}")] = radii[m] * cos_phi[m]
        subs[symbol(f"xdot{m}")] = -w * radii[m] * sin_phi[m]
    return subs, radii, cos_phi, sin_phi


def _tidy(expression: sympy.Expr, states: Sequence[sympy.Symbol]) -> sympy.Expr:
    """Group an averaged right-hand side by its state-dependent factors.

    Each group's parameter coefficient is put over a common numeric factor, which reads
    like the textbook forms: ``R0 (α0 − c2 − k)/2 − α0 β0 R0³/8 + c2 R1 cos ψ1 / 2``.
    ``trigsimp`` first merges ``cos ψ_m cos ψ_j + sin ψ_m sin ψ_j`` into ``cos(ψ_m − ψ_j)``.
    """
    expression = _expand(expression)
    phases = [s for s in states if s.name.startswith("psi")]
    # Expanding cos(τ + ψ) leaves sin²ψ + cos²ψ; reduce every sin² to 1 − cos² so that
    # equal terms meet and cancel.
    for psi in phases:
        expression = _expand(expression.subs(sympy.sin(psi) ** 2, 1 - sympy.cos(psi) ** 2))
    if len(phases) > 1 and expression.atoms(sympy.sin, sympy.cos):
        expression = _expand(sympy.trigsimp(expression))
    groups: dict[sympy.Expr, sympy.Expr] = {}
    for term in sympy.Add.make_args(expression):
        coefficient, dependent = term.as_independent(*states, as_Add=False)
        groups[dependent] = groups.get(dependent, sympy.Integer(0)) + coefficient
    return sympy.Add(*(sympy.factor_terms(sympy.together(c)) * d for d, c in groups.items() if c != 0))


def average(
    problem: Problem,
    law: ControlLaw | PreparedLaw,
    *,
    method: AveragingMethod = AveragingMethod.AUTO,
    quadrature_tolerance: float = 1e-12,
    max_quadrature_nodes: int = 8192,
) -> AveragedSystem:
    """Derive the first-order averaged amplitude/phase equations of a controlled network.

    Parameters
    ----------
    problem
        The network (parameters become named symbols, their values the defaults).
    law
        The control law, or a :class:`~analysis.symbolic.PreparedLaw` of it.
    method
        ``auto`` (symbolic for polynomial laws), ``symbolic`` or ``numerical``.
    quadrature_tolerance, max_quadrature_nodes
        Numerical path: nodes are doubled from 32 until the vector field and Jacobian at
        probe states change by less than the tolerance (absolute, on values scaled by
        ``1 + |value|``), or the maximum is reached (logged as a warning).

    Returns
    -------
    AveragedSystem

    Raises
    ------
    ExpressionError
        If ``symbolic`` is requested for a law that is not a polynomial in the sensors,
        or a law constant shadows a model parameter name.
    """
    prepared = law if isinstance(law, PreparedLaw) else prepare_law(law, problem)
    size = problem.network.size
    expression = prepared.expression
    sensors = sensor_symbols(expression)
    reserved = reserved_constant_names(size)
    clash = sorted(name for name, _ in prepared.law.constants if name in reserved)
    if clash:
        raise ExpressionError(f"law constant(s) {', '.join(clash)} clash with names of the averaged model or of its "
                              f"continuation parameters ({', '.join(CONTINUATION_NAMES)}); rename the constant")
    polynomial = not sensors or expression.is_polynomial(*sensors)
    if method is AveragingMethod.AUTO:
        method = AveragingMethod.SYMBOLIC if polynomial else AveragingMethod.NUMERICAL
    if method is AveragingMethod.SYMBOLIC and not polynomial:
        raise ExpressionError(
            f"symbolic averaging needs a polynomial in the sensors; {prepared.folded} is not (use numerical)"
        )
    fast = "polynomial" if method is AveragingMethod.SYMBOLIC else "trigonometric"
    subs, radii, cos_phi, sin_phi = _substitutions(size, fast)
    w = symbol(REFERENCE_FREQUENCY)
    forcing = [g.xreplace(subs) for g in forcing_terms(problem, expression)]
    amplitude_rates = [-forcing[j] * sin_phi[j] / w for j in range(size)]
    phase_rates = [-forcing[j] * cos_phi[j] / (w * radii[j]) for j in range(size)]
    if method is AveragingMethod.SYMBOLIC:
        state_symbols = radii + [symbol(phase_name(j)) for j in range(1, size)]
        amplitude_rates = [_tidy(polynomial_mean(e), state_symbols) for e in amplitude_rates]
        # The mean is taken of ⟨G cos φ⟩ (a polynomial) before dividing by R_j.
        phase_rates = [
            _tidy(polynomial_mean(-forcing[j] * cos_phi[j]) / (w * radii[j]), state_symbols) for j in range(size)
        ]
    psi_rates = [phase_rates[j] - phase_rates[0] for j in range(1, size)]
    if method is AveragingMethod.SYMBOLIC:
        psi_rates = [_tidy(e, state_symbols) for e in psi_rates]
        phase_rates[0] = _tidy(phase_rates[0], state_symbols)
    rhs = tuple(amplitude_rates + psi_rates)
    state_names = tuple(amplitude_name(j) for j in range(size)) + tuple(phase_name(j) for j in range(1, size))
    state_symbols = [symbol(n) for n in state_names]
    jac = tuple(tuple(sympy.diff(e, s) for s in state_symbols) for e in rhs)
    origin = origin_linearisation(problem, expression)
    values = model_parameter_values(problem) | prepared.law.constant_values
    used = sorted(
        {s.name for e in (*rhs, phase_rates[0], *(x for row in origin for x in row)) for s in e.free_symbols}
        - set(state_names)
        - {"tau"}
    )
    system = AveragedSystem(
        method=method,
        size=size,
        state_names=state_names,
        parameter_names=tuple(used),
        parameter_values=tuple(values[name] for name in used),
        right_hand_sides=rhs,
        jacobian_entries=jac,
        frequency_shift_expression=phase_rates[0],
        origin_linearisation=origin,
    )
    if method is AveragingMethod.NUMERICAL:
        system = with_converged_quadrature(system, probe_states(system, problem), quadrature_tolerance,
                                           max_quadrature_nodes)
    logger.debug("averaged %s (%s): %s", prepared.folded, method, rhs)
    return system


def origin_linearisation(problem: Problem, law_expression: sympy.Expr) -> tuple[tuple[sympy.Expr, ...], ...]:
    """The averaged system linearised at zero amplitude, in Cartesian slow variables.

    With ``A_j = R_j e^{iθ_j}`` a term ``D_jm ẋ_m`` of ``G_j`` averages to ``D_jm A_m / 2``
    and a term ``P_jm x_m`` to ``−i P_jm A_m / (2ω)`` (docs/averaging.md), so
    ``Ȧ = M A`` with ``M = D/2 − i (P + diag(ω² − ω_j²)) / (2ω)``. The law enters through
    its gradient at the zero state; a constant part of ``u`` averages out.

    Returns
    -------
    tuple of tuple of sympy.Expr
        ``[[Re M, −Im M], [Im M, Re M]]`` acting on ``(Re A, Im A)``.
    """
    network = problem.network
    size = network.size
    w = symbol(REFERENCE_FREQUENCY)
    zero = {symbol(f"x{m}"): 0 for m in range(size)} | {symbol(f"xdot{m}"): 0 for m in range(size)}
    forcing = forcing_terms(problem, law_expression)
    real = [[sympy.Integer(0)] * size for _ in range(size)]
    imag = [[sympy.Integer(0)] * size for _ in range(size)]
    for j in range(size):
        for m in range(size):
            velocity = sympy.diff(forcing[j], symbol(f"xdot{m}")).xreplace(zero)
            position = sympy.diff(forcing[j], symbol(f"x{m}")).xreplace(zero)
            # forcing_terms already holds (ω² − ω_j²) x_j, so P here includes the detuning.
            real[j][m] = sympy.simplify(velocity / 2)
            imag[j][m] = sympy.simplify(-position / (2 * w))
    top = [tuple(real[j]) + tuple(-x for x in imag[j]) for j in range(size)]
    bottom = [tuple(imag[j]) + tuple(real[j]) for j in range(size)]
    return tuple(top + bottom)


def probe_states(system: AveragedSystem, problem: Problem) -> list[np.ndarray]:
    """States at which quadrature convergence is checked: amplitudes 0.5, 1 and 1.5 × 2/√β."""
    base = 2.0 / np.sqrt(np.asarray(problem.network.beta, dtype=float))
    states = []
    for scale, phase in ((1.0, 0.3), (0.5, 2.0), (1.5, -1.0)):
        states.append(np.concatenate((scale * base, np.full(system.size - 1, phase))))
    return states


def with_converged_quadrature(
    system: AveragedSystem, probes: Sequence[np.ndarray], tolerance: float, max_nodes: int
) -> AveragedSystem:
    """``system`` with its trapezoid node count doubled from 32 until converged at ``probes``.

    Converged: the vector field and the Jacobian at every probe state change by less than
    ``tolerance`` (on values scaled by ``1 + |value|``); at ``max_nodes`` a warning is logged.
    """

    def sample(nodes: int) -> np.ndarray:
        parts = []
        for state in probes:
            parts.append(system.vector_field(state, nodes=nodes))
            parts.append(system.jacobian(state, nodes=nodes).ravel())
        return np.concatenate(parts)

    nodes = 32
    previous = sample(nodes)
    while nodes < max_nodes:
        current = sample(2 * nodes)
        nodes *= 2
        change = np.abs(current - previous) / (1.0 + np.abs(current))
        if np.all(change <= tolerance):
            break
        previous = current
    else:
        logger.warning(
            "fast-phase quadrature did not converge to %.1e with %d nodes; the law oscillates too fast", tolerance, nodes
        )
    return replace(system, quadrature_nodes=nodes)


def reduced_trajectory_start(problem: Problem) -> np.ndarray:
    """The reduced state matching the network's initial condition.

    ``R_j = sqrt(x_j² + (ẋ_j/ω)²)`` and ``θ_j = atan2(−ẋ_j/ω, x_j)`` at t = t_start with
    ω = ω_ref (so that ``x_j = R_j cos(ω t_start + θ_j)`` with the phase measured from
    t_start).
    """
    network = problem.network
    w = float(np.mean(network.omega))
    x = np.asarray(network.x_initial, dtype=float)
    v = np.asarray(network.xdot_initial, dtype=float)
    radii = np.hypot(x, v / w)
    theta = np.arctan2(-v / w, x)
    psi = [math.remainder(t - theta[0], 2 * math.pi) for t in theta[1:]]
    return np.concatenate((radii, psi))
