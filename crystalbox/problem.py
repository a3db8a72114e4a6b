"""The evaluation problem: everything a worker needs to score a control law."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from .expression import TreeLimits
from .frequency import MeasureSettings
from .model import OscillatorNetwork, sensor_weights
from .primitives import Primitives
from .simulation import KernelSettings, SimulationSettings


class CostKind(enum.StrEnum):
    """A cost functional; all are minimised.

    ``abs_freq_diff``
        Γ1 = |Ω0 − Ω1| (for N > 2 oscillators: max Ω − min Ω), the synchronisation task.
    ``exp_neg_abs_freq_diff``
        Γ1 = exp(−|Ω0 − Ω1|), the de-synchronisation task.
    ``length``
        Node count of the tree as written.
    ``one_minus_mean_r``
        1 − ⟨r⟩, with r(t) the Kuramoto order parameter (phases from the Hilbert
        transform) averaged over the window after ``measure.transient_fraction``: to
        synchronise a population.
    ``mean_r``
        ⟨r⟩ over the same window: to de-synchronise it.
    ``effort``
        The control effort ⟨u²⟩, the mean of u² over the samples of the same window.
    """

    ABS_FREQ_DIFF = "abs_freq_diff"
    EXP_NEG_ABS_FREQ_DIFF = "exp_neg_abs_freq_diff"
    LENGTH = "length"
    ONE_MINUS_MEAN_R = "one_minus_mean_r"
    MEAN_R = "mean_r"
    EFFORT = "effort"


# Costs computed from the sampled trajectory (phases, the control along it), not from the
# frequencies the kernel measures: an evaluator keeps the whole state for these.
TRAJECTORY_COSTS = frozenset({CostKind.ONE_MINUS_MEAN_R, CostKind.MEAN_R, CostKind.EFFORT})


@dataclass(frozen=True, slots=True, kw_only=True)
class Objectives:
    """The cost functionals, in order, and the penalty cost.

    A candidate whose simulation fails (blow-up, NaN, stiffness) or whose frequency
    cannot be measured gets ``penalty`` for every frequency cost; its length cost stays
    its length. The default 1000 is worse than any real value of either Γ1.
    """

    costs: tuple[CostKind, ...] = (CostKind.ABS_FREQ_DIFF, CostKind.LENGTH)
    penalty: float = 1000.0

    def __post_init__(self) -> None:
        if not self.costs:
            raise ValueError("Objectives.costs must name at least one cost")
        if len(set(self.costs)) != len(self.costs):
            raise ValueError(f"Objectives.costs must not repeat a cost, got {[str(c) for c in self.costs]}")
        if not math.isfinite(self.penalty):
            raise ValueError(f"Objectives.penalty must be finite, got {self.penalty!r}")

    @property
    def needs_trajectory(self) -> bool:
        """Whether a cost is computed from the samples of the whole state (Kuramoto, effort)."""
        return any(kind in TRAJECTORY_COSTS for kind in self.costs)


class ConstantOptimizer(enum.StrEnum):
    """How the constants of a law are fitted before it is scored.

    ``leastsq``
        Levenberg–Marquardt on the first cost (``scipy.optimize.least_squares``,
        ``method="lm"``), as in the paper. Γ1 measured from zero crossings is piecewise
        constant in the constants, so the finite-difference Jacobian is usually zero and
        LM stops at the initial value.
    ``bounded``
        Derivative-free: a uniform grid over ``[lower, upper]`` evaluated in one kernel
        call, then Brent's bounded search (``minimize_scalar(method="bounded")``) in the
        bracket around the best grid point; one constant at a time.
    ``none``
        Score the law with the constants it carries.
    """

    LEASTSQ = "leastsq"
    BOUNDED = "bounded"
    NONE = "none"


@dataclass(frozen=True, slots=True, kw_only=True)
class ConstantFit:
    """How a worker fits a law's constants before returning its costs.

    It is part of the :class:`Problem`, so the problem hash covers the optimiser and its
    budget and a cached result is never reused under other fit settings. ``budget``
    bounds the simulations per candidate (the final scoring included); the fit starts
    from ``initial`` for every constant; ``lower``/``upper`` bound the ``bounded`` search.
    """

    optimizer: ConstantOptimizer = ConstantOptimizer.NONE
    initial: float = 1.0
    budget: int = 20
    lower: float = -10.0
    upper: float = 10.0

    def __post_init__(self) -> None:
        if self.budget < 1:
            raise ValueError(f"ConstantFit.budget must be >= 1, got {self.budget}")
        for name in ("initial", "lower", "upper"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"ConstantFit.{name} must be finite, got {getattr(self, name)}")
        if not self.lower < self.upper:
            raise ValueError(f"ConstantFit.lower must be < upper, got [{self.lower}, {self.upper}]")


@dataclass(frozen=True, slots=True, kw_only=True)
class Problem:
    """A controlled network, what laws may read, how they are simulated and scored.

    Each part checks itself (:class:`~crystalbox.model.OscillatorNetwork` its lengths,
    :class:`~crystalbox.simulation.SimulationSettings` its window and budget, ...); the
    problem checks what joins them: every sensor reads a component or cluster this network
    has, the measure's fractions leave samples to measure, the tree limits are positive.
    A problem received from a peer is therefore consistent before any array is built from it.

    Raises
    ------
    ValueError
        Naming the field (``primitives.sensors[i]``, ``measure.transient_fraction``, ...).
    """

    name: str
    network: OscillatorNetwork
    primitives: Primitives
    simulation: SimulationSettings
    kernel: KernelSettings = KernelSettings()
    measure: MeasureSettings = MeasureSettings()
    objectives: Objectives = Objectives()
    limits: TreeLimits = TreeLimits()
    # NONE by default: scoring given laws (``crystalbox evaluate``, the paper's tables)
    # keeps their constants; the GP search sets it from ``[gp]`` (config.search_problem).
    constant_fit: ConstantFit = ConstantFit()

    def __post_init__(self) -> None:
        for i, name in enumerate(self.primitives.sensors):
            try:
                sensor_weights(name, self.network)
            except ValueError as error:
                raise ValueError(f"Problem.primitives.sensors[{i}]: {error}") from None
        measure = self.measure
        # The kernel indexes samples from these fractions: outside them it would read past the samples.
        for name, inside, interval in (("transient_fraction", lambda v: 0 <= v < 1, "[0, 1)"),
                                       ("amplitude_window_fraction", lambda v: 0 < v <= 1, "(0, 1]"),
                                       ("quench_fraction", lambda v: 0 <= v < 1, "[0, 1)")):
            value = getattr(measure, name)
            if not inside(value):
                raise ValueError(f"Problem.measure.{name} must be in {interval}, got {value!r}")
        if not (math.isfinite(measure.amplitude_threshold) and measure.amplitude_threshold >= 0):
            raise ValueError(f"Problem.measure.amplitude_threshold must be finite and >= 0, "
                             f"got {measure.amplitude_threshold!r}")
        for name, minimum in (("max_nodes", 1), ("max_height", 0), ("max_bytes", 1)):
            value = getattr(self.limits, name)
            if value < minimum:
                raise ValueError(f"Problem.limits.{name} must be >= {minimum}, got {value}")
