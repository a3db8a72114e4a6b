"""The Arnold tongue of the uncontrolled network: where the two oscillators lock.

The paper (its figure of ΔΩ against Δω for several c) finds the region of
synchronisation by simulating the uncontrolled pair over a grid of detunings
``Δω = ω1 − ω0`` and couplings ``c`` and measuring the observed frequency difference;
the plateau ``ΔΩ = 0`` is the tongue. This module does the same with an injected
evaluator (the command passes the fast kernel or the worker pool), so the numerics stay
independent of how simulations are run.

For weak diffusive velocity coupling the phase reduction gives Adler's equation,
locking for ``|Δω| < c`` at these parameters (the uncontrolled ``|ΔΩ|`` outside is
``sqrt(Δω² − c²)``), which the figure draws as the reference boundary.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from crystalbox import Problem
from crystalbox.evaluator import Evaluator, evaluate_pairs
from crystalbox.evaluation import UNCONTROLLED

from .overrides import apply_overrides



@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class ArnoldTongue:
    """Observed frequency difference of the uncontrolled pair over a (Δω, c) grid.

    ``frequency_difference[i, j]`` is ``|Ω1 − Ω0|`` at ``couplings[i]``,
    ``detunings[j]`` (NaN where the simulation failed).
    """

    detunings: np.ndarray
    couplings: np.ndarray
    frequency_difference: np.ndarray
    base_omega: float

    def locked(self, threshold: float) -> np.ndarray:
        """Grid points with ``|ΔΩ| <= threshold``."""
        return np.abs(self.frequency_difference) <= threshold


def arnold_tongue(
    problem: Problem,
    evaluator: Evaluator,
    detunings: Sequence[float],
    couplings: Sequence[float],
) -> ArnoldTongue:
    """Simulate the uncontrolled two-oscillator problem over a detuning × coupling grid.

    Parameters
    ----------
    problem
        A two-oscillator problem; ω0 stays, ω1 = ω0 + Δω, c2 = c.
    evaluator
        Scores the grid's simulations (one batch per grid point's problem).
    detunings, couplings
        Grid values of Δω and c.

    Raises
    ------
    ValueError
        If the problem does not have two oscillators or a grid is empty.
    """
    if problem.network.size != 2:
        raise ValueError(f"the Arnold tongue is drawn for two oscillators, the problem has {problem.network.size}")
    detunings = np.asarray(detunings, dtype=float)
    couplings = np.asarray(couplings, dtype=float)
    if detunings.size == 0 or couplings.size == 0:
        raise ValueError("the detuning and coupling grids must not be empty")
    base = float(problem.network.omega[0])
    pairs = [
        (apply_overrides(problem, {"omega1": base + d, "c": c}), UNCONTROLLED)
        for c in couplings.tolist()
        for d in detunings.tolist()
    ]
    evaluations = evaluate_pairs(evaluator, pairs)
    spread = np.array(
        [abs(e.omega[1] - e.omega[0]) if e.penalty is None else np.nan for e in evaluations], dtype=float
    )
    return ArnoldTongue(
        detunings=detunings,
        couplings=couplings,
        frequency_difference=spread.reshape(couplings.size, detunings.size),
        base_omega=base,
    )
