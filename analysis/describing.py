"""What a non-linear law does on a predicted orbit: first harmonics, closed-form gains, validity.

First-order averaging (``docs/averaging.md``) sees a law only through its first harmonic
on the orbit ``x_m = R_m cos φ_m``, ``ẋ_m = −ω̄ R_m sin φ_m``, ``φ_m = τ + θ_m``
(``θ_0 = 0``, ``θ_m = ψ_m``, ω̄ the mean of the ω_j): oscillator j feels

    u(τ) ≈ u₀ + a_j cos φ_j + b_j sin φ_j + higher harmonics,
    a_j = 2⟨u cos φ_j⟩,  b_j = 2⟨u sin φ_j⟩,

i.e. the *describing function* (Gelb & Vander Velde, *Multiple-Input Describing Functions
and Nonlinear System Design*, 1968, ch. 1–2): the equivalent linear law
``u ≈ g_v ẋ_j + g_x x_j`` with ``g_v = −b_j/(ω̄ R_j)`` and ``g_x = a_j/R_j``. The means
⟨·⟩ over τ are trapezoid sums on M equally spaced phases, spectrally accurate for smooth
periodic integrands (Trefethen & Weideman, SIAM Review 56, 2014); M is doubled from 64
until the coefficients change by less than ``1e-13`` of the law's rms, up to
:data:`MAX_NODES`.

For ``c·sin(a s + b)`` and ``c·cos(a s + b)`` of one sensor s (a sinusoid of amplitude S:
``ω̄R_j`` for ``ẋ_j``, ``R_j`` for ``x_j``) the Jacobi–Anger expansion
``e^{iz sin φ} = Σ_n J_n(z) e^{inφ}`` gives the first harmonic in closed form, with
``z = aS``:

    c·sin(a s + b) ≈ c J0(z) sin b + c·a·cos b·(2J1(z)/z)·s,
    c·cos(a s + b) ≈ c J0(z) cos b − c·a·sin b·(2J1(z)/z)·s;

so ``sin ẋ0`` acts as the amplitude-dependent gain ``2J1(ω̄R0)/(ω̄R0)`` on ẋ0, and
``cos ẋ_j`` has no first harmonic at all (J0 and even harmonics only): its effect is of
second order, which first-order averaging cannot see.

:func:`orbit_validity` evaluates the assumptions of first-order averaging on the orbit
(rather than the law's gradient at the origin): small effective gains, and a law whose
effect is not hidden in its mean and higher harmonics.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import sympy
from scipy.special import jv

from crystalbox import ControlLaw, Problem
from crystalbox.expression import law_series
from crystalbox.model import sensor_weights
from crystalbox.primitives import FUNCTIONS
from crystalbox.records import json_number

from .averaging import VALIDITY_RATIO
from .symbolic import prepare_law, sensor_symbols

#: First number of fast phases; doubled until converged.
MIN_NODES = 64
#: Budget of fast phases.
MAX_NODES = 1 << 15
#: The coefficients are converged when they change by less than this times max(rms(u), 1e-300).
NODE_TOLERANCE = 1e-13
#: Below this share of u's power in the first harmonic, first-order averaging sees almost none of u.
FIRST_HARMONIC_SHARE = 0.1
#: u counts as "not small" when its rms exceeds this times the van der Pol forcing α ω̄ R.
FORCING_SHARE = 0.1


@dataclass(frozen=True, slots=True, kw_only=True)
class FirstHarmonic:
    """The law's first harmonic relative to one oscillator's phase on the orbit.

    Attributes
    ----------
    oscillator
        j.
    amplitude, phase
        ``R_j`` and ``θ_j`` of the orbit (``θ_0 = 0``).
    cosine, sine
        ``a_j = 2⟨u cos φ_j⟩``, ``b_j = 2⟨u sin φ_j⟩``.
    velocity_gain, position_gain
        ``g_v = −b_j/(ω̄ R_j)``, ``g_x = a_j/R_j`` of ``u ≈ g_v ẋ_j + g_x x_j``; NaN when
        ``R_j = 0``. Gains of u itself: oscillator j receives ``g_j u`` (its actuator).
    mean, rms
        ``⟨u⟩`` and ``√⟨u²⟩`` on the orbit.
    first_harmonic_fraction, mean_fraction, higher_fraction
        Shares of ``⟨u²⟩`` in the first harmonic ``(a_j² + b_j²)/2`` (the same for every
        oscillator, which all run at ω̄), in the mean and in the higher harmonics; all 0
        for u ≡ 0.
    nodes, converged
        Fast phases used; whether the doubling converged within :data:`MAX_NODES`.
    """

    oscillator: int
    amplitude: float
    phase: float
    cosine: float
    sine: float
    velocity_gain: float
    position_gain: float
    mean: float
    rms: float
    first_harmonic_fraction: float
    mean_fraction: float
    higher_fraction: float
    nodes: int
    converged: bool

    def to_json(self) -> dict:
        """Plain JSON data, the field names as keys (non-finite numbers as strings)."""
        numbers = ("amplitude", "phase", "cosine", "sine", "velocity_gain", "position_gain", "mean", "rms",
                   "first_harmonic_fraction", "mean_fraction", "higher_fraction")
        out: dict = {"oscillator": self.oscillator}
        out.update({name: json_number(getattr(self, name)) for name in numbers})
        out.update({"nodes": self.nodes, "converged": self.converged})
        return out


@dataclass(frozen=True, slots=True, kw_only=True)
class ClosedFormGain:
    """``c·f(a s + b)`` with f = sin or cos of one sensor s: its first harmonic by Jacobi–Anger.

    Attributes
    ----------
    function
        ``"sin"`` or ``"cos"``.
    sensor, oscillator
        The sensor's name (``"xdot0"``, ``"x1"``) and its oscillator j.
    scale, slope, offset
        c, a and b.
    argument
        ``z = a S`` with S the sensor's amplitude on the orbit (``ω̄ R_j`` or ``R_j``).
    gain
        The equivalent linear gain on the sensor: ``c·a·cos b·2J1(z)/z`` (sin) or
        ``−c·a·sin b·2J1(z)/z`` (cos); at ``z = 0`` the limit ``2J1(z)/z = 1``.
    mean
        ``c J0(z) sin b`` (sin) or ``c J0(z) cos b`` (cos).
    second_harmonic
        Amplitude of u's second harmonic, ``2|c J2(z)|·|cos b|`` (cos) or ``·|sin b|`` (sin).
    """

    function: str
    sensor: str
    oscillator: int
    scale: float
    slope: float
    offset: float
    argument: float
    gain: float
    mean: float
    second_harmonic: float

    @property
    def velocity(self) -> bool:
        return self.sensor.startswith("xdot")


def _validated_state(problem: Problem, state: np.ndarray) -> np.ndarray:
    size = problem.network.size
    x = np.array(state, dtype=float)
    if x.shape != (2 * size - 1,) or not np.all(np.isfinite(x)):
        raise ValueError(f"state must be {2 * size - 1} finite numbers (R0..R{size - 1}, psi1..psi{size - 1}), "
                         f"got {state!r}")
    if np.any(x[:size] < 0):
        raise ValueError(f"amplitudes must be non-negative, got {x[:size]}")
    return x


def reference_frequency(problem: Problem) -> float:
    """ω̄, the mean of the ω_j: the frequency of the averaged orbit."""
    return float(np.mean(problem.network.omega))


def _orbit(problem: Problem, state: np.ndarray, nodes: int) -> tuple[np.ndarray, np.ndarray]:
    """Phases φ_m (N, M) and the state components (x_0..x_{N−1}, ẋ_0..ẋ_{N−1}) on the orbit (2N, M)."""
    size = problem.network.size
    omega = reference_frequency(problem)
    tau = 2.0 * np.pi * np.arange(nodes) / nodes
    theta = np.concatenate(([0.0], state[size:]))
    phases = tau[None, :] + theta[:, None]
    amplitudes = state[:size, None]
    return phases, np.vstack((amplitudes * np.cos(phases), -omega * amplitudes * np.sin(phases)))


def _law_on_orbit(problem: Problem, law: ControlLaw, state: np.ndarray, nodes: int) -> tuple[np.ndarray, np.ndarray]:
    phases, components = _orbit(problem, state, nodes)
    constants = law.constant_values
    names = {t for t in law.tokens if isinstance(t, str) and t not in FUNCTIONS and t not in constants}
    readings = {}
    for name in names:
        try:
            pairs = sensor_weights(name, problem.network)
        except ValueError as error:
            raise ValueError(f"the law reads {name!r}, which this problem has no sensor for: {error}") from None
        readings[name] = sum(weight * components[index] for index, weight in pairs)
    u = law_series(law, readings, nodes)
    if not np.all(np.isfinite(u)):
        raise ValueError(f"the law {law} is not finite on the orbit {np.round(state, 6).tolist()}")
    return phases, u


def _coefficients(phases: np.ndarray, u: np.ndarray) -> np.ndarray:
    """``[⟨u⟩, ⟨u²⟩, a_0, b_0, a_1, b_1, …]``."""
    cos_part = 2.0 * np.mean(u[None, :] * np.cos(phases), axis=1)
    sin_part = 2.0 * np.mean(u[None, :] * np.sin(phases), axis=1)
    return np.concatenate(([np.mean(u), np.mean(u * u)], np.column_stack((cos_part, sin_part)).ravel()))


def first_harmonic(problem: Problem, law: ControlLaw, state: np.ndarray) -> tuple[FirstHarmonic, ...]:
    """The describing function of ``law`` on the averaged orbit ``state``, one entry per oscillator.

    Parameters
    ----------
    problem
        The problem (its network fixes ω̄ = mean ω_j and the sensors).
    law
        The law with its constant values.
    state
        ``(R_0 … R_{N−1}, ψ_1 … ψ_{N−1})`` as in the averaged system.

    Returns
    -------
    tuple of FirstHarmonic

    Raises
    ------
    ValueError
        On a state of the wrong shape, a negative amplitude or a non-finite number, a
        sensor the problem does not have, or a law that is not finite on the orbit.
    """
    x = _validated_state(problem, state)
    size = problem.network.size
    omega = reference_frequency(problem)
    nodes = MIN_NODES
    values = _coefficients(*_law_on_orbit(problem, law, x, nodes))
    converged = False
    while nodes < MAX_NODES:
        nodes *= 2
        finer = _coefficients(*_law_on_orbit(problem, law, x, nodes))
        rms = math.sqrt(max(finer[1], 0.0))
        # ⟨u²⟩ changes at the scale rms², the others at rms.
        change = max(float(np.max(np.abs(np.delete(finer - values, 1)))), abs(finer[1] - values[1]) / max(rms, 1e-300))
        values = finer
        if change <= NODE_TOLERANCE * max(rms, 1e-300):
            converged = True
            break
    mean, square = float(values[0]), float(values[1])
    out = []
    for j in range(size):
        a, b = float(values[2 + 2 * j]), float(values[3 + 2 * j])
        amplitude = float(x[j])
        first = 0.5 * (a * a + b * b)
        if square > 0:
            fractions = (first / square, mean * mean / square, max(square - first - mean * mean, 0.0) / square)
        else:
            fractions = (0.0, 0.0, 0.0)
        out.append(FirstHarmonic(
            oscillator=j, amplitude=amplitude, phase=0.0 if j == 0 else float(x[size + j - 1]), cosine=a, sine=b,
            velocity_gain=-b / (omega * amplitude) if amplitude > 0 else math.nan,
            position_gain=a / amplitude if amplitude > 0 else math.nan,
            mean=mean, rms=math.sqrt(max(square, 0.0)), first_harmonic_fraction=fractions[0],
            mean_fraction=fractions[1], higher_fraction=fractions[2], nodes=nodes, converged=converged,
        ))
    return tuple(out)


def _number(expression: sympy.Expr) -> float | None:
    if expression.free_symbols:
        return None
    value = complex(expression.evalf())
    return value.real if value.imag == 0 and math.isfinite(value.real) else None


def closed_form_gain(problem: Problem, law: ControlLaw, state: np.ndarray) -> ClosedFormGain | None:
    """The Jacobi–Anger gain of ``c·sin(a s + b)`` or ``c·cos(a s + b)`` of one sensor; None for other laws.

    The form is recognised on the folded sympy expression of the law
    (:func:`analysis.symbolic.prepare_law`) by pattern matching (no ``eval``); mean-field
    sensors are expanded into sums there and are therefore not of this form.

    Raises
    ------
    ValueError
        As :func:`first_harmonic`.
    """
    x = _validated_state(problem, state)
    expression = prepare_law(law, problem).folded
    sensors = sensor_symbols(expression)
    if len(sensors) != 1:
        return None
    (sensor,) = sensors
    slope_, offset_, scale_ = (sympy.Wild(name, exclude=[sensor]) for name in ("slope", "offset", "scale"))
    for function in (sympy.sin, sympy.cos):
        match = expression.match(scale_ * function(slope_ * sensor + offset_))
        if not match:
            continue
        numbers = [_number(match.get(w, sympy.Integer(0))) for w in (scale_, slope_, offset_)]
        if any(n is None for n in numbers) or numbers[1] == 0 or numbers[0] == 0:
            continue
        c, a, b = numbers
        name = sensor.name
        velocity = name.startswith("xdot")
        j = int(name[4:] if velocity else name[1:])
        size_of_sensor = (reference_frequency(problem) if velocity else 1.0) * float(x[j])
        z = a * size_of_sensor
        describing = 2.0 * float(jv(1, z)) / z if z != 0 else 1.0
        if function is sympy.sin:
            gain, mean, even = c * a * math.cos(b) * describing, c * float(jv(0, z)) * math.sin(b), abs(math.sin(b))
        else:
            gain, mean, even = -c * a * math.sin(b) * describing, c * float(jv(0, z)) * math.cos(b), abs(math.cos(b))
        return ClosedFormGain(
            function=function.__name__, sensor=name, oscillator=j, scale=c, slope=a, offset=b, argument=z,
            gain=gain, mean=mean, second_harmonic=2.0 * abs(c * float(jv(2, z))) * even,
        )
    return None


def _shown(value: float, scale: float) -> float:
    """``value`` with quadrature noise (below 1e-12 of ``scale``) shown as 0."""
    return 0.0 if abs(value) <= 1e-12 * scale else value


def _percent(share: float) -> str:
    return "0" if share < 1e-9 else f"{100 * share:.3g}"


def _closed_form_sentence(form: ClosedFormGain, law_text: str) -> str:
    j = form.oscillator
    amplitude = f"ω̄R{j}" if form.velocity else f"R{j}"
    quantity = "velocity" if form.velocity else "position"
    size = max(1.0, abs(form.scale * form.slope))
    mean = _shown(form.mean, size)
    if _shown(form.gain, size) == 0:
        constant = "" if mean == 0 else f" (its mean {mean:.4g} is a constant force: no first-order effect either)"
        return (
            f"{law_text} has no first harmonic on the orbit (Jacobi–Anger: {form.function} of a sinusoid, "
            f"z = {'' if form.slope == 1 else f'{form.slope:.4g}·'}{amplitude} = {form.argument:.4g}, has only "
            f"its mean and even harmonics): its first-order average vanishes{constant}. Its effect is of second "
            f"order: through its 2nd harmonic (amplitude {form.second_harmonic:.4g}) it shifts the oscillators' "
            "frequencies; the periodic-orbit / harmonic-balance analysis decides"
        )
    constant = "" if mean == 0 else f"; plus the constant {mean:.4g}, which has no first-order effect"
    factors = "" if form.scale == 1 else f"{form.scale:.4g}·"
    factors += "" if form.slope == 1 else f"{form.slope:.4g}·"
    if form.offset != 0:
        factors += f"cos({form.offset:.4g})·" if form.function == "sin" else f"(−sin({form.offset:.4g}))·"
    bessel = f"2J1({amplitude})/({amplitude})" if form.slope == 1 else "2J1(z)/z"
    argument = f"{amplitude} = {form.argument:.4g}" if form.slope == 1 else (
        f"z = {form.slope:.4g}·{amplitude} = {form.argument:.4g}")
    return (
        f"{law_text} acts on {form.sensor} as an amplitude-dependent {quantity} gain {factors}{bessel} = "
        f"{form.gain:.6g} ({argument}; Jacobi–Anger, the first harmonic on the orbit{constant})"
    )


def _harmonic_sentence(h: FirstHarmonic, actuator: float) -> str:
    j = h.oscillator
    if not h.amplitude > 0:
        return f"oscillator {j} is at rest on this orbit (R{j} = 0): no first harmonic relative to its phase"
    received = "" if actuator == 1 else f" (it receives {actuator:.4g}·u)"
    scale = max(h.rms, 1e-300) / h.amplitude
    velocity, position = _shown(h.velocity_gain, scale), _shown(h.position_gain, scale)
    sign = "−" if position < 0 else "+"
    return (
        f"on oscillator {j}'s phase{received}: u ≈ {velocity:.6g}·xdot{j} {sign} {abs(position):.6g}·x{j} "
        f"(describing function; {_percent(h.first_harmonic_fraction)} % of u's power in the first harmonic, "
        f"{_percent(h.mean_fraction)} % in the mean, {_percent(h.higher_fraction)} % in higher harmonics)"
    )


def effective_gain_sentence(problem: Problem, law: ControlLaw, state: np.ndarray) -> tuple[str, ...]:
    """Sentences on what ``law`` does to each oscillator's first harmonic on the orbit ``state``.

    The closed form first where the law is ``c·sin(a s + b)`` or ``c·cos(a s + b)`` of one
    sensor (:func:`closed_form_gain`), then the describing function (:func:`first_harmonic`)
    on the phase of every oscillator the actuator reaches.

    Raises
    ------
    ValueError
        As :func:`first_harmonic`.
    """
    harmonics = first_harmonic(problem, law, state)
    form = closed_form_gain(problem, law, state)
    text = str(prepare_law(law, problem).folded)
    sentences = [] if form is None else [_closed_form_sentence(form, text)]
    actuator = problem.network.actuator
    sentences += [_harmonic_sentence(h, float(actuator[h.oscillator])) for h in harmonics if actuator[h.oscillator]]
    return tuple(sentences)


def orbit_validity(problem: Problem, law: ControlLaw, state: np.ndarray) -> tuple[str, ...]:
    """Warnings on first-order averaging, evaluated on the predicted orbit ``state``.

    * an effective gain of the law on an oscillator it reaches, ``|g_j g_v|`` or
      ``|g_j g_x|/ω̄`` (g_j its actuator), above ``VALIDITY_RATIO·ω̄``
      (:data:`analysis.averaging.VALIDITY_RATIO`): averaging assumes slow rates;
    * a law that is not small on the orbit (rms above :data:`FORCING_SHARE` of the van der
      Pol forcing, the mean of ``|α_j| ω̄ R_j``) while less than :data:`FIRST_HARMONIC_SHARE`
      of its power is in the first harmonic: first-order averaging sees almost none of it.

    Returns
    -------
    tuple of str
        Empty when the orbit satisfies both.

    Raises
    ------
    ValueError
        As :func:`first_harmonic`.
    """
    x = _validated_state(problem, state)
    network = problem.network
    omega = reference_frequency(problem)
    limit = VALIDITY_RATIO * omega
    harmonics = first_harmonic(problem, law, x)
    warnings = []
    for h in harmonics:
        g = float(network.actuator[h.oscillator])
        if g == 0 or not h.amplitude > 0:
            continue
        velocity, position = abs(g * h.velocity_gain), abs(g * h.position_gain) / omega
        if max(velocity, position) > limit:
            warnings.append(
                f"on the predicted orbit the law acts on oscillator {h.oscillator} as the gains "
                f"g_v = {g * h.velocity_gain:.4g} (on xdot{h.oscillator}) and g_x = {g * h.position_gain:.4g} "
                f"(on x{h.oscillator}); {max(velocity, position) / omega:.3g} ω̄ is more than {VALIDITY_RATIO:g} ω̄: "
                "first-order averaging assumes rates much smaller than the oscillation frequency, so treat its "
                "results as qualitative"
            )
    forcing = float(np.mean(np.abs(network.alpha) * omega * x[: network.size]))
    (first, *_) = harmonics
    if first.rms > FORCING_SHARE * forcing and first.first_harmonic_fraction < FIRST_HARMONIC_SHARE:
        warnings.append(
            f"the law is not small on the orbit (rms {first.rms:.4g}, against a van der Pol forcing "
            f"α ω̄ R ≈ {forcing:.4g}) but only {100 * first.first_harmonic_fraction:.3g} % of its power is in "
            "the first harmonic: first-order averaging sees (almost) none of this law: its effect is of second "
            "order; the periodic-orbit / harmonic-balance analysis decides"
        )
    return tuple(warnings)
