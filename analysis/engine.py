"""The engine seam: one continuation call, the engine an argument.

An engine is a small object with a tiny contract (:class:`Engine`): a ``name`` and
``run(problem, *, starts=None) -> ContinuationResult``. Its settings are its own fields,
fixed when it is made, as a diffrax solver or a BifurcationKit algorithm carries its
options. Two engines implement it and return the same result type:

* :data:`~analysis.continuation.CRYSTALBOX` (:class:`~analysis.continuation.Crystalbox`)
  — the native pseudo-arclength engine, always available;
* :class:`~analysis.auto07p.AutoEngine` — AUTO-07p, where Debian's ``auto-07p`` and a
  Fortran compiler are installed; a run raises :class:`~analysis.auto07p.Auto07pError`
  naming what is missing otherwise (availability is the engine's concern).

Everything that continues equilibria in one parameter goes through
:func:`continue_equilibria` (a :class:`~analysis.arclength.ContinuationProblem`) or
:func:`continue_law` (a law on a problem): the command line, the study of a front and
its contour grid. No code here asks which engine it has.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Protocol, runtime_checkable

import numpy as np

from crystalbox import ControlLaw, Problem

from .arclength import ContinuationProblem
from .averaging import AveragingMethod
from .branches import ContinuationResult, PointKind, SpecialPoint
from .continuation import CRYSTALBOX
from .lyapunov import Criticality, hopf_lyapunov
from .parameters import continuation_parameter

#: ``(parameter value, state)`` equilibria a continuation starts from.
Starts = Sequence[tuple[float, np.ndarray]]


@runtime_checkable
class Engine(Protocol):
    """What a continuation engine is: a name and one method.

    Attributes
    ----------
    name
        Stored in :attr:`ContinuationResult.engine` and :attr:`SpecialPoint.engine`
        (``"crystalbox"``, ``"auto07p"``).
    """

    name: str

    def run(self, problem: ContinuationProblem, *, starts: Starts | None = None) -> ContinuationResult:
        """Continue the equilibria of ``problem`` through ``starts`` (default: the engine's own search).

        A start already on a computed branch is skipped; every branch ends at a bound, a
        zero amplitude, a return to its start or the engine's step budget.
        """
        ...


def continue_equilibria(problem: ContinuationProblem, *, engine: Engine = CRYSTALBOX,
                        starts: Starts | None = None) -> ContinuationResult:
    """Continue the equilibria of an averaged system in one parameter with ``engine``.

    Parameters
    ----------
    problem
        System, parameter, bounds and fixed values.
    engine
        The engine object; its settings are its fields.
    starts
        ``(value, state)`` equilibria to start from; by default the multi-start Newton of
        :func:`analysis.arclength.start_points`.

    Returns
    -------
    ContinuationResult
        ``engine`` = ``engine.name``.

    Raises
    ------
    crystalbox.CrystalboxError
        When the engine cannot run here (for AUTO-07p: :class:`~analysis.auto07p.Auto07pError`
        naming the missing package or compiler, or the failing compile or run).
    """
    return with_criticality(problem, engine.run(problem, starts=starts))


def with_criticality(problem: ContinuationProblem, result: ContinuationResult) -> ContinuationResult:
    """``result`` with the first Lyapunov coefficient and the criticality of every Hopf point.

    Computed here, after any engine, so that both engines' Hopf points say the same
    (:func:`analysis.lyapunov.hopf_lyapunov`); a point where it cannot be computed (the
    pair is not on the imaginary axis to the tolerance, a singular Jacobian) keeps None.
    """
    branches = []
    for branch in result.branches:
        points = []
        for point in branch.special_points:
            if point.kind is PointKind.HOPF and point.located:
                point = _classified(problem, point)
            points.append(point)
        branches.append(replace(branch, special_points=tuple(points)))
    return replace(result, branches=tuple(branches))


def _classified(problem: ContinuationProblem, point: SpecialPoint) -> SpecialPoint:
    try:
        form = hopf_lyapunov(problem, np.asarray(point.state), point.value)
    except (ValueError, ArithmeticError, np.linalg.LinAlgError):
        return point
    l1 = form.lyapunov
    if l1.criticality is Criticality.SUPER:
        what = ("supercritical (first Lyapunov coefficient l1 = "
                f"{l1.coefficient:.4g} < 0): a stable limit cycle is born on the side where the locked state is "
                "unstable; it grows like the square root of the distance")
    elif l1.criticality is Criticality.SUB:
        what = (f"subcritical (l1 = {l1.coefficient:.4g} > 0): an unstable limit cycle exists on the side where "
                "the locked state is stable; crossing the point the system jumps to a distant attractor")
    else:
        what = f"degenerate (l1 = {l1.coefficient:.3g} within its error {l1.error:.2g} of 0: a Bautin point?)"
    return replace(point, lyapunov=l1.coefficient, criticality=str(l1.criticality),
                   meaning=f"{point.meaning}; {what}")


def continue_law(
    problem: Problem,
    law: ControlLaw,
    parameter: str,
    bounds: tuple[float, float],
    *,
    engine: Engine = CRYSTALBOX,
    method: AveragingMethod = AveragingMethod.AUTO,
) -> ContinuationResult:
    """Average a law on a problem and continue its equilibria in one parameter.

    The pure function behind ``crystalbox analyze --law ... --problem ... --continue k
    --range 0:0.2 [--set c=0.022] [--engine auto07p] --json``: the command applies the
    overrides to the problem (:func:`analysis.apply_overrides`), builds the law and the
    engine, calls this and prints ``json.dumps(result.to_json())``.

    Parameters
    ----------
    problem
        The problem, overrides applied.
    law
        The control law with its constant values.
    parameter
        A name of :func:`analysis.parameters.parameter_names`: a law constant, ``gamma``,
        ``c``, ``c1`` or ``delta_omega``.
    bounds
        ``(low, high)`` of the parameter.
    engine
        :data:`~analysis.continuation.CRYSTALBOX` (default) or an
        :class:`~analysis.auto07p.AutoEngine`.
    method
        Averaging path.

    Returns
    -------
    ContinuationResult

    Raises
    ------
    crystalbox.ConfigError
        On a parameter name the law and problem do not have.
    crystalbox.CrystalboxError
        When the engine cannot run (see :func:`continue_equilibria`).
    ValueError
        On bad bounds.
    """
    system, continued = continuation_parameter(problem, law, parameter, method=method)
    return continue_equilibria(ContinuationProblem(system=system, parameter=continued, bounds=bounds), engine=engine)
