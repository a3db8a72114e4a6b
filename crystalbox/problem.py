"""The evaluation problem: everything a worker needs to score a control law."""

from __future__ import annotations

import enum
from dataclasses import dataclass

from .expression import TreeLimits
from .frequency import MeasureSettings
from .model import OscillatorNetwork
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
    """

    ABS_FREQ_DIFF = "abs_freq_diff"
    EXP_NEG_ABS_FREQ_DIFF = "exp_neg_abs_freq_diff"
    LENGTH = "length"


@dataclass(frozen=True, slots=True, kw_only=True)
class Objectives:
    """The cost functionals, in order, and the penalty cost.

    A candidate whose simulation fails (blow-up, NaN, stiffness) or whose frequency
    cannot be measured gets ``penalty`` for every frequency cost; its length cost stays
    its length. The default 1000 is worse than any real value of either Γ1.
    """

    costs: tuple[CostKind, ...] = (CostKind.ABS_FREQ_DIFF, CostKind.LENGTH)
    penalty: float = 1000.0


@dataclass(frozen=True, slots=True, kw_only=True)
class Problem:
    """A controlled network, what laws may read, how they are simulated and scored."""

    name: str
    network: OscillatorNetwork
    primitives: Primitives
    simulation: SimulationSettings
    kernel: KernelSettings = KernelSettings()
    measure: MeasureSettings = MeasureSettings()
    objectives: Objectives = Objectives()
    limits: TreeLimits = TreeLimits()
