"""The regime of the averaged system over a parameter range, decided from all its attractors.

A continuation in one parameter gives the stationary states (phase-locked equilibria, the
trivial state) and, from every Hopf point, the cycle born there (:mod:`analysis.cycles`):
a *libration* (ψ oscillates, the pair stays frequency-locked on average) until its
smallest amplitude reaches zero, a *rotation* (ψ slips: the pair drifts) beyond. Which of
them attract decides what a user sees, so the regime at a parameter value is read off
every stable object that exists there:

``phase_locked``
    a stable equilibrium with every amplitude above ``quench_fraction`` of the
    oscillator's uncontrolled amplitude 2/√β;
``libration``
    no such equilibrium, but a stable libration cycle;
``quenched``
    neither, but a stable equilibrium with an amplitude below that fraction, or a stable
    trivial state (amplitude death);
``drifting``
    none of the above: what attracts is a rotation (a stable rotation cycle, or motion
    the continuation does not follow, which for two oscillators in the plane of ψ is a
    rotation).

The order is the order of precedence where several attractors coexist; a region lists
them all (``attractors``), so bistability shows. Region edges are snapped to the located
special point that causes them (a fold, a Hopf point, a cycle's end or fold), so the
edges reported are the computed critical values, not grid positions.
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from crystalbox.records import json_number

from .branches import ContinuationResult, PointKind, SpecialPoint


class Regime(enum.StrEnum):
    """What the averaged system does at a parameter value (see the module docstring)."""

    PHASE_LOCKED = "phase_locked"
    LIBRATION = "libration"
    QUENCHED = "quenched"
    DRIFTING = "drifting"

    @property
    def frequency_locked(self) -> bool:
        """Whether the oscillators share one mean frequency (ψ bounded)."""
        return self in (Regime.PHASE_LOCKED, Regime.LIBRATION)


#: Precedence where attractors coexist (first wins).
PRECEDENCE = (Regime.PHASE_LOCKED, Regime.LIBRATION, Regime.QUENCHED, Regime.DRIFTING)


@dataclass(frozen=True, slots=True, kw_only=True)
class StableSegment:
    """A parameter interval on which one stable object of the averaged system exists.

    ``low <= high``; ``regime`` is what the object is (phase-locked or quenched equilibrium,
    libration or rotation cycle, trivial state).
    """

    low: float
    high: float
    regime: Regime
    quench_level: bool = False  # one end is where an amplitude crosses the quench level

    def covers(self, value: float, tolerance: float = 0.0) -> bool:
        return self.low - tolerance <= value <= self.high + tolerance


@dataclass(frozen=True, slots=True, kw_only=True)
class Region:
    """A maximal interval of one regime; ``attractors`` every stable kind found inside."""

    low: float
    high: float
    regime: Regime
    attractors: tuple[Regime, ...]

    def to_json(self) -> dict:
        """``{from, to, regime, attractors}``."""
        return {"from": json_number(self.low), "to": json_number(self.high), "regime": str(self.regime),
                "attractors": [str(a) for a in self.attractors]}


@dataclass(frozen=True, slots=True, kw_only=True)
class Edge:
    """Where the regime changes: ``below`` for values just below ``value``, ``above`` just above.

    ``point`` is the special point that causes it. Without one, ``cause`` says what the
    edge is: ``quench_level`` (an amplitude of the stable state crosses the quench level,
    linearly interpolated between branch points), ``segment_end`` (a stable stretch
    ends without a located point) or ``unexplained`` (the midpoint of two samples,
    ``located`` False).
    """

    value: float
    below: Regime
    above: Regime
    point: SpecialPoint | None
    located: bool
    cause: str = ""

    @property
    def kind(self) -> str:
        return str(self.point.kind) if self.point is not None else (self.cause or "unexplained")


@dataclass(frozen=True, slots=True, kw_only=True)
class RegimeMap:
    """The regimes over ``bounds`` in ``parameter``.

    ``source`` says what decided them: ``averaged`` (the averaged system's attractors),
    ``full_orbit`` (the full system's periodic orbit, for a law averaging does not see)
    or ``harmonic_balance`` (the locked orbit's existence only).
    """

    parameter: str
    bounds: tuple[float, float]
    regions: tuple[Region, ...]
    edges: tuple[Edge, ...]
    source: str = "averaged"

    def regime_at(self, value: float) -> Regime | None:
        return next((r.regime for r in self.regions if r.low <= value <= r.high), None)

    def to_json(self) -> list[dict]:
        """The ``regions`` list."""
        return [region.to_json() for region in self.regions]


def equilibrium_segments(result: ContinuationResult, quench_amplitudes: Sequence[float]) -> list[StableSegment]:
    """The stable stretches of the equilibrium branches, phase-locked or quenched.

    A stretch between two neighbouring stable points with every amplitude positive; it is
    quenched where an amplitude lies below ``quench_amplitudes[j]`` at both ends. Where
    stability changes between two neighbours at a located fold, Hopf or branch point of
    the branch, the stretch reaches that point, so that regions end at the critical value
    itself and not at the last stable point of the continuation.
    """
    size = sum(1 for name in result.state_names if name.startswith("R"))
    floor = np.asarray(quench_amplitudes, dtype=float)
    causes = (PointKind.FOLD, PointKind.HOPF, PointKind.BRANCH)
    segments = []
    for branch in result.branches:
        values, states, stable = branch.values, branch.states, branch.stable
        points = [p for p in branch.special_points if p.kind in causes]
        for i in range(len(branch) - 1):
            ends = states[i: i + 2, :size]
            if not np.all(ends > 0) or not (stable[i] or stable[i + 1]):
                continue
            below_floor = ends < floor
            quenched = bool(np.any(np.all(below_floor, axis=0)))
            regime = Regime.QUENCHED if quenched else Regime.PHASE_LOCKED
            if stable[i] and stable[i + 1]:
                crossing = np.flatnonzero(below_floor[0] != below_floor[1])
                if crossing.size:
                    # An amplitude crosses the quench level between the two points: split there.
                    j = int(crossing[0])
                    share = (floor[j] - ends[0, j]) / (ends[1, j] - ends[0, j])
                    cut = float(values[i] + share * (values[i + 1] - values[i]))
                    first = Regime.QUENCHED if below_floor[0].any() else Regime.PHASE_LOCKED
                    second = Regime.QUENCHED if below_floor[1].any() else Regime.PHASE_LOCKED
                    for a, b, regime in ((float(values[i]), cut, first), (cut, float(values[i + 1]), second)):
                        segments.append(StableSegment(low=min(a, b), high=max(a, b), regime=regime,
                                                      quench_level=True))
                    continue
                low, high = sorted((float(values[i]), float(values[i + 1])))
                segments.append(StableSegment(low=low, high=high, regime=regime))
                continue
            kept = float(values[i] if stable[i] else values[i + 1])
            gap = abs(float(values[i + 1] - values[i]))
            nearest = min(points, default=None,
                          key=lambda p: abs(p.value - 0.5 * (values[i] + values[i + 1])))
            if nearest is not None and abs(nearest.value - kept) <= gap + 1e-12 * (1.0 + abs(kept)):
                low, high = sorted((kept, float(nearest.value)))
                segments.append(StableSegment(low=low, high=high, regime=regime))
    return segments


def trivial_segments(bounds: tuple[float, float], trivial_stable: Callable[[float], bool],
                     samples: int = 401) -> list[StableSegment]:
    """Where the trivial state (every amplitude 0) is stable: amplitude death, a quenched regime.

    Sampled on ``samples`` values; each change of stability between two samples is then
    located by bisection to 1e-12 of the range, so that the segment meets the end of the
    locked branch that dies into the trivial state there (no sliver of another regime).
    """
    low, high = bounds
    grid = np.linspace(low, high, samples)
    stable = [trivial_stable(float(v)) for v in grid]
    segments = []
    start = float(low) if stable[0] else None
    for i in range(samples - 1):
        if stable[i] == stable[i + 1]:
            continue
        a, b = float(grid[i]), float(grid[i + 1])
        for _ in range(60):  # halves 2.5e-3 of the range to below 1e-12 of it
            middle = 0.5 * (a + b)
            if trivial_stable(middle) == stable[i]:
                a = middle
            else:
                b = middle
            if b - a <= 1e-12 * (high - low):
                break
        edge = 0.5 * (a + b)
        if stable[i]:
            segments.append(StableSegment(low=start, high=edge, regime=Regime.QUENCHED))
            start = None
        else:
            start = edge
    if start is not None:
        segments.append(StableSegment(low=start, high=float(high), regime=Regime.QUENCHED))
    return segments


def regime_map(
    parameter: str,
    bounds: tuple[float, float],
    segments: Sequence[StableSegment],
    points: Sequence[SpecialPoint],
    *,
    samples: int = 4001,
) -> RegimeMap:
    """Regions and edges from the stable segments, edges snapped to the special points.

    Parameters
    ----------
    parameter, bounds
        The continuation parameter and its interval.
    segments
        Every stable stretch of every object (:func:`equilibrium_segments`,
        :func:`trivial_segments`, the cycles' stable stretches).
    points
        The special points of the equilibria and of the cycles; an edge takes the point
        nearest to it within two sampling steps, kinds that change stability (fold, Hopf,
        cycle end, cycle fold, ...) before end points. The segments should end at these
        points (:func:`equilibrium_segments` does), so that the edge is the point itself.
    samples
        Sampling of the interval where regimes are compared.
    """
    low, high = bounds
    grid = np.linspace(low, high, samples)
    step = (high - low) / (samples - 1)

    # An engine's branch may start a rounding error inside the bounds (AUTO-07p at 5e-12).
    slack = 1e-9 * (high - low)

    def attractors_at(value: float) -> tuple[Regime, ...]:
        found = {s.regime for s in segments if s.covers(value, slack)}
        return tuple(r for r in PRECEDENCE if r in found) or (Regime.DRIFTING,)

    sampled = [attractors_at(float(v)) for v in grid]
    regimes = [a[0] for a in sampled]
    regions: list[Region] = []
    edges: list[Edge] = []
    start = 0
    for i in range(1, samples + 1):
        if i < samples and regimes[i] == regimes[start]:
            continue
        inside = {r for a in sampled[start:i] for r in a}
        region_low = low if start == 0 else edges[-1].value
        region_high = high
        if i < samples:
            edge = _edge(float(grid[i - 1]), float(grid[i]), regimes[i - 1], regimes[i], points, segments, step)
            edges.append(edge)
            region_high = edge.value
        regions.append(Region(low=region_low, high=region_high, regime=regimes[start],
                              attractors=tuple(r for r in PRECEDENCE if r in inside)))
        start = i
    return RegimeMap(parameter=parameter, bounds=(low, high), regions=tuple(regions), edges=tuple(edges))


_CAUSES = (PointKind.FOLD, PointKind.HOPF, PointKind.CYCLE_END, PointKind.CYCLE_FOLD, PointKind.TORUS,
           PointKind.PERIOD_DOUBLING, PointKind.BRANCH)


def _edge(left: float, right: float, below: Regime, above: Regime, points: Sequence[SpecialPoint],
          segments: Sequence[StableSegment], step: float) -> Edge:
    middle = 0.5 * (left + right)
    near = [p for p in points if abs(p.value - middle) <= 2.0 * step]
    near.sort(key=lambda p: (p.kind not in _CAUSES, abs(p.value - middle), not p.located))
    if near:
        return Edge(value=near[0].value, below=below, above=above, point=near[0], located=near[0].located)
    ends = [(abs(v - middle), v, s.quench_level) for s in segments for v in (s.low, s.high)
            if abs(v - middle) <= 2.0 * step]
    if ends:
        _, value, quench = min(ends)
        return Edge(value=value, below=below, above=above, point=None, located=True,
                    cause="quench_level" if quench else "segment_end")
    return Edge(value=middle, below=below, above=above, point=None, located=False, cause="unexplained")
