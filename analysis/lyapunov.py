"""The first Lyapunov coefficient of a Hopf point: super- or subcritical, and the cycle born there.

At a Hopf point ``x*`` of ``ẋ = F(x)`` the Jacobian ``A = F_x(x*)`` has a simple pair
``±iω``; the sign of the first Lyapunov coefficient ``l1`` says whether the limit cycle
born there is stable and exists on the side where the equilibrium is unstable
(``l1 < 0``, *supercritical*) or unstable and exists on the side where the equilibrium
is stable (``l1 > 0``, *subcritical*).

Method (Kuznetsov, *Elements of Applied Bifurcation Theory*, 3rd ed., §3.5 and §5.4,
eq. (3.20)–(3.21) and (5.39)): with ``A q = iω q``, ``Aᵀ p = −iω p``, ``⟨p, q⟩ = 1``,
``⟨q, q⟩ = 1`` (``⟨u, v⟩ = ūᵀ v``) and the multilinear forms of the Taylor expansion
``F(x* + y) = A y + B(y, y)/2 + C(y, y, y)/6 + O(|y|⁴)``,

    l1 = 1/(2ω) Re[⟨p, C(q, q, q̄)⟩ − 2⟨p, B(q, A⁻¹ B(q, q̄))⟩ + ⟨p, B(q̄, (2iω I − A)⁻¹ B(q, q))⟩].

B and C come from central differences of the Jacobian (one derivative fewer than
differencing ``F``): ``B(u, v) = (J(x* + h u) − J(x* − h u)) v / (2h)`` and
``C(u, u, v)`` from the second central difference of J; complex arguments are split into
real and imaginary parts (both forms are multilinear). Each direction is normalised so
that every evaluation point is at distance ``h`` from ``x*``. The truncation error is
O(h²) and the roundoff O(ε/h²), so the default ``h = ε^{1/4} max(1, |x*|_∞)`` balances
them; the result's ``error`` is the difference between the values at ``h`` and ``2h``
(about three times the truncation error of the value at ``h``) plus the roundoff bound.

Convention of the cycle (the normal form in Kuznetsov's scaling): near the Hopf point
``x(t) ≈ x*(p) + z q + z̄ q̄ = x*(p) + 2 Re(z q)`` with ``ż = λ(p) z + c1 |z|² z`` and
``Re c1 = ω l1``; hence ``ṙ = σ δ r + ω l1 r³`` for ``r = |z|``, ``σ = d Re λ / dp``,
``δ = p − p*``, and the cycle has

    r = √(−σ δ / (ω l1)),   period 2π/ω + O(δ),

so the Fourier coefficient of ``x(t)`` at the cycle's frequency is the vector ``r q``
(Euclidean norm ``r``, component k of amplitude ``2 r |q_k|``), up to O(r³).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from crystalbox.records import json_number

from .arclength import ContinuationProblem

_EPSILON = float(np.finfo(float).eps)
#: A pair counts as on the imaginary axis when |Re λ| is at most this times ω.
HOPF_TOLERANCE = 1e-3
#: Largest max-norm of F accepted at the point, relative to max(1, |x*|_∞)·max(1, |A|_∞).
EQUILIBRIUM_TOLERANCE = 1e-7

Field = Callable[[np.ndarray], np.ndarray]


class Criticality(enum.StrEnum):
    """The sign of the first Lyapunov coefficient."""

    SUPER = "super"  # l1 < 0: a stable cycle on the side where the equilibrium is unstable
    SUB = "sub"  # l1 > 0: an unstable cycle on the side where the equilibrium is stable
    DEGENERATE = "degenerate"  # |l1| within its error of 0: a Bautin point, or too coarse a step


@dataclass(frozen=True, slots=True, kw_only=True)
class LyapunovCoefficient:
    """The first Lyapunov coefficient of a Hopf point (Kuznetsov's normalisation).

    Attributes
    ----------
    coefficient
        ``l1`` (see the module docstring for the formula and the convention).
    frequency
        ω, the imaginary part of the critical eigenvalue (> 0).
    criticality
        ``super`` (l1 < 0), ``sub`` (l1 > 0) or ``degenerate`` (|l1| <= error).
    error
        Estimated absolute error of ``coefficient`` (step halving plus roundoff).
    eigenvector
        ``q``: ``A q = iω q``, ``|q| = 1``, its largest component real and positive.
    adjoint
        ``p``: ``Aᵀ p = −iω p``, ``⟨p, q⟩ = 1``.
    step
        The finite-difference step h.
    """

    coefficient: float
    frequency: float
    criticality: Criticality
    error: float
    eigenvector: tuple[complex, ...]
    adjoint: tuple[complex, ...]
    step: float

    def cycle_amplitude(self, distance: float, transversality: float) -> float:
        """``r = √(−σ δ / (ω l1))``: the cycle's amplitude in the coordinate z of ``x ≈ x* + 2 Re(z q)``.

        Parameters
        ----------
        distance
            ``δ = p − p*``.
        transversality
            ``σ = d Re λ / dp`` at the Hopf point.

        Returns
        -------
        float
            ``r`` (``0`` at ``δ = 0``); NaN where no small cycle exists (the radicand is
            negative: the other side of the Hopf point) or the coefficient is degenerate.
        """
        if self.criticality is Criticality.DEGENERATE:
            return math.nan
        radicand = -transversality * distance / (self.frequency * self.coefficient)
        return math.sqrt(radicand) if radicand >= 0 else math.nan

    def to_json(self) -> dict:
        """``{"lyapunov", "criticality", "frequency", "error"}`` (non-finite numbers as strings)."""
        return {
            "lyapunov": json_number(self.coefficient),
            "criticality": str(self.criticality),
            "frequency": json_number(self.frequency),
            "error": json_number(self.error),
        }


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class HopfNormalForm:
    """A Hopf point of a continued branch with what the cycle born there needs.

    Attributes
    ----------
    parameter, value
        The continuation parameter's name and its value ``p*``.
    state
        The equilibrium ``x*``.
    lyapunov
        Its first Lyapunov coefficient.
    transversality
        ``σ = d Re λ / dp`` along the equilibrium branch (non-zero for a generic Hopf point).
    equilibrium_slope
        ``x_p = −A⁻¹ F_p``: the equilibrium moves as ``x*(p) ≈ x* + x_p δ``.
    """

    parameter: str
    value: float
    state: np.ndarray
    lyapunov: LyapunovCoefficient
    transversality: float
    equilibrium_slope: np.ndarray

    @property
    def period(self) -> float:
        """``2π/ω``, the period of the cycle at its birth."""
        return 2.0 * math.pi / self.lyapunov.frequency

    @property
    def cycle_side(self) -> int:
        """+1 if the cycle exists for ``p > p*``, −1 for ``p < p*``, 0 if degenerate (σ or l1)."""
        if self.lyapunov.criticality is Criticality.DEGENERATE or self.transversality == 0:
            return 0
        return -int(np.sign(self.transversality * self.lyapunov.coefficient))

    def cycle_amplitude(self, value: float) -> float:
        """``r`` of :meth:`LyapunovCoefficient.cycle_amplitude` at parameter ``value`` (NaN off the cycle side)."""
        return self.lyapunov.cycle_amplitude(value - self.value, self.transversality)

    def predicted_cycle(self, value: float, phases: np.ndarray) -> np.ndarray:
        """Points ``x*(p) + 2 Re(r e^{iφ} q)`` of the predicted cycle at ``value``, shape (len(phases), d).

        ``φ = ωt`` along the cycle: ``phases = 2π·arange(M)/M`` is one period, the start
        of a collocation or shooting. NaN rows off the cycle side.

        Raises
        ------
        ValueError
            If ``phases`` is not one-dimensional.
        """
        phases = np.asarray(phases, dtype=float)
        if phases.ndim != 1:
            raise ValueError(f"phases must be one-dimensional, got shape {phases.shape}")
        r = self.cycle_amplitude(value)
        centre = self.state + self.equilibrium_slope * (value - self.value)
        q = np.asarray(self.lyapunov.eigenvector)
        return centre + 2.0 * r * np.real(np.exp(1j * phases)[:, None] * q[None, :])

    def to_json(self) -> dict:
        """The keys of :meth:`LyapunovCoefficient.to_json` plus ``transversality`` and ``cycle_side``."""
        side = {1: "above", -1: "below", 0: None}[self.cycle_side]
        return {**self.lyapunov.to_json(), "transversality": json_number(self.transversality), "cycle_side": side}


def _critical_pair(matrix: np.ndarray) -> tuple[complex, np.ndarray]:
    """The eigenvalue with Im > 0 closest to the imaginary axis and its unit eigenvector."""
    eigenvalues, vectors = np.linalg.eig(matrix)
    scale = max(1.0, float(np.max(np.abs(eigenvalues))))
    upper = np.flatnonzero(eigenvalues.imag > 1e-10 * scale)
    if upper.size == 0:
        raise ValueError(f"not a Hopf point: the Jacobian has no complex eigenvalues ({np.round(eigenvalues, 8)})")
    index = upper[np.argmin(np.abs(eigenvalues.real[upper]))]
    return complex(eigenvalues[index]), vectors[:, index]


def _normalised(q: np.ndarray) -> np.ndarray:
    """Unit vector, the largest component real and positive (a deterministic phase)."""
    q = np.asarray(q, dtype=complex) / np.linalg.norm(q)
    big = q[np.argmax(np.abs(q))]
    return q * (abs(big) / big)


class _Forms:
    """The multilinear forms B and C of a field at x* by central differences of its Jacobian."""

    def __init__(self, jacobian: Field, state: np.ndarray, step: float) -> None:
        self._jacobian = jacobian
        self._state = state
        self._h = step
        self._centre = np.asarray(jacobian(state), dtype=float)

    def _at(self, displacement: np.ndarray) -> np.ndarray:
        return np.asarray(self._jacobian(self._state + displacement), dtype=float)

    def _first(self, direction: np.ndarray) -> np.ndarray:
        """D J[u] for real u: the matrix v ↦ B(u, v)."""
        norm = float(np.linalg.norm(direction))
        if norm == 0.0:
            return np.zeros_like(self._centre)
        unit = self._h * direction / norm
        return (self._at(unit) - self._at(-unit)) * (norm / (2.0 * self._h))

    def _second(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """D²J[a, b] for real a, b (symmetric): the matrix w ↦ C(a, b, w)."""
        na, nb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
        if na == 0.0 or nb == 0.0:
            return np.zeros_like(self._centre)
        h = self._h
        ua, ub = h * a / na, h * b / nb
        # Half-steps in each direction keep every evaluation point within h of x*.
        mixed = (self._at(0.5 * (ua + ub)) - self._at(0.5 * (ua - ub)) - self._at(0.5 * (ub - ua))
                 + self._at(-0.5 * (ua + ub)))
        return mixed * (na * nb / (h * h))

    def _square(self, a: np.ndarray) -> np.ndarray:
        na = float(np.linalg.norm(a))
        if na == 0.0:
            return np.zeros_like(self._centre)
        u = self._h * a / na
        return (self._at(u) - 2.0 * self._centre + self._at(-u)) * (na * na / (self._h * self._h))

    def bilinear(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """B(u, v) for complex u, v."""
        return (self._first(u.real) + 1j * self._first(u.imag)) @ v

    def trilinear(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        """C(u, u, w) for complex u, w."""
        a, b = u.real, u.imag
        hessian = self._square(a) - self._square(b) + 2j * self._second(a, b)
        return hessian @ w


def _coefficient(forms: _Forms, matrix: np.ndarray, omega: float, p: np.ndarray, q: np.ndarray) -> float:
    size = matrix.shape[0]
    qbar = q.conj()
    cubic = np.vdot(p, forms.trilinear(q, qbar))
    mean = np.linalg.solve(matrix, forms.bilinear(q, qbar))
    second = np.linalg.solve(2j * omega * np.eye(size) - matrix, forms.bilinear(q, q))
    total = cubic - 2.0 * np.vdot(p, forms.bilinear(q, mean)) + np.vdot(p, forms.bilinear(qbar, second))
    return float(total.real / (2.0 * omega))


def first_lyapunov_coefficient(
    field: Field, jacobian: Field, state: np.ndarray, *, step: float | None = None
) -> LyapunovCoefficient:
    """The first Lyapunov coefficient of the Hopf point ``state`` of ``ẋ = field(x)``.

    Parameters
    ----------
    field, jacobian
        ``F(x)`` and ``F_x(x)`` at the (fixed) Hopf parameter; real arrays.
    state
        The equilibrium ``x*`` with a pair ``±iω`` of eigenvalues of ``F_x(x*)``.
    step
        Finite-difference step h (state units); default ``ε^{1/4} max(1, |x*|_∞)``.

    Returns
    -------
    LyapunovCoefficient

    Raises
    ------
    ValueError
        If ``state`` is not a finite vector, ``F(x*)`` is not (numerically) zero, the
        pair closest to the imaginary axis is not on it (|Re λ| > ``HOPF_TOLERANCE``·ω),
        or ``A`` or ``2iωI − A`` is singular (a zero eigenvalue or a 1:2 resonance:
        a codimension-two point, not covered by this formula), or ``step`` is not positive.
    """
    x = np.array(state, dtype=float)
    if x.ndim != 1 or not np.all(np.isfinite(x)):
        raise ValueError(f"state must be a finite one-dimensional array, got {state!r}")
    scale = max(1.0, float(np.max(np.abs(x))))
    h = _EPSILON**0.25 * scale if step is None else float(step)
    if not (math.isfinite(h) and h > 0):
        raise ValueError(f"step must be positive and finite, got {step}")
    matrix = np.asarray(jacobian(x), dtype=float)
    if matrix.shape != (x.size, x.size) or not np.all(np.isfinite(matrix)):
        raise ValueError(f"the Jacobian at the state must be a finite {x.size}×{x.size} matrix")
    size_a = max(1.0, float(np.max(np.abs(matrix))))
    residual = float(np.max(np.abs(np.asarray(field(x), dtype=float))))
    if not residual <= EQUILIBRIUM_TOLERANCE * scale * size_a:
        raise ValueError(f"not an equilibrium: |F(x*)| = {residual:.3g}; locate the Hopf point first")
    eigenvalue, q = _critical_pair(matrix)
    omega = eigenvalue.imag
    if abs(eigenvalue.real) > HOPF_TOLERANCE * omega:
        raise ValueError(
            f"not a Hopf point: the pair closest to the imaginary axis is {eigenvalue:.6g} "
            f"(|Re λ| > {HOPF_TOLERANCE:g}·ω); locate the Hopf point first"
        )
    q = _normalised(q)
    # The adjoint eigenvector: Aᵀ p = conj(λ) p, then ⟨p, q⟩ = p̄ᵀ q = 1.
    adjoint_values, adjoint_vectors = np.linalg.eig(matrix.T)
    p = adjoint_vectors[:, np.argmin(np.abs(adjoint_values - eigenvalue.conjugate()))]
    p = p / np.vdot(p, q).conjugate()
    spectrum = np.linalg.eigvals(matrix)
    for shift, what in ((0.0, "a zero eigenvalue (fold-Hopf / Bogdanov-Takens)"),
                        (2j * omega, "an eigenvalue 2iω (1:2 resonance)")):
        if np.min(np.abs(spectrum - shift)) < 1e-8 * size_a:
            raise ValueError(f"degenerate Hopf point: the Jacobian has {what}; the formula for l1 does not apply")
    try:
        fine = _coefficient(_Forms(jacobian, x, h), matrix, omega, p, q)
        coarse = _coefficient(_Forms(jacobian, x, 2.0 * h), matrix, omega, p, q)
    except np.linalg.LinAlgError as error:
        raise ValueError(f"degenerate Hopf point: {error}") from None
    roundoff = float(np.linalg.norm(p)) * _EPSILON * size_a * scale / (h * h * omega)
    error = abs(fine - coarse) + roundoff
    if not math.isfinite(fine):
        raise ValueError("the first Lyapunov coefficient is not finite: the field is not smooth at the state")
    if abs(fine) <= error:
        criticality = Criticality.DEGENERATE
    else:
        criticality = Criticality.SUPER if fine < 0 else Criticality.SUB
    return LyapunovCoefficient(
        coefficient=fine, frequency=float(omega), criticality=criticality, error=float(error),
        eigenvector=tuple(complex(v) for v in q), adjoint=tuple(complex(v) for v in p), step=h,
    )


def hopf_lyapunov(problem: ContinuationProblem, state: np.ndarray, value: float,
                  *, step: float | None = None) -> HopfNormalForm:
    """The first Lyapunov coefficient and the transversality of a Hopf point of a continued branch.

    ``σ = d Re λ / dp = Re⟨p, (dA/dp) q⟩`` along the equilibrium branch, where the total
    derivative of ``A = F_x(x*(p), p)`` along the branch, ``A_p + A_x[x_p]`` with
    ``x_p = −A⁻¹ F_p``, is the central difference of the Jacobian along ``(x_p, 1)``
    (Kuznetsov, §3.5, eq. (3.16); first-order perturbation of a simple eigenvalue).

    Parameters
    ----------
    problem
        The continuation problem (averaged system, parameter, bounds).
    state, value
        The Hopf point (a located :class:`~analysis.branches.SpecialPoint` of kind
        ``hopf``: its ``state`` and ``value``).
    step
        State step of :func:`first_lyapunov_coefficient`.

    Returns
    -------
    HopfNormalForm

    Raises
    ------
    ValueError
        As :func:`first_lyapunov_coefficient`.
    """
    value = float(value)
    x = np.array(state, dtype=float)
    lyapunov = first_lyapunov_coefficient(
        lambda y: problem.field(y, value), lambda y: problem.jacobian(y, value), x, step=step,
    )
    matrix = problem.jacobian(x, value)
    slope = -np.linalg.solve(matrix, problem.derivative(x, value))
    h = _EPSILON ** (1.0 / 3.0) * max(abs(value), problem.scale)
    # Scale the step so that the state moves by at most about the state's own step.
    h = min(h, lyapunov.step / max(1.0, float(np.max(np.abs(slope)))))
    change = (problem.jacobian(x + h * slope, value + h) - problem.jacobian(x - h * slope, value - h)) / (2.0 * h)
    q = np.asarray(lyapunov.eigenvector)
    p = np.asarray(lyapunov.adjoint)
    sigma = float(np.vdot(p, change @ q).real)
    return HopfNormalForm(
        parameter=problem.name, value=value, state=x, lyapunov=lyapunov, transversality=sigma,
        equilibrium_slope=slope,
    )
