"""Continuation parameters of a control law on a problem, and the full problem at a value.

Which parameters a law can be continued in
------------------------------------------
* The law's own constants (``k``) when it has any.
* Otherwise (or on request) an added gain ``gamma`` on the law, ``u → γ·u``: the law is
  averaged with γ as a symbol and ``γ = 1`` is the law as found.
* The model parameters ``c`` (the velocity coupling ``c2``, the paper's c), ``c1`` and
  ``delta_omega`` = ω1 − ω0, which moves ω1 and with it the reference frequency
  ``omega_ref`` (the mean of the ω_j, as :func:`analysis.averaging.average` sets it), so
  that the averaged system at a value equals the one derived from the problem at that value.

Every parameter is an affine direction in the averaged system's own parameters
(:class:`ContinuationParameter`), which gives the parameter derivative of the vector field
exactly from the sympy derivatives of the right-hand sides.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace

from crystalbox import ConfigError, ControlLaw, Problem

from .averaging import REFERENCE_FREQUENCY, AveragedSystem, AveragingMethod, average
from .overrides import apply_overrides

#: Name of the gain added on a law without constants (``u → γ·u``).
GAIN = "gamma"
#: Name of the detuning parameter ω1 − ω0.
DETUNING = "delta_omega"
#: User names of model parameters and the averaged-system symbol they move.
_COUPLINGS = {"c": "c2", "c2": "c2", "c1": "c1"}


@dataclass(frozen=True, slots=True, kw_only=True)
class ContinuationParameter:
    """A continuation parameter as an affine direction in the averaged system's parameters.

    At parameter value ``v`` the system's parameter ``s`` is
    ``base[s] + direction[s] · (v − value)``.

    Attributes
    ----------
    name
        User-facing name (``"k"``, ``"c"``, ``"gamma"``, ``"delta_omega"``).
    value
        Its value for the problem and law as given.
    direction
        ``(system parameter, d(system parameter)/d(value))`` pairs.
    base
        ``(system parameter, value)`` at :attr:`value`.
    description
        What the parameter is, for reports.
    """

    name: str
    value: float
    direction: tuple[tuple[str, float], ...]
    base: tuple[tuple[str, float], ...]
    description: str

    def __post_init__(self) -> None:
        if not self.direction:
            raise ValueError(f"parameter {self.name}: the direction is empty")
        if {s for s, _ in self.direction} != {s for s, _ in self.base}:
            raise ValueError(f"parameter {self.name}: direction and base must name the same system parameters")
        if not math.isfinite(self.value):
            raise ValueError(f"parameter {self.name}: value must be finite, got {self.value}")

    @property
    def symbols(self) -> tuple[str, ...]:
        """The averaged-system parameters this one moves."""
        return tuple(s for s, _ in self.direction)

    def overrides(self, value: float) -> dict[str, float]:
        """The averaged-system parameter values at ``value``."""
        base = dict(self.base)
        return {s: base[s] + d * (float(value) - self.value) for s, d in self.direction}


def system_parameter(system: AveragedSystem, name: str) -> ContinuationParameter:
    """A raw parameter of an averaged system (``k``, ``c2``, ``alpha0``, ...) as a continuation parameter.

    Raises
    ------
    ValueError
        If the system does not have the parameter (its equations do not depend on it).
    """
    values = system.parameters
    if name not in values:
        raise ValueError(
            f"the averaged system does not depend on {name!r}; its parameters are {', '.join(values)}"
        )
    return ContinuationParameter(
        name=name, value=values[name], direction=((name, 1.0),), base=((name, values[name]),), description=name
    )


def gain_law(law: ControlLaw, value: float | None = None) -> ControlLaw:
    """``γ·u``: with ``value`` None the gain is the constant ``gamma`` (= 1), else a literal.

    Raises
    ------
    ValueError
        If the law already has a constant named ``gamma``.
    """
    if GAIN in law.constant_values:
        raise ValueError(f"the law already has a constant named {GAIN!r}; continue in it directly")
    if value is None:
        return ControlLaw(("mul", GAIN, *law.tokens), tuple(sorted((*law.constants, (GAIN, 1.0)))))
    return ControlLaw(("mul", float(value), *law.tokens), law.constants)


def parameter_names(problem: Problem, law: ControlLaw) -> tuple[str, ...]:
    """Names :func:`continuation_parameter` accepts for this problem and law.

    The law's constants (or ``gamma`` when it has none), ``gamma`` in any case, then
    ``c``, ``c1`` and, for two or more oscillators, ``delta_omega``.
    """
    own = tuple(name for name, _ in law.constants)
    names = [*own, GAIN] if own else [GAIN]
    names += ["c", "c1"]
    if problem.network.size >= 2:
        names.append(DETUNING)
    return tuple(dict.fromkeys(names))


def continuation_parameter(
    problem: Problem, law: ControlLaw, name: str, *, method: AveragingMethod = AveragingMethod.AUTO
) -> tuple[AveragedSystem, ContinuationParameter]:
    """The averaged system of ``law`` on ``problem`` in which ``name`` can be continued.

    Parameters
    ----------
    problem, law
        The problem (overrides already applied) and the law with its constant values.
    name
        One of :func:`parameter_names`.
    method
        Averaging path.

    Returns
    -------
    (AveragedSystem, ContinuationParameter)
        For ``gamma`` the system is that of ``γ·u`` with γ = 1 as its default.

    Raises
    ------
    ConfigError
        On an unknown name (the message lists the known ones) or a parameter the
        averaged equations do not depend on (e.g. ``c`` without velocity coupling).
    """
    system, (parameter,) = continuation_parameters(problem, law, (name,), method=method)
    return system, parameter


def continuation_parameters(
    problem: Problem, law: ControlLaw, names: tuple[str, ...], *, method: AveragingMethod = AveragingMethod.AUTO
) -> tuple[AveragedSystem, tuple[ContinuationParameter, ...]]:
    """One averaged system and several continuation parameters on it (two-parameter work).

    The system carries the gain γ when any name is ``gamma`` and the law has no such
    constant. Raises as :func:`continuation_parameter`.
    """
    known = parameter_names(problem, law)
    for name in names:
        if name not in known:
            raise ConfigError(f"cannot continue in {name!r}; this law and problem have: {', '.join(known)}")
    gain = GAIN in names and GAIN not in law.constant_values
    system = average(problem, gain_law(law) if gain else law, method=method)
    return system, tuple(_parameter(system, problem, name) for name in names)


def _parameter(system: AveragedSystem, problem: Problem, name: str) -> ContinuationParameter:
    values = system.parameters
    if name == GAIN and GAIN in values:
        return replace(system_parameter(system, GAIN), description="gain on the law (u -> gamma*u)")
    if name in _COUPLINGS:
        symbol = _COUPLINGS[name]
        if symbol not in values:
            raise ConfigError(f"the averaged equations do not depend on {symbol} (no such coupling in the problem)")
        what = "velocity coupling c = c2" if symbol == "c2" else "position coupling c1"
        return replace(system_parameter(system, symbol), name=name, description=what)
    if name == DETUNING:
        size = problem.network.size
        omega = problem.network.omega
        missing = [s for s in ("omega1", REFERENCE_FREQUENCY) if s not in values]
        if missing:
            raise ConfigError(f"the averaged equations do not depend on {', '.join(missing)}")
        return ContinuationParameter(
            name=DETUNING,
            value=float(omega[1] - omega[0]),
            # ω1 moves; omega_ref is the mean of the ω_j, so it moves by 1/N.
            direction=(("omega1", 1.0), (REFERENCE_FREQUENCY, 1.0 / size)),
            base=(("omega1", values["omega1"]), (REFERENCE_FREQUENCY, values[REFERENCE_FREQUENCY])),
            description="detuning omega1 - omega0 (omega1 moves)",
        )
    if name not in values:
        raise ConfigError(f"the averaged equations do not depend on the law constant {name!r}")
    return replace(system_parameter(system, name), description=f"law constant {name}")


def apply_parameter(problem: Problem, law: ControlLaw, name: str, value: float) -> tuple[Problem, ControlLaw]:
    """The full (non-averaged) problem and law at a parameter value.

    For the direct simulations that locate critical values on the full system: ``k`` sets the law constant,
    ``gamma`` multiplies the law by a literal ``value``, ``c``/``c1`` set the coupling and
    ``delta_omega`` sets ω1 = ω0 + value.

    Raises
    ------
    ConfigError
        On an unknown name or a value the problem rejects (e.g. a non-positive ω1).
    """
    known = parameter_names(problem, law)
    if name not in known:
        raise ConfigError(f"cannot set {name!r}; this law and problem have: {', '.join(known)}")
    value = float(value)
    if not math.isfinite(value):
        raise ConfigError(f"parameter {name} must be finite, got {value}")
    if name in law.constant_values:
        return problem, law.with_constants({name: value})
    if name == GAIN:
        return problem, gain_law(law, value)
    if name in _COUPLINGS:
        return apply_overrides(problem, {_COUPLINGS[name]: value}), law
    if name == DETUNING:
        return apply_overrides(problem, {"omega1": float(problem.network.omega[0]) + value}), law
    raise ConfigError(f"cannot set {name!r}")  # unreachable: parameter_names lists every case above


def nominal_value(problem: Problem, law: ControlLaw, name: str) -> float:
    """The value of a parameter for the problem and law as given: the one :func:`apply_parameter` moves from.

    A law constant's value, γ = 1 for the added gain, the coupling, the detuning ω1 − ω0.

    Raises
    ------
    ConfigError
        On a name :func:`parameter_names` does not list.
    """
    known = parameter_names(problem, law)
    if name not in known:
        raise ConfigError(f"cannot continue in {name!r}; this law and problem have: {', '.join(known)}")
    network = problem.network
    if name in law.constant_values:
        return float(law.constant_values[name])
    if name == GAIN:
        return 1.0
    if name == DETUNING:
        return float(network.omega[1] - network.omega[0])
    return float(getattr(network, _COUPLINGS[name]))


def moved_to(problem: Problem, law: ControlLaw, name: str, value: float) -> tuple[Problem, ControlLaw]:
    """The problem and law whose :func:`nominal_value` of ``name`` is ``value`` (to start a continuation there).

    As :func:`apply_parameter`, except that the added gain becomes the law constant
    ``gamma`` (so that it is still a parameter of the result, with that value).
    """
    if name == GAIN and GAIN not in law.constant_values:
        return problem, gain_law(law).with_constants({GAIN: float(value)})
    return apply_parameter(problem, law, name, value)


def overridden(fixed: Mapping[str, float], parameter: ContinuationParameter, value: float) -> dict[str, float]:
    """``fixed`` with the parameter's system values at ``value`` on top."""
    return {**fixed, **parameter.overrides(value)}
