"""What every stage of the AUTO-07p engine shares: its error and its settings."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from crystalbox import CrystalboxError

#: The engine's name in results (:attr:`ContinuationResult.engine`, :attr:`SpecialPoint.engine`).
ENGINE = "auto07p"


class Auto07pError(CrystalboxError):
    """AUTO-07p is missing, or compiling or running an AUTO problem failed (the message says which)."""


@dataclass(frozen=True, slots=True, kw_only=True)
class AutoSettings:
    """AUTO constants of a one-parameter continuation (names of the AUTO constants in brackets).

    Parameters
    ----------
    step
        First step along the branch, pseudo-arclength in (parameter, state) [DS].
    min_step, max_step
        Step bounds [DSMIN, DSMAX].
    max_steps
        Steps per direction [NMX].
    tolerance
        Newton convergence of parameter and state, relative [EPSL, EPSU].
    location_tolerance
        Convergence of the location of special points [EPSS].
    location_iterations
        Iterations allowed to locate a special point [ITMX].
    newton_iterations
        Corrector iterations per step [ITNW].
    stop_at_zero_amplitude
        Stop where an amplitude reaches zero (the polar coordinates end there).
    closure_tolerance
        A branch that comes back within this distance (max-norm, phases modulo 2π) of its
        start after leaving it is closed; None switches the check off.
    timeout
        Seconds allowed to compile, and to each AUTO run.
    workdir
        Keep the equation, constants and output files here (for inspection) instead of a
        temporary directory that is removed.
    """

    step: float = 1e-3
    min_step: float = 1e-7
    max_step: float = 1e-2
    max_steps: int = 3000
    tolerance: float = 1e-10
    location_tolerance: float = 1e-9
    location_iterations: int = 20
    newton_iterations: int = 8
    stop_at_zero_amplitude: bool = True
    closure_tolerance: float | None = 1e-3
    timeout: float = 60.0
    workdir: Path | None = None

    def __post_init__(self) -> None:
        if not 0 < self.min_step <= self.step <= self.max_step:
            raise ValueError(
                f"need 0 < min_step <= step <= max_step, got {self.min_step}, {self.step}, {self.max_step}"
            )
        if self.max_steps < 2:
            raise ValueError(f"max_steps must be >= 2, got {self.max_steps}")
        for name in ("tolerance", "location_tolerance", "timeout"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.location_iterations < 1 or self.newton_iterations < 1:
            raise ValueError("location_iterations and newton_iterations must be >= 1")
        if self.closure_tolerance is not None and not self.closure_tolerance > 0:
            raise ValueError(f"closure_tolerance must be > 0 or None, got {self.closure_tolerance}")
