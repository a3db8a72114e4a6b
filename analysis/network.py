"""Averaging at N: the complex-amplitude equations of a network under a linear law.

:func:`analysis.average` derives the reduced system symbolically; its cost grows steeply
with N (trigonometric simplification of every right-hand side and (2N−1)² symbolic
derivatives: for ``u = k·Xdot`` on a global network 0.7 s at N = 2, 3.8 s at N = 3,
8.9 s at N = 4, more than 300 s at N = 10; its quadrature path 5 s at N = 10 and 68 s at
N = 30, on the shared 2-core machine, ``benchmarks/averaging_network.py``). For a law that
is *linear* in the sensors — in particular linear mean-field feedback ``u = k Xdot`` — the
averaged equations have a closed form that costs O(N²) numbers to build (0.19 s at
N = 100, most of it sympy reading the law; 16 µs a vector-field call), and this module
uses it.

Derivation (first-order averaging, as in ``docs/averaging.md``). Write
``x_j = Re(A_j e^{iωt})`` and ``ẋ_j = Re(iω A_j e^{iωt})`` with the complex amplitude
``A_j = R_j e^{iθ_j}`` and the reference frequency ω = mean ω_j. The exact slow equations
``Ṙ_j = −(1/ω) G_j sin φ_j``, ``R_j θ̇_j = −(1/ω) G_j cos φ_j`` combine into
``Ȧ_j = −(i/ω) G_j e^{−iτ}`` (τ = ωt), and averaging over τ uses
``⟨x_m e^{−iτ}⟩ = A_m/2``, ``⟨ẋ_m e^{−iτ}⟩ = iω A_m/2`` and
``⟨x_j² ẋ_j e^{−iτ}⟩ = iω |A_j|² A_j / 8``. With the effective linear coefficients of the
controlled model (:class:`analysis.symbolic.LinearCoefficients`:
``D = diag(α) + c2 ε + g qᵀ``, ``P = c1 κ + g pᵀ`` for ``u = u0 + pᵀx + qᵀẋ``)::

    Ȧ_j = Σ_m M_jm A_m − (α_j β_j / 8) |A_j|² A_j,
    M = D/2 − i (P + diag(ω² − ω_j²)) / (2ω).

Written out for one oscillator this is
``Ȧ_j = (α_j/2) A_j (1 − β_j |A_j|²/4) + i (ω_j² − ω²)/(2ω) A_j + (coupling and
control, linear in A)``; a constant ``u0`` averages out. For global diffusive coupling
``ε = 𝟙𝟙ᵀ/N − I`` and ``u = k Xdot`` with the global actuator, the coupling and control
terms are ``(c2/2)(Z − A_j) + (k/2) Z`` with the mean field ``Z = mean_m A_m``: the
feedback only shifts the strength of the global coupling, from ``c2`` to ``c2 + k``; in
phase terms Kuramoto's model with ``K = (c2 + k)/2``, so the feedback desynchronises once
K falls below Kuramoto's threshold (``4γ/π`` for detunings uniform on ±γ). Note the sign
of the detuning term: an oscillator faster than ω has θ̇_j > 0 (``+i(ω_j² − ω²)/(2ω)``).
If ``c2 > α`` and ``k < −α`` every mode is damped (amplitude death), and r is undefined:
:class:`PredictionStatus` says so.

The Kuramoto order parameter predicted by the averaged system is
``r = |mean_j e^{iθ_j}| = |mean_j A_j / |A_j||``: the phases of the full system are
``φ_j = ωt + θ_j`` up to O(ε) corrections, and r does not depend on the common ωt.

Assumptions: those of first-order averaging — α, couplings, gains and detunings small
against ω; the error is O(ε) over times O(1/ε). Measured on the 100-oscillator preset
(α = 0.5, c2 = 0.15; ``benchmarks/averaging_network.py``): the mean r agrees within 0.01
for every gain away from the sync–desync transition, k from −50 to +10 — far outside the
assumptions, because under mean-field feedback r only depends on whether the mean-field
mode is damped (Z → 0, the feedback then vanishes) or pumped (r → 1). Near the transition
(k ≈ −0.06 … −0.1) the error grows to 0.02–0.13 in the preset's 300-unit window, where
slow transients dominate (0.004–0.05 over 1500 units). What first-order averaging does
get wrong at large gains is the frequency of the collective rhythm: it predicts
ω + O(detuning) whatever k, while the full system slows to 0.95, 0.77, 0.51, 0.32 for
k = 0.5, 2, 5, 10 (relaxation oscillations), and amplitudes drift by 1–2 %.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import sympy
from scipy.integrate import solve_ivp

from crystalbox import ControlLaw, ExpressionError, Primitives, Problem, make_law, simulate, to_sympy
from crystalbox.frequency import amplitudes, kuramoto_order_parameter
from crystalbox.simulation import Trajectory

from .symbolic import PreparedLaw, expand_mean_fields, fold_constants, sensor_symbols


@dataclass(frozen=True, slots=True, kw_only=True)
class AmplitudeEquations:
    """``Ȧ_j = Σ_m M_jm A_m − c_j |A_j|² A_j`` for the complex amplitudes ``A_j``.

    Attributes
    ----------
    size
        Number of oscillators N.
    omega_ref
        Reference frequency ω (mean of the ω_j): the frame rotates at ω.
    linear
        The complex N × N matrix M (read-only).
    cubic
        ``c_j = α_j β_j / 8`` (read-only).
    """

    size: int
    omega_ref: float
    linear: np.ndarray
    cubic: np.ndarray
    _real_linear: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        # The real 2N × 2N form is what every call multiplies by: a complex matrix-vector
        # product goes through threaded BLAS (zgemv), which on a loaded machine cost
        # 1 ms at N = 100 where the real product costs 40 µs.
        m = self.linear
        real = np.block([[m.real, -m.imag], [m.imag, m.real]])
        real.setflags(write=False)
        object.__setattr__(self, "_real_linear", real)

    def real_vector_field(self, y: np.ndarray) -> np.ndarray:
        """``(Re Ȧ, Im Ȧ)`` at ``y = (Re A, Im A)`` of length 2N, a new array."""
        n = self.size
        y = np.asarray(y, dtype=float)
        a, b = y[:n], y[n:]
        cubic = self.cubic * (a * a + b * b)
        out = self._real_linear @ y
        out[:n] -= cubic * a
        out[n:] -= cubic * b
        return out

    def derivative(self, amplitudes: np.ndarray) -> np.ndarray:
        """``Ȧ`` at complex amplitudes ``A`` (shape (N,)), a new array."""
        a = np.asarray(amplitudes, dtype=complex)
        rate = self.real_vector_field(np.concatenate((a.real, a.imag)))
        return rate[: self.size] + 1j * rate[self.size :]

    def real_jacobian(self, y: np.ndarray) -> np.ndarray:
        """∂(real vector field)/∂y, shape (2N, 2N), analytic."""
        n = self.size
        a, b = y[:n], y[n:]
        jac = self._real_linear.copy()
        index = np.arange(n)
        # d(|A|² A)/d(a, b) = [[3a² + b², 2ab], [2ab, a² + 3b²]] per oscillator.
        jac[index, index] -= self.cubic * (3 * a**2 + b**2)
        jac[index, n + index] -= self.cubic * 2 * a * b
        jac[n + index, index] -= self.cubic * 2 * a * b
        jac[n + index, n + index] -= self.cubic * (a**2 + 3 * b**2)
        return jac

    def polar_vector_field(self, state: np.ndarray) -> np.ndarray:
        """The right-hand side in the reduced state of :func:`analysis.average`.

        ``state = (R_0 … R_{N−1}, ψ_1 … ψ_{N−1})`` with θ_0 = 0; ``Ṙ_j = Re(Ȧ_j e^{−iθ_j})``,
        ``θ̇_j = Im(Ȧ_j e^{−iθ_j}) / R_j`` and ``ψ̇_j = θ̇_j − θ̇_0``.
        """
        radii, theta = _polar(state, self.size)
        rotated = self.derivative(radii * np.exp(1j * theta)) * np.exp(-1j * theta)
        theta_rate = rotated.imag / radii
        return np.concatenate((rotated.real, theta_rate[1:] - theta_rate[0]))

    def frequency_shift(self, state: np.ndarray) -> float:
        """θ̇_0 at a reduced state; a locked state oscillates at ``omega_ref + θ̇_0``."""
        radii, theta = _polar(state, self.size)
        return float((self.derivative(radii * np.exp(1j * theta))[0] * np.exp(-1j * theta[0])).imag / radii[0])


def _polar(state: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    state = np.asarray(state, dtype=float)
    if state.shape != (2 * size - 1,):
        raise ValueError(f"state must have shape ({2 * size - 1},), got {state.shape}")
    return state[:size], np.concatenate(([0.0], state[size:]))


def linear_gains(law: ControlLaw, problem: Problem) -> tuple[np.ndarray, np.ndarray] | None:
    """``(p, q)`` with ``u = u0 + pᵀx + qᵀẋ`` if the law is linear in the states, else None.

    Mean-field sensors are expanded first. Method: constants substituted and folded, one
    ``expand``, then each term read as coefficient × (one state or nothing). This is O(N)
    where :func:`analysis.prepare_law` (``simplify`` and one derivative per sensor) takes
    seconds at N = 100; the two agree (tested).
    """
    size = problem.network.size
    written = fold_constants(to_sympy(law, substitute_constants=True))
    # Decide linearity on the law as written: expanding sin(X) into 100 states first takes minutes.
    readings = tuple(sorted(written.free_symbols, key=str))  # constants are substituted: sensors only
    if readings and not (written.is_polynomial(*readings) and sympy.Poly(written, *readings).total_degree() <= 1):
        return None
    expression = expand_mean_fields(written, problem.network, problem.primitives.sensors)
    expression = sympy.expand(fold_constants(expression), power_exp=False)
    sensors = set(sensor_symbols(expression))
    p = np.zeros(size)
    q = np.zeros(size)
    for term in sympy.Add.make_args(expression):
        coefficient, dependent = term.as_independent(*sensors, as_Add=False)
        if term.is_zero or dependent == 1:  # a constant offset averages out
            continue
        if dependent not in sensors or coefficient.free_symbols:
            return None
        name = dependent.name
        target, index = (q, int(name[4:])) if name.startswith("xdot") else (p, int(name[1:]))
        if index >= size:
            raise ExpressionError(f"the law reads {name}, but the network has {size} oscillators")
        target[index] += float(coefficient)
    return p, q


def amplitude_equations(problem: Problem, law: ControlLaw | PreparedLaw) -> AmplitudeEquations:
    """The closed-form averaged equations of a network under a linear law.

    Parameters
    ----------
    problem
        The network (any coupling matrices and actuator).
    law
        A law that is linear (or constant, or zero) in the sensors, mean fields included;
        a :class:`~analysis.symbolic.PreparedLaw` supplies its linear coefficients.

    Returns
    -------
    AmplitudeEquations

    Raises
    ------
    ExpressionError
        If the law is not linear in the sensors (use :func:`analysis.average`), or reads
        an oscillator the network lacks.
    """
    network = problem.network
    if isinstance(law, PreparedLaw):
        if law.coefficients is None:
            raise ExpressionError(
                f"the closed-form amplitude equations need a linear law; {law.folded} is {law.kind} "
                "(use analysis.average)"
            )
        velocity = np.asarray(law.coefficients.velocity, dtype=float)
        position = np.asarray(law.coefficients.position, dtype=float)
    else:
        gains = linear_gains(law, problem)
        if gains is None:
            raise ExpressionError(
                f"the closed-form amplitude equations need a linear law; {law} is not (use analysis.average)"
            )
        g = np.asarray(network.actuator, dtype=float)
        velocity = np.diag(np.asarray(network.alpha, dtype=float)) + network.c2 * np.asarray(network.epsilon)
        velocity = velocity + np.outer(g, gains[1])
        position = network.c1 * np.asarray(network.kappa, dtype=float) + np.outer(g, gains[0])
    omega = np.asarray(network.omega, dtype=float)
    w = float(np.mean(omega))
    linear = velocity / 2 - 1j * (position + np.diag(w**2 - omega**2)) / (2 * w)
    cubic = np.asarray(network.alpha, dtype=float) * np.asarray(network.beta, dtype=float) / 8
    for value in (linear, cubic):
        value.setflags(write=False)
    return AmplitudeEquations(size=network.size, omega_ref=w, linear=linear, cubic=cubic)


def initial_amplitudes(problem: Problem) -> np.ndarray:
    """``A_j = x_j(t0) − i ẋ_j(t0)/ω``, so that ``x_j = Re(A_j e^{iω(t − t0)})`` at t0."""
    network = problem.network
    w = float(np.mean(network.omega))
    return np.asarray(network.x_initial, dtype=float) - 1j * np.asarray(network.xdot_initial, dtype=float) / w


def order_parameter(amplitudes: np.ndarray) -> np.ndarray:
    """``r = |mean_j A_j/|A_j||`` along the last axis (NaN where an amplitude is zero)."""
    a = np.asarray(amplitudes, dtype=complex)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.abs(np.mean(a / np.abs(a), axis=-1))


class PredictionStatus(enum.Enum):
    """How a prediction of r ended. ``value`` is the code, ``message`` says more."""

    SUCCESS = ("success", "integrated the averaged system over the window")
    INTEGRATION_FAILED = ("integration_failed", "the averaged system could not be integrated over the window")
    AMPLITUDE_COLLAPSE = (
        "amplitude_collapse",
        "an amplitude fell below the floor: its phase, and so r, is undefined (the law quenches oscillators)",
    )

    def __init__(self, code: str, message: str) -> None:
        self.code = code
        self.message = message

    @property
    def ok(self) -> bool:
        return self is PredictionStatus.SUCCESS


@dataclass(frozen=True, slots=True, kw_only=True)
class OrderParameterSettings:
    """Window and tolerances of the r prediction and its simulated counterpart.

    Parameters
    ----------
    transient_fraction
        Leading fraction of the problem's time window left out of both means of r.
    window_samples
        Samples of the averaged trajectory in the kept window.
    rtol, atol
        Tolerances of the averaged integration (DOP853).
    amplitude_floor
        An amplitude below this (relative to ``2/√β_j``) at the end counts as collapsed.
    """

    transient_fraction: float = 0.5
    window_samples: int = 2001
    rtol: float = 1e-8
    atol: float = 1e-10
    amplitude_floor: float = 1e-3

    def __post_init__(self) -> None:
        if not 0.0 <= self.transient_fraction < 1.0:
            raise ValueError(f"transient_fraction must be in [0, 1), got {self.transient_fraction}")
        if self.window_samples < 2:
            raise ValueError(f"window_samples must be >= 2, got {self.window_samples}")


@dataclass(frozen=True, slots=True, kw_only=True)
class OrderParameterPrediction:
    """r(t) of the averaged system over the kept window, and its summary.

    ``final_frequencies`` are ``ω + θ̇_j`` at the end of the window: for a locked
    population all equal, the frequency of the collective rhythm (NaN unless success).
    """

    status: PredictionStatus
    t: np.ndarray
    r: np.ndarray
    mean_r: float
    final_r: float
    final_amplitudes: tuple[float, ...]
    final_frequencies: tuple[float, ...]


def predict_order_parameter(
    equations: AmplitudeEquations,
    start: np.ndarray,
    t_span: tuple[float, float],
    settings: OrderParameterSettings = OrderParameterSettings(),
    *,
    beta: np.ndarray | None = None,
) -> OrderParameterPrediction:
    """Integrate the amplitude equations and measure r over the window after the transient.

    Method: DOP853 (order 8) on the real form ``(Re A, Im A)``: Cartesian amplitudes have
    no singularity at R = 0, where polar coordinates have one.

    Parameters
    ----------
    equations
        From :func:`amplitude_equations`.
    start
        Complex amplitudes at ``t_span[0]`` (:func:`initial_amplitudes`).
    t_span
        The window, as the full simulation's.
    settings
        Transient fraction, sampling, tolerances, amplitude floor.
    beta
        ``β_j`` for the amplitude floor (default 1).
    """
    n = equations.size
    t0, t1 = t_span
    t_window = np.linspace(t0 + settings.transient_fraction * (t1 - t0), t1, settings.window_samples)
    y0 = np.concatenate((np.real(start), np.imag(start))).astype(float)
    solution = solve_ivp(
        lambda t, y: equations.real_vector_field(y), (t0, t1), y0, method="DOP853", t_eval=t_window,
        rtol=settings.rtol, atol=settings.atol,
    )
    if not solution.success:
        nan = np.full(len(t_window), np.nan)
        return OrderParameterPrediction(status=PredictionStatus.INTEGRATION_FAILED, t=t_window, r=nan,
                                        mean_r=math.nan, final_r=math.nan, final_amplitudes=(math.nan,) * n,
                                        final_frequencies=(math.nan,) * n)
    trajectory = (solution.y[:n] + 1j * solution.y[n:]).T
    final = np.abs(trajectory[-1])
    scale = 2.0 / np.sqrt(np.ones(n) if beta is None else np.asarray(beta, dtype=float))
    if np.any(final < settings.amplitude_floor * scale):
        nan = np.full(len(t_window), np.nan)
        return OrderParameterPrediction(status=PredictionStatus.AMPLITUDE_COLLAPSE, t=t_window, r=nan,
                                        mean_r=math.nan, final_r=math.nan,
                                        final_amplitudes=tuple(float(v) for v in final),
                                        final_frequencies=(math.nan,) * n)
    r = order_parameter(trajectory)
    r.setflags(write=False)
    # θ̇_j = Im(Ȧ_j / A_j): the phase velocity of A_j = R_j e^{iθ_j} in the frame rotating at ω.
    frequencies = equations.omega_ref + (equations.derivative(trajectory[-1]) / trajectory[-1]).imag
    return OrderParameterPrediction(status=PredictionStatus.SUCCESS, t=t_window, r=r, mean_r=float(r.mean()),
                                    final_r=float(r[-1]), final_amplitudes=tuple(float(v) for v in final),
                                    final_frequencies=tuple(float(v) for v in frequencies))


def simulated_order_parameter(trajectory: Trajectory, transient_fraction: float) -> float:
    """Mean Kuramoto r of a full trajectory over the window after the transient.

    The phases are those of the Hilbert transform of ``x_j − mean`` over the kept window
    (:func:`crystalbox.frequency.kuramoto_order_parameter`). NaN for a failed trajectory.
    """
    if not trajectory.status.ok:
        return math.nan
    start = int(transient_fraction * len(trajectory.t))
    return float(np.mean(kuramoto_order_parameter(trajectory.x[start:])))


@dataclass(frozen=True, slots=True, kw_only=True)
class OrderParameterComparison:
    """Averaged prediction of r against the full simulation, for one law."""

    law: ControlLaw
    predicted: OrderParameterPrediction
    simulated_mean_r: float
    simulated_amplitudes: tuple[float, ...]
    simulation_status: str

    @property
    def difference(self) -> float:
        """``predicted mean r − simulated mean r`` (NaN if either failed)."""
        return self.predicted.mean_r - self.simulated_mean_r

    @property
    def amplitude_error(self) -> float:
        """Largest relative difference of the predicted final and the simulated amplitudes.

        A sharper test of the averaging than r: r only needs the phases right.
        """
        predicted = np.asarray(self.predicted.final_amplitudes)
        simulated = np.asarray(self.simulated_amplitudes)
        with np.errstate(divide="ignore", invalid="ignore"):
            return float(np.max(np.abs(predicted - simulated) / simulated))


def compare_order_parameter(
    problem: Problem,
    law: ControlLaw,
    settings: OrderParameterSettings = OrderParameterSettings(),
    *,
    trajectory_function: Callable[[ControlLaw], Trajectory] | None = None,
) -> OrderParameterComparison:
    """Predict r by averaging and measure it in the full network over the same window.

    Parameters
    ----------
    problem
        The network and its simulation window (``problem.simulation``).
    law
        A linear law (mean-field feedback, for instance).
    settings
        Transient fraction and tolerances, shared by both sides.
    trajectory_function
        ``law -> Trajectory`` of the full system; default the reference
        :func:`crystalbox.simulate` (workers pass their compiled kernel's).

    Raises
    ------
    ExpressionError
        If the law is not linear in the sensors.
    """
    equations = amplitude_equations(problem, law)
    window = (problem.simulation.t_start, problem.simulation.t_end)
    predicted = predict_order_parameter(equations, initial_amplitudes(problem), window, settings,
                                        beta=np.asarray(problem.network.beta, dtype=float))
    if trajectory_function is None:
        trajectory = simulate(problem.network, law, problem.primitives.sensors, problem.simulation)
    else:
        trajectory = trajectory_function(law)
    return OrderParameterComparison(
        law=law,
        predicted=predicted,
        simulated_mean_r=simulated_order_parameter(trajectory, settings.transient_fraction),
        simulated_amplitudes=tuple(float(a) for a in amplitudes(trajectory.x)) if trajectory.status.ok
        else (math.nan,) * problem.network.size,
        simulation_status=trajectory.status.code,
    )


def _sum_tokens(names: list[str]) -> list[str | float]:
    # A balanced tree: a chain of 100 additions would pass the height limit of a law.
    if len(names) == 1:
        return [names[0]]
    half = len(names) // 2
    return ["add", *_sum_tokens(names[:half]), *_sum_tokens(names[half:])]


def mean_field_law(
    primitives: Primitives, size: int, gain: float, *, component: str = "xdot", constant: str = "k"
) -> ControlLaw:
    """``u = k · Xdot`` (or ``k · X``) for a network of ``size`` oscillators.

    Written with the mean-field sensor when the primitive set has it, else as
    ``k · (1/N) · Σ_j xdot<j>`` (a balanced sum); both average to the same equations.

    Raises
    ------
    ExpressionError
        If the primitive set has neither the mean field nor every per-oscillator sensor,
        or not the constant and ``add``/``mul``.
    """
    if component not in ("x", "xdot"):
        raise ValueError(f"component must be 'x' or 'xdot', got {component!r}")
    mean_field = "X" if component == "x" else "Xdot"
    if mean_field in primitives.sensors:
        tokens: list[str | float] = ["mul", constant, mean_field]
    else:
        names = [f"{component}{j}" for j in range(size)]
        missing = [n for n in names if n not in primitives.sensors]
        if missing:
            raise ExpressionError(f"a mean-field law needs {mean_field} or every {component}<j>; missing {missing[:3]}")
        tokens = ["mul", constant, "mul", 1.0 / size, *_sum_tokens(names)]
    return make_law(tokens, {constant: gain}, primitives=primitives)
