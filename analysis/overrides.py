"""Model parameters overridden by name (``--set c=0.022``) on a frozen problem.

Names
-----
``c``
    The coupling constant ``c2`` of the diffusive velocity coupling (the paper's ``c``).
``c1``, ``c2``
    The position and velocity coupling constants themselves.
``omega<j>``, ``alpha<j>``, ``beta<j>``
    Oscillator j's frequency, van der Pol gain, nonlinearity.
``alpha``, ``beta``
    Set for every oscillator.

Per-oscillator names are applied after the all-oscillator ones, whatever the order in
the mapping, so ``{"alpha": 0.1, "alpha1": 0.2}`` means α = (0.1, 0.2).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import replace

from crystalbox import ConfigError, Problem

_INDEXED = re.compile(r"^(omega|alpha|beta)(0|[1-9][0-9]*)$")
_GLOBAL = ("alpha", "beta")
_COUPLING = {"c": "c2", "c1": "c1", "c2": "c2"}


def override_names(size: int) -> tuple[str, ...]:
    """Every name :func:`apply_overrides` accepts for an N-oscillator problem."""
    indexed = [f"{kind}{j}" for kind in ("omega", "alpha", "beta") for j in range(size)]
    return ("c", "c1", "c2", "alpha", "beta", *indexed)


def apply_overrides(problem: Problem, overrides: Mapping[str, float]) -> Problem:
    """A copy of ``problem`` with model parameters replaced by name.

    Parameters
    ----------
    problem
        The problem; it is not modified.
    overrides
        ``{name: value}`` with the names of the module docstring.

    Returns
    -------
    Problem
        The same problem when ``overrides`` is empty.

    Raises
    ------
    ConfigError
        Naming an unknown name (with the known ones), an oscillator index out of range,
        a non-finite value, or a frequency or ``beta`` that is not positive.
    """
    network = problem.network
    size = network.size
    vectors = {"omega": list(network.omega), "alpha": list(network.alpha), "beta": list(network.beta)}
    couplings = {"c1": network.c1, "c2": network.c2}
    indexed: list[tuple[str, int, float]] = []
    for name, raw in overrides.items():
        if isinstance(raw, bool) or not isinstance(raw, (int, float)) or not math.isfinite(raw):
            raise ConfigError(f"override {name} must be a finite number, got {raw!r}")
        value = float(raw)
        match = _INDEXED.match(name) if isinstance(name, str) else None
        if name in _COUPLING:
            couplings[_COUPLING[name]] = value
        elif name in _GLOBAL:
            vectors[name] = [value] * size
        elif match:
            index = int(match.group(2))
            if index >= size:
                raise ConfigError(f"override {name}: the network has {size} oscillators (indices 0 to {size - 1})")
            indexed.append((match.group(1), index, value))
        else:
            raise ConfigError(f"unknown model parameter {name!r}; known: {', '.join(override_names(size))}")
    for kind, index, value in indexed:
        vectors[kind][index] = value
    for kind in ("omega", "beta"):
        for j, value in enumerate(vectors[kind]):
            if not value > 0:
                raise ConfigError(f"override {kind}{j} must be > 0, got {value}")
    if not overrides:
        return problem
    network = replace(
        network,
        omega=tuple(vectors["omega"]),
        alpha=tuple(vectors["alpha"]),
        beta=tuple(vectors["beta"]),
        c1=couplings["c1"],
        c2=couplings["c2"],
    )
    return replace(problem, network=network)
