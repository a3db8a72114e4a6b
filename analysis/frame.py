"""The averaged equations in a rotating Cartesian frame: regular where an amplitude vanishes.

The polar chart of :mod:`analysis.averaging`, ``(R_0 … R_{N−1}, ψ_1 … ψ_{N−1})``, is
singular at ``R_j = 0``: ``θ̇_j`` has a ``1/R_j``. A locked state is an equilibrium there
and a *libration* (ψ oscillating without slipping) a periodic orbit, but as a libration
cycle grows until its smallest amplitude reaches zero the polar chart breaks down at the
very point that matters: where the cycle turns into a *rotation* (ψ slips, the pair
drifts). This module writes the same first-order averages in slow Cartesian variables
``A_j = R_j e^{iθ_j}`` (``x_j = Re(A_j e^{iωt})``, ``ẋ_j = Re(iω A_j e^{iωt})``):

    Ȧ_j = −(i/ω) ⟨G_j e^{−iτ}⟩,                   (exact consequence of the polar equations)

and removes the rotation symmetry ``A → A e^{iχ}`` (the averages commute with it) by
turning with one *reference* oscillator ``r``: ``z_j = A_j e^{−iθ_r} = u_j + i v_j`` for
``j ≠ r`` and ``R_r = |A_r|``, which is regular wherever ``R_r > 0``:

    Ṙ_r = Re F_r,     θ̇_r = Im F_r / R_r,     ż_j = F_j − i θ̇_r z_j,

with ``F_j = −(i/ω)⟨G_j e^{−iτ}⟩`` evaluated at ``A_r = R_r``, ``A_j = z_j``. The
dimension stays 2N − 1. In it a libration is a cycle whose ``z_j`` does not wind around
0, a rotation one that does, and the boundary between them — a cycle through ``z_j = 0``
— is a regular point (:mod:`analysis.cycles` locates it).

Both averaging paths carry over: a polynomial law gets exact means
(:func:`analysis.averaging.polynomial_mean`), any other law the trapezoid rule on the
fast phase with the node count converged as in :func:`analysis.averaging.average`. The
result is an :class:`~analysis.averaging.AveragedSystem` (vector field, analytic Jacobian,
the same parameter names as the polar system, so a :class:`~analysis.arclength.ContinuationProblem`
or a :class:`~analysis.parameters.ContinuationParameter` made for one serves the other),
wrapped in :class:`RotatingFrame` with the conversions between the two charts.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import sympy

from crystalbox import ControlLaw, ExpressionError, Problem
from crystalbox.expression import symbol

from .averaging import (
    REFERENCE_FREQUENCY,
    AveragedSystem,
    AveragingMethod,
    amplitude_name,
    forcing_terms,
    model_parameter_values,
    origin_linearisation,
    polynomial_mean,
    reserved_constant_names,
    with_converged_quadrature,
)
from .branches import wrap_phase
from .symbolic import PreparedLaw, prepare_law, sensor_symbols

_TAU = sympy.Symbol("tau", real=True)
_COS = sympy.Symbol("C_tau", real=True)
_SIN = sympy.Symbol("S_tau", real=True)


def real_name(j: int) -> str:
    """State name of ``Re z_j`` in the rotating frame."""
    return f"zre{j}"


def imaginary_name(j: int) -> str:
    """State name of ``Im z_j`` in the rotating frame."""
    return f"zim{j}"


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class RotatingFrame:
    """The averaged system in the frame turning with oscillator ``reference``.

    Attributes
    ----------
    system
        The equations: state ``(R_r, Re z_j, Im z_j for j ≠ r in order)``; its
        ``frequency_shift`` is ``θ̇_r`` (a state at rest oscillates at ``omega_ref + θ̇_r``).
    reference
        The oscillator ``r`` the frame turns with (its amplitude must stay positive).
    size
        Number of oscillators N.
    """

    system: AveragedSystem
    reference: int
    size: int

    @property
    def others(self) -> tuple[int, ...]:
        """The oscillators with a complex coordinate ``z_j``, in state order."""
        return tuple(j for j in range(self.size) if j != self.reference)

    def amplitudes(self, state: np.ndarray) -> np.ndarray:
        """``R_j`` of every oscillator (state order of the polar chart); works on ``(..., 2N−1)`` arrays."""
        state = np.asarray(state, dtype=float)
        radii = np.empty(state.shape[:-1] + (self.size,))
        radii[..., self.reference] = state[..., 0]
        for i, j in enumerate(self.others):
            radii[..., j] = np.hypot(state[..., 1 + 2 * i], state[..., 2 + 2 * i])
        return radii

    def relative_phases(self, state: np.ndarray) -> np.ndarray:
        """``θ_j − θ_r`` of every oscillator (0 for r), in (−π, π]; works on ``(..., 2N−1)`` arrays."""
        state = np.asarray(state, dtype=float)
        phases = np.zeros(state.shape[:-1] + (self.size,))
        for i, j in enumerate(self.others):
            phases[..., j] = np.arctan2(state[..., 2 + 2 * i], state[..., 1 + 2 * i])
        return phases

    def to_polar(self, state: np.ndarray) -> np.ndarray:
        """The polar state ``(R_0 … R_{N−1}, ψ_1 … ψ_{N−1})``, ψ wrapped into (−π, π]."""
        radii = self.amplitudes(state)
        phases = self.relative_phases(state)
        psi = phases[..., 1:] - phases[..., :1]
        return np.concatenate((radii, wrap_phase(psi)), axis=-1)

    def from_polar(self, polar: Sequence[float]) -> np.ndarray:
        """The frame's state of a polar state ``(R_0 … R_{N−1}, ψ_1 … ψ_{N−1})`` (θ_0 = 0)."""
        polar = np.asarray(polar, dtype=float)
        n = self.size
        if polar.shape != (2 * n - 1,):
            raise ValueError(f"a polar state has 2N - 1 = {2 * n - 1} components, got shape {polar.shape}")
        theta = np.concatenate(([0.0], polar[n:]))
        relative = theta - theta[self.reference]
        state = [polar[self.reference]]
        for j in self.others:
            state += [polar[j] * math.cos(relative[j]), polar[j] * math.sin(relative[j])]
        return np.array(state)


def rotating_frame(
    problem: Problem,
    law: ControlLaw | PreparedLaw,
    *,
    reference: int,
    method: AveragingMethod = AveragingMethod.AUTO,
    quadrature_tolerance: float = 1e-12,
    max_quadrature_nodes: int = 8192,
) -> RotatingFrame:
    """The first-order averaged equations of a controlled network in the frame of ``reference``.

    Parameters
    ----------
    problem, law
        As for :func:`analysis.averaging.average` (a law with a gain constant ``gamma``
        gives a system continued in γ, as :func:`analysis.parameters.continuation_parameters`).
    reference
        The oscillator the frame turns with; choose one whose amplitude stays away from 0.
    method, quadrature_tolerance, max_quadrature_nodes
        As for :func:`~analysis.averaging.average`.

    Raises
    ------
    ValueError
        If ``reference`` is not an oscillator of the network.
    ExpressionError
        As :func:`~analysis.averaging.average` (non-polynomial law with ``symbolic``, a
        constant named like a state or model parameter).
    """
    size = problem.network.size
    if not 0 <= reference < size:
        raise ValueError(f"reference must name an oscillator 0..{size - 1}, got {reference}")
    prepared = law if isinstance(law, PreparedLaw) else prepare_law(law, problem)
    expression = prepared.expression
    sensors = sensor_symbols(expression)
    others = [j for j in range(size) if j != reference]
    state_names = (amplitude_name(reference), *(n for j in others for n in (real_name(j), imaginary_name(j))))
    reserved = reserved_constant_names(size) | set(state_names)
    clash = sorted(name for name, _ in prepared.law.constants if name in reserved)
    if clash:
        raise ExpressionError(f"law constant(s) {', '.join(clash)} clash with names of the averaged model; rename")
    polynomial = not sensors or expression.is_polynomial(*sensors)
    if method is AveragingMethod.AUTO:
        method = AveragingMethod.SYMBOLIC if polynomial else AveragingMethod.NUMERICAL
    if method is AveragingMethod.SYMBOLIC and not polynomial:
        raise ExpressionError(f"symbolic averaging needs a polynomial in the sensors; {prepared.folded} is not")
    if method is AveragingMethod.SYMBOLIC:
        cos_tau, sin_tau = _COS, _SIN
    else:
        cos_tau, sin_tau = sympy.cos(_TAU), sympy.sin(_TAU)

    w = symbol(REFERENCE_FREQUENCY)
    states = [symbol(n) for n in state_names]
    # A_m = a_m + i b_m in the frame: A_r = R_r (real), A_j = z_j.
    real = {reference: states[0]}
    imaginary = {reference: sympy.Integer(0)}
    for i, j in enumerate(others):
        real[j], imaginary[j] = states[1 + 2 * i], states[2 + 2 * i]
    subs = {}
    for m in range(size):
        subs[symbol(f"x{m}")] = real[m] * cos_tau - imaginary[m] * sin_tau
        subs[symbol(f"xdot{m}")] = -w * (real[m] * sin_tau + imaginary[m] * cos_tau)
    forcing = [g.xreplace(subs) for g in forcing_terms(problem, expression)]
    # F_j = −(i/ω)⟨G_j (cos τ − i sin τ)⟩: Re F_j = −⟨G_j sin τ⟩/ω, Im F_j = −⟨G_j cos τ⟩/ω.
    # On the numerical path these are integrands in τ whose means are the rates; every
    # reduced rate below is linear in them, so it is again one integrand's mean.
    mean = polynomial_mean if method is AveragingMethod.SYMBOLIC else (lambda e: e)
    re_rate = {m: mean(sympy.expand(-forcing[m] * sin_tau / w, power_exp=False)) for m in range(size)}
    im_rate = {m: mean(sympy.expand(-forcing[m] * cos_tau / w, power_exp=False)) for m in range(size)}
    rotation = im_rate[reference] / states[0]
    rates = [re_rate[reference]]
    for j in others:
        rates += [re_rate[j] + rotation * imaginary[j], im_rate[j] - rotation * real[j]]
    rhs = tuple(rates)
    jacobian = tuple(tuple(sympy.diff(e, s) for s in states) for e in rhs)
    origin = origin_linearisation(problem, expression)
    values = model_parameter_values(problem) | prepared.law.constant_values
    used = sorted(
        {s.name for e in (*rhs, rotation, *(x for row in origin for x in row)) for s in e.free_symbols}
        - set(state_names) - {"tau"}
    )
    system = AveragedSystem(
        method=method, size=size, state_names=state_names, parameter_names=tuple(used),
        parameter_values=tuple(values[name] for name in used), right_hand_sides=rhs, jacobian_entries=jacobian,
        frequency_shift_expression=rotation, origin_linearisation=origin,
    )
    frame = RotatingFrame(system=system, reference=reference, size=size)
    if method is AveragingMethod.NUMERICAL:
        base = 2.0 / np.sqrt(np.asarray(problem.network.beta, dtype=float))
        probes = [frame.from_polar(np.concatenate((scale * base, np.full(size - 1, phase))))
                  for scale, phase in ((1.0, 0.3), (0.5, 2.0), (1.5, -1.0))]
        system = with_converged_quadrature(system, probes, quadrature_tolerance, max_quadrature_nodes)
        frame = RotatingFrame(system=system, reference=reference, size=size)
    return frame
