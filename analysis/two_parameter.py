"""Two-parameter continuation of folds and Hopf points, and contour data over a parameter grid.

Curves (Govaerts, *Numerical Methods for Bifurcations of Dynamical Equilibria*, SIAM 2000,
§4.4; Kuznetsov, *Elements of Applied Bifurcation Theory*, 3rd ed., §10.3): a fold or Hopf
point is followed in two parameters as the solution curve of the minimally augmented
system ``F(x, p1, p2) = 0, g(x, p1, p2) = 0`` (:class:`~analysis.bifurcation.MinimallyAugmented`,
B = F_x for folds, B = 2F_x ⊙ I for Hopf points) with the same pseudo-arclength predictor
and bordered Newton corrector as the branches; the bordering vectors are reset after every
step. Unknowns are scaled by the widths of the two parameter intervals.

A Hopf curve is stopped where its complex pair becomes real (a Bogdanov–Takens point,
where the curve goes on as a curve of neutral saddles, which are not Hopf points).

Contours (:func:`contour_data`): for every row value of one parameter the equilibria are
continued in the other (:func:`analysis.continuation.continuation`, automatic starts), and
at every grid value the stable locked state is taken from the branches (Newton from the
branch, at the grid value); where several are stable the one continuing the previous
grid column is kept. NaN marks grid points without a stable locked state.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from crystalbox import ControlLaw, Problem
from crystalbox.records import json_number

from .averaging import AveragingMethod
from .bifurcation import MinimallyAugmented
from .branches import Curve, EndReason, PointKind, SpecialPoint
from .arclength import ContinuationProblem, ContinuationSettings, PseudoArclength, correct_start
from .continuation import Crystalbox
from .engine import Engine, continue_equilibria
from .parameters import ContinuationParameter, continuation_parameters

logger = logging.getLogger(__name__)


class _TwoParameters:
    """F and its derivatives in scaled unknowns ``z = (x, p1/s1, p2/s2)``."""

    def __init__(self, first: ContinuationProblem, second: ContinuationProblem) -> None:
        self.first, self.second = first, second
        self.s1, self.s2 = first.scale, second.scale
        self.size, self.dimension = first.size, first.dimension

    def overrides(self, z: np.ndarray) -> dict[str, float]:
        return {**self.first.fixed, **self.first.parameter.overrides(z[-2] * self.s1),
                **self.second.parameter.overrides(z[-1] * self.s2)}

    def residual(self, z: np.ndarray) -> np.ndarray:
        return self.first.system.vector_field(z[:-2], self.overrides(z))

    def state_jacobian(self, z: np.ndarray) -> np.ndarray:
        return self.first.system.jacobian(z[:-2], self.overrides(z))

    def full_jacobian(self, z: np.ndarray) -> np.ndarray:
        values = self.overrides(z)
        return np.column_stack((
            self.first.system.jacobian(z[:-2], values),
            self.s1 * self.first.derivative_with(z[:-2], values),
            self.s2 * self.second.derivative_with(z[:-2], values),
        ))

    def inside(self, z: np.ndarray) -> EndReason | None:
        p1, p2 = z[-2] * self.s1, z[-1] * self.s2
        (a, b), (c, d) = self.first.bounds, self.second.bounds
        return None if (a <= p1 <= b and c <= p2 <= d) else EndReason.PARAMETER_BOUND

    def admissible(self, z: np.ndarray) -> bool:
        return bool(np.all(np.isfinite(z)) and np.all(z[: self.size] > 0))


def _is_hopf(eigenvalues: np.ndarray) -> bool:
    pair = [e for e in eigenvalues if abs(e.imag) > 1e-8]
    if not pair:
        return False
    return min(abs(e.real) for e in pair) < 1e-6 * max(1.0, float(np.max(np.abs(eigenvalues))))


def continue_curve(
    problem: ContinuationProblem,
    point: SpecialPoint,
    second: ContinuationParameter,
    bounds: tuple[float, float],
    settings: ContinuationSettings = ContinuationSettings(),
    *,
    algorithm: PseudoArclength = PseudoArclength(),
) -> Curve:
    """Follow a located fold or Hopf point of ``problem`` in its parameter and ``second``.

    Parameters
    ----------
    problem
        The one-parameter problem the point was found on.
    point
        A FOLD or HOPF special point of it.
    second
        The second parameter, on the same averaged system (see
        :func:`analysis.parameters.continuation_parameters`).
    bounds
        Interval of the second parameter; the first keeps ``problem.bounds``.
    settings
        Steps and tolerances (the branch settings are reused).
    algorithm
        Predictor and corrector.

    Returns
    -------
    Curve
        ``parameters = (problem.name, second.name)``, points in curve order.

    Raises
    ------
    ValueError
        For a point that is not a fold or Hopf point.
    """
    if point.kind not in (PointKind.FOLD, PointKind.HOPF):
        raise ValueError(f"only folds and Hopf points have two-parameter curves, not {point.kind}")
    other = ContinuationProblem(system=problem.system, parameter=second, bounds=bounds, fixed=problem.fixed)
    two = _TwoParameters(problem, other)
    z0 = np.concatenate((np.array(point.state), [point.value / two.s1, second.value / two.s2]))
    # The point was found at the second parameter's own value.
    augmented = MinimallyAugmented(point.kind, two.residual, two.full_jacobian, two.state_jacobian, z0)
    halves = []
    for direction in (1, -1):
        zs, end = _follow(two, augmented, z0, direction, settings, algorithm, point.kind)
        halves.append((zs, end))
        if end is EndReason.CLOSED:
            break
    forward, forward_end = halves[0]
    if forward_end is EndReason.CLOSED:
        zs, ends = forward, (EndReason.CLOSED, EndReason.CLOSED)
    else:
        backward, backward_end = halves[1]
        zs, ends = backward[::-1][:-1] + forward, (backward_end, forward_end)
    zs_array = np.array(zs)
    values = np.column_stack((zs_array[:, -2] * two.s1, zs_array[:, -1] * two.s2))
    return Curve(kind=point.kind, parameters=(problem.name, second.name), values=values, states=zs_array[:, :-2],
                 ends=ends)


def _follow(two: _TwoParameters, augmented: MinimallyAugmented, z0: np.ndarray, direction: int,
            settings: ContinuationSettings, algorithm: PseudoArclength,
            kind: PointKind) -> tuple[list[np.ndarray], EndReason]:
    augmented.rebase(z0)
    z = z0.copy()
    t = algorithm.tangent(augmented.jacobian(z), None)
    if t[-1] * direction < 0:
        t = -t
    points = [z.copy()]
    ds = settings.step
    cos_turn = math.cos(settings.max_turn)
    travelled = 0.0
    phases = slice(two.size, two.dimension)
    for _ in range(settings.max_steps):
        while True:
            result = algorithm.solve(
                augmented.residual, augmented.jacobian, z + ds * t, t, t @ z + ds, tolerance=settings.tolerance,
                max_iterations=settings.max_iterations, admissible=two.admissible, max_change=3.0 * ds,
            )
            if result.converged:
                t_new = algorithm.tangent(augmented.jacobian(result.z), t)
                if t_new @ t >= cos_turn or ds <= 2 * settings.min_step:
                    break
            ds *= 0.5
            if ds < settings.min_step:
                return points, EndReason.CORRECTOR_FAILED
        z_new = result.z
        if two.inside(z_new) is not None:
            return points, EndReason.PARAMETER_BOUND
        if np.min(z_new[: two.size]) < settings.amplitude_floor:
            points.append(z_new)
            return points, EndReason.ZERO_AMPLITUDE
        if kind is PointKind.HOPF:
            eigenvalues = np.linalg.eigvals(two.state_jacobian(z_new))
            if not _is_hopf(eigenvalues):
                logger.info("Hopf curve stops where its pair becomes real (Bogdanov-Takens point)")
                return points, EndReason.CORRECTOR_FAILED
        points.append(z_new)
        travelled += ds
        if travelled > 4 * settings.max_step:
            shifted = z0.copy()
            shifted[phases] += 2 * math.pi * np.round((z_new[phases] - z0[phases]) / (2 * math.pi))
            if np.linalg.norm(z_new - shifted) < 0.5 * ds:
                points.append(shifted)
                return points, EndReason.CLOSED
        z, t = z_new, t_new
        augmented.rebase(z)
        if result.iterations <= 3:
            ds = min(ds * settings.growth, settings.max_step)
    return points, EndReason.MAX_STEPS


def curves_of(problem: ContinuationProblem, points: Sequence[SpecialPoint], second: ContinuationParameter,
              bounds: tuple[float, float],
              settings: ContinuationSettings = ContinuationSettings()) -> tuple[Curve, ...]:
    """Two-parameter curves through every located fold and Hopf point of a result.

    A point already lying on a computed curve of its kind (within 1e-6 in both parameters
    and the state) is skipped, so a fold found twice gives one curve.
    """
    curves: list[Curve] = []
    for point in points:
        if point.kind not in (PointKind.FOLD, PointKind.HOPF) or not point.located:
            continue
        target = np.array([point.value, second.value])
        duplicate = False
        for curve in curves:
            if curve.kind is point.kind and len(curve):
                gaps = np.max(np.abs(curve.values - target), axis=1)
                if np.min(gaps) < 1e-6 * max(1.0, float(np.max(np.abs(target)))):
                    duplicate = True
                    break
        if not duplicate:
            curves.append(continue_curve(problem, point, second, bounds, settings))
    return tuple(curves)


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class ContourData:
    """The stable locked state over a grid of two parameters.

    Attributes
    ----------
    parameters
        ``(row parameter, column parameter)``, e.g. ``("c", "k")``.
    rows, columns
        Grid values, shapes (n_r,) and (n_c,).
    state_names
        ``("R0", "R1", "psi1")`` for two oscillators.
    states
        (n_r, n_c, d); NaN where no stable locked state exists. Phases are wrapped into
        (−π, π].
    stable_count
        (n_r, n_c): number of distinct stable locked states (bistability shows as 2).
    """

    parameters: tuple[str, str]
    rows: np.ndarray
    columns: np.ndarray
    state_names: tuple[str, ...]
    states: np.ndarray
    stable_count: np.ndarray

    def component(self, name: str) -> np.ndarray:
        """(n_r, n_c) values of one state component (``"R0"``, ``"psi1"``, ...)."""
        if name not in self.state_names:
            raise ValueError(f"no component {name!r}; components are {', '.join(self.state_names)}")
        return self.states[:, :, self.state_names.index(name)]

    def to_json(self) -> dict:
        """Plain-JSON form (non-finite numbers as in :func:`crystalbox.records.json_number`: ``"nan"``
        where no stable locked state exists)."""

        def clean(a: np.ndarray) -> list:
            return [[json_number(v) for v in row] for row in a]

        return {
            "parameters": list(self.parameters),
            "rows": [float(v) for v in self.rows],
            "columns": [float(v) for v in self.columns],
            "state_names": list(self.state_names),
            "components": {n: clean(self.component(n)) for n in self.state_names},
            "stable_count": [[int(v) for v in row] for row in self.stable_count],
        }


def contour_data(
    problem: Problem,
    law: ControlLaw,
    rows: tuple[str, Sequence[float]],
    columns: tuple[str, Sequence[float]],
    settings: ContinuationSettings = ContinuationSettings(),
    *,
    method: AveragingMethod = AveragingMethod.AUTO,
    engine: Engine | None = None,
) -> ContourData:
    """R0, R1, ψ1 (…) of the stable locked state over a (row, column) parameter grid.

    Parameters
    ----------
    problem, law
        The problem and the law with its constant values.
    rows
        ``(name, values)`` of the row parameter, e.g. ``("c", np.linspace(0, 0.05, 11))``.
    columns
        ``(name, values)`` of the column parameter, continued along each row, e.g. ``("k", ...)``.
    settings
        Tolerances of the corrections at the grid points (and, without ``engine``, the
        native engine's settings).
    method
        Averaging path.
    engine
        The engine continuing each row; by default the native engine with ``settings``.

    Returns
    -------
    ContourData
    """
    row_name, row_values = rows[0], np.asarray(rows[1], dtype=float)
    column_name, column_values = columns[0], np.asarray(columns[1], dtype=float)
    if row_values.ndim != 1 or column_values.ndim != 1 or len(column_values) < 2:
        raise ValueError("rows and columns need 1-D value sequences (at least two columns)")
    system, (row_parameter, column_parameter) = continuation_parameters(
        problem, law, (row_name, column_name), method=method
    )
    bounds = (float(column_values.min()), float(column_values.max()))
    engine = Crystalbox(settings) if engine is None else engine
    d = system.dimension
    n = system.size
    states = np.full((len(row_values), len(column_values), d), np.nan)
    counts = np.zeros((len(row_values), len(column_values)), dtype=int)
    for i, row_value in enumerate(row_values):
        one = ContinuationProblem(system=system, parameter=column_parameter, bounds=bounds,
                                  fixed=row_parameter.overrides(row_value))
        result = continue_equilibria(one, engine=engine)
        previous = None
        for j, value in enumerate(column_values):
            found = _stable_states(one, result.branches, float(value), settings)
            counts[i, j] = len(found)
            if not found:
                previous = None
                continue
            if previous is not None:
                chosen = min(found, key=lambda s: float(np.linalg.norm(s[:n] - previous[:n])))
            else:
                chosen = max(found, key=lambda s: float(np.min(s[:n])))
            previous = chosen
            out = chosen.copy()
            out[n:] = np.remainder(out[n:] + math.pi, 2 * math.pi) - math.pi
            states[i, j] = out
    return ContourData(parameters=(row_name, column_name), rows=row_values, columns=column_values,
                       state_names=system.state_names, states=states, stable_count=counts)


def _stable_states(problem: ContinuationProblem, branches, value: float,
                   settings: ContinuationSettings) -> list[np.ndarray]:
    found: list[np.ndarray] = []
    n = problem.size
    for branch in branches:
        for k in range(len(branch) - 1):
            a, b = branch.values[k], branch.values[k + 1]
            if not min(a, b) - 1e-12 <= value <= max(a, b) + 1e-12:
                continue
            if not (branch.stable[k] or branch.stable[k + 1]):
                continue
            fraction = 0.0 if a == b else (value - a) / (b - a)
            guess = branch.states[k] + fraction * (branch.states[k + 1] - branch.states[k])
            state = correct_start(problem, guess, value, settings)
            if state is None:
                continue
            if not np.all(problem.eigenvalues(state, value).real < -settings.stability_tolerance):
                continue
            wrapped = np.remainder(state[n:] - math.pi, 2 * math.pi)
            duplicate = any(
                np.max(np.abs(state[:n] - s[:n])) < 1e-7
                and np.max(np.abs(np.remainder(s[n:] - math.pi, 2 * math.pi) - wrapped)) < 1e-7
                for s in found
            )
            if not duplicate:
                found.append(state)
    return found
