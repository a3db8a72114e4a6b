"""The AUTO-07p engine object: :class:`AutoEngine`, one implementation of :class:`analysis.engine.Engine`."""

from __future__ import annotations

import logging
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np

from ..arclength import ContinuationProblem, ContinuationSettings, start_points
from ..averaging import AMPLITUDE_FLOOR
from ..branches import Branch, ContinuationResult
from .assembly import HalfBranch, assemble_branch, closure_index, half_from_output, on_branch, truncate
from .build import build, require_auto07p, run_auto
from .codegen import AutoProblem, constants_file, equation_file
from .parse import parse_diagnostics, parse_diagram
from .settings import ENGINE, AutoSettings

logger = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class AutoEngine:
    """AUTO-07p as a continuation engine (``engine=AutoEngine()``).

    Each start ``(value, state)`` is continued by AUTO in both directions until a
    parameter bound, a zero amplitude, AUTO's step budget or a return to the start; a
    start on a branch already computed is skipped. Without given starts, the starts are
    the native multi-start Newton equilibria (:func:`analysis.arclength.start_points`),
    so both engines trace the same branches.

    Parameters
    ----------
    settings
        AUTO constants and run limits.
    start_search
        Settings of the start search (``start_values``, tolerance, amplitude floor) when
        no starts are given.

    Notes
    -----
    Needs Debian's ``auto-07p`` (or ``$AUTO_DIR``) and a Fortran compiler (``$FC``,
    default gfortran); :meth:`run` raises :class:`Auto07pError` naming what is missing.
    """

    settings: AutoSettings = AutoSettings()
    start_search: ContinuationSettings = ContinuationSettings()
    name: ClassVar[str] = ENGINE

    def run(self, problem: ContinuationProblem, *,
            starts: Sequence[tuple[float, np.ndarray]] | None = None) -> ContinuationResult:
        """Continue the equilibria of ``problem`` with AUTO-07p.

        Parameters
        ----------
        problem
            System (symbolic or numerical averaging path), parameter (a raw system
            parameter or an affine direction such as ``delta_omega``), bounds, fixed values.
        starts
            ``(value, state)`` equilibria with positive amplitudes inside the bounds.

        Returns
        -------
        ContinuationResult
            ``engine="auto07p"``; special points from AUTO's labels (fold, Hopf, branch and
            end points), eigenvalues from ``fort.9``, residuals recomputed with
            :meth:`AveragedSystem.vector_field`.

        Raises
        ------
        Auto07pError
            AUTO or the compiler missing, or a compile or run failure (with AUTO's output).
        ValueError
            A start outside the bounds, of the wrong size, or with an amplitude <= 0.
        """
        system = problem.system
        low, high = problem.bounds
        checked = None if starts is None else [self._checked(problem, value, state) for value, state in starts]
        require_auto07p()
        if checked is None:
            checked = [(value, np.asarray(state, dtype=float)) for value, state in start_points(problem,
                                                                                                self.start_search)]
        auto = equation_file(system, problem.parameter, fixed=problem.fixed)
        branches: list[Branch] = []
        settings = self.settings
        with tempfile.TemporaryDirectory(prefix="crystalbox-auto-") as scratch:
            directory = Path(settings.workdir) if settings.workdir is not None else Path(scratch)
            directory.mkdir(parents=True, exist_ok=True)
            began = time.perf_counter()
            exe = build(auto, directory, timeout=settings.timeout)
            logger.debug("AUTO equation file for %s compiled in %.2f s", problem.name, time.perf_counter() - began)
            for number, (value, state) in enumerate(checked):
                point = np.concatenate(([value], state))
                if any(on_branch(point, b, system.size, settings.max_step / 10) for b in branches):
                    logger.debug("start %d lies on a branch already computed; skipped", number)
                    continue
                branch_dir = directory / f"start{number}"
                branch_dir.mkdir(exist_ok=True)
                forward = self._direction(exe, auto, state, value, (low, high), 1, branch_dir)
                closed = False
                backward = None
                if settings.closure_tolerance is not None:
                    cut = closure_index(forward, system.size, settings.closure_tolerance)
                    if cut is not None:
                        closed = True
                        forward = truncate(forward, cut)
                if not closed:
                    backward = self._direction(exe, auto, state, value, (low, high), -1, branch_dir)
                branches.append(
                    assemble_branch(system, auto, backward, forward, closed, len(branches), (low, high), settings)
                )
        return ContinuationResult(
            parameter=auto.parameter.name, bounds=(low, high), state_names=system.state_names,
            fixed=dict(auto.values), branches=tuple(branches), engine=ENGINE,
        )

    @staticmethod
    def _checked(problem: ContinuationProblem, value: float, state) -> tuple[float, np.ndarray]:
        state = np.asarray(state, dtype=float)
        system = problem.system
        if state.shape != (system.dimension,) or not np.all(np.isfinite(state)):
            raise ValueError(f"a start state must be {system.dimension} finite numbers, got {state}")
        if np.any(state[: system.size] <= AMPLITUDE_FLOOR):
            raise ValueError(f"start amplitudes must be positive (polar coordinates), got {state}")
        low, high = problem.bounds
        if not low <= float(value) <= high:
            raise ValueError(f"start value {problem.name} = {value} outside the bounds {problem.bounds}")
        return float(value), state

    def _direction(self, exe: Path, auto: AutoProblem, start: np.ndarray, value: float,
                   bounds: tuple[float, float], direction: int, directory: Path) -> HalfBranch:
        """One AUTO run from ``start`` (``direction`` +1: DS > 0, −1: DS < 0)."""
        run_dir = directory / ("forward" if direction > 0 else "backward")
        constants = constants_file(auto, start, value, bounds, direction=direction, settings=self.settings)
        fort7, fort9 = run_auto(exe, constants, run_dir, name=auto.name, timeout=self.settings.timeout)
        return half_from_output(parse_diagram(fort7), parse_diagnostics(fort9), auto, bounds, self.settings,
                                str(run_dir))
