"""``analyze``: from a found control law to its averaged equations, equilibria and sync verdict.

This is the pure function behind ``crystalbox analyze --law ... --problem ...
[--const k=0.03] [--set c=0.022] [--json]``: the command parses its arguments, loads the
problem, builds the law with :func:`crystalbox.parse_infix` and the overrides mapping,
calls :func:`analyze` and prints :meth:`Analysis.format_text` or
``json.dumps(Analysis.to_json())``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from crystalbox import ControlLaw, Problem, to_infix
from crystalbox.records import json_number

from .averaging import AveragedSystem, AveragingMethod, average, reduced_trajectory_start
from .describing import effective_gain_sentence, orbit_validity
from .equilibria import EquilibriumSearch, EquilibriumSettings, find_equilibria, is_synchronised
from .overrides import apply_overrides
from .symbolic import PreparedLaw, prepare_law

logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True, kw_only=True)
class Analysis:
    """The analysis of one law on one (possibly overridden) problem.

    Attributes
    ----------
    problem
        The problem with the overrides applied.
    prepared
        The folded, simplified and classified law.
    system
        The averaged amplitude/phase system.
    search
        Its equilibria and their stability.
    synchronised
        A stable phase-locked state with all amplitudes non-zero exists.
    warnings
        Limits of validity met on the way (large gains, quadrature, collapses).
    explanations
        What the law does to each oscillator's first harmonic on the predicted orbit (the
        Bessel closed form for sin or cos of a sensor, else the describing function).
    """

    problem: Problem
    prepared: PreparedLaw
    system: AveragedSystem
    search: EquilibriumSearch
    synchronised: bool
    warnings: tuple[str, ...]
    explanations: tuple[str, ...] = ()

    @property
    def law(self) -> ControlLaw:
        return self.prepared.law

    def to_json(self) -> dict:
        """Plain JSON data: ``law, simplified, equations, state_names, equilibria, synchronised, warnings, notes,
        explanations``.

        ``equations`` is LaTeX (empty for a numerically averaged law); each equilibrium is
        ``{"state": {name: value}, "eigenvalues": [[re, im], …], "stable": bool}`` and the
        trivial state's phases are ``null`` (undefined, not a number); non-finite numbers
        are written as :func:`crystalbox.records.json_number` does.
        """
        return {
            "law": to_infix(self.law),
            "simplified": str(self.prepared.folded),
            "equations": list(self.system.latex()),
            "state_names": list(self.system.state_names),
            "equilibria": [
                {
                    "state": {name: None if v is None else json_number(v)
                              for name, v in zip(self.system.state_names, e.state)},
                    "eigenvalues": [[json_number(v.real), json_number(v.imag)] for v in e.eigenvalues],
                    "stable": e.stable,
                }
                for e in self.search.equilibria
            ],
            "synchronised": self.synchronised,
            "warnings": list(self.warnings),
            "notes": list(self.search.notes),
            "explanations": list(self.explanations),
        }

    def format_text(self) -> str:
        """A human-readable report: law, reduced equations, equilibria and stability."""
        lines = [
            f"law          {to_infix(self.law)}",
            f"simplified   {self.prepared.folded}",
            f"meaning      {self.prepared.description}",
        ]
        coefficients = self.prepared.coefficients
        if coefficients is not None:
            rows = "; ".join(" ".join(f"{v:+.4g}" for v in row) for row in coefficients.velocity)
            hint = "  (the paper's [[a0, c0], [c1, a1]])" if self.problem.network.size == 2 else ""
            lines.append(f"effective velocity coefficients D = [{rows}]{hint}")
        parameters = ", ".join(f"{n} = {v:.6g}" for n, v in self.system.parameters.items())
        lines.append(f"parameters   {parameters}")
        lines.append(f"averaged equations ({self.system.method.value}, reference frequency omega_ref = mean omega_j):")
        if self.system.method is AveragingMethod.SYMBOLIC:
            for name, rhs in zip(self.system.state_names, self.system.right_hand_sides):
                lines.append(f"  d{name}/dt = {rhs}")
        else:
            lines.append(
                f"  (no closed form; trapezoid rule over the fast phase with {self.system.quadrature_nodes} nodes)"
            )
        lines.append("equilibria:")
        for e in self.search.equilibria:
            state = ", ".join(
                f"{n} = {'undefined' if v is None else f'{v:.6g}'}" for n, v in zip(self.system.state_names, e.state)
            )
            growth = max(v.real for v in e.eigenvalues)
            extra = "" if math.isnan(e.frequency) else f", frequency {e.frequency:.6g}"
            label = "trivial (all amplitudes zero)" if e.trivial else state
            lines.append(f"  {e.stability.value:<9} {label}; largest Re(eigenvalue) {growth:+.4g}{extra}")
        for explanation in self.explanations:
            lines.append(f"on the orbit {explanation}")
        for note in self.search.notes + self.warnings:
            lines.append(f"note: {note}")
        verdict = "synchronised (a stable phase-locked state exists)" if self.synchronised else "not synchronised"
        lines.append(f"prediction   {verdict}")
        return "\n".join(lines)


def analyze(
    problem: Problem,
    law: ControlLaw,
    overrides: Mapping[str, float] | None = None,
    *,
    method: AveragingMethod = AveragingMethod.AUTO,
    settings: EquilibriumSettings = EquilibriumSettings(),
    prepared: PreparedLaw | None = None,
) -> Analysis:
    """Fold and classify a law, average the controlled network, find and classify equilibria.

    Parameters
    ----------
    problem
        The problem the law was found on.
    law
        The control law with its constant values (``--const k=0.03`` is
        ``law.with_constants({"k": 0.03})``).
    overrides
        Model parameters by name (:func:`~analysis.overrides.apply_overrides`).
    method
        Averaging path; ``auto`` is symbolic for polynomial laws.
    settings
        Equilibrium search settings.
    prepared
        ``law`` already prepared (:func:`~analysis.symbolic.prepare_law`) for the problem
        with these overrides, so that a caller which simplified it as a stage of its own
        (:func:`analysis.study.study_law`) does not simplify it twice; None prepares it here.

    Returns
    -------
    Analysis

    Raises
    ------
    crystalbox.ConfigError
        On an unknown override name or a bad value.
    crystalbox.ExpressionError
        On a law the network cannot run (a sensor it does not have).
    """
    problem = apply_overrides(problem, overrides or {})
    if prepared is None:
        prepared = prepare_law(law, problem)
    elif prepared.law != law:
        raise ValueError("prepared is the preparation of another law")
    system = average(problem, prepared, method=method)
    base = 2.0 / np.sqrt(np.asarray(problem.network.beta, dtype=float))
    starts = (reduced_trajectory_start(problem), np.concatenate((base, np.zeros(problem.network.size - 1))))
    search = find_equilibria(system, base, integration_starts=starts, settings=settings)
    synchronised = is_synchronised(search, settings.amplitude_threshold)
    # Validity is judged on the orbit the prediction is about (the stable locked state, else
    # the free oscillation), not by the law's gradient at the origin: sin ẋ0 acts with the
    # small gain 2J1(ω̄R)/(ω̄R) there, and cos ẋ1 has no gradient but a second-order effect.
    locked = [e for e in search.equilibria if e.stable and not e.trivial]
    orbit = np.asarray(locked[0].state, dtype=float) if locked else starts[1]
    warnings = list(orbit_validity(problem, prepared.law, orbit))
    explanations = effective_gain_sentence(problem, prepared.law, orbit)
    return Analysis(
        problem=problem,
        prepared=prepared,
        system=system,
        search=search,
        synchronised=synchronised,
        warnings=tuple(warnings),
        explanations=explanations,
    )
